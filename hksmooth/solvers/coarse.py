"""The kernel of a stiffness matrix from a coarse Galerkin operator (scales to millions of points).

Aggregate the points into connected pieces of the cells of a coarse grid: an
aggregate is a connected part (in the graph of ``C``) of the points in one
cell.  With ``P`` the aggregates' indicator matrix, ``P^T C P`` is the
Laplacian of the quotient graph and

    ``dim ker C = dim ker P^T C P``, and ``ker C = P ker P^T C P``:

every vector of ``ker C`` is constant on each connected piece of the graph
(``C`` is a sum of ``w_ij (e_i - e_j)(e_i - e_j)^T`` with ``w_ij > 0``), so on
each aggregate, hence of the form ``P y`` with ``y^T P^T C P y = 0``; and
``P^T C P y = 0`` gives ``(P y)^T C (P y) = 0``, so ``C P y = 0`` (``C`` is
positive semi-definite).  The coarse pencil ``(P^T C P, P^T A P)`` has a few
thousand unknowns, so its zero eigenvalues are counted by a dense ``eigh``;
its first non-zero eigenvalue is an upper bound of the fine one (Courant-Fischer
on the subspace ``range P``).  Used by :func:`hksmooth.find_components` on
domains too large for a shift-invert eigen-solve (a 3D Cholesky fills in).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = ["CoarseKernel", "coarse_kernel", "COARSE_TARGET"]

logger = logging.getLogger(__name__)

#: aggregates aimed at (the dense coarse eigen-solve costs about ``(2 COARSE_TARGET)^3`` flops)
COARSE_TARGET = 1000


@dataclass(frozen=True, eq=False)
class CoarseKernel:
    """The kernel of ``C`` found on a coarse Galerkin operator.

    Attributes
    ----------
    basis : ndarray, shape (n, K)
        A-orthonormal basis of ``ker C`` (``P Z``; piecewise constant).
    eigenvalues : ndarray, shape (k,)
        The lowest eigenvalues of the coarse pencil (the first ``K`` zero).
    n_zero : int
        ``K``, the number of zero eigenvalues of the coarse pencil.
    n_aggregates : int
    kernel_residual : float
        ``max |C basis| / (||C||_1 max |basis|)``: how exactly the fine
        stiffness annihilates the basis (rounding only).
    seconds : float
    """

    basis: np.ndarray
    eigenvalues: np.ndarray
    n_zero: int
    n_aggregates: int
    kernel_residual: float
    seconds: float


def _aggregates(C, points, target):
    """Aggregate labels: connected parts (in the graph of ``C``) of the cells of a grid of about ``target`` cells."""
    n = C.shape[0]
    pts = np.asarray(points, dtype=float)
    lo = pts.min(axis=0)
    span = np.maximum(pts.max(axis=0) - lo, 1e-300)
    dim = pts.shape[1]
    # cell width so that the bounding box holds about `target` cells
    width = (float(np.prod(span)) / target) ** (1.0 / dim) if np.all(span > 1e-300) else float(span.max()) / target
    cells = np.floor((pts - lo) / width).astype(np.int64)
    dims = cells.max(axis=0) + 1
    cell = np.ravel_multi_index(tuple(cells.T), tuple(int(d) for d in dims))
    Ct = sp.coo_matrix(C)
    keep = (Ct.row != Ct.col) & (Ct.data != 0) & (cell[Ct.row] == cell[Ct.col])
    graph = sp.csr_matrix((np.ones(int(keep.sum())), (Ct.row[keep], Ct.col[keep])), shape=(n, n))
    n_agg, labels = connected_components(graph, directed=False)
    return n_agg, labels


def coarse_kernel(C, A, points, *, target: int = COARSE_TARGET, zero_tol: float, n_low: int = 8) -> CoarseKernel:
    """``ker C`` of a large graph Laplacian or stiffness matrix from a coarse Galerkin operator.

    Parameters
    ----------
    C, A : scipy.sparse matrix, shape (n, n)
        Stiffness with non-positive off-diagonal entries and zero row sums
        (a graph Laplacian: voxel graphs, graphs; not a cotan stiffness with
        negative weights, for which the aggregation argument fails) and mass.
    points : ndarray, shape (n, d)
        Coordinates for the coarse grid.
    target : int
        Number of cells aimed at.
    zero_tol : float
        Coarse eigenvalues at most this are zero (1 / length^2).
    n_low : int
        Non-zero coarse eigenvalues to report besides the zeros.

    Returns
    -------
    CoarseKernel
    """
    t0 = time.perf_counter()
    n = C.shape[0]
    n_agg, labels = _aggregates(C, points, target)
    P = sp.csr_matrix((np.ones(n), (np.arange(n), labels)), shape=(n, n_agg))
    Cc = (P.T @ (C @ P)).toarray()
    Ac = (P.T @ (A @ P)).toarray()
    lam, Z = la.eigh(0.5 * (Cc + Cc.T), 0.5 * (Ac + Ac.T))
    lam = np.where(np.abs(lam) <= zero_tol, 0.0, lam)
    n_zero = int(np.sum(lam == 0.0))
    basis = np.asarray(P @ Z[:, :n_zero])
    normC = float(abs(C).sum(axis=0).max())
    scale = max(float(np.abs(basis).max()) if basis.size else 1.0, 1e-300)
    residual = float(np.abs(C @ basis).max() / (normC * scale)) if basis.size else 0.0
    seconds = time.perf_counter() - t0
    logger.info("coarse kernel: %d aggregates, %d zero eigenvalues, first non-zero %.4g (an upper bound), %.3f s",
                n_agg, n_zero, lam[n_zero] if n_zero < lam.size else math.inf, seconds)
    return CoarseKernel(basis=basis, eigenvalues=lam[:n_zero + n_low], n_zero=n_zero, n_aggregates=int(n_agg),
                        kernel_residual=residual, seconds=seconds)
