"""Bandwidths: diffusion time from ``sigma`` or ``fwhm`` (one or several), anisotropic FWHMs.

``sigma`` is diffusion time in the units of the coordinates squared (mm^2);
in flat space the heat kernel is a Gaussian of per-axis variance ``2 sigma``,
so ``FWHM = 4 sqrt(sigma ln 2)`` (:func:`hksmooth.fwhm_to_sigma`).  Every
entry point that takes a bandwidth (images, surfaces, CIFTI, the CLI)
resolves it here.
"""

from __future__ import annotations

import numpy as np

from .errors import InputDataError
from .heat import fwhm_to_sigma
from .validation import check_sigma, check_sigmas

__all__ = ["resolve_sigma", "resolve_bandwidths", "resolve_fwhm_xyz", "check_bandwidth"]


def resolve_sigma(sigma=None, fwhm=None) -> float:
    """The diffusion time from exactly one of ``sigma`` or ``fwhm``."""
    if sigma is None and fwhm is None:
        raise InputDataError("give the bandwidth as sigma or fwhm")
    if sigma is not None and fwhm is not None:
        raise InputDataError("give sigma or fwhm, not both")
    if fwhm is not None:
        check_sigmas(fwhm)  # same validity rules
        return float(fwhm_to_sigma(float(fwhm)))
    return check_sigma(sigma, what="this call")


def resolve_fwhm_xyz(fwhm_xyz, ndim: int):
    """Diffusion time and diagonal conductivity of an anisotropic FWHM per image axis.

    The heat equation ``du/dt = div(D grad u)`` with ``D = diag(k_1, ..., k_d)``
    has, in flat space, a Gaussian kernel of per-axis variance ``2 k_a sigma``,
    so an FWHM ``f_a`` along image axis ``a`` is the per-axis diffusion time
    ``sigma_a = f_a^2 / (16 ln 2)``.  The parametrisation: ``sigma`` is the
    geometric mean of the ``sigma_a`` (so ``sigma_to_fwhm(sigma)`` is the
    geometric mean of the FWHMs, AFNI's single number) and ``k_a = sigma_a /
    sigma`` (product 1); an isotropic ``f`` gives ``k_a = 1`` and the
    ``sigma`` of ``fwhm=f``.

    Parameters
    ----------
    fwhm_xyz : sequence of float, length ``ndim``
        FWHM along each image (voxel) axis ``i, j, k``, affine units (mm).
    ndim : int
        Spatial dimensions of the image (2 or 3).

    Returns
    -------
    sigma : float
        Diffusion time, length^2.
    conductivity : tuple of float
        ``(k_1, ..., k_d)``, dimensionless.
    """
    try:
        f = np.asarray(fwhm_xyz, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputDataError(f"fwhm_xyz must be {ndim} positive numbers, got {fwhm_xyz!r}") from None
    if f.size != ndim:
        raise InputDataError(
            f"fwhm_xyz has {f.size} values but the image is {ndim}D; give one FWHM per image axis ({ndim} values)"
        )
    if not np.all(np.isfinite(f)) or np.any(f <= 0):
        raise InputDataError(f"fwhm_xyz must be positive finite numbers, got {f.tolist()}")
    per_axis = np.asarray(fwhm_to_sigma(f), dtype=float)
    sigma = float(np.exp(np.mean(np.log(per_axis))))
    return sigma, tuple(float(v) for v in per_axis / sigma)


def check_bandwidth(sigma, fwhm, fwhm_xyz, to_fwhm):
    """Exactly one of ``sigma``, ``fwhm``, ``fwhm_xyz``, ``to_fwhm``."""
    given = [name for name, v in (("sigma", sigma), ("fwhm", fwhm), ("fwhm_xyz", fwhm_xyz), ("to_fwhm", to_fwhm))
             if v is not None]
    if not given:
        raise InputDataError("give the bandwidth as sigma, fwhm, fwhm_xyz or to_fwhm")
    if len(given) > 1:
        raise InputDataError(f"give one bandwidth, not {' and '.join(given)}")


def resolve_bandwidths(sigma=None, fwhm=None):
    """The diffusion times from exactly one of ``sigma`` or ``fwhm``, one or several.

    Parameters
    ----------
    sigma, fwhm : float or sequence of float
        Diffusion times (length^2) or full widths at half maximum (length),
        positive, finite and distinct.

    Returns
    -------
    sigmas : tuple of float
        In the order given.
    scalar : bool
        Whether one number (not a sequence) was given.
    """
    if sigma is None and fwhm is None:
        raise InputDataError("give the bandwidth as sigma or fwhm")
    if sigma is not None and fwhm is not None:
        raise InputDataError("give sigma or fwhm, not both")
    name = "sigma" if sigma is not None else "fwhm"
    values, scalar = check_sigmas(sigma if sigma is not None else fwhm, name=name)
    unique, counts = np.unique(values, return_counts=True)
    if np.any(counts > 1):
        raise InputDataError(f"{name} {unique[counts > 1][0]:g} is given more than once; give distinct bandwidths")
    sigmas = values if sigma is not None else np.asarray(fwhm_to_sigma(values), dtype=float)
    return tuple(float(v) for v in sigmas), scalar
