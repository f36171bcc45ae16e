"""k-means with restarts: the one implementation behind vocabularies and clusters.

Lloyd's iterations from k-means++ seeds (:func:`scipy.cluster.vq.kmeans2`),
run ``n_init`` times from one seeded generator; the run with the smallest
within-cluster sum of squares is kept (scikit-learn's ``KMeans(n_init=...)``
rule).  A single run of k-means from one seeding can stop in a poor local
minimum; restarts are what the Shape Google vocabulary and graph clustering
papers use.
"""

from __future__ import annotations

import numpy as np

from ..validation import check_positive_int

__all__ = ["kmeans"]


def kmeans(X, n_clusters: int, *, n_init: int = 1, seed: int = 0, n_iter: int = 50):
    """Best of ``n_init`` k-means runs.

    Parameters
    ----------
    X : ndarray, shape (N, d)
        Finite points (checked by the caller).
    n_clusters : int
        ``1 <= n_clusters <= N``.
    n_init : int
        Runs from different k-means++ seedings, all drawn from ``seed``.
    seed : int or numpy.random.Generator
        Seed of ``numpy.random.default_rng`` (a generator is used as it is):
        the result is deterministic.
    n_iter : int
        Lloyd iterations per run.

    Returns
    -------
    centres : ndarray, shape (n_clusters, d)
    labels : ndarray of int64, shape (N,)
    inertia : float
        Within-cluster sum of squared distances of the run kept.
    """
    from scipy.cluster.vq import kmeans2

    n_init = check_positive_int(n_init, "n_init")
    n_iter = check_positive_int(n_iter, "n_iter")
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(n_init):
        centres, labels = kmeans2(X, int(n_clusters), iter=n_iter, minit="++", seed=rng)
        inertia = float(((X - centres[labels]) ** 2).sum())
        if best is None or inertia < best[2]:
            best = (centres, labels.astype(np.int64), inertia)
    return best
