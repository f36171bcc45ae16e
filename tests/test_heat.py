"""Heat-kernel quantities and bandwidth conversions.

``K_sigma = Psi exp(-sigma Lambda) Psi.T`` is a density with respect to the
domain's measure.  In flat space it is a Gaussian of per-axis variance
``2 sigma``, so ``FWHM = 2 sqrt(2 ln 2 * 2 sigma) = 4 sqrt(sigma ln 2)``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as la
from hypothesis import given, settings
from hypothesis import strategies as st

from hksmooth import (
    Domain,
    InputDataError,
    compute_eigenbasis,
    fwhm_to_sigma,
    heat_kernel,
    heat_kernel_diagonal,
    heat_kernel_smooth,
    heat_trace,
    sigma_to_fwhm,
)

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True)


def full_basis(dom, bc="neumann", lumped=False):
    return compute_eigenbasis(dom, len(dom.operators(bc).free), bc=bc, lumped=lumped)


@pytest.fixture(scope="module")
def bases(lshape_mask, rectangle_mesh, icosphere):
    lshape = Domain.from_mask(lshape_mask(1 / 4), spacing=0.25)
    rect = Domain.from_mesh(*rectangle_mesh(1.0, 1.5, 6, 9))
    sphere = Domain.from_mesh(*icosphere(1.0, 1))
    return {
        "voxel": full_basis(lshape),
        "voxel-dirichlet": full_basis(lshape, "dirichlet"),
        "surface": full_basis(rect),
        "surface-lumped": full_basis(rect, lumped=True),
        "surface-dirichlet": full_basis(rect, "dirichlet"),
        "surface-lumped-dirichlet": full_basis(rect, "dirichlet", lumped=True),
        "sphere": full_basis(sphere),
        "truncated": compute_eigenbasis(rect, 15),
    }


# ------------------------------------------------------------- conversions
@SETTINGS
@given(st.floats(1e-4, 1e4))
def test_fwhm_sigma_round_trip(fwhm):
    sigma = fwhm_to_sigma(fwhm)
    assert isinstance(sigma, float) and sigma > 0
    assert math.isclose(sigma_to_fwhm(sigma), fwhm, rel_tol=1e-14)
    assert math.isclose(fwhm_to_sigma(sigma_to_fwhm(fwhm)), fwhm, rel_tol=1e-14)
    # a Gaussian of standard deviation s has FWHM = s sqrt(8 ln 2); its variance s^2 is 2 sigma
    sd = fwhm / math.sqrt(8 * math.log(2))
    assert math.isclose(2 * sigma, sd**2, rel_tol=1e-14)
    assert math.isclose(sigma_to_fwhm(fwhm), 4 * math.sqrt(fwhm * math.log(2)), rel_tol=1e-14)


def test_conversions_known_values_and_arrays():
    assert math.isclose(fwhm_to_sigma(8.0), 64.0 / (16.0 * math.log(2.0)), rel_tol=1e-15)
    assert math.isclose(sigma_to_fwhm(1.0), 4.0 * math.sqrt(math.log(2.0)), rel_tol=1e-15)
    f = np.array([1.0, 2.0, 6.0])
    s = fwhm_to_sigma(f)
    assert isinstance(s, np.ndarray) and s.shape == (3,)
    np.testing.assert_allclose(s / s[0], [1.0, 4.0, 36.0], rtol=1e-15)
    np.testing.assert_allclose(sigma_to_fwhm(s), f, rtol=1e-15)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), [1.0, -2.0]])
def test_conversions_reject_non_positive(bad):
    with pytest.raises(InputDataError):
        fwhm_to_sigma(bad)
    with pytest.raises(InputDataError):
        sigma_to_fwhm(bad)


def test_flat_1d_heat_kernel_is_a_gaussian_of_variance_two_sigma():
    """A long voxel path: the kernel row has variance exactly ``2 sigma`` (a
    continuous-time random walk with jump rate ``1 / h^2`` each way) and the
    FWHM of a Gaussian, up to the lattice's ``O(h^2 / sigma)`` error."""
    h, n, sigma = 0.1, 301, 0.5
    dom = Domain.from_mask(np.ones((n, 1), bool), spacing=(h, 1.0))
    basis = full_basis(dom)
    x = dom.points[:, 0] - dom.points[n // 2, 0]
    k = heat_kernel(basis, sigma, rows=n // 2)
    masses = dom.point_masses
    assert math.isclose(masses @ k, 1.0, rel_tol=1e-12)
    assert abs(masses @ (x * k)) < 1e-12
    # the domain edge is 15 / sqrt(2 sigma) = 15 standard deviations away (measured 3.8e-12)
    assert math.isclose(masses @ (x**2 * k), 2 * sigma, rel_tol=1e-10)
    gaussian = np.exp(-(x**2) / (4 * sigma)) / math.sqrt(4 * math.pi * sigma)
    assert np.abs(k - gaussian).max() < 2e-3 * gaussian.max()  # measured 1.26e-3 relative
    # FWHM from linear interpolation of the right half of the row
    right = k[n // 2 :]
    j = int(np.flatnonzero(right < right[0] / 2)[0])
    half = x[n // 2 + j - 1] + h * (right[j - 1] - right[0] / 2) / (right[j - 1] - right[j])
    assert math.isclose(2 * half, sigma_to_fwhm(sigma), rel_tol=3e-3)  # measured 1.7e-3


@pytest.mark.parametrize("connectivity", [4, 8])
def test_flat_2d_heat_kernel_has_covariance_two_sigma_identity(connectivity):
    """Per-axis variance ``2 sigma`` and no cross term, with anisotropic spacing: this is
    the stencil's consistency condition ``sum_o w_o o o^T = 2 I``."""
    spacing, shape, sigma = (0.3, 0.4), (25, 21), 0.12
    dom = Domain.from_mask(np.ones(shape, bool), spacing=spacing, connectivity=connectivity)
    basis = full_basis(dom)
    centre = int(np.flatnonzero(np.all(dom.points == np.array([12 * 0.3, 10 * 0.4]), axis=1))[0])
    k = heat_kernel(basis, sigma, rows=centre)
    d = dom.points - dom.points[centre]
    w = dom.point_masses * k
    assert math.isclose(w.sum(), 1.0, rel_tol=1e-12)
    covariance = (d * w[:, None]).T @ d
    # the boundary is >= 3.6 / sqrt(2 sigma) = 7.3 standard deviations away (measured error 3.2e-9)
    np.testing.assert_allclose(covariance, 2 * sigma * np.eye(2), rtol=0, atol=1e-8)


# ------------------------------------------------------------ heat kernel
@pytest.mark.parametrize("name", ["voxel", "voxel-dirichlet", "surface", "surface-lumped", "surface-dirichlet", "sphere", "truncated"])
def test_heat_kernel_is_symmetric_and_composes_with_smoothing(bases, name):
    basis = bases[name]
    f = np.random.default_rng(3).standard_normal(basis.n_points)
    for sigma in (0.0, 1e-3, 0.05, 1.0):
        K = heat_kernel(basis, sigma)
        assert K.shape == (basis.n_points, basis.n_points)
        np.testing.assert_allclose(K, K.T, rtol=0, atol=1e-12 * np.abs(K).max())
        # smoothing is int K(p, q) f(q) dmu(q)
        np.testing.assert_allclose(heat_kernel_smooth(f, basis, sigma), K @ (basis.mass @ f), rtol=0, atol=1e-10 * np.abs(f).max())
        np.testing.assert_allclose(heat_kernel_diagonal(basis, sigma), np.diag(K), rtol=1e-12, atol=1e-14 * np.abs(K).max())


@pytest.mark.parametrize("name", ["voxel", "surface", "surface-lumped", "sphere", "truncated"])
def test_neumann_kernel_rows_integrate_to_one(bases, name):
    basis = bases[name]
    for sigma in (0.0, 1e-3, 0.1, 10.0):
        rows = heat_kernel(basis, sigma) @ basis.mass @ np.ones(basis.n_points)
        np.testing.assert_allclose(rows, 1.0, rtol=1e-10)


@pytest.mark.parametrize("name", ["voxel-dirichlet", "surface-lumped-dirichlet"])
def test_dirichlet_kernel_rows_integrate_to_less_than_one(bases, name):
    """Heat leaks out.  (With the consistent P1 mass the row integrals at small sigma
    exceed 1 next to the boundary, ``1 + A_ff^-1 A_fb 1``: not tested there.)"""
    basis = bases[name]
    free = ~basis.domain.boundary if name.startswith("surface") else np.ones(basis.n_points, bool)
    for sigma in (1e-3, 0.1):
        rows = heat_kernel(basis, sigma) @ basis.mass @ np.ones(basis.n_points)
        assert np.all(rows[free] < 1.0) and np.all(rows[free] > 0.0)
        assert np.all(rows[~free] == 0.0)


@pytest.mark.parametrize("name", ["voxel", "voxel-dirichlet", "surface", "surface-lumped", "surface-dirichlet", "surface-lumped-dirichlet"])
def test_full_basis_kernel_is_the_matrix_exponential(bases, name):
    """``K_sigma A = expm(-sigma A^-1 C)`` on the free unknowns (independent of the eigen-solver)."""
    basis = bases[name]
    assert basis.complete
    C, A, free, _, _ = basis.domain.operators(basis.bc, lumped="lumped" in name)
    Cf = C.toarray()[np.ix_(free, free)]
    Af = A.toarray()[np.ix_(free, free)]
    L = la.solve(Af, Cf)
    f = np.random.default_rng(6).standard_normal(basis.n_points)
    for sigma in (1e-3, 0.02, 0.3):
        E = la.expm(-sigma * L)
        M = heat_kernel(basis, sigma)[np.ix_(free, free)] @ Af
        np.testing.assert_allclose(M, E, rtol=0, atol=1e-10)
        g = heat_kernel_smooth(f, basis, sigma)
        # the initial value is f at the free unknowns, as for the exact method
        # (the boundary values do not enter through a consistent mass's coupling)
        np.testing.assert_allclose(g[free], E @ f[free], rtol=0, atol=1e-10 * np.abs(f).max())
        assert np.all(g[np.setdiff1d(np.arange(basis.n_points), free)] == 0.0)
    # sigma = 0: the kernel is the inverse mass (the discrete delta)
    np.testing.assert_allclose(heat_kernel(basis, 0.0)[np.ix_(free, free)], la.inv(Af), rtol=1e-9, atol=1e-12)


def test_heat_kernel_rows_argument(bases):
    basis = bases["surface"]
    K = heat_kernel(basis, 0.05)
    row = heat_kernel(basis, 0.05, rows=7)
    assert row.shape == (basis.n_points,)
    np.testing.assert_allclose(row, K[7], rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(heat_kernel(basis, 0.05, rows=[3, 7, -1]), K[[3, 7, -1]], rtol=1e-13, atol=1e-15)
    with pytest.raises(InputDataError):
        heat_kernel(basis, 0.05, rows=[1.5])
    with pytest.raises(InputDataError):
        heat_kernel(basis, 0.05, rows=[basis.n_points])
    with pytest.raises(InputDataError):
        heat_kernel(basis, [0.05, 0.1])
    with pytest.raises(InputDataError):
        heat_kernel(basis, -0.05)


# ------------------------------------------------------------- heat trace
@pytest.mark.parametrize("name", ["voxel", "voxel-dirichlet", "surface-lumped", "sphere", "surface", "truncated"])
def test_heat_trace_is_the_integral_of_the_diagonal(bases, name):
    basis = bases[name]
    sigmas = np.array([0.0, 1e-3, 0.05, 1.0, 20.0])
    z = heat_trace(basis, sigmas)
    assert z.shape == (5,)
    np.testing.assert_allclose(z, np.exp(-np.outer(sigmas, basis.eigenvalues)).sum(axis=1), rtol=1e-14)
    assert z[0] == pytest.approx(basis.n_eigs, rel=1e-14)
    assert np.all(np.diff(z) < 0)
    diag = heat_kernel_diagonal(basis, sigmas)
    assert diag.shape == (basis.n_points, 5)
    if basis.lumped:
        # int K(p, p) dmu(p) with the diagonal mass
        np.testing.assert_allclose(basis.domain.point_masses @ diag, z, rtol=1e-11)
    # any mass: Z = trace(K A)
    traces = [np.trace(heat_kernel(basis, s) @ basis.mass) for s in sigmas]
    np.testing.assert_allclose(traces, z, rtol=1e-11)
    assert isinstance(heat_trace(basis, 0.05), float)


def test_heat_trace_of_a_box_and_its_large_sigma_limit():
    shape, spacing = (6, 5), (0.5, 0.7)
    dom = Domain.from_mask(np.ones(shape, bool), spacing=spacing)
    basis = full_basis(dom)
    lam = [4 * np.sin(np.arange(n) * np.pi / (2 * n)) ** 2 / h**2 for n, h in zip(shape, spacing)]
    for sigma in (0.01, 0.3, 2.0):
        exact = np.exp(-sigma * lam[0]).sum() * np.exp(-sigma * lam[1]).sum()
        assert heat_trace(basis, sigma) == pytest.approx(exact, rel=1e-12)
    # one zero mode per piece: Z(sigma) -> number of pieces
    mask = np.zeros((9, 9), bool)
    mask[:3, :3] = mask[5:, 5:] = mask[0, 8] = True
    two = Domain.from_mask(mask)
    assert heat_trace(full_basis(two), 1e3) == pytest.approx(3.0, rel=1e-12)


def test_heat_functions_reject_bad_sigma(bases):
    basis = bases["voxel"]
    for fn in (heat_kernel_diagonal, heat_trace):
        with pytest.raises(InputDataError):
            fn(basis, -1.0)
        with pytest.raises(InputDataError):
            fn(basis, [0.1, float("nan")])
    with pytest.raises(InputDataError):
        heat_kernel_smooth(np.ones(basis.n_points), basis, -0.1)
    with pytest.raises(InputDataError):
        heat_kernel_smooth(np.ones(basis.n_points + 1), basis, 0.1)
    bad = np.ones(basis.n_points)
    bad[3] = np.nan
    with pytest.raises(InputDataError):
        heat_kernel_smooth(bad, basis, 0.1)


def test_smoothing_several_signals_and_sigmas(bases):
    basis = bases["surface"]
    F = np.random.default_rng(9).standard_normal((basis.n_points, 3))
    out = heat_kernel_smooth(F, basis, [0.01, 0.2])
    assert out.shape == (basis.n_points, 3, 2)
    for j in range(3):
        for i, s in enumerate((0.01, 0.2)):
            np.testing.assert_allclose(out[:, j, i], heat_kernel_smooth(F[:, j], basis, s), atol=1e-13)
