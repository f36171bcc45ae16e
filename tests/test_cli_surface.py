"""In-process tests of ``hksmooth surface`` and ``hksmooth hks`` (``main([...])``)."""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest

import hksmooth
from hksmooth.io import load_surface, load_vertex_data, save_surface, save_vertex_data
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import list_files as _files
from clihelpers import run_cli as _run

RNG_SEED = 20261212


@pytest.fixture
def surface(tmp_path, icosphere):
    """Radius-10 icosphere (642 vertices) as GIfTI, with a noisy per-vertex signal."""
    v, f = icosphere(10.0, 3)
    rng = np.random.default_rng(RNG_SEED)
    signal = np.sin(v[:, 0] / 3.0) + 0.5 * rng.standard_normal(len(v))
    mesh = save_surface(tmp_path / "lh.sphere.surf.gii", v, f)
    data = save_vertex_data(tmp_path / "lh.signal.func.gii", signal, names=["signal"])
    return mesh, data, v, f, signal.astype(np.float32).astype(float)


# ------------------------------------------------------------------ success
def test_smooth_gifti_data_spectral_equals_the_library(surface, tmp_path, capsys):
    mesh, data, v, f, signal = surface
    out = tmp_path / "out.func.gii"
    code, stdout, err = _run(["surface", mesh, "--data", data, "--sigma", "4", "--method", "spectral", "-o", out], capsys)
    assert code == 0, err
    assert stdout.strip() == str(out)
    img = nib.load(str(out))
    (darray,) = img.darrays
    assert darray.data.dtype == np.float32 and darray.meta["Name"] == "signal"
    for key, value in (("sigma", "4"), ("bc", "neumann"), ("method", "spectral"), ("laplacian", "robust"),
                       ("operator", "robust+lumped"), ("monotone", "True")):
        assert img.meta[key] == value
    dom = hksmooth.Domain.from_mesh(*load_surface(mesh))
    basis = hksmooth.compute_eigenbasis(dom, None, sigma=4.0, tol=1e-6)
    ref = hksmooth.heat_kernel_smooth(signal, basis, 4.0)
    np.testing.assert_allclose(darray.data, ref, rtol=1e-5, atol=1e-5)
    assert int(img.meta["n_eigs"]) == basis.n_eigs


def test_methods_agree_and_auto_picks_exact_for_small_sigma(surface, tmp_path, capsys):
    mesh, _, v, f, _ = surface
    data = save_vertex_data(tmp_path / "smooth.npy", np.sin(v[:, 0] / 3.0))
    results = {}
    for method in ("spectral", "exact", "auto"):
        out = tmp_path / f"{method}.npy"
        # sigma = 2 needs all 642 modes (a dense solve, more than half the unknowns): auto runs the exact method
        code, _, err = _run(["surface", mesh, "--data", data, "--sigma", "2", "--method", method, "-o", out,
                             "--tol", "1e-8", "-v"], capsys)
        assert code == 0, err
        results[method] = np.load(out)
        if method == "auto":
            assert "exact smoothing (estimated exact" in err
        assert "robust+lumped operators, monotone" in err  # the same operators for every method
    # one heat equation: the two methods agree to their tolerances (mass norm), no O(h^2) gap
    M = hksmooth.Domain.from_mesh(v, f).mass()
    diff = results["spectral"] - results["exact"]
    ref = results["spectral"]
    assert np.sqrt(diff @ (M @ diff)) <= 1e-6 * np.sqrt(ref @ (M @ ref))
    np.testing.assert_array_equal(results["auto"], results["exact"])


def test_default_output_name_and_fwhm(surface, tmp_path, capsys, monkeypatch):
    """Issue 12 item 16: without -o the output goes to the current directory, not beside the data
    (which may be an installed package's data folder)."""
    mesh, data, v, _, signal = surface
    package_data = tmp_path / "site-packages" / "somepkg" / "data"
    package_data.mkdir(parents=True)
    data = save_vertex_data(package_data / "lh.signal.func.gii", signal, names=["signal"])
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    code, stdout, err = _run(["surface", mesh, "--data", data, "--fwhm", "6"], capsys)
    assert code == 0, err
    expected = work / "lh.signal_hksmooth-fwhm6.func.gii"
    assert stdout.strip() == expected.name and expected.exists()
    assert _files(package_data) == ["lh.signal.func.gii"]  # nothing written beside the data
    assert "current directory" in _run(["surface", "--help"], capsys)[1]
    sigma = nib.load(str(expected)).meta["sigma"]
    assert float(sigma) == pytest.approx(hksmooth.fwhm_to_sigma(6.0), rel=1e-9)


