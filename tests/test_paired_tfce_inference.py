"""Paired t with sign-flip permutations, and TFCE family-wise error from permutation maxima.

References: ``scipy.stats.ttest_rel`` / ``ttest_1samp``, brute-force
enumeration of every sign flip or split, simulated null studies whose
rejection rate must lie in a stated binomial interval of alpha.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import ndimage, stats

import hksmooth
from hksmooth import paired_t, paired_test, two_sample_t, two_sample_test
from hksmooth.analysis.tfce import TFCE
from hksmooth.errors import InputDataError

SEED = 20261215


def _smooth_fields(rng, n_subjects, shape, width=1.0, noise=None):
    """Spatially correlated fields on a grid, flattened: (n_subjects, prod(shape))."""
    raw = rng.standard_normal((n_subjects,) + shape) if noise is None else noise((n_subjects,) + shape)
    out = np.stack([ndimage.gaussian_filter(r, width, mode="nearest") for r in raw])
    return out.reshape(n_subjects, -1) / out.std()


def test_paired_t_is_scipy_ttest_rel():
    rng = np.random.default_rng(SEED)
    base = rng.standard_normal((9, 40))
    a = base + 0.3 * rng.standard_normal((9, 40)) + 0.2
    b = base + 0.3 * rng.standard_normal((9, 40))
    t, df = paired_t(a, b)
    ref = stats.ttest_rel(a, b, axis=0)
    np.testing.assert_allclose(t, ref.statistic, rtol=1e-12)
    assert df == 8
    res = paired_test(a, b, n_perm=99, seed=1)
    np.testing.assert_allclose(res.t, ref.statistic, rtol=1e-10)
    np.testing.assert_allclose(res.p_uncorrected, ref.pvalue, rtol=1e-8)
    assert res.df == 8 and not res.exact and res.n_labellings == 2**9 and res.n_perm == 99


@pytest.mark.parametrize("tail", ["two-sided", "greater", "less"])
def test_exact_sign_flips_match_a_brute_force_enumeration(tail):
    """N = 6: all 64 sign flips are enumerated (n_perm >= 63); p-values equal the brute force."""
    rng = np.random.default_rng(SEED + 1)
    N, n = 6, 7
    a = rng.standard_normal((N, n)) + np.linspace(0, 1.5, n)
    b = rng.standard_normal((N, n))
    d = a - b
    maxima = []
    for signs in itertools.product((1.0, -1.0), repeat=N):
        t = stats.ttest_1samp(d * np.array(signs)[:, None], 0.0, axis=0).statistic
        s = np.abs(t) if tail == "two-sided" else (t if tail == "greater" else -t)
        maxima.append(s.max())
    maxima = np.array(maxima)
    t_obs = stats.ttest_1samp(d, 0.0, axis=0).statistic
    s_obs = np.abs(t_obs) if tail == "two-sided" else (t_obs if tail == "greater" else -t_obs)
    p_ref = np.array([(maxima >= s - 1e-9).sum() for s in s_obs]) / 64.0
    res = paired_test(a, b, n_perm=63, tail=tail)
    assert res.exact and res.n_labellings == 64 and res.n_perm == 63
    np.testing.assert_allclose(res.p_fwer, p_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.sort(res.max_null), np.sort(maxima[1:]), rtol=1e-10)
    # flipping every sign keeps |t|: 2 of 64 labellings give the observed two-sided statistic
    assert res.p_min == pytest.approx((2 if tail == "two-sided" else 1) / 64)
    # one fewer permutation than the flips: random draws instead
    assert not paired_test(a, b, n_perm=62, tail=tail).exact


def test_random_sign_flips_are_seeded_and_refuse_unequal_pairs():
    rng = np.random.default_rng(SEED + 2)
    a, b = rng.standard_normal((12, 30)), rng.standard_normal((12, 30))
    r1 = paired_test(a, b, n_perm=200, seed=5)
    r2 = paired_test(a, b, n_perm=200, seed=5)
    r3 = paired_test(a, b, n_perm=200, seed=6)
    np.testing.assert_array_equal(r1.max_null, r2.max_null)
    assert not np.array_equal(r1.max_null, r3.max_null)
    assert not r1.exact and np.allclose(r1.p_fwer * 201, np.round(r1.p_fwer * 201))
    with pytest.raises(InputDataError, match="same subjects"):
        paired_test(a, b[:11])
    with pytest.raises(InputDataError, match="same subjects"):
        paired_t(a, b[:, :29])


def _binomial_interval(n_sim, alpha, level=0.999):
    lo, hi = stats.binom.interval(level, n_sim, alpha)
    return int(lo), int(hi)


def test_paired_fwer_under_the_null_is_nominal():
    """300 null studies of 12 pairs on a 9 x 8 grid, heavy-tailed symmetric noise (t, 3 df).

    19 random sign flips: p_fwer <= 0.05 exactly when the observed maximum
    exceeds all 19, which has probability 1/20 under the null (up to the
    2/4096 chance that a draw repeats the identity or its negation).  The
    count of rejections must lie in the 99.9% binomial interval of 300 x 0.05.
    """
    rng = np.random.default_rng(SEED + 3)
    n_sim, hits = 300, 0
    for k in range(n_sim):
        d = _smooth_fields(rng, 12, (9, 8), noise=lambda s: rng.standard_t(3, size=s))
        res = paired_test(d + 1.0, np.ones_like(d), n_perm=19, seed=k)
        hits += bool(np.any(res.p_fwer <= 0.05))
    lo, hi = _binomial_interval(n_sim, 0.05)
    assert lo <= hits <= hi, f"FWER {hits / n_sim:.3f}: {hits} rejections outside [{lo}, {hi}] of {n_sim}"


def test_tfce_null_maxima_are_those_of_every_split():
    """3 + 3 subjects: the 19 other splits, each t-map's maximum |TFCE| by the direct route."""
    rng = np.random.default_rng(SEED + 4)
    mask = np.ones((6, 5), bool)
    dom = hksmooth.Domain.from_mask(mask, connectivity=8)
    Y = _smooth_fields(rng, 6, (6, 5))
    Y[:3] += 0.8 * (np.arange(30) % 5 < 2)
    tf = TFCE.from_domain(dom)
    res = two_sample_test(Y[:3], Y[3:], n_perm=100, tfce=tf)
    assert res.exact and res.n_perm == 19
    maxima = []
    for a in itertools.combinations(range(6), 3):
        rest = [i for i in range(6) if i not in a]
        t, _ = two_sample_t(Y[list(a)], Y[rest])
        maxima.append(np.abs(tf.signed(t)).max())
    np.testing.assert_allclose(np.sort(res.max_null_tfce), np.sort(maxima[1:]), rtol=1e-10)
    t_obs, _ = two_sample_t(Y[:3], Y[3:])
    np.testing.assert_allclose(res.tfce, tf.signed(t_obs), rtol=1e-12)
    np.testing.assert_allclose(res.tfce, tf.positive(t_obs) - tf.positive(-t_obs), rtol=1e-12)
    p_ref = np.array([(np.array(maxima) >= s - 1e-9 * max(s, 1)).sum() for s in np.abs(res.tfce)]) / 20
    np.testing.assert_allclose(res.p_fwer_tfce, p_ref, atol=1e-12)
    # one-sided: the TFCE of t (or -t), and its own maxima
    less = two_sample_test(Y[:3], Y[3:], n_perm=100, tfce=dom, tail="less")
    np.testing.assert_allclose(less.tfce, tf.positive(-t_obs), rtol=1e-12)
    assert np.all(less.p_fwer_tfce[less.tfce == 0] == 1.0)


