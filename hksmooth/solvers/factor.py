"""Sparse factorisations of symmetric matrices, and inertia counts.

Backends:

* ``'rslab'``: a supernodal Bunch-Kaufman ``L D L^T`` in Rust (the ``rslab``
  package, a dependency: wheels for every platform, 3.4 MB) with its own
  nested-dissection ordering; it releases the GIL, so an inertia count can
  run beside an eigen-solve.  The 3D default of a plain install.  Measured on
  the 2 mm MNI152 brain mask (235,375 voxels, one thread, the same process):
  the ordering and factorisation of ``C + s A`` take about the CPU time of
  PARDISO's (12.6 s against 12.4 s; 11 s with the ordering ``'metis'``
  alone), with less fill (62.5 M entries in ``L`` against 86 M), where
  cholespy's minimum degree takes 151 s; its inertia of ``C - mu A`` is
  PARDISO's count (100 below the cut, no perturbed pivot).
* ``'pardiso'``: Intel MKL PARDISO through the ``pypardiso`` package (optional:
  ``pip install hksmooth[pardiso]``), with a nested-dissection (METIS)
  ordering and a supernodal factorisation.  Measured on the 2 mm MNI152 brain
  mask (one thread): 8.5 s against 151 s for cholespy; on a 163,842-vertex
  surface 1.4 s against 3.2 s (``benchmarks/bench_issue15.py``).  Its
  symmetric-indefinite mode also gives the inertia of ``C - mu A`` at the cost
  of one factorisation.
* ``'cholespy'``: a wheel-installable sparse Cholesky (fast on surfaces; its
  minimum-degree ordering fills in on 3D grids, and a matrix handed to it in
  a nested-dissection order is ordered again: 270 s on the MNI152 mask).
* ``'superlu'``: SciPy's SuperLU (always available).

``'auto'`` takes the first installed backend in the order of :func:`auto_backends`:
PARDISO, then rslab, for 3D volumes; cholespy first for surfaces and 2D masks.
"""

from __future__ import annotations

import ctypes
import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import InputDataError

__all__ = ["factorize", "auto_backends", "resolve_backend", "backend_installed", "inertia_count", "FACTORIZATIONS",
           "PardisoFactor", "pardiso_available", "pardiso_installed", "mkl_local_threads", "mkl_max_threads"]

logger = logging.getLogger(__name__)

FACTORIZATIONS = ("auto", "pardiso", "rslab", "cholespy", "superlu")

_PARDISO_LIB = []  # the loaded mkl_rt pardiso function, once
_MKL_LIB = []  # the loaded mkl_rt library, once


def _pardiso_function():
    """MKL's ``pardiso`` entry point (located by pypardiso), or raise ImportError."""
    if _PARDISO_LIB:
        return _PARDISO_LIB[0]
    import pypardiso  # optional dependency: ImportError propagates with the hint below

    lib = pypardiso.PyPardisoSolver().libmkl
    fn = lib.pardiso
    i32p = ctypes.POINTER(ctypes.c_int32)
    fn.argtypes = [ctypes.POINTER(ctypes.c_int64), i32p, i32p, i32p, i32p, i32p, ctypes.c_void_p, i32p, i32p, i32p,
                   i32p, i32p, i32p, ctypes.c_void_p, ctypes.c_void_p, i32p]
    fn.restype = None
    _MKL_LIB.append(lib)
    _PARDISO_LIB.append(fn)
    return fn


def mkl_local_threads(n: int):
    """Set the MKL threads of the calling thread (``0``: back to MKL's global setting); the previous value.

    ``None`` (and nothing set) where MKL has not been loaded by the PARDISO
    backend.  MKL takes ``n`` as it is, above ``MKL_NUM_THREADS`` too: callers
    that raise a count cap it by :func:`mkl_max_threads` (as
    :func:`inertia_count` does); hksmooth's eigen-solver only lowers its own
    thread to one and restores it.
    """
    if not _PARDISO_LIB:
        return None
    try:
        fn = _MKL_LIB[0].MKL_Set_Num_Threads_Local
    except (IndexError, AttributeError):  # pragma: no cover - an MKL without the service function
        return None
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.c_int]
    return int(fn(int(n)))


