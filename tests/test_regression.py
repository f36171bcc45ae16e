"""Heat-kernel regression (Chung and Wang, Theorem 5.2) and degree selection."""

from __future__ import annotations

import numpy as np
import pytest

import hksmooth
from hksmooth import heat_kernel_regression, select_degree
from hksmooth.errors import InputDataError

SEED = 20261213


@pytest.fixture(scope="module")
def lbasis():
    """Complete Neumann basis of an irregular 2D voxel domain (spacing 0.5 x 0.4)."""
    m = np.ones((16, 14), bool)
    m[9:, 8:] = False  # L-shape: no repeated eigenvalues
    m[0, 0] = False
    domain = hksmooth.Domain.from_mask(m, spacing=(0.5, 0.4))
    return hksmooth.compute_eigenbasis(domain, domain.n_points)


def _mass_norm2(basis, r):
    return float(r @ (basis.mass @ r))


def test_sigma0_full_basis_is_exact(lbasis):
    rng = np.random.default_rng(SEED)
    y = rng.standard_normal(lbasis.n_points) + 3.0
    fit = heat_kernel_regression(y, lbasis, 0.0)
    np.testing.assert_allclose(fit.fitted, y, atol=1e-10)
    np.testing.assert_allclose(fit.residuals, 0.0, atol=1e-10)
    assert fit.r_squared == pytest.approx(1.0, abs=1e-12)
    assert fit.n_eigs == lbasis.n_points
    np.testing.assert_array_equal(fit.coefficients, fit.fourier_coefficients)


def test_coefficients_recovered_within_noise(lbasis):
    """Y = sum beta_j psi_j + e: the coefficients are exp(-lambda sigma)(beta_j + <e, psi_j>).

    ``<e, psi_j> = psi_j.T A e`` has standard deviation ``s sqrt(a)`` for
    i.i.d. noise of sd ``s`` and voxel area ``a`` (``psi_j.T A^2 psi_j = a``);
    every one of the 30 fitted coefficients must lie within 5 of those sd of
    the truth (a false failure has probability below 2e-5).
    """
    rng = np.random.default_rng(SEED + 1)
    k = 30
    beta = np.zeros(k)
    beta[[0, 2, 5, 9, 17]] = [4.0, -2.0, 1.5, 1.0, -0.7]
    s = 0.2
    a = lbasis.domain.point_masses[0]
    y = lbasis.eigenfunctions[:, :k] @ beta + s * rng.standard_normal(lbasis.n_points)
    noise_sd = s * np.sqrt(a)
    for sigma in (0.0, 0.05, 0.5):
        fit = heat_kernel_regression(y, lbasis, sigma, n_eigs=k)
        w = np.exp(-sigma * lbasis.eigenvalues[:k])
        assert fit.n_eigs == k
        assert np.all(np.abs(fit.coefficients - w * beta) <= 5 * w * noise_sd + 1e-12)
        # and the fit is the truncated heat-kernel smoothing of the data
        np.testing.assert_allclose(fit.fitted, hksmooth.heat_kernel_smooth(y, lbasis.truncate(k), sigma), atol=1e-10)


def test_r_squared_definition_and_multiple_signals(lbasis):
    rng = np.random.default_rng(SEED + 2)
    Y = rng.standard_normal((lbasis.n_points, 3)) + lbasis.eigenfunctions[:, 1:2] * 3.0
    fit = heat_kernel_regression(Y, lbasis, 0.1, n_eigs=12)
    assert fit.coefficients.shape == (12, 3) and fit.fitted.shape == Y.shape
    masses = lbasis.domain.point_masses
    for j in range(3):
        y = Y[:, j]
        mean = masses @ y / masses.sum()
        expected = 1 - _mass_norm2(lbasis, y - fit.fitted[:, j]) / _mass_norm2(lbasis, y - mean)
        assert fit.r_squared[j] == pytest.approx(expected, rel=1e-12)
        single = heat_kernel_regression(y, lbasis, 0.1, n_eigs=12)
        np.testing.assert_allclose(single.fitted, fit.fitted[:, j], atol=1e-12)
        assert 0 < fit.r_squared[j] < 1


