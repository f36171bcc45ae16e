"""On-disk eigenbasis cache: hits return the same basis, keys separate requests."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)

import hksmooth as hk
import hksmooth.solvers.eigen as eigen


@pytest.fixture
def domain():
    m = np.ones((14, 11), bool)
    m[7:, :5] = False
    return hk.Domain.from_mask(m, spacing=(0.1, 0.12))


def _entries(root):
    return sorted((root / "eigen").glob("*.npz")) if (root / "eigen").exists() else []


def test_cache_hit_returns_the_same_basis_without_solving(domain, tmp_path, monkeypatch):
    first = hk.compute_eigenbasis(domain, 12, bc="dirichlet", cache=True, cache_dir=tmp_path)
    assert len(_entries(tmp_path)) == 1

    def no_solve(*args, **kwargs):
        raise AssertionError("the eigen-solver ran on a cache hit")

    monkeypatch.setattr(eigen, "_solve_dense", no_solve)
    monkeypatch.setattr(eigen, "_solve_sparse", no_solve)
    again = hk.compute_eigenbasis(domain, 12, bc="dirichlet", cache=True, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.eigenvalues, first.eigenvalues)
    np.testing.assert_array_equal(again.eigenfunctions, first.eigenfunctions)
    np.testing.assert_array_equal(again.residuals, first.residuals)
    assert again.bc == "dirichlet" and again.complete == first.complete and again.domain is domain
    # a different request, boundary condition or domain is a different entry
    monkeypatch.undo()
    hk.compute_eigenbasis(domain, 13, bc="dirichlet", cache=True, cache_dir=tmp_path)
    hk.compute_eigenbasis(domain, 12, bc="neumann", cache=True, cache_dir=tmp_path)
    hk.compute_eigenbasis(domain, None, sigma=0.05, tol=1e-3, cache=True, cache_dir=tmp_path)
    other = hk.Domain.from_mask(domain.grid.mask, spacing=(0.1, 0.13))
    hk.compute_eigenbasis(other, 12, bc="dirichlet", cache=True, cache_dir=tmp_path)
    assert len(_entries(tmp_path)) == 5


def test_cache_is_off_by_default_and_follows_the_environment(domain, tmp_path, monkeypatch):
    monkeypatch.setenv("HKSMOOTH_CACHE_DIR", str(tmp_path / "env"))
    hk.compute_eigenbasis(domain, 6)
    assert _entries(tmp_path / "env") == []
    hk.compute_eigenbasis(domain, 6, cache=True)
    assert len(_entries(tmp_path / "env")) == 1


def test_corrupt_entry_is_ignored_and_rewritten(domain, tmp_path, caplog):
    ref = hk.compute_eigenbasis(domain, 8, cache=True, cache_dir=tmp_path)
    (path,) = _entries(tmp_path)
    path.write_bytes(b"not an npz file")
    with caplog.at_level(logging.WARNING, logger="hksmooth"):
        again = hk.compute_eigenbasis(domain, 8, cache=True, cache_dir=tmp_path)
    assert "ignoring unreadable eigenbasis cache" in caplog.text
    np.testing.assert_allclose(again.eigenvalues, ref.eigenvalues, rtol=1e-12)
    assert path.read_bytes()[:2] == b"PK"  # rewritten as an npz (zip) file


def test_surface_and_hks_cli_reuse_the_cached_basis(tmp_path, icosphere, capsys, monkeypatch):
    from hksmooth.io import save_surface, save_vertex_data
    from hksmooth_cli.main import main

    v, f = icosphere(10.0, 2)
    mesh = save_surface(tmp_path / "s.vtk", v, f)
    data = save_vertex_data(tmp_path / "d.npy", np.sin(v[:, 0]))
    cache = tmp_path / "cache"
    args = ["surface", str(mesh), "--data", str(data), "--sigma", "5", "--method", "spectral",
            "--cache-basis", "--cache-dir", str(cache)]
    assert main(args + ["-o", str(tmp_path / "a.npy")]) == 0
    assert len(_entries(cache)) == 1
    hks_args = ["hks", str(mesh), "--n-eigs", "20", "--cache-basis", "--cache-dir", str(cache)]
    assert main(hks_args + ["-o", str(tmp_path / "h1.npy")]) == 0
    assert len(_entries(cache)) == 2

    def no_solve(*a, **k):
        raise AssertionError("the eigen-solver ran on a cache hit")

    monkeypatch.setattr(eigen, "_solve_dense", no_solve)
    monkeypatch.setattr(eigen, "_solve_sparse", no_solve)
    assert main(args + ["-o", str(tmp_path / "b.npy")]) == 0
    assert main(hks_args + ["-o", str(tmp_path / "h2.npy")]) == 0
    capsys.readouterr()
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), np.load(tmp_path / "b.npy"))
    np.testing.assert_array_equal(np.load(tmp_path / "h1.npy"), np.load(tmp_path / "h2.npy"))


def test_volume_cli_reuses_the_cached_basis(tmp_path, capsys, monkeypatch):
    import nibabel as nib

    from hksmooth_cli.main import main

    m = np.zeros((12, 10, 6), bool)
    m[1:10, 1:8, 1:5] = True
    data = np.where(m, 2.0 + np.random.default_rng(1).standard_normal(m.shape), 0.0).astype(np.float32)
    img = tmp_path / "v.nii.gz"
    nib.Nifti1Image(data, np.diag([1.0, 1.2, 1.5, 1.0])).to_filename(str(img))
    cache = tmp_path / "cache"
    args = [str(img), "--sigma", "1", "--method", "spectral", "--cache-basis", "--cache-dir", str(cache)]
    assert main(args + ["-o", str(tmp_path / "a.nii.gz")]) == 0
    assert len(_entries(cache)) == 1

    def no_solve(*a, **k):
        raise AssertionError("the eigen-solver ran on a cache hit")

    monkeypatch.setattr(eigen, "_solve_dense", no_solve)
    monkeypatch.setattr(eigen, "_solve_sparse", no_solve)
    assert main(args + ["-o", str(tmp_path / "b.nii.gz")]) == 0
    a = np.asanyarray(nib.load(str(tmp_path / "a.nii.gz")).dataobj)
    b = np.asanyarray(nib.load(str(tmp_path / "b.nii.gz")).dataobj)
    np.testing.assert_array_equal(a, b)
    # --cache-dir alone (no tet domain, no --cache-basis) is still refused
    assert main([str(img), "--sigma", "1", "--cache-dir", str(cache), "-o", str(tmp_path / "c.nii.gz")]) == 2
    assert "--cache-dir needs --domain tet or --cache-basis" in capsys.readouterr().err


def _craft(path, **changes):
    """Rewrite a cache entry with some arrays changed (None removes one), keeping its key."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {name: np.array(z[name]) for name in z.files}
    for name, value in changes.items():
        if value is None:
            arrays.pop(name)
        else:
            arrays[name] = value
    np.savez(path, **arrays)


