"""Thick-restart block Lanczos (block Krylov-Schur) for many low eigenpairs of ``C psi = lambda A psi``.

The operator is the shift-invert ``T = (C + s A)^-1 A`` (``s > 0``), which is
self-adjoint in the ``A``-inner product and has the eigenvalues
``theta = 1 / (lambda + s)``: the lowest ``lambda`` are its largest
``theta``.  Compared with ARPACK's single-vector implicitly restarted Lanczos
(:func:`scipy.sparse.linalg.eigsh`), which spends most of its time in
memory-bound ``dgemv`` reorthogonalisation and restarts when ``k`` is in the
hundreds, this solver

* applies ``T`` to a block of ``b`` vectors at once (one multi-right-hand-side
  solve with the sparse factor: 2-3x cheaper per vector than single solves);
* orthogonalises blocks in the ``A``-inner product by classical Gram-Schmidt
  (``dgemm``: BLAS-3), first against the two blocks the Lanczos recurrence
  couples a new block to and then in one sweep over the whole basis (a
  second only where the DGKS test asks), and inside the block by the
  eigen-decomposition of its Gram matrix;
* restarts by keeping the wanted Ritz vectors (Krylov-Schur: the basis is
  rotated in place, chunk by chunk, so the basis is the only ``n x m``
  array), locks the converged ones (a restart rotates only the rest), and
  checks convergence inside a cycle where that costs little, so it stops
  without filling the basis.

The basis is stored as rows (``(m, n)``, C order), so that the first ``k``
rows, the result, are shrunk in place at the end without a copy.
Convergence is judged on the Krylov-Schur residual of every wanted pair,
``||T y - theta y||_A <= rtol theta``; the caller refines the result by a
Rayleigh-Ritz step on ``(C, A)`` and checks explicit residuals and an inertia
count (:mod:`hksmooth.solvers.eigen`), so a pair this solver got wrong never
goes unnoticed.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from ..errors import ConvergenceError

try:  # the compiled mass product (setup.py, optional): scipy's product without it
    from hksmooth_native import csparse
except ImportError:  # pragma: no cover - no C compiler at install time
    csparse = None

__all__ = ["block_krylov_schur", "MassRows", "block_fits", "basis_shape", "default_block_size", "default_basis_size",
           "BASIS_FACTOR", "BASIS_FACTOR_3D", "converged_prefix", "gather_rows"]

logger = logging.getLogger(__name__)

#: rows per chunk of the in-place basis rotation (about 16 MB of workspace at m = 400)
_ROW_CHUNK = 4096
#: after the two sweeps of classical Gram-Schmidt ("twice is enough"), a third where a row's
#: A-norm still dropped below this fraction in the second (Daniel-Gragg-Kaufman-Stewart).  A
#: single sweep with a looser test was tried (0.1: half the orthogonalisation time on fsaverage5)
#: and lost orthogonality geometrically on a cube's repeated eigenvalues
_DGKS = 0.7
#: orthogonalise first against the blocks of the recurrence (see _gram_schmidt); False: two full sweeps
_LOCAL_FIRST = True
#: a convergence check inside a cycle (an eigh of the basis's H) runs once the blocks expanded since the
#: last one cost this many times its flops (fsaverage5: a check after every block cost 1 s of 2.5)
_CHECK_RATIO = 20.0
#: a block at most this ill-conditioned is A-orthonormalised by one sweep of its Gram matrix's
#: eigen-decomposition (orthonormal to about eps cond^2), from the products the Gram-Schmidt
#: sweeps left; above it, a second sweep from fresh products (one sparse product more a block)
_ONE_SWEEP_COND = 2.0
#: block directions with a Gram eigenvalue below this fraction of the largest are dependent
_RANK_RTOL = 1e-20


def default_block_size(k: int) -> int:
    """Block size for ``k`` wanted pairs: ``k / 12`` between 4 and 8.

    Measured on fsaverage5 (220 pairs): block 8 needs 680 solves, 16 needs
    944 and 24 needs 1128; the larger blocks' cheaper solves do not pay for
    the extra ones.  On the 2 mm MNI152 mask (110 pairs, PARDISO) block 8
    beat block 6 (52 s against 56 s): PARDISO solves 8 columns in the time
    of 6."""
    return int(min(8, max(4, k // 12)))


#: basis columns per wanted pair of :func:`default_basis_size`: where solves are dear (the fill of a
#: 3D factor) a larger basis needs fewer of them (2 mm MNI152 mask, 110 pairs, block 8: 512 solves
#: and 39 s with 2 k columns, 608 solves and 52 s with 1.5 k); on a surface the orthogonalisation
#: dominates and 1.5 k keeps the basis within twice the result (163,842 vertices, 220 pairs: 44 s
#: with 2 k, 47 s with 1.5 k)
BASIS_FACTOR_3D, BASIS_FACTOR = 2.0, 1.5


def default_basis_size(k: int, block: int, n: int, factor: float = BASIS_FACTOR) -> int:
    """Basis columns for ``k`` wanted pairs: ``factor k``, at least ``k`` plus 3 blocks (at most ``n``)."""
    m = k + max(int(math.ceil((factor - 1.0) * k)), 3 * block)
    m = int(math.ceil(m / block)) * block
    return int(min(m, n - (n % block) if n > block else n))


def basis_shape(k: int, n: int, *, block=None, basis_size=None, factor: float = BASIS_FACTOR):
    """``(b, m)``: the block size and the basis columns :func:`block_krylov_schur` uses for ``k`` pairs of ``n``
    unknowns (``block``, ``basis_size``: its arguments, None for the defaults)."""
    b = int(block) if block else default_block_size(k)
    b = max(1, min(b, max(1, (n - k) // 2)))
    m = int(basis_size) if basis_size else default_basis_size(k, b, n, factor)
    m = max(m, k + 2 * b)
    return b, int(math.ceil(m / b)) * b


def block_fits(k: int, n: int, factor: float = BASIS_FACTOR) -> bool:
    """Whether the default basis for ``k`` pairs fits ``n`` unknowns (else use ARPACK or the dense solver).

    ``factor`` is the solve's (:data:`BASIS_FACTOR_3D` for a volume): the basis
    :func:`block_krylov_schur` would build with it, one block to spare.
    """
    b, m = basis_shape(k, n, factor=factor)
    return m + b < n


class MassRows:
    """``A W`` for blocks of vectors stored as rows: ``MassRows(A)(W)`` for ``W`` of shape ``(b, n)``.

    Returns ``(b, n)``: C-ordered for a diagonal ``A`` (``a_diag``, lumped),
    else the transposed view of a C-ordered ``(n, b)`` array (what BLAS
    products and cholespy's solve take as they are).  A sparse ``A`` uses the
    compiled :mod:`hksmooth_native.csparse` kernel where it is built and the
    matrix has int32 indices (163,842-vertex cotangent mass, ``b = 8``: about
    5 ms against 7-10 ms for scipy's product with its copies), else scipy's
    product.
    """

    def __init__(self, A, a_diag=None):
        self.n = int(A.shape[0])
        self._diag = None if a_diag is None else np.ascontiguousarray(a_diag, dtype=np.float64)
        self._csr = None
        self._A = None
        if self._diag is not None:
            return
        A = sp.csr_matrix(A)
        if csparse is not None and A.indices.dtype == np.int32 and A.indptr.dtype == np.int32:
            self._csr = (np.ascontiguousarray(A.indptr), np.ascontiguousarray(A.indices),
                         np.ascontiguousarray(A.data, dtype=np.float64))
        else:
            self._A = A

    def __call__(self, W):
        if self._diag is not None:
            return W * self._diag
        if self._csr is None:
            return (self._A @ W.T).T
        W = np.ascontiguousarray(W, dtype=np.float64)
        b = W.shape[0]
        out = np.empty((self.n, b))
        scratch = np.empty(self.n * min(b, 8))  # the rows transposed, 8 at a time
        csparse.rows_product(*self._csr, W, scratch, out, self.n, b)
        return out.T


def _subtract_product(W, c, Q):
    """``W -= c.T @ Q`` a chunk of columns at a time: no ``b x n`` temporary beside the basis."""
    cT = np.ascontiguousarray(c.T)
    for c0 in range(0, W.shape[1], _ROW_CHUNK):
        c1 = min(W.shape[1], c0 + _ROW_CHUNK)
        W[:, c0:c1] -= cT @ Q[:, c0:c1]


def _gram_schmidt(W, basis, aprod, lo=0):
    """Block classical Gram-Schmidt of the rows of ``W`` against ``basis`` (in place): the coefficients.

    ``lo > 0``: the rows ``basis[lo:]`` hold every component of ``W`` that
    exact arithmetic gives it (the Lanczos recurrence couples a new block to
    the last two only), so a first, cheap pass projects those out, and one
    sweep over the whole basis then removes the rounding-level rest; a
    second full sweep runs only where that sweep still cut a row's A-norm
    below ``_DGKS`` (Daniel-Gragg-Kaufman-Stewart).  ``lo = 0``: two full
    sweeps ("twice is enough"), a third by the same test.  Each full sweep
    reads the ``n x j`` basis twice, which is what the orthogonalisation
    costs: the local first pass halves it.

    Returns the coefficients, the Gram matrix ``W A W^T`` of the final rows
    and their products ``A W`` (both ``None`` where a row was zeroed), which
    the block's normalisation reuses.
    """
    h = np.zeros((basis.shape[0], W.shape[0]))
    AW = aprod(W)
    before = np.diag(_gram(W, AW))
    start = before
    if lo > 0:
        local = basis[lo:]
        c = local @ AW.T
        del AW
        _subtract_product(W, c, local)
        h[lo:] += c
        AW = aprod(W)
        before = np.diag(_gram(W, AW))
    first_check = 0 if lo > 0 else 1
    for sweep in range(3):
        c = basis @ AW.T
        del AW  # one b x n product alive at a time (the memory peak is the basis plus a few blocks)
        _subtract_product(W, c, basis)
        h += c
        AW = aprod(W)
        G = _gram(W, AW)
        after = np.diag(G)
        if sweep >= first_check and np.all(after > _DGKS * _DGKS * before):
            break
        before = after
    # a row (numerically) in the span of the basis: the Krylov space is invariant there
    dead = after <= 1e-24 * start
    if dead.any():
        W[dead] = 0.0
        G = AW = None
    return h, G, AW


def _gram(W, AW):
    """The symmetric ``b x b`` Gram matrix ``W (A W)^T`` (one small GEMM; its diagonal holds the A-norms)."""
    G = W @ AW.T
    return 0.5 * (G + G.T)


def _orthogonalize(W, basis, aprod, lo=0):
    """Orthogonalise the new block ``W`` against ``basis`` and A-orthonormalise it, in place.

    ``lo``: see :func:`_gram_schmidt`.
    Returns ``(h, R, AW)`` with ``W_old.T = basis.T @ h + W_new.T @ R`` (column form)
    and ``AW``, ``A W_new`` or ``None`` (see :func:`_orthonormalize_block`).
    An ill-conditioned block is swept against the basis once more after
    its normalisation, so the amplified rounding does not leave it
    non-orthogonal to the basis.
    """
    h, G, AW = _gram_schmidt(W, basis, aprod, lo)
    R, cond, AW = _orthonormalize_block(W, aprod, basis, G, AW)
    if cond > 1e4:
        h2, G, AW = _gram_schmidt(W, basis, aprod)
        R2, _, AW = _orthonormalize_block(W, aprod, basis, G, AW)
        h = h + h2 @ R
        R = R2 @ R
    return h, R, AW


def _orthonormalize_block(W, aprod, basis, G=None, AW=None):
    """A-orthonormalise the rows of ``W`` in place; returns ``(R, cond, AW_new)`` with ``W_old = R.T @ W_new``.

    ``G``, ``AW``: the Gram matrix ``W A W^T`` of the rows as given and their
    products ``A W`` (each saves one product with a consistent mass).
    ``AW_new``: ``A W_new``, from the last sweep's product by the same ``b x b``
    transform as the rows (the next Lanczos step's right-hand side, one sparse
    product saved), or ``None`` where random rows replaced dependent ones.
    A block whose condition number is at most ``_ONE_SWEEP_COND`` (nearly
    every block after the Gram-Schmidt sweeps: median 1.35 on fsaverage5)
    is normalised by one sweep, from the given products.

    By the eigen-decomposition of the block's Gram matrix (twice: stable for
    any conditioning; once, see above).  Directions of the block that are numerically
    dependent (the Krylov space is exhausted or a multiple eigenvalue has
    more copies than the block has vectors) are replaced by random rows
    orthogonalised against ``basis`` and the rest of the block; their entries
    in ``R`` are zero, so the Krylov-Schur relation stays exact.
    """
    b = W.shape[0]
    rng = np.random.default_rng(b + basis.shape[0])
    R_total = np.eye(b)
    cond = 1.0
    for sweep in range(2):
        if sweep == 1 or G is None:
            AW = aprod(W)
            G = _gram(W, AW)
        sig, U = la.eigh(G)
        sig, U = sig[::-1], U[:, ::-1]
        top = max(float(sig[0]), 1e-300)
        good = sig > _RANK_RTOL * top
        if sweep == 0:
            cond = math.sqrt(top / max(float(sig[-1]), 1e-300))
        if good.all():
            Tn = (U / np.sqrt(sig)).T
            Wn = Tn @ W
            R = (U * np.sqrt(sig)).T  # W = R.T @ Wn
            one_sweep = sweep == 0 and cond <= _ONE_SWEEP_COND and AW is not None
            AW = Tn @ AW if (sweep == 1 or one_sweep) and AW is not None else None
            if one_sweep:  # Wn is A-orthonormal to about eps cond^2: a second sweep would change nothing
                W[:] = Wn
                return R, cond, AW
        else:
            AW = None
            g = int(good.sum())
            Wn = np.empty_like(W)
            Wn[:g] = (U[:, :g] / np.sqrt(sig[:g])).T @ W
            R = np.zeros((b, b))
            R[:g] = (U[:, :g] * np.sqrt(sig[:g])).T
            fresh = rng.standard_normal((b - g, W.shape[1]))
            for _ in range(3):
                for Q in (basis, Wn[:g]):
                    if Q.shape[0]:
                        fresh -= (Q @ aprod(fresh).T).T @ Q
            Gf = fresh @ aprod(fresh).T
            sf, Uf = la.eigh(0.5 * (Gf + Gf.T))
            Wn[g:] = (Uf / np.sqrt(np.maximum(sf, 1e-300))).T @ fresh
        W[:] = Wn
        R_total = R @ R_total
    return R_total, cond, AW


def converged_prefix(ok) -> int:
    """Length of the leading run of True in the boolean array ``ok``."""
    return int(np.argmin(ok)) if not ok.all() else int(ok.size)


class _Ritz:
    """Ritz pairs of the basis ``V[:j]``: the locked ones (fixed) and those of the active block ``H[nl:j, nl:j]``.

    ``theta_a, S_a, coupling_a, res_a``: the active pairs, largest ``theta``
    first, their eigenvectors in ``H``, their residual along the next block
    ``V[j:j + b]`` and its norm.  ``order`` sorts all pairs (locked first in
    the arrays) by descending ``theta``; ``n_conv`` is the converged prefix in
    that order (locked pairs converged when they were locked)."""

    def __init__(self, H, j, b, rtol, nl, theta_l, res_l):
        Hm = H[nl:j, nl:j]
        theta, S = la.eigh(0.5 * (Hm + Hm.T))
        self.theta_a, self.S_a = theta[::-1], S[:, ::-1]
        self.coupling_a = H[j:j + b, j - b:j] @ self.S_a[j - b - nl:j - nl]
        self.res_a = np.linalg.norm(self.coupling_a, axis=0)
        self.theta = np.concatenate([theta_l, self.theta_a])
        self.res = np.concatenate([res_l, self.res_a])
        self.order = np.argsort(-self.theta, kind="stable")
        self.n_conv = converged_prefix((self.res <= rtol * np.abs(self.theta))[self.order])

    def done(self, k, enough, shift):
        """Whether the iteration may stop: ``k`` pairs converged, or ``enough`` says the converged ones do."""
        if self.n_conv >= k:
            return True
        if enough is None or self.n_conv == 0:
            return False
        th = self.theta[self.order]
        with np.errstate(divide="ignore"):
            return bool(enough(1.0 / th - shift, self.res[self.order] / np.abs(th), self.n_conv, k))

    def report(self, monitor, shift):
        if monitor is None:
            return
        th = self.theta[self.order]
        with np.errstate(divide="ignore"):
            monitor(1.0 / th - shift, self.res[self.order] / np.abs(th))


def _rotate(V, S, r0, r1, rows):
    """``V[r0:r0 + S.shape[1]] = S.T @ V[r0:r1]`` in place, a chunk of columns at a time."""
    Sk = np.ascontiguousarray(S.T)
    for c0 in range(0, V.shape[1], _ROW_CHUNK):
        c1 = min(V.shape[1], c0 + _ROW_CHUNK)
        V[r0:r0 + rows, c0:c1] = Sk @ V[r0:r1, c0:c1]


def gather_rows(V, src):
    """``V[:len(src)] = V[src]`` in place (``src``: distinct rows), with one row of workspace."""
    n_rows = int(max(src.max() + 1, src.size))
    perm = np.concatenate([src, np.setdiff1d(np.arange(n_rows), src)])
    if np.array_equal(perm, np.arange(n_rows)):
        return
    done = np.zeros(n_rows, bool)
    for start in range(n_rows):
        if done[start] or perm[start] == start:
            continue
        tmp = V[start].copy()
        cur = start
        while True:
            done[cur] = True
            nxt = int(perm[cur])
            if nxt == start:
                V[cur] = tmp
                break
            V[cur] = V[nxt]
            cur = nxt


def block_krylov_schur(C, A, k: int, *, solve, shift: float, block: int | None = None, basis_size: int | None = None,
                       rtol: float = 1e-12, seed: int = 0, max_restarts: int = 200, a_diag=None, timings=None,
                       monitor=None, basis_factor: float = BASIS_FACTOR, enough=None):
    """The ``k`` lowest eigenpairs of ``C psi = lambda A psi`` by block Krylov-Schur on ``(C + s A)^-1 A``.

    Parameters
    ----------
    C, A : scipy.sparse matrix, shape (n, n)
        Stiffness (symmetric positive semi-definite) and mass (symmetric
        positive definite).
    k : int
        Number of wanted pairs (``k < n``).
    solve : callable
        ``solve(B)`` returns ``(C + s A)^-1 B`` for ``B`` of shape ``(n,)`` or
        ``(n, m)``.
    shift : float
        ``s > 0``.
    block, basis_size : int, optional
        Block size and number of basis columns (defaults:
        :func:`default_block_size`, :func:`default_basis_size`).
    basis_factor : float
        Default basis columns per wanted pair (:data:`BASIS_FACTOR_3D` for
        3D volumes, :data:`BASIS_FACTOR` otherwise).
    rtol : float
        Convergence: ``||T y - theta y||_A <= rtol theta`` for every wanted pair.
    seed : int
        Seed of the random start block.
    max_restarts : int
    a_diag : ndarray, shape (n,), optional
        The diagonal of ``A`` when ``A`` is diagonal (lumped): products by scaling.
    timings : dict, optional
        Filled with ``'solves'``, ``'orthogonalisation'`` and ``'restarts'`` seconds.
    monitor : callable, optional
        ``monitor(lam, rel_res)`` at every convergence check, with the
        ascending Ritz values ``lam`` (``1 / theta - s``) of the current
        basis and their relative residuals ``||T y - theta y||_A / theta``
        (``lam_i`` is within about ``rel_res_i (lam_i + s)`` of an
        eigenvalue).  Lets the caller start work that needs the
        eigenvalues' approximate positions before they have converged.
    enough : callable, optional
        ``enough(lam, rel_res, n_conv, k)`` at every convergence check, with
        the ascending Ritz values ``lam`` (``1 / theta - s``) of the basis,
        their relative residuals (as for ``monitor``) and ``n_conv``, the
        number of leading ones converged to ``rtol``: True ends the iteration
        before all ``k`` pairs have converged, and the rest are returned as
        they are (Ritz pairs of the basis, not converged).  The pairs past a
        cut through a cluster of (near-)repeated eigenvalues converge one by
        one only as fast as the cluster's tiny gaps allow (a 10,242-vertex
        sphere, 53 wanted pairs, 4 of a cluster of 15: not in 200 restarts):
        the caller, which needs them only to place its cut, says when it
        has what it needs.  It must know that nothing it keeps is missing
        (:func:`hksmooth.solvers.eigen.compute_eigenbasis`: an inertia count
        that matches the converged pairs below the cut).

    Returns
    -------
    lam : ndarray, shape (k,)
        Ascending Ritz values ``1 / theta - s``.
    V : ndarray, shape (n, k)
        A-orthonormal Ritz vectors (a transposed view of a C-ordered ``(k, n)`` array).
    n_solves : int
        Columns solved with the factor.

    Raises
    ------
    ConvergenceError
        Not converged after ``max_restarts`` restarts.
    """
    import time

    n = C.shape[0]
    k = int(k)
    b, m = basis_shape(k, n, block=block, basis_size=basis_size, factor=basis_factor)
    if m + b > n:
        raise ValueError(f"the block Krylov solver needs n > m + b ({n} <= {m} + {b}); use the dense solver")
    if timings is None:
        timings = {}
    for key in ("solves", "orthogonalisation", "restarts"):
        timings.setdefault(key, 0.0)
    rng = np.random.default_rng(seed)
    # the basis, rows are vectors: m columns plus the next block
    V = np.empty((m + b, n))
    H = np.zeros((m + b, m))
    V[:b] = rng.standard_normal((b, n))
    # project the start onto range(T): one solve removes the high modes' noise
    t0 = time.perf_counter()
    aprod = MassRows(A, a_diag)
    V[:b] = solve(aprod(V[:b]).T).T
    timings["solves"] += time.perf_counter() - t0
    n_solves = b
    # AV: A times the newest block V[j:j + b], the next right-hand side (None: to be formed)
    _, _, AV = _orthonormalize_block(V[:b], aprod, V[:0])
    p = 0  # vectors kept from the last restart (their H block is diagonal)
    # locked: the converged Ritz vectors V[:nl], kept as they are and decoupled from the rest (their
    # couplings, below rtol theta, are dropped), so that a restart rotates and a Rayleigh-Ritz step
    # diagonalises only the active part of the basis
    nl = 0
    theta_l = np.empty(0)
    res_l = np.empty(0)
    n_conv = 0
    since_check = 0.0  # orthogonalisation flops since the last convergence check
    for restart in range(max_restarts + 1):
        j = p
        ritz = None
        while j < m:
            # expand: W = T V_j (b new vectors), then orthogonalise against V[:j + b]
            t0 = time.perf_counter()
            W = None  # the last block, already copied into V: not alive during this solve
            if AV is None:
                AV = aprod(V[j:j + b])
            W = np.ascontiguousarray(solve(AV.T).T)
            AV = None  # not needed by the orthogonalisation: one b x n block less at the peak
            timings["solves"] += time.perf_counter() - t0
            n_solves += b
            t0 = time.perf_counter()
            basis = V[:j + b]
            # past the first block after a restart, T V_j lies in span(V_{j-1}, V_j) plus the new
            # direction in exact arithmetic (the kept Ritz vectors couple to V_p only)
            lo = j - b if j > p else 0
            h, R, AV = _orthogonalize(W, basis, aprod, lo if _LOCAL_FIRST else 0)
            h[:nl] = 0.0  # the locked vectors' couplings: rounding and below rtol theta
            H[:j + b, j:j + b] = h
            H[j + b:j + 2 * b, j:j + b] = R
            V[j + b:j + 2 * b] = W
            timings["orthogonalisation"] += time.perf_counter() - t0
            j += b
            since_check += 4.0 * b * j * n  # the block's orthogonalisation flops (its solves aside)
            if k + b <= j < m and since_check >= _CHECK_RATIO * 10.0 * (j - nl) ** 3:
                # the Krylov-Schur relation holds at every block: stop as soon as the wanted pairs have
                # converged instead of filling the basis first (an eigh of the active H, about 10 (j - nl)^3
                # flops, against b solves); by flop counts, not timings, so that the result is reproducible
                t0 = time.perf_counter()
                ritz = _Ritz(H, j, b, rtol, nl, theta_l, res_l)
                timings["restarts"] += time.perf_counter() - t0
                since_check = 0.0
                ritz.report(monitor, shift)
                if ritz.done(k, enough, shift):
                    break
                ritz = None
        mj = j  # basis size of this cycle: m, or less where the wanted pairs converged early
        t0 = time.perf_counter()
        if ritz is None:
            ritz = _Ritz(H, mj, b, rtol, nl, theta_l, res_l)
            ritz.report(monitor, shift)
        n_conv = ritz.n_conv
        logger.debug("block Krylov-Schur restart %d: %d of %d wanted pairs converged (%d locked)", restart,
                     min(n_conv, k), k, nl)
        if ritz.done(k, enough, shift):
            if n_conv < k:
                logger.info("block Krylov-Schur: stopped with %d of %d pairs converged, the cut verified", n_conv, k)
            sel = ritz.order[:k]  # the k largest theta, locked or active
            active = np.sort(sel[sel >= nl] - nl)
            _rotate(V, ritz.S_a[:, active], nl, mj, active.size)
            # rows now: the locked ones, then the selected active ones in descending theta
            src = np.where(sel < nl, sel, nl + np.searchsorted(active, sel - nl))
            gather_rows(V, src)
            timings["restarts"] += time.perf_counter() - t0
            lam = 1.0 / ritz.theta[sel] - shift  # ascending, since theta is descending
            del basis, W
            V.resize((k, n), refcheck=False)  # in place: no second n x k array
            return lam, V.T, n_solves
        # keep the wanted pairs plus a quarter of the rest of the basis (Krylov-Schur), a whole number of
        # blocks so that the expansion ends at m: every locked vector and the leading active ones.  A
        # quarter, not half: fewer, cheaper restarts for a few more solves (163,842 vertices, 220 pairs:
        # 872 solves against 840, restarts 2.8 s against 4.0 s, 28.1 s against 29.4 s in all)
        keep = min(m - b, int(math.ceil((k + max(b, (m - k) // 4)) / b)) * b)
        ka = keep - nl
        _rotate(V, ritz.S_a[:, :ka], nl, mj, ka)
        q = converged_prefix(ritz.res_a[:ka] <= rtol * np.abs(ritz.theta_a[:ka]))
        q = min(q, max(0, k - nl))  # lock the converged leading active pairs, at most k in all
        theta_l = np.concatenate([theta_l, ritz.theta_a[:q]])
        res_l = np.concatenate([res_l, ritz.res_a[:q]])
        timings["restarts"] += time.perf_counter() - t0
        V[keep:keep + b] = V[m:m + b]
        H[:] = 0.0
        H[np.arange(keep), np.arange(keep)] = np.concatenate([theta_l, ritz.theta_a[q:ka]])
        H[keep:keep + b, nl + q:keep] = ritz.coupling_a[:, q:ka]
        nl += q
        p = keep
    raise ConvergenceError(
        f"the block Krylov-Schur solver did not converge {k} eigenpairs in {max_restarts} restarts "
        f"({n_conv} converged); use solver='lanczos'"
    )
