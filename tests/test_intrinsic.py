"""The intrinsic Delaunay triangulation (:mod:`hksmooth.fem.intrinsic`), the default surface operators.

References: the ``robust-laplacian`` package (Sharp and Crane's tufted
intrinsic Delaunay Laplacian, an independent C++ implementation), which must
agree to rounding on closed and open manifold meshes; the Delaunay property
itself (every cotan weight non-negative: a monotone pair); the area (the
lumped masses sum to the surface area); the element bound, which must bound
the largest eigenvalue of ``D^-1 C`` (dense).
"""

from __future__ import annotations

import numpy as np
import pytest
import robust_laplacian
import scipy.sparse as sp

import hksmooth as hk
from hksmooth.domains.base import is_monotone_pair
from hksmooth.fem import trifem
from hksmooth.fem.intrinsic import intrinsic_delaunay, intrinsic_delaunay_operators, intrinsic_operators


def _obtuse_ellipsoid(icosphere, nsub=3, seed=0):
    """A jittered, stretched icosphere: many obtuse triangles (negative plain cotan weights)."""
    v, f = icosphere(1.0, nsub)
    v = v * [3.0, 1.0, 0.6]
    v = v + np.random.default_rng(seed).normal(scale=0.02, size=v.shape)
    return v, f


def _open(v, f, z=0.0):
    keep = v[f].mean(axis=1)[:, 2] > z
    f = f[keep]
    used = np.unique(f)
    renumber = np.full(len(v), -1)
    renumber[used] = np.arange(used.size)
    return v[used], renumber[f]


def _reference(v, f):
    L, M = robust_laplacian.mesh_laplacian(np.ascontiguousarray(v, float), np.ascontiguousarray(f, np.int64))
    return sp.csr_matrix(0.5 * (L + L.T)), M.diagonal()


@pytest.mark.parametrize("closed", [True, False])
def test_agrees_with_robust_laplacian_and_is_delaunay(icosphere, closed):
    v, f = _obtuse_ellipsoid(icosphere)
    if not closed:
        v, f = _open(v, f, z=0.1)
    plain = trifem.cotan_stiffness(v, f)
    assert (plain - sp.diags(plain.diagonal())).max() > 0  # plain cotan weights are negative somewhere
    tri = intrinsic_delaunay(v, hk.orient_faces(v, f))
    assert tri.flips > 10 and tri.sheets == (1 if closed else 2)
    C, masses, bound = intrinsic_operators(tri)
    ref_C, ref_m = _reference(v, f)
    assert abs(C - ref_C).max() <= 1e-12 * abs(ref_C).max()
    np.testing.assert_allclose(masses, ref_m, rtol=1e-12)
    # the Delaunay property: no positive off-diagonal, zero row sums, a monotone pair
    off = C - sp.diags(C.diagonal())
    assert off.max() <= 0.0
    np.testing.assert_allclose(np.asarray(C.sum(axis=1)).ravel(), 0.0, atol=1e-12 * abs(C).max())
    assert is_monotone_pair(C, sp.diags(masses))
    np.testing.assert_allclose(masses.sum(), trifem.face_areas(v, f).sum(), rtol=1e-12)
    # the element bound of the intrinsic triangles bounds the spectrum of D^-1 C
    r = 1.0 / np.sqrt(masses)
    top = np.linalg.eigvalsh((r[:, None] * C.toarray()) * r[None, :]).max()
    assert top <= bound * (1 + 1e-12)


