"""The block Krylov-Schur eigen-solver against the ARPACK shift-invert Lanczos reference.

Issue 15's agreement criteria: eigenvalues to 1e-10 relative, eigenspaces to
1e-8 (sine of the largest principal angle in the mass inner product), with
repeated eigenvalues (a sphere: icosahedral symmetry keeps exact multiplicities
3, 4 and 5 of ``l (l + 1)``, more than the solver's block of 4 vectors) and
several zero modes (the vessel sample's pieces).  Subspaces are compared per
cluster of equal eigenvalues, never single eigenvectors of a repeated one.
"""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import scipy.sparse as sp

from hksmooth import Domain, compute_eigenbasis
from hksmooth.errors import ConvergenceError, InputDataError
from hksmooth.solvers import krylov
from hksmooth.solvers.factor import factorize, inertia_count, pardiso_available

DATA = Path(__file__).resolve().parents[1] / "examples" / "data"


def _vessels():
    img = nib.load(str(DATA / "vessels_mask.nii.gz"))
    return Domain.from_mask(np.asanyarray(img.dataobj) > 0, affine=img.affine)


def _agree(block, ref, subspace_distance, clusters):
    assert block.n_eigs == ref.n_eigs
    lam, lam_ref = block.eigenvalues, ref.eigenvalues
    scale = float(lam_ref[-1])
    assert np.max(np.abs(lam - lam_ref)) <= 1e-10 * scale
    k = block.n_eigs
    groups = clusters(lam_ref, rtol=1e-6)  # near-degenerate (relative gap < 1e-6) modes form one space
    for g in groups:
        d = subspace_distance(block.eigenfunctions[:, g], ref.eigenfunctions[:, g], mass=ref.mass)
        assert d <= 1e-8, (g, d)
    assert subspace_distance(block.eigenfunctions, ref.eigenfunctions, mass=ref.mass) <= 1e-8
    G = block.eigenfunctions.T @ (block.mass @ block.eigenfunctions)
    assert np.abs(G - np.eye(k)).max() <= 1e-10
    return groups


def test_block_solver_matches_lanczos_on_the_sphere(icosphere, subspace_distance, clusters, monkeypatch):
    v, f = icosphere(nsub=3)  # 642 vertices
    dom = Domain.from_mesh(v, f)
    # blocks of 4 vectors, smaller than the sphere's clusters (the default for 66 pairs is 5)
    monkeypatch.setattr(krylov, "default_block_size", lambda k: 4)
    block = compute_eigenbasis(dom, 60, dense=False, solver="block")
    ref = compute_eigenbasis(dom, 60, dense=False, solver="lanczos")
    groups = _agree(block, ref, subspace_distance, clusters)
    # the test means something: clusters larger than the block (4 vectors) are present
    assert max(g.stop - g.start for g in groups) > 4
    # and the spectrum is the sphere's: l (l + 1) with multiplicity 2 l + 1, to the mesh's accuracy
    lam = block.eigenvalues
    assert lam[0] == 0.0
    np.testing.assert_allclose(lam[1:4], 2.0, rtol=0.02)
    np.testing.assert_allclose(lam[4:9], 6.0, rtol=0.03)
    assert block.inertia == block.n_eigs


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_block_solver_matches_lanczos_on_the_vessels(bc, subspace_distance, clusters):
    dom = _vessels()
    assert dom.n_components > 1
    block = compute_eigenbasis(dom, 60, bc=bc, solver="block")
    ref = compute_eigenbasis(dom, 60, bc=bc, solver="lanczos")
    _agree(block, ref, subspace_distance, clusters)
    n_zero = int(np.sum(block.eigenvalues == 0.0))
    assert n_zero == (dom.n_components if bc == "neumann" else 0)
    assert block.inertia == block.n_eigs


