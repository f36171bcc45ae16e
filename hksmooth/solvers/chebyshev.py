"""Chebyshev expansion of the heat semigroup ``exp(-sigma x)`` on ``[0, lambda_max]``.

``K_sigma * f = expm(-sigma A^-1 C) f``.  ``A^-1 C`` is self-adjoint in the
``A`` inner product with spectrum in ``[0, lambda_max]`` (for a lumped mass
``M`` it is similar to the symmetric ``S = M^-1/2 C M^-1/2``), so

    K_sigma * f  ~  p_d(A^-1 C) f,

where ``p_d`` is the degree-``d`` Chebyshev truncation of ``exp(-sigma x)``.
With ``x = lambda_max (1 + t) / 2`` and ``a = sigma lambda_max / 2``,

    exp(-a (1 + t)) = sum_k c_k T_k(t),  c_0 = e^-a I_0(a),
    c_k = 2 (-1)^k e^-a I_k(a)  (k >= 1),

with ``I_k`` the modified Bessel functions (:func:`scaled_bessel_i` computes
``e^-a I_k(a)`` without overflow, by Miller's backward recurrence).  Since ``|T_k| <= 1`` on the spectrum, the
relative error in the mass norm is at most the coefficient tail
``sum_{k > d} |c_k|``; the degree is the smallest for which that tail plus a
bound on the rounding error of the three-term recurrence (in the working
precision; it dominates in float32) and on the error of any inner solve is
below ``tol``.  ``lambda_max`` is an upper bound, never below the true
largest eigenvalue.  Several bandwidths share one recurrence (only the
coefficients differ) and many signals are processed as one block.

The operators that apply one step of the recurrence are in
:mod:`hksmooth.solvers.operators`.
"""

from __future__ import annotations

import logging
import math

import numpy as np

__all__ = [
    "chebyshev_heat_coefficients",
    "scaled_bessel_i",
    "coefficient_tails",
    "rounding_bounds",
    "chebyshev_degree",
    "chebyshev_plan",
    "chebyshev_apply",
    "MAX_DEGREE",
]

logger = logging.getLogger(__name__)

#: the largest Chebyshev degree ever used (the coefficient arrays); the exact method chooses between
#: the Chebyshev and the low-mode path by estimated cost below it (:func:`hksmooth.solvers.exact.exact_path`)
MAX_DEGREE = 100_000


def degree_terms(sigma, lambda_max: float, cap: int = MAX_DEGREE) -> int:
    """Coefficients enough for any tolerance down to rounding: ``e^-a I_k(a)`` decays like
    ``exp(-k^2 / (2a))`` for ``a = sigma lambda_max / 2``, below ``1e-16`` from ``k = 8.6 sqrt(a)``;
    with a margin, ``13 sqrt(a) + 100``, at most ``cap``."""
    a = 0.5 * float(np.max(sigma)) * float(lambda_max)
    if not np.isfinite(a):
        return int(cap)
    return int(min(cap, math.ceil(13.0 * math.sqrt(max(a, 0.0))) + 100))
#: at most this many scalars per state vector; more columns are done in batches
_BATCH_SCALARS = 1 << 25


#: Miller's recurrence up to this argument (its length grows like sqrt(a)); scipy.special above
MILLER_MAX_ARGUMENT = 1e6


