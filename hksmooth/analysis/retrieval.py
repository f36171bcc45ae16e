"""Shape retrieval and classification from bags of features; agreement of two labellings.

The "Shape Google" pipeline (Bronstein, Bronstein, Guibas and Ovsjanikov 2011;
Sun, Ovsjanikov and Guibas 2009 for the HKS):

1. descriptors ``p_i(x) = c(x) k_{alpha^(i-1) t0}(x, x)``, ``i = 1 .. T``,
   normalised to unit 2-norm (:func:`hksmooth.hks_descriptors` at
   :func:`shape_google_times`, ``t0 = 10``, ``alpha = 1.32``, ``T = 6``);
2. a vocabulary of geometric words by k-means (:func:`hksmooth.bof_vocabulary`);
3. soft assignment ``theta_i(x) ~ exp(-|p(x) - P_i|^2 / (2 s^2))``, unit
   1-norm, integrated over the area (:func:`hksmooth.bag_of_features`);

:func:`shape_bags` runs the three for a collection of shapes, with
hksmooth's defaults or a preset (:data:`BOF_PRESETS`).  ``preset='seed'``
has the seed's parameters: ``K = 10`` words, ``t0 = 10``, ``alpha = 1.32``,
no area normalisation (the times as given for every shape, and each bag the
area integral ``f = int theta dmu``, not divided by the shape's area) and a
k-means vocabulary from 10 restarts.  hksmooth's defaults differ in three
ways, each a choice of its own: 32 words, the times scaled by the shape's
area over ``reference_area = 1000`` and bags that sum to 1 (both make the bags
of a scaled shape equal, so shapes of any size compare), and one k-means run.
Then

* :func:`knn_classify`: the majority class of the ``k`` nearest training bags
  (``k = 11``, L1 distance by default), or leave-one-out on the training set;
* :func:`retrieval_precision_recall`: leave-one-out ranking of all other
  shapes by distance, precision and recall at every top-K, per class and
  overall, and the mean average precision (:class:`RetrievalCurves`),
  drawn by :func:`plot_precision_recall`;
* :func:`adjusted_rand_index`: agreement of two partitions (Hubert and
  Arabie 1985), for clusters against planted labels.

The times are diffusion times in the shapes' units (length^2).  The defaults
``t0 = 10, alpha = 1.32`` are sized for shapes of area about ``10^3``;
:func:`shape_bags` with ``reference_area`` uses, for a shape of area ``A``,
the times ``t_i A / reference_area``: the descriptors of a shape then do not
change when it is scaled (``HKS_a(x, t a^2) = HKS(x, t) / a^2``, and the unit
normalisation removes ``1 / a^2``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..choices import BOF_PRESETS, METRICS
from ..errors import InputDataError
from ..validation import check_positive_int
from .signature import bag_of_features, bof_vocabulary, hks_descriptors

__all__ = [
    "METRICS",
    "BOF_PRESETS",
    "shape_google_times",
    "shape_bags",
    "bag_distances",
    "knn_classify",
    "RetrievalCurves",
    "retrieval_precision_recall",
    "plot_precision_recall",
    "adjusted_rand_index",
]

logger = logging.getLogger(__name__)



def shape_google_times(n_times: int = 6, *, t0: float = 10.0, alpha: float = 1.32) -> np.ndarray:
    """Descriptor times ``t0 alpha^(i - 1)``, ``i`` from 1 to ``n_times`` (length^2).

    With the defaults: 10, 13.2, 17.4, 23.0, 30.4, 40.1 (Shape Google's
    geometric progression, for shapes of area about ``10^3``).
    """
    n_times = check_positive_int(n_times, "n_times")
    if not (np.isfinite(t0) and t0 > 0):
        raise InputDataError(f"t0 must be a positive diffusion time, got {t0!r}")
    if not (np.isfinite(alpha) and alpha > 1):
        raise InputDataError(f"alpha must be a number > 1, got {alpha!r}")
    return float(t0) * float(alpha) ** np.arange(n_times)


_PRESET = object()  # a keyword left to the preset


def shape_bags(bases, times=None, *, preset: str = "hksmooth", n_words=_PRESET, reference_area=_PRESET,
               softness=None, seed: int = 0, vocabulary=None, normalize=_PRESET, n_init=_PRESET):
    """Bag-of-features vectors of a collection of shapes, with one shared vocabulary.

    Parameters
    ----------
    bases : sequence of Eigenbasis
        One eigenbasis per shape (with its ``domain``, for the vertex areas).
        Enough modes that ``exp(-t_min lambda_max)`` is small at the shortest
        (rescaled) time.
    times : array_like, shape (T,), optional
        Descriptor times (length^2); default the preset's
        :func:`shape_google_times`.
    preset : {'hksmooth', 'seed'}
        The defaults of the other parameters (:data:`BOF_PRESETS`); a
        parameter given here wins.
    n_words : int
        Vocabulary size ``V`` (k-means on the descriptors of all shapes,
        without labels).  Ignored when ``vocabulary`` is given.
    reference_area : float or None
        Scale the times of a shape of area ``A`` by ``A / reference_area``
        (scale invariance, see the module docstring); None: the times as given.
    softness : float, optional
        ``s`` of the soft assignment; default (None) the median distance from
        each word to its nearest other word.
    seed : int
        Seed of the k-means.
    vocabulary : array_like, shape (V, T), optional
        A vocabulary learned before (e.g. on a training set).
    normalize : bool
        Divide each bag by its shape's area (rows sum to 1); False: the area
        integral of the soft assignments (length^2).
    n_init : int
        k-means restarts of the vocabulary (the least within-cluster sum of
        squares is kept).

    Returns
    -------
    bags : ndarray, shape (N, V)
        One row per shape.
    vocabulary : ndarray, shape (V, T)
    """
    if preset not in BOF_PRESETS:
        raise InputDataError(f"preset must be one of {', '.join(map(repr, BOF_PRESETS))}, got {preset!r}")
    chosen = BOF_PRESETS[preset]
    n_words = chosen["n_words"] if n_words is _PRESET else n_words
    reference_area = chosen["reference_area"] if reference_area is _PRESET else reference_area
    normalize = chosen["normalize"] if normalize is _PRESET else bool(normalize)
    n_init = chosen["n_init"] if n_init is _PRESET else n_init
    if times is None:
        times = shape_google_times(chosen["n_times"], t0=chosen["t0"], alpha=chosen["alpha"])
    bases = list(bases)
    if not bases:
        raise InputDataError("shape_bags needs at least one eigenbasis")
    t = np.asarray(times, dtype=float)
    if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t) & (t > 0)):
        raise InputDataError("times must be a non-empty 1-D array of positive diffusion times")
    descriptors, weights = [], []
    for k, basis in enumerate(bases):
        domain = getattr(basis, "domain", None)
        if domain is None:
            raise InputDataError(f"basis {k} has no domain (its vertex areas weigh the bag)")
        scale = 1.0 if reference_area is None else domain.measure / float(reference_area)
        descriptors.append(hks_descriptors(basis, t * scale))
        weights.append(np.asarray(domain.point_masses))
    if vocabulary is None:
        vocabulary = bof_vocabulary(np.vstack(descriptors), n_words, seed=seed, n_init=n_init)
    vocabulary = np.asarray(vocabulary, dtype=float)
    bags = np.vstack([bag_of_features(x, vocabulary, w, sigma=softness, normalize=normalize)
                      for x, w in zip(descriptors, weights)])
    logger.info("bags of features (preset %s): %d shapes, %d words, %d times, reference area %s, %s bags, "
                "%d k-means start(s)", preset, len(bases), vocabulary.shape[0], t.size, reference_area,
                "area-normalised" if normalize else "area-integral", n_init)
    return bags, vocabulary


def _check_metric(metric: str) -> str:
    if metric not in METRICS:
        raise InputDataError(f"metric must be one of {', '.join(map(repr, METRICS))}, got {metric!r}")
    return METRICS[metric]


def _check_bags(bags, name: str) -> np.ndarray:
    X = np.asarray(bags, dtype=float)
    if X.ndim != 2 or X.shape[0] == 0:
        raise InputDataError(f"{name} must have shape (N, V), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise InputDataError(f"{name} contain NaN or Inf")
    return X


def bag_distances(bags, other=None, *, metric: str = "l1") -> np.ndarray:
    """Distances between bags of features, shape ``(N, M)`` (``(N, N)`` without ``other``).

    ``metric='l1'``: ``sum_i |f_i - g_i|`` (Shape Google's choice); ``'l2'``: Euclidean.
    """
    from scipy.spatial.distance import cdist

    X = _check_bags(bags, "bags")
    Y = X if other is None else _check_bags(other, "other bags")
    if Y.shape[1] != X.shape[1]:
        raise InputDataError(f"bags have {X.shape[1]} and {Y.shape[1]} words: use one vocabulary")
    return cdist(X, Y, metric=_check_metric(metric))


def _check_labels(labels, n: int, name: str = "labels") -> np.ndarray:
    y = np.asarray(labels)
    if y.shape != (n,):
        raise InputDataError(f"{name} must have shape ({n},), got {y.shape}")
    return y


def knn_classify(train_bags, train_labels, test_bags=None, *, k: int = 11, metric: str = "l1") -> np.ndarray:
    """k-nearest-neighbour classification of bags of features.

    Parameters
    ----------
    train_bags : array_like, shape (N, V)
    train_labels : array_like, shape (N,)
        Any hashable, sortable labels (ints, strings).
    test_bags : array_like, shape (M, V), optional
        Bags to classify.  Default None: leave-one-out on the training set
        (each shape classified by the others).
    k : int
        Neighbours that vote (at most the number of training shapes, less
        one for leave-one-out).
    metric : {'l1', 'l2'}

    Returns
    -------
    ndarray, shape (M,) (or (N,) for leave-one-out)
        The class with most votes among the ``k`` nearest training bags
        (neighbours at equal distance are ordered by index).  A tie in the
        votes goes to the tied class with the smallest sum of distances to
        its voting neighbours, then to the smallest label.
    """
    X = _check_bags(train_bags, "train_bags")
    y = _check_labels(train_labels, X.shape[0], "train_labels")
    k = check_positive_int(k, "k")
    loo = test_bags is None
    D = bag_distances(X, None if loo else test_bags, metric=metric).T  # (M, N)
    if loo:
        np.fill_diagonal(D, np.inf)
    n_avail = X.shape[0] - (1 if loo else 0)
    if k > n_avail:
        raise InputDataError(f"k = {k} exceeds the {n_avail} training shapes available")
    classes, codes = np.unique(y, return_inverse=True)
    order = np.argsort(D, axis=1, kind="stable")[:, :k]
    votes = np.zeros((D.shape[0], classes.size))
    dist_sum = np.zeros_like(votes)
    rows = np.repeat(np.arange(D.shape[0]), k)
    np.add.at(votes, (rows, codes[order].ravel()), 1.0)
    np.add.at(dist_sum, (rows, codes[order].ravel()), np.take_along_axis(D, order, axis=1).ravel())
    top = votes == votes.max(axis=1, keepdims=True)
    score = np.where(top, dist_sum, np.inf)
    return classes[np.argmin(score, axis=1)]


@dataclass(frozen=True)
class RetrievalCurves:
    """Leave-one-out precision-recall of shape retrieval.

    Every shape in turn is the query; the other ``N - 1`` are ranked by
    distance (ties by index) and a retrieved shape is relevant when it has the
    query's class.  At rank ``K = 1 .. N - 1``: precision = relevant among the
    top ``K`` / ``K``, recall = relevant among the top ``K`` / relevant in all.

    Attributes
    ----------
    ranks : ndarray of int, shape (N - 1,)
        ``K = 1 .. N - 1``.
    precision, recall : ndarray, shape (N - 1,)
        Averaged over all queries (queries of a class without another member
        are left out).
    classes : ndarray, shape (C,)
        The labels, sorted.
    class_precision, class_recall : ndarray, shape (C, N - 1)
        Averaged over the queries of each class (NaN for a class of one shape).
    average_precision : ndarray, shape (N,)
        Of every query: the mean of the precision at the ranks of its
        relevant shapes (NaN for a query without relevant shapes).
    class_average_precision : ndarray, shape (C,)
    mean_average_precision : float
        Mean of ``average_precision`` over the queries that have relevant shapes.
    query_precision, query_recall : ndarray, shape (N, N - 1)
        Per query.
    """

    ranks: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    classes: np.ndarray
    class_precision: np.ndarray
    class_recall: np.ndarray
    average_precision: np.ndarray
    class_average_precision: np.ndarray
    mean_average_precision: float
    query_precision: np.ndarray
    query_recall: np.ndarray


def retrieval_precision_recall(bags, labels, *, metric: str = "l1", distances=None) -> RetrievalCurves:
    """Leave-one-out retrieval: precision and recall at every top-K, per class and overall, and the mAP.

    Parameters
    ----------
    bags : array_like, shape (N, V)
        Bags of features (:func:`shape_bags`), or any shape descriptors.
    labels : array_like, shape (N,)
    metric : {'l1', 'l2'}
    distances : array_like, shape (N, N), optional
        Precomputed distances (symmetric); then ``bags`` only gives ``N``.

    Returns
    -------
    RetrievalCurves
    """
    if distances is None:
        D = bag_distances(bags, metric=metric)
    else:
        D = np.asarray(distances, dtype=float)
        if D.ndim != 2 or D.shape[0] != D.shape[1] or not np.all(np.isfinite(D)):
            raise InputDataError(f"distances must be a finite square matrix, got shape {D.shape}")
    n = D.shape[0]
    if n < 2:
        raise InputDataError("retrieval needs at least two shapes")
    y = _check_labels(labels, n)
    classes, codes = np.unique(y, return_inverse=True)
    D = D.copy()
    np.fill_diagonal(D, np.inf)
    order = np.argsort(D, axis=1, kind="stable")[:, : n - 1]      # the query itself is last, dropped
    relevant = codes[order] == codes[:, None]                       # (N, N - 1)
    n_rel = relevant.sum(axis=1)
    hits = np.cumsum(relevant, axis=1)
    ranks = np.arange(1, n)
    precision = hits / ranks
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = hits / n_rel[:, None]
        ap = np.where(n_rel > 0, (precision * relevant).sum(axis=1) / n_rel, np.nan)
    has = n_rel > 0
    if not has.any():
        raise InputDataError("no class has two shapes: nothing is relevant to any query")
    cp = np.full((classes.size, n - 1), np.nan)
    cr = np.full((classes.size, n - 1), np.nan)
    cap = np.full(classes.size, np.nan)
    for c in range(classes.size):
        sel = (codes == c) & has
        if sel.any():
            cp[c] = precision[sel].mean(axis=0)
            cr[c] = recall[sel].mean(axis=0)
            cap[c] = ap[sel].mean()
    mean_ap = float(np.mean(ap[has]))
    logger.info("retrieval: %d shapes, %d classes, mean average precision %.4f", n, classes.size, mean_ap)
    return RetrievalCurves(
        ranks=ranks,
        precision=precision[has].mean(axis=0),
        recall=recall[has].mean(axis=0),
        classes=classes,
        class_precision=cp,
        class_recall=cr,
        average_precision=ap,
        class_average_precision=cap,
        mean_average_precision=mean_ap,
        query_precision=precision,
        query_recall=np.where(has[:, None], recall, np.nan),
    )


def plot_precision_recall(curves: RetrievalCurves, ax=None, *, class_names=None, title=None):
    """Draw the precision-recall curves of every class and the overall one (matplotlib).

    Parameters
    ----------
    curves : RetrievalCurves
    ax : matplotlib Axes, optional
        Default: a new figure.
    class_names : sequence of str, optional
        Names for ``curves.classes`` (default the labels themselves).
    title : str, optional

    Returns
    -------
    matplotlib Axes
    """
    if ax is None:
        try:
            import matplotlib.pyplot as plt
        except ImportError:
            raise ImportError("plotting needs matplotlib: pip install matplotlib") from None
        _, ax = plt.subplots(figsize=(5.5, 4.5))
    names = [str(c) for c in curves.classes] if class_names is None else [str(c) for c in class_names]
    for c, name in enumerate(names):
        if np.all(np.isnan(curves.class_recall[c])):
            continue
        ax.plot(curves.class_recall[c], curves.class_precision[c], lw=1.2,
                label=f"{name} (AP {curves.class_average_precision[c]:.2f})")
    ax.plot(curves.recall, curves.precision, "k", lw=2.5, label=f"all (mAP {curves.mean_average_precision:.3f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    if title:
        ax.set_title(title)
    return ax


def adjusted_rand_index(labels_true, labels_pred) -> float:
    """Adjusted Rand index of two partitions of the same items (Hubert and Arabie 1985).

    1 for identical partitions (up to renaming), about 0 for independent
    random ones, negative when they agree less than chance.

    Parameters
    ----------
    labels_true, labels_pred : array_like, shape (n,)

    Returns
    -------
    float
    """
    a = np.asarray(labels_true)
    b = np.asarray(labels_pred)
    if a.ndim != 1 or a.shape != b.shape or a.size == 0:
        raise InputDataError(f"labels must be two 1-D arrays of the same length, got {a.shape} and {b.shape}")
    _, ia = np.unique(a, return_inverse=True)
    _, ib = np.unique(b, return_inverse=True)
    table = np.zeros((ia.max() + 1, ib.max() + 1))
    np.add.at(table, (ia, ib), 1.0)

    def pairs(x):
        return float((x * (x - 1) / 2).sum())

    index = pairs(table)
    sa, sb = pairs(table.sum(axis=1)), pairs(table.sum(axis=0))
    total = a.size * (a.size - 1) / 2
    expected = sa * sb / total if total else 0.0
    best = 0.5 * (sa + sb)
    if best == expected:  # both partitions trivial (one cluster, or all singletons)
        return 1.0
    return float((index - expected) / (best - expected))
