"""Exact heat-kernel smoothing without eigenvectors: ``expm(-sigma A^-1 C) f``.

:class:`ExactHeatSmoother` asks the domain for its operator
(:meth:`hksmooth.Domain.heat_operator`: a matrix-free stencil, CSR with the
lumped mass, or CSR with inner consistent-mass solves) and runs the
Chebyshev recurrence of :mod:`hksmooth.solvers.chebyshev` with a degree whose
error bound (coefficient tail, rounding and inner solves) is below ``tol``.
The mass is the domain's default unless chosen, the same as the spectral
method's: both smooth the same discrete heat equation ``A du/dt = -C u``.

For very large ``sigma`` the Chebyshev degree grows like ``sqrt(sigma
lambda_max)`` while only a few slow modes survive: where computing those
modes is estimated to cost less than the Chebyshev steps (:func:`exact_path`;
only above :data:`LOWMODE_MIN_DEGREE`), or the degree would exceed a
``max_degree`` given by the caller, they are computed instead and the data
are smoothed spectrally with them (``method='exact-lowmodes'``), with
truncation weight ``exp(-sigma lambda_k) < tol``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..domains import Domain
from ..errors import InputDataError
from ..validation import check_bc, check_dtype, check_lumped, check_positive_int, check_sigmas, check_tol, check_values
from .chebyshev import (
    MAX_DEGREE,
    chebyshev_apply,
    chebyshev_degree,
    chebyshev_plan,
    degree_terms,
    rounding_bounds,
)
from .operators import STENCIL_MAX_COLUMNS

__all__ = ["ExactInfo", "ExactHeatSmoother", "heat_apply", "exact_path", "MAX_DEGREE", "LOWMODE_MIN_DEGREE"]

logger = logging.getLogger(__name__)

#: share of ``tol`` given to the inner mass solves of a consistent-mass run
INNER_SHARE = 0.1
#: up to this Chebyshev degree the exact method never considers the low modes (a few seconds of steps
#: even on a million points, less than any eigen-solve of that size)
LOWMODE_MIN_DEGREE = 2000


def exact_path(domain, degree: int, sigma: float, tol: float, *, lumped=None):
    """``(path, seconds)``: how the exact method smooths at ``sigma``, and its estimated cost.

    ``'chebyshev'`` (building the domain's operator,
    :meth:`hksmooth.Domain.exact_setup_seconds`, and ``degree`` steps of it,
    :meth:`hksmooth.Domain.exact_step_seconds` each) or ``'lowmodes'`` (an
    eigen-solve for the modes above the truncation weight ``tol``,
    :func:`hksmooth.solvers.eigen.estimate_eigen_cost`), whichever is
    estimated cheaper; always Chebyshev up to :data:`LOWMODE_MIN_DEGREE`.
    ``degree < 0`` (beyond :data:`MAX_DEGREE`) leaves only the low modes.
    """
    from .eigen import eigen_solve_is_dense, estimate_eigen_cost, estimate_n_modes

    n = domain.n_points
    cheb = float("inf") if degree < 0 else (domain.exact_setup_seconds(lumped)
                                             + degree * n * domain.exact_step_seconds(lumped))
    if 0 <= degree <= LOWMODE_MIN_DEGREE:
        return "chebyshev", cheb
    k = estimate_n_modes(domain, sigma, tol)
    low = estimate_eigen_cost(n, k, dense=eigen_solve_is_dense(n, k), dim=domain.dim)[0] + 4e-9 * n * k
    return ("lowmodes", low) if low < cheb else ("chebyshev", cheb)
OPERATORS = ("auto", "stencil", "csr")


@dataclass(frozen=True)
class ExactInfo:
    """What an exact smoothing did, and how accurate it is.

    Attributes
    ----------
    method : str
        ``'exact'`` (Chebyshev for every sigma), ``'exact-lowmodes'`` (spectral
        smoothing with the surviving low modes for every sigma) or
        ``'exact-mixed'``.
    degree : int
        Chebyshev degree used (number of operator applications); 0 if none.
    lambda_max : float
        Upper bound on the spectrum of ``A^-1 C`` (Gershgorin), 1 / length^2.
    error_estimate : ndarray, shape (s,)
        Bound on ``||result - expm(-sigma A^-1 C) f||_M / ||f||_M`` per sigma
        (mass norm; coefficient tail plus rounding for the Chebyshev path,
        truncation weight ``exp(-sigma lambda_k)`` for the low-mode path).
    dtype : str
        Floating type of the computation and of the result.
    elapsed : float
        Wall-clock seconds of the call (operator assembly included if it ran).
    sigma : ndarray, shape (s,)
        Bandwidths, diffusion time in length^2.
    paths : tuple of str
        ``'chebyshev'`` or ``'lowmodes'`` per sigma.
    tol : float
        Requested bound.
    bc : str
        Boundary condition actually used.
    operator : str
        ``'voxel-stencil'``, ``'csr'`` or ``'csr-consistent'`` (Chebyshev path).
    n_modes : int or None
        Modes of the low-mode path, if it ran.
    assembly_seconds : float
        Time spent building the operator for this call (0 if reused).
    lumped : bool
        Whether the mass is the lumped diagonal (else consistent, with inner
        mass solves whose error is part of ``error_estimate``).
    """

    method: str
    degree: int
    lambda_max: float
    error_estimate: np.ndarray
    dtype: str
    elapsed: float
    sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))
    paths: tuple = ()
    tol: float = 1e-8
    bc: str = "neumann"
    operator: str = ""
    n_modes: int | None = None
    assembly_seconds: float = 0.0
    lumped: bool = True


def _frozen(a):
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a




class ExactHeatSmoother:
    """Reusable exact heat-kernel smoother of one domain (operators built once).

    Parameters
    ----------
    domain : Domain
    bc : {'neumann', 'dirichlet'}
    lumped : bool or None
        Mass: ``None`` the domain's default (the same as the spectral
        method's), ``True`` lumped, ``False`` consistent (inner mass solves).
    dtype : {numpy.float64, numpy.float32}
        Arithmetic of the recurrence and type of the results.  float32 halves
        memory traffic; its rounding bound (about ``2e-5`` relative at
        ``sigma lambda_max ~ 40``) is part of every error estimate.  Values
        that overflow float32 (near 3.4e38) are smoothed in float64 instead,
        with a warning (``ExactInfo.dtype`` says which ran).
    operator : {'auto', 'stencil', 'csr'}
        ``'auto'``: the domain's choice (on voxel domains the matrix-free
        stencil for fewer than ``STENCIL_MAX_COLUMNS`` signals, CSR for
        more).  Each operator is built on first use and kept.

    Attributes
    ----------
    lambda_max : float
        Upper bound on the spectrum of ``A^-1 C`` (1 / length^2).
    assembly_seconds : float
        Total time spent building operators so far.

    Examples
    --------
    >>> smoother = ExactHeatSmoother(domain, dtype=np.float32)   # doctest: +SKIP
    >>> out, info = smoother.apply(values, fwhm_to_sigma(6.0))  # doctest: +SKIP
    """

    def __init__(self, domain: Domain, *, bc: str = "neumann", lumped=None, dtype=np.float64, operator: str = "auto"):
        if not isinstance(domain, Domain):
            raise InputDataError(f"domain must be a hksmooth.Domain, got {type(domain).__name__}")
        self.bc = domain.effective_bc(check_bc(bc))
        self.lumped = domain.resolve_lumped(check_lumped(lumped))
        self.dtype = check_dtype(dtype)
        if operator not in OPERATORS:
            raise InputDataError(f"operator must be 'auto', 'stencil' or 'csr', got {operator!r}")
        if operator != "auto" and operator not in domain.heat_operator_kinds:
            raise InputDataError(f"the {operator} operator is not available on a {domain.description} domain")
        self.domain = domain
        self.operator = operator
        self.assembly_seconds = 0.0
        self._ops = {}

    def _get(self, n_columns: int):
        """The operator for ``n_columns`` signals and the seconds spent building it now (0 if cached)."""
        prefer = self.operator
        key = (prefer, n_columns >= STENCIL_MAX_COLUMNS) if prefer == "auto" else (prefer,)
        if key in self._ops:
            return self._ops[key], 0.0
        t0 = time.perf_counter()
        op = self.domain.heat_operator(self.bc, lumped=self.lumped, dtype=self.dtype, n_columns=n_columns,
                                       prefer=prefer)
        dt = time.perf_counter() - t0
        self._ops[key] = op
        self.assembly_seconds += dt
        logger.info(
            "exact heat operator (%s, %s, %s mass, bc=%s, %d points): lambda_max <= %.6g, built in %.3f s",
            op.kind, self.dtype.name, "lumped" if self.lumped else "consistent", self.bc,
            self.domain.n_points, op.lambda_max, dt,
        )
        return op, dt

    @property
    def lambda_max(self) -> float:
        """Upper bound on the spectrum of ``A^-1 C`` (1 / length^2)."""
        op, _ = self._get(1)
        return float(op.lambda_max)

    def degree(self, sigma, tol: float = 1e-8, *, max_degree: int | None = None):
        """Chebyshev degrees and error bounds for ``sigma`` (see :func:`chebyshev_degree`)."""
        sigmas, _ = check_sigmas(sigma)
        op, _ = self._get(1)
        if max_degree is None:
            max_degree = degree_terms(sigmas, op.lambda_max)
        return chebyshev_degree(
            sigmas, op.lambda_max, check_tol(tol), dtype=self.dtype,
            terms_per_row=op.terms, rho=op.rho, max_degree=max_degree, local_error=op.local_error,
        )

    def apply(self, values, sigma, *, tol: float = 1e-8, max_degree: int | None = None):
        """Smooth values: ``expm(-sigma A^-1 C) f`` to relative accuracy ``tol``.

        Parameters
        ----------
        values : array_like, shape (n,) or (n, m)
            One value (or ``m`` signals) per point of the domain.
        sigma : float or sequence of float
            Bandwidth(s), diffusion time in length^2, positive.
        tol : float
            Bound on the relative error in the mass norm, ``||.||_A / ||f||_A``.
        max_degree : int, optional
            Above this Chebyshev degree, use the low modes instead.  Default:
            the cheaper of the two by estimated cost (:func:`exact_path`).

        Returns
        -------
        result : ndarray
            Shape of ``values`` (``dtype``); with a sequence of sigmas, a
            trailing axis of length ``len(sigma)``.
        info : ExactInfo
        """
        t0 = time.perf_counter()
        sigmas, scalar = check_sigmas(sigma)
        tol = check_tol(tol)
        if max_degree is not None:
            max_degree = check_positive_int(max_degree, "max_degree")
        return self._apply_values(values, sigmas, scalar, tol, max_degree, t0)

    def _apply_values(self, values, sigmas, scalar, tol, max_degree, t0):
        """:meth:`apply` on validated options: in float32, redone in float64 where float32 overflows.

        Values near the float32 limit (3.4e38) overflow in the recurrence
        (or do not fit at all): the result would be NaN or Inf.  Then the
        smoothing is done again in float64, with a warning; the result and
        its :class:`ExactInfo` are then float64.
        """
        if self.dtype != np.float32:
            f = check_values(values, self.domain.n_points, self.dtype, min_columns=1)
            return self._apply(f, sigmas, scalar, tol, max_degree, t0)
        f64 = check_values(values, self.domain.n_points, np.float64, min_columns=1)
        with np.errstate(over="ignore"):
            f = f64.astype(np.float32)
        if np.isfinite(f).all():
            with np.errstate(over="ignore", invalid="ignore"):
                result, info = self._apply(f, sigmas, scalar, tol, max_degree, t0)
            if np.isfinite(result).all():
                return result, info
            why = "overflowed in the Chebyshev recurrence"
        else:
            why = "do not fit in float32"
        logger.warning(
            "float32 arithmetic: values up to %.3g %s (float32 holds up to %.3g); smoothed in float64 instead",
            float(np.max(np.abs(f64))), why, float(np.finfo(np.float32).max),
        )
        return self._in_float64()._apply(f64, sigmas, scalar, tol, max_degree, t0)

    def _in_float64(self):
        """A float64 twin of this smoother (same domain, bc, mass and operator), built on first use."""
        twin = self.__dict__.get("_float64")
        if twin is None:
            twin = ExactHeatSmoother(self.domain, bc=self.bc, lumped=self.lumped, dtype=np.float64,
                                     operator=self.operator)
            self._float64 = twin
        return twin

    def _apply(self, f, sigmas, scalar, tol, max_degree, t0):
        """:meth:`apply` on validated input."""
        vector = f.ndim == 1
        F = f[:, None] if vector else f
        n, m = F.shape
        op, assembly = self._get(m)
        s = sigmas.size
        out = np.empty((n, m, s), dtype=self.dtype)
        inner = hasattr(op, "set_inner_tolerance")
        cheb_tol = tol * (1.0 - INNER_SHARE) if inner else tol
        by_cost = max_degree is None
        degrees, bounds, c_all, tails_all = chebyshev_plan(
            sigmas, op.lambda_max, cheb_tol, dtype=self.dtype, terms_per_row=op.terms, rho=op.rho,
            max_degree=degree_terms(sigmas, op.lambda_max) if by_cost else max_degree,
        )
        if by_cost:
            for i in np.flatnonzero(degrees > LOWMODE_MIN_DEGREE):
                if exact_path(self.domain, int(degrees[i]), float(sigmas[i]), tol, lumped=self.lumped)[0] == "lowmodes":
                    degrees[i] = -1
        cheb = degrees >= 0
        paths = tuple("chebyshev" if c else "lowmodes" for c in cheb)
        errors = np.array(bounds, dtype=float)
        degree = int(degrees[cheb].max()) if cheb.any() else 0
        if cheb.any():
            idx = np.flatnonzero(cheb)
            # one shared degree (the bound of the other sigmas only gets smaller); the
            # reported bound is the one the degree was chosen by (same coefficients, same tail)
            coefs = c_all[: degree + 1, idx]
            unit = float(np.finfo(self.dtype).eps) / 2.0
            if inner:
                # the inner solves get INNER_SHARE of tol: local error 4 eps per step,
                # propagated with weight sum_j |c_j| j (j + 1) / 2
                j = np.arange(degree + 1, dtype=float)[:, None]
                prop = float(np.max(np.sum(np.abs(coefs) * j * (j + 1) / 2.0, axis=0)))
                op.set_inner_tolerance(INNER_SHARE * tol / (4.0 * max(prop, 1.0)))
            rnd = rounding_bounds(coefs, unit, op.terms, op.rho, op.local_error)
            errors[idx] = tails_all[degree, idx] + rnd[degree]
            chebyshev_apply(op, F, coefs, out, idx)
        n_modes = None
        if not cheb.all():
            idx = np.flatnonzero(~cheb)
            n_modes, err = self._lowmodes(F, sigmas[idx], tol, out, idx)
            errors[idx] = err
        method = "exact" if cheb.all() else ("exact-lowmodes" if not cheb.any() else "exact-mixed")
        result = out[:, 0, :] if vector else out
        if scalar:
            result = result[..., 0]
        elapsed = time.perf_counter() - t0
        info = ExactInfo(
            method=method,
            degree=degree,
            lambda_max=float(op.lambda_max),
            error_estimate=_frozen(errors),
            dtype=self.dtype.name,
            elapsed=elapsed,
            sigma=_frozen(sigmas),
            paths=paths,
            tol=tol,
            bc=self.bc,
            operator=op.kind,
            n_modes=n_modes,
            assembly_seconds=assembly,
            lumped=self.lumped,
        )
        logger.info(
            "exact smoothing (%s, %s, %s, %s mass): degree %d, lambda_max %.4g, sigma %s, error <= %s, "
            "%d column(s), %.3f s",
            method, op.kind, self.dtype.name, "lumped" if self.lumped else "consistent", degree, op.lambda_max,
            np.array2string(sigmas, precision=4), np.array2string(errors, precision=2), m, elapsed,
        )
        return result, info

    # -- very large sigma: smooth with the surviving low modes
    def _lowmodes(self, F, sigmas, tol, out, idx):
        from .eigen import compute_eigenbasis

        smin = float(sigmas.min())
        logger.info("Chebyshev degree above the limit for sigma >= %g: smoothing with the low modes", smin)
        basis = compute_eigenbasis(self.domain, None, bc=self.bc, sigma=smin, tol=tol, lumped=self.lumped)
        out[:, :, idx] = basis.smooth(np.asarray(F, dtype=np.float64), sigmas)
        return basis.n_eigs, basis.truncation_error(sigmas)


def heat_apply(domain, values, sigma, *, bc: str = "neumann", lumped=None, tol: float = 1e-8, dtype=np.float64,
               operator: str = "auto", max_degree: int | None = None):
    """Exact heat-kernel smoothing ``expm(-sigma A^-1 C) f`` without eigenvectors.

    Parameters
    ----------
    domain : Domain
    values : array_like, shape (n,) or (n, m)
        One value (or ``m`` signals) per point of the domain.
    sigma : float or sequence of float
        Bandwidth(s), diffusion time in length^2 (``sigma = FWHM^2 / (16 ln 2)``).
    bc : {'neumann', 'dirichlet'}
        Boundary condition.  Dirichlet on a mesh eliminates the boundary
        vertices (they stay 0).
    lumped : bool or None
        Mass (``None``: the domain's default, as for the spectral method).
    tol : float
        Bound on the relative error in the mass norm (``||.||_A / ||f||_A``),
        rounding and inner solves included.
    dtype : {numpy.float64, numpy.float32}
        Arithmetic and result type.
    operator : {'auto', 'stencil', 'csr'}
        Implementation of the operator (see :class:`ExactHeatSmoother`).
    max_degree : int, optional
        Chebyshev degree above which the low-mode path runs (default: by
        estimated cost, :func:`exact_path`).

    Returns
    -------
    result : ndarray
        Shape of ``values``; with a sequence of sigmas, a trailing axis of
        length ``len(sigma)`` (as :func:`hksmooth.heat_kernel_smooth`).
    info : ExactInfo
        Method, degree, ``lambda_max``, error bound per sigma, timings
        (``elapsed`` includes building the operator).
    """
    t0 = time.perf_counter()
    if not isinstance(domain, Domain):
        raise InputDataError(f"domain must be a hksmooth.Domain, got {type(domain).__name__}")
    # validate everything before any assembly
    tol = check_tol(tol)
    if max_degree is not None:
        max_degree = check_positive_int(max_degree, "max_degree")
    dt = check_dtype(dtype)
    sigmas, scalar = check_sigmas(sigma)
    check_values(values, domain.n_points, np.float64, min_columns=1)  # before any assembly
    smoother = ExactHeatSmoother(domain, bc=bc, lumped=lumped, dtype=dt, operator=operator)
    result, info = smoother._apply_values(values, sigmas, scalar, tol, max_degree, t0)
    return result, replace(info, elapsed=time.perf_counter() - t0)
