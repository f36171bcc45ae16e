"""Exact heat-kernel smoothing (Chebyshev, no eigenvectors): ``hksmooth.solvers.exact``.

References: ``scipy.sparse.linalg.expm_multiply`` of ``-sigma A^-1 C`` and the
full-basis spectral smoothing ``Psi exp(-sigma Lambda) Psi.T A f`` (both with
the lumped mass).  Errors are measured in the mass norm relative to
``||f||_M``, the norm the error estimate is stated in.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse.linalg as spla
from hypothesis import given, settings
from hypothesis import strategies as st

from strategies import values_for, voxel_domains

from hksmooth import Domain, InputDataError, SurfaceDomain, VoxelDomain, compute_eigenbasis, heat_kernel_smooth
from hksmooth.solvers.chebyshev import MAX_DEGREE, chebyshev_degree, chebyshev_heat_coefficients
from hksmooth.solvers.exact import ExactHeatSmoother, ExactInfo, heat_apply

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True)


# ----------------------------------------------------------------- helpers
def mass_norm(u, masses):
    """``sqrt(sum m u^2)``, scaled so that tiny values (hypothesis draws 1e-241) do not underflow."""
    u = np.asarray(u, dtype=float).reshape(len(masses), -1)
    scale = float(np.abs(u).max(initial=0.0))
    if scale == 0.0:
        return 0.0
    return scale * float(np.sqrt(np.sum(masses[:, None] * (u / scale) ** 2)))


def expm_reference(dom, f, sigma, bc):
    """``expm(-sigma A^-1 C) f`` on the free unknowns (lumped mass), zero elsewhere."""
    ops = dom.operators(bc, lumped=True)
    C, A = ops.reduced
    L = (C.multiply(1.0 / A.diagonal()[:, None])).tocsr()
    out = np.zeros(np.shape(f))
    out[ops.free] = spla.expm_multiply(-sigma * L, np.asarray(f, dtype=float)[ops.free])
    return out


def full_basis(dom, bc, lumped=True):
    n_free = len(dom.operators(bc, lumped=lumped).free)
    return compute_eigenbasis(dom, n_free, bc=bc, lumped=lumped, dense=True)


def a_norm(u, mass):
    """``sqrt(u' A u)`` per column for a (sparse) mass matrix, scaled against underflow."""
    u = np.asarray(u, dtype=float).reshape(mass.shape[0], -1)
    scale = float(np.abs(u).max(initial=0.0))
    if scale == 0.0:
        return 0.0
    v = u / scale
    return scale * float(np.sqrt(np.sum(v * (mass @ v))))


def blob_mask(shape, seed, fill=0.7):
    """A random mask with holes and islands (fixed seed)."""
    rng = np.random.default_rng(seed)
    mask = rng.random(shape) < fill
    mask.flat[0] = True
    return mask


VOXEL_CASES = [
    ((11, 9), 4, (1.0, 1.0)),
    ((11, 9), 8, (1.0, 1.5)),
    ((7, 6, 5), 6, (1.0, 1.0, 1.0)),
    ((7, 6, 5), 18, (1.0, 2.0, 1.5)),
    ((6, 5, 7), 26, (0.5, 1.0, 3.0)),
]


# ----------------------------------------------------- agreement with references
@pytest.mark.parametrize("shape, connectivity, spacing", VOXEL_CASES)
@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
@pytest.mark.parametrize("operator", ["stencil", "csr"])
def test_matches_expm_multiply_on_voxels(shape, connectivity, spacing, bc, operator):
    dom = Domain.from_mask(blob_mask(shape, 1), spacing=spacing, connectivity=connectivity)
    rng = np.random.default_rng(2)
    f = rng.standard_normal((dom.n_points, 2))
    sigmas = [0.05, 0.7, 3.0]
    out, info = heat_apply(dom, f, sigmas, bc=bc, operator=operator, tol=1e-10)
    assert out.shape == (dom.n_points, 2, 3)
    assert info.operator == ("voxel-stencil" if operator == "stencil" else "csr")
    for i, s in enumerate(sigmas):
        ref = expm_reference(dom, f, s, bc)
        err = mass_norm(out[:, :, i] - ref, dom.point_masses) / mass_norm(f, dom.point_masses)
        # the bound holds, and it is not vacuous
        assert err <= info.error_estimate[i] + 1e-13
        assert info.error_estimate[i] <= 1e-10


@pytest.mark.parametrize(
    "case, bc",
    [
        (case, bc)
        for case in ("lshape-2d", "blob-3d-26", "rectangle-mesh", "icosphere")
        for bc in ("neumann", "dirichlet")
        # a closed surface has no boundary: Dirichlet there is
        # test_dirichlet_on_closed_surface_is_neumann below
        if not (case == "icosphere" and bc == "dirichlet")
    ],
)
@pytest.mark.parametrize("lumped", [True, False])
def test_matches_full_basis_spectral_smoothing(case, bc, lumped, lshape_mask, rectangle_mesh, icosphere):
    if case == "lshape-2d":
        dom = Domain.from_mask(lshape_mask(0.2), spacing=0.2)
    elif case == "blob-3d-26":
        dom = Domain.from_mask(blob_mask((6, 7, 5), 3), spacing=(1.0, 0.8, 1.2), connectivity=26)
    elif case == "rectangle-mesh":
        dom = Domain.from_mesh(*rectangle_mesh(1.0, 1.5, 7, 9))
    else:
        dom = Domain.from_mesh(*icosphere(1.0, 2))
    rng = np.random.default_rng(4)
    f = rng.standard_normal(dom.n_points)
    sigma = [0.01, 0.1] if isinstance(dom, VoxelDomain) else [0.002, 0.02]
    basis = full_basis(dom, bc, lumped)
    expected = heat_kernel_smooth(f, basis, sigma)
    out, info = heat_apply(dom, f, sigma, bc=bc, lumped=lumped, tol=1e-12)
    assert info.method == "exact" and info.lumped == basis.lumped
    for i in range(len(sigma)):
        rel = a_norm(out[:, i] - expected[:, i], basis.mass) / a_norm(f, basis.mass)
        assert rel < 1e-10, (case, bc, lumped, sigma[i], rel)
    if isinstance(dom, SurfaceDomain) and bc == "dirichlet":
        assert np.all(out[dom.boundary] == 0.0)


def test_graph_domain_uses_csr():
    rng = np.random.default_rng(5)
    W = np.triu(rng.random((30, 30)) * (rng.random((30, 30)) < 0.2), 1)
    dom = Domain.from_graph(W + W.T)
    f = rng.standard_normal(30)
    out, info = heat_apply(dom, f, 0.5, tol=1e-12)
    assert info.operator == "csr"
    np.testing.assert_allclose(out, expm_reference(dom, f, 0.5, "neumann"), atol=1e-10 * np.abs(f).max())


# ---------------------------------------------------------------- theorems
@SETTINGS
@given(voxel_domains(), st.floats(1e-3, 5.0), st.data())
def test_neumann_conserves_the_mass_weighted_integral(dom, sigma, data):
    f = data.draw(values_for(dom.n_points))
    out, info = heat_apply(dom, f, sigma, tol=1e-10)
    masses = dom.point_masses
    # |<1, e>_M| <= ||1||_M ||e||_M <= sqrt(|Omega|) * bound * ||f||_M
    allowed = np.sqrt(masses.sum()) * info.error_estimate[0] * mass_norm(f, masses) + 1e-12 * masses @ np.abs(f)
    assert abs(masses @ out - masses @ f) <= allowed


@SETTINGS
@given(voxel_domains(), st.floats(1e-3, 5.0), st.sampled_from(["neumann", "dirichlet"]), st.data())
def test_maximum_principle_and_linf_contraction_on_voxel_graphs(dom, sigma, bc, data):
    f = data.draw(values_for(dom.n_points))
    out, info = heat_apply(dom, f, sigma, bc=bc, tol=1e-10)
    # sup-norm slack: ||e||_inf <= ||e||_2 <= ||e||_M / sqrt(min mass)
    slack = info.error_estimate[0] * mass_norm(f, dom.point_masses) / np.sqrt(dom.point_masses.min()) + 1e-12
    hi, lo = f.max(), f.min()
    if bc == "dirichlet":  # the boundary value 0 joins the data
        hi, lo = max(hi, 0.0), min(lo, 0.0)
    assert out.max() <= hi + slack
    assert out.min() >= lo - slack
    assert np.abs(out).max() <= np.abs(f).max() + slack


@SETTINGS
@given(voxel_domains(), st.floats(1e-2, 2.0), st.floats(1e-2, 2.0), st.sampled_from(["neumann", "dirichlet"]),
       st.data())
def test_semigroup(dom, s, t, bc, data):
    f = data.draw(values_for(dom.n_points))
    smoother = ExactHeatSmoother(dom, bc=bc)
    ft, it = smoother.apply(f, t, tol=1e-11)
    fst, ist = smoother.apply(ft, s, tol=1e-11)
    fs_t, ist2 = smoother.apply(f, s + t, tol=1e-11)
    norm = mass_norm(f, dom.point_masses)
    err = mass_norm(fst - fs_t, dom.point_masses)
    # K_s is a contraction in the mass norm, so the errors add up
    assert err <= (it.error_estimate[0] + ist.error_estimate[0] + ist2.error_estimate[0]) * norm + 1e-13 * norm


def test_semigroup_on_a_surface(icosphere):
    dom = Domain.from_mesh(*icosphere(1.0, 2))
    f = np.random.default_rng(6).standard_normal(dom.n_points)
    smoother = ExactHeatSmoother(dom)
    a, _ = smoother.apply(smoother.apply(f, 0.01, tol=1e-12)[0], 0.02, tol=1e-12)
    b, _ = smoother.apply(f, 0.03, tol=1e-12)
    assert mass_norm(a - b, dom.point_masses) <= 1e-10 * mass_norm(f, dom.point_masses)


# ---------------------------------------------------------------- precision
@pytest.mark.parametrize("operator", ["stencil", "csr"])
@pytest.mark.parametrize("sigma", [0.3, 4.0])
def test_float32_is_within_its_stated_bound(operator, sigma):
    dom = Domain.from_mask(blob_mask((14, 12, 10), 7, fill=0.8), spacing=(1.0, 1.0, 1.2))
    f = np.random.default_rng(8).standard_normal(dom.n_points)
    ref, _ = heat_apply(dom, f, sigma, tol=1e-13)
    out32, info = heat_apply(dom, f, sigma, tol=1e-4, dtype=np.float32, operator=operator)
    assert out32.dtype == np.float32 and info.dtype == "float32"
    err = mass_norm(out32 - ref, dom.point_masses) / mass_norm(f, dom.point_masses)
    assert err <= info.error_estimate[0] <= 1e-4
    # the float32 bound carries a rounding term far above float64's
    _, bound64 = heat_apply(dom, f, sigma, tol=1e-4, operator=operator)
    assert info.error_estimate[0] > bound64.error_estimate[0] or info.degree > bound64.degree


def test_float32_tol_below_rounding_floor_warns_and_reports_honestly(caplog):
    dom = Domain.from_mask(blob_mask((8, 8, 8), 9))
    f = np.random.default_rng(9).standard_normal(dom.n_points)
    with caplog.at_level("WARNING", logger="hksmooth.solvers.chebyshev"):
        out, info = heat_apply(dom, f, 2.0, tol=1e-9, dtype=np.float32)
    assert "rounding" in caplog.text
    assert info.error_estimate[0] > 1e-9  # reported, not hidden
    ref, _ = heat_apply(dom, f, 2.0, tol=1e-13)
    err = mass_norm(out - ref, dom.point_masses) / mass_norm(f, dom.point_masses)
    assert err <= info.error_estimate[0]


# ------------------------------------------------------- batching conventions
def test_several_sigmas_at_once_equal_separate_calls():
    dom = Domain.from_mask(blob_mask((9, 8, 7), 10), connectivity=18)
    f = np.random.default_rng(11).standard_normal((dom.n_points, 3))
    sigmas = [0.1, 1.0, 6.0]
    together, info = heat_apply(dom, f, sigmas, tol=1e-12)
    assert together.shape == (dom.n_points, 3, 3)
    assert info.paths == ("chebyshev",) * 3
    for i, s in enumerate(sigmas):
        alone, _ = heat_apply(dom, f, s, tol=1e-12)
        np.testing.assert_allclose(together[:, :, i], alone, rtol=0, atol=1e-10 * np.abs(f).max())
    # a 1-D input with several sigmas: trailing sigma axis
    vec, _ = heat_apply(dom, f[:, 0], sigmas, tol=1e-12)
    assert vec.shape == (dom.n_points, 3)
    np.testing.assert_array_equal(vec, together[:, 0, :])


@pytest.mark.parametrize("operator", ["stencil", "csr", "auto"])
def test_multi_column_equals_per_column_calls(operator):
    dom = Domain.from_mask(blob_mask((10, 9, 8), 12), spacing=(1.0, 1.5, 1.0), connectivity=26)
    F = np.random.default_rng(13).standard_normal((dom.n_points, 7))
    smoother = ExactHeatSmoother(dom, bc="dirichlet", operator=operator)
    block, info = smoother.apply(F, 1.5, tol=1e-11)
    assert block.shape == F.shape
    for j in range(F.shape[1]):
        col, _ = smoother.apply(F[:, j], 1.5, tol=1e-11)
        np.testing.assert_allclose(block[:, j], col, rtol=0, atol=1e-12 * np.abs(F).max())


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_multi_column_on_a_surface(rectangle_mesh, bc):
    dom = Domain.from_mesh(*rectangle_mesh(1.0, 1.5, 6, 8), laplacian="cotan")
    F = np.random.default_rng(23).standard_normal((dom.n_points, 4))
    block, info = heat_apply(dom, F, [0.01, 0.05], bc=bc, tol=1e-12)
    # a cotan surface smooths with its consistent mass by default (inner mass solves)
    assert block.shape == (dom.n_points, 4, 2) and info.operator == "csr-consistent" and not info.lumped
    for j in range(4):
        col, _ = heat_apply(dom, F[:, j], [0.01, 0.05], bc=bc, tol=1e-12)
        np.testing.assert_allclose(block[:, j], col, rtol=0, atol=1e-12 * np.abs(F).max())
        if bc == "dirichlet":
            assert np.all(block[dom.boundary, j] == 0.0)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("operator", ["stencil", "csr"])
def test_input_is_never_modified(operator, dtype):
    dom = Domain.from_mask(blob_mask((8, 7, 6), 21))
    F = np.random.default_rng(22).standard_normal((dom.n_points, 3)).astype(dtype)
    keep = F.copy()
    for values in (F, F[:, 0].copy(), np.asfortranarray(F)):
        before = values.copy()
        heat_apply(dom, values, [0.5, 1.0], operator=operator, dtype=dtype, tol=1e-5)
        heat_apply(dom, values, 0.5, operator=operator, dtype=dtype, tol=1e-5)
        np.testing.assert_array_equal(values, before)
    np.testing.assert_array_equal(F, keep)


@pytest.mark.parametrize("connectivity", [6, 26])
@pytest.mark.parametrize("operator", ["stencil", "csr"])
def test_batched_columns_equal_one_batch(monkeypatch, operator, connectivity):
    from hksmooth.solvers import chebyshev, operators

    dom = Domain.from_mask(blob_mask((9, 9, 9), 14), connectivity=connectivity)
    F = np.random.default_rng(15).standard_normal((dom.n_points, 5))
    # the multi-column stencil (broadcast over columns), all columns in one batch
    monkeypatch.setattr(operators.VoxelStencilHeatOperator, "max_batch_columns", 64)
    one, _ = heat_apply(dom, F, [0.8, 2.0], tol=1e-11, operator=operator)
    monkeypatch.setattr(chebyshev, "_BATCH_SCALARS", 1)  # one column per batch
    monkeypatch.setattr(operators, "_CHUNK_SCALARS", 64)  # many small chunks
    many, _ = heat_apply(dom, F, [0.8, 2.0], tol=1e-11, operator=operator)
    np.testing.assert_allclose(one, many, rtol=0, atol=1e-13 * np.abs(F).max())


# ------------------------------------------------------- degree, bound, info
def test_chebyshev_coefficients_reproduce_the_exponential():
    lam, sigma = 12.0, 3.25
    c = chebyshev_heat_coefficients(sigma, lam, 60)[:, 0]
    x = np.linspace(0.0, lam, 101)
    approx = np.polynomial.chebyshev.chebval(2.0 * x / lam - 1.0, c)
    np.testing.assert_allclose(approx, np.exp(-sigma * x), rtol=0, atol=1e-14)


def test_degree_grows_with_sigma_and_accuracy():
    d, b = chebyshev_degree([0.1, 1.0, 10.0, 100.0], 12.0, 1e-8)
    assert np.all(np.diff(d) > 0) and np.all(b <= 1e-8)
    d2, _ = chebyshev_degree(10.0, 12.0, 1e-12)
    assert d2[0] > d[2]
    # roughly sqrt(2 a ln(1/tol)) with a = sigma lambda / 2
    a = 10.0 * 12.0 / 2.0
    assert abs(d[2] - np.sqrt(2 * a * np.log(1e8))) < 0.5 * np.sqrt(2 * a * np.log(1e8))


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_lambda_max_never_underestimates(bc, rectangle_mesh, obtuse_mesh):
    domains = [
        Domain.from_mask(blob_mask((6, 6, 6), 16), connectivity=26),
        Domain.from_mask(np.ones((8, 8), bool), spacing=(0.5, 2.0), connectivity=8),
        Domain.from_mesh(*rectangle_mesh(1.0, 1.0, 5, 6)),
    ]
    if bc == "neumann":  # every vertex of the strip is on its boundary
        domains.append(Domain.from_mesh(*obtuse_mesh))
    for dom in domains:
        for lumped in (True, False):
            C, A = dom.operators(bc, lumped=lumped).reduced
            true_max = la.eigh(C.toarray(), A.toarray(), eigvals_only=True).max()
            for operator in (["stencil", "csr"] if isinstance(dom, VoxelDomain) else ["csr"]):
                lam = ExactHeatSmoother(dom, bc=bc, lumped=lumped, operator=operator).lambda_max
                assert lam >= true_max * (1 - 1e-12)
                # Gershgorin or the element bound (x (d + 2) for the consistent mass): safe but useful
                assert lam <= 4.0 * true_max, (dom, lumped, lam, true_max)


def test_info_fields():
    dom = Domain.from_mask(blob_mask((6, 6), 17))
    out, info = heat_apply(dom, np.ones(dom.n_points), 0.5)
    assert isinstance(info, ExactInfo)
    assert info.method == "exact" and info.paths == ("chebyshev",)
    assert isinstance(info.degree, int) and info.degree > 0
    assert info.lambda_max > 0 and info.elapsed > 0 and info.dtype == "float64"
    assert info.error_estimate.shape == (1,) and info.error_estimate[0] <= 1e-8
    assert info.bc == "neumann" and info.n_modes is None
    np.testing.assert_allclose(out, 1.0, rtol=0, atol=1e-8)  # constants are stationary
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        info.degree = 3  # frozen


# ---------------------------------------------------------------- low modes
def test_huge_sigma_switches_to_low_modes():
    dom = Domain.from_mask(blob_mask((7, 7, 6), 18, fill=0.9))
    f = np.random.default_rng(19).standard_normal(dom.n_points)
    sigmas = [0.2, 50.0]
    out, info = heat_apply(dom, f, sigmas, tol=1e-9, max_degree=20)
    assert info.paths == ("chebyshev", "lowmodes")
    assert info.method == "exact-mixed" and info.n_modes is not None
    only, info2 = heat_apply(dom, f, 50.0, tol=1e-9, max_degree=20)
    assert info2.method == "exact-lowmodes" and info2.degree == 0
    for i, s in enumerate(sigmas):
        ref = expm_reference(dom, f, s, "neumann")
        err = mass_norm(out[:, i] - ref, dom.point_masses) / mass_norm(f, dom.point_masses)
        # within the reported bound (plus the eigenvectors' rounding for the low-mode path)
        assert err <= info.error_estimate[i] + 1e-12
    assert MAX_DEGREE >= 1000


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs",
    [
        {"sigma": 0.0},
        {"sigma": -1.0},
        {"sigma": [0.5, -0.1]},
        {"sigma": np.nan},
        {"sigma": []},
        {"values": "nan"},
        {"values": "inf"},
        {"values": "short"},
        {"values": "3d"},
        {"values": "complex"},
        {"tol": 0.0},
        {"tol": 1.5},
        {"dtype": np.int32},
        {"bc": "robin"},
        {"operator": "fft"},
        {"max_degree": 0},
    ],
)
def test_bad_input_raises_input_data_error(kwargs):
    dom = Domain.from_mask(blob_mask((5, 5), 20))
    n = dom.n_points
    values = np.ones(n)
    kind = kwargs.pop("values", None)
    if kind == "nan":
        values[2] = np.nan
    elif kind == "inf":
        values[0] = np.inf
    elif kind == "short":
        values = np.ones(n - 1)
    elif kind == "3d":
        values = np.ones((n, 2, 2))
    elif kind == "complex":
        values = np.ones(n, complex)
    args = {"sigma": 0.5, **kwargs}
    sigma = args.pop("sigma")
    with pytest.raises(InputDataError):
        heat_apply(dom, values, sigma, **args)


