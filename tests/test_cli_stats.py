"""In-process tests of ``hksmooth components`` and ``hksmooth ttest``."""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage

import hksmooth
from hksmooth.bandwidth import domain_bandwidth
from hksmooth.analysis.inference import two_sample_t
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import list_files as _files
from clihelpers import run_cli as _run

DATA = Path(__file__).resolve().parents[1] / "examples" / "data"
SEED = 20261215


def _affine(spacing=(2.0, 2.0, 2.5), origin=(-20.0, -18.0, 4.0)):
    aff = np.diag(list(spacing) + [1.0])
    aff[:3, 3] = origin
    return aff


def _save(path, data, affine=None):
    affine = _affine() if affine is None else affine
    img = nib.Nifti1Image(np.asarray(data), affine)
    img.set_qform(affine, code=1)
    img.set_sform(affine, code=1)
    img.to_filename(str(path))
    return path


# --------------------------------------------------------------- components
def test_components_on_the_vessel_sample(tmp_path, capsys):
    out = tmp_path / "labels.nii.gz"
    code, stdout, err = _run(["components", DATA / "vessels_mask.nii.gz", "--connectivity", "26", "-o", out], capsys)
    assert code == 0, err
    assert "7 connected component(s) (connectivity 26)" in stdout
    assert "zero Neumann eigenvalues: 7" in stdout and "7 constant group(s)" in stdout
    assert "scipy.ndimage.label: 7" in stdout
    mask_img = nib.load(str(DATA / "vessels_mask.nii.gz"))
    img = nib.load(str(out))
    assert img.get_data_dtype() == np.int32
    np.testing.assert_allclose(img.affine, mask_img.affine)
    mask = np.asanyarray(mask_img.dataobj).astype(bool)
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3)))
    np.testing.assert_array_equal(np.asanyarray(img.dataobj), lab)
    # the output exists now: refused without --force, kept unchanged
    before = out.read_bytes()
    code, _, err = _run(["components", DATA / "vessels_mask.nii.gz", "-o", out], capsys)
    assert code == 2 and "already exists" in err and len(err.strip().splitlines()) == 1
    assert out.read_bytes() == before


def test_components_connectivity_changes_the_count(tmp_path, capsys):
    m = np.zeros((7, 7, 7), np.uint8)
    m[1:3, 1:3, 1:3] = 1
    m[3:5, 3:5, 3:5] = 1  # touches the first cube at one corner only
    path = _save(tmp_path / "diag.nii.gz", m)
    counts = {}
    for conn in (6, 18, 26):
        code, stdout, err = _run(["components", path, "--connectivity", conn], capsys)
        assert code == 0, err
        counts[conn] = int(stdout.split(": ", 1)[1].split()[0])
        ref = ndimage.label(m, structure=ndimage.generate_binary_structure(3, {6: 1, 18: 2, 26: 3}[conn]))[1]
        assert counts[conn] == ref
    assert counts == {6: 2, 18: 2, 26: 1}


def test_components_bad_input(tmp_path, capsys):
    empty = _save(tmp_path / "empty.nii.gz", np.zeros((4, 4, 4), np.uint8))
    code, _, err = _run(["components", empty], capsys)
    assert code == 2 and "empty" in err
    nonbin = _save(tmp_path / "nonbin.nii.gz", np.full((4, 4, 4), 3, np.uint8))
    code, _, err = _run(["components", nonbin], capsys)
    assert code == 2 and "binary" in err
    code, _, err = _run(["components", tmp_path / "missing.nii.gz"], capsys)
    assert code == 2 and "no such file" in err
    code, _, err = _run(["components", DATA / "vessels_mask.nii.gz", "--sigma", "1"], capsys)
    assert code == 2 and "too small" in err
    code, _, err = _run(["components", DATA / "vessels_mask.nii.gz", "--connectivity", "7"], capsys)
    assert code == 2


# -------------------------------------------------------------------- ttest
@pytest.fixture
def study(tmp_path):
    """5 + 5 subjects on a 3D mask; group A has an effect in a small block."""
    rng = np.random.default_rng(SEED)
    shape = (12, 11, 6)
    mask = np.zeros(shape, np.uint8)
    mask[1:11, 1:10, 1:5] = 1
    mask[6:, 6:, :] = 0
    effect = np.zeros(shape, bool)
    effect[2:5, 2:5, 1:4] = True
    paths = {"A": [], "B": []}
    for g in ("A", "B"):
        for i in range(5):
            d = rng.standard_normal(shape)
            if g == "A":
                d[effect] += 3.0
            d[mask == 0] = 0.0
            paths[g].append(_save(tmp_path / f"{g.lower()}{i}.nii.gz", d.astype(np.float32)))
    _save(tmp_path / "mask.nii.gz", mask)
    (tmp_path / "out").mkdir()
    return tmp_path, paths, mask.astype(bool), effect


def _ttest_args(tmp_path, paths, *extra, prefix="out/g"):
    return (
        ["ttest", "--a", *paths["A"], "--b", *paths["B"], "--mask", tmp_path / "mask.nii.gz"]
        + list(extra)
        + ["-o", tmp_path / prefix]
    )


