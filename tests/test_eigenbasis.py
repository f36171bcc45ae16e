"""Properties of every eigenbasis: ``C psi = lambda A psi``, ``Psi.T A Psi = I``.

Repeated eigenvalues are compared as subspaces (principal angles in the mass
inner product), never vector by vector.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp

import hksmooth as hk
import hksmooth.solvers.eigen as eigen
from hksmooth.errors import ConvergenceError

from hksmooth import (
    Domain,
    DomainError,
    Eigenbasis,
    InputDataError,
    MemoryBudgetError,
    compute_eigenbasis,
    heat_kernel_smooth,
)

ORTHO_TOL = 1e-10
RESIDUAL_TOL = 1e-8


# ------------------------------------------------------------------ domains
def ball_mask(radius: int) -> np.ndarray:
    r = np.arange(-radius - 1, radius + 2)
    x, y, z = np.meshgrid(r, r, 0.8 * r, indexing="ij")
    return x**2 + y**2 + z**2 <= radius**2


def random_graph(n: int, seed: int, *, components: int = 1) -> sp.csr_matrix:
    """Symmetric non-negative weights on ``components`` disjoint random connected graphs."""
    rng = np.random.default_rng(seed)
    blocks = []
    sizes = np.full(components, n // components)
    sizes[: n % components] += 1
    for m in sizes:
        W = np.zeros((m, m))
        for i in range(1, m):  # a random spanning tree keeps each block connected
            j = rng.integers(i)
            W[i, j] = rng.uniform(0.1, 3.0)
        extra = rng.random((m, m)) < 0.15
        W[extra] = rng.uniform(0.1, 3.0, extra.sum())
        W = np.tril(W, -1)
        blocks.append(W + W.T)
    return sp.block_diag(blocks, format="csr")


@pytest.fixture(scope="module")
def domains(lshape_mask, icosphere, rectangle_mesh):
    return {
        "lshape": Domain.from_mask(lshape_mask(1 / 8)),
        "ball18": Domain.from_mask(ball_mask(5), spacing=(1.0, 1.0, 1.25), connectivity=18),
        "sphere": Domain.from_mesh(*icosphere(1.0, 3)),
        "rectangle": Domain.from_mesh(*rectangle_mesh(1.0, 1.5, 12, 18)),
        "graph": Domain.from_graph(random_graph(80, seed=3)),
    }


def independent_residuals(domain, basis, lumped):
    """``||C psi - lambda A psi|| / (||C|| ||psi||)`` on the free rows, from the domain's operators."""
    C, A, free, _, _ = domain.operators(basis.bc, lumped=lumped)
    Psi = basis.eigenfunctions
    R = (C @ Psi - (A @ Psi) * basis.eigenvalues)[free]
    scale = abs(C).sum(axis=0).max() + np.abs(basis.eigenvalues) * abs(A).sum(axis=0).max()
    num = np.linalg.norm(R, axis=0)
    den = scale * np.linalg.norm(Psi, axis=0)
    assert np.all(num[den == 0] == 0)  # C = 0 and lambda = 0: an exact pair
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0)


def assert_valid_basis(domain, basis, lumped=False):
    Psi, lam = basis.eigenfunctions, basis.eigenvalues
    assert Psi.shape == (domain.n_points, lam.size)
    gram = Psi.T @ (basis.mass @ Psi)
    assert np.abs(gram - np.eye(lam.size)).max() < ORTHO_TOL
    assert np.all(np.diff(lam) >= 0) and lam[0] >= 0
    assert basis.residuals.shape == lam.shape
    assert np.all(np.isfinite(basis.residuals)) and basis.residuals.max() < RESIDUAL_TOL
    assert independent_residuals(domain, basis, lumped).max() < RESIDUAL_TOL


CASES = [
    ("lshape", "neumann", False, 20),
    ("lshape", "dirichlet", False, 20),
    ("ball18", "neumann", False, 15),
    ("ball18", "dirichlet", False, 15),
    ("sphere", "neumann", False, 16),
    ("sphere", "neumann", True, 16),
    ("rectangle", "dirichlet", False, 12),
    ("rectangle", "dirichlet", True, 12),
    ("rectangle", "neumann", False, 12),
    ("graph", "neumann", False, 10),
]


