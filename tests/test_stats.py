"""Variance of smoothed noise, group tests with permutation FWER and FDR, filtrations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as la
from scipy import special, stats

import hksmooth
from hksmooth import (
    effective_smoothness,
    fdr_bh,
    glm_contrast,
    permutation_test,
    smoothed_noise_variance,
    two_sample_t,
    two_sample_test,
    variance_filtration,
    variance_reduction_ratio,
)
from hksmooth.errors import InputDataError, MemoryBudgetError

SEED = 20261214


# ------------------------------------------------------------------ domains
@pytest.fixture(scope="module")
def vbasis():
    """Complete basis of an irregular 2D voxel domain with anisotropic spacing."""
    m = np.ones((15, 13), bool)
    m[8:, 7:] = False
    m[3:5, 2:4] = False  # a hole
    d = hksmooth.Domain.from_mask(m, spacing=(0.5, 0.7))
    return hksmooth.compute_eigenbasis(d, d.n_points)


@pytest.fixture(scope="module")
def sbasis(rectangle_mesh):
    """Complete basis of a planar triangle mesh with the consistent (non-diagonal) mass."""
    v, f = rectangle_mesh(1.0, 0.8, 8, 6)
    v = v.copy()
    v[:, 2] = 0.05 * np.sin(3 * v[:, 0]) * np.cos(2 * v[:, 1])  # slightly curved
    d = hksmooth.Domain.from_mesh(v, f, laplacian="cotan")  # the FEM pair: consistent mass
    return hksmooth.compute_eigenbasis(d, d.n_points)


def _smoother(basis, sigma):
    """Dense S = Psi W Psi.T A (small domains only)."""
    Psi = basis.eigenfunctions
    w = np.exp(-sigma * basis.eigenvalues)
    return (Psi * w) @ (Psi.T @ basis.mass.toarray())


def _white_noise(basis, rng, n_rep, s2):
    """Samples of N(0, s2 A^-1), shape (n, n_rep)."""
    A = basis.mass.toarray()
    L = la.cholesky(A, lower=True)
    z = rng.standard_normal((basis.n_points, n_rep))
    return math.sqrt(s2) * la.solve_triangular(L.T, z, lower=False)


# ------------------------------------------------------------------ variance
@pytest.mark.parametrize("which", ["voxel", "surface"])
@pytest.mark.parametrize("noise", ["iid", "white"])
def test_variance_matches_monte_carlo(which, noise, vbasis, sbasis):
    """Sample variance of R = 4000 seeded replicates against the exact map.

    For Gaussian noise the sample variance has relative standard deviation
    sqrt(2 / (R - 1)) = 0.0224; every point must lie within 5 of them (0.112),
    and the mean relative deviation over the domain within 1 of them.
    """
    basis = vbasis if which == "voxel" else sbasis
    rng = np.random.default_rng(SEED)
    R, s2, sigma = 4000, 2.5, 0.02
    exact = smoothed_noise_variance(basis, sigma, noise=noise, noise_variance=s2)
    if noise == "iid":
        e = math.sqrt(s2) * rng.standard_normal((basis.n_points, R))
    else:
        e = _white_noise(basis, rng, R, s2)
    mc = hksmooth.heat_kernel_smooth(e, basis, sigma).var(axis=1, ddof=1)
    rel = mc / exact - 1
    sd = math.sqrt(2 / (R - 1))
    assert np.abs(rel).max() < 5 * sd
    assert abs(rel.mean()) < sd


@pytest.mark.parametrize("noise", ["iid", "white"])
def test_variance_equals_dense_formula(noise, vbasis, sbasis):
    """diag(S Cov(e) S.T) computed densely, on both domains and several sigmas."""
    for basis in (vbasis, sbasis):
        sig = [0.0, 0.01, 0.3]
        got = smoothed_noise_variance(basis, sig, noise=noise, noise_variance=0.7)
        assert got.shape == (basis.n_points, 3)
        A = basis.mass.toarray()
        cov_e = np.eye(basis.n_points) if noise == "iid" else np.linalg.inv(A)
        for i, s in enumerate(sig):
            S = _smoother(basis, s)
            np.testing.assert_allclose(got[:, i], 0.7 * np.diag(S @ cov_e @ S.T), rtol=1e-9, atol=1e-13)


def test_white_noise_variance_is_heat_kernel_diagonal_at_2sigma(vbasis, sbasis):
    for basis in (vbasis, sbasis):
        for s in (0.0, 0.005, 0.1, 2.0):
            np.testing.assert_allclose(
                smoothed_noise_variance(basis, s, noise="white"),
                hksmooth.heat_kernel_diagonal(basis, 2 * s),
                rtol=1e-12,
                atol=0,
            )
        np.testing.assert_allclose(
            smoothed_noise_variance(basis, 0.1, noise="white", noise_variance=3.0),
            3.0 * hksmooth.heat_kernel_diagonal(basis, 0.2),
            rtol=1e-12,
        )


def test_iid_on_voxels_is_white_noise_of_intensity_a_s2(vbasis):
    a = vbasis.domain.point_masses[0]
    np.testing.assert_allclose(
        smoothed_noise_variance(vbasis, 0.05, noise="iid", noise_variance=2.0),
        smoothed_noise_variance(vbasis, 0.05, noise="white", noise_variance=2.0 * a),
        rtol=1e-13,
    )


@pytest.mark.parametrize("connectivity", [6, 26])
@pytest.mark.parametrize("noise", ["iid", "white"])
def test_variance_non_increasing_in_sigma_on_voxel_graphs(noise, connectivity):
    """Theorem 5.1: V[K_sigma * e](p) <= V[K_tau * e](p) for tau <= sigma, at every point,
    and V[K_sigma * e] <= V[e] (ratio <= 1, equality at sigma = 0 with a complete basis)."""
    rng = np.random.default_rng(SEED + 1)
    m = np.zeros((9, 8, 6), bool)
    m[1:8, 1:7, 1:5] = rng.random((7, 6, 4)) < 0.8
    d = hksmooth.Domain.from_mask(m, spacing=(1.0, 1.2, 0.8), connectivity=connectivity)
    basis = hksmooth.compute_eigenbasis(d, d.n_points)
    sigmas = np.concatenate([[0.0], np.geomspace(1e-3, 1e3, 40)])
    var = smoothed_noise_variance(basis, sigmas, noise=noise)
    steps = np.diff(var, axis=1)
    assert np.all(steps <= 1e-13 * var[:, :-1])
    ratio = variance_reduction_ratio(basis, sigmas, noise=noise)
    np.testing.assert_allclose(ratio[:, 0], 1.0, rtol=1e-10)
    assert np.all(ratio <= 1.0 + 1e-10)
    # the limit: the variance of the piece mean, a s^2 / |piece| for iid noise
    if noise == "iid":
        sizes = np.bincount(d.component_labels)[d.component_labels]
        np.testing.assert_allclose(ratio[:, -1], 1.0 / sizes, rtol=1e-8)


def test_variance_reduction_ratio_white_with_consistent_mass(sbasis):
    ratio = variance_reduction_ratio(sbasis, [0.0, 0.05], noise="white")
    inv_diag = np.diag(np.linalg.inv(sbasis.mass.toarray()))
    np.testing.assert_allclose(ratio[:, 0], hksmooth.heat_kernel_diagonal(sbasis, 0.0) / inv_diag, rtol=1e-9)
    np.testing.assert_allclose(ratio[:, 0], 1.0, rtol=1e-9)  # complete basis: Psi Psi.T = A^-1
    assert np.all(ratio[:, 1] < 1)


def _every_basis_kind(rectangle_mesh):
    """One small domain of every kind the library builds, with every stiffness of the kind."""
    from hksmooth.fem.tetfem import box_tets

    v, f = rectangle_mesh(1.0, 0.8, 8, 6)
    m = np.ones((8, 7), bool)
    m[4:, 4:] = False
    W = np.zeros((6, 6))
    for i, j, w in [(0, 1, 1.0), (1, 2, 2.0), (2, 3, 0.5), (3, 4, 1.0), (4, 5, 3.0)]:
        W[i, j] = W[j, i] = w
    doms = {f"surface {lap}": hksmooth.Domain.from_mesh(v, f, laplacian=lap) for lap in ("cotan", "robust", "belkin")}
    doms["voxel"] = hksmooth.Domain.from_mask(m, spacing=(0.5, 0.7))
    doms["tet"] = hksmooth.Domain.from_tets(*box_tets((3, 3, 2)))
    doms["graph"] = hksmooth.Domain.from_graph(W)
    return doms


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
@pytest.mark.parametrize("lumped", [True, False])
def test_white_noise_ratio_on_every_basis_the_library_builds(rectangle_mesh, bc, lumped):
    """Issue 24 item 11: noise='white' on a Dirichlet basis with the consistent mass raised
    'Factor is exactly singular' (the mass's boundary rows are zero).  On every kind, stiffness,
    mass and bc: the ratio is diag(Psi W^2 Psi.T) / diag(A_ff^-1) on the unknowns (dense inverse of
    the unknowns' block), 1 at sigma 0 for a complete basis, below 1 after smoothing, 0 at the
    eliminated boundary points."""
    import warnings

    for name, dom in _every_basis_kind(rectangle_mesh).items():
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "the graph domain has no boundary", UserWarning)
            ops = dom.operators(bc, lumped=lumped)
            free = np.zeros(dom.n_points, bool)
            free[ops.free] = True
            basis = hksmooth.compute_eigenbasis(dom, free.sum(), bc=bc, lumped=lumped)
        ratio = variance_reduction_ratio(basis, [0.0, 0.05], noise="white")
        A_ff = ops.reduced[1].toarray()
        inv_diag = np.diag(np.linalg.inv(A_ff))
        Psi = basis.eigenfunctions[free]
        for j, sigma in enumerate((0.0, 0.05)):
            w = np.exp(-sigma * basis.eigenvalues)
            np.testing.assert_allclose(ratio[free, j], (Psi**2 @ w**2) / inv_diag, rtol=1e-9, err_msg=name)
        np.testing.assert_allclose(ratio[free, 0], 1.0, rtol=1e-9, err_msg=name)
        assert np.all(ratio[free, 1] < 1), name
        assert np.all(ratio[~free] == 0), name


def test_effective_fwhm_on_a_large_grid():
    """Smoothed white noise on a 30 x 30 voxel grid, measured away from the boundary.

    On the infinite lattice the neighbour correlation at bandwidth sigma is
    exactly I_1(4 sigma) / I_0(4 sigma) (the lattice heat kernel is a product
    of modified Bessel functions), which gives the lattice FWHM; the
    continuum value 4 sqrt(sigma ln 2) is within 4 % at sigma = 2 (h = 1).
    """
    m = np.ones((30, 30), bool)
    d = hksmooth.Domain.from_mask(m)
    basis = hksmooth.compute_eigenbasis(d, d.n_points)
    sigma = 2.0
    ij = np.argwhere(m)
    interior = np.all((ij >= 10) & (ij < 20), axis=1)
    sm = effective_smoothness(basis, sigma, where=interior)
    rho = special.ive(1, 4 * sigma) / special.ive(0, 4 * sigma)
    lattice = math.sqrt(4 * math.log(2) / (-2 * math.log(rho)))
    np.testing.assert_allclose(sm.fwhm, lattice, rtol=2e-3)
    assert sm.nominal_fwhm == pytest.approx(hksmooth.sigma_to_fwhm(sigma))
    assert sm.fwhm_mean == pytest.approx(sm.nominal_fwhm, rel=0.04)
    assert sm.resels == pytest.approx(d.measure / np.prod(sm.fwhm))
    # iid noise on voxels has the same correlation structure
    sm_iid = effective_smoothness(basis, sigma, noise="iid", where=interior)
    np.testing.assert_allclose(sm_iid.fwhm, sm.fwhm, rtol=1e-10)
    # more smoothing, fewer resels
    assert effective_smoothness(basis, 4.0).resels < effective_smoothness(basis, 2.0).resels


def test_effective_fwhm_per_axis_on_an_anisotropic_3d_grid():
    """Issue 24: a mutant that ignored the voxel size of axis 0 or 2 in the exact roughness passed the suite
    (every test grid had one spacing).  On a 10 x 9 x 6 grid of 0.8 x 1.0 x 1.5 voxels each axis has its
    own lattice value: the lattice kernel is a product of 1D ones, the neighbour correlation along axis a is
    I_1(4 sigma / h_a^2) / I_0(4 sigma / h_a^2), and FWHM_a = sqrt(4 ln 2 h_a^2 / (-2 ln rho_a)).  Pairs at
    least 3, 3 and 2 voxels from the boundary (the mirror images change rho by below 4e-5)."""
    shape, spacing, sigma = (10, 9, 6), np.array([0.8, 1.0, 1.5]), 0.25
    m = np.ones(shape, bool)
    d = hksmooth.Domain.from_mask(m, spacing=tuple(spacing))
    basis = hksmooth.compute_eigenbasis(d, d.n_points)
    ijk = np.argwhere(m)
    interior = np.all((ijk >= [3, 3, 2]) & (ijk < np.array(shape) - [3, 3, 2]), axis=1)
    x = 4 * sigma / spacing**2
    rho = special.ive(1, x) / special.ive(0, x)
    lattice = np.sqrt(4 * math.log(2) * spacing**2 / (-2 * np.log(rho)))
    # the kernel is nearly isotropic in length units: a roughness that took the pair
    # distance in voxels on an axis would be off there by the factor h_a (0.8 or 1.5)
    for noise in ("white", "iid"):
        sm = effective_smoothness(basis, sigma, noise=noise, where=interior)
        np.testing.assert_allclose(sm.fwhm, lattice, rtol=2e-4)
        assert sm.resels == pytest.approx(d.measure / np.prod(lattice), rel=1e-3)


def test_effective_fwhm_from_residuals_matches_the_lattice_kernel():
    """Smoothness estimated from smoothed white-noise fields, without an eigenbasis.

    32 fields on the 64 x 64 interior of a 96 x 96 grid (about 200 resels
    each): the pooled estimate has a sampling error near 1 % (measured over
    seeds), so 5 % separates it from a bandwidth off by 25 % (FWHM off by 12 %)
    and from no smoothing at all.
    """
    n = 96
    m = np.ones((n, n), bool)
    d = hksmooth.Domain.from_mask(m)
    ij = np.argwhere(m)
    interior = np.all((ij >= 16) & (ij < n - 16), axis=1)
    sigma = 2.0
    rho = special.ive(1, 4 * sigma) / special.ive(0, 4 * sigma)
    lattice = math.sqrt(4 * math.log(2) / (-2 * math.log(rho)))
    noise = np.random.default_rng(SEED).standard_normal((d.n_points, 32))
    fields = hksmooth.heat_kernel_smooth(noise, d, [sigma, 1.25 * sigma], method="exact")
    sm = effective_smoothness(d, sigma, residuals=fields[:, :, 0], where=interior)
    np.testing.assert_allclose(sm.fwhm, lattice, rtol=0.05)
    assert sm.nominal_fwhm == pytest.approx(hksmooth.sigma_to_fwhm(sigma))
    assert sm.resels == pytest.approx(d.measure / np.prod(sm.fwhm))
    wider = effective_smoothness(d, None, residuals=fields[:, :, 1], where=interior)
    assert np.all(wider.fwhm > 1.06 * lattice) and math.isnan(wider.nominal_fwhm)
    raw = effective_smoothness(d, sigma, residuals=noise, where=interior)
    assert np.all(raw.fwhm < 0.5 * lattice)  # white noise: neighbours uncorrelated
    # the scale of the residuals does not matter; a basis gives its domain
    scaled = effective_smoothness(d, sigma, residuals=1e3 * fields[:, :, 0], where=interior)
    np.testing.assert_allclose(scaled.fwhm, sm.fwhm, rtol=1e-12)
    with pytest.raises(InputDataError, match=r"shape \(\d+, m\)"):
        effective_smoothness(d, sigma, residuals=fields[:, 0, 0])
    with pytest.raises(InputDataError, match="Eigenbasis"):
        effective_smoothness(d, sigma)


def test_effective_fwhm_anisotropic_and_surface(vbasis, sbasis):
    sm = effective_smoothness(vbasis, 0.5)
    assert sm.fwhm.shape == (2,) and np.all(np.isfinite(sm.fwhm)) and sm.resels > 0
    ss = effective_smoothness(sbasis, 0.01)
    assert ss.fwhm.shape == (1,) and ss.resels == pytest.approx(sbasis.domain.measure / ss.fwhm_mean**2)


def test_variance_bad_input(vbasis):
    with pytest.raises(InputDataError, match="noise"):
        smoothed_noise_variance(vbasis, 0.1, noise="pink")
    with pytest.raises(InputDataError, match="noise_variance"):
        smoothed_noise_variance(vbasis, 0.1, noise_variance=0)
    with pytest.raises(InputDataError, match="sigma"):
        smoothed_noise_variance(vbasis, -0.1)
    with pytest.raises(InputDataError, match="Eigenbasis"):
        smoothed_noise_variance(np.eye(3), 0.1)
    with pytest.raises(InputDataError, match="one sigma"):
        effective_smoothness(vbasis, [0.1, 0.2])


def test_inverse_mass_diagonal_refuses_huge_consistent_mass(monkeypatch, sbasis):
    from hksmooth.analysis import variance as st

    monkeypatch.setattr(st, "_MAX_INVERSE_DIAGONAL_POINTS", 10)
    with pytest.raises(MemoryBudgetError, match="lumped"):
        variance_reduction_ratio(sbasis, 0.1, noise="white")


# ---------------------------------------------------------------- group tests
def _null_fields(basis, rng, n_subjects, sigma):
    """Smoothed white-noise fields, shape (n_subjects, n)."""
    e = rng.standard_normal((basis.n_points, n_subjects)) / np.sqrt(basis.domain.point_masses)[:, None]
    return hksmooth.heat_kernel_smooth(e, basis, sigma).T


def test_two_sample_t_matches_scipy():
    rng = np.random.default_rng(SEED + 2)
    a = rng.normal(0.3, 1.0, (7, 50))
    b = rng.normal(0.0, 1.0, (9, 50))
    t, df = two_sample_t(a, b)
    ref = stats.ttest_ind(a, b, axis=0, equal_var=True)
    np.testing.assert_allclose(t, ref.statistic, rtol=1e-12)
    assert df == 14
    res = two_sample_test(a, b, n_perm=9, seed=0)
    np.testing.assert_allclose(res.t, ref.statistic, rtol=1e-12)
    np.testing.assert_allclose(res.p_uncorrected, ref.pvalue, rtol=1e-9)


def test_glm_contrast_matches_least_squares():
    rng = np.random.default_rng(SEED + 3)
    N = 20
    age = rng.normal(40, 10, N)
    g = np.repeat([1.0, 0.0], 10)
    X = np.column_stack([np.ones(N), g, age])
    Y = rng.standard_normal((N, 30)) + 0.05 * age[:, None]
    c = np.array([0.0, 1.0, 0.0])
    res = glm_contrast(Y, X, c)
    beta, rss, _, _ = np.linalg.lstsq(X, Y, rcond=None)
    df = N - 3
    se = np.sqrt(rss / df * (c @ np.linalg.inv(X.T @ X) @ c))
    np.testing.assert_allclose(res.beta, beta, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(res.t, (c @ beta) / se, rtol=1e-10)
    assert res.df == df
    # the two-group design without covariates is the two-sample t
    t2, _ = two_sample_t(Y[:10], Y[10:])
    np.testing.assert_allclose(glm_contrast(Y, X[:, :2], [0, 1]).t, t2, rtol=1e-10)
    perm = permutation_test(Y, X, c, n_perm=19, seed=1)
    np.testing.assert_allclose(perm.t, res.t, rtol=1e-10)


@pytest.mark.parametrize("n_a, n_b", [(5, 11), (3, 13), (3, 3)])
def test_identical_subjects_give_t_zero_and_p_one(n_a, n_b):
    """Issue 24 item 8: byte-identical subjects have zero variance: t 0 and p 1 in
    every test and tail (rounding divided by rounding gave |t| 9.3, p 2e-7).

    The first 40 points are identical across subjects; the other 20 carry real
    noise (relative SD 1e-9, far above rounding), whose t must still be scipy's.
    (3, 3) has 20 labellings: the exact path, with its probe columns.
    """
    rng = np.random.default_rng(SEED + 30)
    N = n_a + n_b
    y = (rng.standard_normal(60) * 0.3 + 1.0) * 1e3  # no dyadic values: the means round
    Y = np.tile(y, (N, 1))
    Y[:, 40:] *= 1.0 + 1e-9 * rng.standard_normal((N, 20))
    flat = np.arange(60) < 40
    a, b = Y[:n_a], Y[n_a:]
    ref = stats.ttest_ind(a[:, 40:], b[:, 40:], axis=0, equal_var=True)
    t, _ = two_sample_t(a, b)
    assert np.all(t[flat] == 0)
    np.testing.assert_allclose(t[~flat], ref.statistic, atol=1e-5)  # rounding of 1e3 at SD 1e-6
    X = np.column_stack([np.ones(N), np.linspace(20, 60, N)])  # a covariate: a GLM slope
    for res in (glm_contrast(Y, X, [0, 1]),):
        assert np.all(res.t[flat] == 0) and np.all(res.se[flat] == 0)
    for tail in ("two-sided", "greater", "less"):
        for res in (two_sample_test(a, b, n_perm=49, seed=1, tail=tail),
                    permutation_test(Y, X, [0, 1], n_perm=49, seed=1, tail=tail),
                    hksmooth.paired_test(Y, Y * (1 + 1e-16), n_perm=49, seed=1, tail=tail)):
            assert np.all(res.t[flat] == 0), tail
            assert np.all(res.p_uncorrected[flat] == 1) and np.all(res.p_fwer[flat] == 1), tail
            assert not res.significant[flat].any()
    res = two_sample_test(a, b, n_perm=49, seed=1)
    np.testing.assert_allclose(res.t[~flat], ref.statistic, atol=1e-5)
    np.testing.assert_allclose(res.p_uncorrected[~flat], ref.pvalue, atol=1e-5)


def test_fwer_under_the_null_is_nominal(vbasis):
    """200 seeded simulated studies with no effect: the FWER is 0.05 within binomial error.

    Each study: 8 + 8 subjects, smoothed white noise (sigma 0.1) on the
    149-voxel domain, 199 random permutations (so p_fwer is a multiple of
    1/200 and P(p_fwer <= 0.05) = 0.05 exactly for an exact test).  The
    number of studies with a false positive anywhere is Binomial(200, 0.05);
    it must lie in the central 99.9 % interval.
    """
    rng = np.random.default_rng(SEED + 4)
    n_sim, n_perm = 200, 199
    fields = _null_fields(vbasis, rng, 16 * n_sim, 0.1).reshape(n_sim, 16, -1)
    hits = 0
    for i in range(n_sim):
        res = two_sample_test(fields[i, :8], fields[i, 8:], n_perm=n_perm, seed=1000 + i)
        hits += bool(np.any(res.p_fwer <= 0.05))
    lo, hi = stats.binom.ppf(0.0005, n_sim, 0.05), stats.binom.isf(0.0005, n_sim, 0.05)
    assert lo <= hits <= hi, f"FWER {hits / n_sim:.3f} outside [{lo / n_sim:.3f}, {hi / n_sim:.3f}]"


def test_fwer_under_the_null_with_a_nuisance_covariate(vbasis):
    """Freedman-Lane keeps the FWER when a covariate explains much of the data."""
    rng = np.random.default_rng(SEED + 5)
    n_sim, N = 100, 14
    hits = 0
    for i in range(n_sim):
        age = rng.normal(0, 1, N)
        X = np.column_stack([np.ones(N), np.repeat([1.0, 0.0], N // 2), age])
        Y = _null_fields(vbasis, rng, N, 0.1) + 2.0 * age[:, None]
        res = permutation_test(Y, X, [0, 1, 0], n_perm=99, seed=i)
        hits += bool(np.any(res.p_fwer <= 0.05))
    lo, hi = stats.binom.ppf(0.0005, n_sim, 0.05), stats.binom.isf(0.0005, n_sim, 0.05)
    assert lo <= hits <= hi


def test_injected_effect_is_found(vbasis):
    rng = np.random.default_rng(SEED + 6)
    d = vbasis.domain
    centre = d.points[np.argmin(np.sum((d.points - [2.0, 6.0]) ** 2, axis=1))]
    region = np.sum((d.points - centre) ** 2, axis=1) <= 1.2**2
    a = _null_fields(vbasis, rng, 10, 0.05)
    b = _null_fields(vbasis, rng, 10, 0.05)
    sd = a.std()
    a[:, region] += 2.0 * sd
    res = two_sample_test(a, b, n_perm=499, seed=3, tail="greater")
    assert res.significant[region].mean() > 0.5
    assert res.p_fwer[region].min() <= 1 / 500 + 1e-12
    assert res.t[region].mean() > 4
    # the FWER threshold is exactly the boundary of significance
    np.testing.assert_array_equal(res.significant, res.t > res.threshold)
    assert np.mean(res.p_fdr[region] <= 0.05) > 0.8
    assert np.sum(res.p_fdr <= 0.05) >= np.sum(res.significant)  # BH is the less conservative here
    # tails: "less" on negated data is "greater" on the data (same permutations)
    negated = two_sample_test(-a, -b, n_perm=499, seed=3, tail="less")
    np.testing.assert_allclose(negated.p_fwer, res.p_fwer)
    np.testing.assert_allclose(negated.t, -res.t, rtol=1e-12)
    two = two_sample_test(a, b, n_perm=499, seed=3)
    pos = res.t > 0
    assert np.all(two.p_fwer[pos] >= res.p_fwer[pos] - 1e-12)  # two-sided is the more conservative


def test_permutations_are_seeded():
    rng = np.random.default_rng(SEED + 7)
    a, b = rng.standard_normal((6, 40)), rng.standard_normal((5, 40))
    r1 = two_sample_test(a, b, n_perm=50, seed=11)
    r2 = two_sample_test(a, b, n_perm=50, seed=11)
    r3 = two_sample_test(a, b, n_perm=50, seed=12)
    np.testing.assert_array_equal(r1.max_null, r2.max_null)
    np.testing.assert_array_equal(r1.p_fwer, r2.p_fwer)
    assert not np.array_equal(r1.max_null, r3.max_null)
    assert r1.max_null.shape == (50,)
    assert np.all(r1.p_fwer >= 1 / 51) and np.all(r1.p_fwer <= 1)
    # p_fwer >= p of every point's own null; the largest statistic has the smallest p
    assert r1.p_fwer[np.argmax(np.abs(r1.t))] == r1.p_fwer.min()


def test_fdr_bh_known_values():
    p = np.array([0.01, 0.04, 0.03, 0.005, 0.5])
    np.testing.assert_allclose(fdr_bh(p), [0.025, 0.05, 0.05, 0.025, 0.5])
    assert fdr_bh(np.array([[0.2, 0.9]])).shape == (1, 2)
    q = fdr_bh(np.random.default_rng(0).random(1000))
    assert np.all((q >= 0) & (q <= 1))
    with pytest.raises(InputDataError):
        fdr_bh([0.1, np.nan])
    with pytest.raises(InputDataError):
        fdr_bh([1.5])


def test_group_test_bad_input():
    rng = np.random.default_rng(SEED + 8)
    a, b = rng.standard_normal((4, 10)), rng.standard_normal((3, 10))
    with pytest.raises(InputDataError, match="at least 2"):
        two_sample_test(a[:1], b)
    with pytest.raises(InputDataError, match="at least 2"):
        two_sample_t(a, b[:1])
    with pytest.raises(InputDataError, match="n_perm"):
        two_sample_test(a, b, n_perm=0)
    with pytest.raises(InputDataError, match="n_perm"):
        two_sample_test(a, b, n_perm=2.5)
    bad = a.copy()
    bad[2, 7] = np.nan
    with pytest.raises(InputDataError, match="NaN.*subject 2, point 7"):
        two_sample_test(bad, b)
    with pytest.raises(InputDataError, match="numbers of points"):
        two_sample_test(a, b[:, :9])
    with pytest.raises(InputDataError, match="tail"):
        two_sample_test(a, b, tail="both")
    X = np.ones((7, 1))
    with pytest.raises(InputDataError, match="contrast"):
        glm_contrast(np.vstack([a, b]), X, [1, 2])
    with pytest.raises(InputDataError, match="degrees of freedom"):
        glm_contrast(np.vstack([a, b])[:2], np.eye(2), [1, -1])
    Xc = np.column_stack([np.ones(7), np.ones(7)])
    with pytest.raises(InputDataError, match="estimable"):
        glm_contrast(np.vstack([a, b]), Xc, [1, -1])


# ---------------------------------------------------------------- filtration
@pytest.mark.parametrize("noise", ["iid", "white"])
def test_filtration_is_nested_for_every_threshold(noise):
    """Theorems 5.3-5.4: B_sigma = {V[K_sigma * Y] <= h} grows with sigma, for every h."""
    rng = np.random.default_rng(SEED + 9)
    m = np.zeros((10, 9, 5), bool)
    m[1:9, 1:8, 1:4] = rng.random((8, 7, 3)) < 0.85
    d = hksmooth.Domain.from_mask(m, spacing=(1.0, 0.9, 1.3), connectivity=18)
    basis = hksmooth.compute_eigenbasis(d, d.n_points)
    sigmas = np.geomspace(0.01, 100, 25)
    var = smoothed_noise_variance(basis, sigmas, noise=noise)
    # every distinct variance value is a threshold (all the sets that can occur) plus random ones
    thresholds = np.concatenate([np.unique(var), rng.uniform(var.min(), var.max(), 50)])
    filt = variance_filtration(basis, sigmas[::-1], thresholds, noise=noise)
    assert np.all(np.diff(filt.sigmas) > 0)  # sorted
    assert filt.masks.shape == (np.unique(thresholds).size, sigmas.size, d.n_points)
    assert filt.is_nested()
    sizes = filt.sizes()
    assert np.all(np.diff(sizes, axis=1) >= 0) and np.all(np.diff(sizes, axis=0) >= 0)
    # the sets are what they claim to be
    j = 7
    np.testing.assert_array_equal(filt.masks[:, j], var[:, j][None, :] <= filt.thresholds[:, None])
    assert sizes[:, -1].max() == d.n_points and sizes[0, 0] <= 1


def test_filtration_bad_thresholds(vbasis):
    with pytest.raises(InputDataError, match="thresholds"):
        variance_filtration(vbasis, [0.1, 1.0], [np.nan])


def test_permutation_null_matches_brute_force():
    """The vectorised Freedman-Lane engine against refitting every permuted data set."""
    rng = np.random.default_rng(SEED + 10)
    N, n, n_perm = 12, 25, 30
    age = rng.normal(0, 1, N)
    X = np.column_stack([np.ones(N), np.repeat([1.0, 0.0], N // 2), age])
    Y = rng.standard_normal((N, n)) + 1.5 * age[:, None]
    c = np.array([0.0, 1.0, 0.0])
    res = permutation_test(Y, X, c, n_perm=n_perm, seed=5)
    # nuisance model: intercept and age
    Z = X[:, [0, 2]]
    Yz = Z @ np.linalg.lstsq(Z, Y, rcond=None)[0]
    Rz = Y - Yz
    perms = np.random.default_rng(5).permuted(np.tile(np.arange(N), (n_perm, 1)), axis=1)
    brute = [np.abs(glm_contrast(Yz + Rz[p], X, c).t).max() for p in perms]
    np.testing.assert_allclose(res.max_null, brute, rtol=1e-9)
