"""Chung and Wang's theorems for discrete heat-kernel smoothing.

``K_sigma * f = Psi exp(-sigma Lambda) Psi.T A f``.  Each property is tested on
generated inputs (hypothesis, derandomised) or fixed seeds, with the tolerance
stated where it is used.  Properties that need a positive kernel (L1 and
L-infinity contraction, maximum principle) hold on voxel graphs and on
non-negative-weight meshes with a lumped mass; they are shown to fail on a
mesh of obtuse triangles (negative cotan weights).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as la
from hypothesis import given, settings
from hypothesis import strategies as st

from strategies import values_for, voxel_domains

from hksmooth import Domain, compute_eigenbasis, heat_kernel, heat_kernel_diagonal, heat_kernel_smooth

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True)
ROUNDING = 1e-10  # relative tolerance of identities that hold to rounding


# --------------------------------------------------------------- strategies
sigmas = st.floats(1e-3, 5.0)


def full_basis(dom, bc="neumann", lumped=False):
    n_free = len(dom.operators(bc).free)
    return compute_eigenbasis(dom, n_free, bc=bc, lumped=lumped)


def smoothing_matrix(basis, sigma):
    """``M`` with ``K_sigma * f = M f`` (dense)."""
    return heat_kernel(basis, sigma) @ basis.mass


def lp_norm(u, masses, p):
    if p == np.inf:
        return float(np.abs(u).max())
    return float((masses @ np.abs(u) ** p) ** (1.0 / p))


# ---------------------------------------------------------- conservation
@SETTINGS
@given(st.data())
def test_neumann_conserves_the_integral(data):
    dom = data.draw(voxel_domains())
    f = data.draw(values_for(dom.n_points))
    sigma = data.draw(sigmas)
    basis = full_basis(dom)
    A = basis.mass
    g = heat_kernel_smooth(f, basis, sigma)
    scale = float(np.abs(A @ f).sum()) + 1e-300
    assert abs(np.sum(A @ g) - np.sum(A @ f)) <= ROUNDING * scale
    # also per connected piece (the piece indicators are in the kernel of C)
    for c in range(dom.n_components):
        piece = dom.component_labels == c
        assert abs(np.sum((A @ g)[piece]) - np.sum((A @ f)[piece])) <= ROUNDING * scale
    # a truncated basis that keeps the zero modes conserves it too
    k = min(dom.n_points, dom.n_components + 2)
    truncated = compute_eigenbasis(dom, k)
    g = heat_kernel_smooth(f, truncated, sigma)
    assert abs(np.sum(A @ g) - np.sum(A @ f)) <= ROUNDING * scale


@pytest.mark.parametrize("lumped", [False, True])
def test_neumann_conserves_the_integral_on_surfaces(icosphere, rectangle_mesh, obtuse_mesh, lumped):
    rng = np.random.default_rng(11)
    for vertices, faces in (icosphere(1.3, 2), rectangle_mesh(1.0, 1.5, 8, 12), obtuse_mesh):
        dom = Domain.from_mesh(vertices, faces)
        basis = compute_eigenbasis(dom, 20, lumped=lumped)
        f = rng.standard_normal(dom.n_points) + 2.0
        for sigma in (1e-3, 0.1, 3.0):
            g = heat_kernel_smooth(f, basis, sigma)
            np.testing.assert_allclose(np.sum(basis.mass @ g), np.sum(basis.mass @ f), rtol=ROUNDING)


def test_dirichlet_leaks_heat(lshape_mask):
    dom = Domain.from_mask(lshape_mask(1 / 4), spacing=0.25)
    basis = full_basis(dom, "dirichlet")
    f = np.random.default_rng(2).uniform(0.0, 1.0, dom.n_points)
    A = basis.mass
    previous = np.sum(A @ f)
    for sigma in (1e-3, 1e-2, 0.1, 1.0):
        total = np.sum(A @ heat_kernel_smooth(f, basis, sigma))
        assert 0 < total < previous
        previous = total
    # at large sigma the integral decays like exp(-lambda_1 sigma)
    t1, t2 = (np.sum(A @ heat_kernel_smooth(f, basis, s)) for s in (2.0, 2.5))
    np.testing.assert_allclose(t2 / t1, math.exp(-0.5 * basis.eigenvalues[0]), rtol=1e-3)


# ------------------------------------------------------------- contraction
@SETTINGS
@given(st.data())
def test_lp_contraction_and_maximum_principle_on_voxel_graphs(data):
    dom = data.draw(voxel_domains())
    bc = data.draw(st.sampled_from(["neumann", "dirichlet"]))
    f = data.draw(values_for(dom.n_points))
    sigma = data.draw(sigmas)
    basis = full_basis(dom, bc)
    masses = dom.point_masses
    g = heat_kernel_smooth(f, basis, sigma)
    fmax = float(np.abs(f).max())
    for p in (1, 1.5, 2, 3, np.inf):
        assert lp_norm(g, masses, p) <= lp_norm(f, masses, p) * (1 + ROUNDING) + 1e-12 * fmax
    M = smoothing_matrix(basis, sigma)
    assert M.min() >= -1e-12  # a positive kernel
    rows = M.sum(axis=1)
    if bc == "neumann":
        np.testing.assert_allclose(rows, 1.0, rtol=ROUNDING)
        # maximum principle within every piece
        for c in range(dom.n_components):
            piece = dom.component_labels == c
            assert g[piece].max() <= f[piece].max() + 1e-10 * (fmax + 1)
            assert g[piece].min() >= f[piece].min() - 1e-10 * (fmax + 1)
    else:
        assert np.all(rows <= 1.0 + ROUNDING) and rows.min() < 1.0
        # maximum principle with the boundary value 0
        assert g.max() <= max(f.max(), 0.0) + 1e-10 * (fmax + 1)
        assert g.min() >= min(f.min(), 0.0) - 1e-10 * (fmax + 1)


@SETTINGS
@given(sigma=sigmas, seed=st.integers(0, 2**32 - 1))
def test_l2_contraction_holds_for_any_mesh(obtuse_mesh, rectangle_mesh, sigma, seed):
    """``||K f||_A <= ||f||_A`` needs only ``C >= 0``: it holds even with obtuse triangles."""
    rng = np.random.default_rng(seed)
    for vertices, faces in (obtuse_mesh, rectangle_mesh(1.0, 1.0, 5, 5)):
        dom = Domain.from_mesh(vertices, faces)
        for lumped in (False, True):
            basis = full_basis(dom, lumped=lumped)
            f = rng.standard_normal(dom.n_points)
            g = heat_kernel_smooth(f, basis, sigma)
            A = basis.mass
            assert g @ (A @ g) <= (f @ (A @ f)) * (1 + ROUNDING)


# -------------------------------------------- positivity needs non-negative weights
@pytest.mark.parametrize("sigma", [1e-3, 1e-2, 0.1])
def test_positivity_holds_for_nonnegative_weights_with_lumped_mass(rectangle_mesh, sigma):
    dom = Domain.from_mesh(*rectangle_mesh(1.0, 1.5, 6, 9))
    C = dom.operators("neumann").stiffness.toarray()
    assert (C - np.diag(np.diag(C))).max() <= 1e-12  # all cotan weights >= 0
    basis = full_basis(dom, lumped=True)
    M = smoothing_matrix(basis, sigma)
    assert M.min() >= -1e-12
    f = np.zeros(dom.n_points)
    f[17] = 1.0
    g = heat_kernel_smooth(f, basis, sigma)
    assert g.min() >= -1e-12 and g.max() <= 1.0


@pytest.mark.parametrize("lumped", [False, True])
def test_obtuse_triangles_violate_positivity_and_the_maximum_principle(obtuse_mesh, lumped):
    dom = Domain.from_mesh(*obtuse_mesh, laplacian="cotan")
    C = dom.operators("neumann").stiffness.toarray()
    off = C - np.diag(np.diag(C))
    assert off.max() > 1.0  # negative cotan weights (positive off-diagonal stiffness)
    basis = full_basis(dom, lumped=lumped)
    sigma = 1e-2
    # a unit delta at a bottom vertex goes negative elsewhere: K is not positive
    f = np.zeros(dom.n_points)
    f[3] = 1.0
    g = heat_kernel_smooth(f, basis, sigma)
    assert g.min() < -1e-2 * g.max()  # measured -0.026 (lumped) / -0.056 (consistent) vs max <= 0.3
    assert g.min() < f.min()  # the maximum principle fails
    # and L-infinity contraction fails: f = sign of the kernel row
    M = smoothing_matrix(basis, sigma)
    p = int(np.argmax(np.abs(M).sum(axis=1)))
    h = np.sign(M[p])
    assert np.abs(h).max() == 1.0
    assert abs(heat_kernel_smooth(h, basis, sigma)[p]) > 1.1  # measured 1.52 / 1.73
    # while the integral is still conserved and rows still sum to 1
    np.testing.assert_allclose(M.sum(axis=1), 1.0, rtol=ROUNDING)


def test_consistent_mass_is_not_positive_even_with_nonnegative_weights(rectangle_mesh):
    """The maximum principle is a property of the lumped mass: the consistent mass
    breaks it at small sigma although every cotan weight is non-negative."""
    dom = Domain.from_mesh(*rectangle_mesh(1.0, 1.5, 6, 9), laplacian="cotan")
    basis = full_basis(dom, lumped=False)
    assert smoothing_matrix(basis, 1e-3).min() < -1e-2  # measured -0.086


# ---------------------------------------------------------------- semigroup
@SETTINGS
@given(st.data())
def test_semigroup(data):
    dom = data.draw(voxel_domains())
    f = data.draw(values_for(dom.n_points))
    s, t = data.draw(sigmas), data.draw(sigmas)
    bc = data.draw(st.sampled_from(["neumann", "dirichlet"]))
    n = len(dom.operators(bc).free)
    k = data.draw(st.integers(1, n))
    basis = compute_eigenbasis(dom, k, bc=bc)  # the semigroup law holds for any truncation
    twice = heat_kernel_smooth(heat_kernel_smooth(f, basis, s), basis, t)
    once = heat_kernel_smooth(f, basis, s + t)
    scale = float(np.abs(f).max()) + 1e-300
    assert np.abs(twice - once).max() <= ROUNDING * scale
    # kernels: int K_s(p, r) K_t(r, q) dmu(r) = K_{s+t}(p, q)
    Ks, Kt, Kst = (heat_kernel(basis, x) for x in (s, t, s + t))
    composed = Ks @ (basis.mass @ Kt)
    bound = np.abs(Ks).max() * np.abs(Kt).max() * dom.measure  # bounds every entry of the product
    assert np.abs(composed - Kst).max() <= ROUNDING * bound


def test_semigroup_on_a_surface_with_consistent_mass(icosphere):
    dom = Domain.from_mesh(*icosphere(1.0, 2))
    basis = compute_eigenbasis(dom, 49)
    f = np.random.default_rng(4).standard_normal(dom.n_points)
    for s, t in ((0.01, 0.02), (0.3, 0.05), (1.0, 2.0)):
        twice = heat_kernel_smooth(heat_kernel_smooth(f, basis, s), basis, t)
        np.testing.assert_allclose(twice, heat_kernel_smooth(f, basis, s + t), rtol=0, atol=ROUNDING * np.abs(f).max())
    # a sequence of sigmas gives the same as one at a time
    many = heat_kernel_smooth(f, basis, [0.01, 0.5])
    assert many.shape == (dom.n_points, 2)
    np.testing.assert_allclose(many[:, 1], heat_kernel_smooth(f, basis, 0.5), atol=1e-13)


# ------------------------------------------------------ large-sigma limit
def two_piece_mask():
    mask = np.zeros((12, 17), bool)
    mask[1:4, 1:15] = True  # a 3 x 14 bar: the smallest non-zero eigenvalue
    mask[6:10, 2:5] = True  # a 4 x 3 block ...
    mask[8:10, 5:7] = True  # ... with a foot: an L, no symmetry
    return mask


@pytest.mark.parametrize("spacing", [(1.0, 1.0), (0.5, 0.8)])
def test_convergence_to_the_component_means_at_rate_lambda1(spacing):
    dom = Domain.from_mask(two_piece_mask(), spacing=spacing)
    assert dom.n_components == 2
    basis = full_basis(dom)
    lam = basis.eigenvalues
    assert np.all(lam[:2] == 0) and lam[2] > 0
    lam1, lam2 = lam[2], lam[3]  # first non-zero eigenvalue (of either piece) and the next
    assert lam2 - lam1 > 2.0 * lam1  # simple and well separated (measured 2.95 lambda_1)
    A = basis.mass
    labels = dom.component_labels
    rng = np.random.default_rng(8)
    f = rng.standard_normal(dom.n_points) + 3.0 * labels
    masses = dom.point_masses
    means = np.array([masses[labels == c] @ f[labels == c] / masses[labels == c].sum() for c in range(2)])[labels]

    def deviation(sigma):
        d = heat_kernel_smooth(f, basis, sigma) - means
        return math.sqrt(d @ (A @ d))

    # the next mode's share of the ratio is ~exp(-2 (lam2 - lam1) s1) < 1e-6
    s1 = 7.0 / (lam2 - lam1)
    s2 = s1 + 2.0 / lam1
    ratio = deviation(s2) / deviation(s1)
    np.testing.assert_allclose(ratio, math.exp(-lam1 * (s2 - s1)), rtol=1e-4)
    # the mean itself is reached
    far = heat_kernel_smooth(f, basis, 40.0 / lam1)
    np.testing.assert_allclose(far, means, rtol=0, atol=1e-10 * np.abs(f).max())
    # and the deviation never grows
    devs = [deviation(s) for s in np.geomspace(1e-2, 40.0 / lam1, 12)]
    assert np.all(np.diff(devs) < 0)


@SETTINGS
@given(st.data())
def test_large_sigma_gives_the_mean_of_every_piece(data):
    dom = data.draw(voxel_domains())
    f = data.draw(values_for(dom.n_points))
    basis = full_basis(dom)
    lam = basis.eigenvalues
    nonzero = lam[lam > 0]
    sigma = 60.0 / nonzero.min() if nonzero.size else 1.0
    g = heat_kernel_smooth(f, basis, sigma)
    labels, masses = dom.component_labels, dom.point_masses
    assert np.count_nonzero(lam == 0) == dom.n_components
    for c in range(dom.n_components):
        piece = labels == c
        mean = masses[piece] @ f[piece] / masses[piece].sum()
        assert np.abs(g[piece] - mean).max() <= 1e-9 * (np.abs(f).max() + 1)


# ------------------------------------------------------- small-sigma limit
@SETTINGS
@given(st.data())
def test_identity_as_sigma_goes_to_zero(data):
    dom = data.draw(voxel_domains())
    f = data.draw(values_for(dom.n_points))
    bc = data.draw(st.sampled_from(["neumann", "dirichlet"]))
    basis = full_basis(dom, bc)
    scale = float(np.abs(f).max()) + 1e-300
    assert np.abs(heat_kernel_smooth(f, basis, 0.0) - f).max() <= ROUNDING * scale
    C, A, _, _, _ = dom.operators(bc)
    a = dom.point_masses
    Lf = (C @ f) / a  # A^-1 C f
    norm = lambda u: math.sqrt(a @ u**2)  # noqa: E731
    for sigma in (1e-2, 1e-4, 1e-6):
        err = norm(heat_kernel_smooth(f, basis, sigma) - f)
        # 1 - exp(-sigma lambda) <= sigma lambda, mode by mode
        assert err <= sigma * norm(Lf) * (1 + 1e-6) + ROUNDING * norm(f)


def test_identity_needs_the_full_basis(lshape_mask):
    dom = Domain.from_mask(lshape_mask(1 / 4))
    f = np.random.default_rng(5).standard_normal(dom.n_points)
    truncated = compute_eigenbasis(dom, 10)
    p = heat_kernel_smooth(f, truncated, 0.0)
    assert np.abs(p - f).max() > 0.1  # sigma = 0 is only the projection onto the modes
    np.testing.assert_allclose(heat_kernel_smooth(p, truncated, 0.0), p, atol=1e-12)  # ... which is idempotent


# -------------------------------------------------------------- variance
def monte_carlo_variance(M, noise, replicates, rng):
    Y = M @ noise(rng, replicates)  # (n, replicates)
    return Y.var(axis=1, ddof=1)


@pytest.mark.parametrize("noise_kind", ["gaussian", "uniform"])
@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_variance_of_smoothed_iid_noise(lshape_mask, noise_kind, bc):
    dom = Domain.from_mask(lshape_mask(1 / 4), spacing=0.25)
    basis = full_basis(dom, bc)
    sigma, s = 0.01, 1.7
    M = smoothing_matrix(basis, sigma)
    exact = s**2 * np.sum(M**2, axis=1)  # Var[(K*e)(p)] = s^2 sum_q (K A)_pq^2
    assert np.all(exact <= s**2 * (1 + ROUNDING))  # V[K*Y] <= V[Y]
    assert np.all(exact < 0.8 * s**2)  # ... strictly, at every point
    R = 4000
    if noise_kind == "gaussian":
        noise = lambda rng, r: s * rng.standard_normal((dom.n_points, r))  # noqa: E731
    else:
        half = s * math.sqrt(3.0)
        noise = lambda rng, r: rng.uniform(-half, half, (dom.n_points, r))  # noqa: E731
    mc = monte_carlo_variance(M, noise, R, np.random.default_rng(12))
    # the sample variance has relative standard error <= sqrt(2 / (R - 1)) (= 0.022);
    # 5 standard errors over the 48 points
    tol = 5 * math.sqrt(2.0 / (R - 1))
    assert np.abs(mc / exact - 1).max() < tol
    # the formula is not a tautology: the unsmoothed variance is clearly different
    assert np.abs(s**2 / exact - 1).min() > 2 * tol


@pytest.mark.parametrize("n_modes", [None, 12])
def test_white_noise_variance_is_the_heat_kernel_diagonal_at_twice_sigma(rectangle_mesh, n_modes):
    """Discretised white noise has ``Cov = A^-1``; then ``Cov(K*e) = K_{2 sigma}``."""
    dom = Domain.from_mesh(*rectangle_mesh(1.0, 1.5, 6, 9))
    basis = full_basis(dom) if n_modes is None else compute_eigenbasis(dom, n_modes)
    A = basis.mass.toarray()
    sigma = 0.005
    M = smoothing_matrix(basis, sigma)
    cov = M @ la.inv(A) @ M.T
    np.testing.assert_allclose(cov, heat_kernel(basis, 2 * sigma), rtol=0, atol=ROUNDING * np.abs(cov).max())
    diag = heat_kernel_diagonal(basis, 2 * sigma)
    np.testing.assert_allclose(np.diag(cov), diag, rtol=ROUNDING)
    if n_modes is None:
        # V[K*e] <= V[e] = diag(A^-1) = K_0(p, p), and it decreases with sigma
        np.testing.assert_allclose(heat_kernel_diagonal(basis, 0.0), np.diag(la.inv(A)), rtol=1e-9)
        assert np.all(diag < np.diag(la.inv(A)))
        assert np.all(np.diff(heat_kernel_diagonal(basis, [0.0, 0.01, 0.1, 1.0]), axis=1) < 0)
        # Monte Carlo: e = L^-T z with A = L L^T has covariance A^-1
        L = la.cholesky(A, lower=True)
        R = 4000
        noise = lambda rng, r: la.solve_triangular(L.T, rng.standard_normal((dom.n_points, r)), lower=False)  # noqa: E731
        mc = monte_carlo_variance(M, noise, R, np.random.default_rng(13))
        assert np.abs(mc / diag - 1).max() < 5 * math.sqrt(2.0 / (R - 1))
