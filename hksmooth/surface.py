"""Heat-kernel smoothing of per-vertex data on a surface, optionally restricted to a region of interest.

:func:`smooth_surface` is :func:`hksmooth.heat_kernel_smooth` on a surface
domain with two additions that per-vertex neuroimaging data need:

* ``roi=``: smooth only on a set of vertices (the cortex without the medial
  wall, a parcel).  The domain is the sub-surface of the ROI
  (:meth:`hksmooth.SurfaceDomain.submesh`): the ROI's border is a boundary of
  the domain, insulated under Neumann conditions (nothing flows in from or out
  to the vertices outside, the integral over the ROI is conserved) and held
  at zero under Dirichlet conditions.  The vertices outside keep their input
  values.
* ``nan='exclude'``: vertices with a non-finite value are left out of the
  domain (an ROI of the finite vertices, the same code path) and stay
  non-finite in the output.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .domains import Domain
from .errors import InputDataError
from .bandwidth import resolve_sigma
from .smoothing import SmoothingInfo, heat_kernel_smooth
from .validation import NAN_POLICIES, check_nan

__all__ = ["smooth_surface", "SurfaceSmoothingInfo", "roi_vertex_mask", "NAN_POLICIES"]

logger = logging.getLogger(__name__)



@dataclass(frozen=True)
class SurfaceSmoothingInfo:
    """What :func:`smooth_surface` smoothed, on which vertices, and how.

    Attributes
    ----------
    smoothing : SmoothingInfo
        Method, mass, boundary condition and error estimate of the smoothing.
    domain : Domain
        The domain the heat equation was solved on: the given surface, or its
        sub-surface on the ROI.
    index : ndarray of int, shape (n_smoothed,)
        The vertices of the given surface that were smoothed (ascending);
        vertex ``k`` of ``domain`` is vertex ``index[k]``.
    n_vertices : int
        Vertices of the given surface.
    n_roi : int
        Vertices of the ROI (after removing non-finite vertices with
        ``nan='exclude'``).
    n_nonfinite : int
        Vertices left out because a value was NaN or Inf (``nan='exclude'``).
    n_dropped : int
        ROI vertices not smoothed: those on no triangle with all three
        vertices in the ROI, and those where the ROI's triangles meet only
        at the vertex (a non-manifold "bow tie").  They are not part of the
        sub-surface and keep their input values.
    bandwidth : Bandwidth or None
        The FWHM asked for (if any) and the convention that mapped it to
        ``sigma``: on a mesh the continuum law, ``sigma = FWHM^2 / (16 ln 2)``
        (:meth:`hksmooth.Domain.bandwidth`; the README gives the gap between
        it and the effective FWHM on fsaverage5).
    """

    smoothing: SmoothingInfo
    domain: Domain
    index: np.ndarray
    n_vertices: int
    n_roi: int
    n_nonfinite: int
    n_dropped: int
    bandwidth: object = None

    @property
    def n_smoothed(self) -> int:
        """Vertices that were smoothed (``n_roi - n_dropped``)."""
        return int(self.index.size)

    @property
    def n_unsmoothed(self) -> int:
        """Vertices that keep their input values (outside the ROI, non-finite or dropped)."""
        return self.n_vertices - self.n_smoothed


def roi_vertex_mask(roi, n_vertices: int, *, values=None) -> np.ndarray:
    """The boolean vertex mask of an ROI given as a mask, vertex indices or ``'nonzero'``.

    Parameters
    ----------
    roi : array_like of bool, shape (n,), array_like of int, or 'nonzero'
        A boolean mask (a 0/1 integer array of length ``n`` counts as a
        mask), vertex indices (0-based), or ``'nonzero'``: the vertices where
        ``values`` are nonzero in at least one column (a vertex that is zero
        in every column, such as the medial wall of FreeSurfer thickness, is
        outside; NaN counts as nonzero).
    n_vertices : int
        Vertices of the surface.
    values : array_like, shape (n,) or (n, m), optional
        The data, for ``roi='nonzero'``.

    Returns
    -------
    ndarray of bool, shape (n,)

    Raises
    ------
    InputDataError
        Wrong length, indices out of range, non-integer indices, an empty ROI.
    """
    n = int(n_vertices)
    if isinstance(roi, str):
        if roi != "nonzero":
            raise InputDataError(f"roi must be a vertex mask, vertex indices or 'nonzero', got {roi!r}")
        if values is None:
            raise InputDataError("roi='nonzero' needs the values")
        v = np.asarray(values)
        mask = (v.reshape(len(v), -1) != 0).any(axis=1)
        if mask.shape != (n,):
            raise InputDataError(f"values have {len(v)} rows, the surface has {n} vertices")
        if not mask.any():
            raise InputDataError("roi='nonzero': every value is zero, the ROI is empty")
        return mask
    a = np.asarray(roi)
    if a.ndim != 1:
        raise InputDataError(f"roi must be one-dimensional (a vertex mask or vertex indices), got shape {a.shape}")
    if a.dtype == bool:
        if a.shape != (n,):
            raise InputDataError(f"the ROI mask has {a.size} entries, the surface has {n} vertices")
        mask = a.copy()
    elif a.dtype.kind in "iuf" and a.size == n and n > 2 and np.isin(a, (0, 1)).all():
        mask = a != 0
    elif a.dtype.kind in "iuf" and a.size > 2 and np.isin(a, (0, 1)).all():
        # only 0 and 1, repeated: a vertex mask of the wrong length (as indices it would name vertices 0 and 1)
        raise InputDataError(
            f"the ROI holds only 0s and 1s, so it is a vertex mask, but it has {a.size} entries and the surface "
            f"has {n} vertices; give one value per vertex (or distinct vertex indices)"
        )
    elif a.dtype.kind in "iu" or (a.dtype.kind == "f" and a.size and np.all(a == np.round(a))):
        idx = a.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            bad = idx[(idx < 0) | (idx >= n)]
            raise InputDataError(
                f"ROI vertex indices must lie in [0, {n - 1}] (the surface has {n} vertices); "
                f"{bad.size} do not (first: {int(bad[0])})"
            )
        mask = np.zeros(n, dtype=bool)
        mask[idx] = True
    else:
        raise InputDataError(
            f"roi of type {a.dtype} with {a.size} entries is neither a 0/1 mask of the {n} vertices "
            "nor integer vertex indices"
        )
    if not mask.any():
        raise InputDataError("the ROI is empty: no vertex is inside")
    return mask


def _without_bow_ties(faces, mask):
    """``mask`` less the vertices where the ROI's faces form more than one fan; ``(mask, count)``.

    The parent surface is a manifold (checked when its domain was built), so
    the faces of the ROI around a vertex are open fans of one disk, each with
    two boundary edges: a vertex on more than two boundary edges of the ROI's
    faces is a bow tie, which :meth:`~hksmooth.SurfaceDomain.submesh` refuses.
    Removing such vertices can pinch others, hence the loop.
    """
    mask = mask.copy()
    n = mask.size
    removed = 0
    while True:
        kept = faces[mask[faces].all(axis=1)]
        if kept.size == 0:
            return mask, removed
        edges = np.sort(np.concatenate([kept[:, [0, 1]], kept[:, [1, 2]], kept[:, [2, 0]]]), axis=1)
        keys, counts = np.unique(edges[:, 0] * n + edges[:, 1], return_counts=True)
        boundary = keys[counts == 1]
        per_vertex = np.bincount(np.concatenate([boundary // n, boundary % n]), minlength=n)
        bad = per_vertex > 2
        if not bad.any():
            return mask, removed
        mask &= ~bad
        removed += int(bad.sum())


def smooth_surface(values, domain, sigma=None, *, fwhm=None, roi=None, nan: str = "error", method: str = "auto",
                   bc: str = "neumann", lumped=None, tol: float = 1e-6, n_eigs=None, cache: bool = False,
                   cache_dir=None, return_info: bool = False, allow_truncation: bool = False):
    """Heat-kernel smoothing of per-vertex data on a surface, in a region of interest.

    Without ``roi`` and with finite values this is
    :func:`hksmooth.heat_kernel_smooth` on ``domain``.  With an ROI the heat
    equation is solved on the sub-surface of the ROI
    (``sub, index = domain.submesh(mask)``, see
    :meth:`hksmooth.SurfaceDomain.submesh`): its faces are the faces with all
    three vertices in the ROI, and the ROI's border is a boundary of the
    domain.  Neumann conditions insulate it (no heat crosses it: the
    mass-weighted integral over the ROI is conserved and the values outside
    never enter); Dirichlet conditions put the zero on it.  Callers of
    :func:`hksmooth.heat_kernel_smooth` can do the same by hand:
    ``full[index] = heat_kernel_smooth(values[index], sub, sigma)``.

    Parameters
    ----------
    values : array_like, shape (n,) or (n, m)
        One value (or ``m`` signals) per vertex of ``domain``.
    domain : SurfaceDomain
        The whole surface (:meth:`hksmooth.Domain.from_mesh`).
    sigma : float, optional
        Bandwidth, diffusion time in the mesh units squared (mm^2).
    fwhm : float, optional
        Bandwidth as a full width at half maximum (give ``sigma`` or
        ``fwhm``).  A mesh has no lattice calibration: ``sigma = FWHM^2 /
        (16 ln 2)``, the continuum law (the effective FWHM it gives can be
        lower on coarse meshes: see the README).
    roi : array_like of bool or int, or 'nonzero', optional
        The vertices to smooth: a boolean mask ``(n,)`` (or 0/1), vertex
        indices, or ``'nonzero'`` (the vertices where the data are nonzero in
        at least one column: the medial wall of FreeSurfer thickness is
        zero).  See :func:`roi_vertex_mask`.  Default: every vertex.
    nan : {'error', 'exclude'}
        Non-finite values inside the ROI: ``'error'`` refuses them;
        ``'exclude'`` leaves every vertex with a NaN or Inf in any column out
        of the domain (an ROI of the finite vertices, intersected with
        ``roi``); they stay NaN / Inf in the output.  Non-finite values
        outside ``roi`` are always allowed.
    method, bc, lumped, tol, n_eigs, cache, cache_dir, allow_truncation
        As in :func:`hksmooth.heat_kernel_smooth`.
    return_info : bool
        Also return a :class:`SurfaceSmoothingInfo`.

    Returns
    -------
    result : ndarray, shape of ``values``
        float64.  The smoothed values on the smoothed vertices; every other
        vertex keeps its input value: outside the ROI, non-finite, or an ROI
        vertex that the sub-surface cannot hold (on no triangle with all
        three vertices in the ROI, or where the ROI's triangles meet only at
        that vertex, a non-manifold "bow tie"; both are counted in the log).
    info : SurfaceSmoothingInfo
        Only with ``return_info=True``.

    Raises
    ------
    InputDataError
        Bad ROI (length, indices, empty), NaN or Inf inside the ROI with
        ``nan='error'``, an unknown ``nan`` policy, a domain without
        :meth:`~hksmooth.SurfaceDomain.submesh` given an ROI.
    DomainError
        An ROI whose sub-surface has no triangle, or is not a manifold.
    """
    sigma = resolve_sigma(sigma, fwhm)
    check_nan(nan)
    if not isinstance(domain, Domain):
        raise InputDataError(f"domain must be a hksmooth.Domain, got {type(domain).__name__}")
    bandwidth = domain.bandwidth(sigma=sigma) if fwhm is None else domain.bandwidth(fwhm=fwhm)
    n = domain.n_points
    if roi is None and nan == "error":
        # the whole surface: heat_kernel_smooth as it is (it refuses NaN / Inf), without copies of the values
        smoothed, info = heat_kernel_smooth(values, domain, sigma, method=method, bc=bc, lumped=lumped, tol=tol,
                                            n_eigs=n_eigs, return_info=True, cache=cache, cache_dir=cache_dir,
                                            allow_truncation=allow_truncation)
        if not return_info:
            return smoothed
        return smoothed, SurfaceSmoothingInfo(smoothing=info, domain=domain, index=np.arange(n), n_vertices=n,
                                              n_roi=n, n_nonfinite=0, n_dropped=0, bandwidth=bandwidth)
    f = np.asarray(values)
    if f.dtype.kind not in "biuf" or f.ndim not in (1, 2):
        raise InputDataError(f"values must be real numbers of shape (n,) or (n, m), got {f.dtype} {f.shape}")
    if f.shape[0] != n:
        raise InputDataError(f"values have {f.shape[0]} rows but the surface has {n} vertices")
    f = f.astype(float)
    mask = np.ones(n, dtype=bool) if roi is None else roi_vertex_mask(roi, n, values=f)
    finite = np.isfinite(f.reshape(n, -1)).all(axis=1)
    bad = mask & ~finite
    n_nonfinite = 0
    if bad.any():
        if nan == "error":
            where = "inside the ROI " if roi is not None else ""
            raise InputDataError(
                f"{int(bad.sum())} vertices {where}have NaN or Inf values (first: vertex "
                f"{int(np.flatnonzero(bad)[0])}); fill them, leave them out of the ROI, or exclude them "
                "from the domain (nan='exclude')"
            )
        n_nonfinite = int(bad.sum())
        mask &= finite
        logger.warning("%d vertices with NaN or Inf values are left out of the domain and stay non-finite",
                       n_nonfinite)
        if not mask.any():
            raise InputDataError("no vertex of the ROI has finite values: nothing to smooth")
    n_roi = int(mask.sum())
    if mask.all():
        sub, index = domain, np.arange(n)
    else:
        if not callable(getattr(domain, "submesh", None)):
            raise InputDataError(
                f"an ROI needs a surface domain (with submesh), got a {getattr(domain, 'description', 'domain')}"
            )
        mask, n_pinched = _without_bow_ties(domain.faces, mask)
        if n_pinched:
            logger.warning(
                "%d ROI vertices are left out where the ROI's triangles meet only at a vertex (a non-manifold "
                "bow tie); they are not smoothed and keep their input values", n_pinched,
            )
        sub, index = domain.submesh(mask)
        n_lone = int(mask.sum()) - int(index.size)
        if n_lone:
            logger.warning(
                "%d ROI vertices lie on no triangle with all three vertices in the ROI; they are not smoothed and "
                "keep their input values", n_lone,
            )
    n_dropped = n_roi - int(index.size)
    if index.size < n:
        logger.info("smoothing on %d of %d vertices; the other %d keep their input values",
                    index.size, n, n - index.size)
    smoothed, info = heat_kernel_smooth(
        f[index], sub, sigma, method=method, bc=bc, lumped=lumped, tol=tol, n_eigs=n_eigs, return_info=True,
        cache=cache, cache_dir=cache_dir, allow_truncation=allow_truncation,
    )
    result = f.copy()
    result[index] = smoothed
    if not return_info:
        return result
    return result, SurfaceSmoothingInfo(
        smoothing=info, domain=sub, index=index, n_vertices=n, n_roi=n_roi, n_nonfinite=n_nonfinite,
        n_dropped=n_dropped, bandwidth=bandwidth,
    )