@pytest.mark.parametrize("test", ["two-sample", "paired"])
def test_tfce_fwer_under_the_null_is_nominal(test):
    """300 null studies on an 8 x 8 voxel grid (8-connected), 19 random permutations each.

    As for the maximum t, P(p_fwer_tfce <= 0.05) = 1/20 under the null; the
    rejection count must lie in the 99.9% binomial interval of 300 x 0.05.
    """
    rng = np.random.default_rng(SEED + 5 + (test == "paired"))
    dom = hksmooth.Domain.from_mask(np.ones((8, 8), bool), connectivity=8)
    tf = TFCE.from_domain(dom)
    n_sim, hits, hits_t = 300, 0, 0
    for k in range(n_sim):
        Y = _smooth_fields(rng, 10, (8, 8))
        if test == "paired":
            res = paired_test(Y, np.zeros_like(Y), n_perm=19, seed=k, tfce=tf)
        else:
            res = two_sample_test(Y[:5], Y[5:], n_perm=19, seed=k, tfce=tf)
        hits += bool(np.any(res.p_fwer_tfce <= 0.05))
        hits_t += bool(np.any(res.p_fwer <= 0.05))
    lo, hi = _binomial_interval(n_sim, 0.05)
    assert lo <= hits <= hi, f"TFCE FWER {hits / n_sim:.3f}: {hits} outside [{lo}, {hi}] of {n_sim}"
    assert lo <= hits_t <= hi