def test_a_boundary_edge_opposite_an_obtuse_angle_is_flipped_in_the_tufted_cover():
    """A boundary edge facing an obtuse angle: its plain cotan weight is negative, and the edge cannot
    be flipped within the mesh; in the tufted cover it is (the flip makes a loop, which has no weight)."""
    v = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.2, 0.0], [1.0, 2.0, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3], [2, 1, 3]])  # edge 0-1 faces the 157 degree angle at vertex 2
    plain = trifem.cotan_stiffness(v, f)
    assert plain[0, 1] > 0  # a negative weight on the boundary edge
    dom = hk.Domain.from_mesh(v, f)
    C = dom.stiffness()
    assert (C - sp.diags(C.diagonal())).max() <= 0.0 and dom.is_monotone()
    ref_C, ref_m = _reference(v, f)
    assert abs(C - ref_C).max() <= 1e-12 * abs(ref_C).max()
    np.testing.assert_allclose(dom.point_masses, ref_m, rtol=1e-12)


def test_a_non_orientable_mesh_uses_robust_laplacian():
    """A Moebius strip has no consistent orientation, which the halfedge flips need."""
    n = 24
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rows = []
    for w in (-0.3, 0.3):
        rows.append(np.column_stack([(1 + w * np.cos(t / 2)) * np.cos(t), (1 + w * np.cos(t / 2)) * np.sin(t),
                                     w * np.sin(t / 2)]))
    v = np.vstack(rows)
    f = []
    for i in range(n):
        j = (i + 1) % n
        a, b = i, n + i
        c, d = (j, n + j) if j else (n + j, j)  # the half twist glues the strip reversed
        f += [[a, c, b], [b, c, d]]
    f = np.array(f)
    assert hk.domains.meshcheck.oriented_faces(v, f) is None
    C, m, bound = intrinsic_delaunay_operators(v, f)
    assert bound == np.inf
    ref_C, ref_m = _reference(v, f)
    assert abs(C - ref_C).max() <= 1e-12 * abs(ref_C).max()
    np.testing.assert_allclose(m, ref_m, rtol=1e-12)


def test_fsaverage5_default_operators_and_bound():
    """The cortical mesh users smooth on: 10,242 vertices, about 10 % negative plain cotan weights."""
    datasets = pytest.importorskip("nilearn.datasets")
    from hksmooth.io import load_surface

    v, f = load_surface(datasets.fetch_surf_fsaverage("fsaverage5")["pial_left"])
    dom = hk.Domain.from_mesh(v, f)
    assert dom.operator_name() == "robust+lumped" and dom.is_monotone()
    ref_C, ref_m = _reference(v, f)
    assert abs(dom.stiffness() - ref_C).max() <= 1e-12 * abs(ref_C).max()
    np.testing.assert_allclose(dom.point_masses, ref_m, rtol=1e-12)
    cotan = hk.Domain.from_mesh(v, f, laplacian="cotan")
    assert not cotan.is_monotone() and not cotan.is_monotone(lumped=True)


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_the_spectral_bound_bounds_and_is_tight(icosphere, bc):
    """The exact method's lambda_max (the smallest of Gershgorin, the weighted Anderson-Morley bound and
    the intrinsic element bound) is above the largest eigenvalue of ``D^-1 C`` and within 40 % of it
    (measured: 1.26x Neumann, 1.35x Dirichlet; on the 163,842-vertex fsaverage5 subdivision the
    Anderson-Morley bound is 1.024x the largest eigenvalue, Gershgorin 1.12x)."""
    from hksmooth.domains.base import anderson_morley_bound

    v, f = _obtuse_ellipsoid(icosphere)
    dom = hk.Domain.from_mesh(*_open(v, f, z=0.1))
    C, D = dom.operators(bc).reduced
    r = 1.0 / np.sqrt(D.diagonal())
    top = np.linalg.eigvalsh((r[:, None] * C.toarray()) * r[None, :]).max()
    bound = dom.spectral_upper_bound(bc)
    assert top <= bound and bound <= 1.4 * top, (top, bound)
    am = anderson_morley_bound(C, D.diagonal())
    assert top <= am * (1 + 1e-12)
    plain = trifem.cotan_stiffness(v, f)
    assert anderson_morley_bound(plain, trifem.lumped_mass(v, f)) == np.inf  # positive off-diagonals
