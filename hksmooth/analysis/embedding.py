"""Heat-kernel embedding, heat-kernel distance and Varadhan's distance, from an eigenbasis.

With a mass-orthonormal eigenbasis ``Psi`` (``Psi.T A Psi = I``) the heat
kernel is ``k_t(x, y) = sum_j exp(-t lambda_j) psi_j(x) psi_j(y)``
(:func:`hksmooth.heat_kernel`), a density with respect to the domain's
measure (1 / length^2 on a surface, 1 per node on a graph).

* :func:`heat_kernel_embedding` (Xiao, Wilson and Hancock): point ``x`` goes
  to ``y(x) = (exp(-t lambda_j / 2) psi_j(x))_j``, the columns of
  ``Y = Psi exp(-t Lambda / 2)`` (the transpose of the paper's
  ``exp(-t Lambda / 2) Phi^T``), so that ``y(x) . y(x') = k_t(x, x')``.
* :func:`heat_kernel_clusters`: k-means of the embedded points (nodes of a
  graph into communities);
* :func:`heat_kernel_distance`: the Euclidean distance of two embedded
  points, ``sqrt(k_t(x, x) + k_t(y, y) - 2 k_t(x, y))`` (the diffusion
  distance at time ``t / 2``), without forming ``n x n`` when ``rows`` is
  given.
* :func:`varadhan_distance`: ``d(x, y) = lim_{t -> 0} sqrt(-4 t log k_t(x, y))``
  (Varadhan 1967), the bridge from the heat kernel to geodesic distance on a
  manifold.
* :func:`heat_series_distance` (Xiao and Hancock): the geodesic distance of
  a graph from the series of its heat kernel, ``d_G(u, v) = floor(lim_{t -> 0}
  ln h_t(u, v) / ln t)``: the number of edges of a shortest path.  Varadhan's
  limit is the manifold's distance; on a graph the heat kernel decays like a
  power of ``t``, not ``exp(-d^2 / 4t)``, and the power is the path length.

With a truncated basis every quantity is that of the truncated kernel: exact
for ``t`` large against ``1 / lambda_max``, and for small ``t`` dominated by
the missing modes (see :func:`varadhan_distance`).
"""

from __future__ import annotations

import logging

import numpy as np

from ..errors import InputDataError
from ..heat import heat_kernel, heat_kernel_diagonal
from ..solvers.eigen import check_basis
from ..validation import check_positive_int, check_sigmas
from .kmeans import kmeans

__all__ = ["heat_kernel_embedding", "heat_kernel_clusters", "heat_kernel_distance", "varadhan_distance",
           "heat_series_distance"]

logger = logging.getLogger(__name__)


def _check_time(t) -> float:
    times, scalar = check_sigmas(t, name="t")
    if not scalar:
        raise InputDataError(f"t must be one diffusion time, got {times.size}")
    return float(times[0])


def _check_points(points, n_points: int, name: str):
    """Integer point indices as ``(indices (s,), single)``; negative indices count from the end."""
    idx = np.asarray(points)
    single = idx.ndim == 0
    idx = np.atleast_1d(idx)
    if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
        raise InputDataError(f"{name} must be point indices (an int or a 1-D sequence of ints), got {points!r}")
    if idx.min() < -n_points or idx.max() >= n_points:
        raise InputDataError(f"{name} must lie in [0, {n_points - 1}], got {points!r}")
    return np.where(idx < 0, idx + n_points, idx).astype(np.int64), single


def heat_kernel_embedding(basis, t, n_components: int | None = None) -> np.ndarray:
    """Heat-kernel embedding of every point: ``Y = Psi exp(-t Lambda / 2)``.

    Parameters
    ----------
    basis : Eigenbasis
        Mass-orthonormal eigenbasis (``compute_eigenbasis``) of a graph,
        surface or volume.
    t : float
        Diffusion time (length^2; for a graph, in units of 1 / edge weight).
    n_components : int, optional
        Keep the first ``n_components`` modes (the smallest eigenvalues, the
        largest weights ``exp(-t lambda_j / 2)``); default all modes of the
        basis.  The constant mode of a connected domain adds the same
        coordinate to every point and changes no distance.

    Returns
    -------
    ndarray, shape (n_points, n_components)
        Coordinates with ``Y @ Y.T = K_t`` (the truncated heat kernel), in
        1 / length (square root of the kernel's units).
    """
    check_basis(basis)
    t = _check_time(t)
    k = basis.n_eigs if n_components is None else check_positive_int(n_components, "n_components")
    if k > basis.n_eigs:
        raise InputDataError(f"n_components = {k} exceeds the {basis.n_eigs} modes of the basis")
    weights = np.exp(-0.5 * t * basis.eigenvalues[:k])
    return basis.eigenfunctions[:, :k] * weights