@pytest.mark.parametrize("name, bc, lumped, k", CASES)
@pytest.mark.parametrize("dense", [True, False])
def test_basis_is_mass_orthonormal_with_small_residuals(domains, name, bc, lumped, k, dense):
    dom = domains[name]
    basis = compute_eigenbasis(dom, k, bc=bc, lumped=lumped, dense=dense)
    assert basis.n_eigs >= k and basis.bc == bc
    assert_valid_basis(dom, basis, lumped)
    assert not basis.eigenfunctions.flags.writeable and not basis.eigenvalues.flags.writeable


@pytest.mark.parametrize("name, bc, lumped", [("lshape", "dirichlet", False), ("rectangle", "neumann", True), ("graph", "neumann", False)])
def test_full_basis_is_complete_and_valid(domains, name, bc, lumped):
    dom = domains[name]
    n_free = len(dom.operators(bc).free)
    basis = compute_eigenbasis(dom, n_free, bc=bc, lumped=lumped)
    assert basis.complete and basis.n_eigs == n_free
    assert_valid_basis(dom, basis, lumped)
    assert not compute_eigenbasis(dom, 5, bc=bc, lumped=lumped).complete


@pytest.mark.parametrize("name, bc, lumped", [("lshape", "neumann", False), ("sphere", "neumann", False), ("sphere", "neumann", True), ("rectangle", "dirichlet", False), ("graph", "neumann", False)])
def test_dense_and_sparse_paths_agree_as_subspaces(domains, clusters, subspace_distance, name, bc, lumped):
    dom = domains[name]
    dense = compute_eigenbasis(dom, 16, bc=bc, lumped=lumped, dense=True)
    sparse = compute_eigenbasis(dom, 16, bc=bc, lumped=lumped, dense=False)
    assert dense.n_eigs == sparse.n_eigs
    np.testing.assert_allclose(sparse.eigenvalues, dense.eigenvalues, rtol=1e-9, atol=1e-9 * dense.eigenvalues.max())
    groups = clusters(dense.eigenvalues)
    if name == "sphere":
        assert max(g.stop - g.start for g in groups) >= 3  # repeated eigenvalues are present
    for g in groups:
        dist = subspace_distance(dense.eigenfunctions[:, g], sparse.eigenfunctions[:, g], dense.mass)
        assert dist < 1e-6, (g, dist)


@pytest.mark.parametrize(
    "name, bc",
    [("ball18", "neumann"), ("ball18", "dirichlet"), ("sphere", "neumann"), ("lshape", "dirichlet"), ("rectangle", "dirichlet")],
)
def test_factorizations_give_the_same_eigenvalues(domains, subspace_distance, clusters, name, bc):
    """cholespy and rslab (the plain install's 3D backend) against SuperLU: eigenvalues to 1e-9, each cluster's
    eigenspace to 1e-6, and the same inertia count of the cut."""
    dom = domains[name]
    slu = compute_eigenbasis(dom, 20, bc=bc, dense=False, factorization="superlu")
    for backend in ("cholespy", "rslab"):
        other = compute_eigenbasis(dom, 20, bc=bc, dense=False, factorization=backend)
        assert other.n_eigs == slu.n_eigs and other.inertia == slu.inertia == slu.n_eigs
        np.testing.assert_allclose(other.eigenvalues, slu.eigenvalues, rtol=1e-9, atol=1e-9 * slu.eigenvalues.max())
        for g in clusters(slu.eigenvalues):
            assert subspace_distance(other.eigenfunctions[:, g], slu.eigenfunctions[:, g], slu.mass) < 1e-6


# ------------------------------------------------------ repeated eigenvalues
def square_neumann_modes(n: int):
    """Analytic eigenpairs of the ``n x n`` voxel square (h = 1), Neumann."""
    i = np.arange(n) + 0.5
    pairs = [(p, q) for p in range(n) for q in range(n)]
    lam = np.array([4 * math.sin(p * math.pi / (2 * n)) ** 2 + 4 * math.sin(q * math.pi / (2 * n)) ** 2 for p, q in pairs])
    vecs = np.column_stack([np.outer(np.cos(p * math.pi * i / n), np.cos(q * math.pi * i / n)).ravel() for p, q in pairs])
    order = np.argsort(lam, kind="stable")
    return lam[order], vecs[:, order]


