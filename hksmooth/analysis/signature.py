"""Heat kernel signatures, their scale-invariant form and bag-of-features shape descriptors.

The heat kernel signature (Sun, Ovsjanikov and Guibas 2009) of a point is the
diagonal of the heat kernel as a function of time,

    HKS(x, t) = K_t(x, x) = sum_j exp(-lambda_j t) psi_j(x)^2       (1 / length^2),

computed from a mass-orthonormal eigenbasis (:func:`hksmooth.compute_eigenbasis`).
It is invariant under isometries, and scaling a shape by ``a`` gives
``HKS_a(x, t) = HKS(x, t / a^2) / a^2``.  Its integral over the surface is the
heat trace ``Z(t) = sum_j exp(-lambda_j t)`` (exactly with a lumped mass).

* :func:`scaled_hks` divides by ``Z(t)``, so that all times weigh alike;
  :func:`hks_distance` is the multi-scale distance of Sun et al.,
  ``d(x, x')^2 = int_{t1}^{t2} (HKS(x,t)/Z(t) - HKS(x',t)/Z(t))^2 d log t``.
* :func:`scale_invariant_hks` (Bronstein and Kokkinos 2010) samples
  ``HKS(x, alpha^tau)`` on a uniform grid of ``tau``: a scaling becomes a
  shift in ``tau`` plus a constant after taking the logarithm; the derivative
  in ``tau`` removes the constant and the Fourier magnitude the shift.
* :func:`hks_descriptors`, :func:`bof_vocabulary` and :func:`bag_of_features`
  build the "Shape Google" bag of features (Bronstein, Bronstein, Guibas and
  Ovsjanikov 2011): HKS vectors normalised to unit length, a vocabulary by
  k-means, soft assignment and an area-weighted integral over the shape;
  :func:`classical_mds` embeds a matrix of shape distances in the plane,
  and :func:`metric_mds` does so by minimising the stress (SMACOF), which the
  seeds' shape maps use: classical MDS fits the double-centred squared
  distances, so non-Euclidean distances (between shapes, along a surface)
  come out with more stress than needed (:func:`mds_stress`).

Time sampling: :func:`default_times` gives log-spaced times between
``4 ln 10 / lambda_max`` and ``4 ln 10 / lambda_1`` (Sun et al.), so that
the smallest time still sees the finest computed mode and the largest time
has only ``1e-4`` of the first non-constant mode left.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from ..solvers.eigen import check_basis
from ..errors import InputDataError
from ..heat import heat_kernel_diagonal, heat_trace
from ..validation import check_positive_int, check_sigmas
from .kmeans import kmeans

__all__ = [
    "hks",
    "scaled_hks",
    "default_times",
    "hks_distance",
    "scale_invariant_hks",
    "si_hks_times",
    "hks_descriptors",
    "bof_vocabulary",
    "bag_of_features",
    "classical_mds",
    "metric_mds",
    "mds_stress",
]

logger = logging.getLogger(__name__)


def _first_nonzero_eigenvalue(basis):
    lam = basis.eigenvalues
    positive = lam[lam > 1e-10 * max(float(lam.max()), 1e-300)]
    if positive.size == 0:
        raise InputDataError(
            "the eigenbasis has no non-zero eigenvalue: compute more modes for a default time range"
        )
    return float(positive[0]), float(lam.max())


def hks(basis, times) -> np.ndarray:
    """Heat kernel signature ``sum_j exp(-lambda_j t) psi_j(x)^2``.

    Parameters
    ----------
    basis : Eigenbasis
        Mass-orthonormal eigenbasis of the surface.
    times : float or array_like, shape (T,)
        Diffusion times (length^2), positive.

    Returns
    -------
    ndarray, shape (n_points, T) (or (n_points,) for a scalar time)
        In 1 / length^2.
    """
    check_basis(basis, min_modes=1)
    t, scalar = check_sigmas(times, name="times")
    out = heat_kernel_diagonal(basis, t)
    return out[:, 0] if scalar else out


def scaled_hks(basis, times) -> np.ndarray:
    """HKS divided by the heat trace ``Z(t) = sum_j exp(-lambda_j t)``.

    Parameters
    ----------
    basis : Eigenbasis
    times : float or array_like, shape (T,)

    Returns
    -------
    ndarray, shape (n_points, T) (or (n_points,) for a scalar time)
        In 1 / length^2; integrates to 1 over the surface (lumped mass).
    """
    check_basis(basis, min_modes=1)
    t, scalar = check_sigmas(times, name="times")
    out = heat_kernel_diagonal(basis, t) / heat_trace(basis, t)
    return out[:, 0] if scalar else out


def default_times(basis, n_times: int = 100) -> np.ndarray:
    """Log-spaced times from ``4 ln 10 / lambda_max`` to ``4 ln 10 / lambda_1``.

    ``lambda_1`` is the smallest non-zero eigenvalue and ``lambda_max`` the
    largest computed one (Sun, Ovsjanikov and Guibas 2009).

    Parameters
    ----------
    basis : Eigenbasis
    n_times : int
        Number of samples (at least 2).

    Returns
    -------
    ndarray, shape (n_times,)
        Ascending times (length^2).
    """
    check_basis(basis, min_modes=1)
    if int(n_times) != n_times or n_times < 2:
        raise InputDataError(f"n_times must be an integer >= 2, got {n_times!r}")
    lam1, lam_max = _first_nonzero_eigenvalue(basis)
    c = 4.0 * math.log(10.0)
    if lam_max <= lam1:
        raise InputDataError("the eigenbasis needs at least two distinct non-zero eigenvalues for a time range")
    return np.geomspace(c / lam_max, c / lam1, int(n_times))


def hks_distance(basis, source, *, times=None) -> np.ndarray:
    """Multi-scale HKS distance from one or several points to every point.

    ``d(x, x')^2 = int (HKS(x,t)/Z(t) - HKS(x',t)/Z(t))^2 d log t`` over the
    range of ``times`` (trapezoidal rule in ``log t``; the samples may be
    uneven).

    Parameters
    ----------
    basis : Eigenbasis
    source : int or array_like of int, shape (s,)
        Point index (or indices) ``x``.
    times : array_like, shape (T,), optional
        Ascending times spanning ``[t1, t2]`` (length^2); default
        :func:`default_times` (100 samples).  A short range near small ``t``
        compares local geometry, a long one global shape.

    Returns
    -------
    ndarray, shape (n_points,) (or (s, n_points) for several sources)
        Distances, in 1 / length^2.
    """
    check_basis(basis, min_modes=1)
    t = default_times(basis) if times is None else check_sigmas(times, name="times")[0]
    if t.size < 2 or np.any(np.diff(t) <= 0):
        raise InputDataError("times for hks_distance must be at least two ascending values")
    src = np.asarray(source)
    single = src.ndim == 0
    src = np.atleast_1d(src)
    if not np.issubdtype(src.dtype, np.integer) or src.min() < 0 or src.max() >= basis.n_points:
        raise InputDataError(f"source must be point indices in [0, {basis.n_points - 1}], got {source!r}")
    S = heat_kernel_diagonal(basis, t) / heat_trace(basis, t)  # (n, T)
    logt = np.log(t)
    w = np.zeros(t.size)  # trapezoidal weights in log t
    dl = np.diff(logt)
    w[:-1] += 0.5 * dl
    w[1:] += 0.5 * dl
    out = np.empty((src.size, basis.n_points))
    for row, s in enumerate(src):
        out[row] = np.sqrt(((S - S[s]) ** 2) @ w)
    return out[0] if single else out


def si_hks_times(t_min: float, *, base: float = 2.0, step: float = 1.0 / 16.0, n_times: int = 385) -> np.ndarray:
    """Geometric time grid ``t_min * base^(step * i)``, ``i`` from 0 to ``n_times - 1``.

    The default spans 24 octaves in steps of 1/16 (Bronstein and Kokkinos).
    Compare shapes with grids of the same ``base``, ``step`` and ``n_times``;
    their starting times may differ (a different start is a shift, which the
    Fourier magnitude ignores).
    """
    if not (np.isfinite(t_min) and t_min > 0):
        raise InputDataError(f"t_min must be positive, got {t_min!r}")
    if not (base > 1 and step > 0 and int(n_times) == n_times and n_times >= 4):
        raise InputDataError("need base > 1, step > 0 and an integer n_times >= 4")
    return float(t_min) * float(base) ** (step * np.arange(int(n_times)))


def scale_invariant_hks(basis, times=None, *, n_frequencies: int | None = None) -> np.ndarray:
    """Scale-invariant HKS (Bronstein and Kokkinos 2010).

    ``h(tau) = HKS(x, t_0 alpha^tau)`` on a uniform grid of ``tau``; then
    ``log h``, its forward difference in ``tau``, and the magnitude of the
    discrete Fourier transform over ``tau``.  Scaling the shape by ``a``
    shifts ``tau`` by ``-2 log_alpha a`` and adds ``-2 log a`` to ``log h``:
    the difference removes the constant, the magnitude the shift.  The
    invariance is exact when the shift is a whole number of samples and the
    difference has decayed to zero at both ends of the grid (the times reach
    well below ``1 / lambda_max`` and well above ``1 / lambda_1``), and
    approximate otherwise.

    Parameters
    ----------
    basis : Eigenbasis
    times : array_like, shape (T,), optional
        A geometric (log-uniform) grid, ascending, ``T >= 4``.  Default
        :func:`si_hks_times` starting at ``1e-3 / lambda_max`` (24 octaves,
        step 1/16); use the same kind of grid for shapes you compare.
    n_frequencies : int, optional
        Keep the first ``n_frequencies`` Fourier magnitudes (default all,
        ``(T - 1) // 2 + 1``, the DFT of the ``T - 1`` differences).

    Returns
    -------
    ndarray, shape (n_points, F)
        Dimensionless.  Points where the HKS vanishes (eliminated Dirichlet
        boundary vertices) are NaN.
    """
    check_basis(basis, min_modes=1)
    if times is None:
        lam1, lam_max = _first_nonzero_eigenvalue(basis)
        t = si_hks_times(1e-3 / lam_max)
        if t[-1] < 10.0 / lam1:
            logger.warning(
                "the default SI-HKS grid ends at t = %.3g < 10 / lambda_1 = %.3g: "
                "the large-time end is cut; give times explicitly",
                t[-1],
                10.0 / lam1,
            )
    else:
        t, _ = check_sigmas(times, name="times")
    if t.size < 4:
        raise InputDataError("scale_invariant_hks needs at least 4 times")
    ratios = t[1:] / t[:-1]
    if np.any(ratios <= 1) or np.ptp(np.log(ratios)) > 1e-6 * abs(np.log(ratios).mean()):
        raise InputDataError(
            "times for the scale-invariant HKS must be a geometric grid (constant ratio), "
            "e.g. hksmooth.si_hks_times(t_min)"
        )
    h = heat_kernel_diagonal(basis, t)  # (n, T)
    bad = ~np.all(h > 0, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        logh = np.log(h)
    d = np.diff(logh, axis=1)
    spectrum = np.abs(np.fft.rfft(d, axis=1))[:, : (t.size - 1) // 2 + 1]
    if n_frequencies is not None:
        if int(n_frequencies) != n_frequencies or not 1 <= n_frequencies <= spectrum.shape[1]:
            raise InputDataError(f"n_frequencies must be an integer in [1, {spectrum.shape[1]}], got {n_frequencies!r}")
        spectrum = spectrum[:, : int(n_frequencies)]
    if bad.any():
        spectrum[bad] = np.nan
        logger.warning("%d points have a zero HKS (Dirichlet boundary); their SI-HKS is NaN", int(bad.sum()))
    edge = np.abs(d[:, [0, -1]])
    scale = np.abs(d).max(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        leak = np.nanmax(edge / scale[:, None]) if np.any(scale > 0) else 0.0
    if leak > 1e-2:
        logger.info(
            "SI-HKS: the log-derivative is %.2g of its peak at an end of the time grid; "
            "the invariance is only approximate (widen the grid)",
            leak,
        )
    return spectrum


def hks_descriptors(basis, times) -> np.ndarray:
    """HKS vectors of every point normalised to unit 2-norm (bag-of-features words).

    Parameters
    ----------
    basis : Eigenbasis
    times : array_like, shape (T,)
        Shared by all shapes to be compared.

    Returns
    -------
    ndarray, shape (n_points, T)
        Dimensionless; rows of a zero HKS (eliminated boundary) are zero.
    """
    t, _ = check_sigmas(times, name="times")
    h = hks(basis, t)
    norm = np.linalg.norm(h, axis=1, keepdims=True)
    return np.divide(h, norm, out=np.zeros_like(h), where=norm > 0)


def bof_vocabulary(descriptors, n_words: int, *, seed: int = 0, n_iter: int = 50, max_samples: int | None = 200_000,
                   n_init: int = 1):
    """Vocabulary of geometric words: k-means centres of point descriptors.

    Parameters
    ----------
    descriptors : array_like, shape (N, T)
        Unit-norm descriptors (:func:`hks_descriptors`) of the points of one
        or several training shapes, stacked.
    n_words : int
        Vocabulary size ``V``.
    seed : int
        Random seed (k-means++ initialisation and subsampling): the result is
        deterministic.
    n_iter : int
        Lloyd iterations.
    max_samples : int or None
        Cluster a random subset of at most this many rows (None: all).
    n_init : int
        k-means runs from different seedings; the one with the smallest
        within-cluster sum of squares is kept (:func:`hksmooth.analysis.kmeans.kmeans`).

    Returns
    -------
    ndarray, shape (V, T)
        The words (cluster centres).
    """
    X = np.asarray(descriptors, dtype=float)
    if X.ndim != 2 or X.shape[0] == 0:
        raise InputDataError(f"descriptors must have shape (N, T), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise InputDataError("descriptors contain NaN or Inf")
    if int(n_words) != n_words or not 1 <= n_words <= X.shape[0]:
        raise InputDataError(f"n_words must be an integer in [1, {X.shape[0]}], got {n_words!r}")
    rng = np.random.default_rng(seed)
    if max_samples is not None and X.shape[0] > max_samples:
        X = X[rng.choice(X.shape[0], int(max_samples), replace=False)]
    return kmeans(X, int(n_words), n_init=n_init, seed=rng, n_iter=n_iter)[0]


def bag_of_features(descriptors, vocabulary, weights, *, sigma: float | None = None, normalize: bool = False):
    """Bag-of-features vector of one shape: soft word counts integrated over the surface.

    ``theta_i(x) = exp(-|p(x) - P_i|^2 / (2 sigma^2)) / sum_j exp(-|p(x) - P_j|^2 / (2 sigma^2))``
    and ``f_i = sum_x w(x) theta_i(x)``.

    Parameters
    ----------
    descriptors : array_like, shape (n, T)
        Point descriptors of the shape (:func:`hks_descriptors`).
    vocabulary : array_like, shape (V, T)
        From :func:`bof_vocabulary`.
    weights : array_like, shape (n,)
        Area of every point (``Domain.point_masses``, length^2).
    sigma : float, optional
        Softness of the assignment (descriptor units).  Default: the median
        distance from each word to its nearest other word.
    normalize : bool
        Divide by the total area (the vector then sums to 1).

    Returns
    -------
    ndarray, shape (V,)
        Length^2 (dimensionless when normalised).
    """
    X = np.asarray(descriptors, dtype=float)
    P = np.asarray(vocabulary, dtype=float)
    w = np.asarray(weights, dtype=float)
    if X.ndim != 2 or P.ndim != 2 or X.shape[1] != P.shape[1]:
        raise InputDataError(f"descriptors {X.shape} and vocabulary {P.shape} must be (n, T) and (V, T)")
    if w.shape != (X.shape[0],):
        raise InputDataError(f"weights must have shape ({X.shape[0]},), got {w.shape}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(w))):
        raise InputDataError("descriptors or weights contain NaN or Inf")
    if sigma is None:
        if P.shape[0] < 2:
            raise InputDataError("give sigma for a vocabulary of one word")
        dd = np.sqrt(np.maximum(((P[:, None, :] - P[None, :, :]) ** 2).sum(-1), 0))
        np.fill_diagonal(dd, np.inf)
        sigma = float(np.median(dd.min(axis=1)))
    if not (np.isfinite(sigma) and sigma > 0):
        raise InputDataError(f"sigma must be positive, got {sigma!r}")
    d2 = (X**2).sum(1)[:, None] - 2.0 * X @ P.T + (P**2).sum(1)[None, :]
    d2 = np.maximum(d2, 0.0)
    logits = -d2 / (2.0 * sigma**2)
    logits -= logits.max(axis=1, keepdims=True)
    theta = np.exp(logits)
    theta /= theta.sum(axis=1, keepdims=True)
    f = w @ theta
    if normalize:
        f = f / w.sum()
    return f


def classical_mds(distances, n_components: int = 2):
    """Classical (Torgerson) multidimensional scaling of a distance matrix.

    Double-centres ``-D^2 / 2`` and keeps the leading eigenvectors scaled by
    the square roots of their (non-negative) eigenvalues.

    Parameters
    ----------
    distances : array_like, shape (N, N)
        Symmetric, zero diagonal, non-negative.
    n_components : int
        Embedding dimension.

    Returns
    -------
    coordinates : ndarray, shape (N, n_components)
        Points whose Euclidean distances approximate ``distances``.
    eigenvalues : ndarray, shape (n_components,)
        The kept eigenvalues (negative ones, a sign of non-Euclidean
        distances, are set to zero).
    """
    D, n_components = _check_mds(distances, n_components)
    N = D.shape[0]
    J = np.eye(N) - 1.0 / N
    B = -0.5 * J @ (D**2) @ J
    lam, V = np.linalg.eigh(0.5 * (B + B.T))
    order = np.argsort(lam)[::-1][:n_components]
    lam = np.maximum(lam[order], 0.0)
    V = V[:, order]
    idx = np.argmax(np.abs(V), axis=0)  # deterministic signs
    V = V * np.sign(V[idx, np.arange(V.shape[1])])
    return V * np.sqrt(lam), lam


def _check_distances(distances) -> np.ndarray:
    D = np.asarray(distances, dtype=float)
    if D.ndim != 2 or D.shape[0] != D.shape[1] or D.shape[0] < 2:
        raise InputDataError(f"distances must be a square matrix of size >= 2, got {D.shape}")
    if not np.all(np.isfinite(D)) or D.min() < 0:
        raise InputDataError("distances must be finite and non-negative")
    scale = max(float(D.max()), 1e-300)
    if np.abs(D - D.T).max() > 1e-8 * scale or np.abs(np.diag(D)).max() > 1e-8 * scale:
        raise InputDataError("distances must be symmetric with a zero diagonal")
    return D


def _check_mds(distances, n_components):
    """The checked distance matrix and embedding dimension of an MDS."""
    D = _check_distances(distances)
    N = D.shape[0]
    if int(n_components) != n_components or not 1 <= n_components <= N:
        raise InputDataError(f"n_components must be an integer in [1, {N}], got {n_components!r}")
    return D, int(n_components)


def mds_stress(distances, coordinates) -> float:
    """Kruskal's stress-1 of an embedding: ``sqrt(sum (|x_i - x_j| - D_ij)^2 / sum D_ij^2)`` over ``i < j``.

    Parameters
    ----------
    distances : array_like, shape (N, N)
        Symmetric, zero diagonal, non-negative.
    coordinates : array_like, shape (N, d)

    Returns
    -------
    float
        Dimensionless; 0 for an exact embedding.
    """
    D = _check_distances(distances)
    X = np.asarray(coordinates, dtype=float)
    if X.ndim != 2 or X.shape[0] != D.shape[0]:
        raise InputDataError(f"coordinates must have shape ({D.shape[0]}, d), got {X.shape}")
    iu = np.triu_indices(D.shape[0], 1)
    d = np.linalg.norm(X[:, None, :] - X[None, :, :], axis=-1)[iu]
    total = float(np.sum(D[iu] ** 2))
    return float(np.sqrt(np.sum((d - D[iu]) ** 2) / total)) if total > 0 else 0.0


def metric_mds(distances, n_components: int = 2, *, init=None, n_init: int = 1, max_iter: int = 1000,
               tol: float = 1e-10, seed: int = 0):
    """Metric multidimensional scaling by SMACOF: the embedding of least stress.

    Minimises the raw stress ``sum_{i<j} (|x_i - x_j| - D_ij)^2`` by Guttman
    transforms ``X <- B(X) X / N`` (de Leeuw's majorisation, each step
    lowers the stress), from the classical (Torgerson) embedding, which
    makes the result deterministic, and from ``n_init - 1`` random starts
    drawn from ``seed``; the embedding of least stress is kept.  For
    Euclidean distances classical MDS is already exact; for others (shape
    distances, geodesics) SMACOF fits the distances themselves, not their
    double-centred squares, and its stress is the lower.

    Parameters
    ----------
    distances : array_like, shape (N, N)
        Symmetric, zero diagonal, non-negative.
    n_components : int
        Embedding dimension.
    init : array_like, shape (N, n_components), optional
        The first start instead of the classical embedding.
    n_init : int
        Starts; the first is ``init`` or the classical embedding, the others
        random (normal, scaled to the distances).
    max_iter : int
        Guttman transforms per start at most.
    tol : float
        Stop when a transform lowers the raw stress by less than ``tol``
        times it.
    seed : int
        Seed of the random starts.

    Returns
    -------
    coordinates : ndarray, shape (N, n_components)
        Centred (SMACOF keeps the centroid of its start, here 0).
    stress : float
        Kruskal's stress-1 of the result (:func:`mds_stress`).
    """
    D, n_components = _check_mds(distances, n_components)
    N = D.shape[0]
    n_init = check_positive_int(n_init, "n_init")
    max_iter = check_positive_int(max_iter, "max_iter")
    if not (np.isfinite(tol) and tol > 0):
        raise InputDataError(f"tol must be positive, got {tol!r}")
    if init is None:
        first = classical_mds(D, n_components)[0]
    else:
        first = np.asarray(init, dtype=float)
        if first.shape != (N, n_components) or not np.all(np.isfinite(first)):
            raise InputDataError(f"init must be finite of shape ({N}, {n_components}), got {first.shape}")
    rng = np.random.default_rng(seed)
    iu = np.triu_indices(N, 1)
    spread = float(np.sqrt(np.mean(D[iu] ** 2)))
    best = None
    for start in range(n_init):
        X = first - first.mean(axis=0) if start == 0 else rng.standard_normal((N, n_components)) * spread
        raw_prev = np.inf
        for it in range(max_iter):
            d = np.linalg.norm(X[:, None, :] - X[None, :, :], axis=-1)
            raw = 0.5 * float(np.sum((d - D) ** 2))
            if np.isfinite(raw_prev) and raw_prev - raw <= tol * raw_prev:
                break
            raw_prev = raw
            with np.errstate(divide="ignore", invalid="ignore"):
                B = -np.where(d > 0, D / d, 0.0)
            np.fill_diagonal(B, 0.0)
            np.fill_diagonal(B, -B.sum(axis=1))
            X = B @ X / N
        stress = mds_stress(D, X)
        logger.info("SMACOF start %d: stress-1 %.4g after %d transforms", start, stress, it)
        if best is None or stress < best[1]:
            best = (X, stress)
    return best
