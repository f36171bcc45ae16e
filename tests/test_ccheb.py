"""The compiled CSR Chebyshev steps and sweeps (``hksmooth_native.ccheb``) against scipy's steps.

:class:`hksmooth.solvers.operators.CsrHeatOperator` puts the unknowns of a
mesh in reverse Cuthill-McKee order and runs one signal in sweeps of several
fused steps, each trailing the one before by more than the matrix's
half-bandwidth.  A sweep must do the arithmetic of single steps: the results
agree with scipy's steps (the same operator in the natural order, no sweeps)
to the rounding of the recurrence, for every sweep length, one or several
bandwidths, both boundary conditions and both precisions, and with a lag too
short for the bandwidth the result is wrong (the test of the lag itself).
The kernel refuses invalid patterns and overlapping buffers.

Without a C compiler the package falls back to scipy's product and these tests
skip, except on CI (``CI=true``), where a missing build is a failure.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from nativehelpers import require_compiled

import hksmooth as hk
from hksmooth.solvers import operators as ops_module
from hksmooth.solvers.chebyshev import chebyshev_heat_coefficients
from hksmooth.solvers.exact import ExactHeatSmoother

require_compiled(ops_module.ccheb, "ccheb", "CSR Chebyshev kernel")
ccheb = ops_module.ccheb


@pytest.fixture(scope="module")
def sphere_domain(icosphere):
    v, f = icosphere(10.0, 4)  # 2,562 vertices: above CSR_REORDER_MIN
    v = v * [1.0, 1.6, 0.7]  # an ellipsoid: non-uniform masses, obtuse triangles before the flips
    return hk.Domain.from_mesh(v, f)


@pytest.fixture(scope="module")
def open_domain(icosphere):
    v, f = icosphere(10.0, 4)
    keep = v[f].mean(axis=1)[:, 2] > -9.0  # a sphere with a hole: over CSR_REORDER_MIN free vertices
    f = f[keep]
    used = np.unique(f)
    renumber = np.full(len(v), -1)
    renumber[used] = np.arange(used.size)
    return hk.Domain.from_mesh(v[used], renumber[f])


def _scipy_result(domain, values, sigmas, bc, dtype, tol):
    saved = ops_module.ccheb
    ops_module.ccheb = None
    try:
        smoother = ExactHeatSmoother(domain, bc=bc, dtype=dtype)
        return smoother.apply(values, sigmas, tol=tol)
    finally:
        ops_module.ccheb = saved


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_compiled_sweeps_match_scipy_steps(sphere_domain, open_domain, bc, dtype):
    dom = open_domain if bc == "dirichlet" else sphere_domain
    rng = np.random.default_rng(5)
    x = rng.standard_normal(dom.n_points)
    sigmas = [0.5, 3.0, 12.0]
    tol = 1e-10 if dtype == np.float64 else 1e-4
    smoother = ExactHeatSmoother(dom, bc=bc, dtype=dtype)
    got, info = smoother.apply(x, sigmas, tol=tol)
    op, _ = smoother._get(1)
    assert op.implementation == "compiled" and op.sweep_steps >= 2
    ref, rinfo = _scipy_result(dom, x, sigmas, bc, dtype, tol)
    assert info.degree == rinfo.degree > 20
    # both within the recurrence's rounding bound of each other (the bound already holds the tail)
    unit = np.finfo(dtype).eps
    scale = np.abs(x).max()
    assert np.abs(got - ref).max() <= (200 * unit * info.degree) * scale
    if dtype == np.float64:  # and the same heat equation: a dense reference (eigh of M^-1/2 C M^-1/2)
        ops = dom.operators(bc)
        C, M = (m.toarray() for m in ops.reduced)
        r = 1.0 / np.sqrt(np.diag(M))
        lam, Q = np.linalg.eigh(r[:, None] * C * r[None, :])
        u = x[ops.free] / r  # M^1/2 u: the mass norm is the Euclidean norm
        for j, s in enumerate(sigmas):
            exact = Q @ (np.exp(-s * lam) * (Q.T @ u))
            err = np.linalg.norm(got[ops.free, j] / r - exact) / np.linalg.norm(u)
            assert err <= info.error_estimate[j] + 1e-13


@pytest.mark.parametrize("q", [1, 2, 3, 5, 8])
@pytest.mark.parametrize("n_sums", [1, 3])
def test_sweep_of_q_steps_equals_q_single_steps(sphere_domain, q, n_sums):
    op = sphere_domain.heat_operator("neumann")
    Sh = op.S_hat
    n = op.n_free
    rng = np.random.default_rng(q)
    P0, C0 = rng.standard_normal(n), rng.standard_normal(n)
    coefs = rng.standard_normal((q, n_sums))
    acc0 = [rng.standard_normal(n) for _ in range(n_sums)]
    # the sweep, in place
    P, C, accs = P0.copy(), C0.copy(), [a.copy() for a in acc0]
    ccheb.sweep(Sh.indptr, Sh.indices, Sh.data, P, C, tuple(accs), tuple(map(tuple, coefs)), False, None, op.lag,
                7, False)
    # the reference: q steps T_k = S T_{k-1} - T_{k-2} with scipy
    prev, cur, ref = P0.copy(), C0.copy(), [a.copy() for a in acc0]
    for i in range(q):
        new = Sh @ cur - prev
        for j in range(n_sums):
            ref[j] += coefs[i, j] * new
        prev, cur = cur, new
    last, before = (P, C) if q % 2 else (C, P)  # T_{k+q-1} is in P for odd q
    bound = 1e-12 * np.abs(cur).max()
    np.testing.assert_allclose(last, cur, rtol=0, atol=bound)
    if q >= 2:
        np.testing.assert_allclose(before, prev, rtol=0, atol=bound)
    for j in range(n_sums):
        np.testing.assert_allclose(accs[j], ref[j], rtol=0, atol=1e-12 * np.abs(ref[j]).max())


def test_start_of_the_recurrence(sphere_domain):
    """``start``: T_1 = S T_0 / 2 first, the sums set (``first``) or added to (no ``first``)."""
    op = sphere_domain.heat_operator("neumann")
    Sh = op.S_hat
    n = op.n_free
    rng = np.random.default_rng(9)
    T0 = rng.standard_normal(n)
    c = chebyshev_heat_coefficients([0.7], 4.0, 5)[:, 0]
    P, C, acc = T0.copy(), np.zeros(n), np.full(n, np.nan)
    ccheb.sweep(Sh.indptr, Sh.indices, Sh.data, P, C, (acc,), tuple((x,) for x in c[1:]), True, (c[0],), op.lag,
                64, False)
    T = [T0, 0.5 * (Sh @ T0)]
    for _ in range(3):
        T.append(Sh @ T[-1] - T[-2])
    ref = sum(ck * Tk for ck, Tk in zip(c, T))
    np.testing.assert_allclose(acc, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_allclose(C, T[3], rtol=0, atol=1e-12 * np.abs(T[3]).max())  # T_{1+i}: C for even i
    np.testing.assert_allclose(P, T[4], rtol=0, atol=1e-12 * np.abs(T[4]).max())
    acc2 = np.ones(n)
    P, C = T0.copy(), np.zeros(n)
    ccheb.sweep(Sh.indptr, Sh.indices, Sh.data, P, C, (acc2,), ((2.0,),), True, None, op.lag, 64, False)
    np.testing.assert_allclose(acc2, 1.0 + 2.0 * T[1], rtol=0, atol=1e-12)


def test_a_lag_below_the_bandwidth_gives_another_result(sphere_domain):
    """The lag is what makes a sweep exact: one row short of the half-bandwidth, fronts read rows that
    the front before has not yet written (or the next one has overwritten)."""
    op = sphere_domain.heat_operator("neumann")
    Sh = op.S_hat
    band = ccheb.bandwidth(Sh.indptr, Sh.indices)
    dense = Sh.toarray()
    i, j = np.nonzero(dense)
    assert band == int(np.abs(i - j).max()) and op.lag == band + 1
    rng = np.random.default_rng(3)
    P0, C0 = rng.standard_normal(Sh.shape[0]), rng.standard_normal(Sh.shape[0])
    results = {}
    for lag in (band + 1, band // 2):
        P, C, acc = P0.copy(), C0.copy(), np.zeros_like(P0)
        ccheb.sweep(Sh.indptr, Sh.indices, Sh.data, P, C, (acc,), ((1.0,),) * 4, False, None, lag, 1, False)
        results[lag] = acc
    prev, cur, ref = P0, C0, np.zeros_like(P0)
    for _ in range(4):
        prev, cur = cur, Sh @ cur - prev
        ref += cur
    assert np.abs(results[band + 1] - ref).max() <= 1e-12 * np.abs(ref).max()
    assert np.abs(results[band // 2] - ref).max() > 1e-3 * np.abs(ref).max()


def test_invalid_input_is_refused():
    A = sp.csr_matrix(np.array([[2.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 2.0]]))
    ip, ix = A.indptr.astype(np.int32), A.indices.astype(np.int32)
    P, C, acc = np.ones(3), np.ones(3), np.zeros(3)
    bad = ix.copy()
    bad[2] = 7
    with pytest.raises(ValueError, match="CSR"):
        ccheb.sweep(ip, bad, A.data, P, C, (acc,), ((1.0,),), False, None, 2, 1, False)
    with pytest.raises(ValueError):
        ccheb.sweep(ip, ix, A.data, P, C, (P,), ((1.0,),), False, None, 2, 1, False)  # a sum aliases P
    with pytest.raises(ValueError):
        ccheb.sweep(ip, ix, A.data, P, np.ones(2), (acc,), ((1.0,),), False, None, 2, 1, False)  # short C
    with pytest.raises(ValueError):
        ccheb.sweep(ip, ix, A.data.astype(np.float32), P, C, (acc,), ((1.0,),), False, None, 2, 1, False)
    with pytest.raises(ValueError):
        ccheb.sweep(ip, ix, A.data, P, C, (acc,), ((1.0, 2.0),), False, None, 2, 1, False)  # 2 coefs, 1 sum


def test_small_domains_and_many_signals_use_scipy(icosphere):
    small = hk.Domain.from_mesh(*icosphere(1.0, 2))  # 162 vertices: every vector fits in cache
    assert small.heat_operator("neumann").implementation == "scipy"