def scaled_bessel_i(n_terms: int, a) -> np.ndarray:
    """``e^-a I_k(a)`` for ``k = 0 .. n_terms - 1`` and every ``a >= 0``, ``(n_terms, s)``.

    Miller's algorithm in ratio form: ``rho_k = I_k / I_{k-1} = 1 / (2k / a +
    rho_{k+1})`` run downwards from far beyond the last significant order
    (where ``e^-a I_k(a) ~ exp(-k^2 / 2a)`` is below 1e-17: ``9 sqrt(a) + 60``),
    the direction in which the recurrence is stable, with no overflow; then
    ``I_k = I_0 rho_1 ... rho_k`` normalised by ``e^a = I_0(a) + 2 sum_k I_k(a)``.
    Agrees with ``scipy.special.ive`` to about 1e-12 relative
    (``tests/test_exact.py``); computed here so that a smoothing run need not
    import scipy.special (0.1 s of start-up).  For ``a`` above
    :data:`MILLER_MAX_ARGUMENT`, ``scipy.special.ive``.
    """
    a = np.atleast_1d(np.asarray(a, dtype=float))
    out = np.zeros((n_terms, a.size))
    if n_terms == 0:
        return out
    big = a > MILLER_MAX_ARGUMENT
    if big.any():
        from scipy.special import ive

        out[:, big] = ive(np.arange(n_terms)[:, None], a[None, big])
    small = np.flatnonzero(~big)
    out[0, small[a[small] == 0.0]] = 1.0
    cols = small[a[small] > 0.0]
    if cols.size == 0:
        return out
    x = a[cols]
    top = int(max(n_terms, math.ceil(9.0 * math.sqrt(float(x.max())) + 60.0)))
    rho = np.zeros((top + 2, cols.size))
    two_over = 2.0 / x
    for k in range(top, 0, -1):
        rho[k] = 1.0 / (k * two_over + rho[k + 1])
    products = np.cumprod(rho[1 : top + 1], axis=0)  # I_k / I_0, k = 1 .. top
    i0 = 1.0 / (1.0 + 2.0 * products.sum(axis=0))  # e^-a I_0(a)
    out[0, cols] = i0
    out[1:, cols] = products[: n_terms - 1] * i0
    return out


def chebyshev_heat_coefficients(sigma, lambda_max: float, n_terms: int) -> np.ndarray:
    """Chebyshev coefficients of ``exp(-sigma x)`` on ``[0, lambda_max]``.

    Parameters
    ----------
    sigma : float or array_like, shape (s,)
        Diffusion times (length^2).
    lambda_max : float
        Right end of the interval (1 / length^2).
    n_terms : int
        Number of coefficients ``c_0 .. c_{n_terms-1}``.

    Returns
    -------
    ndarray, shape (n_terms, s)
        ``exp(-sigma x) = sum_k c_k T_k(2 x / lambda_max - 1)``.
    """
    with np.errstate(over="ignore"):  # sigma lambda_max beyond the float range: capped (no term is kept)
        a = np.minimum(0.5 * np.atleast_1d(np.asarray(sigma, dtype=float)) * float(lambda_max), 1e300)
    c = 2.0 * scaled_bessel_i(n_terms, a)
    c[1::2] *= -1.0
    c[0] *= 0.5
    return c


def coefficient_tails(sigmas, lambda_max, n_terms):
    """Coefficients (n_terms, s) and tails ``tail[d] = sum_{k > d} |c_k|`` (n_terms, s)."""
    c = chebyshev_heat_coefficients(sigmas, lambda_max, n_terms + 1)
    absc = np.abs(c)
    # sum over k > n_terms: the ratio |c_{k+1} / c_k| = I_{k+1}(a) / I_k(a) is
    # decreasing in k and below 1 there, so a geometric series bounds the rest
    last = absc[-1]
    ratio = np.divide(absc[-1], absc[-2], out=np.zeros_like(last), where=absc[-2] > 0)
    rest = np.where(ratio < 1.0, last / np.maximum(1.0 - ratio, 1e-300), np.inf)
    rest = np.where(last == 0.0, 0.0, rest)
    tails = np.cumsum(absc[::-1], axis=0)[::-1]  # tails[j] = sum_{k >= j} (up to n_terms)
    tails = tails[1:] + (rest - last)[None, :]  # tails[d] = sum_{k > d}
    return c[:n_terms], np.maximum(tails, 0.0)