def test_block_solver_exact_multiplicities_of_a_cube(subspace_distance, clusters):
    """A 6^3 voxel cube: multiplicities of 6 and more (sums of three 1D spectra), a random start of 4 vectors."""
    dom = Domain.from_mask(np.ones((6, 6, 6), bool))
    C, A = dom.operators("neumann").reduced
    lam_d, V_d = np.linalg.eigh(C.toarray() / dom.voxel_volume)
    s = 1e-3 * dom.stiffness_scale
    solve, _ = factorize((C + s * A).tocsr(), "superlu")
    k = 70
    lam, V, _ = krylov.block_krylov_schur(C, A, k, solve=solve, shift=s, a_diag=A.diagonal())
    groups = clusters(lam_d[: k + 1], rtol=1e-8)
    g_end = [g.stop for g in groups if g.stop <= k][-1]
    np.testing.assert_allclose(lam[:g_end], lam_d[:g_end], rtol=0, atol=1e-10 * lam_d[g_end])
    assert max(g.stop - g.start for g in groups if g.stop <= g_end) >= 6
    Vd = V_d / np.sqrt(dom.voxel_volume)
    for g in groups:
        if g.stop <= g_end:
            assert subspace_distance(V[:, g], Vd[:, g], mass=A) <= 1e-8


def test_block_solver_refuses_a_basis_larger_than_the_problem():
    dom = Domain.from_mask(np.ones((4, 4), bool))
    C, A = dom.operators("neumann").reduced
    solve, _ = factorize((C + 0.01 * A).tocsr(), "superlu")
    with pytest.raises(ValueError, match="dense solver"):
        krylov.block_krylov_schur(C, A, 10, solve=solve, shift=0.01)
    assert not krylov.block_fits(10, 16)


def test_block_solver_reports_non_convergence():
    dom = _vessels()
    C, A = dom.operators("neumann").reduced
    s = 1e-3 * dom.stiffness_scale
    solve, _ = factorize((C + s * A).tocsr(), "auto")
    with pytest.raises(ConvergenceError, match="did not converge"):
        krylov.block_krylov_schur(C, A, 60, solve=solve, shift=s, max_restarts=0)


def test_inertia_backends_agree_with_a_dense_count():
    """Sylvester counts of C - mu A: SuperLU's L D L^T, rslab's (its ordering race, and the nested dissection
    it takes in 3D) and (when installed) PARDISO's, against eigvalsh."""
    dom = Domain.from_mask(np.ones((7, 6, 5), bool))
    C, A = dom.operators("neumann").reduced
    lam = np.linalg.eigvalsh(C.toarray() / dom.voxel_volume)
    backends = [("superlu", None), ("rslab", None), ("rslab", 3)] + ([("pardiso", 3)] if pardiso_available() else [])
    for mu in (0.3, 1.7, 4.05):
        expected = int(np.sum(lam < mu))
        assert abs(lam - mu).min() > 1e-3  # mu is not an eigenvalue
        for backend, dim in backends:
            assert inertia_count(C, A, mu, backend=backend, dim=dim) == expected, (backend, dim, mu)
    with pytest.raises(InputDataError, match="backend must be"):
        inertia_count(C, A, 0.3, backend="cholespy")  # a Cholesky has no inertia to count


def test_factorizations_solve_several_right_hand_sides():
    """Every backend, on the 3D path ``factorize`` takes for a volume (rslab: one nested dissection): blocks and
    single columns (F-ordered views too, as the block solver hands them) solved to a normwise backward error
    of 1e-14, at a condition number of about 2e3 (measured: 2e-16 to 5e-16)."""
    dom = _vessels()
    C, A = dom.operators("neumann").reduced
    M = (C + 1e-3 * dom.stiffness_scale * A).tocsr()
    rng = np.random.default_rng(0)
    B = rng.standard_normal((M.shape[0], 5))
    norm_M = sp.linalg.norm(M, 1)
    backends = ["cholespy", "superlu", "rslab"] + (["pardiso"] if pardiso_available() else [])
    for backend in backends:
        solve, used = factorize(M, backend, dim=3)
        assert used == backend
        for rhs in (B, np.ascontiguousarray(B.T).T, B[:, 2]):
            X = solve(rhs)
            assert X.shape == rhs.shape
            backward = np.abs(M @ X - rhs).max() / (norm_M * np.abs(X).max() + np.abs(rhs).max())
            assert backward <= 1e-14, (backend, backward)