def mkl_max_threads():
    """The threads MKL would use in the calling thread (``MKL_NUM_THREADS`` or one per core), ``None`` if not loaded."""
    if not _MKL_LIB:
        return None
    try:
        fn = _MKL_LIB[0].MKL_Get_Max_Threads
    except AttributeError:  # pragma: no cover
        return None
    fn.restype = ctypes.c_int
    return int(fn())


def pardiso_installed() -> bool:
    """Whether ``pypardiso`` is installed, without importing it (loading MKL takes about 0.8 s)."""
    return backend_installed("pardiso")


def pardiso_available() -> bool:
    """Whether the PARDISO backend can be used (``pypardiso`` and MKL installed)."""
    try:
        _pardiso_function()
    except (ImportError, OSError, AttributeError):
        return False
    return True


class PardisoFactor:
    """A PARDISO factorisation of a real symmetric matrix (upper triangle, one-based CSR).

    Parameters
    ----------
    M : scipy.sparse matrix, shape (n, n)
        Symmetric (only the upper triangle is read).
    definite : bool
        True: positive definite (Cholesky, ``mtype=2``); False: symmetric
        indefinite (Bunch-Kaufman ``L D L^T``, ``mtype=-2``), which also
        gives the inertia.
    two_by_two : bool
        Indefinite mode: Bunch-Kaufman 1x1 and 2x2 pivots (True) or 1x1
        diagonal pivots only (False: about twice as fast on a 3D mask, and
        the inertia is still exact when no pivot was perturbed).
    upper : bool
        ``M`` is already its upper triangle in CSR (used as it is, without
        a copy; its indices may be sorted in place).

    Attributes
    ----------
    n_positive, n_negative : int
        Inertia of ``M`` (indefinite mode).
    n_perturbed : int
        Pivots PARDISO perturbed (then the inertia is not reliable).
    """

    def __init__(self, M, *, definite: bool = True, two_by_two: bool = True, upper: bool = False):
        self._fn = _pardiso_function()
        U = M if upper else sp.triu(sp.csr_matrix(M), format="csr")
        U.sum_duplicates()
        U.sort_indices()
        self.n = int(U.shape[0])
        self.mtype = 2 if definite else -2
        self._data = np.ascontiguousarray(U.data, dtype=np.float64)
        self._ia = (U.indptr + 1).astype(np.int32)
        self._ja = (U.indices + 1).astype(np.int32)
        self._perm = np.zeros(self.n, dtype=np.int32)
        self._pt = np.zeros(64, dtype=np.int64)
        iparm = np.zeros(64, dtype=np.int32)
        iparm[0] = 1  # user-set parameters
        iparm[1] = 2  # nested dissection (METIS)
        iparm[7] = 0  # no iterative refinement unless needed
        iparm[9] = 8 if definite else 13  # pivot perturbation 1e-8 / 1e-13
        iparm[10] = 0 if definite else 1  # symmetric scaling (indefinite)
        iparm[12] = 0 if definite else 1  # weighted matching (indefinite)
        iparm[20] = 1 if two_by_two else 0  # Bunch-Kaufman 1x1 and 2x2 pivots, or 1x1 diagonal pivots only
        # two-level factorisation for the Cholesky factor: 2 mm MNI152 mask, one thread, 10.6-10.8 s
        # against 11.7-12.5 s, and an 8-column solve 334-338 ms against 394-402 ms (the same fill,
        # residuals 4e-14); no faster for the indefinite L D L^T of the inertia count (11.6 s either way)
        iparm[23] = 1 if definite else 0
        iparm[26] = 0
        iparm[34] = 0  # one-based indices
        self._iparm = iparm
        self._alive = False
        self._call(12, np.zeros(1), 1)
        self._alive = True

    def _call(self, phase, b, nrhs):
        x = np.zeros_like(b)
        err = ctypes.c_int32(0)
        i32 = ctypes.c_int32
        i32p = ctypes.POINTER(ctypes.c_int32)
        self._fn(self._pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)), ctypes.byref(i32(1)), ctypes.byref(i32(1)),
                 ctypes.byref(i32(self.mtype)), ctypes.byref(i32(phase)), ctypes.byref(i32(self.n)),
                 self._data.ctypes.data, self._ia.ctypes.data_as(i32p), self._ja.ctypes.data_as(i32p),
                 self._perm.ctypes.data_as(i32p), ctypes.byref(i32(nrhs)), self._iparm.ctypes.data_as(i32p),
                 ctypes.byref(i32(0)), b.ctypes.data, x.ctypes.data, ctypes.byref(err))
        if err.value != 0:
            what = {-2: "not enough memory", -4: "zero pivot (singular matrix)", -3: "reordering failed"}.get(
                err.value, "error")
            if err.value == -2:
                raise MemoryError(f"PARDISO: {what}")
            raise RuntimeError(f"PARDISO phase {phase}: {what} (code {err.value})")
        return x

    @property
    def n_positive(self) -> int:
        return int(self._iparm[21])

    @property
    def n_negative(self) -> int:
        return int(self._iparm[22])

    @property
    def n_perturbed(self) -> int:
        return int(self._iparm[13])

    def solve(self, b):
        """``M^-1 b`` for ``b`` of shape (n,) or (n, m)."""
        b = np.asarray(b, dtype=np.float64)
        if b.ndim == 1:
            return self._call(33, np.ascontiguousarray(b), 1)
        return self._call(33, np.asfortranarray(b), b.shape[1])

    def __call__(self, b):
        return self.solve(b)

    def __del__(self):
        if getattr(self, "_alive", False):
            self._alive = False
            try:
                self._call(-1, np.zeros(1), 1)
            except Exception:  # pragma: no cover - best effort at interpreter exit
                pass


