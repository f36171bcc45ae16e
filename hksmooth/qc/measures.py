"""What a report measures on a domain, with the library's own functions.

* :func:`probe_point`: the point whose heat kernel a report shows (on the
  boundary when there is one, or next to it where Dirichlet conditions
  eliminate it: where leaking would show);
* :func:`impulse_response`: the heat kernel ``K_sigma(p, .)`` as the
  smoothing of a unit impulse at ``p`` (:func:`hksmooth.heat_kernel_smooth`);
* :func:`noise_smoothness`: the FWHM estimated from smoothed white-noise
  residuals (:func:`hksmooth.effective_smoothness` with ``residuals=``).

They run the exact method with the run's boundary condition, mass and
tolerance: it solves the same discrete heat equation as the spectral method
(within ``tol``) without an eigen-solve.
"""

from __future__ import annotations

import math

import numpy as np

from ..analysis.variance import effective_smoothness
from ..errors import InputDataError
from ..smoothing import heat_kernel_smooth

__all__ = ["probe_point", "impulse_response", "noise_smoothness", "noise_field_count", "N_NOISE_FIELDS"]

#: most white-noise fields smoothed for the smoothness estimate (its sampling
#: error is about 1 / sqrt(resels x fields) relative)
N_NOISE_FIELDS = 16
#: resels x fields the automatic count aims at (sampling error near 1 %)
_RESEL_FIELDS = 20000