def test_pardiso_inertia_with_diagonal_pivots_agrees_with_bunch_kaufman_and_a_dense_count():
    """PARDISO's 1x1-pivot L D L^T (the fast first try of inertia_count) counts as its 2x2 pivots and eigvalsh do.

    Without PARDISO the same counts are checked on SuperLU by the test above;
    here both pivoting modes are compared where PARDISO is installed, else the
    public count (SuperLU) against the dense spectrum, so the check always runs."""
    dom = Domain.from_mask(np.ones((9, 8, 7), bool))
    C, A = dom.operators("neumann").reduced
    lam = np.linalg.eigvalsh(C.toarray() / dom.voxel_volume)
    for mu in (0.05, 0.9, 2.3):
        expected = int(np.sum(lam < mu))
        assert 0 < expected < lam.size and abs(lam - mu).min() > 1e-3
        assert inertia_count(C, A, mu) == expected
        if pardiso_available():
            from hksmooth.solvers.factor import PardisoFactor

            M = (C - mu * A).tocsr()
            for two_by_two in (False, True):
                f = PardisoFactor(M, definite=False, two_by_two=two_by_two)
                assert f.n_perturbed == 0
                assert (f.n_negative, f.n_positive) == (expected, lam.size - expected), (two_by_two, mu)



def test_inertia_count_runs_ahead_of_convergence_and_verifies_the_same_cut(caplog, monkeypatch):
    """The inertia count started in a second thread, once the cut had converged loosely, is the count
    of the final basis: the same eigenvalues below its mu as a dense eigvalsh, and the same basis as
    the serial count (INERTIA_AHEAD off)."""
    from hksmooth.solvers import eigen

    monkeypatch.setattr(eigen, "usable_cpus", lambda: 2)
    dom = Domain.from_mask(np.ones((15, 13, 12), bool))  # 2340 voxels: the sparse block solver
    with caplog.at_level("INFO", logger="hksmooth.solvers.eigen"):
        basis = compute_eigenbasis(dom, 60)
    assert "in a second thread" in caplog.text
    assert "counting again" not in caplog.text
    monkeypatch.setattr(eigen, "INERTIA_AHEAD", False)
    serial = compute_eigenbasis(dom, 60)
    np.testing.assert_array_equal(basis.eigenvalues, serial.eigenvalues)
    assert basis.inertia == serial.inertia == basis.n_eigs
    C, A = dom.operators("neumann").reduced
    lam_d = np.linalg.eigvalsh(C.toarray() / dom.voxel_volume)
    mu = float(caplog.text.split("eigenvalues below ")[1].split()[0])
    assert basis.eigenvalues[-1] < mu < lam_d[basis.n_eigs]
    assert int(np.sum(lam_d < mu)) == basis.n_eigs


def test_an_early_cut_outside_the_final_gap_is_counted_again():
    """_InertiaAhead waits for the cut (and one value past it) to converge, puts mu in the middle of the
    gap, and hands its count back only where mu lies in the middle half of the final gap."""
    from hksmooth.solvers.eigen import _InertiaAhead

    d = np.arange(20, dtype=float)  # the pencil (diag(0..19), I): i eigenvalues below i - 0.5
    C, A = sp.diags(d).tocsr(), sp.identity(20, format="csr")
    ahead = _InertiaAhead(C, A, 0.01, lambda lam: min(5, lam.size))
    lam = d[:8].copy()
    rel = np.full(8, 1e-12)
    rel[5:] = 1e-3  # the value past the cut has not converged: no start
    ahead(lam, rel)
    assert ahead.mu is None
    rel[5] = 1e-9
    lam[5] = 5.0 + 1e-7
    ahead(lam, rel)
    assert ahead.mu == pytest.approx(4.5 + 5e-8)
    assert ahead.count(4.0, 5.0, {}) == 5
    late = _InertiaAhead(C, A, 0.01, lambda lam: min(5, lam.size))
    late(lam, rel)
    # the final gap moved: mu = 4.5 is no longer in its middle half
    assert late.count(4.0, 4.6, {}) is None