def test_least_squares_minimises_the_mass_weighted_error(lbasis):
    """At sigma = 0 the fit beats any other combination of the same modes."""
    rng = np.random.default_rng(SEED + 3)
    y = rng.standard_normal(lbasis.n_points)
    fit = heat_kernel_regression(y, lbasis, 0.0, n_eigs=10)
    best = _mass_norm2(lbasis, fit.residuals)
    for _ in range(20):
        other = fit.coefficients + 0.01 * rng.standard_normal(10)
        assert _mass_norm2(lbasis, y - lbasis.eigenfunctions[:, :10] @ other) > best


@pytest.mark.parametrize("criterion", ["ftest", "gcv"])
def test_degree_selection_finds_the_signal_modes(lbasis, criterion):
    rng = np.random.default_rng(SEED + 4)
    beta = np.zeros(lbasis.n_points)
    beta[:8] = [5.0, 3.0, -3.0, 2.5, 2.0, -2.0, 1.8, 1.5]
    y = lbasis.eigenfunctions @ beta + 0.1 * rng.standard_normal(lbasis.n_points)
    sel = select_degree(y, lbasis, criterion=criterion, max_degree=60)
    assert sel.criterion == criterion
    assert sel.degrees[0] == 1 and sel.degrees[-1] <= 60
    assert sel.curve.shape == sel.degrees.shape == sel.rss.shape
    assert np.all(np.diff(sel.rss) <= 1e-12)  # least-squares RSS never grows
    assert 8 <= sel.degree <= 14
    assert sel.fit.n_eigs == sel.degree
    if criterion == "ftest":
        assert np.all(sel.curve[1:8] < 1e-6)  # each signal mode is highly significant
    else:
        assert sel.curve[list(sel.degrees).index(sel.degree)] == sel.curve.min()


def test_gcv_at_positive_sigma_uses_the_smoother(lbasis):
    rng = np.random.default_rng(SEED + 5)
    y = lbasis.eigenfunctions[:, :5] @ np.array([3.0, 2, 1, 1, 1]) + 0.3 * rng.standard_normal(lbasis.n_points)
    sel = select_degree(y, lbasis, sigma=0.02, criterion="gcv", max_degree=40)
    k = sel.degree
    fit = heat_kernel_regression(y, lbasis, 0.02, n_eigs=k)
    rss = _mass_norm2(lbasis, fit.residuals)
    trace = np.exp(-0.02 * lbasis.eigenvalues[:k]).sum()
    gcv = rss / lbasis.domain.measure / (1 - trace / lbasis.n_points) ** 2
    assert sel.curve[list(sel.degrees).index(k)] == pytest.approx(gcv, rel=1e-9)


def test_bad_input(lbasis):
    y = np.zeros(lbasis.n_points)
    with pytest.raises(InputDataError, match="sigma"):
        heat_kernel_regression(y, lbasis, -1.0)
    with pytest.raises(InputDataError, match="n_eigs"):
        heat_kernel_regression(y, lbasis, 0.0, n_eigs=lbasis.n_points + 1)
    with pytest.raises(InputDataError, match="rows"):
        heat_kernel_regression(y[:-1], lbasis, 0.0)
    bad = y.copy()
    bad[3] = np.nan
    with pytest.raises(InputDataError, match="NaN"):
        heat_kernel_regression(bad, lbasis, 0.0)
    with pytest.raises(InputDataError, match="Eigenbasis"):
        heat_kernel_regression(y, "basis", 0.0)
    with pytest.raises(InputDataError, match="criterion"):
        select_degree(y, lbasis, criterion="aic")
    with pytest.raises(InputDataError, match="one signal"):
        select_degree(np.zeros((lbasis.n_points, 2)), lbasis)


