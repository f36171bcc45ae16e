"""Sparse factorisations of symmetric positive definite matrices.

``cholespy`` (a wheel-installable sparse Cholesky; measured faster than
SuperLU on our masks, see ``benchmarks/bench_eigensolver.py``) or SuperLU.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import InputDataError

__all__ = ["factorize", "inertia_count", "FACTORIZATIONS"]

FACTORIZATIONS = ("auto", "cholespy", "superlu")


def factorize(M: sp.csr_matrix, backend: str):
    """Return ``solve(b)`` for the SPD matrix ``M`` and the backend used."""
    if backend in ("auto", "cholespy"):
        try:
            import cholespy
        except ImportError:
            if backend == "cholespy":
                raise ImportError("factorization='cholespy' needs the cholespy package: pip install cholespy") from None
        else:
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

            return solve, "cholespy"
    if backend not in ("auto", "superlu"):
        raise InputDataError(f"factorization must be 'auto', 'cholespy' or 'superlu', got {backend!r}")
    lu = spla.splu(M.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    return lu.solve, "superlu"


def inertia_count(C, A, mu: float) -> int:
    """The number of eigenvalues of the pencil ``(C, A)`` below ``mu`` (Sylvester's law of inertia).

    ``C - mu A = L D L^T`` by SuperLU in symmetric mode with diagonal pivots
    only, so ``U = D L^T`` and the count is the number of negative entries of
    ``diag(U)``.  An independent check that an iterative eigen-solver missed
    no eigenvalue below ``mu``.

    Raises
    ------
    RuntimeError
        ``mu`` is (numerically) an eigenvalue, so ``C - mu A`` is singular.
    """
    M = (sp.csr_matrix(C) - float(mu) * sp.csr_matrix(A)).tocsc()
    lu = spla.splu(M, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    if not np.array_equal(lu.perm_r, lu.perm_c):  # pragma: no cover - an off-diagonal pivot was taken
        raise RuntimeError("the factorisation pivoted off the diagonal; the inertia is unknown")
    return int(np.count_nonzero(lu.U.diagonal() < 0))