def test_auto_factorisation_prefers_cholespy_on_surfaces_and_a_nested_dissection_in_3d():
    """3D: PARDISO where installed, else rslab (a dependency: the plain install's nested dissection), never
    cholespy's minimum degree; surfaces: cholespy.  ``resolve_backend`` (the cost model's) names the same."""
    from hksmooth.solvers.factor import auto_backends, resolve_backend

    assert auto_backends(2)[0] == "cholespy" and auto_backends(1)[0] == "cholespy"
    assert auto_backends(3)[:2] == ("pardiso", "rslab") and auto_backends(None)[:2] == ("pardiso", "rslab")
    dom = _vessels()
    C, A = dom.operators("neumann").reduced
    M = (C + 1e-3 * dom.stiffness_scale * A).tocsr()
    B = np.random.default_rng(1).standard_normal((M.shape[0], 3))
    for dim, expected in ((2, "cholespy"), (3, "pardiso" if pardiso_available() else "rslab")):
        solve, used = factorize(M, "auto", dim=dim)
        assert used == expected == resolve_backend("auto", dim)
        assert np.abs(M @ solve(B) - B).max() <= 1e-10 * np.abs(B).max() * sp.linalg.norm(M, 1)


def test_block_pairs_out_of_order_are_sorted_with_their_vectors(monkeypatch):
    """The block solver's pairs take their Rayleigh quotients (no Rayleigh-Ritz step): pairs handed back out
    of ascending order are put in order, vectors with their values, before the truncation."""
    from hksmooth.solvers import eigen

    dom = _vessels()
    ref = compute_eigenbasis(dom, 60, solver="block")
    real = eigen._solve_sparse

    def swapped(C, A, k, **kw):
        lam, V, used = real(C, A, k, **kw)
        order = np.arange(lam.size)
        order[[20, 40]] = [40, 20]
        return lam[order], np.ascontiguousarray(V.T[order]).T, used

    monkeypatch.setattr(eigen, "_solve_sparse", swapped)
    out = compute_eigenbasis(dom, 60, solver="block")
    assert out.n_eigs == ref.n_eigs and np.all(np.diff(out.eigenvalues) >= 0)
    np.testing.assert_allclose(out.eigenvalues, ref.eigenvalues, rtol=0, atol=1e-12 * ref.eigenvalues[-1])
    np.testing.assert_allclose(np.abs(out.eigenfunctions[:, [20, 40]]), np.abs(ref.eigenfunctions[:, [20, 40]]),
                               atol=1e-8)


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_block_solver_stops_once_the_inertia_count_verifies_the_cut(bc, subspace_distance, clusters, monkeypatch,
                                                                     caplog):
    """The pairs computed past the cut need not converge once the count in the second thread matches the
    converged pairs below it: the solver stops early, and the kept basis still agrees with ARPACK's."""
    import logging

    from hksmooth.solvers import eigen

    monkeypatch.setattr(eigen, "usable_cpus", lambda: 2)  # the second thread, whatever this machine has
    real = eigen._InertiaAhead.__call__

    def synchronous(self, lam, rel_res):  # the count done at once: the stop does not depend on timing
        real(self, lam, rel_res)
        if self._future is not None:
            self._future.result()

    monkeypatch.setattr(eigen._InertiaAhead, "__call__", synchronous)
    dom = _vessels()
    with caplog.at_level(logging.INFO, logger="hksmooth.solvers.krylov"):
        block = compute_eigenbasis(dom, 60, bc=bc, solver="block")
    stops = [r.getMessage() for r in caplog.records if "stopped with" in r.getMessage()]
    assert stops, "the solver did not stop before all pairs had converged"
    ref = compute_eigenbasis(dom, 60, bc=bc, solver="lanczos")
    _agree(block, ref, subspace_distance, clusters)
    assert block.inertia == block.n_eigs