def rounding_bounds(c, unit, terms_per_row, rho, local_error=0.0):
    """Bound on the rounding error of the recurrence, relative, per degree.

    The computed ``T_{k+1} = 2 S~ T_k - T_{k-1}`` carries a local error
    ``||delta_k|| <= gamma_q (2 rho + 1) ||g||`` (``q`` the terms summed per row,
    ``rho = || |S~| ||`` the row-sum norm of the absolute scaled operator); it
    propagates through ``U_{j-k-1}(S~)`` whose norm is at most ``j - k``, so
    ``||e_j|| <= j (j + 1) / 2 ||delta||``.  Add the error of the accumulation
    of ``sum c_j T_j`` and of scaling the data.  ``local_error`` is a further
    relative error per step (an inner solve's), propagated the same way.

    Returns
    -------
    ndarray, shape (n_terms, s): the bound for degree ``d`` in row ``d``.
    """
    j = np.arange(c.shape[0], dtype=float)[:, None]
    q = terms_per_row + 3
    gamma = q * unit / (1.0 - q * unit)
    absc = np.abs(c)
    prop = np.cumsum(absc * j * (j + 1) / 2.0, axis=0)
    acc = np.cumsum(absc, axis=0) * (j + 2.0) * unit
    return (gamma * (2.0 * rho + 1.0) + local_error) * prop + acc + 4.0 * unit


def chebyshev_degree(sigma, lambda_max, tol=1e-8, *, dtype=np.float64, terms_per_row=7, rho=1.0,
                     max_degree=MAX_DEGREE, local_error=0.0):
    """Smallest Chebyshev degree whose error bound is below ``tol``.

    Parameters
    ----------
    sigma : float or array_like, shape (s,)
        Diffusion times (length^2).
    lambda_max : float
        Upper bound on the spectrum (1 / length^2).
    tol : float
        Bound on the relative error in the mass norm.
    dtype : {float64, float32}
        Arithmetic of the recurrence (sets the rounding term).
    terms_per_row : int
        Nonzeros per row of the operator (rounding term).
    rho : float
        Row-sum norm of ``|S~|`` (1 for voxel graphs).
    max_degree : int
        Largest degree considered.

    Returns
    -------
    degrees : ndarray of int, shape (s,)
        Per sigma; ``-1`` where even ``max_degree`` does not reach ``tol``
        because of the coefficient tail (the caller switches to low modes).
    bounds : ndarray, shape (s,)
        Error bound at that degree (at ``max_degree`` where the degree is -1).
    """
    sigmas = np.atleast_1d(np.asarray(sigma, dtype=float))
    n_terms = max_degree + 1
    c, tails = coefficient_tails(sigmas, lambda_max, n_terms)
    unit = float(np.finfo(np.dtype(dtype)).eps) / 2.0
    degrees, bounds, _, _ = _plan(sigmas, c, tails, unit, tol, dtype, terms_per_row, rho, local_error)
    return degrees, bounds


def chebyshev_plan(sigmas, lambda_max, tol, *, dtype=np.float64, terms_per_row=7, rho=1.0,
                   max_degree=MAX_DEGREE):
    """Degrees, bounds, coefficients and tails of one computation, from the same arrays.

    What :func:`chebyshev_degree` chooses, together with the coefficients
    ``(max_degree + 1, s)`` and coefficient tails it chose them from, so that
    the error a caller reports is the bound the degree was chosen by (a tail
    recomputed from fewer terms is a looser bound and can exceed ``tol``).
    """
    sigmas = np.atleast_1d(np.asarray(sigmas, dtype=float))
    c, tails = coefficient_tails(sigmas, lambda_max, max_degree + 1)
    unit = float(np.finfo(np.dtype(dtype)).eps) / 2.0
    degrees, bounds, _, _ = _plan(sigmas, c, tails, unit, tol, dtype, terms_per_row, rho, 0.0)
    return degrees, bounds, c, tails


