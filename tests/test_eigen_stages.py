"""The stages of :func:`hksmooth.compute_eigenbasis`, each on its own.

``compute_eigenbasis`` is a composition of named stages: check the request,
plan the modes (:class:`_SolveSizes`, :func:`_planned_modes`), solve until the
cut lies inside what was computed (:func:`_solve_to_the_cut`, one solve at a
time by :func:`_solve_once`, the block solver stopped by :class:`_BlockStop`,
the cut by :func:`_kept_modes`), check the basis (:func:`_checked_basis`) and
write it to the cache.  References: dense ``scipy.linalg.eigh`` of the same
pencil, and prescribed spectra.
"""

import math

import numpy as np
import pytest
import scipy.linalg as la

import hksmooth as hk
import hksmooth.solvers.eigen as eigen
from hksmooth.errors import ConvergenceError, InputDataError, MemoryBudgetError

def _box(shape):
    return hk.Domain.from_mask(np.ones(shape, bool))


def _pencil(dom, bc="neumann"):
    ops = dom.operators(bc)
    C, A = ops.reduced
    return ops, C, A, (float(abs(C).sum(axis=0).max()), float(abs(A).sum(axis=0).max()))


# ------------------------------------------------------------------ check
def test_check_eigen_request_returns_the_checked_options():
    dom = _box((4, 4))
    assert eigen._check_eigen_request(dom, 5, bc="dirichlet", lumped=None, sigma=None, tol=1e-6,
                                      solver="auto") == ("dirichlet", None, 1e-6, None, 5)
    assert eigen._check_eigen_request(dom, None, bc="neumann", lumped=True, sigma=2, tol=0.01,
                                      solver="block") == ("neumann", True, 0.01, 2.0, None)


@pytest.mark.parametrize("change, words", [
    (dict(domain=np.eye(3)), "must be a hksmooth.Domain"),
    (dict(bc="robin"), "bc"),
    (dict(tol=1.5), "tol"),
    (dict(solver="arpack"), "solver must be one of"),
    (dict(n_eigs=None), "give n_eigs, or sigma"),
    (dict(n_eigs=None, sigma=-1.0), "positive"),
    (dict(n_eigs=0), "n_eigs"),
    (dict(n_eigs=2.5), "n_eigs"),
])
def test_check_eigen_request_refuses_each_bad_option(change, words):
    kw = dict(domain=_box((4, 4)), n_eigs=5, bc="neumann", lumped=None, sigma=None, tol=1e-6, solver="auto")
    kw.update(change)
    with pytest.raises(InputDataError) as exc:
        eigen._check_eigen_request(kw.pop("domain"), kw.pop("n_eigs"), **kw)
    assert words in str(exc.value)


# ------------------------------------------------------------------ plan
def test_solve_sizes():
    s = eigen._SolveSizes(10_000)
    assert s.solve_size(3) == 7 and s.solve_size(100) == 110 and s.solve_size(9_995) == 10_000
    assert eigen._SolveSizes(10_000, low_modes=True).solve_size(100) == 100
    assert not s.dense_for(100) and s.dense_unknowns(100) == 0
    assert s.dense_for(9_090) and s.dense_unknowns(9_090) == 10_000   # 9,999 pairs of 10,000: dense
    assert eigen._SolveSizes(eigen.DENSE_MAX_POINTS).dense_for(3)     # small: dense
    assert not eigen._SolveSizes(eigen.DENSE_MAX_POINTS, dense=False).dense_for(3)
    assert eigen._SolveSizes(10_000, dense=True).dense_for(3)
    low = eigen._SolveSizes(10_000, low_modes=True)
    assert not low.dense_for(9_997) and low.dense_for(9_998)