def test_stencil_needs_a_voxel_domain(rectangle_mesh):
    dom = Domain.from_mesh(*rectangle_mesh(1.0, 1.0, 3, 3))
    with pytest.raises(InputDataError):
        ExactHeatSmoother(dom, operator="stencil")
    with pytest.raises(InputDataError):
        heat_apply("not a domain", np.ones(3), 0.5)


def test_dirichlet_on_closed_surface_is_neumann(icosphere):
    """No boundary: Dirichlet warns and gives the Neumann result (and says so)."""
    dom = Domain.from_mesh(*icosphere(1.0, 2))
    f = np.random.default_rng(5).standard_normal(dom.n_points)
    neumann, _ = heat_apply(dom, f, 0.02, bc="neumann", tol=1e-12)
    with pytest.warns(UserWarning, match="no boundary"):
        out, info = heat_apply(dom, f, 0.02, bc="dirichlet", tol=1e-12)
    assert info.bc == "neumann"
    np.testing.assert_allclose(out, neumann, rtol=0, atol=1e-13 * np.abs(f).max())


@pytest.mark.parametrize("lumped", [True, False])
def test_the_reported_bound_never_exceeds_tol(icosphere, lumped):
    """The degree is chosen by the bound it reports (a tail recomputed from fewer terms is
    looser and gave 1.04e-6 at tol 1e-6 on fsaverage5 at sigma 400)."""
    dom = Domain.from_mesh(*icosphere(1.0, 3))
    f = np.random.default_rng(30).standard_normal(dom.n_points)
    smoother = ExactHeatSmoother(dom, lumped=lumped)
    for tol in (1e-4, 1e-6, 1e-8):
        for sigma in np.geomspace(1e-3, 3.0, 9):
            _, info = smoother.apply(f, sigma, tol=tol)
            assert info.method == "exact" and info.error_estimate[0] <= tol, (tol, sigma, info.error_estimate)


