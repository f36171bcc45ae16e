"""Heat-kernel embedding, clusters and distance; Varadhan's distance.

References and tolerances
-------------------------
* Identities of the truncated kernel (``Y Y^T = K_t``, distance = Euclidean
  distance of embedded points, plain = normalised Varadhan up to
  ``-2 t log(k(x,x) k(y,y))``): 1e-10 relative to the kernel scale.
* Planted partition, 3 blocks of 50 nodes, ``p_in = 0.3``, ``p_out = 0.03``
  (mean degrees a = 15 inside, b = 1.5 to each other block, signal-to-noise
  ``(a - b)^2 / (a + 2b) = 10.1``, ten times the Kesten-Stigum threshold),
  embedding at ``t = 2 / lambda_1``: ARI measured 1.00, asserted >= 0.9;
  with ``p_in = p_out`` (SNR 0) the ARI is measured 0.00, asserted < 0.1.
* Varadhan on the unit sphere (icosphere nsub 4, 225 lumped-mass modes,
  ``lambda_max = 196``), relative error for great-circle distances in
  [0.4, 1.0] from the north pole, rms: measured 5.2% (t = 0.3), 1.3% (0.1),
  0.6% (0.05), 1.8% (0.03), 12% (0.02), 40% (0.01).  Asserted: the error
  falls from t = 0.3 to 0.05 below 1.5%, and at t = 0.01 is more than 10x
  the best; at t = 0.3 the mean error is the curvature bias
  ``sqrt(d^2 - 2t log(d / sin d)) / d - 1`` (-5.2%) to 20%; at t = 0.02,
  distances below ``t sqrt(lambda_max)`` (half the stated resolution
  limit) are still within 3% (measured 1.2%).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.distance import cdist

import hksmooth as hk
from hksmooth import Domain, compute_eigenbasis
from hksmooth.datasets import planted_partition
from hksmooth.errors import InputDataError


@pytest.fixture(scope="module")
def small_basis(icosphere):
    v, f = icosphere(1.0, 2)
    v = v * [1.0, 0.7, 0.5]
    return compute_eigenbasis(Domain.from_mesh(v, f), 40)


def test_embedding_reproduces_the_kernel_and_its_distance(small_basis):
    b = small_basis
    t = 0.2
    Y = hk.heat_kernel_embedding(b, t)
    assert Y.shape == (b.n_points, b.n_eigs)
    K = hk.heat_kernel(b, t)
    scale = np.abs(K).max()
    np.testing.assert_allclose(Y @ Y.T, K, atol=1e-12 * scale)
    D = hk.heat_kernel_distance(b, t)
    np.testing.assert_allclose(D, cdist(Y, Y), atol=1e-6 * math.sqrt(scale))
    np.testing.assert_array_equal(np.diag(D), 0.0)
    np.testing.assert_allclose(D, D.T, atol=1e-12 * math.sqrt(scale))
    # rows: the same numbers without n x n; an int row gives one vector
    rows = [3, 0, 17]
    np.testing.assert_allclose(hk.heat_kernel_distance(b, t, rows=rows), D[rows], atol=1e-12 * math.sqrt(scale))
    np.testing.assert_allclose(hk.heat_kernel_distance(b, t, rows=5), D[5], atol=1e-12 * math.sqrt(scale))
    # fewer components: the leading modes, the kernel of the truncated basis
    Y5 = hk.heat_kernel_embedding(b, t, n_components=5)
    np.testing.assert_allclose(Y5, Y[:, :5], rtol=0, atol=0)
    np.testing.assert_allclose(Y5 @ Y5.T, hk.heat_kernel(b.truncate(5), t), atol=1e-12 * scale)
    # larger t shrinks every distance (all weights exp(-t lambda / 2) decrease)
    assert np.all(hk.heat_kernel_distance(b, 2 * t, rows=rows) <= D[rows] + 1e-12)


def test_arguments_are_checked(small_basis):
    b = small_basis
    for bad in (0.0, -1.0, np.nan, [0.1, 0.2]):
        with pytest.raises(InputDataError, match="t must"):
            hk.heat_kernel_embedding(b, bad)
    with pytest.raises(InputDataError, match="exceeds"):
        hk.heat_kernel_embedding(b, 0.1, n_components=b.n_eigs + 1)
    with pytest.raises(InputDataError, match="rows must lie"):
        hk.heat_kernel_distance(b, 0.1, rows=[b.n_points])
    with pytest.raises(InputDataError, match="sources must be point indices"):
        hk.varadhan_distance(b, 0.5, 0.1)
    with pytest.raises(InputDataError, match="Eigenbasis"):
        hk.heat_kernel_embedding(np.eye(3), 0.1)


@pytest.mark.parametrize("p_in, p_out, ari_min, ari_max", [(0.3, 0.03, 0.9, 1.0), (0.1, 0.1, -1.0, 0.1)])
def test_planted_partition_is_recovered_from_the_embedding(p_in, p_out, ari_min, ari_max):
    W, blocks = planted_partition([50, 50, 50], p_in, p_out, seed=0)
    dom = Domain.from_graph(W)
    assert dom.n_components == 1
    basis = compute_eigenbasis(dom, dom.n_points, dense=True)
    t = 2.0 / basis.eigenvalues[1]
    labels = hk.heat_kernel_clusters(basis, t, 3, seed=0)
    ari = hk.adjusted_rand_index(blocks, labels)
    assert ari_min <= ari <= ari_max, ari


def test_planted_partition_generator():
    W, blocks = planted_partition([30, 20], 0.5, 0.1, seed=3)
    assert W.shape == (50, 50) and abs(W - W.T).max() == 0 and W.diagonal().max() == 0
    np.testing.assert_array_equal(blocks, np.repeat([0, 1], [30, 20]))
    dense = W.toarray()
    inside = dense[:30, :30][np.triu_indices(30, 1)].mean()
    across = dense[:30, 30:].mean()
    assert abs(inside - 0.5) < 0.1 and abs(across - 0.1) < 0.05
    W2, _ = planted_partition([30, 20], 0.5, 0.1, seed=3)
    assert (W != W2).nnz == 0
    with pytest.raises(InputDataError, match="p_in"):
        planted_partition([5], 1.5, 0.1)


# ----------------------------------------------------------------- Varadhan
@pytest.fixture(scope="module")
def sphere225(icosphere):
    v, f = icosphere(1.0, 4)
    basis = compute_eigenbasis(Domain.from_mesh(v, f), 225, lumped=True)
    pole = int(np.argmax(v[:, 2]))
    great = np.arccos(np.clip(v @ v[pole], -1.0, 1.0))
    return basis, pole, great


def test_varadhan_approaches_the_great_circle_distance_until_truncation_dominates(sphere225):
    basis, pole, great = sphere225
    band = (great > 0.4) & (great < 1.0)
    rms = {}
    for t in (0.3, 0.1, 0.05, 0.01):
        d = hk.varadhan_distance(basis, pole, t)
        rel = (d[band] - great[band]) / great[band]
        rms[t] = float(np.sqrt(np.nanmean(rel**2)))
        if t == 0.3:   # the first regime: the curvature bias of the normalised kernel
            g = great[band]
            predicted = np.sqrt(g**2 - 2 * t * np.log(g / np.sin(g))) / g - 1.0
            assert np.mean(rel) == pytest.approx(np.mean(predicted), rel=0.2)
    assert rms[0.3] > rms[0.1] > rms[0.05] and rms[0.05] < 0.015
    assert rms[0.01] > 10 * rms[0.05]          # the second regime: truncation
    # the resolution limit: at t = 0.02, short distances are still right
    t = 0.02
    d = hk.varadhan_distance(basis, pole, t)
    near = (great > 0.1) & (great < t * math.sqrt(basis.eigenvalues[-1]))
    assert near.sum() > 20
    assert np.nanmax(np.abs(d[near] - great[near]) / great[near]) < 0.03


def test_varadhan_plain_formula_and_shapes(small_basis, caplog):
    b = small_basis
    t = 0.05
    src = [0, 7]
    norm = hk.varadhan_distance(b, src, t)
    plain = hk.varadhan_distance(b, src, t, normalize=False)
    assert norm.shape == plain.shape == (b.n_points, 2)
    np.testing.assert_array_equal(norm[src, [0, 1]], 0.0)
    # -4t log k(x,y) = d_norm^2 - 2t log(k(x,x) k(y,y)) where neither is clipped
    diag = hk.heat_kernel_diagonal(b, t)
    expected = norm**2 - 2 * t * np.log(np.outer(diag, diag[src]))
    ok = np.isfinite(plain) & (plain > 0) & np.isfinite(norm)
    np.testing.assert_allclose(plain[ok] ** 2, expected[ok], rtol=1e-10, atol=1e-12)
    # symmetric: d(x, y) = d(y, x)
    one = hk.varadhan_distance(b, 0, t)
    back = hk.varadhan_distance(b, 7, t)
    assert one.shape == (b.n_points,) and one[7] == pytest.approx(back[0], rel=1e-12)


def test_varadhan_on_two_pieces_is_infinite_across(icosphere):
    a, fa = icosphere(1.0, 1)
    v = np.vstack([a, a + [3.0, 0, 0]])
    f = np.vstack([fa, fa + len(a)])
    basis = compute_eigenbasis(Domain.from_mesh(v, f), len(v), dense=True)
    d = hk.varadhan_distance(basis, 0, 0.5)
    assert np.all(np.isfinite(d[: len(a)]))
    # the kernel across the pieces is 0 up to rounding: inf, or NaN where rounding made it negative
    assert not np.any(np.isfinite(d[len(a):]) & (d[len(a):] < 5.0))


def test_heat_series_distance_is_the_path_length_in_edges():
    """Issue 24: Xiao and Hancock's graph geodesic from the heat kernel series.  On a random weighted graph
    of two pieces it is scipy's unweighted shortest path (breadth-first, an independent implementation),
    inf between the pieces; and it is the limit of ln h_t / ln t: with the dense expm at t = 1e-4, rounding
    ln h_t / ln t gives the same path length wherever it is at most 2 (h_t ~ t^d is still far above the
    float64 rounding of expm there)."""
    import scipy.linalg as la
    from scipy.sparse.csgraph import shortest_path

    from hksmooth.analysis.embedding import heat_series_distance

    rng = np.random.default_rng(20261225)
    n = 40
    W = np.triu((rng.random((n, n)) < 0.08) * rng.uniform(0.1, 5.0, (n, n)), 1)
    W[:, 30:] = 0.0  # nodes 30.. form a second piece
    W[30:, 30:] = np.triu((rng.random((10, 10)) < 0.4) * rng.uniform(0.1, 5.0, (10, 10)), 1)
    W = W + W.T
    dom = hk.Domain.from_graph(W)
    d = heat_series_distance(dom)
    ref = shortest_path(W > 0, unweighted=True, directed=False)
    np.testing.assert_array_equal(d, ref)
    assert np.isinf(d[0, 35]) and d.max(where=np.isfinite(d), initial=0) >= 4
    np.testing.assert_array_equal(heat_series_distance(dom, 3), ref[:, 3])
    np.testing.assert_array_equal(heat_series_distance(dom, [3, 31]), ref[:, [3, 31]])
    L = np.diag(W.sum(axis=1)) - W
    t = 1e-4
    H = la.expm(-t * L)
    near = np.isfinite(ref) & (ref <= 2) & (ref > 0)
    np.testing.assert_array_equal(np.rint(np.log(np.abs(H[near])) / np.log(t)), ref[near])
