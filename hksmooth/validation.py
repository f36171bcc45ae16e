"""Validation of the arguments every entry point shares: one home, one way.

Every public function that takes a bandwidth, a boundary condition, a
tolerance, a method, a precision or values calls these once, before any slow
step, and passes the validated values on; nothing below re-validates.  Each
raises :class:`~hksmooth.errors.InputDataError` (a ``ValueError``) with a
message that names the argument and what would be accepted.
"""

from __future__ import annotations

import math

import numpy as np

from .choices import BOUNDARY_CONDITIONS, FWHM_CONVENTIONS, METHODS, NAN_POLICIES
from .errors import InputDataError

__all__ = [
    "BOUNDARY_CONDITIONS",
    "METHODS",
    "check_bc",
    "check_sigmas",
    "check_sigma",
    "check_tol",
    "check_dtype",
    "check_method",
    "check_values",
    "check_positive_int",
    "check_lumped",
    "check_coordinate_range",
    "COORDINATE_LIMIT",
    "FWHM_CONVENTIONS",
    "check_fwhm_convention",
]

#: coordinates of a mesh must lie within this magnitude, and its extent above its
#: inverse: cotangents, areas and volumes multiply up to four coordinates
COORDINATE_LIMIT = 1e75

_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


def check_bc(bc) -> str:
    """``'neumann'`` or ``'dirichlet'`` (case-insensitive)."""
    if not isinstance(bc, str) or bc.lower() not in BOUNDARY_CONDITIONS:
        raise InputDataError(f"bc must be 'neumann' or 'dirichlet', got {bc!r}")
    return bc.lower()


def check_sigmas(sigma, *, allow_zero: bool = False, name: str = "sigma"):
    """A scalar or 1-D sequence of bandwidths (diffusion times, length^2).

    ``name`` is the argument's name in messages (``'times'`` for heat kernel
    signatures, which are diffusion times too).

    Returns
    -------
    sigmas : ndarray, shape (s,)
    scalar : bool
        Whether ``sigma`` was a scalar.
    """
    try:
        arr = np.asarray(sigma, dtype=float)
    except (TypeError, ValueError):
        raise InputDataError(f"{name} must be a number or a sequence of numbers, got {sigma!r}") from None
    scalar = arr.ndim == 0
    arr = np.atleast_1d(arr)
    if arr.ndim != 1 or arr.size == 0:
        raise InputDataError(f"{name} must be a scalar or a non-empty 1-D sequence, got shape {arr.shape}")
    bad = ~np.isfinite(arr) | (arr < 0 if allow_zero else arr <= 0)
    if bad.any():
        raise InputDataError(
            f"{name} must be {'non-negative' if allow_zero else 'positive'} and finite, got {arr[bad][0]!r}"
        )
    return arr, scalar


def check_sigma(sigma, *, allow_zero: bool = False, what: str = "this function") -> float:
    """One bandwidth, as a float (see :func:`check_sigmas`)."""
    s, scalar = check_sigmas(sigma, allow_zero=allow_zero)
    if not scalar:
        raise InputDataError(f"{what} takes one sigma, got {s.size}")
    return float(s[0])


def check_nan(nan) -> str:
    """A NaN policy, one of :data:`NAN_POLICIES`."""
    if nan not in NAN_POLICIES:
        raise InputDataError(f"nan must be one of {', '.join(map(repr, NAN_POLICIES))}, got {nan!r}")
    return nan


def check_fwhm_convention(convention) -> str:
    """A FWHM convention, one of :data:`FWHM_CONVENTIONS`."""
    if convention not in FWHM_CONVENTIONS:
        raise InputDataError(
            f"fwhm_convention must be one of {', '.join(map(repr, FWHM_CONVENTIONS))}, got {convention!r}"
        )
    return convention


def check_tol(tol) -> float:
    """A tolerance in the open interval (0, 1)."""
    try:
        t = float(tol)
    except (TypeError, ValueError):
        raise InputDataError(f"tol must be a number in (0, 1), got {tol!r}") from None
    if not (0.0 < t < 1.0):
        raise InputDataError(f"tol must lie in (0, 1), got {tol!r}")
    return t


