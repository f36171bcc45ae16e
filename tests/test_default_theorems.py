"""Chung and Wang's positivity, maximum principle and L1 contraction with every default left alone.

``heat_kernel_smooth(x, domain, sigma)`` (method 'auto', tol 1e-6) on the
domain every constructor builds by default: the intrinsic-Delaunay surface
pair, the moment-matched tet pair and the voxel graph, each monotone (a
non-negative, diagonal-mass M-matrix pair), so that ``exp(-sigma A^-1 C)`` is
entrywise non-negative with unit row sums (Neumann) or row sums below one
(Dirichlet).  Then, for every sigma, including ones far below the squared
edge length where negative weights show most:

* Theorem 4.5 (positivity): a smoothed unit impulse is >= 0;
* Theorem 4.7 (maximum principle): a 0/1 indicator stays in [0, 1];
* Theorem 5.3 (L1 and L-infinity contraction, nested filtrations): the
  mass-weighted L1 norm and the sup norm of noise never grow, and decrease
  with sigma.

All at 1e-12 relative, which the methods' errors (below ``tol`` in the mass
norm, about 1e-6) do not explain away: the bounds hold because the
polynomial (Chebyshev) and the truncated expansion of a monotone pair keep
them to rounding here, and the FEM pairs on the same meshes break them by
percent (the contrast at the end, measured numbers in its docstring).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import hksmooth as hk

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

BOUND = 1e-12
FACTORS = (0.05, 0.3, 1.0, 10.0, 100.0)  # sigma in units of the squared mean edge length


def _mean_edge_squared(dom):
    if hasattr(dom, "faces"):
        v, f = dom.points, dom.faces
        e = v[f[:, [1, 2, 0]]] - v[f]
    elif hasattr(dom, "tets"):
        v, t = dom.points, dom.tets
        e = v[t[:, [1, 2, 3, 0]]] - v[t]
    else:  # voxels
        return float(np.mean(np.square(dom.grid.spacing)))
    return float(np.mean(np.sum(e * e, axis=-1)))


@pytest.fixture(scope="module")
def default_domains(tmp_path_factory):
    import nibabel as nib
    from sample_surfaces import hippocampus

    out = {}
    v, f, _ = hippocampus(nsub=4)  # 2,562 vertices with normal noise: obtuse triangles
    out["hippocampus-like surface"] = hk.Domain.from_mesh(v, f)
    keep = v[f].mean(axis=1)[:, 0] < 0.8  # cut open: a boundary for Dirichlet
    used = np.unique(f[keep])
    renumber = np.full(len(v), -1)
    renumber[used] = np.arange(used.size)
    out["open hippocampus-like surface"] = hk.Domain.from_mesh(v[used], renumber[f[keep]])
    try:
        from nilearn import datasets

        from hksmooth.io import load_surface

        out["fsaverage5 pial"] = hk.Domain.from_mesh(*load_surface(datasets.fetch_surf_fsaverage("fsaverage5")["pial_left"]))
    except ImportError:  # pragma: no cover - nilearn is a test extra
        pass
    img = nib.load(str(Path(__file__).resolve().parents[1] / "examples" / "data" / "vessels_mask.nii.gz"))
    mask = np.asanyarray(img.dataobj) > 0
    out["vessel tets"] = hk.Domain.from_mask_tetra(mask, affine=img.affine, num_threads=1,
                                                   cache_dir=tmp_path_factory.mktemp("tetcache"))
    rng = np.random.default_rng(0)
    blob = np.pad(rng.random((12, 11, 10)) < 0.7, 1)
    out["voxel blob, 26 neighbours"] = hk.Domain.from_mask(blob, spacing=(1.0, 1.2, 0.8), connectivity=26)
    return out


CASES = ["hippocampus-like surface", "open hippocampus-like surface", "fsaverage5 pial", "vessel tets",
         "voxel blob, 26 neighbours"]


def _bcs(dom):
    return ("neumann", "dirichlet") if dom.has_boundary else ("neumann",)


@pytest.mark.parametrize("name", CASES)
def test_every_default_pair_is_monotone(default_domains, name):
    if name not in default_domains:
        pytest.skip("nilearn is not installed")
    dom = default_domains[name]
    for bc in _bcs(dom):
        assert dom.is_monotone(bc)
        C, A = dom.operators(bc).reduced
        Cc = C.tocoo()
        assert Cc.data[Cc.row != Cc.col].max(initial=0.0) <= 0
        assert A.nnz == A.shape[0]  # a diagonal mass
    y, info = hk.heat_kernel_smooth(np.ones(dom.n_points), dom, _mean_edge_squared(dom), return_info=True)
    assert info.monotone is True and info.operator.endswith("+lumped")


@pytest.mark.parametrize("name", CASES)
def test_positivity_maximum_principle_and_l1_contraction_with_the_defaults(default_domains, name):
    if name not in default_domains:
        pytest.skip("nilearn is not installed")
    dom = default_domains[name]
    n = dom.n_points
    rng = np.random.default_rng(1)
    h2 = _mean_edge_squared(dom)
    impulses = np.zeros((n, 12))
    free = dom.operators(_bcs(dom)[-1]).free  # points a Dirichlet mesh eliminates stay 0: not there
    impulses[rng.choice(free, 12, replace=False), np.arange(12)] = 1.0
    p = dom.points
    indicator = (p[:, 0] > np.median(p[:, 0])).astype(float)
    noise = rng.standard_normal(n)
    m = dom.point_masses
    for bc in _bcs(dom):
        l1_prev, sup_prev = float(m @ np.abs(noise)), float(np.abs(noise).max())
        for factor in FACTORS:
            sigma = factor * h2
            Y, info = hk.heat_kernel_smooth(impulses, dom, sigma, bc=bc, return_info=True)
            peak = Y.max(axis=0)
            assert np.all(peak > 0)
            assert np.all(Y.min(axis=0) >= -BOUND * peak), (bc, factor, info.method, float((Y.min(0) / peak).min()))
            u = hk.heat_kernel_smooth(indicator, dom, sigma, bc=bc)
            assert u.min() >= -BOUND and u.max() <= 1.0 + BOUND, (bc, factor, u.min(), u.max())
            g = hk.heat_kernel_smooth(noise, dom, sigma, bc=bc)
            l1, sup = float(m @ np.abs(g)), float(np.abs(g).max())
            # contraction, and nested: the norms decrease with sigma (filtrations n = 1 and infinity)
            assert l1 <= l1_prev * (1 + BOUND) and sup <= sup_prev * (1 + BOUND), (bc, factor)
            l1_prev, sup_prev = l1, sup


def test_the_fem_pairs_break_them_on_the_same_meshes(default_domains):
    """The documented contrast.  Measured (smoothed impulses, minimum / peak, at 0.3 h^2): the cotan +
    consistent pair of the hippocampus-like surface about -5 %, of fsaverage5 about -3 %; the FEM pair of
    the vessel tets about -2 % to -6 % (fTetWild's meshes vary)."""
    rng = np.random.default_rng(2)
    for name in ("hippocampus-like surface", "vessel tets"):
        dom = default_domains[name]
        if name == "vessel tets":
            fem = hk.Domain.from_tets(dom.points, dom.tets, laplacian="fem")
        else:
            fem = hk.Domain.from_mesh(dom.points, dom.faces, laplacian="cotan")
        assert not fem.is_monotone()
        n = fem.n_points
        X = np.zeros((n, 30))
        X[rng.choice(n, 30, replace=False), np.arange(30)] = 1.0
        Y, info = hk.heat_kernel_smooth(X, fem, 0.3 * _mean_edge_squared(fem), return_info=True)
        assert info.monotone is False
        assert (Y.min(axis=0) / Y.max(axis=0)).min() < -1e-3, name


def test_keeping_the_bounds_moves_values_only_towards_the_exact_solution(default_domains):
    """Where the Chebyshev polynomial leaves the interval (heat leaking out under Dirichlet: values of
    1e-8 with an absolute error of 1e-7 at tol 1e-6), the kept result is at least as close to a dense
    ``expm`` at every point, and the correction is reported."""
    from scipy.linalg import expm

    from hksmooth.solvers.exact import ExactHeatSmoother

    dom = default_domains["voxel blob, 26 neighbours"]
    sigma = 10.0 * _mean_edge_squared(dom)
    X = np.zeros((dom.n_points, 6))
    X[np.random.default_rng(4).choice(dom.n_points, 6, replace=False), np.arange(6)] = 1.0
    raw, _ = ExactHeatSmoother(dom, bc="dirichlet").apply(X, sigma, tol=1e-6)
    kept, info = hk.heat_kernel_smooth(X, dom, sigma, bc="dirichlet", method="exact", return_info=True)
    C, A = (m.toarray() for m in dom.operators("dirichlet").reduced)
    ref = expm(-sigma * (C / np.diag(A)[:, None])) @ X
    assert raw.min() < -1e-9 and kept.min() >= 0.0  # the case arises, and is mended
    assert np.all(np.abs(kept - ref) <= np.abs(raw - ref))
    assert 0 < info.bound_correction <= 2 * info.error_estimate[0] * np.sqrt(dom.n_points)
    # a FEM pair's result is left alone: its exact solution does leave the interval
    fem = hk.Domain.from_mesh(default_domains["hippocampus-like surface"].points,
                              default_domains["hippocampus-like surface"].faces, laplacian="cotan")
    Y, info = hk.heat_kernel_smooth(np.eye(fem.n_points)[:, :5], fem, 1e-3, return_info=True)
    assert info.bound_correction == 0.0 and Y.min() < 0