def test_coordinate_smoothing_writes_a_smoothed_mesh(tmp_path, icosphere, capsys):
    v, f = icosphere(10.0, 3)
    rng = np.random.default_rng(RNG_SEED)
    noisy = v * (1.0 + 0.05 * rng.standard_normal((len(v), 1)))
    mesh = save_surface(tmp_path / "noisy.vtk", noisy, f)
    code, stdout, err = _run(["surface", mesh, "--data", "coords", "--sigma", "1", "--method", "spectral"], capsys)
    assert code == 0, err
    out = tmp_path / "noisy_hksmooth-sigma1.vtk"  # the current directory (in_tmp_cwd)
    assert stdout.strip() == out.name
    smooth, f2 = load_surface(out)
    np.testing.assert_array_equal(f2, f)

    def roughness(x):
        r = np.linalg.norm(x - x.mean(axis=0), axis=1)
        return np.std(r) / np.mean(r)

    assert roughness(smooth) < 0.5 * roughness(noisy)
    # Neumann smoothing conserves the mass-weighted centroid
    A = hksmooth.Domain.from_mesh(noisy, f).operators().mass
    np.testing.assert_allclose(np.sum(A @ smooth, axis=0), np.sum(A @ noisy, axis=0), atol=1e-3)
    # other surface formats, and the robust operator
    for name in ("s.surf.gii", "s.ply", "lh.smooth"):
        code, _, err = _run(["surface", mesh, "--data", "coords", "--sigma", "1", "--laplacian", "robust", "-o", tmp_path / name], capsys)
        assert code == 0, err
        assert load_surface(tmp_path / name)[0].shape == v.shape


def test_dirichlet_on_an_open_surface_and_on_a_closed_one(surface, tmp_path, rectangle_mesh, capsys):
    v, f = rectangle_mesh(10.0, 6.0, 20, 12)
    mesh = save_surface(tmp_path / "rect.vtk", v, f)
    data = save_vertex_data(tmp_path / "ones.npy", np.ones(len(v)))
    for method in ("spectral", "exact"):
        out = tmp_path / f"dir_{method}.func.gii"
        code, _, err = _run(["surface", mesh, "--data", data, "--sigma", "1", "--bc", "dirichlet", "--method", method, "-o", out], capsys)
        assert code == 0, err
        img = nib.load(str(out))
        assert img.meta["bc"] == "dirichlet"
        got = img.darrays[0].data
        boundary = hksmooth.Domain.from_mesh(v, f).boundary
        np.testing.assert_array_equal(got[boundary], 0.0)  # boundary values eliminated
        assert 0.5 < got[~boundary].max() <= 1.0 + 1e-6  # heat leaks out through the boundary
    # a closed surface has no boundary: Dirichlet is Neumann, and the output says so
    sphere, sdata, *_ = surface
    code, _, err = _run(["surface", sphere, "--data", sdata, "--sigma", "1", "--bc", "dirichlet", "--method", "spectral", "-o", tmp_path / "c.func.gii"], capsys)
    assert code == 0 and "no boundary" in err and err.count("no boundary") == 1
    assert nib.load(str(tmp_path / "c.func.gii")).meta["bc"] == "neumann"
    code, _, err = _run(["surface", sphere, "--data", sdata, "--sigma", "1", "--method", "exact", "--n-eigs", "10"], capsys)
    assert code == 2 and "n_eigs applies to the spectral method" in err


def test_repair_removes_bad_elements_and_keeps_the_vertex_count(tmp_path, icosphere, capsys):
    v, f = icosphere(10.0, 2)
    v_bad = np.vstack([v, [[99.0, 99, 99]]])
    f_bad = np.vstack([f, [[0, 0, 1]], f[5]])
    mesh = save_surface(tmp_path / "bad.vtk", v_bad, f_bad)
    data = save_vertex_data(tmp_path / "d.npy", np.arange(len(v_bad), dtype=float))
    code, _, err = _run(["surface", mesh, "--data", data, "--sigma", "2", "-o", tmp_path / "o.npy"], capsys)
    assert code == 2 and "faces repeat a vertex" in err and "--repair" in err
    assert not (tmp_path / "o.npy").exists()
    code, _, err = _run(["surface", mesh, "--data", data, "--sigma", "2", "-o", tmp_path / "o.npy", "--repair"], capsys)
    assert code == 0, err
    assert "removed 1 unreferenced vertices, 1 degenerate faces and 1 duplicate faces" in err
    out = np.load(tmp_path / "o.npy")
    assert out.shape == (len(v_bad),) and np.isnan(out[-1]) and np.all(np.isfinite(out[:-1]))


