"""Shape retrieval and classification from bags of features, on the generated shape set.

Numbers (measured on ``deformed_shapes(10, classes=SIX, seed=0)``: 6 classes
x 10 shapes, 642-vertex icosphere-based meshes, 60 lumped-mass modes, Shape
Google times 10 .. 40 at reference area 1000, i.e. 0.18 .. 0.70 for these
shapes of area about 17.5, where ``exp(-t lambda_60) < 6e-3``; 32 words, L1
distance):

* leave-one-out 11-NN accuracy: measured 1.00 (chance 1/6); asserted >= 0.9;
* train on 5 shapes per class (vocabulary from them only), test on the other
  5: accuracy measured 1.00; asserted >= 0.9;
* mean average precision: measured 1.00 (every class 1.00); asserted >= 0.9;
  with the labels permuted at random it is about 1/6 (measured 0.19;
  asserted < 0.35);
* the bag of a shape scaled by 2 equals the bag of the shape to 1e-9 with
  ``reference_area`` (the times follow the area), and differs without it.

The independent checks use scikit-learn (a test extra only):
``KNeighborsClassifier(algorithm='brute')`` (identical predictions wherever
its vote is not tied), ``precision_recall_curve`` and
``average_precision_score`` (identical to 1e-12 on untied distances).
"""

from __future__ import annotations

import numpy as np
import pytest

import hksmooth as hk
from hksmooth import Domain, compute_eigenbasis
from hksmooth.datasets import SHAPE_CLASSES, deformed_shapes
from hksmooth.errors import InputDataError

SIX = ("club", "dumbbell", "tripod", "tetrapod", "cross", "torus")
N_MODES = 60


def _bases(shapes):
    return [compute_eigenbasis(Domain.from_mesh(v, f), N_MODES, lumped=True) for v, f in shapes.meshes]


@pytest.fixture(scope="module")
def shape_set():
    shapes = deformed_shapes(10, classes=SIX, seed=0)
    return shapes, _bases(shapes)


@pytest.fixture(scope="module")
def bags(shape_set):
    shapes, bases = shape_set
    bags, vocabulary = hk.shape_bags(bases, hk.shape_google_times(), n_words=32, seed=0)
    return bags, vocabulary, shapes.labels


# ----------------------------------------------------------------- the data set
def test_generated_shapes_are_valid_deterministic_and_distinct():
    a = deformed_shapes(2, seed=5, subdivisions=2)
    b = deformed_shapes(2, seed=5, subdivisions=2)
    c = deformed_shapes(2, seed=6, subdivisions=2)
    assert len(a) == 2 * len(SHAPE_CLASSES) >= 12 and a.class_names == tuple(SHAPE_CLASSES)
    np.testing.assert_array_equal(a.labels, np.repeat(np.arange(len(SHAPE_CLASSES)), 2))
    for (va, fa), (vb, fb), (vc, _) in zip(a.meshes, b.meshes, c.meshes):
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(fa, fb)
        assert np.abs(va - vc).max() > 1e-3
    for (v, f), label in zip(a.meshes, a.labels):
        report = hk.check_mesh(v, f)
        genus = 1 if a.class_names[label] == "torus" else 0
        edges = len(np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0))
        assert len(v) - edges + len(f) == 2 - 2 * genus            # closed, the right topology
        assert report.n_components == 1
    with pytest.raises(InputDataError, match="unknown shape class"):
        deformed_shapes(1, classes=["horse"])


def test_shape_google_times():
    np.testing.assert_allclose(hk.shape_google_times(), 10.0 * 1.32 ** np.arange(6), rtol=1e-15)
    assert hk.shape_google_times(3, t0=1.0, alpha=2.0).tolist() == [1.0, 2.0, 4.0]
    for bad in ({"alpha": 1.0}, {"t0": -1.0}):
        with pytest.raises(InputDataError):
            hk.shape_google_times(**bad)


# ----------------------------------------------------------------- classification and retrieval
def test_classification_accuracy_is_well_above_chance(shape_set, bags):
    X, _, y = bags
    loo = hk.knn_classify(X, y, k=11, metric="l1")
    assert np.mean(loo == y) >= 0.9            # measured 1.00; chance 1/6
    # inductive: the vocabulary and the training bags from half of each class
    shapes, bases = shape_set
    train = np.arange(len(y)) % 10 < 5
    Xtr, voc = hk.shape_bags([b for b, s in zip(bases, train) if s], hk.shape_google_times(), n_words=32, seed=0)
    Xte, _ = hk.shape_bags([b for b, s in zip(bases, train) if not s], hk.shape_google_times(), vocabulary=voc)
    pred = hk.knn_classify(Xtr, y[train], Xte, k=11)
    assert np.mean(pred == y[~train]) >= 0.9   # measured 1.00