# ------------------------------------------------- Dirichlet: the true minimiser (issue 24 item 10)
def _dense_objective(domain, bc="dirichlet", lumped=True):
    """``J(f) = sum_p m_p sum_q E_pq (Y_q - f_p)^2`` with ``E = expm(-sigma A^-1 C)`` (dense, independent of
    any eigenbasis; ``E_pq = K(p, q) m_q``, the discrete double integral of the regression objective)
    as a least-squares system in ``f``'s coefficients: returns ``solve(sigma, y, Psi) -> (beta, J)``."""
    import scipy.linalg as la

    ops = domain.operators(bc, lumped=lumped)
    C, A = (M.toarray() for M in ops.reduced)
    free = ops.free
    mass = np.diag(A)

    def solve(sigma, y, Psi):
        E = la.expm(-sigma * (C / mass[:, None]))
        assert E.min() > -1e-12  # an M-matrix pencil: the kernel is non-negative
        W = np.sqrt(mass[:, None] * np.maximum(E, 0.0))  # row p, column q
        P = Psi[free]
        yf = y[free]
        rows = (W[:, :, None] * P[:, None, :]).reshape(-1, P.shape[1])
        rhs = (W * yf[None, :]).ravel()
        beta = np.linalg.lstsq(rows, rhs, rcond=None)[0]

        def J(b):
            return float(np.sum((W * (yf[None, :] - (P @ b)[:, None])) ** 2))

        return beta, J

    return solve


@pytest.fixture(scope="module")
def dbasis():
    """Complete Dirichlet basis of a 2D L-shaped voxel domain (the mirror-ghost boundary)."""
    m = np.ones((12, 10), bool)
    m[6:, 5:] = False
    domain = hksmooth.Domain.from_mask(m, spacing=(0.5, 0.4))
    return hksmooth.compute_eigenbasis(domain, domain.n_points, bc="dirichlet")


@pytest.mark.parametrize("sigma, k", [(0.1, 20), (0.5, 8), (0.5, 60)])
def test_dirichlet_regression_is_the_least_squares_minimiser(dbasis, sigma, k):
    """The coefficients minimise the heat-kernel weighted error, checked by a direct least-squares
    minimisation of the double sum with the dense ``expm`` kernel; the weighted Fourier coefficients
    (the old answer, heat-kernel smoothing) are well above the minimum, because the Dirichlet kernel
    integrates to less than 1."""
    rng = np.random.default_rng(SEED + 20)
    y = rng.standard_normal(dbasis.n_points) + 2.0
    solve = _dense_objective(dbasis.domain)
    beta, J = solve(sigma, y, dbasis.eigenfunctions[:, :k])
    fit = heat_kernel_regression(y, dbasis, sigma, n_eigs=k)
    assert fit.n_eigs == k
    np.testing.assert_allclose(fit.coefficients, beta, rtol=1e-7, atol=1e-9 * np.abs(beta).max())
    np.testing.assert_allclose(fit.fitted, dbasis.eigenfunctions[:, :k] @ beta, atol=1e-8)
    smoothing = np.exp(-sigma * dbasis.eigenvalues[:k]) * fit.fourier_coefficients
    assert J(smoothing) > 1.02 * J(fit.coefficients)
    # the same minimiser from a truncated basis (its kernel integral then from the exact method)
    small = hksmooth.compute_eigenbasis(dbasis.domain, 70, bc="dirichlet")
    np.testing.assert_allclose(heat_kernel_regression(y, small, sigma, n_eigs=k).fitted,
                               dbasis.eigenfunctions[:, :k] @ beta, atol=1e-7)  # fits: signs of modes may differ


