"""Threshold-free cluster enhancement on a domain's own neighbour graph.

References: an independent brute force (a Python breadth-first search over
an explicit neighbour list, threshold by threshold), the analytic score of a
plateau, and invariances of the definition.
"""

from __future__ import annotations

import numpy as np
import pytest
from tfcehelpers import brute_tfce as _brute_tfce
from tfcehelpers import grid_neighbours as _grid_neighbours
from tfcehelpers import mesh_neighbours

import hksmooth
from hksmooth.analysis.tfce import TFCE, tfce
from hksmooth.errors import InputDataError

SEED = 20261215


@pytest.mark.parametrize("connectivity", [6, 26])
def test_matches_a_brute_force_search_on_a_random_volume(connectivity):
    """A smoothed random field on an irregular 3D mask (anisotropic voxels), two tails."""
    rng = np.random.default_rng(SEED)
    mask = np.ones((7, 6, 5), bool)
    mask[4:, 3:, :] = False
    mask[1, 1, 1:4] = False
    dom = hksmooth.Domain.from_mask(mask, spacing=(1.0, 1.5, 2.0), connectivity=connectivity)
    from scipy import ndimage

    field = ndimage.gaussian_filter(rng.standard_normal(mask.shape), 1.0)[mask]
    field = field / field.std()
    nbrs = _grid_neighbours(mask, connectivity)
    for tail_stat, tail in ((field, "greater"), (-field, "less")):
        got = tfce(field, dom, tail=tail)  # E = 0.5 (a volume), H = 2, dh = max / 100
        dh = tail_stat.max() / 100
        ref = _brute_tfce(tail_stat, nbrs, dom.point_masses, 0.5, 2.0, dh)
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * ref.max())
        assert np.all(got[tail_stat < dh] == 0) and np.all(got[tail_stat >= dh] > 0)
    two = tfce(field, dom, tail="two-sided")
    np.testing.assert_allclose(two, tfce(field, dom) - tfce(-field, dom), rtol=0, atol=0)


def test_matches_a_brute_force_search_on_a_surface(rectangle_mesh):
    """Surface: E = 1 (Workbench) by default, extent = lumped vertex area, fixed dh, many maps at once."""
    rng = np.random.default_rng(SEED + 1)
    v, f = rectangle_mesh(2.0, 1.0, 12, 7)
    dom = hksmooth.Domain.from_mesh(v, f)
    assert dom.tfce_extent_exponent == 1.0
    nbrs = mesh_neighbours(len(v), f)
    phase = rng.uniform(0, 2 * np.pi, (3, 1))
    smooth = np.sin(3 * v[:, 0] + phase) * np.cos(2 * v[:, 1]) + 0.3 * rng.standard_normal((3, len(v)))  # (3, n)
    got = tfce(smooth, dom, dh=0.01, H=1.5)
    for row, g in zip(smooth, got):
        ref = _brute_tfce(row, nbrs, dom.point_masses, 1.0, 1.5, 0.01)
        np.testing.assert_allclose(g, ref, rtol=1e-12, atol=1e-12 * ref.max())


@pytest.mark.parametrize("E,H", [(0.5, 2.0), (1.0, 2.0), (2.0 / 3.0, 3.0)])
def test_a_plateau_scores_its_analytic_value(E, H):
    """One plateau of value v and extent s: TFCE = s^E v^(H+1) / (H+1) as dh -> 0.

    The right Riemann sum over h_k = k dh <= v differs from the integral by at
    most s^E v^H dh (h^H is increasing); with v / dh an integer the error is
    s^E v^H dh / 2 + O(dh^2): first order, checked by the ratio of errors.
    """
    mask = np.zeros((9, 8), bool)
    mask[1:8, 1:7] = True
    dom = hksmooth.Domain.from_mask(mask, spacing=(0.5, 0.8))
    ij = np.argwhere(mask)
    plateau = (ij[:, 0] >= 2) & (ij[:, 0] <= 4) & (ij[:, 1] >= 2) & (ij[:, 1] <= 5)
    v = 2.7
    stat = np.where(plateau, v, -1.0)
    s = plateau.sum() * 0.5 * 0.8
    exact = s**E * v ** (H + 1) / (H + 1)
    errors = []
    for n_steps in (50, 100, 200, 400):
        dh = v / n_steps
        got = tfce(stat, dom, E=E, H=H, n_steps=n_steps)
        assert np.ptp(got[plateau]) <= 1e-12 * exact and np.all(got[~plateau] == 0)
        err = got[plateau][0] - exact
        assert abs(err) <= s**E * v**H * dh
        errors.append(err)
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    np.testing.assert_allclose(ratios, 2.0, rtol=0.05)
    # dh that does not divide v: still within the bound
    got = tfce(stat, dom, E=E, H=H, dh=0.07)
    assert abs(got[plateau][0] - exact) <= s**E * v**H * 0.07


