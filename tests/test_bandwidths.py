"""Several bandwidths from one domain and one plan: ``smooth_image(sigma=[...])`` and
``hksmooth IMAGE --sigma 1 2 4`` / ``--fwhm 4 6 8`` / ``--stack``.

Each output of a multi-bandwidth run must equal the single-bandwidth run (the
reference) to the methods' bounds: ``2 tol ||f||_2`` for two runs at voxel
mass plus float32 rounding (see ``test_labels.py``).
"""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

import hksmooth
import hksmooth.smoothing
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import list_files, run_cli, write_nifti
from hksmooth import fwhm_to_sigma, smooth_image
from hksmooth.errors import InputDataError

SEED = 20261217
AFFINE = np.diag([1.5, 1.0, 2.0, 1.0])
AFFINE[:3, 3] = (3.0, -2.0, 5.0)
F32 = 2.0**-24


def _data(shape=(14, 12, 9), seed=SEED):
    rng = np.random.default_rng(seed)
    data = (2.0 + rng.standard_normal(shape)).astype(np.float32)
    data[0] = 0.0  # outside the default domain (finite nonzero voxels)
    return data


def _bound(f, tol):
    f = np.asarray(f, dtype=float)
    return 2 * tol * np.sqrt(np.sum(f**2)) + 4 * F32 * np.abs(f).max()


# ------------------------------------------------------------------ library
@pytest.mark.parametrize("method,sigmas,tol", [("exact", [4.0, 0.5, 2.0], 1e-8), ("spectral", [8.0, 5.0, 12.0], 1e-6)])
def test_each_bandwidth_equals_its_single_run(method, sigmas, tol, monkeypatch):
    data = _data()
    img = nib.Nifti1Image(data, AFFINE)
    calls = []
    real = hksmooth.smoothing.compute_eigenbasis
    monkeypatch.setattr(hksmooth.smoothing, "compute_eigenbasis", lambda *a, **k: calls.append(k) or real(*a, **k))
    results = smooth_image(img, sigma=sigmas, method=method, tol=tol)
    assert isinstance(results, list) and len(results) == 3
    if method == "spectral":  # one eigenbasis, for the smallest sigma, serves every bandwidth
        assert len(calls) == 1 and calls[0]["sigma"] == min(sigmas)
    dom = results[0].hksmooth_domain
    m = data != 0
    for sigma, res in zip(sigmas, results):
        assert res.hksmooth_domain is dom  # one domain
        assert res.hksmooth_report.sigma == sigma and res.hksmooth_report.method == method
        assert f"sigma={sigma:g} ".encode() in res.header["descrip"].tobytes()
        single = smooth_image(img, sigma=sigma, method=method, tol=tol)
        np.testing.assert_allclose(np.asanyarray(res.dataobj)[m], np.asanyarray(single.dataobj)[m], rtol=0,
                                   atol=_bound(data[m], tol))
    # the bandwidths differ: the outputs are not copies of one another
    a, b = (np.asanyarray(r.dataobj)[m] for r in results[:2])
    assert np.abs(a - b).max() > 100 * _bound(data[m], tol)


def test_fwhm_list_and_4d_series():
    rng = np.random.default_rng(SEED + 1)
    series = (1.0 + rng.standard_normal((10, 9, 7, 2))).astype(np.float32)
    img = nib.Nifti1Image(series, AFFINE)
    # (1.5, 1, 2) mm voxels: each effective FWHM has its own per-axis calibration (conductivity), so each
    # bandwidth is its own operator; the continuum convention is one sigma and one operator for both
    results = smooth_image(img, fwhm=[3.0, 5.0], method="exact", tol=1e-8)
    continuum = smooth_image(img, fwhm=[3.0, 5.0], method="exact", tol=1e-8, fwhm_convention="continuum")
    for f, res, cont in zip((3.0, 5.0), results, continuum):
        assert res.shape == series.shape
        single = smooth_image(img, fwhm=f, method="exact", tol=1e-8)
        np.testing.assert_allclose(np.asanyarray(res.dataobj), np.asanyarray(single.dataobj), rtol=0,
                                   atol=_bound(series, 1e-8))
        bw = res.hksmooth_report.bandwidth
        np.testing.assert_allclose(bw.sigma_xyz, fwhm_to_sigma(f, spacing=(1.5, 1.0, 2.0)), rtol=1e-12)
        assert bw.fwhm == (f, f, f) and bw.convention == "effective"
        single = smooth_image(img, sigma=float(fwhm_to_sigma(f)), method="exact", tol=1e-8)
        np.testing.assert_allclose(np.asanyarray(cont.dataobj), np.asanyarray(single.dataobj), rtol=0,
                                   atol=_bound(series, 1e-8))
        assert cont.hksmooth_domain is continuum[0].hksmooth_domain
    # one value in a list is still a list; a scalar is an image
    assert isinstance(smooth_image(img, fwhm=[3.0], method="exact"), list)
    assert isinstance(smooth_image(img, fwhm=3.0, method="exact"), nib.Nifti1Image)