@pytest.mark.parametrize("dense", [True, False])
def test_repeated_eigenvalues_match_analytic_subspaces(clusters, subspace_distance, dense):
    n = 12
    dom = Domain.from_mask(np.ones((n, n), bool))
    basis = compute_eigenbasis(dom, 30, dense=dense)
    lam_exact, vecs = square_neumann_modes(n)
    groups = clusters(basis.eigenvalues)
    assert sum(g.stop - g.start == 2 for g in groups) >= 10  # the square's symmetric pairs
    for g in groups:
        target = basis.eigenvalues[g][0]
        match = np.abs(lam_exact - target) < 1e-8 * max(target, 1.0)
        assert match.sum() == g.stop - g.start
        assert subspace_distance(basis.eigenfunctions[:, g], vecs[:, match], basis.mass) < 1e-8


def test_subspace_distance_detects_a_wrong_subspace(subspace_distance):
    """The comparison used above must be able to fail."""
    n = 12
    lam_exact, vecs = square_neumann_modes(n)
    assert subspace_distance(vecs[:, 1:3], vecs[:, 2:4]) > 0.99
    rotated = vecs[:, 1:3] @ np.array([[np.cos(0.3), -np.sin(0.3)], [np.sin(0.3), np.cos(0.3)]])
    assert subspace_distance(vecs[:, 1:3], rotated) < 1e-12
    tilted = vecs[:, 1:3].copy()
    tilted[:, 0] += 1e-3 * vecs[:, 5]
    assert 1e-4 < subspace_distance(vecs[:, 1:3], tilted) < 1e-2


@pytest.mark.parametrize("dense", [True, False])
@pytest.mark.parametrize(
    "shape, n_eigs, expected",
    [
        ((10, 10), 2, 3),  # 0, (1,0)=(0,1)
        ((10, 10), 5, 6),  # ..., (1,1), (2,0)=(0,2)
        ((10, 10), 3, 3),  # a request ending at a cluster's end is kept
        ((6, 6, 6), 2, 4),  # the first non-zero eigenvalue of a cube is triple
        ((6, 6, 6), 5, 7),
    ],
)
def test_truncation_never_cuts_a_cluster(shape, n_eigs, expected, dense):
    dom = Domain.from_mask(np.ones(shape, bool))
    basis = compute_eigenbasis(dom, n_eigs, dense=dense)
    assert basis.n_eigs == expected
    full = compute_eigenbasis(dom, 40, dense=dense)
    lam = full.eigenvalues
    assert lam[expected] - lam[expected - 1] > 1e-3  # the cluster really ended there
    assert lam[n_eigs] - lam[n_eigs - 1] < 1e-10 or n_eigs == expected  # and began before
    assert full.truncate(n_eigs).n_eigs == expected
    np.testing.assert_allclose(basis.eigenvalues, lam[:expected], atol=1e-10)


def test_zero_modes_count_the_pieces(icosphere, subspace_distance):
    mask = np.zeros((14, 12), bool)
    mask[1:5, 1:9] = True  # a rectangle
    mask[7:13, 2:4] = True  # a bar
    mask[8:11, 7:11] = True  # a square
    mask[0, 11] = True  # a single voxel
    for dom in (Domain.from_mask(mask), Domain.from_mask(mask, spacing=(0.5, 2.0))):
        assert dom.n_components == 4
        for dense in (True, False):
            for bc in ("neumann", "dirichlet"):
                basis = compute_eigenbasis(dom, 8, bc=bc, dense=dense)
                assert_valid_basis(dom, basis)
                if bc == "dirichlet":
                    assert basis.eigenvalues[0] > 0.05
                    continue
                lam = basis.eigenvalues
                assert np.all(lam[:4] == 0.0) and lam[4] > 1e-2
                indicators = np.column_stack([dom.component_labels == c for c in range(4)]).astype(float)
                assert subspace_distance(basis.eigenfunctions[:, :4], indicators, basis.mass) < 1e-8
    # two spheres, one surface domain
    v1, f1 = icosphere(1.0, 2)
    v2, f2 = icosphere(0.5, 2, center=(3.0, 0.0, 0.0))
    two = Domain.from_mesh(np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)]))
    basis = compute_eigenbasis(two, 6, dense=False)
    assert two.n_components == 2
    assert np.all(basis.eigenvalues[:2] == 0.0) and basis.eigenvalues[2] > 1.0
    # a graph of five pieces
    g = Domain.from_graph(random_graph(60, seed=5, components=5))
    basis = compute_eigenbasis(g, 8)
    assert np.all(basis.eigenvalues[:5] == 0.0) and basis.eigenvalues[5] > 1e-3
    assert_valid_basis(g, basis)