def test_precision_recall_curves(bags):
    X, _, y = bags
    pr = hk.retrieval_precision_recall(X, y)
    n = len(y)
    assert pr.ranks.tolist() == list(range(1, n))
    # monotone in recall: per query, per class and overall, ending at 1
    assert np.all(np.diff(pr.query_recall, axis=1) >= 0)
    assert np.all(np.diff(pr.class_recall, axis=1) >= 0) and np.all(np.diff(pr.recall) >= 0)
    np.testing.assert_allclose(pr.recall[-1], 1.0)
    # precision at the last rank is the share of relevant shapes, 9 / 59
    np.testing.assert_allclose(pr.precision[-1], 9 / (n - 1))
    # precision K = recall * (relevant count), rank by rank
    np.testing.assert_allclose(pr.query_precision * pr.ranks, pr.query_recall * 9, rtol=1e-12)
    assert pr.mean_average_precision >= 0.9     # measured 1.00
    assert pr.class_average_precision.shape == (6,) and np.all(pr.class_average_precision > 0.7)
    # permuted labels: retrieval at chance (about 1/6)
    rng = np.random.default_rng(0)
    chance = hk.retrieval_precision_recall(X, rng.permutation(y)).mean_average_precision
    assert chance < 0.35


def test_bags_are_scale_invariant_with_a_reference_area(shape_set):
    shapes, bases = shape_set
    v, f = shapes.meshes[3]
    big = compute_eigenbasis(Domain.from_mesh(2.0 * v, f), N_MODES, lumped=True)
    times = hk.shape_google_times()
    _, voc = hk.shape_bags(bases[:10], times, n_words=8, seed=0)
    same, _ = hk.shape_bags([bases[3], big], times, vocabulary=voc)
    np.testing.assert_allclose(same[0], same[1], atol=1e-9)
    # without it, the same times for both: right for the original, wrong for the scaled copy
    raw, _ = hk.shape_bags([bases[3], big], times * bases[3].domain.measure / 1000.0, vocabulary=voc,
                           reference_area=None)
    np.testing.assert_allclose(raw[0], same[0], atol=1e-12)
    assert np.abs(raw[0] - raw[1]).sum() > 0.1


# ----------------------------------------------------------------- independent checks (scikit-learn)
def _clustered_bags(seed=0, n_per=15, n_classes=4, dim=12):
    rng = np.random.default_rng(seed)
    centres = rng.random((n_classes, dim))
    X = np.vstack([c + 0.25 * rng.random((n_per, dim)) for c in centres])
    y = np.repeat(np.arange(n_classes), n_per)
    return X, y


@pytest.mark.parametrize("metric, sk_metric", [("l1", "manhattan"), ("l2", "euclidean")])
def test_knn_matches_scikit_learn(metric, sk_metric):
    from sklearn.neighbors import KNeighborsClassifier

    X, y = _clustered_bags()
    rng = np.random.default_rng(1)
    test = rng.random(len(y)) < 0.3
    ours = hk.knn_classify(X[~test], y[~test], X[test], k=11, metric=metric)
    sk = KNeighborsClassifier(n_neighbors=11, metric=sk_metric, algorithm="brute").fit(X[~test], y[~test])
    proba = sk.predict_proba(X[test])
    untied = (proba == proba.max(axis=1, keepdims=True)).sum(axis=1) == 1
    assert untied.sum() >= 0.8 * test.sum()
    np.testing.assert_array_equal(ours[untied], sk.predict(X[test])[untied])
    # leave-one-out: each shape against the others
    loo = hk.knn_classify(X, y, k=11, metric=metric)
    for i in range(len(y)):
        keep = np.arange(len(y)) != i
        sk = KNeighborsClassifier(n_neighbors=11, metric=sk_metric, algorithm="brute").fit(X[keep], y[keep])
        p = sk.predict_proba(X[i : i + 1])[0]
        if np.count_nonzero(p == p.max()) == 1:
            assert loo[i] == sk.predict(X[i : i + 1])[0]


def test_knn_breaks_vote_ties_by_distance_and_labels_of_any_kind():
    X = np.array([[0.0], [1.0], [1.2], [3.0]])
    y = np.array(["a", "b", "b", "a"])
    # k = 2 at x = 0.4: one 'a' (0.4 away) and one 'b' (0.6 away): 'a' is closer; at x = 0.6 'b' is
    # (the smaller label loses the tie there)
    assert hk.knn_classify(X, y, [[0.4]], k=2).tolist() == ["a"]
    assert hk.knn_classify(X, y, [[0.6]], k=2).tolist() == ["b"]
    assert hk.knn_classify(X, y, [[1.1]], k=3).tolist() == ["b"]
    with pytest.raises(InputDataError, match="exceeds"):
        hk.knn_classify(X, y, k=4)
    with pytest.raises(InputDataError, match="metric"):
        hk.knn_classify(X, y, k=1, metric="cosine")
    with pytest.raises(InputDataError, match="words"):
        hk.knn_classify(X, y, np.zeros((1, 2)), k=1)


