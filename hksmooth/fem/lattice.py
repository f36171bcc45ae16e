"""The heat kernel of a voxel stencil on the infinite lattice: the smoothness it gives, and its inverse.

A voxel stencil (:func:`hksmooth.fem.stencil.voxel_stencil`, half offsets
``o`` with weights ``w_o`` in 1 / length^2) is the operator
``(L u)_p = sum_o w_o (2 u_p - u_{p+o} - u_{p-o})``, whose symbol is
``lambda(omega) = sum_o 2 w_o (1 - cos(o . omega))`` (``omega`` in radians
per voxel).  Far from any boundary the heat kernel at diffusion time ``s``
is the lattice function ``K_s(x) = (2 pi)^-d int exp(-s lambda) cos(x . omega)``
over ``[-pi, pi]^d``; it has the per-axis variance ``2 s`` of the Gaussian
exactly, but it is more peaked when ``s / h^2`` is about 1.

White noise smoothed at ``sigma`` has covariance ``K_sigma * K_sigma =
K_{2 sigma}`` (semigroup), so the correlation of face neighbours along axis
``a`` is ``rho_a = K_{2 sigma}(e_a) / K_{2 sigma}(0)``: what the lag-1
estimator of AFNI's classic ``3dFWHMx`` (:func:`hksmooth.estimate_smoothness`)
turns into the FWHM ``h_a sqrt(-2 ln 2 / ln rho_a)``
(:func:`correlation_fwhm`).  For a Gaussian of FWHM ``F`` the
same estimator gives ``F`` exactly (``rho = exp(-2 ln 2 h^2 / F^2)``).

* :func:`noise_correlation`: ``1 - rho_a`` of a stencil at ``sigma``.  A
  stencil of face neighbours only (6, 2D 4) is separable, and its 1D kernel
  is ``e^{-2 t} I_n(2 t)``, ``t = s w_a``: ``rho_a = I_1(4 t) / I_0(4 t)``
  with ``t = sigma w_a``.  Other stencils (18, 26, 2D 8): the two integrals
  by the midpoint rule, spectrally accurate (the integrand is entire and
  periodic; for large ``sigma`` it is negligible outside a box around 0,
  which the nodes then cover).
* :func:`calibrate_diffusion`: the per-axis diffusion times whose lattice
  kernel gives the requested FWHM along every axis (a root of ``d``
  equations; one 1D root per axis for separable stencils).  As the spacing
  shrinks they tend to the continuum law ``sigma = F^2 / (16 ln 2)``, with a
  relative excess of order ``h^2 / F^2``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize, special

from ..errors import ConvergenceError, InputDataError
from .stencil import VoxelStencil, voxel_stencil

__all__ = ["noise_correlation", "lattice_fwhm", "calibrate_diffusion", "gaussian_correlation", "correlation_fwhm",
           "MIDPOINT_NODES"]

#: midpoint-rule nodes per axis of the Fourier integrals of non-separable stencils
#: (relative error of ``1 - rho`` below 1e-10 at every diffusion time, see the module notes)
MIDPOINT_NODES = 48
#: the box of the integrals ends where ``exp(-2 sigma lambda)`` is below ``exp(-_TAIL)``
_TAIL = 46.0


def gaussian_correlation(fwhm, distance):
    """Correlation of points ``distance`` apart in white noise smoothed by a Gaussian of FWHM ``fwhm``.

    The smoothed noise has a Gaussian autocorrelation of twice the kernel's
    variance: ``rho = exp(-2 ln 2 d^2 / FWHM^2)``.  :func:`correlation_fwhm` is its inverse.
    """
    f = np.asarray(fwhm, dtype=float)
    d = np.asarray(distance, dtype=float)
    return np.exp(-2.0 * math.log(2.0) * d**2 / f**2)


def correlation_fwhm(rho, distance, *, one_minus=None):
    """The FWHM of a Gaussian autocorrelation with correlation ``rho`` at ``distance``.

    ``FWHM = d sqrt(-2 ln 2 / ln rho)``: the lag-1 estimator of
    :func:`hksmooth.effective_smoothness` (``lambda = -2 ln(rho) / d^2``,
    ``FWHM = sqrt(4 ln 2 / lambda)``).  ``one_minus`` (``1 - rho``), when
    known to full precision, is used for ``ln rho`` (correlations near 1).
    """
    r = np.asarray(rho, dtype=float)
    log_rho = np.log(r) if one_minus is None else np.log1p(-np.asarray(one_minus, dtype=float))
    with np.errstate(divide="ignore"):
        return np.asarray(distance, dtype=float) * np.sqrt(-2.0 * math.log(2.0) / log_rho)


def _separable(stencil: VoxelStencil) -> bool:
    return bool(np.all(np.count_nonzero(stencil.offsets, axis=1) == 1))


def _face_weights(stencil: VoxelStencil) -> np.ndarray:
    """The weight of the face offset of every axis (1 / length^2)."""
    ndim = stencil.offsets.shape[1]
    w = np.zeros(ndim)
    for o, weight in zip(stencil.offsets, stencil.weights):
        if np.count_nonzero(o) == 1:
            w[int(np.flatnonzero(o)[0])] = weight
    return w


def _one_minus_bessel_ratio(z):
    """``1 - I_1(z) / I_0(z)`` to full relative precision, ``z >= 0``.

    ``scipy.special.ive`` below 100; above, the difference of the two
    asymptotic series ``I_nu(z) ~ e^z / sqrt(2 pi z) sum_k c_k(nu) / z^k``
    taken term by term (no cancellation; 10 terms: relative error below 1e-13
    from 100 up, where ``ive`` itself fails beyond about 1e14).
    """
    z = np.asarray(z, dtype=float)
    out = np.empty(z.shape)
    small = z < 100.0
    zs = z[small]
    out[small] = 1.0 - special.ive(1, zs) / special.ive(0, zs)
    zl = z[~small]
    t0, t1 = np.ones_like(zl), np.ones_like(zl)
    s0, diff = np.ones_like(zl), np.zeros_like(zl)
    for k in range(1, 10):
        t0 = t0 * (2 * k - 1) ** 2 / (k * 8.0 * zl)  # mu = 4 nu^2 = 0
        t1 = t1 * -(4 - (2 * k - 1) ** 2) / (k * 8.0 * zl)  # mu = 4
        s0 = s0 + t0
        diff = diff + (t0 - t1)
    out[~small] = diff / s0
    return out


def noise_correlation(stencil: VoxelStencil, sigma: float) -> np.ndarray:
    """``1 - rho_a``: one minus the correlation of face neighbours of white noise smoothed at ``sigma``.

    On the infinite lattice of ``stencil``, along every axis (see the module
    notes); ``1 - rho`` rather than ``rho`` keeps its digits when the
    correlation is near 1.

    Parameters
    ----------
    stencil : VoxelStencil
    sigma : float
        Diffusion time (length^2), positive.

    Returns
    -------
    ndarray, shape (d,)
    """
    sigma = float(sigma)
    if not (sigma > 0 and math.isfinite(sigma)):
        raise InputDataError(f"sigma must be positive and finite, got {sigma!r}")
    T = 2.0 * sigma  # the covariance of smoothed noise is the kernel at 2 sigma
    faces = _face_weights(stencil)
    if _separable(stencil):
        return _one_minus_bessel_ratio(2.0 * T * faces)  # K_T(n) = e^{-2 t} I_n(2 t), t = T w
    ndim = stencil.offsets.shape[1]
    # exp(-T lambda) <= exp(-4 T w_a omega_a^2 / pi^2) along every axis (the face term alone,
    # 1 - cos x >= 2 x^2 / pi^2 on [-pi, pi]): negligible beyond |omega_a| = L_a
    half = np.minimum(math.pi, 0.5 * math.pi * np.sqrt(_TAIL / (T * faces)))
    # the offsets are closed under flipping the sign of any axis (the weights depend on which axes an
    # offset moves along), so the integrand is even in every omega_a: the nodes of the positive half
    n = MIDPOINT_NODES
    axes = [(np.arange(n // 2) + 0.5) * (2.0 * h / n) for h in half]
    grids = np.meshgrid(*axes, indexing="ij", sparse=True)
    lam = np.zeros((n // 2,) * ndim)
    for o, w in zip(stencil.offsets, stencil.weights):
        phase = sum(int(c) * g for c, g in zip(o, grids) if c)
        lam = lam + 2.0 * w * (1.0 - np.cos(phase))
    weight = np.exp(-T * (lam - lam.min()))
    total = float(weight.sum())
    out = np.empty(ndim)
    for a in range(ndim):
        out[a] = float(np.sum(weight * (1.0 - np.cos(grids[a])))) / total
    return out


def lattice_fwhm(stencil: VoxelStencil, sigma: float, spacing) -> np.ndarray:
    """The FWHM per axis that the lag-1 estimator measures on white noise smoothed at ``sigma``.

    In the flat interior of the grid of ``stencil`` (``spacing`` per axis);
    the continuum law ``4 sqrt(sigma ln 2)`` is its limit for ``h -> 0``.
    """
    m = noise_correlation(stencil, sigma)
    return correlation_fwhm(1.0 - m, np.asarray(spacing, dtype=float), one_minus=m)


def calibrate_diffusion(fwhm, spacing, connectivity: int) -> np.ndarray:
    """Per-axis diffusion times whose lattice heat kernel has the effective FWHM ``fwhm`` along every axis.

    The stencil is :func:`~hksmooth.fem.stencil.voxel_stencil` of
    ``spacing`` and ``connectivity`` with the diagonal conductivity
    ``k_a = sigma_a / sigma`` (``sigma`` the geometric mean of the
    ``sigma_a``), as ``Domain.from_mask(..., conductivity=k)`` builds it; the
    returned ``sigma_a`` make the lag-1 correlation of smoothed white noise
    along each axis equal the Gaussian's, ``exp(-2 ln 2 h_a^2 / F_a^2)``.

    Parameters
    ----------
    fwhm : sequence of float, length d
        Requested effective FWHM per image axis (length units).
    spacing : sequence of float, length d
        Voxel size per axis.
    connectivity : int
        3D: 6, 18, 26; 2D: 4, 8.

    Returns
    -------
    ndarray, shape (d,)
        ``sigma_a`` (length^2).
    """
    f = np.asarray(fwhm, dtype=float).ravel()
    h = np.asarray(spacing, dtype=float).ravel()
    if f.shape != h.shape:
        raise InputDataError(f"fwhm has {f.size} values, the grid {h.size} axes")
    # target 1 - rho per axis, and its logarithm (the equations are solved in logs)
    target = 1.0 - gaussian_correlation(f, h)
    log_target = np.log(target)
    first = voxel_stencil(h, connectivity)
    if _separable(first):
        # rho_a depends on sigma_a / h_a^2 alone (face weight k_a / h_a^2): one monotone root per axis
        out = np.empty(f.size)
        for a in range(f.size):
            def g(x, a=a):
                # rho = I_1(4 t) / I_0(4 t), t = sigma_a / h_a^2
                return math.log(float(_one_minus_bessel_ratio(4.0 * math.exp(x)))) - log_target[a]

            lo, hi = math.log(1e-12), math.log(1e14)
            x = optimize.brentq(g, lo, hi, xtol=1e-14, rtol=1e-14, maxiter=200)
            out[a] = math.exp(x) * h[a] ** 2
        return out

    if np.all(h == h[0]) and np.all(f == f[0]):
        # isotropic voxels and FWHM: the solution is isotropic (no conductivity), one monotone root
        def g(x):
            return float(np.log(noise_correlation(first, math.exp(x))[0])) - log_target[0]

        x = optimize.brentq(g, math.log(1e-12 * h[0] ** 2), math.log(1e14 * h[0] ** 2), xtol=1e-14, rtol=1e-14,
                            maxiter=200)
        return np.full(f.size, math.exp(x))

    def residual(x):
        sig = np.exp(x)
        mean = float(np.exp(np.mean(x)))
        st = voxel_stencil(h, connectivity, conductivity=sig / mean)
        return np.log(noise_correlation(st, mean)) - log_target

    # start from the separable (6-neighbour) calibration: within a few per cent
    start = np.log(calibrate_diffusion(f, h, 6 if h.size == 3 else 4))
    sol = optimize.root(residual, start, method="hybr", tol=1e-13)
    res = residual(sol.x)
    if not np.all(np.abs(res) < 1e-9):
        raise ConvergenceError(
            f"the lattice calibration of FWHM {f.tolist()} on spacing {h.tolist()} (connectivity {connectivity}) "
            f"did not converge (residual {np.abs(res).max():.2e}); use fwhm_convention='continuum' or sigma"
        )
    return np.exp(sol.x)