def test_separate_plateaus_and_a_bridge():
    """Two plateaus in separate components score alone; joined by a bridge they share the extent."""
    mask = np.ones((3, 11), bool)
    dom = hksmooth.Domain.from_mask(mask, connectivity=4)
    stat = np.zeros((3, 11)) - 1
    stat[:, 1:4] = 2.0
    stat[:, 7:10] = 2.0
    apart = tfce(stat[mask], dom, E=0.5, H=2, n_steps=200)
    alone = tfce(np.where(np.arange(33) % 11 < 5, stat[mask], -1), dom, E=0.5, H=2, n_steps=200)
    np.testing.assert_allclose(apart[(np.arange(33) % 11 < 5)], alone[(np.arange(33) % 11 < 5)], rtol=1e-13)
    bridged = stat.copy()
    bridged[1, 4:7] = 2.0
    joined = tfce(bridged[mask], dom, E=0.5, H=2, n_steps=200)
    # each plateau point now sees the extent 9 + 3 + 9 instead of 9
    np.testing.assert_allclose(joined[1], apart[1] * (21 / 9) ** 0.5, rtol=1e-12)


def test_invariances():
    """Scaling the statistic, relabelling the points, counting voxels instead of mass."""
    rng = np.random.default_rng(SEED + 2)
    mask = np.ones((8, 9), bool)
    dom = hksmooth.Domain.from_mask(mask, spacing=(2.0, 1.5), connectivity=8)
    stat = rng.standard_normal(dom.n_points)
    base = tfce(stat, dom)
    # dh = max / n_steps scales with the statistic: TFCE(c s) = c^(H+1) TFCE(s)
    np.testing.assert_allclose(tfce(3.5 * stat, dom), 3.5**3 * base, rtol=1e-12)
    # extent by count = extent by mass / voxel volume (E = 0.5)
    np.testing.assert_allclose(tfce(stat, dom, extent="count"), base / 3.0**0.5, rtol=1e-12)
    # relabelling the points permutes the scores
    A = dom.adjacency().tocoo()
    perm = rng.permutation(dom.n_points)
    inv = np.argsort(perm)
    t0 = TFCE.from_edges(A.row, A.col, dom.point_masses)
    t1 = TFCE.from_edges(inv[A.row], inv[A.col], dom.point_masses[perm])
    np.testing.assert_allclose(t1(stat[perm]), t0(stat)[perm], rtol=1e-12)
    np.testing.assert_allclose(t0(stat), base, rtol=1e-12)


def test_bad_input_is_refused():
    dom = hksmooth.Domain.from_mask(np.ones((4, 4), bool))
    with pytest.raises(InputDataError, match="16 values"):
        tfce(np.zeros(15), dom)
    with pytest.raises(InputDataError, match="NaN"):
        tfce(np.full(16, np.nan), dom)
    with pytest.raises(InputDataError, match="E must be positive"):
        tfce(np.zeros(16), dom, E=-1)
    with pytest.raises(InputDataError, match="extent"):
        tfce(np.zeros(16), dom, extent="voxels")
    assert np.all(tfce(-np.ones(16), dom) == 0)