@pytest.mark.parametrize("change, why", [
    (lambda z: {"residuals": None}, "no 'residuals' array"),
    (lambda z: {"eigenfunctions": np.full_like(z["eigenfunctions"], np.nan)}, "non-finite values"),
    (lambda z: {"eigenfunctions": z["eigenfunctions"].astype(np.float16)}, "float16"),
    (lambda z: {"eigenfunctions": 1.01 * z["eigenfunctions"]}, "not mass-orthonormal"),
    (lambda z: {"eigenvalues": z["eigenvalues"][::-1].copy()}, "not ascending"),
    (lambda z: {"eigenfunctions": z["eigenfunctions"][:-1]}, "wrong shapes"),
])
def test_a_crafted_entry_with_the_right_key_is_discarded_and_recomputed(domain, tmp_path, caplog, change, why):
    """A matching key is not trust: shapes, dtypes, finiteness and orthonormality are checked on read."""
    ref = hk.compute_eigenbasis(domain, 8, cache=True, cache_dir=tmp_path)
    (path,) = _entries(tmp_path)
    with np.load(path) as z:
        _craft(path, **change(z))
    with caplog.at_level(logging.WARNING, logger="hksmooth"):
        again = hk.compute_eigenbasis(domain, 8, cache=True, cache_dir=tmp_path)
    assert "ignoring eigenbasis cache file" in caplog.text and why in caplog.text
    np.testing.assert_allclose(again.eigenvalues, ref.eigenvalues, rtol=1e-12)
    assert np.all(np.isfinite(again.eigenfunctions)) and again.eigenfunctions.dtype == np.float64
    smoothed = hk.heat_kernel_smooth(np.ones(domain.n_points), again, 0.1)
    np.testing.assert_allclose(smoothed, 1.0, rtol=1e-10)