def test_tfce_finds_an_extended_weak_effect():
    """A broad effect (a 7 x 7 block, 1 sd): TFCE, which pools the cluster, finds it at 0.05 with
    a smaller FWER p than the voxel maximum (a seeded sanity check of power, not a theorem)."""
    rng = np.random.default_rng(SEED + 7)
    mask = np.ones((12, 12), bool)
    dom = hksmooth.Domain.from_mask(mask)
    Y = _smooth_fields(rng, 16, (12, 12), width=1.0)
    blob = np.zeros((12, 12), bool)
    blob[2:9, 2:9] = True
    Y[:8] += 1.0 * blob.ravel()
    res = two_sample_test(Y[:8], Y[8:], n_perm=499, seed=3, tfce=dom, tail="greater")
    assert res.p_fwer_tfce[blob.ravel()].min() <= 0.05
    assert res.p_fwer_tfce[~blob.ravel()].min() > 0.05
    assert res.p_fwer_tfce[blob.ravel()].min() <= res.p_fwer[blob.ravel()].min()


def test_tfce_graph_must_match_the_data():
    dom = hksmooth.Domain.from_mask(np.ones((3, 3), bool))
    with pytest.raises(InputDataError, match="9 points"):
        paired_test(np.ones((4, 8)), np.zeros((4, 8)), tfce=dom)
    with pytest.raises(InputDataError, match="TFCE or a Domain"):
        paired_test(np.ones((4, 9)), np.zeros((4, 9)), tfce="yes")


def test_sign_flips_and_tfce_over_dask_workers_are_the_single_process_result():
    """The blocks of sign flips (and their TFCE maxima) are drawn here: a client changes nothing."""
    import distributed  # a dependency of hksmooth (pyproject)

    rng = np.random.default_rng(SEED + 8)
    dom = hksmooth.Domain.from_mask(np.ones((6, 6), bool))
    a, b = rng.standard_normal((10, 36)), rng.standard_normal((10, 36))
    alone = paired_test(a, b, n_perm=300, seed=2, tfce=dom)
    with distributed.Client(processes=False, n_workers=2, threads_per_worker=1, dashboard_address=None) as client:
        spread = paired_test(a, b, n_perm=300, seed=2, tfce=dom, client=client)
    np.testing.assert_array_equal(spread.max_null, alone.max_null)
    np.testing.assert_array_equal(spread.max_null_tfce, alone.max_null_tfce)
    np.testing.assert_array_equal(spread.p_fwer_tfce, alone.p_fwer_tfce)