def test_the_early_stop_waits_for_a_running_count_and_a_missing_copy():
    """``_InertiaAhead.confirms``: a count still running, or one that finished inside the middle half of the
    gap with another value (a copy of a multiple eigenvalue is missing), keeps the solver going; a count that
    agrees lets it stop, and so does one that cannot tell (failed, ``mu`` outside the gap, never started:
    the eigen-solve counts again at the end)."""
    from concurrent.futures import Future

    from hksmooth.solvers import eigen

    ahead = eigen._InertiaAhead(None, None, 0.1, lambda x: min(4, x.size) if x.size > 4 else x.size)

    def with_count(value, mu=4.0, done=True):  # the cut after 4 values: the gap (3, 5)
        fut = Future()
        if done:
            fut.set_exception(value) if isinstance(value, Exception) else fut.set_result(value)
        ahead._future, ahead.mu = fut, mu
        return ahead.confirms(4, 3.0, 5.0)

    assert with_count(4) is True
    assert with_count(5) is False  # one more eigenvalue below mu than found: a copy is still missing
    assert with_count(4, done=False) is False  # never waited for
    assert with_count(RuntimeError("singular")) is True
    assert with_count(5, mu=3.4) is True and with_count(5, mu=4.6) is True  # outside the middle half
    ahead._future = None
    assert ahead.confirms(4, 3.0, 5.0) is True  # no count started


def test_the_count_and_a_pardiso_solver_share_mkls_threads(monkeypatch):
    """The count in the second thread asks for all but one core's MKL threads; with a PARDISO factor the
    solver's thread drops to one MKL thread while the count runs and gets its setting back once it has
    finished; with another factor the solver's setting is left alone."""
    import threading

    from hksmooth.solvers import eigen

    calls = []
    setting = {}
    counts = []

    def fake_threads(n):  # MKL's per-thread setting, recorded by thread
        me = threading.get_ident()
        calls.append((me, n))
        prev = setting.get(me, 0)
        setting[me] = n
        return prev

    real_count = eigen.inertia_count

    def recorded_count(C, A, mu, **kw):
        counts.append((threading.get_ident(), kw.get("threads")))
        return real_count(C, A, mu, **kw)

    monkeypatch.setattr(eigen, "mkl_local_threads", fake_threads)
    monkeypatch.setattr(eigen, "inertia_count", recorded_count)
    monkeypatch.setattr(eigen, "usable_cpus", lambda: 4)
    d = np.arange(20, dtype=float)
    C, A = sp.diags(d).tocsr(), sp.identity(20, format="csr")
    lam, rel = d[:8].copy(), np.full(8, 1e-12)
    main = threading.get_ident()
    for backend, shared in (("pardiso", True), ("cholespy", False)):
        calls.clear()
        setting.clear()
        counts.clear()
        ahead = eigen._InertiaAhead(C, A, 0.01, lambda lam: min(5, lam.size))
        ahead.share_cores(backend)
        ahead(lam, rel)  # the count starts
        ahead._future.result()
        ahead(lam, rel)  # the next report sees it finished: the solver's thread gets its threads back
        ahead.release_cores()  # idempotent
        assert ahead.count(4.0, 5.0, {}) == 5
        assert len(counts) == 1 and counts[0][0] != main and counts[0][1] == 3  # 4 cores, one for the solver
        assert calls == ([(main, 1), (main, 0)] if shared else [])


