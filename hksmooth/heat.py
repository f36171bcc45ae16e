"""Heat kernel quantities from an eigenbasis, and bandwidth conversions.

``K_sigma(p, q) = sum_j exp(-sigma lambda_j) psi_j(p) psi_j(q)``.  The kernel
is a density with respect to the domain's measure: smoothing is
``(K_sigma * f)(p) = sum_q K_sigma(p, q) A f (q)``.

``sigma`` is diffusion time (length^2).  In flat space the kernel is a
Gaussian of per-axis variance ``2 sigma``, so ``FWHM = 4 sqrt(sigma ln 2)``.
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InputDataError
from .validation import check_sigmas

__all__ = [
    "FWHM_RANGE",
    "check_fwhm_range",
    "fwhm_to_sigma",
    "sigma_to_fwhm",
    "heat_kernel",
    "heat_kernel_diagonal",
    "heat_trace",
]


#: the FWHMs (length units) whose diffusion time ``FWHM^2 / (16 ln 2)`` is a finite, positive, normal
#: float64: outside it the square overflows to inf or underflows to 0
FWHM_RANGE = (1e-150, 1e150)


def check_fwhm_range(fwhm, name: str = "fwhm") -> None:
    """Refuse FWHMs outside :data:`FWHM_RANGE` (their square, a diffusion time, overflows or vanishes)."""
    f = np.asarray(fwhm, dtype=float)
    lo, hi = FWHM_RANGE
    outside = (f < lo) | (f > hi)
    if np.any(outside):
        raise InputDataError(
            f"{name} {float(f[outside].flat[0]):g} is out of range: give an FWHM between {lo:g} and {hi:g} (length "
            "units), whose diffusion time FWHM^2 / (16 ln 2) is a finite positive number"
        )


def fwhm_to_sigma(fwhm, *, spacing=None, connectivity: int = 6, convention: str = "effective"):
    """Diffusion time for a full width at half maximum: the continuum law, or calibrated to a voxel grid.

    Without ``spacing`` (flat space, or any domain without a lattice):
    ``sigma = FWHM^2 / (16 ln 2)``, the heat kernel being a Gaussian of
    per-axis variance ``2 sigma``.

    With ``spacing`` and ``convention='effective'`` (what ``smooth_image(fwhm=)``
    and ``hksmooth --fwhm`` use): the diffusion times whose heat kernel on
    that grid (a voxel stencil of ``connectivity`` neighbours) has the
    effective FWHM ``fwhm`` along every axis in the flat interior, the
    smoothness that the lag-1 estimator of AFNI's classic ``3dFWHMx``
    (:func:`hksmooth.estimate_fwhm`) measures on smoothed white noise, and
    that a Gaussian of FWHM ``fwhm`` gives (see :mod:`hksmooth.fem.lattice`).
    On a coarse grid (2-3 voxels per FWHM) they exceed the continuum law:
    the lattice kernel is more peaked than a Gaussian.  They tend to it as
    the spacing shrinks.  ``convention='continuum'`` is the continuum law on
    every grid (hksmooth's mapping before the calibration).

    Parameters
    ----------
    fwhm : float or array_like
        Full width at half maximum (length units).  With a per-axis
        ``spacing``: one value, or one per axis.
    spacing : float or sequence of float, optional
        Voxel size: one number (isotropic voxels, 3D; 2D for connectivity 4
        or 8) or one per axis.
    connectivity : int
        Voxel neighbours of the grid (3D: 6, 18, 26; 2D: 4, 8).
    convention : {'effective', 'continuum'}

    Returns
    -------
    float or ndarray
        ``sigma`` in length^2: like ``fwhm`` without ``spacing`` or with one
        number; with a per-axis ``spacing`` the diffusion time per axis,
        shape ``(d,)``.
    """
    from .validation import check_fwhm_convention

    convention = check_fwhm_convention(convention)
    f = np.asarray(fwhm, dtype=float)
    if np.any(~np.isfinite(f)) or np.any(f <= 0):
        raise InputDataError(f"fwhm must be positive and finite, got {fwhm!r}")
    check_fwhm_range(f)
    if spacing is None or convention == "continuum":
        out = f**2 / (16.0 * math.log(2.0))
        if spacing is not None and np.ndim(spacing) == 1:
            out = np.broadcast_to(out, np.shape(spacing)).astype(float)
        return float(out) if out.ndim == 0 else out
    from .fem.lattice import calibrate_diffusion

    h, isotropic = _grid_spacing(spacing, connectivity)
    if isotropic:
        flat = np.array([calibrate_diffusion(np.full(h.size, v), h, connectivity)[0] for v in f.ravel()])
        return float(flat[0]) if f.ndim == 0 else flat.reshape(f.shape)
    if f.size not in (1, h.size):
        raise InputDataError(f"fwhm has {f.size} values for a grid of {h.size} axes; give one, or one per axis")
    return calibrate_diffusion(np.broadcast_to(f.ravel(), h.shape), h, connectivity)


def sigma_to_fwhm(sigma, *, spacing=None, connectivity: int = 6):
    """Full width at half maximum of the heat kernel at ``sigma``: continuum, or effective on a voxel grid.

    Without ``spacing``: ``4 sqrt(sigma ln 2)``.  With ``spacing`` (one
    number, or one per axis): the effective FWHM per axis of the lattice
    heat kernel in the flat interior, as the lag-1 estimator measures it
    (the inverse of :func:`fwhm_to_sigma` with ``convention='effective'``);
    a float for one number, else shape ``(d,)``.
    """
    s = np.asarray(sigma, dtype=float)
    if np.any(~np.isfinite(s)) or np.any(s <= 0):
        raise InputDataError(f"sigma must be positive and finite, got {sigma!r}")
    if spacing is None:
        out = 4.0 * np.sqrt(s * math.log(2.0))
        return float(out) if out.ndim == 0 else out
    from .fem.lattice import lattice_fwhm
    from .fem.stencil import voxel_stencil

    h, isotropic = _grid_spacing(spacing, connectivity)
    stencil = voxel_stencil(h, connectivity)
    if isotropic:
        flat = np.array([lattice_fwhm(stencil, v, h)[0] for v in s.ravel()])
        return float(flat[0]) if s.ndim == 0 else flat.reshape(s.shape)
    if s.ndim != 0:
        raise InputDataError("sigma_to_fwhm with a per-axis spacing takes one sigma")
    return lattice_fwhm(stencil, float(s), h)


def _grid_spacing(spacing, connectivity):
    """``(spacing per axis, isotropic given as one number)``; the dimension of one number from the connectivity."""
    h = np.asarray(spacing, dtype=float)
    if h.ndim == 0:
        h = np.full(2 if connectivity in (4, 8) else 3, float(h))
        isotropic = True
    else:
        h = h.ravel()
        isotropic = False
    if h.size not in (2, 3) or not np.all(np.isfinite(h)) or np.any(h <= 0):
        raise InputDataError(f"spacing must be one positive number or 2 or 3 (one per axis), got {spacing!r}")
    return h, isotropic


def _weights(basis, sigma, allow_zero=True):
    sigmas, scalar = check_sigmas(sigma, allow_zero=allow_zero)
    w = np.exp(-np.outer(basis.eigenvalues, sigmas))  # (k, s)
    return w, scalar


def heat_kernel(basis, sigma, rows=None):
    """Heat kernel rows ``K_sigma(p, .)`` for points ``p`` in ``rows``.

    Parameters
    ----------
    basis : Eigenbasis
    sigma : float
    rows : int or array_like of int, optional
        Point indices; default all points (an ``(n, n)`` dense array: only
        for small domains).

    Returns
    -------
    ndarray, shape (len(rows), n_points) (or (n_points,) for an int row)
        Kernel density with respect to the domain's measure.
    """
    sigma_arr, scalar = check_sigmas(sigma, allow_zero=True)
    if not scalar:
        raise InputDataError("heat_kernel takes one sigma")
    Psi = basis.eigenfunctions
    single = rows is not None and np.ndim(rows) == 0
    if rows is None:
        sel = Psi
    else:
        idx = np.atleast_1d(np.asarray(rows))
        if not np.issubdtype(idx.dtype, np.integer):
            raise InputDataError("rows must be integer point indices")
        if idx.size and (idx.min() < -basis.n_points or idx.max() >= basis.n_points):
            raise InputDataError(f"rows must lie in [0, {basis.n_points - 1}]")
        sel = Psi[idx]
    w = np.exp(-basis.eigenvalues * sigma_arr[0])
    K = (sel * w) @ Psi.T
    return K[0] if single else K


def heat_kernel_diagonal(basis, sigma):
    """``K_sigma(p, p) = sum_j exp(-sigma lambda_j) psi_j(p)^2``.

    Returns shape ``(n_points,)`` for a scalar sigma, ``(n_points, s)`` for a
    sequence.
    """
    w, scalar = _weights(basis, sigma)
    d = (basis.eigenfunctions**2) @ w
    return d[:, 0] if scalar else d


def heat_trace(basis, sigma):
    """``Z(sigma) = sum_j exp(-sigma lambda_j)`` (the integral of the diagonal)."""
    w, scalar = _weights(basis, sigma)
    z = w.sum(axis=0)
    return float(z[0]) if scalar else z