def auto_backends(dim=None) -> tuple:
    """The backends ``'auto'`` tries, in order, for a problem of intrinsic dimension ``dim``.

    3D (a voxel or tetrahedral volume, or ``None``: unknown): PARDISO where
    installed, then rslab, whose nested dissections fill in far less than
    cholespy's minimum degree (2 mm MNI152 mask: 8.5 s and 11-12.6 s of CPU
    against 151 s).  1D and 2D (a surface, a 2D mask): cholespy first, whose
    supernodal solves are the cheaper part of an eigen-solve there.
    Measured on a 163,842-vertex surface, one thread: an 8-column solve
    takes 66 ms against PARDISO's 118-138 ms, which outweighs the
    factorisation (2.6 s against 1.0 s) within 20 block solves; on
    fsaverage5 (10,242 vertices) 1.8 ms against 6.6 ms, and cholespy does
    not load MKL (0.8 s on its first call in a process).
    """
    if dim is not None and dim < 3:
        return ("cholespy", "rslab", "pardiso", "superlu")
    return ("pardiso", "rslab", "cholespy", "superlu")


#: the module each optional or compiled backend imports (SuperLU is SciPy's, always there)
_BACKEND_MODULES = {"pardiso": "pypardiso", "rslab": "rslab", "cholespy": "cholespy"}


def backend_installed(name: str) -> bool:
    """Whether the backend ``name`` can be imported, without importing it (MKL's load alone takes 0.8 s)."""
    import importlib.util

    if name == "pardiso" and _PARDISO_LIB:
        return True
    module = _BACKEND_MODULES.get(name)
    return module is None or importlib.util.find_spec(module) is not None


