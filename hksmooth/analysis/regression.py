"""Heat-kernel regression (weighted Fourier series; Chung and Wang, Theorem 5.2).

The heat-kernel regression of data ``Y`` on the first ``k`` eigenfunctions of
a domain is

    ``Y_hat = sum_j exp(-lambda_j sigma) <Y, psi_j> psi_j``,

the minimiser of the heat-kernel weighted squared error (Theorem 5.2)

    ``J(beta) = int int K_sigma(p, q) |Y(q) - sum_j beta_j psi_j(p)|^2 dmu(q) dmu(p)``

with mass-weighted inner products ``<Y, psi_j> = psi_j.T A Y``, *when the
kernel integrates to 1* (``int K_sigma(p, q) dmu(q) = 1``: Neumann
conditions).  At ``sigma = 0`` it is the least-squares Fourier fit in the
mass-weighted norm; with a complete basis and ``sigma = 0`` it reproduces
``Y`` exactly.  Because the basis is mass-orthonormal, the residual norms of
all truncations follow from the coefficients alone, which makes the
degree-selection curves cheap.

Under Dirichlet conditions heat leaves through the boundary: the kernel's
integral ``kappa(p) = (K_sigma * 1)(p)`` is below 1 and the weighted Fourier
coefficients are not the minimiser of ``J`` (up to 44 % above its minimum,
and more for large ``sigma``).  :func:`heat_kernel_regression` returns the
minimiser of ``J`` on every basis: ``beta = G^-1 (exp(-lambda sigma) <Y, psi>)``
with ``G = Psi.T A diag(kappa) Psi`` (``G = I`` under Neumann conditions,
where nothing changes).  ``kappa`` is the exact heat of the constant 1 on
the basis's domain (:func:`hksmooth.solvers.exact.heat_apply`, relative error
below ``1e-10``), or the basis's own kernel for a complete basis (or one
without a domain).  The weighted Fourier coefficients, the spectral heat-kernel
smoothing ``K_sigma * Y`` of the data, are ``exp(-lambda sigma) *
fourier_coefficients``.

Degree selection (:func:`select_degree`) offers two documented criteria:

* ``'gcv'``: generalised cross-validation of the linear smoother
  ``S_k = Psi_k W_k Psi_k.T A`` (``trace S_k = sum_{j<k} exp(-lambda_j sigma)``),
  ``GCV(k) = (||Y - S_k Y||_A^2 / |Omega|) / (1 - trace(S_k) / n)^2``; the
  minimum is chosen.
* ``'ftest'``: the sequential F-test of the least-squares fits (sigma = 0):
  the modes of the next eigenvalue cluster are added while the F statistic
  ``((RSS_k - RSS_k') / (k' - k)) / (RSS_k' / (n - k'))`` is significant at
  ``alpha``; the degree is the last significant one.  The F distribution is
  exact for Gaussian i.i.d. noise and a uniform mass (voxel grids) and
  approximate otherwise.

A "degree" is a number of modes ``k``; candidate degrees never split a
cluster of repeated eigenvalues.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..solvers.eigen import check_basis, cluster_end
from ..errors import InputDataError
from ..validation import check_sigma, check_values

__all__ = [
    "RegressionFit",
    "heat_kernel_regression",
    "kernel_integral",
    "DegreeSelection",
    "select_degree",
]

logger = logging.getLogger(__name__)

CRITERIA = ("gcv", "ftest")


@dataclass(frozen=True)
class RegressionFit:
    """Result of :func:`heat_kernel_regression`.

    Attributes
    ----------
    coefficients : ndarray, shape (k,) or (k, m)
        The minimiser of the regression objective (see the module docstring):
        ``exp(-lambda_j sigma) <Y, psi_j>`` under Neumann conditions (or
        ``sigma = 0``), ``G^-1`` of those under Dirichlet conditions (data
        units times measure^(1/2)).
    fourier_coefficients : ndarray, shape (k,) or (k, m)
        ``<Y, psi_j> = psi_j.T A Y``.
    fitted : ndarray, shape (n,) or (n, m)
        ``sum_j coefficients_j psi_j``.
    residuals : ndarray, shape (n,) or (n, m)
        ``Y - fitted``.
    r_squared : float or ndarray, shape (m,)
        ``1 - ||residuals||_A^2 / ||Y - mean(Y)||_A^2`` (mass-weighted norms
        and mean; 1 for a constant signal fitted exactly).
    sigma : float
    n_eigs : int
        Modes used.
    eigenvalues : ndarray, shape (k,)
    """

    coefficients: np.ndarray
    fourier_coefficients: np.ndarray
    fitted: np.ndarray
    residuals: np.ndarray
    r_squared: float | np.ndarray
    sigma: float
    n_eigs: int
    eigenvalues: np.ndarray


def _check_n_eigs(n_eigs, basis) -> int:
    if n_eigs is None:
        return basis.n_eigs
    if isinstance(n_eigs, (bool, np.bool_)) or not isinstance(n_eigs, (int, np.integer)):
        raise InputDataError(f"n_eigs must be a positive integer, got {n_eigs!r}")
    if not 1 <= n_eigs <= basis.n_eigs:
        raise InputDataError(f"n_eigs must lie in [1, {basis.n_eigs}] (the basis size), got {n_eigs}")
    return int(n_eigs)


def _mass_norm2(basis, r):
    """``r.T A r`` per column."""
    Ar = basis.mass @ r
    return np.einsum("i...,i...->...", r, Ar)


#: ``sigma lambda_0`` above which the Dirichlet kernel integral is taken from the basis's modes:
#: ``exp(-sigma lambda_0)`` of the exact method would underflow (the minimiser is scaled by it)
_EXACT_KAPPA_MAX_DECAY = 600.0


def kernel_integral(basis, sigma) -> np.ndarray:
    """``kappa(p) = int K_sigma(p, q) dmu(q)`` on the basis's domain, scaled by ``exp(sigma lambda_0)``.

    The heat of the constant 1: 1 under Neumann conditions, below 1 under
    Dirichlet conditions (heat leaves through the boundary).  From a complete
    basis (or one without a domain) its own modes; otherwise the exact method
    on the domain (relative error below ``1e-10``), unless
    ``sigma lambda_0 > 600``, where ``exp(-sigma lambda_0)`` underflows and the
    basis's modes give it to a relative ``exp(-sigma (lambda_k - lambda_0))``.

    Returns
    -------
    ndarray, shape (n_points,)
        ``exp(sigma lambda_0) kappa`` (``lambda_0`` the basis's first eigenvalue).
    """
    s = check_sigma(sigma, allow_zero=True, what="the kernel integral")
    lam = basis.eigenvalues
    lam0 = float(lam[0])
    ones = np.ones(basis.n_points)
    domain = basis.domain
    if basis.complete or domain is None or s * lam0 > _EXACT_KAPPA_MAX_DECAY:
        w = np.exp(-s * (lam - lam0))
        if not basis.complete:
            logger.info("kernel integral from the basis's %d modes (relative error below "
                        "exp(-sigma (lambda_k - lambda_0)) = %.2e)", lam.size, float(w[-1]))
        return basis.expand(w * basis.project(ones))
    from ..solvers.exact import heat_apply

    kappa, _ = heat_apply(domain, ones, s, bc=basis.bc, lumped=basis.lumped, tol=1e-10)
    return kappa * np.exp(s * lam0)


def _kernel_gram(full, basis, s):
    """``(G, w)`` of the regression objective on ``basis`` (the first modes of ``full``), both scaled by
    ``exp(sigma lambda_0)``: ``G = Psi.T A diag(kappa) Psi`` and ``w = exp(-sigma (lambda - lambda_0))``.
    ``G`` is None where the kernel integrates to 1 (Neumann, ``sigma = 0``); ``w`` is then unscaled and the
    minimiser is ``w <Y, psi>``."""
    lam = basis.eigenvalues
    if basis.bc != "dirichlet" or s == 0.0:
        return None, np.exp(-s * lam)
    kappa = kernel_integral(full, s)
    Psi = basis.eigenfunctions
    G = Psi.T @ (basis.mass @ (kappa[:, None] * Psi))
    return 0.5 * (G + G.T), np.exp(-s * (lam - float(lam[0])))


def heat_kernel_regression(values, basis, sigma, *, n_eigs=None) -> RegressionFit:
    """Heat-kernel (weighted Fourier) regression of values on an eigenbasis.

    The minimiser of the heat-kernel weighted squared error over the span of
    the first ``n_eigs`` eigenfunctions (Chung and Wang, Theorem 5.2): the
    weighted Fourier series ``sum_j exp(-lambda_j sigma) <Y, psi_j> psi_j``
    under Neumann conditions; under Dirichlet conditions, where the heat
    kernel integrates to less than 1, the minimiser ``G^-1`` of those
    coefficients (see the module docstring), which differs from heat-kernel
    smoothing.

    Parameters
    ----------
    values : array_like, shape (n,) or (n, m)
        Data ``Y`` at the basis's points (``m`` signals fitted at once).
    basis : Eigenbasis
    sigma : float
        Bandwidth, diffusion time in length^2, ``>= 0``.  ``0`` is the
        least-squares Fourier fit.
    n_eigs : int, optional
        Use the first ``n_eigs`` modes (extended to the end of a cluster of
        repeated eigenvalues); default all modes of the basis.

    Returns
    -------
    RegressionFit
    """
    basis = check_basis(basis)
    s = check_sigma(sigma, allow_zero=True, what="heat-kernel regression")
    k = _check_n_eigs(n_eigs, basis)
    k = cluster_end(basis.eigenvalues, k)
    full = basis
    if k < basis.n_eigs:
        basis = basis.truncate(k)
    Y = check_values(values, basis.n_points)
    lam = basis.eigenvalues
    fourier = basis.project(Y)
    G, w = _kernel_gram(full, basis, s)
    coef = fourier * (w if fourier.ndim == 1 else w[:, None])
    if G is not None:
        import scipy.linalg as la

        coef = la.solve(G, coef, assume_a="pos")
    fitted = basis.expand(coef)
    resid = Y - fitted
    masses = np.asarray(basis.mass.sum(axis=1)).ravel()  # lumped masses (row sums)
    mean = (masses @ Y) / masses.sum()
    sst = np.atleast_1d(_mass_norm2(basis, Y - mean))
    sse = np.atleast_1d(_mass_norm2(basis, resid))
    tiny = 1e-24 * np.maximum(np.atleast_1d(_mass_norm2(basis, Y)), 1e-300)
    r2 = np.empty(sst.shape)
    varying = sst > tiny
    r2[varying] = 1.0 - sse[varying] / sst[varying]
    r2[~varying] = np.where(sse[~varying] <= tiny[~varying], 1.0, 0.0)  # constant signal
    r2 = r2 if Y.ndim == 2 else r2[0]
    r2 = float(r2) if np.ndim(r2) == 0 else r2
    logger.info(
        "heat-kernel regression: %d modes, sigma %g, R^2 %s",
        k,
        s,
        f"{r2:.4f}" if np.ndim(r2) == 0 else np.array2string(r2, precision=4),
    )
    return RegressionFit(
        coefficients=coef,
        fourier_coefficients=fourier,
        fitted=fitted,
        residuals=resid,
        r_squared=r2,
        sigma=s,
        n_eigs=k,
        eigenvalues=lam,
    )


def _gcv_terms(G, w, c, degrees, total):
    """RSS and ``trace S_k`` of the minimiser ``beta_k = G_k^-1 (w c)_k`` for every candidate ``k``.

    ``G_k`` is the leading block of ``G``, so one Cholesky factor serves all:
    with ``M = L^-1``, ``G_k^-1 = M_k.T M_k``, ``beta_k = M_k.T (M w c)_k``,
    ``trace S_k = trace(G_k^-1 W_k)`` the cumulative row sums of ``w_j M_ij^2``,
    and ``RSS_k = ||Y||_A^2 - 2 beta_k.c_k + |beta_k|^2`` (mass-orthonormal modes).
    """
    import scipy.linalg as la

    K = int(degrees[-1])
    L = la.cholesky(G[:K, :K], lower=True)
    M = la.solve_triangular(L, np.eye(K), lower=True)
    z = M @ (w[:K] * c[:K])
    trace = np.cumsum((M**2 * w[None, :K]).sum(axis=1))[degrees - 1]
    rss = np.empty(degrees.size)
    for i, k in enumerate(degrees):
        beta = M[:k, :k].T @ z[:k]
        rss[i] = total - 2.0 * float(beta @ c[:k]) + float(beta @ beta)
    return np.maximum(rss, 0.0), trace


@dataclass(frozen=True)
class DegreeSelection:
    """Result of :func:`select_degree`.

    Attributes
    ----------
    degree : int
        Chosen number of modes.
    criterion : str
        ``'gcv'`` or ``'ftest'``.
    degrees : ndarray of int, shape (c,)
        Candidate degrees (cluster ends).
    curve : ndarray, shape (c,)
        GCV score of every candidate, or for ``'ftest'`` the p-value of adding
        the modes up to that degree to the previous candidate (NaN for the
        first).
    rss : ndarray, shape (c,)
        Mass-weighted residual sum of squares ``||Y - Y_hat_k||_A^2``.
    fit : RegressionFit
        The regression at the chosen degree (and the given sigma).
    """

    degree: int
    criterion: str
    degrees: np.ndarray
    curve: np.ndarray
    rss: np.ndarray
    fit: RegressionFit


def select_degree(values, basis, *, sigma=0.0, criterion: str = "gcv", max_degree=None, alpha: float = 0.05) -> DegreeSelection:
    """Choose the number of modes of a heat-kernel regression.

    Parameters
    ----------
    values : array_like, shape (n,)
        One signal.
    basis : Eigenbasis
    sigma : float
        Bandwidth of the regression (``>= 0``).  GCV uses the smoother at this
        sigma; the F-test uses least-squares fits (see the module docstring).
    criterion : {'gcv', 'ftest'}
    max_degree : int, optional
        Largest candidate number of modes (default: the basis size, at most
        ``n - 2``).
    alpha : float
        Significance level of the F-test.

    Returns
    -------
    DegreeSelection
    """
    from scipy import stats

    basis = check_basis(basis)
    s = check_sigma(sigma, allow_zero=True, what="heat-kernel regression")
    if criterion not in CRITERIA:
        raise InputDataError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    if not 0 < float(alpha) < 1:
        raise InputDataError(f"alpha must lie in (0, 1), got {alpha}")
    Y = check_values(values, basis.n_points)
    if Y.ndim != 1:
        raise InputDataError("select_degree takes one signal of shape (n,)")
    n = basis.n_points
    kmax = _check_n_eigs(max_degree, basis)
    kmax = min(kmax, n - 2)
    if kmax < 1:
        raise InputDataError("the domain has too few points to select a degree")
    lam = basis.eigenvalues
    # candidate degrees: every cluster end up to kmax
    ends = []
    k = 1
    while k <= kmax:
        k = cluster_end(lam, k)
        if k > kmax:
            break
        ends.append(k)
        k += 1
    if not ends:
        raise InputDataError(f"max_degree = {kmax} splits the first eigenvalue cluster; raise max_degree")
    degrees = np.array(ends)
    c = basis.project(Y)
    total = float(_mass_norm2(basis, Y))
    if criterion == "gcv":
        G, w = _kernel_gram(basis, basis, s)
        if G is None:  # the fit is w <Y, psi>
            reduction = np.cumsum((2.0 * w - w**2) * c**2)
            rss = np.maximum(total - reduction[degrees - 1], 0.0)
            trace = np.cumsum(w)[degrees - 1]
        else:
            rss, trace = _gcv_terms(G, w, c, degrees, total)
        denom = (1.0 - trace / n) ** 2
        curve = (rss / float(basis.mass.sum())) / denom
        degree = int(degrees[int(np.argmin(curve))])
    else:
        rss = np.maximum(total - np.cumsum(c**2)[degrees - 1], 0.0)
        curve = np.full(degrees.size, np.nan)
        degree = int(degrees[0])
        stopped = False
        for i in range(1, degrees.size):
            k0, k1 = degrees[i - 1], degrees[i]
            if rss[i] <= 0:
                curve[i] = 0.0
            else:
                F = ((rss[i - 1] - rss[i]) / (k1 - k0)) / (rss[i] / (n - k1))
                curve[i] = float(stats.f.sf(F, k1 - k0, n - k1))
            if not stopped:
                if curve[i] <= alpha:
                    degree = int(k1)
                else:
                    stopped = True
    fit = heat_kernel_regression(Y, basis, s, n_eigs=degree)
    logger.info("degree selection (%s): %d candidate degrees up to %d modes -> %d modes", criterion, degrees.size, kmax, degree)
    return DegreeSelection(degree=degree, criterion=criterion, degrees=degrees, curve=curve, rss=rss, fit=fit)