def test_dirichlet_regression_on_a_surface_with_boundary(rectangle_mesh):
    """The same on a triangulated rectangle (robust operator, lumped mass, boundary vertices eliminated)."""
    v, f = rectangle_mesh(2.0, 1.0, 12, 6)
    dom = hksmooth.Domain.from_mesh(v, f, laplacian="robust")
    basis = hksmooth.compute_eigenbasis(dom, 40, bc="dirichlet", lumped=True)
    y = np.sin(3 * v[:, 0]) + np.random.default_rng(SEED + 21).standard_normal(len(v)) * 0.3
    beta, J = _dense_objective(dom, lumped=True)(0.05, y, basis.eigenfunctions[:, :15])
    fit = heat_kernel_regression(y, basis, 0.05, n_eigs=15)
    np.testing.assert_allclose(fit.coefficients, beta, rtol=1e-6, atol=1e-8 * np.abs(beta).max())


def test_dirichlet_gcv_uses_the_minimisers_smoother(dbasis):
    """GCV of the Dirichlet minimiser: the RSS of its fit and the trace of its smoother matrix,
    the matrix built column by column from fits of the unit vectors (the fit is linear in Y)."""
    rng = np.random.default_rng(SEED + 22)
    y = dbasis.eigenfunctions[:, :4] @ np.array([3.0, 2, 1, 1]) + 0.3 * rng.standard_normal(dbasis.n_points)
    sel = select_degree(y, dbasis, sigma=0.05, criterion="gcv", max_degree=40)
    for k in (sel.degree, int(sel.degrees[3])):
        fit = heat_kernel_regression(y, dbasis, 0.05, n_eigs=k)
        S = heat_kernel_regression(np.eye(dbasis.n_points), dbasis, 0.05, n_eigs=k).fitted
        gcv = _mass_norm2(dbasis, fit.residuals) / dbasis.domain.measure / (1 - np.trace(S) / dbasis.n_points) ** 2
        i = list(sel.degrees).index(k)
        assert sel.curve[i] == pytest.approx(gcv, rel=1e-9)
        assert sel.rss[i] == pytest.approx(_mass_norm2(dbasis, fit.residuals), rel=1e-9)


def test_ftest_curve_is_the_nested_ols_f_test():
    """Issue 24: a mutant with ``n - k0`` for ``n - k1`` in the F denominator passed the suite.  On a
    40-point domain, where the two differ by up to 1/(n - k1) = 10 %, every p-value of the curve equals that
    of an independent nested least-squares F-test (``lstsq`` fits of the first k0 and k1 modes in the
    mass-weighted norm, ``scipy.stats.f``)."""
    from scipy import stats

    m = np.ones((8, 6), bool)
    m[5:, 4:] = False  # an L-shape less two corners: 40 voxels
    m[0, 0] = m[7, 0] = False
    dom = hksmooth.Domain.from_mask(m, spacing=(0.5, 0.4))
    basis = hksmooth.compute_eigenbasis(dom, dom.n_points)
    n = dom.n_points
    rng = np.random.default_rng(SEED + 30)
    y = basis.eigenfunctions[:, :6] @ np.array([3.0, 2, -2, 1.5, 1, 0.8]) + 0.4 * rng.standard_normal(n)
    sel = select_degree(y, basis, criterion="ftest", max_degree=n - 10)
    w = np.sqrt(dom.point_masses)
    rss = []
    for k in sel.degrees:
        X = w[:, None] * basis.eigenfunctions[:, :k]
        beta = np.linalg.lstsq(X, w * y, rcond=None)[0]
        rss.append(float(np.sum((w * y - X @ beta) ** 2)))
    np.testing.assert_allclose(sel.rss, rss, rtol=1e-9)
    for i in range(1, sel.degrees.size):
        k0, k1 = int(sel.degrees[i - 1]), int(sel.degrees[i])
        F = ((rss[i - 1] - rss[i]) / (k1 - k0)) / (rss[i] / (n - k1))
        assert sel.curve[i] == pytest.approx(stats.f.sf(F, k1 - k0, n - k1), rel=1e-8, abs=1e-300), i
    assert sel.degrees[-1] >= n - 12  # large k: n - k0 and n - k1 differ by 10 % there