@pytest.mark.parametrize("method", ["spectral", "exact"])
def test_ttest_writes_the_four_maps(study, capsys, method):
    tmp_path, paths, mask, effect = study
    argv = _ttest_args(tmp_path, paths, "--fwhm", "3", "--n-perm", "199", "--seed", "4", "--method", method)
    code, stdout, err = _run(argv, capsys)
    assert code == 0, err
    assert _files(tmp_path / "out") == ["g_p.nii.gz", "g_pfdr.nii.gz", "g_pfwer.nii.gz", "g_t.nii.gz"]
    maps = {}
    for key in ("t", "p", "pfwer", "pfdr"):
        img = nib.load(str(tmp_path / "out" / f"g_{key}.nii.gz"))
        assert img.get_data_dtype() == np.float32
        np.testing.assert_allclose(img.affine, _affine())
        assert int(img.header["sform_code"]) == 1
        data = np.asanyarray(img.dataobj)
        assert np.all(np.isnan(data[~mask])) and np.all(np.isfinite(data[mask]))
        maps[key] = data
    # the t-map is the two-sample t of the smoothed subjects
    # --fwhm 3 is the effective FWHM on this grid: the calibrated domain (a conductivity) and sigma
    domain, bw = domain_bandwidth(hksmooth.Domain.from_mask(mask, affine=_affine()), fwhm=3.0)
    sigma = bw.sigma
    vals = np.column_stack([domain.from_volume(np.asanyarray(nib.load(str(p)).dataobj)) for p in paths["A"] + paths["B"]])
    basis = hksmooth.compute_eigenbasis(domain, domain.n_points)
    sm = hksmooth.heat_kernel_smooth(vals, basis, sigma)
    t_ref, df = two_sample_t(sm[:, :5].T, sm[:, 5:].T)
    np.testing.assert_allclose(maps["t"][mask], t_ref, rtol=1e-4, atol=1e-4)
    assert f"df {df}" in stdout and "significant voxels" in stdout
    # the effect is found, corrected
    assert np.nanmin(maps["pfwer"][effect & mask]) <= 0.05
    assert np.all((maps["pfwer"][mask] >= 1 / 200 - 1e-7) & (maps["pfwer"][mask] <= 1))
    assert np.all(maps["pfwer"][mask] >= maps["p"][mask] - 1e-7)


def test_ttest_surface_per_vertex(tmp_path, capsys, icosphere):
    import pyvista

    v, f = icosphere(10.0, 2)
    mesh = pyvista.PolyData(v, np.column_stack([np.full(len(f), 3), f]).ravel())
    mesh.save(str(tmp_path / "sphere.vtk"))
    rng = np.random.default_rng(SEED + 1)
    files = {"A": [], "B": []}
    for g in ("A", "B"):
        for i in range(4):
            d = rng.standard_normal(len(v)) + (2.5 * (v[:, 2] > 6) if g == "A" else 0)
            p = tmp_path / f"{g}{i}.npy"
            np.save(p, d)
            files[g].append(p)
    argv = ["ttest", "--surface", tmp_path / "sphere.vtk", "--a", *files["A"], "--b", *files["B"],
            "--fwhm", "3", "--n-perm", "99", "-o", tmp_path / "res", "--suffix", ".npy"]
    code, stdout, err = _run(argv, capsys)
    assert code == 0, err
    t = np.load(tmp_path / "res_t.npy")
    pfwer = np.load(tmp_path / "res_pfwer.npy")
    assert t.shape == (len(v),) and pfwer.shape == (len(v),)
    assert t[v[:, 2] > 8].mean() > 3 and "vertices" in stdout
    # default format: GIfTI func with the t-test intent
    code, _, err = _run(argv[:-2], capsys)
    assert code == 0, err
    g = nib.load(str(tmp_path / "res_t.func.gii"))
    np.testing.assert_allclose(g.darrays[0].data, t, rtol=1e-5, atol=1e-5)
    # wrong data length
    np.save(tmp_path / "short.npy", np.zeros(len(v) - 1))
    bad = argv[:5] + [tmp_path / "short.npy"] + argv[6:]
    code, _, err = _run(bad + ["--force"], capsys)
    assert code == 2 and "short.npy" in err


@pytest.mark.parametrize("method", ["exact", "spectral"])
def test_ttest_identical_subjects_gives_t_zero_and_p_one(tmp_path, capsys, method):
    """Issue 24 item 8: sixteen byte-identical files (5 + 11) have zero variance everywhere:
    t 0 and every p 1 (the old code found 51 significant voxels, peak t -9.3)."""
    rng = np.random.default_rng(SEED + 5)
    shape = (12, 11, 6)
    mask = np.zeros(shape, np.uint8)
    mask[1:11, 1:10, 1:5] = 1
    d = (rng.standard_normal(shape) * 0.3 + 1.0).astype(np.float32)
    d[mask == 0] = 0
    _save(tmp_path / "mask.nii.gz", mask)
    files = [_save(tmp_path / f"s{i}.nii.gz", d) for i in range(16)]
    (tmp_path / "out").mkdir()
    argv = _ttest_args(tmp_path, {"A": files[:5], "B": files[5:]}, "--fwhm", "4", "--n-perm", "99",
                       "--method", method)
    code, stdout, err = _run(argv, capsys)
    assert code == 0, err
    inside = mask.astype(bool)
    maps = {k: np.asanyarray(nib.load(str(tmp_path / "out" / f"g_{k}.nii.gz")).dataobj)[inside]
            for k in ("t", "p", "pfwer", "pfdr")}
    assert np.all(maps["t"] == 0)
    for k in ("p", "pfwer", "pfdr"):
        assert np.all(maps[k] == 1), k
    assert "0 significant voxels" in stdout


