"""The compiled union-find TFCE (``hksmooth_native.ctfce``) against the scipy implementation and a brute force.

Both implementations compute the same terms ``e^E h_k^H dh`` per cluster and
threshold and differ only by the order of the additions (the compiled one
sums non-negative node values along the component tree), so they must agree
to a relative 1e-12 at every point (the sums have at most a few hundred
terms: the rounding is about 1e-14), with the same zeros.  References: the
scipy ``connected_components`` implementation (``use_compiled=False``) and a
breadth-first search threshold by threshold (``tests/tfcehelpers.py``).

Without a C compiler the package falls back to scipy and these tests skip,
except on CI (``CI=true``), where a missing build is a failure.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from nativehelpers import require_compiled
from scipy import ndimage
from tfcehelpers import brute_tfce, grid_neighbours, mesh_neighbours

import hksmooth
import hksmooth.analysis.tfce as tfce_module
from hksmooth import paired_test, permutation_test, two_sample_test
from hksmooth.analysis.tfce import TFCE, ctfce

require_compiled(ctfce, "ctfce", "TFCE")

SEED = 20261216
RTOL = 1e-12
TAILS = ("greater", "less", "two-sided")


def _pair(domain=None, *, edges=None, **options):
    """The compiled and the scipy TFCE of one graph."""
    if domain is not None:
        out = [TFCE.from_domain(domain, use_compiled=flag, **options) for flag in (True, False)]
    else:
        out = [TFCE.from_edges(*edges, use_compiled=flag, **options) for flag in (True, False)]
    assert [t.implementation for t in out] == ["compiled", "scipy"]
    return out


def _same(got, ref):
    """Equal to a relative RTOL at every point; zero exactly where the reference is zero."""
    got, ref = np.asarray(got), np.asarray(ref)
    assert got.shape == ref.shape
    np.testing.assert_array_equal(got == 0, ref == 0)
    np.testing.assert_allclose(got, ref, rtol=RTOL, atol=0)


def _irregular_mask(shape, seed):
    rng = np.random.default_rng(seed)
    mask = ndimage.binary_opening(rng.random(shape) < 0.75)
    mask[: shape[0] // 3, : shape[1] // 2, :] = False  # a notch
    return mask


def _field(mask, seed, width=1.2):
    rng = np.random.default_rng(seed)
    f = ndimage.gaussian_filter(rng.standard_normal(mask.shape), width)[mask]
    return 3.0 * (f - f.mean()) / f.std()


@pytest.mark.parametrize("connectivity", [6, 26])
def test_equals_scipy_and_brute_force_on_an_irregular_volume(connectivity):
    """Irregular 3D masks with anisotropic voxels, both tails, extent by mass and by count;
    a small mask also against the breadth-first search."""
    spacing = (1.0, 1.5, 2.0)
    mask = _irregular_mask((22, 20, 18), SEED + connectivity)
    dom = hksmooth.Domain.from_mask(mask, spacing=spacing, connectivity=connectivity)
    stat = _field(mask, SEED)
    for extent in ("mass", "count"):
        fast, ref = _pair(dom, extent=extent)
        for tail in TAILS:
            got = fast(stat, tail=tail)
            _same(got, ref(stat, tail=tail))
            assert np.count_nonzero(got) > 0.2 * got.size  # a real test: most points score
    small = _irregular_mask((8, 7, 6), SEED + 1)
    dom = hksmooth.Domain.from_mask(small, spacing=spacing, connectivity=connectivity)
    nbrs = grid_neighbours(small, connectivity)
    stat = _field(small, SEED + 2, width=1.0)
    fast, ref = _pair(dom)
    for s, tail in ((stat, "greater"), (-stat, "less")):
        bfs = brute_tfce(s, nbrs, dom.point_masses, 0.5, 2.0, s.max() / 100)
        _same(fast(stat, tail=tail), bfs)
        _same(ref(stat, tail=tail), bfs)


def test_equals_scipy_and_brute_force_on_a_surface(rectangle_mesh):
    """A surface (E = 1, extent = lumped vertex areas), several maps at once with their own dh."""
    rng = np.random.default_rng(SEED + 3)
    v, f = rectangle_mesh(2.0, 1.0, 14, 9)
    dom = hksmooth.Domain.from_mesh(v, f)
    assert np.ptp(dom.point_masses) > 0.2 * dom.point_masses.max()  # areas differ: mass is not count
    phase = rng.uniform(0, 2 * np.pi, (4, 1))
    maps = np.sin(3 * v[:, 0] + phase) * np.cos(2 * v[:, 1]) + 0.3 * rng.standard_normal((4, len(v)))
    maps *= np.array([[1.0], [2.0], [0.5], [4.0]])  # a different dh = max / 100 per map
    fast, ref = _pair(dom, H=1.5)
    for tail in TAILS:
        _same(fast(maps, tail=tail), ref(maps, tail=tail))
    nbrs = mesh_neighbours(len(v), f)
    got = fast(maps)
    for row, g in zip(maps, got):
        _same(g, brute_tfce(row, nbrs, dom.point_masses, 1.0, 1.5, row.max() / 100))


def test_ties_on_the_thresholds_and_plateaus():
    """Values exactly on the thresholds k dh (the 1e-9 dh convention), large plateaus of one value."""
    mask = _irregular_mask((16, 15, 12), SEED + 4)
    dom = hksmooth.Domain.from_mask(mask, spacing=(1.0, 1.2, 0.8), connectivity=6)
    stat = np.round(_field(mask, SEED + 5) * 2) / 4  # multiples of dh = 0.25, many equal values
    assert np.unique(stat).size < stat.size / 20
    fast, ref = _pair(dom, dh=0.25)
    for tail in TAILS:
        _same(fast(stat, tail=tail), ref(stat, tail=tail))
    # a value a hair below a threshold reaches it (within 1e-9 dh), one clearly below does not
    edges = ([0, 1], [1, 2])
    fast, ref = _pair(edges=edges + (np.ones(3),), dh=0.5)
    s = np.array([1.0 - 1e-12, 1.0, 1.0 - 1e-3])
    _same(fast(s), ref(s))
    # h = 0.5: all three joined (extent 3); h = 1: the first two (extent 2)
    np.testing.assert_allclose(fast(s)[:2], (3**0.5 * 0.5**2 + 2**0.5 * 1.0**2) * 0.5, rtol=RTOL)
    np.testing.assert_allclose(fast(s)[2], 3**0.5 * 0.5**2 * 0.5, rtol=RTOL)


def test_negative_and_below_threshold_maps_score_zero():
    mask = _irregular_mask((10, 9, 8), SEED + 6)
    dom = hksmooth.Domain.from_mask(mask, connectivity=26)
    stat = _field(mask, SEED + 7)
    fast, ref = _pair(dom)
    neg = -np.abs(stat) - 0.1
    assert np.all(fast(neg) == 0) and np.all(ref(neg) == 0)
    _same(fast(neg, tail="two-sided"), ref(neg, tail="two-sided"))
    assert np.all(fast(neg, tail="two-sided") < 0)
    assert np.all(fast(np.zeros(dom.n_points), tail="two-sided") == 0)
    fast, ref = _pair(dom, dh=10.0)  # every value below the first threshold
    assert np.all(fast(stat, tail="two-sided") == 0) and np.all(ref(stat, tail="two-sided") == 0)
    # mixed: rows all-negative, all-zero and ordinary in one call
    fast, ref = _pair(dom)
    maps = np.vstack([neg, np.zeros(dom.n_points), stat, -stat])
    _same(fast(maps, tail="two-sided"), ref(maps, tail="two-sided"))


def test_one_point_and_edgeless_graphs():
    """One voxel: TFCE = w^E dh^(H+1) sum_k k^H; isolated points score alone."""
    mask = np.zeros((3, 3, 3), bool)
    mask[1, 1, 1] = True
    dom = hksmooth.Domain.from_mask(mask, spacing=(1.0, 2.0, 3.0))
    fast, ref = _pair(dom)
    dh = 2.0 / 100
    exact = 6.0**0.5 * dh**3 * np.sum(np.arange(1, 101, dtype=float) ** 2)
    for t in (fast, ref):
        np.testing.assert_allclose(t(np.array([2.0])), [exact], rtol=1e-13)
        assert t(np.array([-2.0]))[0] == 0
        np.testing.assert_allclose(t(np.array([-2.0]), tail="two-sided"), [-exact], rtol=1e-13)
    w = np.array([1.0, 2.0, 3.0, 4.0])
    fast, ref = _pair(edges=([], [], w), E=1.0, dh=0.1)
    s = np.array([0.35, 1.0, -0.5, 0.05])
    _same(fast(s), ref(s))
    np.testing.assert_allclose(fast(s), w * 0.1**3 * np.array([1 + 4 + 9, 385, 0, 0]) / 1.0, rtol=1e-13)


def test_random_graphs_with_many_levels():
    """Random sparse graphs (several components, duplicate and self edges, random masses), fixed small
    dh (hundreds of thresholds) and the default dh: every shape of component tree."""
    rng = np.random.default_rng(SEED + 8)
    for trial in range(40):
        n = int(rng.integers(1, 60))
        m = int(rng.integers(0, 3 * n))
        p, q = rng.integers(0, n, m), rng.integers(0, n, m)
        w = rng.uniform(0.1, 3.0, n)
        stat = rng.standard_normal((3, n)) * rng.uniform(0.5, 5.0)
        stat[1] = np.round(stat[1])  # ties
        options = {} if trial % 2 else {"dh": 0.01}
        fast, ref = _pair(edges=(p, q, w), E=float(rng.uniform(0.3, 2.0)), H=float(rng.uniform(0.0, 3.0)), **options)
        for tail in TAILS:
            _same(fast(stat, tail=tail), ref(stat, tail=tail))


class _Counting:
    """Stands in for the ctfce module and counts the maps it scores."""

    def __init__(self):
        self.maps = 0

    def positive(self, *args):
        self.maps += args[-2]
        return ctfce.positive(*args)


def _inference_case(seed):
    rng = np.random.default_rng(seed)
    mask = _irregular_mask((9, 10, 8), seed)
    dom = hksmooth.Domain.from_mask(mask, spacing=(1.0, 1.0, 1.5))
    raw = ndimage.gaussian_filter(rng.standard_normal((12,) + mask.shape), (0, 1.0, 1.0, 1.0))
    return dom, raw[:, mask] / raw.std()


@pytest.mark.parametrize("test", ["permutation", "paired", "two_sample"])
def test_permutation_paths_use_it_and_agree(test, monkeypatch):
    """permutation_test / paired_test / two_sample_test with ``tfce=``: the compiled TFCE scores the
    observed and every permuted map, and the results equal those of the scipy TFCE."""
    dom, Y = _inference_case(SEED + 9)
    Y[:6, : Y.shape[1] // 2] += 0.8  # an effect, so that TFCE has clusters to find
    X = np.column_stack([np.ones(12), np.repeat([1.0, 0.0], 6)])

    def run(tf):
        if test == "permutation":
            return permutation_test(Y, X, [0, 1], n_perm=49, seed=3, tfce=tf)
        if test == "paired":
            return paired_test(Y[:6], Y[6:], n_perm=49, seed=3, tfce=tf)
        return two_sample_test(Y[:6], Y[6:], n_perm=49, seed=3, tfce=tf)

    fast, ref = _pair(dom)
    counter = _Counting()
    monkeypatch.setattr(tfce_module, "ctfce", counter)
    a = run(fast)
    assert counter.maps >= 2 * 50  # two tails of the observed and of 49 permuted maps
    seen = counter.maps
    b = run(ref)
    assert counter.maps == seen  # the scipy reference never calls it
    _same(a.tfce, b.tfce)
    _same(a.max_null_tfce, b.max_null_tfce)
    np.testing.assert_array_equal(a.p_fwer_tfce, b.p_fwer_tfce)
    assert np.abs(a.tfce).max() > 0
    # a domain passed as tfce= builds the default TFCE, which is the compiled one
    assert tfce_module.TFCE.from_domain(dom).implementation == "compiled"


def test_pickles_for_dask_workers():
    mask = _irregular_mask((8, 8, 8), SEED + 10)
    dom = hksmooth.Domain.from_mask(mask)
    fast, _ = _pair(dom)
    stat = _field(mask, SEED + 11)
    before = fast(stat, tail="two-sided")  # the CSR graph is built and cached
    clone = pickle.loads(pickle.dumps(fast))
    assert clone.implementation == "compiled"
    np.testing.assert_array_equal(clone(stat, tail="two-sided"), before)


def test_the_extension_checks_its_buffers():
    """Bad calls raise instead of reading out of bounds."""
    t = TFCE.from_edges([0, 1], [1, 2], np.ones(3))
    indptr, indices = t.neighbours
    L = np.array([[1, 2, 0]], dtype=np.int64)
    out = np.empty((1, 3))
    dh = np.array([0.5])
    args = (t.weights, 0.5, 2.0, dh, out, 1, 3)
    ctfce.positive(L, indptr, indices, *args)
    with pytest.raises(ValueError, match="out of range"):
        ctfce.positive(L, indptr, np.array([1, 0, 3, 1], dtype=np.int32), *args)
    with pytest.raises(ValueError, match="non-negative"):
        ctfce.positive(-L, indptr, indices, *args)
    with pytest.raises(ValueError, match="must not decrease"):
        ctfce.positive(L, np.array([0, 3, 1, 4], dtype=np.int64), indices, *args)
    with pytest.raises(ValueError, match="expected at least"):
        ctfce.positive(L[:, :2].copy(), indptr, indices, *args)
    with pytest.raises(ValueError, match="expected at least"):
        ctfce.positive(L.astype(np.int32), indptr, indices, *args)