def test_consistent_mass_solves_by_cholesky_and_by_cg_agree(rectangle_mesh, monkeypatch):
    """The Cholesky path (with refinement) and the CG fallback meet the same rigorous test."""
    from hksmooth.solvers import operators

    dom = Domain.from_mesh(*rectangle_mesh(1.0, 1.5, 9, 11))
    f = np.random.default_rng(31).standard_normal(dom.n_points)
    fast, info = heat_apply(dom, f, [0.01, 0.1], lumped=False, tol=1e-10)
    real_init = operators.ConsistentMassHeatOperator.__init__

    def without_cholesky(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        self._factor = None

    monkeypatch.setattr(operators.ConsistentMassHeatOperator, "__init__", without_cholesky)
    slow, info2 = heat_apply(dom, f, [0.01, 0.1], lumped=False, tol=1e-10)
    M = dom.mass(False)
    for i in range(2):
        d = fast[:, i] - slow[:, i]
        assert np.sqrt(d @ (M @ d)) <= 2e-10 * np.sqrt(f @ (M @ f))


def test_scaled_bessel_i_agrees_with_scipy():
    """The Chebyshev coefficients' ``e^-a I_k(a)`` by Miller's recurrence (no scipy.special at start-up)
    against ``scipy.special.ive``: 1e-11 relative wherever the value is above 1e-280 (measured 7e-13)."""
    from scipy.special import ive

    from hksmooth.solvers.chebyshev import scaled_bessel_i

    a = np.array([0.0, 1e-12, 1e-6, 0.3, 1.0, 7.5, 50.0, 333.3, 1e4, 2.5e5, 9.9e5, 3e6])
    got = scaled_bessel_i(2500, a)
    ref = ive(np.arange(2500)[:, None], a[None, :])
    big = ref > 1e-280
    np.testing.assert_allclose(got[big], ref[big], rtol=1e-11)
    assert np.all(np.abs(got[~big]) <= 1e-270)
    assert got[0, 0] == 1.0 and np.all(got[1:, 0] == 0.0)  # a = 0: I_0 = 1
