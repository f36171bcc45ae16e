"""Heat-method geodesic distances (Crane, Weischedel and Wardetzky).

Tolerances: mean relative error against the great-circle distance below 2 %
on an icosphere with 2562 vertices (t = mean edge length squared), and
decreasing with refinement at a fitted rate of at least h^0.5; d(s, s) = 0
exactly; |d(i, j) - d(j, i)| below 3 % of d(i, j) (the heat method is not
exactly symmetric: the heat step is centred on the source).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp

from hksmooth import Domain, HeatGeodesicSolver, geodesic_distance
from hksmooth.errors import DomainError, InputDataError
from hksmooth.analysis.geodesic import mean_edge_length


def _great_circle(v, source, radius=1.0):
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    return radius * np.arccos(np.clip(u @ u[source], -1.0, 1.0))


def _mean_relative_error(d, exact):
    m = exact > 0
    return float(np.mean(np.abs(d[m] - exact[m]) / exact[m]))


@pytest.fixture(scope="module")
def sphere4(icosphere):
    v, f = icosphere(1.0, 4)
    return v, f, HeatGeodesicSolver(Domain.from_mesh(v, f))


def test_great_circle_distance_on_a_fine_icosphere(sphere4):
    v, f, solver = sphere4
    sources = [0, 17, 1234]
    D = solver.distance(sources)
    assert D.shape == (len(v), 3)
    for j, s in enumerate(sources):
        assert _mean_relative_error(D[:, j], _great_circle(v, s)) < 0.02
        assert D[s, j] == 0.0
    assert D.min() >= 0.0
    np.testing.assert_allclose(solver.t, mean_edge_length(v, f) ** 2)
    # the antipode of vertex 0 is at distance pi
    antipode = int(np.argmin(v @ v[0]))
    assert abs(D[antipode, 0] - math.pi) < 0.03 * math.pi


def test_error_decreases_with_refinement(icosphere):
    errors, h = [], []
    for nsub in (2, 3, 4, 5):
        v, f = icosphere(1.0, nsub)
        d = geodesic_distance(Domain.from_mesh(v, f), 5)
        errors.append(_mean_relative_error(d, _great_circle(v, 5)))
        h.append(mean_edge_length(v, f))
    assert all(b < a for a, b in zip(errors, errors[1:]))
    slope = np.polyfit(np.log(h), np.log(errors), 1)[0]
    assert slope > 0.5, (errors, slope)
    assert errors[-1] < 0.01


def test_symmetry_and_zero_self_distance(sphere4):
    v, _, solver = sphere4
    idx = np.random.default_rng(1).choice(len(v), 12, replace=False)
    D = solver.distance(idx)[idx]
    np.testing.assert_array_equal(np.diag(D), 0.0)
    off = ~np.eye(len(idx), dtype=bool)
    assert np.max(np.abs(D - D.T)[off] / D[off]) < 0.03


def test_distance_to_the_nearest_of_several_sources(sphere4):
    v, _, solver = sphere4
    src = [0, 100, 2000]
    near = solver.distance_to_set(src)
    exact = np.min([_great_circle(v, s) for s in src], axis=0)
    assert near.shape == (len(v),) and near.min() == 0.0
    assert np.mean(np.abs(near - exact)) < 0.03
    np.testing.assert_array_equal(solver.distance(np.array(src[1])), solver.distance([src[1]])[:, 0])


def test_distances_scale_with_the_mesh(icosphere):
    v, f = icosphere(1.0, 3)
    d1 = geodesic_distance(Domain.from_mesh(v, f), [3, 4])
    d3 = geodesic_distance(Domain.from_mesh(2.5 * v, f), [3, 4])
    np.testing.assert_allclose(d3, 2.5 * d1, rtol=1e-7, atol=1e-12)


def test_flat_rectangle_with_boundary(rectangle_mesh):
    v, f = rectangle_mesh(2.0, 1.0, 40, 20)
    c = int(np.argmin(np.linalg.norm(v - [1.0, 0.5, 0.0], axis=1)))
    d = geodesic_distance(Domain.from_mesh(v, f), c)
    assert _mean_relative_error(d, np.linalg.norm(v - v[c], axis=1)) < 0.03


def test_jittered_mesh_with_obtuse_triangles_cotan_and_robust(rectangle_mesh):
    v, f = rectangle_mesh(2.0, 1.0, 40, 20)
    h = 0.05
    inner = (v[:, 0] > 0) & (v[:, 0] < 2) & (v[:, 1] > 0) & (v[:, 1] < 1)
    v = v.copy()
    v[inner, :2] += np.random.default_rng(0).uniform(-0.35 * h, 0.35 * h, (int(inner.sum()), 2))
    C = Domain.from_mesh(v, f, laplacian="cotan").operators().stiffness
    assert (C - sp.diags(C.diagonal())).max() > 0  # some cotan weights are negative
    c = int(np.argmin(np.linalg.norm(v - [1.0, 0.5, 0.0], axis=1)))
    exact = np.linalg.norm(v - v[c], axis=1)
    for laplacian in ("cotan", "robust"):
        d = geodesic_distance(Domain.from_mesh(v, f, laplacian=laplacian), c)
        assert d[c] == 0.0
        assert _mean_relative_error(d, exact) < 0.03


def test_obtuse_mesh_heat_step_uses_non_negative_weights(icosphere):
    from scipy.integrate import quad

    a = 4.0
    v, f = icosphere(1.0, 4)
    v = v * [a, 1.0, 1.0]  # a 4:1 spheroid: obtuse triangles everywhere
    dom = Domain.from_mesh(v, f)
    s, o = int(np.argmax(v[:, 0])), int(np.argmin(v[:, 0]))
    meridian = quad(lambda th: math.hypot(a * math.sin(th), math.cos(th)), 0.0, math.pi)[0]
    solver = HeatGeodesicSolver(dom)
    assert solver.heat_operator == "robust"
    assert 0.85 * meridian < solver.distance(s)[o] < 1.02 * meridian  # 0.90 measured with t = h^2
    longer = HeatGeodesicSolver(dom, t=16 * solver.t).distance(s)
    assert abs(longer[o] / meridian - 1.0) < 0.02  # 0.987 measured
    # the cotan heat step undershoots far from the source and the distance collapses
    cotan = HeatGeodesicSolver(dom, heat_operator="cotan")
    assert cotan.heat_operator == "cotan" and cotan.distance(s)[o] < 0.75 * meridian


def test_pieces_without_a_source_are_at_infinity(icosphere):
    v, f = icosphere(1.0, 2)
    dom = Domain.from_mesh(np.vstack([v, v + 5.0]), np.vstack([f, f + len(v)]))
    d = geodesic_distance(dom, [0, len(v) + 3])
    assert np.all(np.isfinite(d[: len(v), 0])) and np.all(np.isinf(d[len(v):, 0]))
    assert np.all(np.isinf(d[: len(v), 1])) and np.all(np.isfinite(d[len(v):, 1]))
    single = geodesic_distance(Domain.from_mesh(v, f), 0)
    np.testing.assert_allclose(d[: len(v), 0], single, rtol=1e-6, atol=1e-9)


def test_bad_inputs(icosphere, lshape_mask):
    dom = Domain.from_mesh(*icosphere(1.0, 1))
    with pytest.raises(DomainError, match="triangle-surface"):
        HeatGeodesicSolver(Domain.from_mask(lshape_mask(0.5)))
    for bad in (0.0, -1.0, float("nan"), "x"):
        with pytest.raises(InputDataError, match="t must be"):
            HeatGeodesicSolver(dom, t=bad)
    with pytest.raises(InputDataError, match="heat_operator"):
        HeatGeodesicSolver(dom, heat_operator="fem")
    solver = HeatGeodesicSolver(dom)
    for bad in (-1, dom.n_points, [0.5], []):
        with pytest.raises(InputDataError, match="sources"):
            solver.distance(bad)
