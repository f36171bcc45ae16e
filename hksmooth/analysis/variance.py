"""Variance of heat-kernel smoothed noise (Chung and Wang, section 5).

* **Variance of smoothed noise.**  For a noise field ``e`` and the spectral
  smoother ``S = Psi W Psi.T A`` (``W = exp(-sigma Lambda)``), the smoothed
  noise ``S e`` has covariance ``Psi W G W Psi.T`` times the noise variance
  ``s^2``, with

  - ``G = Psi.T A^2 Psi`` for i.i.d. noise (``Cov e = s^2 I``), and
  - ``G = I`` for discretised white noise (``Cov e = s^2 A^-1``), where the
    covariance is the heat kernel ``s^2 K_{2 sigma}`` and the variance map is
    ``s^2 heat_kernel_diagonal(basis, 2 sigma)``.

  Both are evaluated row by row in blocks, ``O(n k^2)``, without an
  ``n x n`` matrix (:func:`smoothed_noise_variance`,
  :func:`variance_reduction_ratio`, :func:`effective_smoothness`).
  On a voxel graph (uniform diagonal mass ``a``) ``G = a I`` exactly, so
  i.i.d. noise of variance ``s^2`` is white noise of intensity ``a s^2``.
  Theorem 5.1 (``V[K_sigma * e] <= V[e]``, non-increasing in ``sigma``)
  holds pointwise whenever ``G`` is a multiple of the identity: white noise
  on any domain and i.i.d. noise on voxel and graph domains.

* **Filtrations** (Theorems 5.3 and 5.4): the sets
  ``B_sigma(h) = {p : V[K_sigma * Y](p) <= h}`` grow with ``sigma`` for every
  threshold ``h`` (:func:`variance_filtration`).

Permutation inference on smoothed data is in :mod:`hksmooth.analysis.inference`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..choices import DETREND_MODES
from ..domains import Domain
from ..errors import InputDataError, MemoryBudgetError
from ..solvers.eigen import Eigenbasis, check_basis
from ..validation import check_sigma, check_sigmas, check_values

__all__ = [
    "NOISE_MODELS",
    "smoothed_noise_variance",
    "variance_reduction_ratio",
    "effective_smoothness",
    "estimate_smoothness",
    "smoothness_residuals",
    "Smoothness",
    "variance_filtration",
    "Filtration",
]

logger = logging.getLogger(__name__)

NOISE_MODELS = ("iid", "white")

#: bytes of temporaries allowed per block of a blocked computation
_BLOCK_BYTES = 32 * 1024**2
#: largest domain for which diag(A^-1) of a non-diagonal mass is computed
_MAX_INVERSE_DIAGONAL_POINTS = 20000

# ---------------------------------------------------------------- helpers
def _check_noise(noise: str) -> str:
    if not isinstance(noise, str) or noise.lower() not in NOISE_MODELS:
        raise InputDataError(f"noise must be 'iid' or 'white', got {noise!r}")
    return noise.lower()


def _check_noise_variance(noise_variance) -> float:
    try:
        s2 = float(noise_variance)
    except (TypeError, ValueError):
        raise InputDataError(f"noise_variance must be a positive number, got {noise_variance!r}") from None
    if not math.isfinite(s2) or s2 <= 0:
        raise InputDataError(f"noise_variance must be positive and finite, got {noise_variance!r}")
    return s2


def _diagonal_mass(mass):
    """The diagonal of ``mass`` if it is diagonal, else ``None``."""
    m = sp.csr_matrix(mass)
    d = m.diagonal()
    if m.nnz == np.count_nonzero(d) and (m - sp.diags(d)).count_nonzero() == 0:
        return d
    return None


def _noise_gram(basis: Eigenbasis, noise: str):
    """``G`` of ``Cov(S e) = Psi W G W Psi.T`` (unit noise variance).

    Returns ``(G, scale)``: ``G`` a ``(k, k)`` array, or ``None`` when ``G`` is
    ``scale`` times the identity (exactly, not to rounding).
    """
    if noise == "white":
        return None, 1.0
    d = _diagonal_mass(basis.mass)
    if d is not None and np.all(d == d[0]):
        # Psi.T A Psi = I with A = a I  =>  Psi.T A^2 Psi = a I
        return None, float(d[0])
    Psi = basis.eigenfunctions
    AP = basis.mass @ Psi
    G = AP.T @ AP
    return 0.5 * (G + G.T), 1.0


def _row_blocks(n: int, width: int):
    step = max(1, _BLOCK_BYTES // (8 * max(1, width)))
    for start in range(0, n, step):
        yield slice(start, min(n, start + step))


def _variance_of(basis, weights, G, scale):
    """``diag(Psi W G W Psi.T)`` for one weight vector ``w`` (k,), blocked."""
    Psi = basis.eigenfunctions
    out = np.empty(basis.n_points)
    if G is None:
        w2 = scale * weights**2
        for rows in _row_blocks(basis.n_points, basis.n_eigs):
            P = Psi[rows]
            out[rows] = (P * P) @ w2
        return out
    WGW = weights[:, None] * G * weights[None, :]
    for rows in _row_blocks(basis.n_points, 2 * basis.n_eigs):
        P = Psi[rows]
        out[rows] = np.einsum("ij,ij->i", P @ WGW, P)
    return out


def _inverse_mass_diagonal(mass) -> np.ndarray:
    """``diag(A^-1)`` on the unknowns: exact, by block solves for a non-diagonal mass.

    The mass of a Dirichlet basis has zero rows and columns at the eliminated
    boundary points (their values are 0, not unknowns): ``A^-1`` is that of the
    unknowns' block, and ``inf`` at the eliminated points, where the noise has
    no finite variance to compare with (the variance reduction ratio is 0
    there: the smoothed field is 0).
    """
    m = sp.csr_matrix(mass)
    m.eliminate_zeros()
    eliminated = np.diff(m.indptr) == 0
    out = np.full(m.shape[0], np.inf)
    if eliminated.any():
        free = np.flatnonzero(~eliminated)
        m = m[free][:, free]
    else:
        free = slice(None)
    out[free] = _inverse_diagonal(m)
    return out


def _inverse_diagonal(mass) -> np.ndarray:
    """``diag(A^-1)`` of a symmetric positive definite mass."""
    d = _diagonal_mass(mass)
    if d is not None:
        return 1.0 / d
    n = mass.shape[0]
    if n > _MAX_INVERSE_DIAGONAL_POINTS:
        raise MemoryBudgetError(
            f"the white-noise variance of unsmoothed data needs diag(A^-1) of a non-diagonal "
            f"{n} x {n} mass matrix; this is computed only up to {_MAX_INVERSE_DIAGONAL_POINTS} "
            "points. Use a lumped-mass basis (compute_eigenbasis(..., lumped=True)) or noise='iid'."
        )
    import scipy.sparse.linalg as spla

    lu = spla.splu(sp.csc_matrix(mass))
    out = np.empty(n)
    step = 256
    for start in range(0, n, step):
        stop = min(n, start + step)
        E = np.zeros((n, stop - start))
        E[np.arange(start, stop), np.arange(stop - start)] = 1.0
        X = lu.solve(E)
        out[start:stop] = X[np.arange(start, stop), np.arange(stop - start)]
    return out


# ------------------------------------------------------ variance of noise
def smoothed_noise_variance(basis, sigma, *, noise: str = "iid", noise_variance: float = 1.0):
    """Exact pointwise variance of heat-kernel smoothed noise, ``V[K_sigma * e](p)``.

    Parameters
    ----------
    basis : Eigenbasis
        The basis that smooths (``K_sigma * f = Psi exp(-sigma Lambda) Psi.T A f``).
        A complete basis gives the variance of exact smoothing; a truncated
        one that of truncated smoothing.
    sigma : float or sequence of float
        Bandwidth(s), diffusion time in length^2; ``0`` is allowed (the
        variance of the noise projected onto the basis).
    noise : {'iid', 'white'}
        ``'iid'``: independent values of variance ``noise_variance`` at the
        points (``Cov e = s^2 I``).  ``'white'``: discretised white noise of
        intensity ``noise_variance`` (``Cov e = s^2 A^-1``, so that the
        integral of ``e`` over a region ``R`` has variance ``s^2 |R|``); then
        the result equals ``s^2 heat_kernel_diagonal(basis, 2 sigma)``.
    noise_variance : float
        ``s^2`` (data units squared; for white noise, data units squared
        times the domain's measure unit).

    Returns
    -------
    ndarray, shape (n_points,) or (n_points, len(sigma))
        Variance in data units squared.

    Notes
    -----
    ``Cov(K_sigma * e) = s^2 Psi W G W Psi.T`` with ``W = exp(-sigma Lambda)``
    and ``G = Psi.T A^2 Psi`` (iid) or ``I`` (white); the diagonal is
    accumulated in row blocks, ``O(n k^2)`` time and ``O(n k)`` memory.
    """
    basis = check_basis(basis)
    noise = _check_noise(noise)
    s2 = _check_noise_variance(noise_variance)
    sigmas, scalar = check_sigmas(sigma, allow_zero=True)
    t0 = time.perf_counter()
    G, scale = _noise_gram(basis, noise)
    out = np.empty((basis.n_points, sigmas.size))
    for i, s in enumerate(sigmas):
        out[:, i] = s2 * _variance_of(basis, np.exp(-s * basis.eigenvalues), G, scale)
    logger.info(
        "variance of smoothed %s noise: %d points, %d modes, %d sigma(s), %.3f s",
        noise,
        basis.n_points,
        basis.n_eigs,
        sigmas.size,
        time.perf_counter() - t0,
    )
    return out[:, 0] if scalar else out


def variance_reduction_ratio(basis, sigma, *, noise: str = "iid"):
    """Pointwise ratio ``V[K_sigma * e](p) / V[e](p)`` (dimensionless).

    ``V[e](p)`` is ``s^2`` for i.i.d. noise and ``s^2 (A^-1)_pp`` for white
    noise (``s^2 / a_p`` with a diagonal mass), so the ratio does not depend
    on ``s^2``.  Values below 1 are a variance reduction (Theorem 5.1).  On a
    Dirichlet basis ``A^-1`` is that of the unknowns (the boundary points
    eliminated), and the ratio is 0 at the eliminated points: the smoothed
    field is 0 there.

    Parameters
    ----------
    basis : Eigenbasis
    sigma : float or sequence of float
    noise : {'iid', 'white'}

    Returns
    -------
    ndarray, shape (n_points,) or (n_points, len(sigma))
    """
    var = smoothed_noise_variance(basis, sigma, noise=noise)
    if _check_noise(noise) == "iid":
        return var
    inv = _inverse_mass_diagonal(basis.mass)
    return var / (inv if var.ndim == 1 else inv[:, None])


#: an estimated FWHM below this many neighbour distances is not resolved by the grid (at 1, the
#: neighbour correlation of a Gaussian autocorrelation is 1/4; white noise gives about 0)
UNRESOLVED_FWHM = 1.0


@dataclass(frozen=True)
class Smoothness:
    """Effective smoothness of heat-kernel smoothed noise.

    Attributes
    ----------
    fwhm : ndarray, shape (d,) or (1,)
        Effective full width at half maximum per image axis (voxel domains)
        or one isotropic value (surfaces and graphs with coordinates), in
        length units.
    fwhm_mean : float
        Geometric mean of ``fwhm``.
    resels : float
        Number of resolution elements ``measure / prod(fwhm)`` (voxel
        domains) or ``measure / fwhm_mean^dim``.
    roughness : ndarray, shape like ``fwhm``
        ``lambda = Var(du/dx) / Var(u)`` (1 / length^2); ``fwhm =
        sqrt(4 ln 2 / lambda)``.
    nominal_fwhm : float
        The kernel's flat-space FWHM ``4 sqrt(sigma ln 2)`` for comparison.
    n_edges : int
        Number of neighbour pairs used.
    n_points : int or None
        Number of points the pairs were drawn from (the domain's, or those
        in ``where``).
    spacing : ndarray, shape like ``fwhm``, or None
        Root-mean-square distance of the neighbour pairs (per axis: the voxel
        size; on a mesh the edge length): an FWHM below it is not resolved
        (:attr:`resolved`).
    """

    fwhm: np.ndarray
    fwhm_mean: float
    resels: float
    roughness: np.ndarray
    nominal_fwhm: float
    n_edges: int
    n_points: int | None = None
    spacing: np.ndarray | None = None

    @property
    def resolved(self) -> np.ndarray:
        """Per axis: whether the FWHM is at least :data:`UNRESOLVED_FWHM` neighbour distances.

        Below one voxel (neighbour correlation under 1/4: white noise gives
        about 0) the grid does not resolve the smoothness and the estimate
        means little.
        """
        if self.spacing is None:
            return np.ones(self.fwhm.shape, bool)
        return np.asarray(self.fwhm >= UNRESOLVED_FWHM * self.spacing)


def _domain_edges(domain, where):
    """Neighbour pairs ``(p, q, axis)`` and the number of axes (the domain's own, see
    :meth:`hksmooth.Domain.neighbour_pairs`), restricted to ``where``."""
    if domain.dim is None and domain.points.shape[1] == 0:
        raise InputDataError("effective smoothness needs point coordinates; this graph domain has none")
    p, q, ax, n_axes = domain.neighbour_pairs()
    if where is not None:
        keep = where[p] & where[q]
        p, q, ax = p[keep], q[keep], ax[keep]
    return p, q, ax, n_axes


def effective_smoothness(basis, sigma, *, noise: str = "white", where=None, residuals=None) -> Smoothness:
    """Effective FWHM and resel count of smoothed noise: exact, or estimated from residuals.

    For each pair of neighbouring points ``p, q`` at distance ``d`` the
    correlation ``rho`` of the smoothed noise gives the roughness
    ``lambda = -2 ln(rho) / d^2`` (exact for a Gaussian autocorrelation, where
    ``rho = exp(-lambda d^2 / 2)``), and ``FWHM = sqrt(4 ln 2 / lambda)`` per
    axis (Worsley's definition).  For the flat-space heat kernel this equals
    ``4 sqrt(sigma ln 2)``.

    * Without ``residuals`` the correlation of every pair is computed exactly
      from the basis (the covariance of smoothed ``noise``) and ``lambda`` is
      averaged over the pairs of each axis.
    * With ``residuals`` (fields that are noise only: the residuals of a fit,
      or smoothed simulated noise) it is estimated from them, pooled over the
      pairs of each axis and the fields, ``rho = sum r_p r_q /
      sqrt(sum r_p^2 sum r_q^2)``, with ``d^2`` the mean squared pair
      distance (the estimator of Forman et al. and Kiebel et al.; AFNI's
      ``3dFWHMx`` classic formula ``rho = 1 - Var(r_p - r_q) / (2 Var r)``
      for stationary fields).  No eigenbasis is needed: ``basis`` may be the
      :class:`~hksmooth.Domain`.  Its sampling error falls like one over the
      square root of the number of resels times fields.

    Parameters
    ----------
    basis : Eigenbasis or Domain
        The basis that smooths (its ``domain`` must be set: voxel domain,
        surface, or graph with points); with ``residuals``, a Domain will do.
    sigma : float or None
        Bandwidth (length^2), ``> 0``: the smoothing whose noise is measured
        (exact) or the nominal bandwidth to compare with (``residuals``;
        ``None`` leaves ``nominal_fwhm`` NaN).
    noise : {'white', 'iid'}
        Noise model of the exact computation (ignored with ``residuals``).
    where : array_like of bool, shape (n_points,), optional
        Use only pairs of points that are both in ``where`` (for example the
        interior, away from boundary effects).
    residuals : array_like, shape (n_points, m), optional
        ``m >= 1`` noise fields at the domain's points (data units; their
        scale does not matter), mean zero by assumption (see
        :func:`smoothness_residuals` for data that are not:
        :func:`estimate_smoothness`).

    Returns
    -------
    Smoothness
    """
    if residuals is not None:
        domain = basis if isinstance(basis, Domain) else check_basis(basis).domain
        if domain is None:
            raise InputDataError("the basis has no domain; pass the Domain the residuals live on")
        nominal_sigma = None if sigma is None else check_sigma(sigma, what="effective_smoothness")
    else:
        basis = check_basis(basis)
        noise = _check_noise(noise)
        nominal_sigma = check_sigma(sigma, what="effective_smoothness")
        domain = basis.domain
        if domain is None:
            raise InputDataError("the basis has no domain; compute it with compute_eigenbasis(domain, ...)")
    if where is not None:
        where = np.asarray(where, dtype=bool)
        if where.shape != (domain.n_points,):
            raise InputDataError(f"where must have shape ({domain.n_points},), got {where.shape}")
    p, q, ax, n_axes = _domain_edges(domain, where)
    if p.size == 0:
        raise InputDataError("no pair of neighbouring points to estimate the smoothness from")
    dist2 = np.sum((domain.points[p] - domain.points[q]) ** 2, axis=1)
    if residuals is not None:
        R = check_values(residuals, domain.n_points)
        if R.ndim != 2 or R.shape[1] < 1:
            raise InputDataError(f"residuals must have shape ({domain.n_points}, m) with m >= 1 fields, got {R.shape}")
        roughness = _pooled_roughness(R, p, q, ax, n_axes, dist2)
        source = f"{R.shape[1]} residual fields"
    else:
        roughness = _exact_roughness(basis, nominal_sigma, noise, p, q, ax, n_axes, dist2)
        source = "the exact covariance"
    with np.errstate(divide="ignore"):
        fwhm = np.sqrt(4.0 * math.log(2.0) / roughness)
    fwhm_mean = float(np.exp(np.mean(np.log(fwhm))))
    dim = domain.dim if domain.dim is not None else 1
    resels = float(domain.measure / (np.prod(fwhm) if n_axes > 1 else fwhm_mean**dim))
    nominal = math.nan if nominal_sigma is None else 4.0 * math.sqrt(nominal_sigma * math.log(2.0))
    logger.info(
        "effective smoothness from %s: FWHM %s%s, %.4g resels from %d pairs",
        source,
        np.array2string(fwhm, precision=4),
        "" if nominal_sigma is None else f" (nominal {nominal:.4g})",
        resels,
        p.size,
    )
    spacing = np.array([math.sqrt(float(dist2[ax == a].mean())) if np.any(ax == a) else math.nan
                        for a in range(n_axes)])
    return Smoothness(
        fwhm=fwhm,
        fwhm_mean=fwhm_mean,
        resels=resels,
        roughness=roughness,
        nominal_fwhm=nominal,
        n_edges=int(p.size),
        n_points=int(domain.n_points if where is None else np.count_nonzero(where)),
        spacing=spacing if n_axes > 1 else spacing[:1],
    )


def _warn_unresolved(sm: Smoothness):
    """Warn when an estimated FWHM is below the distance of the neighbours it was estimated from."""
    low = np.flatnonzero(~sm.resolved)
    if not low.size:
        return
    per_axis = sm.fwhm.size > 1
    unit = "voxel size" if per_axis else "mean edge length"
    where = ", ".join(
        (f"axis {'ijk'[a]}: {sm.fwhm[a]:.3g} < {sm.spacing[a]:.3g}" if per_axis
         else f"{sm.fwhm[a]:.3g} < {sm.spacing[a]:.3g}") for a in low
    )
    logger.warning(
        "the estimated smoothness is below the %s (%s): neighbouring %s are nearly uncorrelated, as in white "
        "noise, and a FWHM below the %s is not resolved by the grid; the estimate is not meaningful",
        unit, where, "voxels" if per_axis else "vertices", unit,
    )


def _exact_roughness(basis, sigma, noise, p, q, ax, n_axes, dist2):
    """Per-axis mean of ``-2 ln(rho_pq) / d^2`` with the exact correlations of smoothed noise."""
    w = np.exp(-sigma * basis.eigenvalues)
    G, scale = _noise_gram(basis, noise)
    B = basis.eigenfunctions * w
    BG = B * scale if G is None else B @ G
    var = np.einsum("ij,ij->i", BG, B)
    rho = np.empty(p.size)
    for rows in _row_blocks(p.size, 2 * basis.n_eigs):
        rho[rows] = np.einsum("ij,ij->i", BG[p[rows]], B[q[rows]])
    rho /= np.sqrt(var[p] * var[q])
    rho = np.clip(rho, 1e-300, 1.0)
    lam_edge = -2.0 * np.log(rho) / dist2
    return np.array([lam_edge[ax == a].mean() if np.any(ax == a) else np.nan for a in range(n_axes)])


def _pooled_roughness(R, p, q, ax, n_axes, dist2):
    """Per-axis ``-2 ln(rho) / mean(d^2)`` with ``rho`` pooled over the pairs of the axis and the fields."""
    cross = np.zeros(p.size)
    sp_ = np.zeros(p.size)
    sq_ = np.zeros(p.size)
    for rows in _row_blocks(p.size, 3 * R.shape[1]):
        Rp, Rq = R[p[rows]], R[q[rows]]
        cross[rows] = np.einsum("ij,ij->i", Rp, Rq)
        sp_[rows] = np.einsum("ij,ij->i", Rp, Rp)
        sq_[rows] = np.einsum("ij,ij->i", Rq, Rq)
    out = np.full(n_axes, np.nan)
    for a in range(n_axes):
        on = ax == a
        if not np.any(on):
            continue
        denom = math.sqrt(float(sp_[on].sum()) * float(sq_[on].sum()))
        if denom == 0:
            raise InputDataError("the residuals are zero on every pair of neighbouring points")
        rho = min(max(float(cross[on].sum()) / denom, 1e-300), 1.0)
        # rho = 1 (fields constant on the pairs, as after a huge sigma): roughness 0, FWHM inf (never -0.0: NaN)
        out[a] = -2.0 * math.log(rho) / float(dist2[on].mean()) if rho < 1.0 else 0.0
    return out




def smoothness_residuals(values, *, point_masses=None, detrend: str = "mean") -> np.ndarray:
    """Noise fields of data for a smoothness estimate (as AFNI ``3dFWHMx`` forms them).

    Parameters
    ----------
    values : array_like, shape (n_points,) or (n_points, m)
        Data at the points of a domain: one field, or ``m`` fields (the
        volumes of a series, subjects, ...).
    point_masses : array_like, shape (n_points,), optional
        The domain's point masses (voxel volumes, vertex areas), used for the
        spatial mean of a single field (default: equal masses).
    detrend : {'mean', 'linear'}
        With ``m >= 2`` fields: remove each point's mean over the fields
        (``'mean'``), or its least-squares line in the field index
        (``'linear'``, like ``3dFWHMx -detrend 1``; needs ``m >= 3``).  With
        one field the mass-weighted mean over the domain is removed
        (``detrend`` must be ``'mean'``).

    Returns
    -------
    ndarray, shape (n_points, m)
        Float64 residuals.
    """
    if detrend not in DETREND_MODES:
        raise InputDataError(f"detrend must be one of {DETREND_MODES}, got {detrend!r}")
    v = np.asarray(values, dtype=float)
    if v.ndim == 1:
        v = v[:, None]
    if v.ndim != 2 or v.shape[0] == 0 or v.shape[1] == 0:
        raise InputDataError(f"values must have shape (n_points,) or (n_points, m), got {np.shape(values)}")
    if not np.all(np.isfinite(v)):
        raise InputDataError("values hold NaN or Inf; smoothness can be estimated from finite data only")
    m = v.shape[1]
    if m == 1:
        if detrend != "mean":
            raise InputDataError("a linear trend needs a series of at least 3 fields; one field has only its mean")
        w = np.ones(v.shape[0]) if point_masses is None else np.asarray(point_masses, dtype=float)
        return v - float(w @ v[:, 0]) / float(w.sum())
    if detrend == "mean":
        return v - v.mean(axis=1, keepdims=True)
    if m < 3:
        raise InputDataError(f"a linear trend needs at least 3 fields, got {m}")
    t = np.arange(m, dtype=float)
    X = np.column_stack([np.ones(m), t - t.mean()])
    coef, *_ = np.linalg.lstsq(X, v.T, rcond=None)
    return v - (X @ coef).T


def estimate_smoothness(domain, values, *, detrend: str = "mean", where=None, warn: bool = True) -> Smoothness:
    """Smoothness (FWHM) of data on a domain, from their spatial autocorrelation.

    The residuals of :func:`smoothness_residuals` (each point's mean or
    linear trend over the fields removed; for one field, the domain's mean)
    go to :func:`effective_smoothness` with ``residuals=``: per-axis FWHM on
    voxel domains, one isotropic FWHM on surfaces and meshes.

    Parameters
    ----------
    domain : Domain
        Where the values live (voxel graph, surface, tet mesh, graph with points).
    values : array_like, shape (n_points,) or (n_points, m)
        One field or ``m`` fields (data units).
    detrend : {'mean', 'linear'}
        See :func:`smoothness_residuals`.
    where : array_like of bool, shape (n_points,), optional
        Use only neighbour pairs inside ``where``.
    warn : bool
        Log a warning when the FWHM is below the neighbour distance on some
        axis (:attr:`Smoothness.resolved`: data with no spatial correlation,
        such as raw white noise, where the number means little).

    Returns
    -------
    Smoothness
        ``nominal_fwhm`` is NaN (no bandwidth is assumed).
    """
    if not isinstance(domain, Domain):
        raise InputDataError(f"domain must be a hksmooth.Domain, got {type(domain).__name__}")
    f = check_values(values, domain.n_points)
    R = smoothness_residuals(f, point_masses=domain.point_masses, detrend=detrend)
    # residuals at the rounding level of the data are zero: constant data (or an exact trend) have no
    # smoothness, and rounding noise would give an arbitrary or NaN estimate
    scale = float(np.abs(f).max()) if f.size else 0.0
    if not np.any(np.abs(R) > 256.0 * np.finfo(float).eps * scale):
        what = "constant" if detrend == "mean" else "constant or linear in the fields"
        raise InputDataError(
            f"the data are {what} (their residuals are zero to rounding): their smoothness is undefined; give "
            "data with noise (residuals of a model)"
        )
    sm = effective_smoothness(domain, None, residuals=R, where=where)
    if warn:
        _warn_unresolved(sm)
    return sm


# ------------------------------------------------------------- filtration
@dataclass(frozen=True)
class Filtration:
    """The sets ``B_sigma(h) = {p : V[K_sigma * Y](p) <= h}``.

    Attributes
    ----------
    sigmas : ndarray, shape (s,)
        Ascending bandwidths (length^2).
    thresholds : ndarray, shape (h,)
        Ascending variance thresholds (data units squared).
    masks : ndarray of bool, shape (h, s, n_points)
        ``masks[i, j]`` is ``B_{sigmas[j]}(thresholds[i])``.
    variance : ndarray, shape (s, n_points)
        ``V[K_sigma * Y]`` for every sigma.
    """

    sigmas: np.ndarray
    thresholds: np.ndarray
    masks: np.ndarray
    variance: np.ndarray

    def is_nested(self) -> bool:
        """Whether ``B_sigma`` grows with ``sigma`` for every threshold."""
        m = self.masks
        return bool(np.all(m[:, :-1] <= m[:, 1:]))

    def sizes(self) -> np.ndarray:
        """Number of points of every set, ``(h, s)`` int."""
        return self.masks.sum(axis=-1)


def variance_filtration(basis, sigmas, thresholds, *, noise: str = "iid", noise_variance: float = 1.0) -> Filtration:
    """Nested sets of points whose smoothed-noise variance is below thresholds.

    By Theorem 5.1 the variance ``V[K_sigma * Y](p)`` of the smoothed data
    (``Y = mu + e``) is non-increasing in ``sigma``, so for every threshold
    ``h`` the sets ``B_sigma = {p : V[K_sigma * Y](p) <= h}`` form a
    filtration ``B_sigma1 ⊆ B_sigma2`` for ``sigma1 <= sigma2``
    (Theorems 5.3 and 5.4).  This holds for white noise on every domain and
    for i.i.d. noise on voxel and graph domains (uniform mass); otherwise a
    warning is logged when the computed sets are not nested.

    Parameters
    ----------
    basis : Eigenbasis
    sigmas : sequence of float
        Bandwidths (length^2, ``>= 0``); sorted ascending in the result.
    thresholds : float or sequence of float
        Variance thresholds ``h`` (data units squared).
    noise, noise_variance
        As in :func:`smoothed_noise_variance`.

    Returns
    -------
    Filtration
    """
    s, _ = check_sigmas(sigmas, allow_zero=True)
    s = np.unique(s)
    h = np.atleast_1d(np.asarray(thresholds, dtype=float))
    if h.ndim != 1 or h.size == 0 or not np.all(np.isfinite(h)):
        raise InputDataError("thresholds must be a finite number or a non-empty 1-D sequence")
    h = np.sort(h)
    var = smoothed_noise_variance(basis, s, noise=noise, noise_variance=noise_variance)  # (n, s)
    var = np.ascontiguousarray(var.T)  # (s, n)
    masks = var[None, :, :] <= h[:, None, None]
    filt = Filtration(sigmas=s, thresholds=h, masks=masks, variance=var)
    if not filt.is_nested():
        logger.warning(
            "the variance sets are not nested in sigma: V[K_sigma * e] is not monotone for %s noise "
            "with this mass matrix (Theorem 5.1 needs white noise or a uniform mass)",
            noise,
        )
    return filt
