"""In-process tests of the ``hksmooth`` command line (``main([...])``)."""

from __future__ import annotations

import gzip
import os
import tempfile

import nibabel as nib
import numpy as np
import pytest

import hksmooth
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import default_affine as _affine
from clihelpers import list_files as _files
from clihelpers import run_cli as _run
from clihelpers import two_blocks as _two_blocks
from clihelpers import volume  # noqa: F401 (fixture)
from clihelpers import write_nifti as _write

RNG_SEED = 20261212


# ------------------------------------------------------------------ success
def test_smooth_3d_keeps_header_affine_and_outside(volume, tmp_path, capsys):
    path, data, m = volume
    code, out, err = _run([path, "--sigma", "0.5"], capsys)
    assert code == 0, err
    result = tmp_path / "vol_hksmooth-sigma0.5.nii.gz"  # the current directory (in_tmp_cwd)
    assert out.strip() == result.name
    img = nib.load(str(result))
    assert img.get_data_dtype() == np.float32
    np.testing.assert_allclose(img.affine, _affine())
    assert int(img.header["qform_code"]) == 1 and int(img.header["sform_code"]) == 2
    assert b"sigma=0.5" in img.header["descrip"].tobytes()
    smoothed = np.asanyarray(img.dataobj)
    np.testing.assert_array_equal(smoothed[~m], 0.0)  # outside passes through
    # Neumann smoothing conserves each block's sum (equal voxel volumes) and
    # reduces the variance inside
    for piece in (np.s_[1:6, 1:8, 1:5], np.s_[8:11, 2:9, 1:5]):
        assert smoothed[piece].sum() == pytest.approx(data[piece].sum(), rel=1e-5)
        assert smoothed[piece].std() < 0.5 * data[piece].std()