@pytest.mark.parametrize("connectivity", [18, 26])
def test_anisotropic_face_neighbours_stay_connected(connectivity):
    """Strongly anisotropic voxels: the 18/26 stencil shrinks its off-axis weights
    so the long-axis face weight stays positive; a one-voxel column along that
    axis is one piece (as scipy.ndimage.label says), with one zero mode."""
    from scipy import ndimage

    spacing = (0.5, 0.5, 2.0)
    column = np.ones((1, 1, 3), bool)
    dom = Domain.from_mask(column, spacing=spacing, connectivity=connectivity)
    C = dom.operators("neumann").stiffness
    assert C[0, 1] < 0 and C[1, 2] < 0
    basis = compute_eigenbasis(dom, 3)
    assert np.count_nonzero(basis.eigenvalues == 0.0) == 1
    structure = ndimage.generate_binary_structure(3, {18: 2, 26: 3}[connectivity])
    assert dom.n_components == ndimage.label(column, structure)[1] == 1
    slab = Domain.from_mask(np.ones((2, 2, 3), bool), spacing=spacing, connectivity=connectivity)
    assert slab.n_components == 1
    assert np.count_nonzero(compute_eigenbasis(slab, 4).eigenvalues == 0.0) == 1


@pytest.mark.parametrize("mask", [np.ones((1, 1), bool), np.eye(5, dtype=bool), np.eye(4, dtype=bool)[:, :, None]])
def test_domain_without_edges(mask):
    """Isolated voxels: ``C = 0``, every eigenvalue 0, residuals 0 (not NaN)."""
    dom = Domain.from_mask(mask)
    basis = compute_eigenbasis(dom, dom.n_points)
    assert dom.n_components == dom.n_points
    assert np.all(basis.eigenvalues == 0.0)
    assert np.all(basis.residuals == 0.0)
    assert_valid_basis(dom, basis)


# ------------------------------------------------------------------- errors
def test_invalid_mode_counts(domains):
    dom = domains["lshape"]
    n = dom.n_points
    for bad in (0, -3):
        with pytest.raises(InputDataError, match="at least 1"):
            compute_eigenbasis(dom, bad)
    with pytest.raises(InputDataError, match="exceeds"):
        compute_eigenbasis(dom, n + 1)
    for bad in (2.5, 3.0, "3", True, None):
        with pytest.raises(InputDataError):
            compute_eigenbasis(dom, bad)
    # Dirichlet on an open surface: only the free (interior) vertices count
    rect = domains["rectangle"]
    n_free = int((~rect.boundary).sum())
    compute_eigenbasis(rect, n_free, bc="dirichlet")
    with pytest.raises(InputDataError, match="Dirichlet elimination"):
        compute_eigenbasis(rect, n_free + 1, bc="dirichlet")
    assert issubclass(InputDataError, ValueError)


def test_sparse_solver_refuses_too_many_modes():
    """``dense=False`` with ``n_eigs >= n - 2`` is an error, not an endless loop."""
    dom = Domain.from_mask(np.ones((7, 8), bool))
    n = dom.n_points
    assert compute_eigenbasis(dom, n - 3, dense=False).n_eigs == n - 3
    for k in (n - 2, n - 1, n):
        with pytest.raises(InputDataError, match="dense=False"):
            compute_eigenbasis(dom, k, dense=False)
    assert compute_eigenbasis(dom, n, dense=None).complete


def test_bad_options(domains):
    dom = domains["lshape"]
    with pytest.raises(InputDataError):
        compute_eigenbasis(dom, 5, bc="robin")
    with pytest.raises(InputDataError):
        compute_eigenbasis(dom, 5, dense=False, factorization="cholmod")
    with pytest.raises(InputDataError):
        compute_eigenbasis(dom.points, 5)
    with pytest.raises(InputDataError, match="sigma"):
        compute_eigenbasis(dom)  # neither n_eigs nor sigma


@pytest.mark.parametrize("sigma", [0.0, -1.0, float("nan"), float("inf"), "wide"])
def test_non_positive_sigma_is_rejected(domains, sigma):
    with pytest.raises(InputDataError, match="sigma"):
        compute_eigenbasis(domains["lshape"], sigma=sigma)


