"""Spectra of voxel-graph domains: exact discrete formulas and convergence.

For a path of ``N`` voxels of size ``h`` the second-order (face-neighbour)
stencil has the eigenvalues

* Neumann (in-mask edges only): ``4 sin^2(k pi / 2N) / h^2``, ``k = 0..N-1``;
* Dirichlet with mirror ghosts ``-u`` across the outer faces:
  ``4 sin^2(k pi / 2N) / h^2``, ``k = 1..N``;

and a box is the Kronecker sum of its axes.  The wider stencils (2D: 8, 3D: 18
and 26 neighbours) have no such closed form; they must converge, at second
order, to the continuous Dirichlet spectrum ``pi^2 sum_i (k_i / L_i)^2``.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse as sp

from hksmooth import Domain, DomainError, compute_eigenbasis
from hksmooth.fem.stencil import voxel_stencil

L_SHAPE_LAMBDA1 = 9.6397238440219  # first Dirichlet eigenvalue of the L-shape (Fox-Henrici-Moler)


def path_eigenvalues(n: int, h: float, bc: str) -> np.ndarray:
    k = np.arange(n) if bc == "neumann" else np.arange(1, n + 1)
    return 4.0 * np.sin(k * np.pi / (2 * n)) ** 2 / h**2


def box_eigenvalues(shape, spacing, bc: str) -> np.ndarray:
    total = np.zeros(())
    for n, h in zip(shape, spacing):
        total = np.add.outer(total, path_eigenvalues(n, h, bc))
    return np.sort(total.ravel())


def continuous_dirichlet_box(lengths, k: int) -> np.ndarray:
    values = sorted(
        np.pi**2 * sum((m / L) ** 2 for m, L in zip(ms, lengths))
        for ms in itertools.product(range(1, 9), repeat=len(lengths))
    )
    return np.array(values[:k])


def relative_error(computed, exact):
    computed, exact = np.asarray(computed), np.asarray(exact)
    scale = np.maximum(np.abs(exact), 1e-12 * np.abs(exact).max())
    return np.abs(computed - exact) / scale


def fitted_slope(h, err) -> float:
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


# ------------------------------------------------------------ exact spectra
@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
@pytest.mark.parametrize("n, h", [(1, 1.0), (2, 0.5), (9, 0.37), (40, 2.5)])
def test_path_spectrum_is_exact(n, h, bc):
    """A 1-voxel-wide strip (2D mask ``(n, 1)``) is the 1D path."""
    dom = Domain.from_mask(np.ones((n, 1), bool), spacing=(h, 0.7))
    basis = compute_eigenbasis(dom, dom.n_points, bc=bc)
    # the second axis has one voxel: Neumann adds 0, Dirichlet adds 4 / 0.7^2
    exact = path_eigenvalues(n, h, bc) + (0.0 if bc == "neumann" else 4.0 / 0.7**2)
    assert basis.complete
    if bc == "neumann":
        np.testing.assert_allclose(basis.eigenvalues, exact, rtol=1e-10, atol=1e-10 * exact.max())
        assert basis.eigenvalues[0] == 0.0
    else:
        np.testing.assert_array_less(relative_error(basis.eigenvalues, exact), 1e-10)


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
@pytest.mark.parametrize(
    "shape, spacing",
    [((7, 5), (0.3, 1.7)), ((12, 9), (1.0, 1.0)), ((5, 4, 3), (0.5, 1.2, 2.0)), ((6, 6, 4), (1.0, 1.0, 3.0))],
)
def test_box_spectrum_is_exact_with_anisotropic_spacing(shape, spacing, bc):
    dom = Domain.from_mask(np.ones(shape, bool), spacing=spacing)
    basis = compute_eigenbasis(dom, dom.n_points, bc=bc)
    exact = box_eigenvalues(shape, spacing, bc)
    if bc == "neumann":
        assert np.count_nonzero(basis.eigenvalues == 0) == 1
        np.testing.assert_allclose(basis.eigenvalues, exact, rtol=1e-10, atol=1e-10 * exact.max())
    else:
        np.testing.assert_array_less(relative_error(basis.eigenvalues, exact), 1e-10)


@pytest.mark.parametrize("factorization", ["auto", "rslab", "superlu"])
@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_box_spectrum_sparse_solver_is_exact(bc, factorization, monkeypatch):
    """The low end of a larger box's spectrum through shift-invert Lanczos, with each 3D factorisation
    (``'auto'``: PARDISO where installed, else rslab); with rslab its inertia count verifies the cut too
    (the count SuperLU takes on a problem this small is switched off)."""
    from hksmooth.solvers import factor

    if factorization == "rslab":
        monkeypatch.setattr(factor, "_SUPERLU_INERTIA_MAX", 0)
        monkeypatch.setattr(factor, "INERTIA_BACKENDS", ("rslab", "superlu"))
    shape, spacing = (14, 11, 9), (0.8, 1.1, 1.9)
    dom = Domain.from_mask(np.ones(shape, bool), spacing=spacing)
    basis = compute_eigenbasis(dom, 25, bc=bc, dense=False, factorization=factorization)
    assert basis.inertia == basis.n_eigs
    exact = box_eigenvalues(shape, spacing, bc)[: basis.n_eigs]
    if bc == "neumann":
        np.testing.assert_allclose(basis.eigenvalues, exact, rtol=1e-10, atol=1e-10 * exact.max())
    else:
        np.testing.assert_array_less(relative_error(basis.eigenvalues, exact), 1e-10)


@pytest.mark.parametrize("ndim", [2, 3])
def test_spacing_from_affine_column_norms(ndim):
    rng = np.random.default_rng(7)
    spacing = np.array([0.6, 1.3, 2.2])[:ndim]
    rotation, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    affine = np.eye(4)
    affine[:3, :3] = rotation @ np.diag([0.6, 1.3, 2.2])
    affine[:3, 3] = [10.0, -4.0, 3.5]
    shape = (6, 5, 4)[:ndim]
    mask = np.ones(shape, bool)
    dom = Domain.from_mask(mask, affine=affine)
    np.testing.assert_allclose(dom.grid.spacing, spacing, rtol=1e-14)
    # the world coordinates of the voxels come from the affine
    ijk = np.column_stack(np.nonzero(mask)).astype(float)
    expected = ijk @ affine[:3, :ndim].T + affine[:3, 3]
    np.testing.assert_allclose(dom.points, expected, rtol=1e-13, atol=1e-12)
    for bc in ("neumann", "dirichlet"):
        basis = compute_eigenbasis(dom, dom.n_points, bc=bc)
        exact = box_eigenvalues(shape, spacing, bc)
        np.testing.assert_allclose(basis.eigenvalues, exact, rtol=1e-10, atol=1e-10 * exact.max())
    # an explicit spacing overrides the affine
    other = Domain.from_mask(mask, affine=affine, spacing=1.0)
    basis = compute_eigenbasis(other, other.n_points)
    np.testing.assert_allclose(basis.eigenvalues, box_eigenvalues(shape, [1.0] * ndim, "neumann"), atol=1e-10)


# ----------------------------------------------------- stencil consistency
@pytest.mark.parametrize(
    "spacing, connectivity",
    [
        ((1.0, 1.0), 4),
        ((1.0, 1.0), 8),
        ((0.5, 1.5), 8),
        ((1.0, 1.0, 1.0), 6),
        ((1.0, 1.0, 1.0), 18),
        ((1.0, 1.0, 1.0), 26),
        ((0.7, 1.0, 1.6), 18),
        ((0.7, 1.0, 1.6), 26),
        ((1.0, 1.0, 5.0), 26),  # strongly anisotropic: off-axis weights rescaled
    ],
)
def test_stencil_is_exact_on_quadratics(spacing, connectivity):
    """Interior rows of ``A^-1 C`` give ``-Laplace u`` exactly for every quadratic ``u``.

    This is the consistency condition ``sum_o w_o o o^T = 2 I`` in physical units;
    the weights must also be non-negative (an M-matrix).
    """
    ndim = len(spacing)
    shape = (7,) * ndim
    dom = Domain.from_mask(np.ones(shape, bool), spacing=spacing, connectivity=connectivity)
    C, A, _, _, _ = dom.operators("neumann")
    off = (C - sp.diags(C.diagonal())).tocsr()
    assert off.nnz > 0 and off.max() <= 0.0
    assert dom.grid.connectivity == {4: 4, 8: 8, 6: 6, 18: 18, 26: 26}[connectivity]
    ijk = np.column_stack(np.nonzero(dom.grid.mask))
    interior = np.all((ijk > 0) & (ijk < 6), axis=1)
    assert interior.sum() == 5**ndim
    rng = np.random.default_rng(connectivity)
    x = dom.points
    for _ in range(3):
        Q = rng.standard_normal((ndim, ndim))
        Q = Q + Q.T
        g = rng.standard_normal(ndim)
        u = np.einsum("ni,ij,nj->n", x, Q, x) + x @ g + 1.0
        Lu = (C @ u) / A.diagonal()
        np.testing.assert_allclose(Lu[interior], -2.0 * np.trace(Q), rtol=1e-10, atol=1e-10)
    # the stencil itself: sum over all offsets (both signs) of w o o^T (h o)(h o)^T = 2 I
    st = voxel_stencil(spacing, connectivity)
    phys = st.offsets * np.asarray(spacing)
    second_moment = 2.0 * np.einsum("p,pi,pj->ij", st.weights, phys, phys)
    np.testing.assert_allclose(second_moment, 2.0 * np.eye(ndim), atol=1e-12)
    assert np.all(st.weights >= 0)


def test_invalid_connectivity_is_rejected():
    with pytest.raises(DomainError):
        Domain.from_mask(np.ones((4, 4), bool), connectivity=5)
    with pytest.raises(DomainError):
        Domain.from_mask(np.ones((4, 4, 4), bool), connectivity=8)


# -------------------------------------------------------------- convergence
# Measured slopes of the max relative error of the first 6 Dirichlet
# eigenvalues (h = 1/16, 1/32, 1/64 in 2D on [0,1]x[0,1.5]; h = 1/8, 1/12,
# 1/16 in 3D on [0,1]x[0,1.25]x[0,1.5]):
#   2D-4: 2.00, 2D-8: 1.96, 3D-6: 1.98, 3D-18: 1.91, 3D-26: 1.90.
# Second order is asserted as a slope in [1.75, 2.25] (margin >= 0.15 from
# every measured value), plus an error bound at the finest grid (measured
# 8.0e-4, 1.6e-3, 1.0e-2, 1.7e-2, 1.7e-2; asserted with a factor ~1.5).
CONVERGENCE_CASES = [
    ((1.0, 1.5), 4, (16, 32, 64), 1.2e-3),
    ((1.0, 1.5), 8, (16, 32, 64), 2.4e-3),
    ((1.0, 1.25, 1.5), 6, (8, 12, 16), 1.5e-2),
    ((1.0, 1.25, 1.5), 18, (8, 12, 16), 2.6e-2),
    ((1.0, 1.25, 1.5), 26, (8, 12, 16), 2.6e-2),
]


@pytest.mark.parametrize("lengths, connectivity, resolutions, finest_error", CONVERGENCE_CASES)
def test_dirichlet_box_converges_at_second_order(lengths, connectivity, resolutions, finest_error):
    hs, errors = [], []
    for n in resolutions:
        h = 1.0 / n
        shape = tuple(int(round(L * n)) for L in lengths)
        assert np.allclose(np.array(shape) * h, lengths)
        dom = Domain.from_mask(np.ones(shape, bool), spacing=h, connectivity=connectivity)
        basis = compute_eigenbasis(dom, 6, bc="dirichlet", dense=False)
        exact = continuous_dirichlet_box(lengths, basis.n_eigs)
        errors.append(relative_error(basis.eigenvalues, exact).max())
        hs.append(h)
    assert np.all(np.diff(errors) < 0)
    slope = fitted_slope(hs, errors)
    assert 1.75 <= slope <= 2.25, slope
    assert errors[-1] < finest_error


def continuous_neumann_box(lengths, k: int) -> np.ndarray:
    values = sorted(
        np.pi**2 * sum((m / L) ** 2 for m, L in zip(ms, lengths))
        for ms in itertools.product(range(0, 8), repeat=len(lengths))
    )
    return np.array(values[:k])


# Off-axis stencils (8, 18, 26) under Neumann conditions: diagonal ghost edges
# that leave the mask are reflected back into it.  Dropping them instead gave
# a slope of 1.0 (unit square, connectivity 8: errors 1.5e-2 .. 1.8e-3 for
# n = 24 .. 192); reflected, every case measures 2.00.  Dirichlet measures
# 1.89-2.00.  Square, cube and an anisotropic box, both bcs.
SLOPE_CASES = [
    ((1.0, 1.0), conn, (12, 24, 48)) for conn in (4, 8)
] + [
    ((1.0, 1.0, 1.0), conn, (8, 12, 16)) for conn in (6, 18, 26)
] + [
    ((1.0, 1.5, 0.75), conn, (8, 12, 16)) for conn in (18, 26)
]


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
@pytest.mark.parametrize("lengths, connectivity, resolutions", SLOPE_CASES)
def test_every_stencil_converges_at_second_order(lengths, connectivity, resolutions, bc):
    hs, errors = [], []
    for n in resolutions:
        shape = tuple(int(round(L * n)) for L in lengths)
        h = tuple(L / s for L, s in zip(lengths, shape))
        dom = Domain.from_mask(np.ones(shape, bool), spacing=h, connectivity=connectivity)
        basis = compute_eigenbasis(dom, 5, bc=bc)
        exact = (continuous_neumann_box if bc == "neumann" else continuous_dirichlet_box)(lengths, basis.n_eigs)
        j = 1 if bc == "neumann" else 0  # the first nonzero eigenvalue
        errors.append(relative_error(basis.eigenvalues[j], exact[j]))
        hs.append(max(h))
    slope = fitted_slope(hs, errors)
    assert slope >= 1.8, (lengths, connectivity, bc, errors, slope)


def test_lshape_first_dirichlet_eigenvalue_converges(lshape_mask):
    # measured relative errors: 7.8e-3 (h=1/16), 2.8e-3 (1/32), 1.0e-3 (1/64);
    # the re-entrant corner limits the rate to about h^(4/3) (measured slope 1.46)
    errors = []
    for h in (1 / 16, 1 / 32, 1 / 64):
        mask = lshape_mask(h)
        assert mask.sum() == 3 * (1 / h) ** 2
        dom = Domain.from_mask(mask, spacing=h, connectivity=6)
        basis = compute_eigenbasis(dom, 1, bc="dirichlet", dense=False)
        assert basis.eigenvalues[0] < L_SHAPE_LAMBDA1  # the 5-point stencil is below
        errors.append(abs(basis.eigenvalues[0] - L_SHAPE_LAMBDA1) / L_SHAPE_LAMBDA1)
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 3e-3
    assert 1.2 < fitted_slope([1 / 16, 1 / 32, 1 / 64], errors) < 1.8


def test_a_sheared_affine_is_refused_not_silently_ignored():
    """The stencil assumes orthogonal axes: a 60-degree shear would give the unsheared spectrum
    and a measure of 8000 instead of 6928; refuse it and name the alternatives."""
    from hksmooth.errors import DomainError

    mask = np.ones((20, 20, 20), bool)
    shear = np.eye(4)
    shear[0, 1] = np.cos(np.radians(60.0))
    shear[1, 1] = np.sin(np.radians(60.0))
    with pytest.raises(DomainError, match=r"not orthogonal.*--domain tet"):
        Domain.from_mask(mask, affine=shear)
    # rotations and flips are orthogonal: accepted, with the volume of the voxels
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -s, 0, 5.0], [s, c, 0, 0], [0, 0, -2.0, 1.0], [0, 0, 0, 1]])
    dom = Domain.from_mask(mask, affine=rot)
    assert dom.measure == pytest.approx(8000 * 2.0)
    np.testing.assert_allclose(dom.points[1] - dom.points[0], [0.0, 0.0, -2.0], atol=1e-12)


def test_smooth_image_refuses_a_sheared_affine():
    import nibabel as nib

    from hksmooth import InputDataError, smooth_image

    shear = np.eye(4)
    shear[0, 1] = 0.5
    img = nib.Nifti1Image(np.ones((6, 6, 6), np.float32), shear)
    with pytest.raises(InputDataError, match="sheared"):
        smooth_image(img, sigma=1.0)