def test_precision_recall_matches_scikit_learn():
    from sklearn.metrics import average_precision_score, precision_recall_curve

    X, y = _clustered_bags(seed=2, n_per=8)
    pr = hk.retrieval_precision_recall(X, y, metric="l1")
    D = hk.bag_distances(X, metric="l1")
    aps = []
    for q in range(len(y)):
        others = np.arange(len(y)) != q
        truth = (y[others] == y[q]).astype(int)
        score = -D[q, others]
        aps.append(average_precision_score(truth, score))
        precision, recall, thresholds = precision_recall_curve(truth, score)
        # scikit-learn: one point per threshold (ascending), K = number of scores >= threshold
        K = np.array([(score >= th).sum() for th in thresholds])
        np.testing.assert_allclose(pr.query_precision[q, K - 1], precision[:-1], rtol=1e-12)
        np.testing.assert_allclose(pr.query_recall[q, K - 1], recall[:-1], rtol=1e-12)
    np.testing.assert_allclose(pr.average_precision, aps, rtol=1e-12)
    assert pr.mean_average_precision == pytest.approx(np.mean(aps), rel=1e-12)


def test_adjusted_rand_index_matches_scikit_learn():
    from sklearn.metrics import adjusted_rand_score

    rng = np.random.default_rng(0)
    for _ in range(5):
        a, b = rng.integers(0, 4, 60), rng.integers(0, 3, 60)
        assert hk.adjusted_rand_index(a, b) == pytest.approx(adjusted_rand_score(a, b), abs=1e-12)
    a = rng.integers(0, 5, 40)
    assert hk.adjusted_rand_index(a, (a + 2) % 5) == pytest.approx(1.0)   # renaming
    noisy = np.where(rng.random(40) < 0.3, rng.integers(0, 5, 40), a)
    assert hk.adjusted_rand_index(a, noisy) == pytest.approx(adjusted_rand_score(a, noisy), abs=1e-12)
    with pytest.raises(InputDataError):
        hk.adjusted_rand_index([0, 1], [0, 1, 1])


def test_the_seed_preset_of_the_bag_of_features(shape_set):
    """Issue 24: the seed's bag of features, preset='seed': 10 words, times 10 * 1.32^(i-1) as given (no
    area scaling), bags that are area integrals (no normalisation: each sums to its shape's area) and a
    vocabulary from 10 k-means restarts, the best of which has the least within-cluster sum of squares
    (checked against scikit-learn's KMeans from the same number of starts).  The bags are exactly those of
    shape_bags with the same options spelled out."""
    from sklearn.cluster import KMeans

    from hksmooth.analysis.retrieval import BOF_PRESETS

    shapes, bases = shape_set
    bags, vocabulary = hk.shape_bags(bases, preset="seed", seed=3)
    assert BOF_PRESETS["seed"] == {"n_words": 10, "t0": 10.0, "alpha": 1.32, "n_times": 6, "reference_area": None,
                                   "normalize": False, "n_init": 10}
    assert vocabulary.shape == (10, 6) and bags.shape == (len(bases), 10)
    areas = np.array([b.domain.measure for b in bases])
    np.testing.assert_allclose(bags.sum(axis=1), areas, rtol=1e-12)  # area integrals, not normalised
    times = 10.0 * 1.32 ** np.arange(6)
    spelled, voc2 = hk.shape_bags(bases, times, n_words=10, reference_area=None, normalize=False, n_init=10, seed=3)
    np.testing.assert_array_equal(spelled, bags)
    X = np.vstack([hk.hks_descriptors(b, times) for b in bases])  # the times as given: no area scaling
    inertia = float(((X[:, None, :] - vocabulary[None]) ** 2).sum(-1).min(axis=1).sum())
    one = hk.bof_vocabulary(X, 10, seed=3)
    inertia_one = float(((X[:, None, :] - one[None]) ** 2).sum(-1).min(axis=1).sum())
    assert inertia <= inertia_one + 1e-9
    ref = KMeans(10, n_init=10, random_state=0).fit(X)
    assert inertia <= 1.02 * ref.inertia_  # as good as scikit-learn's best of 10
    # the default preset differs where documented: 32 words, area-scaled times, bags summing to 1
    default, _ = hk.shape_bags(bases, seed=3)
    assert default.shape[1] == 32 and np.allclose(default.sum(axis=1), 1.0)
    with pytest.raises(InputDataError, match="preset"):
        hk.shape_bags(bases, preset="shape-google")