def test_memory_budget(domains, monkeypatch):
    dom = domains["lshape"]
    n = dom.n_points
    # the dense solver (this domain is small) allocates dense C, A and eigh's
    # workspace besides the eigenfunctions: all of it counts
    need = n * 10 * 8 + 3 * n * n * 8
    with pytest.raises(MemoryBudgetError, match="dense C, A and workspace"):
        compute_eigenbasis(dom, 10, memory_budget=need - 1)
    assert compute_eigenbasis(dom, 10, memory_budget=need).n_eigs == 10
    # the sparse solver holds the eigenfunctions only
    with pytest.raises(MemoryBudgetError, match="memory budget"):
        compute_eigenbasis(dom, 10, memory_budget=n * 10 * 8 - 1, dense=False)
    assert compute_eigenbasis(dom, 10, memory_budget=n * 10 * 8, dense=False).n_eigs == 10
    with pytest.raises(MemoryBudgetError):
        compute_eigenbasis(dom, sigma=1e-3, memory_budget=50 * n * 8)
    monkeypatch.setenv("HKSMOOTH_MEMORY_BUDGET", "1K")
    with pytest.raises(MemoryBudgetError):
        compute_eigenbasis(dom, 10)
    assert issubclass(MemoryBudgetError, ValueError)


# --------------------------------------------------------- automatic count
@pytest.mark.parametrize(
    "name, bc, sigma, tol",
    [
        ("lshape", "neumann", 3.0, 1e-6),
        ("lshape", "dirichlet", 2.0, 1e-4),
        ("sphere", "neumann", 0.2, 1e-6),
        ("ball18", "neumann", 2.0, 1e-3),
        ("rectangle", "dirichlet", 0.01, 1e-3),
    ],
)
def test_automatic_mode_count(domains, name, bc, sigma, tol):
    dom = domains[name]
    auto = compute_eigenbasis(dom, bc=bc, sigma=sigma, tol=tol)
    lam = auto.eigenvalues
    assert not auto.complete
    assert math.exp(-sigma * lam[-1]) < tol
    assert_valid_basis(dom, auto)
    # nothing with weight >= tol is missing: compare with a larger basis
    n_free = len(dom.operators(bc).free)
    ref = compute_eigenbasis(dom, min(n_free, auto.n_eigs + 30), bc=bc)
    needed = int(np.count_nonzero(np.exp(-sigma * ref.eigenvalues) >= tol))
    assert needed < auto.n_eigs <= needed + 12
    np.testing.assert_allclose(lam, ref.eigenvalues[: auto.n_eigs], rtol=1e-9, atol=1e-12)
    # the truncation error of smoothing is below tol
    f = np.random.default_rng(0).standard_normal(dom.n_points)
    full = compute_eigenbasis(dom, n_free, bc=bc) if n_free <= 700 else ref
    diff = heat_kernel_smooth(f, auto, sigma) - heat_kernel_smooth(f, full, sigma)
    norm = lambda u: math.sqrt(u @ (full.mass @ u))  # noqa: E731
    assert norm(diff) <= tol * norm(f)


def test_automatic_count_extends_past_weyl_estimate():
    """A 1-voxel-wide path: the 2D Weyl estimate is far too low, the solve must grow."""
    dom = Domain.from_mask(np.ones((200, 1), bool))
    sigma, tol = 5.0, 1e-6
    basis = compute_eigenbasis(dom, sigma=sigma, tol=tol)
    k = np.arange(200)
    lam = 4 * np.sin(k * np.pi / 400) ** 2
    needed = int(np.count_nonzero(np.exp(-sigma * lam) >= tol))
    assert needed > 100
    assert basis.n_eigs == needed + 1
    np.testing.assert_allclose(basis.eigenvalues, lam[: needed + 1], atol=1e-10)


def test_small_sigma_gives_the_complete_basis(domains):
    dom = domains["graph"]
    basis = compute_eigenbasis(dom, sigma=1e-4)
    assert basis.complete and basis.n_eigs == dom.n_points


# ------------------------------------------------------- boundary handling
def test_dirichlet_on_a_closed_surface_warns_and_is_neumann(domains):
    dom = domains["sphere"]
    neumann = compute_eigenbasis(dom, 9)
    with pytest.warns(UserWarning, match="no boundary"):
        dirichlet = compute_eigenbasis(dom, 9, bc="dirichlet")
    assert dirichlet.bc == "neumann"
    np.testing.assert_allclose(dirichlet.eigenvalues, neumann.eigenvalues, rtol=1e-12, atol=1e-12)
    assert dirichlet.eigenvalues[0] == 0.0
    np.testing.assert_allclose(np.abs(dirichlet.eigenfunctions[:, 0]), np.abs(neumann.eigenfunctions[:, 0]), rtol=1e-10)
    with pytest.warns(UserWarning):
        ops = dom.operators("dirichlet")
    assert ops.bc == "neumann" and len(ops.free) == dom.n_points


