"""Heat kernel signatures: sphere identities, scaling, isometry invariance, SI-HKS, bag of features, MDS.

Tolerances
----------
* identities that hold exactly for the discrete operators (integral of the
  HKS = heat trace with a lumped mass, the scaling law, rigid motions):
  1e-10 relative;
* HKS constant on an icosphere (nsub = 4, 100 modes, times of the default
  range): 1 % (the icosphere's triangles are not all equal);
* near-isometric bend of a strip into 120 degrees of a cylinder (radius 1.5,
  48 x 16 cells): 1e-3 relative (edge lengths change by O(h^2 / R^2));
  a 1.5x stretch changes the HKS by more than 10 %;
* scale-invariant HKS under scaling by 1.7 and 2 on a shared grid reaching
  1e-4 / lambda_max: 1e-4 relative (the window ends are not exactly zero).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import hksmooth as hk
from hksmooth import (
    Domain,
    bag_of_features,
    bof_vocabulary,
    classical_mds,
    compute_eigenbasis,
    default_times,
    heat_trace,
    hks,
    hks_descriptors,
    hks_distance,
    scale_invariant_hks,
    scaled_hks,
    si_hks_times,
)
from hksmooth.errors import InputDataError

N_MODES = 100  # l <= 9 on the sphere: complete clusters


@pytest.fixture(scope="module")
def sphere(icosphere):
    v, f = icosphere(1.0, 4)
    dom = Domain.from_mesh(v, f)
    return v, f, dom, compute_eigenbasis(dom, N_MODES, lumped=True)


def _ellipsoid(icosphere, nsub=3):
    v, f = icosphere(1.0, nsub)
    v = v * [1.0, 0.8, 0.6]
    v = v + 0.05 * np.sin(3.0 * v[:, [1]])  # no symmetry left
    return v, f


@pytest.fixture(scope="module")
def ellipsoid(icosphere):
    v, f = _ellipsoid(icosphere)
    return v, f, compute_eigenbasis(Domain.from_mesh(v, f), 60)


# -------------------------------------------------------------------- sphere
def test_sphere_hks_is_constant_and_equals_heat_trace_over_area(sphere):
    _, _, dom, basis = sphere
    times = default_times(basis, 12)
    H = hks(basis, times)
    Z = heat_trace(basis, times)
    area = dom.measure
    # the area-weighted integral is the heat trace exactly (lumped mass)
    np.testing.assert_allclose(dom.point_masses @ H, Z, rtol=1e-10)
    # and the HKS is constant: Z / area at every vertex
    np.testing.assert_allclose(H, np.broadcast_to(Z / area, H.shape), rtol=1e-2)
    np.testing.assert_allclose(scaled_hks(basis, times), 1.0 / area, rtol=1e-2)
    # continuum value: sum_l (2l + 1) exp(-l (l + 1) t) / (4 pi) for the unit sphere
    big = times[times > 0.3]
    exact = sum((2 * l + 1) * np.exp(-l * (l + 1) * big) for l in range(10)) / (4 * math.pi)
    np.testing.assert_allclose(H[:, times > 0.3].mean(axis=0), exact, rtol=1e-2)


@pytest.mark.parametrize("a", [0.5, 1.7])
def test_scaling_law(icosphere, sphere, a):
    v, f, _, basis = sphere
    scaled = compute_eigenbasis(Domain.from_mesh(a * v, f), N_MODES, lumped=True)
    times = default_times(basis, 9)
    np.testing.assert_allclose(hks(scaled, times), hks(basis, times / a**2) / a**2, rtol=1e-10)


def test_scale_invariant_hks_is_invariant_under_scaling(icosphere, ellipsoid):
    v, f, basis = ellipsoid
    grid = si_hks_times(1e-6, n_times=449)  # 28 octaves in steps of 1/16, from 1e-4 / lambda_max
    ref = scale_invariant_hks(basis, grid, n_frequencies=40)
    assert ref.shape == (len(v), 40)
    assert np.ptp(ref[:, 1]) > 1e-2 * np.abs(ref[:, 1]).max()  # the descriptor varies over the shape
    for a in (1.7, 2.0):
        other = compute_eigenbasis(Domain.from_mesh(a * v, f), 60)
        si = scale_invariant_hks(other, grid, n_frequencies=40)
        assert np.abs(si - ref).max() < 1e-4 * np.abs(ref).max()
        # whereas the plain HKS changes a lot (measured: by 9.6 % of its largest value at a = 1.7)
        t = default_times(basis, 5)
        assert np.abs(hks(other, t) - hks(basis, t)).max() > 0.05 * hks(basis, t).max()
    # the default grid has the same structure for every shape (385 samples, step 1/16)
    assert scale_invariant_hks(basis).shape == (len(v), 193)


def test_scale_invariant_hks_needs_a_geometric_grid(ellipsoid):
    basis = ellipsoid[2]
    with pytest.raises(InputDataError, match="geometric"):
        scale_invariant_hks(basis, np.linspace(0.1, 1.0, 20))
    with pytest.raises(InputDataError, match="n_frequencies"):
        scale_invariant_hks(basis, si_hks_times(1e-3, n_times=16), n_frequencies=50)


# ------------------------------------------------------------------ isometry
def test_rigid_motion_leaves_the_hks_unchanged(ellipsoid):
    v, f, basis = ellipsoid
    rng = np.random.default_rng(5)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    moved = compute_eigenbasis(Domain.from_mesh(v @ Q.T + [3.0, -2.0, 1.0], f), 60)
    t = default_times(basis, 10)
    H = hks(basis, t)
    assert np.abs(hks(moved, t) - H).max() <= 1e-10 * H.max()


def _roll(v, radius):
    """Bend the plane ``z = 0`` around the cylinder of axis ``y`` through ``(0, 0, radius)``."""
    x, y = v[:, 0], v[:, 1]
    return np.column_stack([radius * np.sin(x / radius), y, radius * (1.0 - np.cos(x / radius))])


def test_near_isometric_bend_keeps_the_hks_and_a_stretch_does_not(rectangle_mesh):
    v, f = rectangle_mesh(math.pi, 1.0, 48, 16)
    flat = compute_eigenbasis(Domain.from_mesh(v, f), 60, lumped=True)
    t = default_times(flat, 10)
    H = hks(flat, t)
    bent = compute_eigenbasis(Domain.from_mesh(_roll(v, 1.5), f), 60, lumped=True)
    assert np.abs(bent.eigenvalues - flat.eigenvalues).max() < 1e-3 * flat.eigenvalues[-1]
    assert np.max(np.abs(hks(bent, t) - H) / H) < 1e-3
    stretched = v * [1.5, 1.0, 1.0]
    other = compute_eigenbasis(Domain.from_mesh(stretched, f), 60, lumped=True)
    assert np.max(np.abs(hks(other, t) - H) / H) > 0.1


# ------------------------------------------------------------------ distance
def test_hks_distance_is_a_multiscale_pseudometric(ellipsoid):
    v, f, basis = ellipsoid
    t = default_times(basis, 50)
    D = hks_distance(basis, [0, 7, 100], times=t)
    assert D.shape == (3, len(v))
    np.testing.assert_allclose(D[[0, 1, 2], [0, 7, 100]], 0.0, atol=1e-14)
    assert D.min() >= 0
    np.testing.assert_allclose(D[0, 7], D[1, 0], rtol=1e-12)  # symmetric
    assert D[0, 100] <= D[0, 7] + D[1, 100] + 1e-12  # triangle inequality
    # the definition: sqrt of the integral over log t of the squared scaled-HKS difference
    S = scaled_hks(basis, t)
    np.testing.assert_allclose(D[0, 100], np.sqrt(np.trapezoid((S[0] - S[100]) ** 2, np.log(t))), rtol=1e-12)
    # a small time interval sees only local geometry: the distances differ from the long interval
    small = hks_distance(basis, 0, times=t[:10])
    large = hks_distance(basis, 0, times=t)
    assert small.shape == (len(v),) and np.all(small <= large + 1e-15)
    assert not np.allclose(small / small.max(), large / large.max(), atol=0.05)


def test_hks_distance_vanishes_on_a_sphere(sphere):
    basis = sphere[3]
    d = hks_distance(basis, 0)
    assert d.max() < 1e-2 * np.sqrt(np.ptp(np.log(default_times(basis)))) / sphere[2].measure


def test_default_times_and_bad_times(ellipsoid):
    basis = ellipsoid[2]
    t = default_times(basis)
    lam = basis.eigenvalues
    assert t.size == 100
    np.testing.assert_allclose(t[[0, -1]], [4 * math.log(10) / lam[-1], 4 * math.log(10) / lam[1]])
    for bad in (0.0, -1.0, np.nan, [1.0, np.inf]):
        with pytest.raises(InputDataError):
            hks(basis, bad)
    with pytest.raises(InputDataError, match="ascending"):
        hks_distance(basis, 0, times=[2.0, 1.0])
    with pytest.raises(InputDataError, match="source"):
        hks_distance(basis, basis.n_points)
    assert hks(basis, 0.5).shape == (basis.n_points,)


# ---------------------------------------------------------- bag of features
def test_bag_of_features_separates_shapes_and_ignores_resolution_and_motion(icosphere):
    shapes = {}
    for name, (v, f) in {
        "sphere3": icosphere(1.0, 3),
        "sphere4": icosphere(1.0, 4),
        "ellipsoid": (icosphere(1.0, 3)[0] * [1.6, 0.8, 0.6], icosphere(1.0, 3)[1]),
    }.items():
        dom = Domain.from_mesh(v, f)
        # normalise the area so that one time grid fits all shapes
        dom = Domain.from_mesh(v / np.sqrt(dom.measure / (4 * math.pi)), f)
        shapes[name] = (dom, compute_eigenbasis(dom, 40, lumped=True))
    t = np.geomspace(0.05, 2.0, 12)
    desc = {k: hks_descriptors(b, t) for k, (_, b) in shapes.items()}
    for d in desc.values():
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    vocab = bof_vocabulary(np.vstack(list(desc.values())), 8, seed=3)
    assert vocab.shape == (8, 12)
    np.testing.assert_array_equal(vocab, bof_vocabulary(np.vstack(list(desc.values())), 8, seed=3))
    bags = {k: bag_of_features(desc[k], vocab, shapes[k][0].point_masses, normalize=True) for k in shapes}
    for k, bag in bags.items():
        np.testing.assert_allclose(bag.sum(), 1.0, rtol=1e-12)
    raw = bag_of_features(desc["sphere3"], vocab, shapes["sphere3"][0].point_masses)
    np.testing.assert_allclose(raw.sum(), shapes["sphere3"][0].measure, rtol=1e-12)
    same = np.abs(bags["sphere3"] - bags["sphere4"]).sum()
    different = np.abs(bags["sphere3"] - bags["ellipsoid"]).sum()
    assert same < 0.25 * different
    # a hard assignment in the limit sigma -> 0
    hard = bag_of_features(desc["ellipsoid"], vocab, shapes["ellipsoid"][0].point_masses, sigma=1e-6)
    words = np.argmin(((desc["ellipsoid"][:, None, :] - vocab[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_allclose(hard, np.bincount(words, shapes["ellipsoid"][0].point_masses, minlength=8), rtol=1e-9)


def test_bag_of_features_input_checks():
    X = np.eye(3)
    with pytest.raises(InputDataError, match="weights"):
        bag_of_features(X, X, np.ones(2))
    with pytest.raises(InputDataError, match="n_words"):
        bof_vocabulary(X, 4)
    with pytest.raises(InputDataError, match="sigma"):
        bag_of_features(X, X, np.ones(3), sigma=-1.0)


# ----------------------------------------------------------------------- MDS
def test_classical_mds_recovers_a_planar_configuration():
    rng = np.random.default_rng(0)
    P = rng.standard_normal((12, 2)) * [3.0, 1.0]
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    X, lam = classical_mds(D, 2)
    np.testing.assert_allclose(np.linalg.norm(X[:, None] - X[None], axis=-1), D, atol=1e-10)
    assert lam[0] >= lam[1] > 0
    X3, lam3 = classical_mds(D, 3)
    assert lam3[2] < 1e-10 * lam3[0]
    with pytest.raises(InputDataError, match="symmetric"):
        classical_mds(D + np.triu(np.ones_like(D)), 2)


def test_public_names():
    for name in ("hks", "scaled_hks", "hks_distance", "scale_invariant_hks", "bag_of_features", "classical_mds"):
        assert name in hk.__all__


def test_metric_mds_lowers_the_stress_and_is_smacof():
    """Issue 24: metric MDS (SMACOF) beside classical MDS.  Great-circle distances of 30 points on a
    sphere cannot be drawn in the plane: SMACOF started from the classical embedding lowers Kruskal's
    stress-1 (0.192 -> 0.166, measured), matches scikit-learn's SMACOF from the same start, and the stress is
    that of an independent computation (scipy's pdist); Euclidean distances embed with zero stress either
    way."""
    from scipy.spatial.distance import pdist, squareform
    from sklearn.manifold import smacof

    from hksmooth.analysis.signature import mds_stress, metric_mds

    rng = np.random.default_rng(SEED_MDS)
    P = rng.standard_normal((30, 3))
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    D = np.arccos(np.clip(P @ P.T, -1.0, 1.0))
    np.fill_diagonal(D, 0.0)
    Xc, _ = classical_mds(D, 2)
    X, stress = metric_mds(D, 2)

    def stress1(Y):  # independent: scipy's condensed distances
        d, delta = pdist(Y), squareform(D, checks=False)
        return float(np.sqrt(np.sum((d - delta) ** 2) / np.sum(delta**2)))

    assert stress == pytest.approx(stress1(X), rel=1e-12) and mds_stress(D, Xc) == pytest.approx(stress1(Xc), rel=1e-12)
    assert stress < 0.9 * stress1(Xc)
    Xs, _ = smacof(D, n_components=2, init=Xc - Xc.mean(axis=0), n_init=1, max_iter=5000, eps=1e-13,
                   normalized_stress=False)
    assert stress == pytest.approx(stress1(Xs), rel=1e-6)
    np.testing.assert_allclose(X, Xs, atol=1e-3 * np.abs(Xs).max())
    # more starts never end higher; Euclidean distances: zero stress
    assert metric_mds(D, 2, n_init=4, seed=1)[1] <= stress + 1e-12
    Q = rng.standard_normal((12, 2)) * [3.0, 1.0]
    E = np.linalg.norm(Q[:, None] - Q[None], axis=-1)
    assert metric_mds(E, 2)[1] < 1e-8 and mds_stress(E, classical_mds(E, 2)[0]) < 1e-10
    with pytest.raises(InputDataError, match="symmetric"):
        metric_mds(D + np.triu(np.ones_like(D)), 2)
    with pytest.raises(InputDataError, match="init"):
        metric_mds(D, 2, init=np.zeros((3, 2)))


SEED_MDS = 20261224