def heat_kernel_clusters(basis, t, n_clusters: int, *, n_components: int | None = None, seed: int = 0,
                         n_init: int = 10) -> np.ndarray:
    """Clusters of the points by k-means on their heat-kernel embedding.

    Parameters
    ----------
    basis : Eigenbasis
    t : float
        Diffusion time of the embedding: modes with ``lambda >> 2 / t`` are
        damped away, so ``t`` of the order of ``2 / lambda_1`` keeps the
        coarse structure (communities) and drops the noise.
    n_clusters : int
    n_components : int, optional
        Modes of the embedding (default all, see :func:`heat_kernel_embedding`).
    seed : int
        Seed of the k-means++ initialisations.
    n_init : int
        k-means runs from different initialisations; the one with the
        smallest within-cluster sum of squares is kept.

    Returns
    -------
    ndarray of int, shape (n_points,)
        Cluster of every point, ``0 .. n_clusters - 1``.
    """
    n_clusters = check_positive_int(n_clusters, "n_clusters")
    Y = heat_kernel_embedding(basis, t, n_components)
    if n_clusters > Y.shape[0]:
        raise InputDataError(f"n_clusters = {n_clusters} exceeds the {Y.shape[0]} points")
    return kmeans(Y, n_clusters, n_init=n_init, seed=seed, n_iter=10)[1]


def heat_kernel_distance(basis, t, rows=None) -> np.ndarray:
    """Heat-kernel distance ``sqrt(k_t(i, i) + k_t(j, j) - 2 k_t(i, j))``.

    It is the Euclidean distance between the points of
    :func:`heat_kernel_embedding` at the same ``t``.

    Parameters
    ----------
    basis : Eigenbasis
    t : float
        Diffusion time (length^2).
    rows : int or array_like of int, optional
        Points ``i``; default all (an ``n x n`` array: only for small
        domains).  With ``rows`` the work and memory are ``len(rows) x n``.

    Returns
    -------
    ndarray, shape (len(rows), n_points), (n_points,) for an int row, or (n_points, n_points)
        Distances in 1 / length (the square root of the kernel's units).
        The squared distance is computed from kernel values, so distances
        below about ``1e-7 sqrt(max k_t(i, i))`` are rounding; 0 on the diagonal.
    """
    check_basis(basis)
    t = _check_time(t)
    if rows is None:
        idx, single = np.arange(basis.n_points), False
    else:
        idx, single = _check_points(rows, basis.n_points, "rows")
    diag = heat_kernel_diagonal(basis, t)
    K = heat_kernel(basis, t, rows=idx)
    d2 = diag[idx, None] + diag[None, :] - 2.0 * K
    d = np.sqrt(np.maximum(d2, 0.0))
    d[np.arange(idx.size), idx] = 0.0
    return d[0] if single else d


