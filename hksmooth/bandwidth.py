"""Bandwidths: diffusion time from ``sigma`` or ``fwhm`` (one or several), anisotropic FWHMs.

``sigma`` is diffusion time in the units of the coordinates squared (mm^2);
in flat space the heat kernel is a Gaussian of per-axis variance ``2 sigma``,
so ``FWHM = 4 sqrt(sigma ln 2)`` (:func:`hksmooth.fwhm_to_sigma`).  Every
entry point that takes a bandwidth (images, surfaces, CIFTI, the CLI)
resolves it here.

A FWHM means the effective smoothness (``fwhm_convention='effective'``):
what a Gaussian of that FWHM gives in the flat interior, as the lag-1
estimator (:func:`hksmooth.estimate_fwhm`) measures it on smoothed white
noise.  On a voxel grid that is not the continuum law: the domain maps it to
a diffusion time per axis (:meth:`hksmooth.Domain.bandwidth`, a
:class:`Bandwidth`), and :func:`domain_bandwidth` gives the domain to smooth
on with it (a voxel graph with the per-axis conductivity the calibration
needs on anisotropic voxels).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputDataError
from .heat import check_fwhm_range, fwhm_to_sigma
from .validation import check_fwhm_convention, check_sigma, check_sigmas

__all__ = ["resolve_sigma", "resolve_bandwidths", "resolve_fwhm_xyz", "check_bandwidth", "Bandwidth",
           "per_axis_diffusion", "domain_bandwidth", "check_fwhm_per_axis", "check_bandwidths"]

#: conductivities within this of 1 on every axis are the plain Laplacian (no conductivity)
ISOTROPIC_RTOL = 1e-9


@dataclass(frozen=True)
class Bandwidth:
    """One bandwidth on one domain: what was asked for, and the diffusion that gives it.

    Attributes
    ----------
    sigma : float
        Diffusion time (length^2); with a conductivity the geometric mean of
        ``sigma_xyz``.
    sigma_xyz : tuple of float
        Diffusion time per image axis, ``k_a sigma`` (one value on domains
        without axes: meshes and graphs).
    conductivity : tuple of float or None
        Diagonal conductivity ``k_a = sigma_a / sigma`` (product 1) the domain
        needs, or None (the plain Laplacian).
    fwhm : tuple of float or None
        The FWHM asked for, per axis (None: ``sigma`` was given).
    convention : str or None
        What ``fwhm`` meant: ``'effective'`` or ``'continuum'`` (see
        :data:`hksmooth.validation.FWHM_CONVENTIONS`); None when ``sigma``
        was given.
    fwhm_effective : tuple of float or None
        The effective FWHM per axis of this diffusion in the flat interior of
        the domain's grid (the lag-1 estimate of smoothed white noise on the
        infinite lattice, :func:`hksmooth.fem.lattice.lattice_fwhm`); None
        on domains without a grid (meshes: see the README for their gap).
    """

    sigma: float
    sigma_xyz: tuple
    conductivity: tuple | None = None
    fwhm: tuple | None = None
    convention: str | None = None
    fwhm_effective: tuple | None = None

    def as_dict(self) -> dict:
        """Plain JSON-ready values (the provenance of an output)."""
        return {
            "sigma": float(self.sigma),
            "sigma_xyz": [float(v) for v in self.sigma_xyz],
            "conductivity": None if self.conductivity is None else [float(v) for v in self.conductivity],
            "fwhm_requested": None if self.fwhm is None else [float(v) for v in self.fwhm],
            "fwhm_convention": self.convention,
            "fwhm_effective": None if self.fwhm_effective is None else [float(v) for v in self.fwhm_effective],
        }

    def describe(self, *, digits: int = 4, short: bool = False, sigma: bool = True) -> str:
        """Short text for the NIfTI ``descrip``: ``fwhm=6 effective sigma=3.844`` (per axis when they differ).

        ``short`` writes the convention as ``eff`` / ``cont``, ``digits`` is
        the precision of the sigmas and ``sigma=False`` leaves them out (the
        caller fits the text into 80 bytes; :meth:`as_dict` has everything).
        """
        def num(values, n):
            values = [float(v) for v in values]
            if max(values) - min(values) <= 1e-9 * max(values):
                return f"{values[0]:.{n}g}"
            return "x".join(f"{v:.{n}g}" for v in values)

        if self.fwhm is None:
            return f"sigma={num(self.sigma_xyz, 6)}"
        word = {"effective": "eff", "continuum": "cont"}.get(self.convention, self.convention) if short else \
            self.convention
        text = f"fwhm={num(self.fwhm, 4)} {word}"
        return f"{text} sigma={num(self.sigma_xyz, digits)}" if sigma else text


def per_axis_diffusion(sigma_xyz):
    """``(sigma, conductivity)`` of per-axis diffusion times: their geometric mean and ``k_a = sigma_a / sigma``.

    The conductivity is None when every ``k_a`` is within
    :data:`ISOTROPIC_RTOL` of 1 (then ``sigma`` is their mean).
    """
    s = np.asarray(sigma_xyz, dtype=float).ravel()
    sigma = float(np.exp(np.mean(np.log(s))))
    k = s / sigma
    if np.all(np.abs(k - 1.0) <= ISOTROPIC_RTOL):
        return float(s.mean()), None
    return sigma, tuple(float(v) for v in k)


def domain_bandwidth(domain, *, sigma=None, fwhm=None, convention: str = "effective"):
    """The domain to smooth on and the :class:`Bandwidth` of ``sigma`` or ``fwhm`` on it.

    ``fwhm`` is one number or one per image axis (voxel domains).  The
    domain is ``domain`` itself, or (a voxel graph whose calibration needs a
    per-axis conductivity: anisotropic voxels or FWHMs) the same graph with
    that conductivity (:meth:`hksmooth.Domain.with_conductivity`).

    Returns
    -------
    domain : Domain
    bandwidth : Bandwidth
    """
    bw = domain.bandwidth(sigma=sigma, fwhm=fwhm, convention=check_fwhm_convention(convention))
    if bw.conductivity != getattr(domain, "conductivity", None):
        domain = domain.with_conductivity(bw.conductivity)
    return domain, bw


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
    f = check_fwhm_per_axis(fwhm_xyz, ndim)
    per_axis = np.asarray(fwhm_to_sigma(f), dtype=float)
    sigma = float(np.exp(np.mean(np.log(per_axis))))
    return sigma, tuple(float(v) for v in per_axis / sigma)


def check_fwhm_per_axis(fwhm_xyz, ndim: int) -> np.ndarray:
    """``fwhm_xyz`` as ``ndim`` positive finite numbers."""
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
    check_fwhm_range(f, "fwhm_xyz")
    return f


def check_bandwidth(sigma, fwhm, fwhm_xyz, to_fwhm):
    """Exactly one of ``sigma``, ``fwhm``, ``fwhm_xyz``, ``to_fwhm``."""
    given = [name for name, v in (("sigma", sigma), ("fwhm", fwhm), ("fwhm_xyz", fwhm_xyz), ("to_fwhm", to_fwhm))
             if v is not None]
    if not given:
        raise InputDataError("give the bandwidth as sigma, fwhm, fwhm_xyz or to_fwhm")
    if len(given) > 1:
        raise InputDataError(f"give one bandwidth, not {' and '.join(given)}")


def check_bandwidths(sigma=None, fwhm=None):
    """Exactly one of ``sigma`` or ``fwhm``, one or several, validated (positive, finite, distinct).

    Returns
    -------
    name : {'sigma', 'fwhm'}
    values : tuple of float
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
    if name == "fwhm":
        check_fwhm_range(values)
    unique, counts = np.unique(values, return_counts=True)
    if np.any(counts > 1):
        raise InputDataError(f"{name} {unique[counts > 1][0]:g} is given more than once; give distinct bandwidths")
    return name, tuple(float(v) for v in values), scalar


def resolve_bandwidths(sigma=None, fwhm=None):
    """The diffusion times from exactly one of ``sigma`` or ``fwhm``, one or several (continuum law).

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
    name, values, scalar = check_bandwidths(sigma, fwhm)
    sigmas = values if name == "sigma" else np.asarray(fwhm_to_sigma(np.array(values)), dtype=float)
    return tuple(float(v) for v in sigmas), scalar