def resolve_backend(backend: str, dim=None) -> str:
    """The backend :func:`factorize` would use for ``backend`` (``'auto'``: the first installed one)."""
    if backend != "auto":
        return backend
    return next(name for name in auto_backends(dim) if backend_installed(name))


def rslab_threads(threads=None) -> int:
    """Threads of an rslab factorisation (and of its solves): ``threads``, else every usable CPU."""
    from .._cpu import usable_cpus

    return max(1, int(threads)) if threads is not None else usable_cpus()


def _rslab_ordering(dim) -> str:
    """rslab's fill-reducing ordering: one nested dissection for a 3D problem (its ``'auto'`` races minimum
    degree, minimum fill and a band reducer against it first: 2 mm MNI152 mask, 5.5 s of CPU for the
    analysis against 3.9 s, the same fill), its race otherwise (surfaces, graphs, small problems)."""
    return "metis" if dim == 3 else "auto"


def _rslab_factor(M, *, dim=None, threads=None, analysis=None):
    """rslab's ``L D L^T`` of the symmetric matrix ``M`` and its analysis (ordering, elimination tree, supernodes).

    Exact mode: a numerically zero pivot raises RuntimeError.  ``analysis``: an
    analysis of ``M``'s pattern to reuse (the shift-invert factor's for the
    inertia count: ``C + s A`` and ``C - mu A`` share the pattern of ``C``
    and ``A``; 2 mm MNI152 mask: 3.9 s of the count's 11 s of CPU); rslab
    checks the pattern entry by entry, and another one is analysed afresh.
    """
    import rslab  # a dependency, but imported here: ImportError handled by the callers

    threads = rslab_threads(threads)
    if analysis is not None:
        try:
            return analysis.factor(M, threads=threads), analysis
        except ValueError:  # another pattern
            logger.debug("rslab: the pattern differs from the analysis handed in; analysing it")
    analysis = rslab.analyze(M, path="ldlt", ordering=_rslab_ordering(dim), threads=threads)
    return analysis.factor(M, threads=threads), analysis


def _rslab_solver(M, *, dim=None, threads=None):
    """``solve(b)`` by rslab's factor of the SPD matrix ``M``; ``solve.analysis`` is the analysis, to reuse."""
    factor, analysis = _rslab_factor(M, dim=dim, threads=threads)
    if factor.n_perturbed or factor.inertia[0] != M.shape[0]:  # pragma: no cover - C + s A is positive definite
        raise RuntimeError(f"rslab: the matrix is not positive definite (inertia {factor.inertia})")

    def solve(b):
        b = np.asarray(b, dtype=np.float64)
        return factor.solve(np.ascontiguousarray(b)) if b.ndim == 1 else factor.solve_many(b)

    solve.analysis = analysis
    return solve


def _cholespy_solver(M):
    import cholespy  # optional dependency: ImportError handled by factorize

    L = sp.tril(M, format="csr")
    n = M.shape[0]
    solver = cholespy.CholeskySolverD(
        n,
        L.indptr.astype(np.int32),
        L.indices.astype(np.int32),
        np.ascontiguousarray(L.data, dtype=np.float64),
        cholespy.MatrixType.CSR,
    )

    def solve(b):
        b = np.ascontiguousarray(b, dtype=np.float64)
        x = np.empty_like(b)
        solver.solve(b, x)
        return x

    return solve


_INSTALL_HINTS = {
    "pardiso": "factorization='pardiso' needs MKL PARDISO: pip install pypardiso (or pip install hksmooth[pardiso])",
    "rslab": "factorization='rslab' needs the rslab package: pip install rslab",
    "cholespy": "factorization='cholespy' needs the cholespy package: pip install cholespy",
}