def test_inertia_count_on_fewer_mkl_threads_counts_the_same_and_restores_them(monkeypatch):
    """``inertia_count(threads=...)``: PARDISO's factorisation runs on at most that many MKL threads (never
    more than MKL's own setting), the thread's setting is restored afterwards, and the count is the same."""
    from hksmooth.solvers import factor

    dom = Domain.from_mask(np.ones((14, 12, 11), bool))
    C, A = dom.operators("neumann").reduced
    lam = np.linalg.eigvalsh(C.toarray() / dom.voxel_volume)
    mu = 0.5 * (lam[30] + lam[31]) if lam[31] - lam[30] > 1e-9 else 0.5 * (lam[29] + lam[30])
    expected = int(np.sum(lam < mu))
    if not pardiso_available():  # SuperLU counts (no MKL): the argument changes nothing
        assert factor.mkl_max_threads() is None and factor.mkl_local_threads(1) is None
        assert inertia_count(C, A, mu, threads=1) == expected
        return
    seen = []
    real = factor.PardisoFactor

    class Recording(real):
        def __init__(self, *a, **kw):
            seen.append(factor.mkl_max_threads())
            super().__init__(*a, **kw)

    monkeypatch.setattr(factor, "PardisoFactor", Recording)
    before = factor.mkl_max_threads()
    assert inertia_count(C, A, mu, backend="pardiso", threads=1) == expected
    assert seen[0] == 1 and factor.mkl_max_threads() == before
    seen.clear()
    assert inertia_count(C, A, mu, backend="pardiso", threads=10 * before) == expected
    assert seen[0] == before  # never more than MKL's own setting


# --------------------------------------- cuts through repeated eigenvalues (issue 24 item 12)
def _sphere_clusters_match(lam, n_l, rtol):
    """Eigenvalues of the first ``n_l`` complete clusters are ``l (l + 1)`` (unit sphere) with multiplicity
    ``2 l + 1``, to the mesh's accuracy ``rtol``, and the clusters are apart by far more than that."""
    assert lam.size == n_l**2
    for l in range(n_l):
        g = lam[l * l:(l + 1) ** 2]
        np.testing.assert_allclose(g, l * (l + 1), rtol=rtol, atol=1e-12)


@pytest.mark.parametrize("laplacian, lumped", [("cotan", False), ("robust", True)])
def test_default_solver_at_the_end_of_a_cluster_on_a_10k_sphere(icosphere, laplacian, lumped, monkeypatch):
    """49 modes end exactly at the 13-fold l = 6 cluster; the 4 pairs computed past the cut fall in the next
    (15-fold) one, where they converge only as fast as its tiny splitting allows.  The old default (block
    Krylov-Schur) raised 'did not converge 53 eigenpairs in 200 restarts' with either operator."""
    from hksmooth.solvers import eigen

    # one CPU (no count in a second thread: the stop rests on the Ritz values, the count comes at the end)
    # with one operator, two CPUs with the other
    monkeypatch.setattr(eigen, "usable_cpus", lambda: 1 if laplacian == "cotan" else 2)
    v, f = icosphere(1.0, 5)  # 10,242 vertices
    dom = Domain.from_mesh(v, f, laplacian=laplacian)
    basis = compute_eigenbasis(dom, 49, lumped=lumped)
    # every pair passed the residual guard (backward error 1e-8) and the inertia counts no eigenvalue
    # below the cut that the basis lacks: with the analytic multiplicities, the eigenspaces are the sphere's
    _sphere_clusters_match(basis.eigenvalues, 7, rtol=5e-3)  # 0.4 % measured at l = 6
    assert basis.inertia == 49


@pytest.mark.parametrize("laplacian, lumped, k", [("cotan", False, 49), ("cotan", False, 55), ("robust", True, 64),
                                                  ("robust", True, 70)])
def test_default_solver_at_and_inside_clusters_on_a_2k_sphere(icosphere, laplacian, lumped, k, subspace_distance,
                                                            clusters):
    """Cuts at the end of the l = 6 and l = 7 clusters (49, 64) and inside the l = 7 and l = 8 ones
    (55, 70): the default solver's basis is the reference's (ARPACK), the cut extended to the same end of a
    cluster, with no eigenvalue below it missed (inertia)."""
    v, f = icosphere(1.0, 4)  # 2,562 vertices
    dom = Domain.from_mesh(v, f, laplacian=laplacian)
    basis = compute_eigenbasis(dom, k, lumped=lumped)
    ref = compute_eigenbasis(dom, k, lumped=lumped, solver="lanczos")
    _agree(basis, ref, subspace_distance, clusters)
    assert basis.n_eigs >= k and basis.inertia == basis.n_eigs
    if k in (49, 64):
        _sphere_clusters_match(basis.eigenvalues, int(round(np.sqrt(k))), rtol=0.03)