@pytest.mark.parametrize("kwargs,match", [
    (dict(sigma=[1.0, 2.0, 1.0]), "more than once"),
    (dict(fwhm=[4.0, 4.0]), "more than once"),
    (dict(sigma=[1.0, -2.0]), "positive"),
    (dict(sigma=[1.0, np.nan]), "positive"),
    (dict(sigma=[]), "non-empty"),
])
def test_bad_bandwidth_lists_are_refused(kwargs, match):
    with pytest.raises(InputDataError, match=match):
        smooth_image(nib.Nifti1Image(_data(), AFFINE), **kwargs)


# ------------------------------------------------------------------ command line
@pytest.fixture
def image(tmp_path):
    data = _data()
    return write_nifti(tmp_path / "img.nii.gz", data, AFFINE), data


def _load(path):
    img = nib.load(str(path))
    return img, np.asanyarray(img.dataobj)


def test_cli_one_output_per_sigma_equals_single_runs(image, tmp_path, capsys):
    path, data = image
    code, out, err = run_cli([path, "--sigma", "1", "2", "4", "--method", "exact", "--tol", "1e-8"], capsys)
    assert code == 0, err
    names = [f"img_hksmooth-sigma{s}.nii.gz" for s in (1, 2, 4)]
    assert out.split() == names
    multi = [_load(tmp_path / n)[1] for n in names]
    m = data != 0
    for s, got in zip((1, 2, 4), multi):
        code, out, err = run_cli([path, "--sigma", str(s), "--method", "exact", "--tol", "1e-8", "-o",
                                  f"single{s}.nii.gz"], capsys)
        assert code == 0, err
        single = _load(tmp_path / f"single{s}.nii.gz")[1]
        np.testing.assert_allclose(got[m], single[m], rtol=0, atol=_bound(data[m], 1e-8))


def test_cli_output_pattern_and_directory(image, tmp_path, capsys):
    path, _ = image
    code, out, err = run_cli([path, "--fwhm", "4", "6", "-o", "sm_fwhm{fwhm}_s{sigma}.nii.gz"], capsys)
    assert code == 0, err
    # {sigma}: the diffusion time that smoothed (calibrated to the grid: the geometric mean of the per-axis times)
    spacing = np.linalg.norm(AFFINE[:3, :3], axis=0)
    expect = [f"sm_fwhm{f:g}_s{np.exp(np.mean(np.log(fwhm_to_sigma(f, spacing=spacing)))):g}.nii.gz"
              for f in (4.0, 6.0)]
    assert out.split() == expect and all((tmp_path / e).exists() for e in expect)
    code, out, err = run_cli([path, "--sigma", "2", "-o", "one_{sigma}.nii.gz"], capsys)  # one value: the same rule
    assert code == 0 and out.split() == ["one_2.nii.gz"], err
    (tmp_path / "outdir").mkdir()
    code, out, err = run_cli([path, "--fwhm", "4", "6", "-o", "outdir"], capsys)
    assert code == 0, err
    assert list_files(tmp_path / "outdir") == ["img_hksmooth-fwhm4.json", "img_hksmooth-fwhm4.nii.gz",
                                               "img_hksmooth-fwhm6.json", "img_hksmooth-fwhm6.nii.gz"]
    before = list_files(tmp_path)
    code, out, err = run_cli([path, "--fwhm", "4", "6", "-o", "one.nii.gz"], capsys)
    assert code == 2 and "{fwhm}" in err and "--stack" in err
    assert list_files(tmp_path) == before