def _plan(sigmas, c, tails, unit, tol, dtype, terms_per_row, rho, local_error):
    rnd = rounding_bounds(c, unit, terms_per_row, rho, local_error)
    total = tails + rnd
    degrees = np.empty(sigmas.size, dtype=int)
    bounds = np.empty(sigmas.size)
    for i in range(sigmas.size):
        ok = np.flatnonzero(total[:, i] <= tol)
        if ok.size:
            degrees[i] = ok[0]
            bounds[i] = total[ok[0], i]
            continue
        ok = np.flatnonzero(tails[:, i] <= tol)
        if ok.size:  # the rounding floor is above tol: say so, keep the tail at tol
            d = int(ok[0])
            degrees[i] = d
            bounds[i] = total[d, i]
            logger.warning(
                "tol = %.3g is below the %s rounding bound (%.3g) for sigma = %g; "
                "reporting the larger bound (use dtype=float64 for tighter results)",
                tol, np.dtype(dtype).name, bounds[i], sigmas[i],
            )
        else:
            degrees[i] = -1
            bounds[i] = total[-1, i]
    return degrees, bounds, c, tails



def _sweep_size(q_max, left):
    """Steps in the next sweep: at most ``q_max``, leaving two rather than one for the last."""
    q = min(q_max, left)
    if left == q_max + 1 and q_max > 2:
        q = q_max - 1
    return q


def _recur(op, prev, cur, k, d, mb, accs, coefs, *, q_max, owned, bufs=None, chunks=None):
    """Chebyshev vectors ``k .. d`` from ``prev = T_{k-2}``, ``cur = T_{k-1}``, added to the sums:
    in sweeps of up to ``q_max`` steps where the operator has them, single steps otherwise."""
    while k <= d:
        q = _sweep_size(q_max, d - k + 1)
        if q >= 2 and (owned or k > 2):  # q steps per sweep over the memory, in place
            op.step_sweep(prev, cur, mb, accs, coefs[k : k + q])
            if q % 2:  # the newest vector went into prev's array
                prev, cur = cur, prev
            k += q
            continue
        dst = prev if (owned or k > 2) else op.new_state(mb)  # never write the input
        op.step(cur, prev, mb, accs, coefs[k], k=k, out=dst, bufs=bufs, chunks=chunks)
        prev, cur = cur, dst
        k += 1


def chebyshev_apply(op, F, coefs, out, idx):
    """``out[:, :, idx[i]] = sum_k coefs[k, i] T_k(S~) F``, in column batches."""
    n, m = F.shape
    per_col = op.new_state(1).size
    batch = max(1, min(m, op.max_batch_columns, _BATCH_SCALARS // max(per_col, 1)))
    d = coefs.shape[0] - 1
    dt = op.dtype
    # accumulate straight into the result when its layout is the state's
    direct = op.can_alias_output() and batch == m and len(idx) == 1 and out.shape[2] == 1
    for j0 in range(0, m, batch):
        j1 = min(m, j0 + batch)
        mb = j1 - j0
        X, owned = op.initial_state(F[:, j0:j1])
        q_max = getattr(op, "sweep_steps", 0) if mb == 1 else 0
        if q_max >= 2 and owned and d >= 2 and not direct:
            # the first sweep starts the recurrence (T_1 = S T_0) and sets the sums:
            # no separate first step and no pass to initialise them
            accs = [np.empty_like(X) for _ in coefs[0]]
            T = op.new_state(mb)
            q = _sweep_size(q_max, d)
            op.step_sweep(X, T, mb, accs, coefs[1 : q + 1], first=coefs[0])
            # T_q is in T for odd q, in X for even q; the other array holds T_{q-1}
            prev, cur = (X, T) if q % 2 else (T, X)
            _recur(op, prev, cur, q + 1, d, mb, accs, coefs, q_max=q_max, owned=True)
        else:
            if direct:
                accs = [out.reshape(-1)]
                np.multiply(X, dt.type(coefs[0, 0]), out=accs[0])
            else:
                accs = [X * dt.type(c) for c in coefs[0]]
            if d >= 1:
                chunks = op.make_chunks(mb)
                bufs = op.make_buffers(mb)
                T = op.new_state(mb)
                op.step(X, None, mb, accs, coefs[1], k=1, out=T, bufs=bufs, chunks=chunks)
                _recur(op, X, T, 2, d, mb, accs, coefs, q_max=q_max, owned=owned, bufs=bufs, chunks=chunks)
        if not direct:
            for i, acc in zip(idx, accs):
                op.gather(acc, mb, out[:, j0:j1, i])
