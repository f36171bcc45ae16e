"""Sparse factorisations of symmetric matrices, and inertia counts.

Backends:

* ``'pardiso'``: Intel MKL PARDISO through the ``pypardiso`` package (optional:
  ``pip install hksmooth[pardiso]``), with a nested-dissection (METIS)
  ordering and a supernodal factorisation.  Measured on the 2 mm MNI152 brain
  mask (235,375 voxels, one thread): 8.5 s against 151 s for cholespy, whose
  minimum-degree ordering fills in badly on 3D grids; on a 163,842-vertex
  surface 1.4 s against 3.2 s (``benchmarks/bench_issue15.py``).  Its
  symmetric-indefinite mode also gives the inertia of ``C - mu A`` at the cost
  of one factorisation.
* ``'cholespy'``: a wheel-installable sparse Cholesky (fast on surfaces).
* ``'superlu'``: SciPy's SuperLU (always available).

``'auto'`` takes the first installed backend in the order of :func:`auto_backends`:
PARDISO first for 3D volumes, cholespy first for surfaces and 2D masks.
"""

from __future__ import annotations

import ctypes
import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import InputDataError

__all__ = ["factorize", "auto_backends", "inertia_count", "FACTORIZATIONS", "PardisoFactor", "pardiso_available",
           "pardiso_installed", "mkl_local_threads", "mkl_max_threads"]

logger = logging.getLogger(__name__)

FACTORIZATIONS = ("auto", "pardiso", "cholespy", "superlu")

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
    import importlib.util

    return bool(_PARDISO_LIB) or importlib.util.find_spec("pypardiso") is not None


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

    3D (a voxel or tetrahedral volume, or ``None``: unknown): PARDISO first,
    whose nested dissection fills in far less than cholespy's minimum degree
    (2 mm MNI152 mask: 8.5 s against 151 s).  1D and 2D (a surface, a 2D
    mask): cholespy first, whose supernodal solves are the cheaper part of
    an eigen-solve there.  Measured on a 163,842-vertex surface, one
    thread: an 8-column solve takes 66 ms against PARDISO's 118-138 ms,
    which outweighs the factorisation (2.6 s against 1.0 s) within 20
    block solves; on fsaverage5 (10,242 vertices) 1.8 ms against 6.6 ms,
    and cholespy does not load MKL (0.8 s on its first call in a process).
    """
    if dim is not None and dim < 3:
        return ("cholespy", "pardiso", "superlu")
    return ("pardiso", "cholespy", "superlu")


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
    "cholespy": "factorization='cholespy' needs the cholespy package: pip install cholespy",
}


def factorize(M: sp.csr_matrix, backend: str, *, dim=None):
    """Return ``solve(b)`` for the SPD matrix ``M`` and the backend used.

    ``solve`` takes ``b`` of shape ``(n,)`` or ``(n, m)`` (several right-hand
    sides at once are cheaper per column).  ``backend='auto'`` tries the
    installed backends in the order of :func:`auto_backends` for the
    problem's intrinsic dimension ``dim``.
    """
    if backend not in FACTORIZATIONS:
        raise InputDataError(f"factorization must be one of {', '.join(map(repr, FACTORIZATIONS))}, got {backend!r}")
    for name in (auto_backends(dim) if backend == "auto" else (backend,)):
        try:
            if name == "pardiso":
                return PardisoFactor(M, definite=True).solve, "pardiso"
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


def inertia_count(C, A, mu: float, *, backend: str = "auto", threads=None) -> int:
    """The number of eigenvalues of the pencil ``(C, A)`` below ``mu`` (Sylvester's law of inertia).

    ``C - mu A = L D L^T`` by PARDISO's symmetric-indefinite factorisation
    (``backend='pardiso'``, the default when installed, except for problems of at
    most ``_SUPERLU_INERTIA_MAX`` unknowns before MKL is loaded: nested-dissection
    ordering, Bunch-Kaufman pivots; refused if it perturbed a pivot), or by
    SuperLU in symmetric mode with diagonal pivots only (``'superlu'``), so
    that ``U = D L^T`` and the count is the number of negative entries of
    ``diag(U)``.  An independent check that an iterative eigen-solver missed
    no eigenvalue below ``mu``.  ``threads``: at most this many MKL threads for
    PARDISO's factorisation (default: MKL's setting), for a count that runs
    beside other work.

    Raises
    ------
    RuntimeError
        ``mu`` is (numerically) an eigenvalue, so ``C - mu A`` is singular.
    """
    n = C.shape[0]

    def full():
        return sp.csr_matrix(C) - float(mu) * sp.csr_matrix(A)

    if backend == "auto" and n <= _SUPERLU_INERTIA_MAX and not _PARDISO_LIB:
        try:  # a small problem: SuperLU's count costs less than loading MKL
            return _superlu_inertia(full())
        except RuntimeError:  # an off-diagonal pivot: PARDISO's count, where installed
            pass
    if backend in ("auto", "pardiso"):
        # 1x1 diagonal pivots first (2 mm MNI152 mask, one thread: 8.4 s against 19.7 s with
        # Bunch-Kaufman 2x2 pivots, the same count); a perturbed pivot voids the count, then
        # the 2x2 pivots, then SuperLU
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
            for two_by_two in (False, True):
                try:
                    _pardiso_function()
                    if threads is not None and previous is None:
                        ceiling = mkl_max_threads()
                        previous = mkl_local_threads(max(1, min(int(threads), ceiling or int(threads))))
                    f = PardisoFactor(U, definite=False, two_by_two=two_by_two, upper=True)
                except (ImportError, OSError, AttributeError):
                    if backend == "pardiso":
                        raise ImportError("backend='pardiso' needs MKL PARDISO: pip install pypardiso") from None
                    break
                try:
                    if f.n_perturbed == 0 and f.n_positive + f.n_negative == n:
                        return f.n_negative
                finally:
                    del f
                logger.info("PARDISO (%s pivots) perturbed pivots of C - %.6g A", "2x2" if two_by_two else "1x1",
                            mu)
            else:
                logger.info("counting the inertia of C - %.6g A with SuperLU", mu)
        finally:
            if previous is not None:
                mkl_local_threads(previous)
        del U
    return _superlu_inertia(full())


def _superlu_inertia(M) -> int:
    """Negative pivots of SuperLU's symmetric-mode ``L U`` with diagonal pivots (``U = D L^T``)."""
    lu = spla.splu(M.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    if not np.array_equal(lu.perm_r, lu.perm_c):  # pragma: no cover - an off-diagonal pivot was taken
        raise RuntimeError("the factorisation pivoted off the diagonal; the inertia is unknown")
    return int(np.count_nonzero(lu.U.diagonal() < 0))
