"""Threshold-free cluster enhancement (Smith and Nichols 2009) on a domain's own neighbour graph.

For a statistic map ``s`` the TFCE score of a point ``p`` is

    TFCE(p) = sum_{k >= 1, h_k <= s(p)} e(p, h_k)^E  h_k^H  dh,    h_k = k dh,

the right Riemann sum of ``int_0^{s(p)} e(p, h)^E h^H dh``, where
``e(p, h)`` is the extent of the connected piece of ``{s >= h}`` that holds
``p``.  The pieces are those of the domain's neighbour graph
(:meth:`hksmooth.Domain.adjacency`: the mask's voxel connectivity, the
mesh's edges, the graph's edges), found by
``scipy.sparse.csgraph.connected_components`` on the induced subgraph of
every threshold.  The extent is the piece's mass (``extent='mass'``, the
default: its volume in mm^3 for a voxel mask, its area in mm^2 for a surface
from the lumped vertex areas, as in Workbench) or its number of points
(``extent='count'``, FSL's voxel count).  On a voxel mask the two differ by
the constant factor ``voxel_volume^E``, which changes no permutation
p-value.

Defaults follow FSL for volumes (``E = 0.5, H = 2``) and Workbench for
surfaces (``E = 1, H = 2``): ``E`` is the domain's
:attr:`~hksmooth.Domain.tfce_extent_exponent`.  ``dh`` defaults to
``max(s) / 100`` for every map (each permutation's map too, as FSL's
randomise); the discretisation error of a point's score is at most about
``e^E s(p)^H dh``.  Only positive values are enhanced; a two-sided score is
``TFCE(s+) - TFCE(s-)`` with ``s- = max(-s, 0)`` (:meth:`TFCE.signed`).

Two implementations compute the same sums.  Where the C extension
:mod:`hksmooth_native.ctfce` is built (``setup.py``, optional), a map is
one exact incremental pass: the points enter a union-find over the graph's
edges level by level from the top, every root's cluster adds
``e^E h_k^H dh`` at each threshold, and the sums live on the nodes of the
component tree (so that a point's score is a sum of non-negative terms, no
differences of running sums); cost ``O(n + m + K * #clusters)`` for ``m``
edges and ``K`` thresholds (the levels are integers: a counting sort).
Measured on the 2 mm MNI152 brain mask (235k voxels, two-sided, CPU time on
a shared 2-core machine): a smooth random field (FWHM 6 mm) 27 ms a map
against 1.1 s with scipy (40x) 6-connected, 70 ms against 3.5 s
26-connected (``benchmarks/bench_tfce_speed.py``); unsmoothed white noise
(many small clusters, the slow case) 40 ms against 0.55 s.  The scipy
implementation (one ``connected_components`` call on the stacked graph of
all thresholds) is the fallback and the reference (``tests/test_ctfce.py``);
:attr:`TFCE.implementation` says which one runs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..errors import InputDataError

try:  # the exact incremental TFCE in C (setup.py builds it when a compiler is there); scipy otherwise
    from hksmooth_native import ctfce
except ImportError:  # pragma: no cover - depends on the build
    ctfce = None

__all__ = ["TFCE", "tfce", "EXTENTS"]

logger = logging.getLogger(__name__)

#: how the extent of a cluster is measured
EXTENTS = ("mass", "count")
#: nodes (point x threshold pairs) of one graph search; maps are processed in chunks under it
_MAX_NODES = 4_000_000
#: a point is above a threshold ``h`` when ``s >= h - _LEVEL_EPS * dh`` (thresholds on a plateau count)
_LEVEL_EPS = 1e-9


def _positive_number(value, name, *, allow_zero=False):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputDataError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise InputDataError(f"{name} must be {'non-negative' if allow_zero else 'positive'} and finite, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class TFCE:
    """TFCE of statistic maps on one neighbour graph (reusable; picklable for Dask workers).

    Build it with :meth:`from_domain`; :func:`tfce` is the one-shot form.

    Attributes
    ----------
    p, q : ndarray of int, shape (m,)
        Endpoints of the graph's edges (``p < q``).
    weights : ndarray, shape (n,)
        Extent of every point: its mass, or 1 (``extent='count'``).
    E, H : float
        Extent and height exponents.
    dh : float or None
        Threshold step; None: ``max(s) / n_steps`` of each map.
    n_steps : int
        Thresholds up to the maximum when ``dh`` is None.
    use_compiled : bool
        Use the compiled union-find TFCE where it is built (``False``: the
        scipy implementation, the reference it is tested against).
    """

    p: np.ndarray
    q: np.ndarray
    weights: np.ndarray
    E: float
    H: float = 2.0
    dh: float | None = None
    n_steps: int = 100
    use_compiled: bool = True

    @classmethod
    def from_domain(cls, domain, *, E=None, H=2.0, dh=None, n_steps=100, extent="mass",
                    use_compiled=True) -> "TFCE":
        """TFCE on a domain's neighbour graph.

        Parameters
        ----------
        domain : hksmooth.Domain
        E : float, optional
            Extent exponent (default: ``domain.tfce_extent_exponent``, 0.5 for
            volumes and graphs, 1 for surfaces).
        H : float
            Height exponent (default 2).
        dh : float, optional
            Threshold step in the statistic's units (default ``max / n_steps``
            of each map).
        n_steps : int
            Number of thresholds when ``dh`` is not given (default 100).
        extent : {'mass', 'count'}
            Extent of a cluster: the sum of its points' (lumped) masses, or
            their number.
        use_compiled : bool
            The compiled union-find implementation where it is built (default);
            ``False``: the scipy implementation (same results to rounding).

        Returns
        -------
        TFCE
        """
        if extent not in EXTENTS:
            raise InputDataError(f"extent must be one of {EXTENTS}, got {extent!r}")
        A = sp.triu(domain.adjacency(), k=1).tocoo()
        weights = np.asarray(domain.point_masses, dtype=float) if extent == "mass" else np.ones(domain.n_points)
        return cls.from_edges(A.row, A.col, weights, E=domain.tfce_extent_exponent if E is None else E, H=H, dh=dh,
                              n_steps=n_steps, use_compiled=use_compiled)

    @classmethod
    def from_edges(cls, p, q, weights, *, E=0.5, H=2.0, dh=None, n_steps=100, use_compiled=True) -> "TFCE":
        """TFCE on an explicit graph: edges ``(p[i], q[i])`` and point extents ``weights (n,)``
        (the other options as in :meth:`from_domain`)."""
        w = np.asarray(weights, dtype=float).ravel()
        if w.size == 0 or not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise InputDataError("TFCE point extents must be positive and finite")
        p = np.asarray(p, dtype=np.int64).ravel()
        q = np.asarray(q, dtype=np.int64).ravel()
        if p.shape != q.shape or (p.size and (min(p.min(), q.min()) < 0 or max(p.max(), q.max()) >= w.size)):
            raise InputDataError(f"TFCE edges must join points 0 .. {w.size - 1}")
        keep = p != q
        lo, hi = np.minimum(p[keep], q[keep]), np.maximum(p[keep], q[keep])
        pairs = np.unique(np.stack([lo, hi], axis=1), axis=0) if lo.size else np.empty((0, 2), dtype=np.int64)
        if isinstance(n_steps, (bool, np.bool_)) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise InputDataError(f"n_steps must be a positive integer, got {n_steps!r}")
        return cls(
            p=pairs[:, 0].copy(),
            q=pairs[:, 1].copy(),
            weights=w,
            E=_positive_number(E, "TFCE E"),
            H=_positive_number(H, "TFCE H", allow_zero=True),
            dh=None if dh is None else _positive_number(dh, "TFCE dh"),
            n_steps=int(n_steps),
            use_compiled=bool(use_compiled),
        )

    @property
    def n_points(self) -> int:
        return int(self.weights.size)

    @property
    def implementation(self) -> str:
        """``'compiled'`` (the union-find TFCE in C) or ``'scipy'`` (``connected_components``)."""
        usable = ctfce is not None and self.n_points < 2**31 - 1 and 2 * self.p.size < 2**62
        return "compiled" if self.use_compiled and usable else "scipy"

    @cached_property
    def neighbours(self) -> tuple[np.ndarray, np.ndarray]:
        """The graph in CSR form, both directions: ``indptr`` (int64, n + 1) and ``indices`` (int32)."""
        n = self.n_points
        src = np.concatenate([self.p, self.q])
        dst = np.concatenate([self.q, self.p])
        order = np.argsort(src, kind="stable")
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
        return indptr, np.ascontiguousarray(dst[order], dtype=np.int32)

    def _check(self, stats):
        S = np.asarray(stats, dtype=float)
        one = S.ndim == 1
        S = np.atleast_2d(S)
        if S.ndim != 2 or S.shape[1] != self.n_points:
            raise InputDataError(f"statistic maps must have {self.n_points} values (one per point), got shape "
                                 f"{np.shape(stats)}")
        if not np.all(np.isfinite(S)):
            raise InputDataError("the statistic map contains NaN or Inf")
        return S, one

    def positive(self, stats) -> np.ndarray:
        """TFCE of the positive part of each map.

        Parameters
        ----------
        stats : array_like, shape (n,) or (b, n)

        Returns
        -------
        ndarray, shape of ``stats``
            Non-negative; 0 where the statistic is below the first threshold ``dh``.
        """
        S, one = self._check(stats)
        out = self._positive(S)
        return out[0] if one else out

    def _positive(self, S):
        """:meth:`positive` of checked maps ``S (b, n)``."""
        dh = self._steps(S)
        L = self._levels(S, dh)
        if self.implementation == "compiled":
            out = np.empty(S.shape)
            indptr, indices = self.neighbours
            ctfce.positive(L, indptr, indices, self.weights, self.E, self.H, dh, out, S.shape[0], self.n_points)
            return out
        out = np.zeros_like(S)
        nodes = L.sum(axis=1)
        # chunks of maps whose (point, threshold) nodes fit in one graph search
        start, b = 0, S.shape[0]
        while start < b:
            stop, count = start + 1, int(nodes[start])
            while stop < b and count + nodes[stop] <= _MAX_NODES:
                count += int(nodes[stop])
                stop += 1
            out[start:stop] = self._positive_block(L[start:stop], dh[start:stop])
            start = stop
        return out

    def signed(self, stats) -> np.ndarray:
        """Two-sided TFCE ``TFCE(s+) - TFCE(s-)``, shape of ``stats`` (the sign of the statistic)."""
        S, one = self._check(stats)
        both = self._positive(np.vstack([S, -S]))
        out = both[: S.shape[0]] - both[S.shape[0]:]
        return out[0] if one else out

    def __call__(self, stats, *, tail="greater") -> np.ndarray:
        """TFCE of ``stats`` for a tail: ``'greater'`` (of s), ``'less'`` (of -s) or ``'two-sided'`` (signed)."""
        if tail == "two-sided":
            return self.signed(stats)
        if tail == "greater":
            return self.positive(stats)
        if tail == "less":
            return self.positive(-np.asarray(stats, dtype=float))
        raise InputDataError(f"tail must be 'two-sided', 'greater' or 'less', got {tail!r}")

    def steps(self, stats) -> np.ndarray:
        """Threshold step ``dh`` of each map, shape (b,) (``inf`` for a map with no positive value)."""
        S, _ = self._check(stats)
        return self._steps(S)

    def _steps(self, S):
        top = S.max(axis=1)
        if self.dh is not None:
            return np.where(top > 0, self.dh, np.inf)
        return np.where(top > 0, top / self.n_steps, np.inf)

    @staticmethod
    def _levels(S, dh) -> np.ndarray:
        """Number of thresholds ``h_k = k dh`` with ``s >= h_k``, per map and point, shape (b, n)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            levels = np.floor(np.where(np.isfinite(dh)[:, None], S / dh[:, None], 0.0) + _LEVEL_EPS)
        return np.clip(levels, 0, None).astype(np.int64)

    def _positive_block(self, levels, dh) -> np.ndarray:
        b, n = levels.shape
        L = levels.ravel()  # (b n,)
        total = int(L.sum())
        if total == 0:
            return np.zeros((b, n))
        idx = np.int32 if total < 2**31 - 1 else np.int64
        offset = np.concatenate([[0], np.cumsum(L)[:-1]]).astype(idx)  # first node of each (map, point)
        owner = np.repeat(np.arange(b * n, dtype=idx), L)  # (map, point) of each node
        # an edge (i, j) of map r joins the nodes of level k of i and j for k <= min(L_ri, L_rj)
        rows = (np.arange(b, dtype=np.int64) * n)[:, None]
        ei = (rows + self.p[None, :]).ravel()
        ej = (rows + self.q[None, :]).ravel()
        Le = np.minimum(L[ei], L[ej])
        keep = Le > 0
        ei, ej, Le = ei[keep], ej[keep], Le[keep]
        k = np.arange(int(Le.sum()), dtype=idx) - np.repeat((np.cumsum(Le) - Le).astype(idx), Le)  # (no edge: empty)
        src = np.repeat(offset[ei], Le) + k
        dst = np.repeat(offset[ej], Le) + k
        graph = sp.csr_matrix((np.ones(src.size, dtype=np.int8), (src, dst)), shape=(total, total))
        # weak components of the one-way edges = components of the undirected graph (no symmetric copy)
        n_comp, labels = connected_components(graph, directed=True, connection="weak")
        extent = np.bincount(labels, weights=np.repeat(np.tile(self.weights, b), L), minlength=n_comp)
        # every node of a cluster has the cluster's threshold: one power per cluster, not per node
        first = np.empty(n_comp, dtype=np.int64)
        first[labels] = np.arange(total)
        cluster_owner = owner[first]
        step = dh[cluster_owner // n]
        height = (first - offset[cluster_owner] + 1) * step  # h_k = k dh of the cluster
        value = extent**self.E * height**self.H * step
        return np.bincount(owner, weights=value[labels], minlength=b * n).reshape(b, n)

def tfce(stat, domain, *, E=None, H=2.0, dh=None, n_steps=100, extent="mass", tail="greater") -> np.ndarray:
    """Threshold-free cluster enhancement of a statistic map on a domain.

    Parameters
    ----------
    stat : array_like, shape (n,) or (b, n)
        Statistic at the domain's points (one map per row).
    domain : hksmooth.Domain
        Its neighbour graph (:meth:`~hksmooth.Domain.adjacency`) defines the clusters.
    E : float, optional
        Extent exponent (default ``domain.tfce_extent_exponent``: 0.5 for
        volumes, FSL; 1 for surfaces, Workbench).
    H : float
        Height exponent (default 2).
    dh : float, optional
        Threshold step (default ``max(stat) / n_steps`` of each map and tail).
    n_steps : int
        Thresholds when ``dh`` is not given (default 100).
    extent : {'mass', 'count'}
        Cluster extent as the sum of point masses (mm^3 of a voxel mask, mm^2
        of a surface) or the number of points.
    tail : {'greater', 'less', 'two-sided'}
        Enhance ``stat``, ``-stat``, or both (signed result
        ``TFCE(stat+) - TFCE(stat-)``).

    Returns
    -------
    ndarray, shape of ``stat``
    """
    return TFCE.from_domain(domain, E=E, H=H, dh=dh, n_steps=n_steps, extent=extent)(stat, tail=tail)
