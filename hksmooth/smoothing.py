"""Heat-kernel smoothing of values on a domain: one discrete heat equation, two methods.

Both methods solve ``A du/dt = -C u`` with the same stiffness ``C`` and the
same mass ``A`` (the domain's default unless chosen, see
:meth:`hksmooth.Domain.resolve_lumped`); ``method='auto'`` picks the cheaper
(:func:`choose_method`), and can never change the answer by more than the
stated tolerance.

Spectral smoothing with an eigenbasis is the discrete convolution
``K_sigma * f = Psi exp(-sigma Lambda) Psi.T A f``: a mass-weighted projection
onto the basis, damped mode by mode, the constant mode kept (so integrals are
conserved under Neumann conditions).  With a complete basis it equals
``expm(-sigma A^-1 C) f``; truncated, its relative error in the mass norm is
at most ``exp(-sigma lambda_k)`` (the weight of the first omitted mode).

Exact smoothing (:mod:`hksmooth.solvers.exact`) applies ``expm(-sigma A^-1 C)``
directly (Chebyshev expansion, no eigenvectors, error below ``tol`` in the
mass norm): what large domains and small bandwidths need.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from .domains import Domain
from .errors import InputDataError, TruncationError
from .solvers.chebyshev import chebyshev_degree, degree_terms
from .solvers.eigen import (
    DENSE_MAX_POINTS,
    SPECTRAL_MAX_FRACTION,
    Eigenbasis,
    cached_basis_exists,
    compute_eigenbasis,
    default_memory_budget,
    eigen_solve_is_dense,
    estimate_eigen_cost,
    estimate_n_modes,
)
from .solvers.exact import ExactHeatSmoother, exact_path, heat_apply
from .validation import (
    METHODS,
    check_bc,
    check_dtype,
    check_lumped,
    check_method,
    check_sigma,
    check_sigmas,
    check_tol,
    check_values,
)

__all__ = [
    "heat_kernel_smooth",
    "keep_maximum_principle",
    "HeatSmoother",
    "choose_method",
    "SmoothingInfo",
    "AUTO_MAX_MODES",
    "METHODS",
    "estimate_method_costs",
    "check_truncation",
]

logger = logging.getLogger(__name__)

#: kept for compatibility: ``method='auto'`` chose by this mode count before it chose by
#: estimated cost (:func:`choose_method`)
AUTO_MAX_MODES = 200


@dataclass(frozen=True)
class SmoothingInfo:
    """Which method smoothed, with which mass, and how accurately.

    Attributes
    ----------
    method : str
        ``'spectral'``, ``'exact'`` (Chebyshev), ``'exact-lowmodes'`` or
        ``'exact-mixed'`` (see :class:`hksmooth.solvers.exact.ExactInfo`).
    sigma : ndarray, shape (s,)
        Bandwidths, length^2.
    error_estimate : ndarray, shape (s,)
        Relative error bound per sigma in the mass norm: truncation weight
        ``exp(-sigma lambda_k)`` (spectral, 0 for a complete basis) or the
        Chebyshev tail plus rounding and inner-solve bound (exact).
    bc : str
    lumped : bool
        Whether the mass was the lumped diagonal (else consistent).
    n_eigs : int or None
        Modes of the spectral basis.
    degree : int or None
        Chebyshev degree of the exact method.
    elapsed : float
        Seconds, including any eigen-solve or operator assembly.
    reason : str
        Why this method ran (for ``method='auto'``).
    inertia : int or None
        Spectral: the number of eigenvalues below the basis's cut-off counted
        by an inertia, independently of the eigen-solver (equal to
        ``n_eigs``: none was missed); None when not counted (dense or
        complete basis, exact method).
    operator : str
        The operator pair, ``'<stiffness>+<mass>'`` (``'robust+lumped'``,
        ``'cotan+consistent'``, ``'voxel6+lumped'``, ...;
        :meth:`hksmooth.Domain.operator_name`); empty when unknown (an
        eigenbasis without its domain).
    monotone : bool or None
        Whether that pair is monotone, read off its matrices
        (:meth:`hksmooth.Domain.is_monotone`): then the smoothing keeps
        positivity and the maximum principle exactly (see
        :func:`keep_maximum_principle`).  None when unknown.
    bound_correction : float
        With a monotone pair: how far :func:`keep_maximum_principle` moved
        the furthest value, relative to the data's largest magnitude (0 when
        nothing left the bounds; at most about ``error_estimate``).
    """

    method: str
    sigma: np.ndarray
    error_estimate: np.ndarray
    bc: str
    lumped: bool = True
    n_eigs: int | None = None
    degree: int | None = None
    elapsed: float = 0.0
    reason: str = ""
    inertia: int | None = None
    operator: str = ""
    monotone: bool | None = None
    bound_correction: float = 0.0

    @property
    def mass(self) -> str:
        """``'lumped'`` or ``'consistent'``."""
        return "lumped" if self.lumped else "consistent"


#: ``method='auto'`` picks spectral only when its estimate is below this fraction of the exact
#: method's: the estimates are good to about 2x, and a tie goes to the method whose cost does not
#: grow with the number of modes
AUTO_SPECTRAL_MARGIN = 0.8
#: ... and only when the eigen-solve takes at most this many times the exact method's memory (or less
#: than :data:`AUTO_MEMORY_FLOOR` in all, which no machine notices)
AUTO_MEMORY_RATIO = 4.0
AUTO_MEMORY_FLOOR = 64 * 1024**2


def estimate_method_costs(domain, sigma, *, tol: float = 1e-6, bc: str = "neumann", lumped=None,
                          cache: bool = False, cache_dir=None):
    """Estimated seconds and bytes of the spectral and the exact method on a domain, before either runs.

    Spectral: the eigen-solve for the Weyl's-law mode count of the smallest
    sigma (:func:`hksmooth.solvers.eigen.estimate_eigen_cost`: the
    factorisation, whose fill grows like ``n^2`` on 3D masks, the solves and
    the orthogonalisation ``n k^2``), or 0 for a basis in the cache; ``inf``
    when it needs more than half the unknowns or more memory than the budget.
    Exact: the Chebyshev degree of the largest sigma (about
    ``sqrt(sigma lambda_max)``) times the domain's cost per point and step
    (stencil, CSR, or CSR with consistent-mass solves), or, where that is
    estimated dearer and the degree is large, the few surviving low modes
    (:func:`hksmooth.solvers.exact.exact_path`).

    Returns
    -------
    dict
        ``spectral_s``, ``exact_s``, ``spectral_bytes``, ``exact_bytes``, ``n_modes``,
        ``degree`` (-1: low modes), ``cached``, and ``n_modes_at_least``: ``True`` when
        ``n_modes`` and ``spectral_s`` are lower bounds (the count for a domain of one
        piece, enough to rule spectral out).
    """
    sigmas, _ = check_sigmas(sigma)
    n = domain.n_points
    s_min, s_max = float(sigmas.min()), float(sigmas.max())
    cached = bool(cache) and cached_basis_exists(domain, None, bc=bc, lumped=lumped, sigma=s_min, tol=tol,
                                                 cache_dir=cache_dir)

    def spectral_cost(k):
        seconds, nbytes = estimate_eigen_cost(n, k, dense=eigen_solve_is_dense(n, k), dim=domain.dim)
        if cached:
            seconds = 0.0
        elif (n > DENSE_MAX_POINTS and k > SPECTRAL_MAX_FRACTION * n) or nbytes > default_memory_budget():
            seconds = math.inf
        return seconds + 4e-9 * n * k, nbytes  # the projection and expansion

    lam_max = domain.spectral_upper_bound(domain.effective_bc(bc), lumped=lumped)
    degrees, _ = chebyshev_degree(np.array([s_max]), lam_max, tol, max_degree=degree_terms(s_max, lam_max))
    path, exact = exact_path(domain, int(degrees[0]), s_max, tol, lumped=lumped)
    degree = int(degrees[0]) if path == "chebyshev" else -1
    # the cost grows with the mode count: when the count for a single piece already
    # costs more than the exact method, the domain's pieces need not be searched
    k = estimate_n_modes(domain, s_min, tol, pieces=1)
    spectral, nbytes = spectral_cost(k)
    at_least = spectral > exact
    if not at_least:
        k = estimate_n_modes(domain, s_min, tol)
        spectral, nbytes = spectral_cost(k)
    return {"spectral_s": spectral, "exact_s": exact, "spectral_bytes": nbytes,
            "exact_bytes": domain.exact_memory_bytes(lumped, n_sigmas=sigmas.size), "n_modes": k,
            "degree": degree, "cached": cached, "n_modes_at_least": at_least}


def choose_method(domain, sigma, *, tol: float = 1e-6, n_eigs=None, method: str = "auto", bc: str = "neumann",
                  lumped=None, cache: bool = False, cache_dir=None):
    """Resolve ``method='auto'`` for a domain and bandwidth(s): the cheaper by estimated cost.

    Spectral when ``n_eigs`` is given; otherwise the method with the smaller
    estimate of :func:`estimate_method_costs` (a cached basis makes spectral
    free).  Both smooth the same discrete heat equation, so the choice changes
    the cost, never the answer beyond ``tol``.  Spectral needs a clear win:
    an estimate below :data:`AUTO_SPECTRAL_MARGIN` times the exact one, and
    eigenfunctions of at most :data:`AUTO_MEMORY_RATIO` times the exact
    method's memory (unless the basis is cached, or it needs less than
    :data:`AUTO_MEMORY_FLOOR`); a method the memory budget refuses is never
    chosen.

    Returns
    -------
    method : {'spectral', 'exact'}
    reason : str
    """
    check_method(method)
    if method == "exact" and n_eigs is not None:
        raise InputDataError("n_eigs applies to the spectral method only (the exact method uses no modes)")
    if method != "auto":
        return method, f"method {method} requested"
    if n_eigs is not None:
        return "spectral", f"n_eigs = {n_eigs} given"
    cost = estimate_method_costs(domain, sigma, tol=tol, bc=bc, lumped=lumped, cache=cache, cache_dir=cache_dir)

    def said(seconds):
        return "not feasible" if not math.isfinite(seconds) else f"~{seconds:.2g} s"

    modes = f"{'>= ' if cost['n_modes_at_least'] else ''}{cost['n_modes']} modes"
    spectral = f"spectral {said(cost['spectral_s'])} ({modes}{', cached basis' if cost['cached'] else ''})"
    exact = (f"exact {said(cost['exact_s'])} (" +
             (f"Chebyshev degree {cost['degree']})" if cost["degree"] >= 0 else "low modes)"))
    memory_ratio = cost["spectral_bytes"] / max(cost["exact_bytes"], 1)
    if math.isfinite(cost["spectral_s"]) and cost["spectral_s"] < AUTO_SPECTRAL_MARGIN * cost["exact_s"]:
        if cost["cached"] or memory_ratio <= AUTO_MEMORY_RATIO or cost["spectral_bytes"] <= AUTO_MEMORY_FLOOR:
            return "spectral", f"estimated {spectral} < {exact}"
        return "exact", (f"estimated {spectral} < {exact}, but the eigenfunctions need {memory_ratio:.0f}x the "
                         "exact method's memory")
    return "exact", f"estimated {exact} <= {spectral}"


def heat_kernel_smooth(
    values,
    basis,
    sigma,
    *,
    method: str = "auto",
    bc: str = "neumann",
    lumped=None,
    tol: float = 1e-6,
    n_eigs=None,
    return_info: bool = False,
    cache: bool = False,
    cache_dir=None,
    allow_truncation: bool = False,
):
    """Smooth values with the heat kernel of a domain.

    Parameters
    ----------
    values : array_like, shape (n,) or (n, m)
        One value (or ``m`` signals) per point.
    basis : Eigenbasis or Domain
        An eigenbasis (from :func:`hksmooth.compute_eigenbasis`): smoothing is
        spectral with it, or exact on its domain, bc and mass with
        ``method='exact'``.  A domain: ``method`` decides (``'auto'`` picks by
        the estimated mode count, see :func:`choose_method`).
    sigma : float or sequence of float
        Bandwidth(s), diffusion time in length^2 (``sigma = 0``, spectral only,
        is the projection onto the basis).
    method : {'auto', 'spectral', 'exact'}
        ``'spectral'``: ``Psi exp(-sigma Lambda) Psi.T A f`` (truncation error
        ``exp(-sigma lambda_k)``); ``'exact'``: Chebyshev action of
        ``expm(-sigma A^-1 C)``, no eigenvectors (error below ``tol``).  With
        an eigenbasis, ``'auto'`` means spectral.
    bc : {'neumann', 'dirichlet'}
        Boundary condition when ``basis`` is a domain (an eigenbasis has its own).
    lumped : bool or None
        Mass when ``basis`` is a domain: ``None`` the domain's default
        (consistent for meshes, diagonal for voxels and graphs), the same for
        every method.  An eigenbasis has its own.
    tol : float
        Truncation weight for the automatic mode count (spectral) or error
        bound (exact), relative, in the mass norm.
    n_eigs : int, optional
        Modes of the spectral basis computed for a domain.  When their error
        bound ``exp(-sigma lambda_k)`` exceeds ``tol`` the smoothing is refused
        (:class:`~hksmooth.errors.TruncationError`) unless ``allow_truncation``.
    return_info : bool
        Also return a :class:`SmoothingInfo`.
    cache, cache_dir
        Read and write the eigenbasis computed for a domain in the on-disk
        cache (see :func:`hksmooth.compute_eigenbasis`).
    allow_truncation : bool
        Accept, by name, a basis of ``n_eigs`` modes whose error bound exceeds
        ``tol`` (a warning is logged and ``info.error_estimate`` holds the
        bound).  An :class:`~hksmooth.Eigenbasis` given as ``basis`` is the
        caller's own truncation (the weighted Fourier series of the papers):
        it is never refused, and a bound above ``1e-2`` is logged as a warning.

    Returns
    -------
    result : ndarray
        Shape of ``values``; with a sequence of sigmas, a trailing axis of
        length ``len(sigma)``.
    info : SmoothingInfo
        Only with ``return_info=True``.
    """
    t0 = time.perf_counter()
    check_method(method)
    tol = check_tol(tol)
    lumped = check_lumped(lumped)
    if isinstance(basis, Eigenbasis):
        domain = basis.domain
        bc, lumped = basis.bc, basis.lumped
        if method == "exact":
            if domain is None:
                raise InputDataError("method='exact' needs the basis's domain; pass the Domain instead")
            reason = "method exact requested"
        else:
            method, reason = "spectral", "an eigenbasis was given"
        n_points = basis.n_points
    elif isinstance(basis, Domain):
        domain = basis
        bc = domain.effective_bc(check_bc(bc))
        lumped = domain.resolve_lumped(lumped)
        method, reason = choose_method(domain, sigma, tol=tol, n_eigs=n_eigs, method=method, bc=bc, lumped=lumped,
                                       cache=cache, cache_dir=cache_dir)
        n_points = domain.n_points
        basis = None
    else:
        raise InputDataError(f"basis must be an Eigenbasis or a Domain, got {type(basis).__name__}")
    sigmas, scalar = check_sigmas(sigma, allow_zero=(method == "spectral"))
    # everything is validated before any slow step (eigen-solve or operator assembly)
    f = check_values(values, n_points, min_columns=1)

    if method == "exact":
        out, xinfo = heat_apply(domain, f, sigmas if not scalar else float(sigmas[0]), bc=bc, lumped=lumped, tol=tol)
        info = _exact_info(xinfo, sigmas, reason, time.perf_counter() - t0, domain)
    else:
        if basis is None:
            positive = sigmas[sigmas > 0]
            if n_eigs is None and positive.size == 0:
                raise InputDataError("sigma = 0 needs n_eigs (the projection onto how many modes?)")
            basis = compute_eigenbasis(
                domain, n_eigs, bc=bc, lumped=lumped, sigma=None if n_eigs is not None else float(positive.min()),
                tol=tol, cache=cache, cache_dir=cache_dir,
            )
            check_truncation(basis, sigmas[sigmas > 0], tol, allow_truncation=allow_truncation)
        else:
            _warn_truncation(basis, basis.truncation_error(sigmas))
        out = basis.smooth(f, sigmas)
        info = _spectral_info(basis, sigmas, reason, time.perf_counter() - t0)
        out = out[..., 0] if scalar else out
    info = _keep_bounds(out, f, info)
    _log_info(info)
    return (out, info) if return_info else out


def keep_maximum_principle(out, values, *, bc: str) -> float:
    """Keep a smoothing of a monotone pair within the bounds its exact solution obeys, in place.

    Applied to the exact (Chebyshev) method's results of monotone pairs by
    :func:`heat_kernel_smooth`, :class:`HeatSmoother` and
    :func:`hksmooth.smooth_image`.  For a monotone pair ``exp(-sigma A^-1 C)``
    is entrywise non-negative with
    row sums 1 (Neumann) or at most 1 (Dirichlet), so each column of the exact
    result lies in ``[min f, max f]`` (Neumann) or ``[min(f, 0), max(f, 0)]``
    (Dirichlet): positivity (Theorem 4.5) and the maximum principle (4.7).  An
    approximation (the Chebyshev polynomial, a truncated expansion) can leave
    that interval by its error, about ``tol``; setting such a value to the
    nearest bound moves it towards the exact value, never away, so every
    error bound still holds.  Only for monotone pairs: a FEM pair's exact
    result does leave the interval.

    Parameters
    ----------
    out : ndarray, shape (n,), (n, m), (n, s) or (n, m, s)
        The smoothed values (a trailing axis per sigma when ``values`` is
        ``(n, m)`` and ``out`` has one more axis, or ``values`` is ``(n,)``
        and ``out`` is ``(n, s)``).
    values : ndarray, shape (n,) or (n, m)
        The data smoothed.
    bc : {'neumann', 'dirichlet'}

    Returns
    -------
    float
        The largest change, relative to ``max |values|`` (0 if none).
    """
    f = np.asarray(values)
    f2 = f.reshape(f.shape[0], -1)
    lo, hi = f2.min(axis=0), f2.max(axis=0)
    if bc == "dirichlet":
        lo, hi = np.minimum(lo, 0.0), np.maximum(hi, 0.0)
    view = out.reshape(out.shape[0], f2.shape[1], -1)  # (n, m, s)
    lo = lo.astype(out.dtype)[None, :, None]
    hi = hi.astype(out.dtype)[None, :, None]
    below = np.max(lo - view, initial=0.0)
    above = np.max(view - hi, initial=0.0)
    moved = float(max(below, above))
    if moved > 0:
        np.clip(view, lo, hi, out=view)
    scale = float(np.abs(f2).max(initial=0.0))
    return moved / scale if scale > 0 else 0.0


def _keep_bounds(out, values, info):
    """:func:`keep_maximum_principle` on a monotone pair's exact-method result; the info with the correction.

    Not on the spectral method's: a truncated expansion conserves the integral exactly (it keeps the
    constant modes), which moving values would break, and it leaves the bounds only by its truncation.
    """
    if not info.monotone or info.method == "spectral":
        return info
    moved = keep_maximum_principle(out, values, bc=info.bc)
    if moved > 0:
        logger.debug("kept the maximum principle: moved values by up to %.3g of the data's range", moved)
    return replace(info, bound_correction=moved)


def _operator_fields(domain, bc, lumped) -> dict:
    """``operator`` and ``monotone`` of :class:`SmoothingInfo` for a domain (empty without one)."""
    if domain is None:
        return {}
    return {"operator": domain.operator_name(lumped), "monotone": domain.is_monotone(bc, lumped=lumped)}


def _spectral_info(basis, sigmas, reason, elapsed) -> SmoothingInfo:
    """The :class:`SmoothingInfo` of a spectral smoothing with ``basis``."""
    err = basis.truncation_error(sigmas)
    return SmoothingInfo(
        method="spectral",
        sigma=sigmas,
        error_estimate=err,
        bc=basis.bc,
        lumped=basis.lumped,
        n_eigs=basis.n_eigs,
        elapsed=elapsed,
        reason=reason,
        inertia=basis.inertia,
        **_operator_fields(basis.domain, basis.bc, basis.lumped),
    )


def check_truncation(basis, sigmas, tol: float, *, allow_truncation: bool = False) -> np.ndarray:
    """The error bound of spectral smoothing with ``basis`` at ``sigmas``; refused above ``tol``.

    Parameters
    ----------
    basis : Eigenbasis
    sigmas : array_like of float
        Bandwidths (length^2).
    tol : float
        Tolerance on the relative error bound ``exp(-sigma lambda_k)`` (mass norm).
    allow_truncation : bool
        Accept a bound above ``tol`` (logged as a warning) instead of raising.

    Returns
    -------
    ndarray
        :meth:`Eigenbasis.truncation_error <hksmooth.Eigenbasis.truncation_error>` at ``sigmas``.

    Raises
    ------
    TruncationError
        The bound exceeds ``tol`` and ``allow_truncation`` is false.
    """
    sigmas = np.atleast_1d(np.asarray(sigmas, dtype=float))
    err = basis.truncation_error(sigmas) if sigmas.size else np.zeros(0)
    if not err.size or float(err.max()) <= tol:
        return err
    i = int(np.argmax(err))
    bound, sigma = float(err[i]), float(sigmas[i])
    text = (f"{basis.n_eigs} modes (lambda_k = {float(basis.eigenvalues[-1]):.4g}) leave a truncation error bound "
            f"exp(-sigma lambda_k) = {bound:.3g} at sigma {sigma:.6g}, above tol {tol:g}")
    if allow_truncation:
        logger.warning("truncated basis accepted (allow_truncation): %s", text)
        return err
    more = ""
    domain = basis.domain
    if domain is not None and domain.dim in (2, 3):
        more = f" (about {estimate_n_modes(domain, sigma, tol)} by Weyl's law)"
    raise TruncationError(
        f"{text}: give more modes{more}, leave n_eigs out (the count then follows from sigma and tol), use the "
        "exact method, or accept the truncated result by name (allow_truncation=True, --allow-truncation)",
        bound=bound, tol=tol,
    )


def _warn_truncation(basis, err):
    if basis.eigenvalues.size and not basis.complete and np.any(err > 1e-2):
        logger.warning(
            "truncated basis: exp(-sigma lambda_k) = %.3g is large; use more modes or a larger sigma",
            float(np.max(err)),
        )


def _exact_info(xinfo, sigmas, reason, elapsed, domain) -> SmoothingInfo:
    """The :class:`SmoothingInfo` of an exact smoothing from its :class:`~hksmooth.solvers.exact.ExactInfo`."""
    return SmoothingInfo(
        method=xinfo.method,
        sigma=sigmas,
        error_estimate=np.asarray(xinfo.error_estimate, dtype=float),
        bc=xinfo.bc,
        lumped=xinfo.lumped,
        degree=int(xinfo.degree),
        n_eigs=xinfo.n_modes,
        elapsed=elapsed,
        reason=reason,
        **_operator_fields(domain, xinfo.bc, xinfo.lumped),
    )


def _log_info(info: SmoothingInfo):
    logger.info(
        "%s smoothing (%s, %s operators%s): sigma %s, %s, error <= %s, %.3f s",
        info.method,
        info.reason,
        info.operator or f"{info.mass} mass",
        {True: ", monotone", False: ", not monotone", None: ""}[info.monotone],
        np.array2string(info.sigma, precision=4),
        f"{info.n_eigs} modes" if info.method == "spectral" else f"Chebyshev degree {info.degree}",
        np.array2string(info.error_estimate, precision=2),
        info.elapsed,
    )


class HeatSmoother:
    """Reusable heat-kernel smoothing of one domain at one bandwidth.

    The method is chosen once (:func:`choose_method`) and its expensive part
    is built once, on construction: the eigenbasis (spectral) or the exact
    heat operator (:class:`~hksmooth.solvers.exact.ExactHeatSmoother`).  Each
    :meth:`smooth` then costs one projection or one Chebyshev recurrence.  The
    object pickles, so a cohort sends one to every worker
    (:func:`hksmooth.smooth_cohort`).

    Parameters
    ----------
    domain : Domain
    sigma : float
        Bandwidth, diffusion time in length^2 (positive).
    method : {'auto', 'spectral', 'exact'}
        As in :func:`heat_kernel_smooth`.
    bc : {'neumann', 'dirichlet'}
    lumped : bool or None
        Mass (``None``: the domain's default), the same for every method.
    tol : float
        Truncation weight (spectral) or relative error bound (exact).
    n_eigs : int, optional
        Modes of the spectral basis (default from ``sigma`` and ``tol``).
    dtype : {numpy.float64, numpy.float32}
        Arithmetic of the exact method.
    memory_budget : int, optional
        Bytes allowed for the eigenfunctions.
    cache, cache_dir
        On-disk cache of the eigenbasis (see :func:`hksmooth.compute_eigenbasis`).
    allow_truncation : bool
        Accept a basis whose error bound ``exp(-sigma lambda_k)`` exceeds ``tol``
        (``n_eigs`` too small for ``sigma``); without it
        :class:`~hksmooth.errors.TruncationError` is raised (see :func:`check_truncation`).

    Attributes
    ----------
    method : {'spectral', 'exact'}
        The method chosen; ``reason`` says why.
    basis : Eigenbasis or None
        The eigenbasis of the spectral method.
    exact : ExactHeatSmoother or None
        The operator of the exact method.
    timings : dict
        Seconds of the construction (``'eigenbasis'`` or ``'assembly_exact'``).
    """

    def __init__(self, domain, sigma, *, method: str = "auto", bc: str = "neumann", lumped=None, tol: float = 1e-6,
                 n_eigs=None, dtype=np.float64, memory_budget=None, cache: bool = False, cache_dir=None,
                 allow_truncation: bool = False):
        if not isinstance(domain, Domain):
            raise InputDataError(f"domain must be a hksmooth.Domain, got {type(domain).__name__}")
        self.sigma = check_sigma(sigma, what="HeatSmoother")
        self.tol = check_tol(tol)
        self.dtype = check_dtype(dtype)
        self.domain = domain
        self.bc = domain.effective_bc(check_bc(bc))
        self.lumped = domain.resolve_lumped(check_lumped(lumped))
        self.method, self.reason = choose_method(domain, self.sigma, tol=self.tol, n_eigs=n_eigs, method=method,
                                                 bc=self.bc, lumped=self.lumped, cache=cache, cache_dir=cache_dir)
        self.basis = self.exact = None
        self.timings = {}
        t0 = time.perf_counter()
        if self.method == "spectral":
            self.basis = compute_eigenbasis(
                domain, n_eigs, bc=self.bc, lumped=self.lumped, sigma=self.sigma, tol=self.tol,
                memory_budget=memory_budget, cache=cache, cache_dir=cache_dir,
            )
            self.timings["eigenbasis"] = time.perf_counter() - t0
            check_truncation(self.basis, self.sigma, self.tol, allow_truncation=allow_truncation)
        else:
            self.exact = ExactHeatSmoother(domain, bc=self.bc, lumped=self.lumped, dtype=self.dtype)
            self.exact.lambda_max  # builds the single-signal operator now, not on the first subject
            self.timings["assembly_exact"] = self.exact.assembly_seconds

    @property
    def n_points(self) -> int:
        return self.domain.n_points

    def smooth(self, values, *, sigmas=None):
        """Smooth values with the heat kernel at :attr:`sigma` (or at several bandwidths).

        Parameters
        ----------
        values : array_like, shape (n,) or (n, m)
            One value (or ``m`` signals) per point of the domain, finite.
        sigmas : sequence of float, optional
            Several bandwidths, each at least :attr:`sigma` (the eigenbasis
            was computed for the smallest; the exact method takes any).

        Returns
        -------
        result : ndarray
            Shape of ``values`` (float64; ``dtype`` for the exact method);
            with ``sigmas``, a trailing axis of length ``len(sigmas)``.
        info : SmoothingInfo
            For every bandwidth (``info.sigma``, ``info.error_estimate``).
        """
        t0 = time.perf_counter()
        several = sigmas is not None
        sigmas = np.array([self.sigma]) if not several else check_sigmas(sigmas)[0]
        if self.basis is not None:
            f = check_values(values, self.n_points, min_columns=1)
            out = self.basis.smooth(f, sigmas)
            info = _spectral_info(self.basis, sigmas, self.reason, time.perf_counter() - t0)
        else:
            out, xinfo = self.exact.apply(values, sigmas, tol=self.tol)
            info = _exact_info(xinfo, sigmas, self.reason, time.perf_counter() - t0, self.domain)
        info = _keep_bounds(out, values, info)  # every bandwidth's column at once (the trailing axis)
        return (out if several else out[..., 0]), info