def test_a_failed_default_solve_falls_back_to_the_reference_solver(icosphere, monkeypatch, caplog):
    """Whatever makes the block solver fail, the default (solver='auto') computes the basis with ARPACK and
    says so under -v (INFO); solver='block', asked for by name, still raises."""
    import logging

    from hksmooth.solvers import eigen

    def failing(*args, **kwargs):
        raise ConvergenceError("the block Krylov-Schur solver did not converge (simulated)")

    v, f = icosphere(1.0, 4)
    dom = Domain.from_mesh(v, f, laplacian="robust")
    ref = compute_eigenbasis(dom, 49, lumped=True, solver="lanczos")
    monkeypatch.setattr(eigen, "block_krylov_schur", failing)
    with caplog.at_level(logging.INFO, logger="hksmooth.solvers.eigen"):
        basis = compute_eigenbasis(dom, 49, lumped=True)
    assert "reference solver (ARPACK Lanczos) instead" in caplog.text
    assert "lanczos/" in caplog.text.split("eigenbasis: ")[-1]
    np.testing.assert_array_equal(basis.eigenvalues, ref.eigenvalues)
    with pytest.raises(ConvergenceError, match="simulated"):
        compute_eigenbasis(dom, 49, lumped=True, solver="block")


def test_an_extended_solve_keeps_the_modes_asked_for():
    """n_eigs = 41 on a 12^3 voxel cube falls in a 6-fold cluster that the first solve (45 pairs) ends in:
    the solve is extended, and the basis still ends at that cluster's end (45 modes, the analytic count of
    the sums of three path spectra), not at the cluster the extended solve size falls in (the old code
    returned 63 modes, 47 gave 72)."""
    n = 12
    path = 2.0 - 2.0 * np.cos(np.pi * np.arange(n) / n)  # the Neumann voxel path's eigenvalues (unit spacing)
    lam = np.sort((path[:, None, None] + path[None, :, None] + path[None, None, :]).ravel())
    dom = Domain.from_mask(np.ones((n, n, n), bool))
    for k in (41, 47):
        expected = int(np.sum(lam <= lam[k - 1] * (1 + 1e-9)))
        basis = compute_eigenbasis(dom, k)
        assert basis.n_eigs == expected, (k, basis.n_eigs, expected)
        np.testing.assert_allclose(basis.eigenvalues, lam[:expected], rtol=1e-9, atol=1e-12)


def test_rslab_count_reuses_the_factors_analysis_and_analyses_another_pattern(monkeypatch):
    """The count of ``C - mu A`` reuses the analysis of the shift-invert factor of ``C + s A`` (one pattern: no
    second ordering), counts as eigvalsh does, and a pattern the analysis is not of is analysed afresh."""
    import rslab

    dom = Domain.from_mask(np.ones((9, 8, 7), bool))
    C, A = dom.operators("neumann").reduced
    lam = np.linalg.eigvalsh(C.toarray() / dom.voxel_volume)
    solve, used = factorize((C + 1e-3 * dom.stiffness_scale * A).tocsr(), "rslab", dim=3)
    assert used == "rslab" and solve.analysis is not None
    analyses = []
    real = rslab.analyze
    monkeypatch.setattr(rslab, "analyze", lambda *a, **kw: analyses.append(1) or real(*a, **kw))
    for mu in (0.05, 0.9, 2.3):
        expected = int(np.sum(lam < mu))
        assert inertia_count(C, A, mu, backend="rslab", dim=3, analysis=solve.analysis) == expected
    assert analyses == []  # the factor's analysis served every count
    other = Domain.from_mask(np.ones((6, 5, 4), bool))
    C2, A2 = other.operators("neumann").reduced
    lam2 = np.linalg.eigvalsh(C2.toarray() / other.voxel_volume)
    assert inertia_count(C2, A2, 1.3, backend="rslab", dim=3, analysis=solve.analysis) == int(np.sum(lam2 < 1.3))
    assert analyses == [1]