def varadhan_distance(basis, sources, t, *, normalize: bool = True) -> np.ndarray:
    """Distance from the heat kernel by Varadhan's formula, ``d = sqrt(-4 t log k_t(x, y))``.

    ``lim_{t -> 0} -4 t log k_t(x, y) = d(x, y)^2`` for the geodesic distance
    ``d`` on a manifold.  At a finite ``t`` the plain formula is biased by
    the kernel's prefactor: ``k_t ~ (4 pi t)^(-dim/2) exp(-d^2 / 4t)`` gives
    ``d^2 + 2 dim t log(4 pi t)``, which depends on the unit of length.  With
    ``normalize=True`` (default) the kernel is divided by
    ``sqrt(k_t(x, x) k_t(y, y))`` first, which removes the prefactor in any
    dimension (on a graph too), makes the distance 0 at the source and
    scale-covariant (scaling the domain by ``a`` and ``t`` by ``a^2`` scales
    ``d`` by ``a``); the remaining bias on a surface is
    ``O(t log(d / sin d))`` from the curvature (on the unit sphere, ``d^2``
    is short by about ``2 t log(d / sin d)``).

    Two regimes with a truncated basis: for large ``t`` the estimate is
    smooth and biased (``O(t)``); as ``t`` decreases it approaches ``d``
    until ``exp(-d^2 / 4t)`` falls to the size of the missing modes, about
    ``exp(-t lambda_max)``: distances above about ``2 t sqrt(lambda_max)``
    are then lost in the truncation (too small, or not defined where the
    truncated kernel is not positive).

    Parameters
    ----------
    basis : Eigenbasis
    sources : int or array_like of int, shape (s,)
        Point indices ``x``.
    t : float
        Diffusion time (length^2).
    normalize : bool
        Divide by ``sqrt(k_t(x, x) k_t(y, y))`` (see above).  With False,
        the formula literally, clipped at 0 near the source where
        ``-4 t log k_t < 0``.

    Returns
    -------
    ndarray, shape (n_points,) for one source or (n_points, s)
        Distances (length units), like :func:`hksmooth.geodesic_distance`.
        NaN where the truncated kernel is not positive (logged as a warning
        with the count); ``inf`` where it is exactly 0 (a piece the source is
        not on).
    """
    check_basis(basis)
    t = _check_time(t)
    src, single = _check_points(sources, basis.n_points, "sources")
    K = heat_kernel(basis, t, rows=src)  # (s, n)
    if normalize:
        diag = heat_kernel_diagonal(basis, t)
        if np.any(diag[src] <= 0):
            raise InputDataError("a source has k_t(x, x) = 0 (an eliminated Dirichlet boundary point)")
        with np.errstate(divide="ignore", invalid="ignore"):
            K = K / np.sqrt(diag[src, None] * diag[None, :])
        K = np.minimum(K, 1.0)  # Cauchy-Schwarz, up to rounding
    out = np.full(K.shape, np.nan)
    positive = K > 0
    out[K == 0] = np.inf
    with np.errstate(divide="ignore"):
        out[positive] = np.sqrt(np.maximum(-4.0 * t * np.log(K[positive]), 0.0))
    if normalize:
        out[np.arange(src.size), src] = 0.0
    bad = int(np.count_nonzero(~positive & (K != 0)))
    if bad:
        logger.warning(
            "varadhan_distance: the truncated heat kernel at t = %.4g is not positive at %d of %d points; "
            "their distance is NaN (use a larger t, or more modes: distances above about "
            "2 t sqrt(lambda_max) = %.4g are not resolved)",
            t, bad, K.size, 2.0 * t * np.sqrt(max(float(basis.eigenvalues[-1]), 0.0)),
        )
    out = out.T
    return out[:, 0] if single else out


def heat_series_distance(domain, sources=None) -> np.ndarray:
    """Geodesic distance of a graph from the heat kernel's series (Xiao and Hancock): edges on a shortest path.

    The heat kernel of the graph Laplacian ``L`` is the series
    ``h_t = exp(-t L) = sum_k (-t)^k L^k / k!``.  ``(L^k)_uv`` is 0 for ``k``
    below the number of edges ``d_G(u, v)`` of a shortest path from ``u`` to
    ``v`` and, at ``k = d_G``, ``(-1)^k`` times the sum over the shortest
    paths of their products of weights, which is not 0.  So the lowest power
    of ``t`` in ``h_t(u, v)`` is ``d_G``: ``h_t(u, v) ~ c t^d_G`` and
    ``d_G(u, v) = floor(lim_{t -> 0} ln h_t(u, v) / ln t)``.  The limit is
    computed exactly, from the series: the power at which a term first
    reaches ``v``, by the sparsity of ``L^k e_u`` (no floating point: no
    rounding, no underflow of ``t^d``), which is a breadth-first search of
    the graph.  The edge weights set the coefficients, not the powers: the
    distance counts edges.

    Parameters
    ----------
    domain : Domain
        A graph (``Domain.from_graph``; any domain works, with its neighbour
        graph :meth:`~hksmooth.Domain.adjacency`: voxel neighbours, mesh edges).
    sources : int or array_like of int, optional
        Nodes ``u``; default all (an ``n x n`` array).

    Returns
    -------
    ndarray, shape (n,) for one source or (n, s)
        Path lengths in edges (float: ``inf`` between pieces, 0 at the source).
    """
    graph = domain.adjacency()
    n = graph.shape[0]
    if sources is None:
        src, single = np.arange(n), False
    else:
        src, single = _check_points(sources, n, "sources")
    out = np.full((n, src.size), np.inf)
    reached = np.zeros((n, src.size), dtype=bool)
    reached[src, np.arange(src.size)] = True
    front = reached.copy()
    out[reached] = 0.0
    k = 0
    while front.any():
        k += 1
        # the term L^k e_u reaches the neighbours of the nodes the term of order k - 1 reached first
        front = (graph @ front.astype(np.float64)) > 0
        front &= ~reached
        reached |= front
        out[front] = k
    logger.info("heat-series (Xiao-Hancock) distance: %d sources, %d nodes, longest path %d edges", src.size, n,
                int(np.max(out[np.isfinite(out)], initial=0)))
    return out[:, 0] if single else out