def noise_field_count(domain, sigma: float) -> int:
    """Fields for a sampling error near 1 %: ``20000 / resels``, between 4 and :data:`N_NOISE_FIELDS`.

    ``resels ~ measure / FWHM^dim``: a small domain (a vessel) gets 16 fields,
    a whole brain at FWHM 8 mm 6 (memory: fields x points x 8 bytes, thrice).
    """
    from ..heat import sigma_to_fwhm

    dim = domain.dim if domain.dim is not None else 1
    # in logarithms: FWHM^dim overflows for a huge sigma (1e300: the result is the mean) and underflows for a tiny one
    log_resels = math.log(domain.measure) - dim * math.log(float(sigma_to_fwhm(sigma)))
    resels = max(1.0, math.exp(min(log_resels, math.log(_RESEL_FIELDS) + 1.0)))
    return int(min(N_NOISE_FIELDS, max(4, -(-_RESEL_FIELDS // int(resels)))))


def probe_point(domain, *, bc: str = "neumann", toward=None, interior: bool = False) -> int:
    """The boundary point of the largest connected piece nearest that piece's centroid.

    Where ``bc`` eliminates the boundary points (Dirichlet on a mesh: ``u = 0``
    there), the nearest unknown next to the boundary instead.  Without a
    boundary (a closed surface): the point of the piece farthest along the
    direction ``toward`` (a camera's) among those within a quarter of the
    piece's extent of the line through the centroid, so that it faces the
    viewer; the point nearest the centroid when ``toward`` is None.

    ``interior=True`` (the border is a region of interest's, such as the
    medial wall's, not the surface's own): the unknown of the piece farthest
    from the boundary along the domain's edges, deep inside the region,
    where its kernel is whole.
    """
    pts = np.asarray(domain.points, dtype=float)
    labels = np.asarray(domain.component_labels)
    masses = domain.point_masses
    piece = labels == int(np.argmax(np.bincount(labels, weights=masses)))
    centroid = masses[piece] @ pts[piece] / masses[piece].sum()
    boundary = np.asarray(domain.boundary, dtype=bool)
    if interior and piece[boundary].any():
        free = np.zeros(domain.n_points, dtype=bool)
        free[domain.operators(bc).free] = True
        inside = piece & free & ~boundary
        if inside.any():
            depth = _distance_to(domain, piece & boundary)
            candidates = np.flatnonzero(inside)
            return int(candidates[int(np.argmax(depth[candidates]))])
    if piece[boundary].any():
        free = np.zeros(domain.n_points, dtype=bool)
        free[domain.operators(bc).free] = True
        on = piece & boundary & free
        if not on.any():  # the boundary is eliminated: its unknown neighbours
            touches = np.abs(domain.stiffness()) @ boundary.astype(float) != 0
            on = piece & free & touches
        candidates = np.flatnonzero(on if on.any() else piece & free)
    elif toward is None:
        candidates = np.flatnonzero(piece)
    else:
        d = np.asarray(toward, dtype=float)
        d = d / np.linalg.norm(d)
        rel = pts - centroid
        along = rel @ d
        across = np.linalg.norm(rel - along[:, None] * d, axis=1)
        extent = float(np.ptp(pts[piece], axis=0).max())
        near = piece & (across <= 0.25 * extent)
        candidates = np.flatnonzero(near if near.any() else piece)
        return int(candidates[int(np.argmax(along[candidates]))])
    d2 = np.sum((pts[candidates] - centroid) ** 2, axis=1)
    return int(candidates[int(np.argmin(d2))])


def _distance_to(domain, sources) -> np.ndarray:
    """Shortest-path distance of every point to the set ``sources`` along the domain's edges (length units)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    pts = np.asarray(domain.points, dtype=float)
    graph = domain.adjacency().tocoo()
    lengths = np.linalg.norm(pts[graph.row] - pts[graph.col], axis=1)
    weighted = sp.csr_matrix((lengths, (graph.row, graph.col)), shape=graph.shape)
    return dijkstra(weighted, directed=False, indices=np.flatnonzero(sources), min_only=True)


def impulse_response(domain, point: int, sigma: float, *, bc: str, lumped: bool, tol: float):
    """``K_sigma(p, .)``: the smoothing of a unit impulse at ``point``.

    The impulse is ``A^-1 e_p`` on the unknowns (``1 / m_p`` at ``p`` with a
    diagonal mass; one sparse solve with the consistent mass), so that the
    smoothing ``K A f`` is exactly the kernel's column ``K e_p``.  Returns
    ``(kernel (n,), info)``; the kernel is a density (1 / measure unit) whose
    integral is 1 under Neumann conditions and less under Dirichlet
    conditions (heat leaves through the boundary).
    """
    ops = domain.operators(bc, lumped=lumped)
    free = np.asarray(ops.free)
    where = np.flatnonzero(free == point)
    if where.size == 0:
        raise InputDataError(f"point {point} is not an unknown under {bc} conditions (it is on the boundary)")
    _, mass = ops.reduced
    e = np.zeros(free.size)
    e[where[0]] = 1.0
    if ops.lumped:
        impulse = e / mass.diagonal()
    else:
        import scipy.sparse.linalg as spla

        impulse = spla.spsolve(mass.tocsc(), e)
    delta = np.zeros(domain.n_points)
    delta[free] = impulse
    return heat_kernel_smooth(delta, domain, sigma, method="exact", bc=bc, lumped=lumped, tol=tol,
                              return_info=True)


def noise_smoothness(domain, sigma: float, *, bc: str, lumped: bool, tol: float, n_fields=None, seed: int = 0):
    """Effective FWHM of smoothed white noise, estimated from ``n_fields`` seeded fields.

    ``n_fields=None``: :func:`noise_field_count`.

    White noise (variance ``1 / m_p`` at point ``p``) is smoothed exactly as
    the run smoothed its data and measured with
    :func:`hksmooth.effective_smoothness` (``residuals=``): the smoothness the
    noise of the output has.
    """
    if n_fields is None:
        n_fields = noise_field_count(domain, sigma)
    rng = np.random.default_rng(seed)
    noise = rng.standard_normal((domain.n_points, n_fields)) / np.sqrt(domain.point_masses)[:, None]
    fields = heat_kernel_smooth(noise, domain, sigma, method="exact", bc=bc, lumped=lumped, tol=tol)
    return effective_smoothness(domain, sigma, residuals=fields)
