"""Weighted-graph domains: stiffness ``L = D - W``, unit mass."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import DomainError
from .base import Domain, readonly

__all__ = ["GraphDomain"]


class GraphDomain(Domain):
    """A weighted graph: ``C = L = D - W``, mass the identity (each node weighs 1).

    Build it with :meth:`Domain.from_graph`.  A graph has no boundary
    (Dirichlet falls back to Neumann with a warning) and no dimension.
    """

    provides = ("from_graph",)
    description = "graph"
    default_lumped = True

    def __init__(self, laplacian, points):
        n = laplacian.shape[0]
        super().__init__(boundary=np.zeros(n, dtype=bool), point_masses=np.ones(n), dim=None)
        self._stiffness = laplacian
        self._points = readonly(points)

    @classmethod
    def from_graph(cls, adjacency, *, points=None) -> "GraphDomain":
        """Weighted-graph domain: stiffness ``L = D - W``, unit mass.

        Parameters
        ----------
        adjacency : array_like or sparse, shape (n, n)
            Symmetric, non-negative edge weights ``W`` (the diagonal is ignored).
        points : array_like, shape (n, d), optional
            Coordinates of the nodes, if any.
        """
        W = sp.csr_matrix(adjacency, dtype=float)
        n = W.shape[0]
        if W.shape[0] != W.shape[1] or n == 0:
            raise DomainError(f"adjacency must be a non-empty square matrix, got {W.shape}")
        if W.nnz and not np.all(np.isfinite(W.data)):
            raise DomainError("adjacency contains NaN or Inf")
        if W.nnz and W.data.min() < 0:
            raise DomainError("adjacency weights must be non-negative")
        if abs(W - W.T).max() > 1e-12 * max(abs(W).max(), 1e-300):
            raise DomainError("adjacency must be symmetric")
        W = W - sp.diags(W.diagonal())
        W.eliminate_zeros()
        L = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
        if points is None:
            pts = np.zeros((n, 0))
        else:
            pts = np.asarray(points, dtype=float)
            if pts.ndim != 2 or pts.shape[0] != n:
                raise DomainError(f"points must have shape ({n}, d), got {pts.shape}")
        return cls(L, pts)

    @property
    def points(self) -> np.ndarray:
        return self._points

    def stiffness(self) -> sp.csr_matrix:
        return self._stiffness

    @property
    def stiffness_scale(self) -> float:
        d = self._stiffness.diagonal()
        return float(d.mean()) if d.size and d.mean() > 0 else 1.0