def test_hks_command(surface, tmp_path, capsys):
    mesh, _, v, f, _ = surface
    out = tmp_path / "hks.func.gii"
    code, stdout, err = _run(["hks", mesh, "--times", "1", "4", "16", "--n-eigs", "50", "-o", out], capsys)
    assert code == 0, err
    got = load_vertex_data(out)
    assert got.values.shape == (len(v), 3) and got.names == ("t=1", "t=4", "t=16")
    basis = hksmooth.compute_eigenbasis(hksmooth.Domain.from_mesh(v.astype(np.float32).astype(float), f), 50)
    np.testing.assert_allclose(got.values, hksmooth.hks(basis, [1.0, 4.0, 16.0]), rtol=1e-4)
    assert nib.load(str(out)).meta["quantity"] == "heat kernel signature"
    code, _, err = _run(["hks", mesh, "--n-times", "8", "--n-eigs", "40", "--scaled", "-o", tmp_path / "s.csv"], capsys)
    assert code == 0, err
    scaled = load_vertex_data(tmp_path / "s.csv").values
    assert scaled.shape == (len(v), 8)
    area = hksmooth.Domain.from_mesh(v, f).measure
    np.testing.assert_allclose(scaled, 1.0 / area, rtol=0.05)  # a sphere: constant, integrates to 1
    code, _, err = _run(["hks", mesh, "-o", tmp_path / "h.xyz"], capsys)
    assert code == 2 and "unknown per-vertex format" in err


# ------------------------------------------------------------------- errors
def _assert_refused(code, err, tmp_path, before, *needles):
    assert code == 2, err
    assert err.startswith("hksmooth") and err.count("\n") == 1, err
    for needle in needles:
        assert needle in err, err
    assert _files(tmp_path) == before, "something was written"


def test_data_length_mismatch(surface, tmp_path, capsys):
    mesh, *_ = surface
    short = save_vertex_data(tmp_path / "short.npy", np.ones(641))
    before = _files(tmp_path)
    code, _, err = _run(["surface", mesh, "--data", short, "--sigma", "1", "-o", tmp_path / "o.npy"], capsys)
    _assert_refused(code, err, tmp_path, before, "641 values per signal", "642 vertices", str(mesh))


def test_wrong_gifti_intents(surface, tmp_path, capsys):
    mesh, data, *_ = surface
    before = _files(tmp_path)
    code, _, err = _run(["surface", data, "--data", data, "--sigma", "1"], capsys)
    _assert_refused(code, err, tmp_path, before, "NIFTI_INTENT_POINTSET", "--data")
    code, _, err = _run(["surface", mesh, "--data", mesh, "--sigma", "1", "-o", tmp_path / "o.npy"], capsys)
    _assert_refused(code, err, tmp_path, before, "intent NIFTI_INTENT_POINTSET", "not per-vertex data")


def test_non_manifold_mesh(tmp_path, icosphere, capsys):
    v, f = icosphere(1.0, 1)
    # a third face on the edge of faces 0 and its neighbour, through a new apex
    i, j = f[0][:2]
    v2 = np.vstack([v, [[3.0, 3.0, 3.0]]])
    f2 = np.vstack([f, [[i, j, len(v)]]])
    mesh = save_surface(tmp_path / "nm.vtk", v2, f2)
    before = _files(tmp_path)
    code, _, err = _run(["surface", mesh, "--data", "coords", "--sigma", "1", "-o", tmp_path / "o.vtk"], capsys)
    _assert_refused(code, err, tmp_path, before, f"mesh {mesh}", "1 non-manifold edges", f"edge ({min(i, j)}, {max(i, j)})")


def test_nan_data(surface, tmp_path, capsys):
    mesh, _, v, _, signal = surface
    bad = signal.copy()
    bad[17] = np.nan
    data = save_vertex_data(tmp_path / "nan.csv", bad)
    before = _files(tmp_path)
    code, _, err = _run(["surface", mesh, "--data", data, "--sigma", "1", "-o", tmp_path / "o.csv"], capsys)
    _assert_refused(code, err, tmp_path, before, "NaN", "first: vertex 17")