def test_planned_modes_weyl_count_and_refusals(rectangle_mesh):
    dom = hk.Domain.from_mask(np.ones((40, 40, 2), bool))  # 3200 voxels: past the dense size
    sizes = eigen._SolveSizes(dom.n_points)
    opts = dict(tol=1e-6, budget=2**40, solver="auto", factorization="auto")
    assert eigen._planned_modes(dom, sizes, 30, sigma=None, **opts) == 30
    assert eigen._planned_modes(dom, sizes, None, sigma=20.0, **opts) == eigen.estimate_n_modes(dom, 20.0, 1e-6)
    with pytest.raises(InputDataError, match="nearly the whole spectrum"):
        eigen._planned_modes(dom, sizes, None, sigma=1e-3, **opts)
    with pytest.raises(InputDataError, match=r"n_eigs = 3201 exceeds the number of unknowns \(3200\)"):
        eigen._planned_modes(dom, sizes, 3201, sigma=None, **opts)
    mesh = hk.Domain.from_mesh(*rectangle_mesh(1.0, 1.0, 10, 10))  # 121 vertices, 40 on the boundary
    n_free = mesh.operators("dirichlet").reduced[0].shape[0]
    assert n_free == 81
    with pytest.raises(InputDataError, match=r"\(81 after Dirichlet elimination\)"):
        eigen._planned_modes(mesh, eigen._SolveSizes(n_free), 100, sigma=None, **opts)
    with pytest.raises(MemoryBudgetError):
        eigen._planned_modes(dom, sizes, 500, sigma=None, **dict(opts, budget=10**6))


# ------------------------------------------------------------------ the cut
def test_kept_modes_extends_a_cluster_and_finds_the_cut_off():
    lam = np.array([0.0, 1.0, 2.0, 2.0, 2.0, 3.0, 4.0])
    assert eigen._kept_modes(lam, target=3) == 5            # the cluster at 2 is not split
    assert eigen._kept_modes(lam, target=2) == 2
    assert eigen._kept_modes(lam, target=99) == 7           # at most what was computed
    # sigma's cut-off: the first nonzero lambda with sigma lambda > ln(1 / tol), to the end of its cluster
    sigma = math.log(1e6) / 1.5                             # cut-off at lambda = 1.5
    assert eigen._kept_modes(lam, target=1, sigma=sigma, tol=1e-6, n_free=100) == 5
    assert eigen._kept_modes(lam[:4], target=1, sigma=0.01, tol=1e-6, n_free=100) == 4  # not reached: more
    assert eigen._kept_modes(lam, target=1, sigma=sigma, tol=1e-6, n_free=1) == 1  # every unknown kept already
    # a huge sigma: zeros computed as 1e-17 are zero (one mode per piece is kept, not the first alone)
    two = np.array([1e-17, -2e-17, 0.3, 0.7])
    assert eigen._kept_modes(two, target=1, sigma=1e300, tol=1e-6, scale=1.0, n_free=50, n_components=2) == 3
    assert eigen._kept_modes(two, target=1, sigma=1e300, tol=1e-6, scale=1.0, n_free=50, n_components=1) == 3
    # at least one mode per connected piece, even where a piece's lowest eigenvalue is not zero to rounding
    weak = np.array([0.0, 1e-6, 0.4, 0.9])
    assert eigen._kept_modes(weak, target=1, sigma=1e300, tol=1e-6, scale=1.0, n_free=50, n_components=3) == 3
    assert eigen._kept_modes(weak, target=1, sigma=1e300, tol=1e-6, scale=1.0, n_free=50, n_components=1) == 2


class _Ahead:
    def __init__(self, answer):
        self.answer, self.asked = answer, []

    def confirms(self, k, top, nxt):
        self.asked.append((k, top, nxt))
        return self.answer


def test_block_stop():
    lam = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    good, loose = np.full(6, 1e-12), np.array([1e-12, 1e-12, 1e-12, 1e-3, 1e-3, 1e-3])
    keep3 = lambda lam_: min(3, lam_.size)  # noqa: E731
    stop = eigen._BlockStop(keep3, 1e-3)
    assert stop(lam, good, n_conv=6, k_wanted=4) and stop.extend is None      # placed, converged, apart
    assert not stop(lam, good, n_conv=2, k_wanted=4)                          # a kept pair not converged
    assert not stop(lam, loose, n_conv=3, k_wanted=4)                         # the value past the cut loose
    ahead = _Ahead(False)
    assert not eigen._BlockStop(keep3, 1e-3, ahead)(lam, good, 6, 4) and ahead.asked == [(3, 2.0, 3.0)]
    keep5 = lambda lam_: min(5, lam_.size)  # noqa: E731
    stop = eigen._BlockStop(keep5, 1e-3)
    assert stop(lam, good, n_conv=6, k_wanted=4) and stop.extend == 5         # the cut past the wanted pairs
    every = lambda lam_: lam_.size  # noqa: E731  (a cut-off not reached by the loose values)
    stop = eigen._BlockStop(every, 1e-3)
    assert not stop(lam, loose, n_conv=3, k_wanted=4) and stop.extend is None
    assert stop(lam, good, n_conv=6, k_wanted=4) and stop.extend == 6         # ... past every wanted one