def _bad_run(study, capsys, argv):
    tmp_path = study[0]
    code, stdout, err = _run(argv, capsys)
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1
    assert _files(tmp_path / "out") == []
    return err


def test_ttest_different_shape(study, capsys):
    tmp_path, paths, mask, _ = study
    _save(tmp_path / "small.nii.gz", np.zeros((12, 11, 5), np.float32))
    paths["B"][1] = tmp_path / "small.nii.gz"
    err = _bad_run(study, capsys, _ttest_args(tmp_path, paths, "--sigma", "1"))
    assert "small.nii.gz" in err and "shape" in err


def test_ttest_different_affine(study, capsys):
    tmp_path, paths, mask, _ = study
    data = np.asanyarray(nib.load(str(paths["A"][0])).dataobj)
    _save(tmp_path / "moved.nii.gz", data, affine=_affine(origin=(0.0, 0.0, 0.0)))
    paths["A"][0] = tmp_path / "moved.nii.gz"
    err = _bad_run(study, capsys, _ttest_args(tmp_path, paths, "--sigma", "1"))
    assert "moved.nii.gz" in err and "affine" in err


def test_ttest_group_with_one_subject(study, capsys):
    tmp_path, paths, _, _ = study
    paths["A"] = paths["A"][:1]
    err = _bad_run(study, capsys, _ttest_args(tmp_path, paths, "--sigma", "1"))
    assert "group A has 1 subject" in err and "at least 2" in err


def test_ttest_n_perm_below_one(study, capsys):
    tmp_path, paths, _, _ = study
    err = _bad_run(study, capsys, _ttest_args(tmp_path, paths, "--sigma", "1", "--n-perm", "0"))
    assert "--n-perm" in err and "at least 1" in err


def test_ttest_nan_inside_mask(study, capsys):
    tmp_path, paths, mask, _ = study
    data = np.asanyarray(nib.load(str(paths["B"][2])).dataobj).copy()
    data[np.argwhere(mask)[5][0], np.argwhere(mask)[5][1], np.argwhere(mask)[5][2]] = np.nan
    _save(tmp_path / "nan.nii.gz", data)
    paths["B"][2] = tmp_path / "nan.nii.gz"
    err = _bad_run(study, capsys, _ttest_args(tmp_path, paths, "--sigma", "1"))
    assert "nan.nii.gz" in err and "NaN" in err


def test_ttest_nan_outside_mask_is_fine(study, capsys):
    tmp_path, paths, mask, _ = study
    data = np.asanyarray(nib.load(str(paths["B"][2])).dataobj).copy()
    data[~mask] = np.nan
    _save(tmp_path / "nanout.nii.gz", data)
    paths["B"][2] = tmp_path / "nanout.nii.gz"
    code, _, err = _run(_ttest_args(tmp_path, paths, "--sigma", "1", "--n-perm", "9"), capsys)
    assert code == 0, err


def test_ttest_other_bad_usage(study, capsys):
    tmp_path, paths, _, _ = study
    # the same file twice
    dup = {"A": paths["A"], "B": [paths["A"][0]] + paths["B"][1:]}
    err = _bad_run(study, capsys, _ttest_args(tmp_path, dup, "--sigma", "1"))
    assert "given twice" in err
    # no bandwidth
    _bad_run(study, capsys, _ttest_args(tmp_path, paths))
    # a 4D subject with several volumes
    _save(tmp_path / "four.nii.gz", np.zeros((12, 11, 6, 2), np.float32))
    four = {"A": [tmp_path / "four.nii.gz"] + paths["A"][1:], "B": paths["B"]}
    err = _bad_run(study, capsys, _ttest_args(tmp_path, four, "--sigma", "1"))
    assert "4D" in err
    # existing outputs are kept unless --force
    code, _, err = _run(_ttest_args(tmp_path, paths, "--sigma", "1", "--n-perm", "9"), capsys)
    assert code == 0, err
    before = (tmp_path / "out" / "g_t.nii.gz").read_bytes()
    code, _, err = _run(_ttest_args(tmp_path, paths, "--sigma", "2", "--n-perm", "9"), capsys)
    assert code == 2 and "already exists" in err
    assert (tmp_path / "out" / "g_t.nii.gz").read_bytes() == before
    code, _, err = _run(_ttest_args(tmp_path, paths, "--sigma", "2", "--n-perm", "9", "--force"), capsys)
    assert code == 0, err
