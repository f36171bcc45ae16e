"""Exact permutation tests for small groups (issue 12 item 17) and the memory check of the null.

With 4 + 4 subjects there are only C(8, 4) = 70 labellings: drawing 999 random
ones repeats them and hides that the smallest FWER p-value is 2/70.  When the
labellings number at most ``n_perm + 1``, every one is enumerated once; the
references here enumerate them independently (itertools, scipy's t, a refit
of every permuted data set) and must agree to rounding.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from hksmooth.analysis.inference import (
    glm_contrast,
    permutation_test,
    plan_permutations,
    two_sample_t,
    two_sample_test,
)
from hksmooth.errors import MemoryBudgetError

SEED = 20261231


def _brute_two_sample(A, B, tail):
    """Max statistic of every split of the subjects into groups of len(A) and len(B)."""
    Y = np.vstack([A, B])
    N, na = len(Y), len(A)
    maxima = []
    for S in itertools.combinations(range(N), na):
        inside = np.zeros(N, bool)
        inside[list(S)] = True
        t, _ = two_sample_t(Y[inside], Y[~inside])
        s = np.abs(t) if tail == "two-sided" else (t if tail == "greater" else -t)
        maxima.append(s.max())
    return np.asarray(maxima)  # the first split is the observed labelling


def _stat(t, tail):
    return np.abs(t) if tail == "two-sided" else (t if tail == "greater" else -t)


@pytest.mark.parametrize("na, nb, tail, p_min", [(4, 4, "two-sided", 2 / 70), (3, 5, "two-sided", 1 / 56),
                                                 (4, 4, "greater", 1 / 70), (3, 4, "less", 1 / 35)])
def test_small_groups_enumerate_every_labelling(na, nb, tail, p_min):
    rng = np.random.default_rng(SEED + na * 10 + nb)
    n = 40
    A = rng.standard_normal((na, n))
    B = rng.standard_normal((nb, n))
    A[:, :4] += 8.0 if tail != "less" else -8.0  # a strong effect: the smallest attainable p is reached
    res = two_sample_test(A, B, n_perm=999, seed=3, tail=tail)
    M = math.comb(na + nb, na)
    assert res.exact and res.n_labellings == M and res.n_perm == M - 1
    assert res.p_min == pytest.approx(p_min, rel=1e-12)
    brute = _brute_two_sample(A, B, tail)
    np.testing.assert_allclose(np.sort(res.max_null), np.sort(brute[1:]), rtol=1e-10)
    stat = _stat(two_sample_t(A, B)[0], tail)
    expected = np.array([np.sum(brute >= s - 1e-10 * max(1.0, s)) for s in stat]) / M
    np.testing.assert_allclose(res.p_fwer, expected, rtol=0, atol=1e-12)
    # exact p-values are multiples of 1/M, never below the smallest attainable one
    np.testing.assert_allclose(res.p_fwer * M, np.round(res.p_fwer * M), atol=1e-9)
    assert res.p_fwer.min() >= res.p_min - 1e-12
    assert res.p_fwer.min() == pytest.approx(res.p_min)  # the strong effect reaches it
    # the seed plays no part in an exact test
    again = two_sample_test(A, B, n_perm=999, seed=99, tail=tail)
    np.testing.assert_array_equal(again.p_fwer, res.p_fwer)
    # the FWER threshold and the p-values say the same
    np.testing.assert_array_equal(res.significant, stat > res.threshold)


def test_enumeration_starts_exactly_at_n_perm_plus_one_labellings():
    rng = np.random.default_rng(SEED)
    A, B = rng.standard_normal((4, 10)), rng.standard_normal((4, 10))
    assert two_sample_test(A, B, n_perm=69).exact  # 70 = n_perm + 1
    random = two_sample_test(A, B, n_perm=68, seed=1)
    assert not random.exact and random.n_perm == 68 and random.n_labellings == 70
    assert random.p_min == pytest.approx(1 / 69)
    np.testing.assert_allclose(random.p_fwer * 69, np.round(random.p_fwer * 69), atol=1e-9)


def test_glm_permutations_enumerate_all_orderings_with_a_covariate():
    """N = 5 subjects with an intercept, a group and a covariate: 5! = 120 orderings of the
    Freedman-Lane residuals, each refitted from scratch here."""
    rng = np.random.default_rng(SEED + 1)
    N, n = 5, 12
    age = rng.normal(0, 1, N)
    X = np.column_stack([np.ones(N), [1.0, 1.0, 0.0, 0.0, 0.0], age])
    Y = rng.standard_normal((N, n)) + 1.5 * age[:, None]
    c = np.array([0.0, 1.0, 0.0])
    res = permutation_test(Y, X, c, n_perm=500, seed=5)
    assert res.exact and res.n_labellings == 120 and res.n_perm == 119
    Z = X[:, [0, 2]]
    Yz = Z @ np.linalg.lstsq(Z, Y, rcond=None)[0]
    Rz = Y - Yz
    brute = np.array([np.abs(glm_contrast(Yz + Rz[list(p)], X, c).t).max() for p in itertools.permutations(range(N))])
    np.testing.assert_allclose(np.sort(res.max_null), np.sort(brute[1:]), rtol=1e-9)
    # orderings that swap the two group-1 subjects (or permute the rest among themselves) change the
    # covariate's pairing, so only the identity is equivalent: p_min = 1/120
    assert res.p_min == pytest.approx(1 / 120)
    t_obs = np.abs(glm_contrast(Y, X, c).t)
    expected = np.array([np.sum(brute >= s - 1e-10 * max(1.0, s)) for s in t_obs]) / 120
    np.testing.assert_allclose(res.p_fwer, expected, atol=1e-12)


def test_without_nuisance_equal_groups_count_their_relabellings():
    """permutation_test on a two-group design enumerates N! orderings; the 2 * 3! * 3! = 72
    orderings that keep or swap the groups give the observed |t|: p_min = 72 / 720."""
    rng = np.random.default_rng(SEED + 2)
    X = np.repeat(np.eye(2), 3, axis=0)
    Y = rng.standard_normal((6, 8))
    res = permutation_test(Y, X, [1.0, -1.0], n_perm=1000)
    assert res.exact and res.n_labellings == 720
    assert res.p_min == pytest.approx(72 / 720)
    split = two_sample_test(Y[:3], Y[3:], n_perm=1000)
    np.testing.assert_allclose(res.p_fwer, split.p_fwer, atol=1e-12)  # the same exact test


def test_plan_refuses_a_null_distribution_beyond_the_memory_budget():
    """--n-perm 1e11 with groups too large to enumerate: 745 GiB refused before any allocation."""
    with pytest.raises(MemoryBudgetError, match="745 GiB") as info:
        plan_permutations(10**11, n_subjects=40, group_sizes=(20, 20))
    assert "n_perm" not in str(info.value) and "--" not in str(info.value)
    # a budget that holds it, and small groups that are enumerated however large n_perm is
    plan = plan_permutations(10**11, n_subjects=40, group_sizes=(20, 20), memory_budget=10**12)
    assert not plan.exact and plan.n_null == 10**11 and plan.n_labellings == math.comb(40, 20)
    plan = plan_permutations(10**11, n_subjects=8, group_sizes=(4, 4))
    assert plan.exact and plan.n_null == 69
    huge = plan_permutations(1000, n_subjects=5000)
    assert not huge.exact and huge.n_labellings == math.inf


def test_random_permutations_unchanged_for_large_groups():
    """Above the enumeration limit the random draws are those of numpy's seeded generator, as before."""
    rng = np.random.default_rng(SEED + 3)
    A, B = rng.standard_normal((6, 15)), rng.standard_normal((6, 15))  # C(12, 6) = 924 labellings
    res = two_sample_test(A, B, n_perm=200, seed=11)
    assert not res.exact and res.n_perm == 200 and res.p_min == pytest.approx(1 / 201)
    Y = np.vstack([A, B])
    perms = np.random.default_rng(11).permuted(np.tile(np.arange(12), (200, 1)), axis=1)
    inside = np.argsort(perms, axis=1) < 6  # subjects that the permutation puts in group A
    brute = [np.abs(two_sample_t(Y[m], Y[~m])[0]).max() for m in inside]
    np.testing.assert_allclose(res.max_null, brute, rtol=1e-10)