def factorize(M: sp.csr_matrix, backend: str, *, dim=None, threads=None):
    """Return ``solve(b)`` for the SPD matrix ``M`` and the backend used.

    ``solve`` takes ``b`` of shape ``(n,)`` or ``(n, m)`` (several right-hand
    sides at once are cheaper per column).  ``backend='auto'`` tries the
    installed backends in the order of :func:`auto_backends` for the
    problem's intrinsic dimension ``dim``.  ``threads``: rslab's threads
    (default :func:`rslab_threads`: every usable CPU); PARDISO takes MKL's
    setting.
    """
    if backend not in FACTORIZATIONS:
        raise InputDataError(f"factorization must be one of {', '.join(map(repr, FACTORIZATIONS))}, got {backend!r}")
    for name in (auto_backends(dim) if backend == "auto" else (backend,)):
        try:
            if name == "pardiso":
                return PardisoFactor(M, definite=True).solve, "pardiso"
            if name == "rslab":
                return _rslab_solver(M, dim=dim, threads=threads), "rslab"
            if name == "cholespy":
                return _cholespy_solver(M), "cholespy"
        except (ImportError, OSError, AttributeError):
            if backend != "auto":
                raise ImportError(_INSTALL_HINTS[name]) from None
            continue
        lu = spla.splu(M.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        return lu.solve, "superlu"
    raise AssertionError("unreachable: superlu is always available")  # pragma: no cover


#: ``inertia_count(backend='auto')`` uses SuperLU up to this many unknowns unless MKL is already loaded:
#: fsaverage5 (10,242 vertices) 0.09 s, where PARDISO's first call in a process takes 0.8 s
_SUPERLU_INERTIA_MAX = 20_000


#: the backends ``inertia_count(backend='auto')`` tries, in order (past the small-problem SuperLU shortcut)
INERTIA_BACKENDS = ("pardiso", "rslab", "superlu")


def inertia_count(C, A, mu: float, *, backend: str = "auto", threads=None, dim=None, analysis=None) -> int:
    """The number of eigenvalues of the pencil ``(C, A)`` below ``mu`` (Sylvester's law of inertia).

    ``C - mu A = L D L^T`` by a symmetric-indefinite factorisation, the first
    that succeeds of :data:`INERTIA_BACKENDS` (``backend='auto'``), except for
    problems of at most ``_SUPERLU_INERTIA_MAX`` unknowns before MKL is
    loaded, which SuperLU counts first:

    * ``'pardiso'`` (where installed): nested-dissection ordering, 1x1 then
      Bunch-Kaufman pivots; refused if it perturbed a pivot.
    * ``'rslab'``: nested dissection (``dim == 3``) or its ordering race,
      Bunch-Kaufman pivots, exact mode (a numerically zero pivot raises);
      refused if it perturbed a pivot.  It releases the GIL: the count may
      run in a thread beside an eigen-solve.
    * ``'superlu'``: SuperLU in symmetric mode with diagonal pivots only, so
      that ``U = D L^T`` and the count is the number of negative entries of
      ``diag(U)``.

    An independent check that an iterative eigen-solver missed no eigenvalue
    below ``mu``.  ``threads``: at most this many threads for the
    factorisation (PARDISO: MKL's threads, default MKL's setting; rslab:
    default every usable CPU), for a count that runs beside other work.
    ``dim``: the problem's intrinsic dimension (rslab's ordering).
    ``analysis``: rslab's analysis of the pattern of ``C`` and ``A`` (a
    factor's ``solve.analysis`` from :func:`factorize`), reused by its count.

    Raises
    ------
    RuntimeError
        ``mu`` is (numerically) an eigenvalue, so ``C - mu A`` is singular.
    """
    if backend not in ("auto",) + INERTIA_BACKENDS:
        raise InputDataError(f"backend must be 'auto' or one of {', '.join(map(repr, INERTIA_BACKENDS))}, "
                             f"got {backend!r}")
    n = C.shape[0]

    def full():
        return sp.csr_matrix(C) - float(mu) * sp.csr_matrix(A)

    if backend == "auto" and n <= _SUPERLU_INERTIA_MAX and not _PARDISO_LIB:
        try:  # a small problem: SuperLU's count costs less than loading MKL
            return _superlu_inertia(full())
        except RuntimeError:  # an off-diagonal pivot: a Bunch-Kaufman count
            pass
    for name in (INERTIA_BACKENDS if backend == "auto" else (backend,)):
        if name == "superlu":
            break
        try:
            if name == "pardiso":
                count = _pardiso_inertia(C, A, mu, threads=threads)
            else:
                count = _rslab_inertia(C, A, mu, threads=threads, dim=dim, analysis=analysis)
        except (ImportError, OSError, AttributeError):
            if backend != "auto":
                raise ImportError(_INSTALL_HINTS[name].replace("factorization=", "backend=")) from None
            continue
        if count is not None:
            return count
    logger.info("counting the inertia of C - %.6g A with SuperLU", mu)
    return _superlu_inertia(full())


def _pardiso_inertia(C, A, mu, *, threads=None):
    """PARDISO's count (1x1 pivots, then Bunch-Kaufman), ``None`` where both perturbed a pivot."""
    # 1x1 diagonal pivots first (2 mm MNI152 mask, one thread: 8.4 s against 19.7 s with
    # Bunch-Kaufman 2x2 pivots, the same count); a perturbed pivot voids the count
    _pardiso_function()  # ImportError / OSError where MKL PARDISO is missing
    n = C.shape[0]
    # the upper triangle only (C and A are symmetric): the count may run beside an eigen-solve
    # at its memory peak, and PARDISO reads no more
    U = sp.triu(C, format="csr")
    Au = sp.triu(A, format="csr")
    if np.array_equal(U.indptr, Au.indptr) and np.array_equal(U.indices, Au.indices):
        U.data -= float(mu) * Au.data  # one pattern (a mesh's stiffness and consistent mass): in place
    else:
        U = U - float(mu) * Au
    del Au
    previous = None
    try:
        if threads is not None:
            ceiling = mkl_max_threads()
            previous = mkl_local_threads(max(1, min(int(threads), ceiling or int(threads))))
        for two_by_two in (False, True):
            f = PardisoFactor(U, definite=False, two_by_two=two_by_two, upper=True)
            try:
                if f.n_perturbed == 0 and f.n_positive + f.n_negative == n:
                    return f.n_negative
            finally:
                del f
            logger.info("PARDISO (%s pivots) perturbed pivots of C - %.6g A", "2x2" if two_by_two else "1x1", mu)
    finally:
        if previous is not None:
            mkl_local_threads(previous)
    return None


def _rslab_inertia(C, A, mu, *, threads=None, dim=None, analysis=None):
    """rslab's Bunch-Kaufman count, ``None`` where it perturbed a pivot (RuntimeError: a zero pivot)."""
    M = (sp.csr_matrix(C) - float(mu) * sp.csr_matrix(A)).tocsr()
    factor, _ = _rslab_factor(M, dim=dim, threads=threads, analysis=analysis)
    del M
    positive, negative, zero = factor.inertia
    if factor.n_perturbed == 0 and zero == 0 and positive + negative == C.shape[0]:
        return int(negative)
    logger.info("rslab perturbed %d pivots of C - %.6g A (inertia %s)", factor.n_perturbed, mu, factor.inertia)
    return None


def _superlu_inertia(M) -> int:
    """Negative pivots of SuperLU's symmetric-mode ``L U`` with diagonal pivots (``U = D L^T``)."""
    lu = spla.splu(M.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    if not np.array_equal(lu.perm_r, lu.perm_c):  # pragma: no cover - an off-diagonal pivot was taken
        raise RuntimeError("the factorisation pivoted off the diagonal; the inertia is unknown")
    return int(np.count_nonzero(lu.U.diagonal() < 0))