def test_overwrite_rules(surface, tmp_path, capsys):
    mesh, data, *_ = surface
    out = tmp_path / "o.npy"
    out.write_bytes(b"precious")
    before = _files(tmp_path)
    code, _, err = _run(["surface", mesh, "--data", data, "--sigma", "1", "-o", out], capsys)
    _assert_refused(code, err, tmp_path, before, "already exists", "--force")
    assert out.read_bytes() == b"precious"
    code, _, err = _run(["surface", mesh, "--data", data, "--sigma", "1", "-o", out, "--force"], capsys)
    assert code == 0, err
    assert np.load(out).shape == (642,)
    code, _, err = _run(["surface", mesh, "--data", data, "--sigma", "1", "-o", data, "--force"], capsys)
    assert code == 2 and "is the input file" in err


def test_usage_errors(surface, tmp_path, capsys):
    mesh, data, *_ = surface
    before = _files(tmp_path)
    for argv, needle in (
        ([mesh, "--data", data, "--sigma", "-1"], "positive"),
        ([mesh, "--data", data], "--sigma"),
        ([mesh, "--sigma", "1"], "--data"),
        ([mesh, "--data", data, "--sigma", "1", "--fwhm", "2"], "not allowed"),
        ([mesh, "--data", data, "--sigma", "1", "-o", tmp_path / "o.nii"], "unknown per-vertex format"),
        ([mesh, "--data", "coords", "--sigma", "1", "-o", tmp_path / "o.npy"], "writes a surface"),
        ([mesh, "--data", "coords", "--sigma", "1", "--bc", "dirichlet"], "needs --bc neumann"),
        ([mesh, "--data", data, "--sigma", "1", "--laplacian", "fem"], "invalid choice"),
        ([tmp_path / "missing.gii", "--data", data, "--sigma", "1"], "no such file"),
    ):
        code, _, err = _run(["surface", *argv], capsys)
        assert code == 2, (argv, err)
        assert needle in err, (argv, err)
    assert _files(tmp_path) == before


# --------------------------------------------------------------- real data
def test_fsaverage5_thickness_is_smoothed(tmp_path, capsys):
    pytest.importorskip("nilearn")
    from nilearn import datasets

    fs = datasets.fetch_surf_fsaverage("fsaverage5")  # bundled with nilearn: no download
    out = tmp_path / "thick_fwhm10.func.gii"
    code, stdout, err = _run(["surface", fs["white_left"], "--data", fs["thick_left"], "--fwhm", "10", "-o", out], capsys)
    assert code == 0, err
    smoothed = load_vertex_data(out).values
    v, f = load_surface(fs["white_left"])
    raw = load_vertex_data(fs["thick_left"]).values
    dom = hksmooth.Domain.from_mesh(v, f)
    w = dom.point_masses
    assert smoothed.shape == (10242,) and np.all(np.isfinite(smoothed))
    # Neumann smoothing conserves the area-weighted mean and reduces the variance
    assert np.sum(w * smoothed) == pytest.approx(np.sum(w * raw), rel=1e-4)
    C = dom.operators().stiffness
    assert smoothed @ (C @ smoothed) < 0.5 * (raw @ (C @ raw))  # roughness (Dirichlet energy): 0.24 measured
    assert np.std(smoothed) < np.std(raw)
    assert nib.load(str(out)).meta["method"].startswith("exact")


def test_one_signal_formats_are_checked_before_the_eigen_solve(surface, tmp_path, capsys, monkeypatch):
    """``hks -o lh.*`` with several times (and several data columns to lh.*) is refused before any solve."""
    import hksmooth.solvers.eigen as eigen

    mesh, _, v, f, _ = surface

    def no_solve(*a, **k):
        raise AssertionError("the eigen-solver ran before the output was checked")

    monkeypatch.setattr(eigen, "_solve_dense", no_solve)
    monkeypatch.setattr(eigen, "_solve_sparse", no_solve)
    code, _, err = _run(["hks", mesh, "--n-times", "8", "-o", tmp_path / "lh.hks"], capsys)
    assert code == 2 and "holds one signal, got 8" in err and len(err.strip().splitlines()) == 1
    two = save_vertex_data(tmp_path / "two.npy", np.column_stack([v[:, 0], v[:, 1]]))
    code, _, err = _run(["surface", mesh, "--data", two, "--sigma", "1", "--method", "spectral",
                         "-o", tmp_path / "lh.out"], capsys)
    assert code == 2 and "holds one signal, got 2" in err
    assert not (tmp_path / "lh.hks").exists() and not (tmp_path / "lh.out").exists()
