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


# -------------------- surfaces with a boundary: Crane et al.'s averaged heat step (issue 24)
def _flat_disc(n_rings):
    """A planar unit disc: rings of 6 r points, Delaunay triangles (1,261 vertices for 20 rings)."""
    from scipy.spatial import Delaunay

    pts = [np.zeros(2)]
    for r in range(1, n_rings + 1):
        th = 2 * np.pi * np.arange(6 * r) / (6 * r) + (r % 2) * np.pi / (6 * r)
        pts.extend(np.column_stack([np.cos(th), np.sin(th)]) * r / n_rings)
    pts = np.array(pts)
    return np.column_stack([pts, np.zeros(len(pts))]), Delaunay(pts).simplices


@pytest.mark.parametrize("laplacian", ["cotan", "robust"])
def test_averaged_boundary_condition_on_a_flat_disc(laplacian):
    """On a flat (convex) disc the geodesic distance is the Euclidean one.  From sources off the centre the
    mean of the Neumann and Dirichlet heat steps is closer to it than the Neumann step alone, most near the
    boundary and at the longer times the method is run with on rough meshes (measured on 1,261 vertices,
    source at r = 0.7: 1.50 % against 1.74 % at t = h^2, 0.69 % against 4.9 % at t = 4 h^2).  From the
    centre both steps are nearly radial: nearly the same unit gradient, the same error."""
    v, f = _flat_disc(20)
    dom = Domain.from_mesh(v, f, laplacian=laplacian)
    h = mean_edge_length(v, f)
    centre = int(np.argmin(np.linalg.norm(v, axis=1)))
    exact = np.linalg.norm(v - v[centre], axis=1)
    errors = [_mean_relative_error(geodesic_distance(dom, centre, boundary=b), exact) for b in ("neumann", "average")]
    assert max(errors) < 0.012 and abs(errors[1] - errors[0]) < 0.05 * errors[0]  # 1.02 % both, measured
    for x, t_mult in (((0.7, 0.0), 1.0), ((0.7, 0.0), 4.0), ((0.0, -0.95), 4.0)):
        s = int(np.argmin(np.linalg.norm(v[:, :2] - x, axis=1)))
        exact = np.linalg.norm(v - v[s], axis=1)
        neumann = _mean_relative_error(geodesic_distance(dom, s, t=t_mult * h * h), exact)
        solver = HeatGeodesicSolver(dom, t=t_mult * h * h, boundary="average")
        assert solver.boundary == "average"
        average = _mean_relative_error(solver.distance(s), exact)
        assert average < 0.02 and average < 0.9 * neumann, (x, t_mult, average, neumann)


def test_averaged_boundary_condition_around_a_reentrant_corner(rectangle_mesh):
    """An L-shaped plane (2 x 2 less its upper-right quadrant): the exact geodesic is the straight segment
    where the source sees the point and the path through the reentrant corner (1, 1) elsewhere."""
    v, f = rectangle_mesh(2.0, 2.0, 40, 40)
    c = v[f].mean(axis=1)
    f = f[~((c[:, 0] > 1) & (c[:, 1] > 1))]
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(used.size)
    v, f = v[used], remap[f]
    dom = Domain.from_mesh(v, f, laplacian="robust")
    s = int(np.argmin(np.linalg.norm(v[:, :2] - [1.5, 0.5], axis=1)))
    corner = np.array([1.0, 1.0, 0.0])
    t = np.linspace(0.0, 1.0, 101)[:, None, None]
    seg = v[s] + (v[None] - v[s]) * t  # (101, n, 3) points of the segments from the source
    hidden = np.any((seg[..., 0] > 1 + 1e-9) & (seg[..., 1] > 1 + 1e-9), axis=0)
    exact = np.where(hidden, np.linalg.norm(corner - v[s]) + np.linalg.norm(v - corner, axis=1),
                     np.linalg.norm(v - v[s], axis=1))
    assert hidden.sum() > 100  # the corner matters
    for boundary in ("neumann", "average"):
        d = geodesic_distance(dom, s, boundary=boundary)
        assert _mean_relative_error(d, exact) < 0.03, boundary
        assert _mean_relative_error(d[hidden], exact[hidden]) < 0.03, boundary


def test_averaged_boundary_condition_on_a_closed_surface_is_neumann(sphere4):
    v, f, solver = sphere4
    avg = HeatGeodesicSolver(Domain.from_mesh(v, f), boundary="average")
    assert avg.boundary == "neumann"  # no boundary: nothing to average
    np.testing.assert_allclose(avg.distance(5), solver.distance(5), rtol=1e-12)
    with pytest.raises(InputDataError, match="boundary"):
        HeatGeodesicSolver(Domain.from_mesh(v, f), boundary="dirichlet")