def test_cli_stack_shape_affine_order_and_sidecar(image, tmp_path, capsys):
    path, data = image
    sigmas = (4.0, 1.0, 2.0)  # not sorted: the stack keeps the order given
    code, out, err = run_cli([path, "--sigma", *map(str, sigmas), "--stack", "--method", "exact", "--tol", "1e-8"],
                             capsys)
    assert code == 0, err
    nii, side = out.split()
    assert nii == "img_hksmooth-sigma4_1_2.nii.gz" and side == "img_hksmooth-sigma4_1_2.json"
    img, stack = _load(tmp_path / nii)
    assert stack.shape == data.shape + (3,) and stack.dtype == np.float32
    np.testing.assert_allclose(img.affine, AFFINE)
    assert b"stack sigma=4,1,2" in img.header["descrip"].tobytes()
    meta = json.loads((tmp_path / side).read_text())
    assert meta["sigma"] == list(sigmas) and meta["axis"] == 3
    np.testing.assert_allclose(meta["fwhm"], [hksmooth.sigma_to_fwhm(s) for s in sigmas])
    m = data != 0
    for k, s in enumerate(sigmas):
        single = smooth_image(nib.load(str(path)), sigma=s, method="exact", tol=1e-8)
        np.testing.assert_allclose(stack[..., k][m], np.asanyarray(single.dataobj)[m], rtol=0,
                                   atol=_bound(data[m], 1e-8))


def test_cli_stack_refuses_a_4d_image(tmp_path, capsys):
    rng = np.random.default_rng(SEED + 2)
    path = write_nifti(tmp_path / "series.nii.gz", (1 + rng.standard_normal((8, 7, 6, 3))).astype(np.float32),
                       AFFINE)
    before = list_files(tmp_path)
    code, out, err = run_cli([path, "--sigma", "1", "2", "--stack"], capsys)
    assert code == 2 and "--stack needs a 3D image" in err and "4D with 3 volumes" in err
    assert list_files(tmp_path) == before


@pytest.mark.parametrize("argv,match", [
    (["--sigma", "1", "2", "1"], "more than once"),
    (["--fwhm", "4", "4.0"], "more than once"),
    (["--sigma", "1", "-2"], "sigma"),
    (["--sigma", "1", "x"], "not a number"),
    (["--sigma", "1", "2", "--report", "r.html"], "--report takes one bandwidth"),
])
def test_cli_bad_values_refused_before_any_work(image, tmp_path, capsys, argv, match):
    path, _ = image
    before = list_files(tmp_path)
    code, out, err = run_cli([path, *argv], capsys)
    assert code == 2 and match in err, err
    assert list_files(tmp_path) == before


def test_cli_existing_output_kept_without_force(image, tmp_path, capsys):
    path, _ = image
    existing = tmp_path / "img_hksmooth-sigma2.nii.gz"
    existing.write_bytes(b"keep me")
    code, out, err = run_cli([path, "--sigma", "1", "2", "4"], capsys)
    assert code == 2 and "img_hksmooth-sigma2.nii.gz" in err and "--force" in err
    assert existing.read_bytes() == b"keep me"
    assert list_files(tmp_path) == ["img.nii.gz", "img_hksmooth-sigma2.nii.gz"]  # checked before any work
    # a stack's sidecar counts as an output too
    (tmp_path / "st.json").write_text("{}")
    code, out, err = run_cli([path, "--sigma", "1", "2", "--stack", "-o", "st.nii.gz"], capsys)
    assert code == 2 and "st.json" in err
    assert not (tmp_path / "st.nii.gz").exists()
    code, out, err = run_cli([path, "--sigma", "1", "2", "4", "--force"], capsys)
    assert code == 0, err
    assert nib.load(str(existing)).shape == (14, 12, 9)


def test_cli_outputs_all_or_none(image, tmp_path, capsys, monkeypatch):
    """A failure while writing the third output leaves none of the three."""
    import hksmooth.io as io  # the CLI imports its writers from there when it runs

    path, _ = image
    real, count = io.save_nifti, []

    def failing(img, out, **kw):
        count.append(out)
        if len(count) == 3:
            raise OSError(28, "No space left on device", str(out))
        return real(img, out, **kw)

    monkeypatch.setattr(io, "save_nifti", failing)
    code, out, err = run_cli([path, "--sigma", "1", "2", "4"], capsys)
    assert code == 2 and len(count) == 3
    assert list_files(tmp_path) == ["img.nii.gz"]