# ------------------------------------------------------------------ one solve
def test_solve_once_dense_and_sparse_agree_with_dense_eigh():
    dom = hk.Domain.from_mask(np.ones((30, 24), bool))
    ops, C, A, norms = _pencil(dom)
    ref = la.eigh(C.toarray(), A.toarray(), eigvals_only=True)[:60]
    common = dict(shift=1e-3, factorization="auto", lumped=True, dim=2, norms=norms)
    stop = eigen._BlockStop(lambda lam_: lam_.size, 1e-3)
    stop.extend = 7  # an earlier solve's: every solve starts afresh
    lam, V, res, backend = eigen._solve_once(C, A, 60, dense=True, solver="auto", stop=stop, timings={}, **common)
    assert backend == "dense" and res is None and stop.extend is None
    np.testing.assert_allclose(lam, ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(V.T @ (A @ V), np.eye(60), atol=1e-10)
    for solver, kind in (("auto", "block"), ("lanczos", "lanczos")):
        lam, V, res, backend = eigen._solve_once(C, A, 60, dense=False, solver=solver, timings={}, **common)
        assert backend.startswith(kind + "/")
        assert (res is not None) == (kind == "block")
        np.testing.assert_allclose(lam, ref, rtol=1e-8, atol=1e-10)


def test_solve_once_falls_back_to_arpack_where_the_default_block_solver_fails(monkeypatch, caplog):
    dom = hk.Domain.from_mask(np.ones((30, 24), bool))
    ops, C, A, norms = _pencil(dom)
    real = eigen._solve_sparse
    kinds = []

    def failing(*a, solver, **k):
        kinds.append(solver)
        if solver == "block":
            k["enough"].extend = 99  # whatever a failed solve left is not the next one's
            raise ConvergenceError("did not converge")
        return real(*a, solver=solver, **k)

    monkeypatch.setattr(eigen, "_solve_sparse", failing)
    stop = eigen._BlockStop(lambda lam_: lam_.size, 1e-3)
    common = dict(dense=False, shift=1e-3, factorization="auto", lumped=True, dim=2, norms=norms, timings={})
    with caplog.at_level("INFO", logger="hksmooth.solvers.eigen"):
        lam, V, res, backend = eigen._solve_once(C, A, 60, solver="auto", stop=stop, **common)
    assert kinds == ["block", "lanczos"] and backend.startswith("lanczos/") and stop.extend is None
    assert "reference solver" in caplog.text
    with pytest.raises(ConvergenceError):  # asked for by name: no fallback
        eigen._solve_once(C, A, 60, solver="block", stop=stop, **common)


def test_a_volume_whose_block_basis_does_not_fit_is_solved_by_arpack():
    """A volume's block basis is 2 k columns (BASIS_FACTOR_3D), a surface's 1.5 k: the fit was checked with
    1.5 k, so 240 modes of an 8^3 box (264 computed, 528 columns of 512) raised an internal ValueError
    ('the block Krylov solver needs n > m + b'); hksmooth IMG --method spectral --sigma 2 on the vessels
    sample did the same."""
    dom = _box((8, 8, 8))
    basis = hk.compute_eigenbasis(dom, 240, dense=False)
    ops, C, A, _ = _pencil(dom)
    ref = la.eigh(C.toarray(), A.toarray(), eigvals_only=True)
    assert basis.n_eigs >= 240
    np.testing.assert_allclose(basis.eigenvalues, ref[: basis.n_eigs], rtol=1e-9, atol=1e-11)
    assert not hk.solvers.krylov.block_fits(264, 512, hk.solvers.krylov.BASIS_FACTOR_3D)
    assert hk.solvers.krylov.block_fits(264, 512, hk.solvers.krylov.BASIS_FACTOR)


@pytest.mark.parametrize("shape, factor", [((10, 10, 10), "BASIS_FACTOR_3D"), ((40, 30), "BASIS_FACTOR")])
def test_the_fit_and_the_block_solve_use_one_basis_factor(monkeypatch, shape, factor):
    from hksmooth.solvers import krylov

    seen = {}
    real_fits, real_solver = eigen.block_fits, eigen.block_krylov_schur
    monkeypatch.setattr(eigen, "block_fits", lambda k, n, f: seen.setdefault("fits", f) and real_fits(k, n, f))
    monkeypatch.setattr(eigen, "block_krylov_schur",
                        lambda *a, basis_factor, **k: seen.setdefault("solve", basis_factor)
                        and real_solver(*a, basis_factor=basis_factor, **k))
    dom = _box(shape)
    ops, C, A, norms = _pencil(dom)
    _, _, _, backend = eigen._solve_once(C, A, 60, dense=False, shift=1e-3, factorization="auto", solver="auto",
                                         lumped=True, dim=dom.dim, norms=norms, timings={})
    assert backend.startswith("block/")
    assert seen == {"fits": getattr(krylov, factor), "solve": getattr(krylov, factor)}


# ------------------------------------------------------------------ solve until the cut
def test_solve_to_the_cut_grows_the_solve_while_the_cut_is_at_its_end(monkeypatch):
    """A prescribed spectrum: clusters of 5 at 1, 2, 3, ...; the first solves end inside a cluster, so the
    solve grows (at least 1.5 times, past the cut) until the cut lies inside what was computed."""
    spectrum = np.repeat(np.arange(200, dtype=float), 5)
    asked = []

    def fake(C, A, k_solve, *, stop, **kw):
        asked.append(k_solve)
        return spectrum[:k_solve], np.zeros((3, k_solve)), None, "fake"

    monkeypatch.setattr(eigen, "_solve_once", fake)
    sizes = eigen._SolveSizes(1000)
    keep = lambda lam_: eigen._kept_modes(lam_, target=41)  # noqa: E731  (inside the cluster 40-44)
    common = dict(keep_count=keep, shift=1e-3, factorization="auto", solver="auto", lumped=True, dim=2,
                  ahead=None, norms=(1.0, 1.0), timings={}, n_points=1000, budget=2**40)
    lam, V, res, k_keep, backend = eigen._solve_to_the_cut(None, None, 41, sizes, **common)
    # 45 computed: the cluster 40-44 reaches their end; then 62 kept asked (1.5 x 41), 68 computed
    assert asked == [45, 68] and k_keep == 45 and lam.size == 68
    asked.clear()
    keep30 = lambda lam_: eigen._kept_modes(lam_, target=30)  # noqa: E731  (between two clusters)
    lam, V, res, k_keep, backend = eigen._solve_to_the_cut(None, None, 30, sizes, **dict(common, keep_count=keep30))
    assert asked == [34] and k_keep == 30 and lam.size == 34
    asked.clear()
    with pytest.raises(MemoryBudgetError):  # the extension to 62 modes is checked against the budget
        eigen._solve_to_the_cut(None, None, 41, sizes, **dict(common, budget=50 * 8 * 1000))
    assert asked == [45]


def test_solve_to_the_cut_follows_the_block_solvers_cut_past_its_pairs(monkeypatch):
    asked = []

    def fake(C, A, k_solve, *, stop, **kw):
        asked.append(k_solve)
        stop.extend = None  # as _solve_once does before every solve
        if len(asked) == 1:
            stop.extend = 80  # the block solver stopped: the cut lies at 80, past its 55 pairs
        lam = np.arange(k_solve, dtype=float)
        return lam, np.zeros((3, k_solve)), None, "fake"

    monkeypatch.setattr(eigen, "_solve_once", fake)
    keep = lambda lam_: min(80, lam_.size)  # noqa: E731
    lam, V, res, k_keep, backend = eigen._solve_to_the_cut(
        None, None, 50, eigen._SolveSizes(1000), keep_count=keep, shift=1e-3, factorization="auto",
        solver="auto", lumped=True, dim=2, ahead=None, norms=(1.0, 1.0), timings={}, n_points=1000, budget=2**40)
    assert asked == [55, 89] and k_keep == 80


# ------------------------------------------------------------------ the basis checked
def test_checked_basis_zeroes_rounding_fixes_signs_and_refuses_bad_pairs(rectangle_mesh):
    dom = hk.Domain.from_mesh(*rectangle_mesh(2.0, 1.5, 9, 7))  # Dirichlet eliminates its boundary vertices
    for bc in ("neumann", "dirichlet"):
        ops, C, A, norms = _pencil(dom, bc)
        lam, V = la.eigh(C.toarray(), A.toarray(), subset_by_index=(0, 12))
        lam = lam.copy()
        if bc == "neumann":
            lam[0] = 3e-17  # the constant, computed
        V = -V
        common = dict(C=C, A=A, ops=ops, domain=dom, norms=norms, scale=dom.stiffness_scale, backend="dense",
                      verify=True, ahead=None, timings={})
        basis = eigen._checked_basis(lam, V, None, 10, **common)
        assert basis.n_eigs == 10 and basis.eigenvalues[0] == (0.0 if bc == "neumann" else lam[0])
        full = basis.eigenfunctions
        assert full.shape == (dom.n_points, 10) and not full.flags.writeable
        eliminated = ~np.isin(np.arange(dom.n_points), ops.free)
        assert eliminated.any() == (bc == "dirichlet")
        np.testing.assert_array_equal(full[eliminated], 0.0)  # the eliminated rows
        np.testing.assert_allclose(np.abs(full[ops.free]), np.abs(V[:, :10]), atol=1e-14)
        free = full[ops.free]
        assert np.all(free[np.argmax(np.abs(free), axis=0), np.arange(10)] > 0)  # the largest entry positive
        assert basis.inertia is None and not basis.complete and basis.bc == bc
        bad = V.copy()
        bad[:, 3] += 1e-3 * np.random.default_rng(0).standard_normal(bad.shape[0])
        with pytest.raises(ConvergenceError, match="eigenpair 3"):
            eigen._checked_basis(lam, bad, None, 10, **common)


def test_checked_basis_counts_the_inertia_after_a_sparse_solve():
    dom = hk.Domain.from_mask(np.ones((9, 7), bool))
    ops, C, A, norms = _pencil(dom)
    lam, V = la.eigh(C.toarray(), A.toarray(), subset_by_index=(0, 12))
    common = dict(C=C, A=A, ops=ops, domain=dom, norms=norms, scale=dom.stiffness_scale, ahead=None)
    basis = eigen._checked_basis(lam, V, None, 10, backend="lanczos/superlu", verify=True, timings={}, **common)
    assert basis.inertia == 10
    with pytest.raises(ConvergenceError, match="eigenvalues were missed"):  # a pair left out: the count says so
        eigen._checked_basis(np.delete(lam, 4), np.delete(V, 4, axis=1), None, 10, backend="lanczos/superlu",
                             verify=True, timings={}, **common)
    basis = eigen._checked_basis(lam, V, None, 10, backend="lanczos/superlu", verify=False, timings={}, **common)
    assert basis.inertia is None


def test_the_cache_stage_writes_what_the_read_stage_reads(tmp_path):
    dom = hk.Domain.from_mask(np.ones((9, 7), bool))
    ops, C, A, _ = _pencil(dom)
    basis = hk.compute_eigenbasis(dom, 8)
    entry = eigen._basis_cache_entry(ops, C, A, 8, None, 1e-6, tmp_path, False)
    eigen._write_cached_basis(entry, basis)
    back = eigen._read_cached_basis(entry, ops, dom, C.shape[0])
    np.testing.assert_array_equal(back.eigenvalues, basis.eigenvalues)
    np.testing.assert_array_equal(back.eigenfunctions, basis.eigenfunctions)
    np.testing.assert_array_equal(back.residuals, basis.residuals)
    assert back.complete == basis.complete


def test_a_dense_solve_after_a_block_stop_past_its_pairs_ends_the_loop(monkeypatch):
    """The block solver stops where the cut lies past its wanted pairs (``extend``); when the larger solve
    that follows is dense, that stale cut made the old loop ask for every pair again and again."""
    dom = hk.Domain.from_mask(np.ones((20, 20), bool))  # 400 unknowns
    monkeypatch.setattr(eigen, "DENSE_MAX_POINTS", 100)  # 275 pairs sparse, then 400 (all of them) dense
    calls = []
    real_dense = eigen._solve_dense

    def dense(C, A, k):
        calls.append(k)
        assert len(calls) <= 2, "the loop does not end"
        return real_dense(C, A, k)

    def sparse(C, A, k, *, enough=None, **kw):  # the block solver: it stopped, the cut past its 10 pairs
        lam, V = real_dense(C, A, k)
        assert enough(lam, np.full(k, 1e-14), k, 10)
        return lam, V, "fake"

    monkeypatch.setattr(eigen, "_solve_dense", dense)
    monkeypatch.setattr(eigen, "_solve_sparse", sparse)
    basis = hk.compute_eigenbasis(dom, 250, solver="lanczos", verify=False)
    assert calls == [400] and basis.n_eigs >= 250
    ref = la.eigh(*(m.toarray() for m in dom.operators("neumann").reduced), eigvals_only=True)
    np.testing.assert_allclose(basis.eigenvalues, ref[: basis.n_eigs], rtol=1e-9, atol=1e-11)