def test_dirichlet_on_an_open_surface_vanishes_on_the_boundary(domains):
    dom = domains["rectangle"]
    assert dom.boundary.sum() == 2 * (12 + 18)
    basis = compute_eigenbasis(dom, 10, bc="dirichlet")
    Psi = basis.eigenfunctions
    assert np.all(Psi[dom.boundary] == 0.0)
    assert np.all(np.abs(Psi[~dom.boundary]).max(axis=0) > 0.1)
    assert basis.eigenvalues[0] > 0.9 * np.pi**2 * (1 + 1 / 1.5**2)
    neumann = compute_eigenbasis(dom, 10)
    assert np.abs(neumann.eigenfunctions[dom.boundary]).max() > 0.1


def test_voxel_dirichlet_keeps_every_voxel(domains):
    """Mirror ghosts: no unknown is eliminated, the boundary voxels are not zero."""
    dom = domains["lshape"]
    ops = dom.operators("dirichlet")
    assert len(ops.free) == dom.n_points
    basis = compute_eigenbasis(dom, 4, bc="dirichlet")
    assert np.abs(basis.eigenfunctions[dom.boundary, 0]).min() > 0
    assert basis.eigenvalues[0] > 0


def test_domain_constructors_reject_bad_input():
    with pytest.raises(DomainError):
        Domain.from_mask(np.zeros((4, 4), bool))
    with pytest.raises(DomainError):
        Domain.from_mask(np.full((4, 4), 2))
    with pytest.raises(DomainError):
        Domain.from_graph(-random_graph(10, 0))
    W = random_graph(10, 0).toarray()
    W[0, 1] += 1
    with pytest.raises(DomainError):
        Domain.from_graph(W)


def test_eigenbasis_projection_roundtrip(domains):
    dom = domains["sphere"]
    basis = compute_eigenbasis(dom, 25, lumped=True)
    assert isinstance(basis, Eigenbasis)
    c = np.random.default_rng(1).standard_normal(basis.n_eigs)
    np.testing.assert_allclose(basis.project(basis.expand(c)), c, atol=1e-10)


# ------------------------------------------------------------ solver guards
def test_a_pair_with_a_large_residual_is_refused(domains, monkeypatch):
    """A basis whose backward errors exceed RESIDUAL_TOL is never used."""
    dom = domains["lshape"]
    real = eigen._rayleigh_ritz

    def perturbed(C, A, V):
        lam, W = real(C, A, V)
        W = W.copy()
        W[:, 3] += 1e-3 * np.random.default_rng(0).standard_normal(W.shape[0])
        return lam, W

    monkeypatch.setattr(eigen, "_rayleigh_ritz", perturbed)
    with pytest.raises(ConvergenceError, match="backward error"):
        compute_eigenbasis(dom, 10)


def test_the_inertia_count_catches_a_missed_eigenvalue(domains, monkeypatch):
    """The truncation bound assumes no eigenvalue below the cut-off is missing: an inertia checks it."""
    dom = domains["lshape"]
    basis = compute_eigenbasis(dom, 10, dense=False)
    assert basis.inertia == basis.n_eigs  # verified: none was missed
    real = eigen._solve_sparse

    def one_lost(C, A, k, **kw):
        lam, V, used = real(C, A, k, **kw)
        return np.delete(lam, 4), np.delete(V, 4, axis=1), used

    monkeypatch.setattr(eigen, "_solve_sparse", one_lost)
    with pytest.raises(ConvergenceError, match="eigenvalues were missed"):
        compute_eigenbasis(dom, 10, dense=False)
    info = hk.heat_kernel_smooth(np.ones(dom.n_points), dom, 0.5, method="spectral", return_info=True)[1]
    assert info.inertia is None or info.inertia == info.n_eigs


def test_inertia_count_matches_a_dense_spectrum(domains):
    from hksmooth.solvers.factor import inertia_count

    for name in ("lshape", "sphere", "rectangle"):
        dom = domains[name]
        C, A = dom.operators("neumann").reduced
        lam = la.eigh(C.toarray(), A.toarray(), eigvals_only=True)
        for j in (3, 17, 40):
            mu = 0.5 * (lam[j] + lam[j + 1])
            if lam[j + 1] - lam[j] > 1e-6 * lam[j + 1]:
                assert inertia_count(C, A, mu) == j + 1