def check_dtype(dtype) -> np.dtype:
    """``float32`` or ``float64``."""
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise InputDataError(f"dtype must be float32 or float64, got {dtype!r}") from None
    if dt not in _DTYPES:
        raise InputDataError(f"dtype must be float32 or float64, got {dt}")
    return dt


def check_method(method) -> str:
    """One of :data:`METHODS`."""
    if method not in METHODS:
        raise InputDataError(f"method must be one of {METHODS}, got {method!r}")
    return method


def check_lumped(lumped):
    """``None`` (the domain's default mass), ``True`` (lumped) or ``False`` (consistent)."""
    if lumped is None or isinstance(lumped, (bool, np.bool_)):
        return None if lumped is None else bool(lumped)
    raise InputDataError(f"lumped must be None, True or False, got {lumped!r}")


def check_positive_int(value, name: str, *, minimum: int = 1) -> int:
    """An integer ``>= minimum`` (booleans refused)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InputDataError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise InputDataError(f"{name} must be at least {minimum}, got {value}")
    return int(value)


def check_values(values, n_points: int, dtype=np.float64, *, min_columns: int = 0) -> np.ndarray:
    """Values of shape (n,) or (n, m) as ``dtype``, finite, with ``n == n_points``.

    Finite values too large to be smoothed safely (above ``1e300`` in
    magnitude, where sums of a few of them overflow) are refused; rescale them.
    """
    f = np.asarray(values)
    if f.dtype.kind == "c":
        raise InputDataError("values are complex; smooth the real and imaginary parts separately")
    if f.dtype.kind not in "biuf":
        raise InputDataError(f"values must be numeric, got dtype {f.dtype}")
    if f.ndim not in (1, 2):
        raise InputDataError(f"values must have shape (n,) or (n, m), got {f.shape}")
    if f.shape[0] != n_points:
        raise InputDataError(f"values have {f.shape[0]} rows but the domain has {n_points} points")
    if f.ndim == 2 and f.shape[1] < min_columns:
        raise InputDataError("values have no columns")
    # a finite sum means no NaN or Inf (they propagate) and no overflow; cheaper
    # than isfinite.  Only a non-finite sum triggers the full check
    with np.errstate(over="ignore"):  # an overflowing sum of finite values only triggers the full check
        total = float(f.sum(dtype=np.float64)) if f.dtype.kind == "f" and f.size else 0.0
    if not math.isfinite(total):
        finite = np.isfinite(f)
        if not finite.all():
            bad = int(np.flatnonzero(~finite.reshape(len(f), -1).all(axis=1))[0])
            raise InputDataError(f"values contain NaN or Inf inside the domain (first at point {bad})")
    if f.dtype.kind == "f" and f.size:
        big = float(np.max(np.abs(f)))
        if big > 1e300:
            raise InputDataError(
                f"values reach {big:.3g}, too close to the float64 limit to smooth without overflow; "
                "rescale them (smoothing is linear)"
            )
    f = f.astype(dtype, copy=False)
    if dtype == np.float32 and f.dtype.kind == "f" and not np.all(np.isfinite(f)):
        raise InputDataError("values overflow float32; use dtype=float64")
    return f


def check_coordinate_range(points, what: str = "mesh"):
    """Refuse coordinates whose products would overflow or underflow float64.

    Areas, cotangents and volumes multiply up to four coordinates; beyond
    :data:`COORDINATE_LIMIT` (or an extent below its inverse) they overflow or
    vanish, which used to surface as "zero area" or a NaN error.  Rescale the
    mesh (for example to mm); remember that sigma scales with length^2.
    """
    from .errors import DomainError

    v = np.asarray(points, dtype=float)
    if v.size == 0:
        return
    big = float(np.abs(v).max())
    extent = float((v.max(axis=0) - v.min(axis=0)).max())
    if big > COORDINATE_LIMIT or (extent > 0 and extent < 1.0 / COORDINATE_LIMIT):
        raise DomainError(
            f"{what} coordinates reach {big:.3g} with an extent of {extent:.3g}: outside the range hksmooth "
            f"computes in without overflow ([{1 / COORDINATE_LIMIT:g}, {COORDINATE_LIMIT:g}]); rescale the "
            "mesh (for example to mm; sigma scales with length^2)"
        )