def test_smooth_2d_and_xy1_images(tmp_path, capsys):
    rng = np.random.default_rng(RNG_SEED)
    m = np.ones((14, 12), bool)
    m[7:, :6] = False  # L-shape
    data = np.where(m, 1.0 + rng.standard_normal(m.shape), 0.0).astype(np.float32)
    aff = _affine((0.1, 0.1, 1.0))
    p2 = _write(tmp_path / "l2.nii", data, aff)
    p3 = _write(tmp_path / "l3.nii", data[:, :, None], aff)
    code, _, err = _run([p2, "--sigma", "0.01", "-o", tmp_path / "o2.nii"], capsys)
    assert code == 0, err
    code, _, err = _run([p3, "--sigma", "0.01", "-o", tmp_path / "o3.nii"], capsys)
    assert code == 0, err
    o2 = np.asanyarray(nib.load(str(tmp_path / "o2.nii")).dataobj)
    o3 = np.asanyarray(nib.load(str(tmp_path / "o3.nii")).dataobj)
    assert o2.shape == (14, 12) and o3.shape == (14, 12, 1)
    np.testing.assert_allclose(o2, o3[:, :, 0], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(o2[~m], 0.0)
    # equals the library call with the same domain
    dom = hksmooth.Domain.from_mask(m, spacing=(0.1, 0.1))
    basis = hksmooth.compute_eigenbasis(dom, None, sigma=0.01, tol=1e-6)
    ref = hksmooth.heat_kernel_smooth(data[m].astype(float), basis, 0.01)
    np.testing.assert_allclose(o2[m], ref, rtol=1e-5, atol=1e-5)


def test_smooth_4d_series_volume_by_volume(tmp_path, capsys):
    rng = np.random.default_rng(RNG_SEED)
    m = _two_blocks()
    series = np.where(m[..., None], 3.0 + rng.standard_normal(m.shape + (4,)), 0.0).astype(np.float32)
    p = _write(tmp_path / "series.nii.gz", series)
    for method, stage in (("spectral", "eigenbasis"), ("exact", "Chebyshev degree")):
        target = tmp_path / f"s-{method}.nii.gz"
        code, _, err = _run([p, "--fwhm", "3", "-o", target, "-v", "--method", method], capsys)
        assert code == 0, err
        assert stage in err and "assembly" in err  # stage timings with -v
        img = nib.load(str(target))
        assert f"method={method}".encode() in img.header["descrip"].tobytes()
        out = np.asanyarray(img.dataobj)
        assert out.shape == series.shape
        one = hksmooth.smooth_image(nib.Nifti1Image(series[..., 2], _affine()), fwhm=3.0, method=method)
        np.testing.assert_allclose(out[..., 2], np.asanyarray(one.dataobj), rtol=1e-5, atol=1e-5)
    # both methods agree to their error bounds
    a = np.asanyarray(nib.load(str(tmp_path / "s-spectral.nii.gz")).dataobj)
    b = np.asanyarray(nib.load(str(tmp_path / "s-exact.nii.gz")).dataobj)
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_nan_outside_stays_nan_with_mask(tmp_path, capsys):
    rng = np.random.default_rng(RNG_SEED)
    m = _two_blocks()
    data = np.where(m, rng.standard_normal(m.shape), np.nan).astype(np.float32)
    data[0, 0, 0] = 7.0  # outside the mask, finite: must pass through
    p = _write(tmp_path / "nan.nii.gz", data)
    mp = _write(tmp_path / "mask.nii.gz", m.astype(np.uint8))
    code, _, err = _run([p, "--sigma", "1", "--mask", mp, "-o", tmp_path / "o.nii.gz", "--bc", "dirichlet"], capsys)
    assert code == 0, err
    out = np.asanyarray(nib.load(str(tmp_path / "o.nii.gz")).dataobj)
    assert np.isnan(out[~m & ~np.isclose(data, 7.0)]).all()
    assert out[0, 0, 0] == 7.0
    assert np.isfinite(out[m]).all()


def test_float32_precision_within_its_bound(volume, tmp_path, capsys):
    path, _, m = volume
    a, b = tmp_path / "f64.nii.gz", tmp_path / "f32.nii.gz"
    code, _, err = _run([path, "--sigma", "1", "--method", "exact", "-o", a], capsys)
    assert code == 0, err
    code, _, err = _run([path, "--sigma", "1", "--method", "exact", "--precision", "float32", "--tol", "1e-4", "-o", b], capsys)
    assert code == 0, err
    x = np.asanyarray(nib.load(str(a)).dataobj)[m]
    y = np.asanyarray(nib.load(str(b)).dataobj)[m]
    assert np.linalg.norm(x - y) / np.linalg.norm(x) < 1e-4


def test_output_has_ordinary_file_permissions(volume, tmp_path, capsys):
    path, _, _ = volume
    umask = os.umask(0o022)
    try:
        code, _, err = _run([path, "--sigma", "1", "-o", tmp_path / "perm.nii.gz"], capsys)
    finally:
        os.umask(umask)
    assert code == 0, err
    assert (tmp_path / "perm.nii.gz").stat().st_mode & 0o777 == 0o644


def test_force_overwrites_and_version(volume, tmp_path, capsys):
    path, _, _ = volume
    target = tmp_path / "o.nii.gz"
    target.write_bytes(b"old")
    code, _, err = _run([path, "--sigma", "1", "-o", target], capsys)
    assert code == 2 and "already exists" in err and "--force" in err
    assert target.read_bytes() == b"old"
    code, _, _ = _run([path, "--sigma", "1", "-o", target, "--force"], capsys)
    assert code == 0
    assert nib.load(str(target)).shape == (12, 10, 6)
    code, out, _ = _run(["--version"], capsys)
    assert code == 0 and hksmooth.__version__ in out


# -------------------------------------------------------------- bad inputs
def _assert_fails(argv, capsys, directory, needle):
    before = _files(directory)
    code, out, err = _run(argv, capsys)
    assert code == 2, (code, err)
    lines = [line for line in err.strip().splitlines() if line]
    assert len(lines) == 1, err
    assert needle.lower() in err.lower(), err
    assert _files(directory) == before  # nothing written, no temporary left
    return err


def test_missing_file(tmp_path, capsys):
    err = _assert_fails([tmp_path / "nope.nii.gz", "--sigma", "1"], capsys, tmp_path, "no such file")
    assert "nope.nii.gz" in err


def test_directory_as_input(tmp_path, capsys):
    (tmp_path / "d.nii").mkdir()
    _assert_fails([tmp_path / "d.nii", "--sigma", "1"], capsys, tmp_path, "is a directory")


def test_not_nifti(tmp_path, capsys):
    p = tmp_path / "notes.txt"
    p.write_text("hello")
    _assert_fails([p, "--sigma", "1"], capsys, tmp_path, "not a NIfTI")


def test_other_image_format_rejected(tmp_path, capsys):
    p = tmp_path / "img.mgz"
    nib.MGHImage(np.ones((4, 4, 4), np.float32), np.eye(4)).to_filename(str(p))
    _assert_fails([p, "--sigma", "1"], capsys, tmp_path, "not a NIfTI")


def test_truncated_gzip(volume, tmp_path, capsys):
    path, _, _ = volume
    raw = path.read_bytes()
    bad = tmp_path / "trunc.nii.gz"
    bad.write_bytes(raw[: len(raw) // 2])
    _assert_fails([bad, "--sigma", "1"], capsys, tmp_path, "trunc.nii.gz")


def test_corrupt_gzip(volume, tmp_path, capsys):
    path, _, _ = volume
    raw = bytearray(gzip.compress(gzip.decompress(path.read_bytes())))
    raw[len(raw) // 2 : len(raw) // 2 + 64] = b"\x00" * 64
    bad = tmp_path / "corrupt.nii.gz"
    bad.write_bytes(bytes(raw))
    _assert_fails([bad, "--sigma", "1"], capsys, tmp_path, "corrupt")


def test_empty_mask(volume, tmp_path, capsys):
    path, _, m = volume
    mp = _write(tmp_path / "empty.nii.gz", np.zeros(m.shape, np.uint8))
    _assert_fails([path, "--sigma", "1", "--mask", mp], capsys, tmp_path, "empty")


def test_empty_image_domain(tmp_path, capsys):
    p = _write(tmp_path / "zeros.nii.gz", np.zeros((5, 5, 5), np.float32))
    _assert_fails([p, "--sigma", "1"], capsys, tmp_path, "give a mask")


def test_non_binary_mask(volume, tmp_path, capsys):
    path, _, m = volume
    mp = _write(tmp_path / "labels.nii.gz", (m * 3).astype(np.uint8))
    _assert_fails([path, "--sigma", "1", "--mask", mp], capsys, tmp_path, "not binary")


def test_non_binary_mask_with_threshold(volume, tmp_path, capsys):
    path, data, m = volume
    prob = np.where(m, 0.9, 0.1).astype(np.float32)
    mp = _write(tmp_path / "prob.nii.gz", prob)
    _assert_fails([path, "--sigma", "1", "--mask", mp], capsys, tmp_path, "not binary")
    out = tmp_path / "o.nii.gz"
    code, _, err = _run([path, "--sigma", "1", "--mask", mp, "--mask-threshold", "0.5", "-o", out], capsys)
    assert code == 0, err
    ref = tmp_path / "ref.nii.gz"
    mb = _write(tmp_path / "bin.nii.gz", m.astype(np.uint8))
    code, _, err = _run([path, "--sigma", "1", "--mask", mb, "-o", ref], capsys)
    assert code == 0, err
    np.testing.assert_array_equal(np.asanyarray(nib.load(str(out)).dataobj), np.asanyarray(nib.load(str(ref)).dataobj))


def test_mask_shape_mismatch(volume, tmp_path, capsys):
    path, _, _ = volume
    mp = _write(tmp_path / "small.nii.gz", np.ones((4, 4, 4), np.uint8))
    _assert_fails([path, "--sigma", "1", "--mask", mp], capsys, tmp_path, "shape")


def test_mask_affine_mismatch(volume, tmp_path, capsys):
    path, _, m = volume
    mp = _write(tmp_path / "shifted.nii.gz", m.astype(np.uint8), _affine(origin=(0.0, 0.0, 0.0)))
    _assert_fails([path, "--sigma", "1", "--mask", mp], capsys, tmp_path, "affine")


def test_nan_inside_mask(volume, tmp_path, capsys):
    _, data, m = volume
    bad = data.copy()
    bad[2, 2, 2] = np.nan
    bad[9, 3, 2] = np.inf
    p = _write(tmp_path / "nan.nii.gz", bad)
    mp = _write(tmp_path / "m.nii.gz", m.astype(np.uint8))
    _assert_fails([p, "--sigma", "1", "--mask", mp], capsys, tmp_path, "NaN or Inf")


def test_complex_data(tmp_path, capsys):
    p = _write(tmp_path / "c.nii.gz", (np.ones((5, 5, 5)) * (1 + 1j)).astype(np.complex64))
    _assert_fails([p, "--sigma", "1"], capsys, tmp_path, "complex")


def test_rgb_data(tmp_path, capsys):
    rgb = np.zeros((5, 5, 5), dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    rgb["R"] = 1
    p = _write(tmp_path / "rgb.nii.gz", rgb)
    _assert_fails([p, "--sigma", "1"], capsys, tmp_path, "RGB")


def test_5d_data(tmp_path, capsys):
    p = _write(tmp_path / "five.nii.gz", np.ones((4, 4, 4, 2, 2), np.float32))
    _assert_fails([p, "--sigma", "1"], capsys, tmp_path, "5D")


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--sigma", "0"], "positive"),
        (["--sigma", "-1"], "positive"),
        (["--sigma", "nan"], "positive"),
        (["--fwhm", "0"], "positive"),
        (["--fwhm", "inf"], "positive"),
        (["--sigma", "1", "--fwhm", "2"], "not allowed with"),
        ([], "required"),
        (["--sigma", "1", "--n-eigs", "0"], "at least 1"),
        (["--sigma", "1", "--tol", "2"], "(0, 1)"),
    ],
)
def test_bad_bandwidth_and_options(volume, tmp_path, capsys, args, needle):
    path, _, _ = volume
    _assert_fails([path] + args, capsys, tmp_path, needle)


def test_n_eigs_above_voxel_count(volume, tmp_path, capsys):
    path, _, m = volume
    _assert_fails([path, "--sigma", "1", "--n-eigs", str(int(m.sum()) + 1)], capsys, tmp_path, "exceeds")


def test_too_few_modes_refused_unless_truncation_is_allowed(volume, tmp_path, capsys):
    """Issue 24 item 9: --n-eigs too small for sigma (bound exp(-sigma lambda_k) above --tol) is
    refused, naming --allow-truncation; accepted by name, the bound is in descrip and the report."""
    from reportparse import ReportPage

    path, data, m = volume
    argv = [path, "--fwhm", "4", "--method", "spectral", "--n-eigs", "40"]
    err = _assert_fails(argv, capsys, tmp_path, "--allow-truncation")
    assert "above tol 1e-06" in err
    code, _, err = _run(argv + ["--allow-truncation", "--report", tmp_path / "r.html"], capsys)
    assert code == 0, err
    img = nib.load(str(tmp_path / "vol_hksmooth-fwhm4.nii.gz"))
    # the same run in the library: its bound, independently of the CLI's words
    ref = hksmooth.smooth_image(nib.load(str(path)), fwhm=4.0, method="spectral", n_eigs=40,
                                allow_truncation=True).hksmooth_report
    assert ref.error_estimate > 1e-3
    assert f"bound={ref.error_estimate:.2g}".encode() in img.header["descrip"].tobytes()
    method = dict(ReportPage((tmp_path / "r.html").read_text()).table("method-table")[1:])
    assert float(method["error bound (relative, mass norm)"]) == pytest.approx(ref.error_estimate, rel=1e-2)
    assert "--allow-truncation" in method["truncation"]


def test_huge_sigma_spectral_writes_the_mean_without_a_truncation_warning(tmp_path, capsys):
    """Issue 24 item 15: --sigma 1e300 --method spectral is the mean, exactly; no 'truncated
    basis' warning and no bound in the metadata (the old code recorded 1 and warned)."""
    m = np.ones((12, 12, 12), bool)  # 1728 voxels: the sparse solver, whose zero eigenvalue is ~1e-17
    rng = np.random.default_rng(RNG_SEED + 9)
    data = rng.standard_normal(m.shape).astype(np.float32) + 3
    path = _write(tmp_path / "cube.nii.gz", data, _affine((1.0, 1.0, 1.0)))
    code, _, err = _run([path, "--sigma", "1e300", "--method", "spectral", "-v"], capsys)
    assert code == 0, err
    assert "truncat" not in err and "error <= 0.00e+00" in err
    img = nib.load(str(tmp_path / "cube_hksmooth-sigma1e+300.nii.gz"))
    assert b"bound=" not in img.header["descrip"].tobytes()
    out = np.asanyarray(img.dataobj)
    np.testing.assert_allclose(out, data.astype(np.float64).mean(), rtol=1e-6)


def test_output_equal_to_input(volume, tmp_path, capsys):
    path, _, _ = volume
    _assert_fails([path, "--sigma", "1", "-o", path, "--force"], capsys, tmp_path, "is the input")


def test_output_exists(volume, tmp_path, capsys):
    path, _, _ = volume
    existing = _write(tmp_path / "exists.nii.gz", np.zeros((2, 2, 2), np.float32))
    before = existing.read_bytes()
    _assert_fails([path, "--sigma", "1", "-o", existing], capsys, tmp_path, "already exists")
    assert existing.read_bytes() == before


def test_output_directory_missing(volume, tmp_path, capsys):
    path, _, _ = volume
    _assert_fails([path, "--sigma", "1", "-o", tmp_path / "nodir" / "o.nii.gz"], capsys, tmp_path, "does not exist")


def test_output_directory_not_writable(volume, tmp_path, capsys, monkeypatch):
    path, _, _ = volume
    outdir = tmp_path / "ro"
    outdir.mkdir()
    real = tempfile.mkstemp

    def deny(*args, dir=None, **kwargs):  # root ignores chmod, so deny at the OS call
        if dir is not None and os.path.samefile(dir, outdir):
            raise PermissionError(13, "Permission denied")
        return real(*args, dir=dir, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", deny)
    _assert_fails([path, "--sigma", "1", "-o", outdir / "o.nii.gz"], capsys, tmp_path, "not writable")
    assert list(outdir.iterdir()) == []


def test_output_wrong_suffix(volume, tmp_path, capsys):
    path, _, _ = volume
    _assert_fails([path, "--sigma", "1", "-o", tmp_path / "o.png"], capsys, tmp_path, ".nii")


def test_memory_budget_error_names_modes(volume, tmp_path, capsys, monkeypatch):
    path, _, _ = volume
    monkeypatch.setenv("HKSMOOTH_MEMORY_BUDGET", "1k")
    err = _assert_fails([path, "--sigma", "0.01", "--method", "spectral"], capsys, tmp_path, "modes")
    assert "memory budget" in err


def test_internal_error_exit_code(volume, tmp_path, capsys, monkeypatch):
    path, _, _ = volume

    def boom(*args, **kwargs):
        raise RuntimeError("simulated failure")

    monkeypatch.setattr(hksmooth, "smooth_image", boom)
    before = _files(tmp_path)
    code, _, err = _run([path, "--sigma", "1"], capsys)
    assert code == 1 and "internal error" in err and "simulated failure" in err
    assert _files(tmp_path) == before


def test_terminal_shows_progress_of_slow_stages_only(volume, tmp_path, capsys):
    """On a terminal without -v: the eigen-solve is announced, stage details are not."""
    import logging

    from hksmooth_cli.main import setup_logging

    path, _, _ = volume
    handler = setup_logging(0, interactive=True)
    try:
        hksmooth.smooth_image(nib.load(str(path)), sigma=1.0, method="spectral")
    finally:
        logging.getLogger("hksmooth").removeHandler(handler)
    err = capsys.readouterr().err
    assert "computing" in err and "eigenpairs" in err
    assert "assembly" not in err and "factorised" not in err
    handler = setup_logging(0, interactive=False)
    try:
        hksmooth.smooth_image(nib.load(str(path)), sigma=1.0, method="spectral")
    finally:
        logging.getLogger("hksmooth").removeHandler(handler)
    assert capsys.readouterr().err == ""
