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
    "fwhm_to_sigma",
    "sigma_to_fwhm",
    "heat_kernel",
    "heat_kernel_diagonal",
    "heat_trace",
]


def fwhm_to_sigma(fwhm):
    """Diffusion time ``sigma = FWHM^2 / (16 ln 2)`` for a full width at half maximum.

    Parameters
    ----------
    fwhm : float or array_like
        Full width at half maximum (length units).

    Returns
    -------
    float or ndarray
        ``sigma`` in length^2.
    """
    f = np.asarray(fwhm, dtype=float)
    if np.any(~np.isfinite(f)) or np.any(f <= 0):
        raise InputDataError(f"fwhm must be positive and finite, got {fwhm!r}")
    out = f**2 / (16.0 * math.log(2.0))
    return float(out) if out.ndim == 0 else out


def sigma_to_fwhm(sigma):
    """Full width at half maximum ``4 sqrt(sigma ln 2)`` of the heat kernel at ``sigma``."""
    s = np.asarray(sigma, dtype=float)
    if np.any(~np.isfinite(s)) or np.any(s <= 0):
        raise InputDataError(f"sigma must be positive and finite, got {sigma!r}")
    out = 4.0 * np.sqrt(s * math.log(2.0))
    return float(out) if out.ndim == 0 else out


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
