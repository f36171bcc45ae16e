"""The Belkin-Sun-Wang mesh Laplace operator (``Domain.from_mesh(..., laplacian='belkin')``).

References and tolerances
-------------------------
* The operator is the issue's formula literally: ``D^-1 C f`` equals
  ``-1/(4 pi h^2) sum_t Area(t)/3 sum_{p in t} exp(-|p - w|^2/(4h)) (f(p) - f(w))``
  summed over all vertex pairs by brute force, up to the truncated tail
  (relative 1e-3 of ``max |L f|`` at ``rtol = 1e-4``; the tail's first
  moment does not cancel exactly on a discrete mesh).
* On the unit sphere the continuum operator has the spherical harmonics as
  eigenfunctions with eigenvalues ``lambda_l(h, R) = (1 / 2h^2)
  int_{1 - R^2/2}^{1} exp(-(1 - u)/(2h)) (1 - P_l(u)) du`` (``R`` the cut-off
  radius), computed here by quadrature.  The discrete eigenvalues on
  icospheres match it to the mesh's own discretisation error, measured
  2.5e-2, 1.15e-2, 3.7e-3 relative (max over l = 1..3; 1.9e-2, 4.8e-3,
  1.2e-3 for l = 1, 2) at nsub 2, 3, 4: the test allows 1.5x.
* Against ``l (l + 1)`` the error is the bias ``O(h) = O(e^2)`` plus that:
  fitted slopes in ``log e`` measured 1.94 (l = 1), 1.98 (l = 2), 1.81
  (l = 3) over nsub 2-4; the test asks for a slope in [1.6, 2.4].
* Truncation only lowers eigenvalues (Loewner order); the drop from
  ``rtol = 1e-8`` to ``1e-4`` is measured 1.03e-4, 7.7e-5, 4.5e-5 relative
  (l = 1, 2, 3; the continuum values are 1.0e-4, 7.4e-5, 4.7e-5): the test
  allows up to 1.1 ``rtol``.
* Sliver-heavy remesh of the sphere (a Schwarz-lantern triangulation: 60
  offset rings of 24 vertices, 75% of the faces obtuse, up to 137 degrees,
  a quarter of the edges with negative cotan weights): max relative error of the l <= 3
  eigenvalues measured 0.077 (Belkin), 0.20 (cotan, consistent mass), 0.11
  (cotan, lumped mass), 0.014 (intrinsic Delaunay).  On the icosphere
  (well-shaped) cotan is the more accurate, 0.005 against 0.032 (nsub 4):
  both are asserted.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp
from scipy.integrate import quad
from scipy.special import eval_legendre

import hksmooth as hk
from hksmooth import Domain, compute_eigenbasis
from hksmooth.errors import DomainError
from hksmooth.fem import trifem
from hksmooth.fem.belkin import BELKIN_RTOL, belkin_operators, cutoff_radius, default_h

#: eigenvalue index ranges of l = 1, 2, 3 on the sphere (after the constant)
SPHERE_L = ((1, slice(1, 4)), (2, slice(4, 9)), (3, slice(9, 16)))


def sphere_belkin_eigenvalue(l, h, radius=np.inf):
    """Continuum Belkin operator on the unit sphere, truncated at ``radius``: ``lambda_l(h, R)``."""
    umin = max(-1.0, 1.0 - radius * radius / 2.0)
    val, _ = quad(lambda u: math.exp(-(1 - u) / (2 * h)) * (1 - eval_legendre(l, u)), umin, 1.0,
                  limit=400, epsabs=0.0, epsrel=1e-12)
    return val / (2.0 * h * h)


def max_sphere_error(lam, reference=lambda l: l * (l + 1)):
    """Largest relative error of the l = 1..3 eigenvalues against ``reference(l)``."""
    return max(np.abs(lam[g] - reference(l)).max() / reference(l) for l, g in SPHERE_L)


def lantern_sphere(n=24, m=60):
    """Unit sphere triangulated like a Schwarz lantern: ``m`` rings of ``n`` vertices, every other ring
    rotated by half a step, and the two poles.  Between close rings the triangles are flat and obtuse."""
    theta = np.pi * np.arange(1, m + 1) / (m + 1)
    rings = []
    for i, t in enumerate(theta):
        phi = 2 * np.pi * (np.arange(n) + 0.5 * (i % 2)) / n
        rings.append(np.column_stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.full(n, np.cos(t))]))
    v = np.vstack([[0.0, 0.0, 1.0], *rings, [0.0, 0.0, -1.0]])
    last = len(v) - 1

    def at(i, j):
        return 1 + i * n + j % n

    faces = []
    for j in range(n):
        faces += [[0, at(0, j), at(0, j + 1)], [last, at(m - 1, j + 1), at(m - 1, j)]]
    for i in range(m - 1):
        for j in range(n):
            if i % 2 == 0:
                faces += [[at(i, j), at(i + 1, j), at(i, j + 1)], [at(i, j + 1), at(i + 1, j), at(i + 1, j + 1)]]
            else:
                faces += [[at(i, j), at(i + 1, j + 1), at(i, j + 1)], [at(i, j), at(i + 1, j), at(i + 1, j + 1)]]
    f = np.array(faces)
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    inward = (normal * v[f].mean(axis=1)).sum(axis=1) < 0
    f[inward] = f[inward][:, [0, 2, 1]]
    return v, f


@pytest.fixture(scope="module")
def ico3(icosphere):
    return icosphere(1.0, 3)


# ------------------------------------------------------------- the operator
def test_operator_is_a_symmetric_m_matrix_with_constants_in_its_kernel(ico3):
    v, f = ico3
    dom = Domain.from_mesh(v, f, laplacian="belkin")
    C = dom.stiffness()
    assert abs(C - C.T).max() <= 1e-15 * abs(C).max()
    off = C - sp.diags(C.diagonal())
    assert off.max() <= 0.0
    np.testing.assert_allclose(np.asarray(C.sum(axis=1)).ravel(), 0.0, atol=1e-13 * C.diagonal().max())
    lam = la.eigvalsh(C.toarray())
    assert lam[0] >= -1e-12 * lam[-1] and lam[1] > 1e-6 * lam[-1]   # PSD, one zero mode (connected)
    # the lumped area is the only mass, whatever is asked
    assert not dom.has_consistent_mass and dom.resolve_lumped(False)
    np.testing.assert_allclose(dom.point_masses, trifem.lumped_mass(v, f), rtol=1e-15)
    assert dom.h == pytest.approx(trifem.mean_edge_length(v, f) ** 2, rel=1e-15)


def test_operator_is_the_formula_of_belkin_sun_and_wang(icosphere):
    v, f = icosphere(1.0, 2)
    v = v * [1.0, 0.8, 1.3]                       # an ellipsoid: nothing cancels by symmetry
    h = 0.05
    values = np.sin(2.0 * v[:, 0]) + v[:, 1] * v[:, 2]
    # brute force: every triangle, every corner, every vertex w
    areas = trifem.face_areas(v, f)
    Lf = np.zeros(len(v))
    for w in range(len(v)):
        g = np.exp(-((v[f] - v[w]) ** 2).sum(axis=2) / (4 * h))          # (m, 3)
        Lf[w] = (areas / 3 * (g * (values[f] - values[w])).sum(axis=1)).sum() / (4 * math.pi * h * h)
    C, m = belkin_operators(v, f, h)
    np.testing.assert_allclose(-(C @ values) / m, Lf, atol=1e-3 * np.abs(Lf).max())
    # without truncation (a radius beyond the diameter) the two agree to rounding
    C, m = belkin_operators(v, f, h, rtol=1e-300)
    np.testing.assert_allclose(-(C @ values) / m, Lf, rtol=1e-10, atol=1e-12 * np.abs(Lf).max())


def test_truncation_only_lowers_eigenvalues_by_at_most_about_rtol(ico3):
    v, f = ico3
    h = default_h(v, f)
    lam = {}
    for rtol in (1e-8, BELKIN_RTOL):
        C, m = belkin_operators(v, f, h, rtol=rtol)
        lam[rtol] = la.eigh(C.toarray(), np.diag(m), eigvals_only=True, subset_by_index=(0, 15))
    drop = 1.0 - lam[BELKIN_RTOL][1:] / lam[1e-8][1:]
    assert drop.min() >= 0.0
    assert drop.max() <= 1.1 * BELKIN_RTOL
    # and the continuum drop for l = 1 is rtol exactly (1 - P_1 is the second moment)
    R = cutoff_radius(h)
    assert 1 - sphere_belkin_eigenvalue(1, h, R) / sphere_belkin_eigenvalue(1, h) == pytest.approx(BELKIN_RTOL, rel=1e-6)
    assert R == pytest.approx(6.86 * math.sqrt(h), rel=1e-3)


def test_pieces_of_a_mesh_are_not_coupled_across_a_gap(icosphere):
    a, fa = icosphere(1.0, 2)
    b, fb = icosphere(1.0, 2, center=(2.1, 0.0, 0.0))  # gap 0.1, well inside the cut-off radius
    v, f = np.vstack([a, b]), np.vstack([fa, fb + len(a)])
    dom = Domain.from_mesh(v, f, laplacian="belkin")
    assert cutoff_radius(dom.h) > 0.5
    assert dom.n_components == 2
    basis = compute_eigenbasis(dom, 4)
    assert np.count_nonzero(basis.eigenvalues == 0.0) == 2


def test_options_are_checked(ico3):
    v, f = ico3
    with pytest.raises(DomainError, match="applies to laplacian='belkin'|does not apply"):
        Domain.from_mesh(v, f, h=0.01)
    for bad in (0.0, -1.0, np.nan, "wide"):
        with pytest.raises(DomainError, match="h must be"):
            Domain.from_mesh(v, f, laplacian="belkin", h=bad)
    with pytest.raises(DomainError, match="laplacian must be one of"):
        Domain.from_mesh(v, f, laplacian="meshlp")
    dom = Domain.from_mesh(v, f, laplacian="belkin", h=0.01)
    assert dom.h == 0.01 and dom.laplacian == "belkin"


# ------------------------------------------------------------- the sphere
@pytest.fixture(scope="module")
def sphere_series(icosphere):
    """Default-h Belkin eigenvalues on icospheres nsub 2, 3, 4: (edge lengths, h, eigenvalues)."""
    edges, hs, lams = [], [], []
    for nsub in (2, 3, 4):
        v, f = icosphere(1.0, nsub)
        dom = Domain.from_mesh(v, f, laplacian="belkin")
        edges.append(trifem.mean_edge_length(v, f))
        hs.append(dom.h)
        lams.append(compute_eigenbasis(dom, 16).eigenvalues)
    return np.array(edges), np.array(hs), lams


def test_sphere_eigenvalues_match_the_continuum_operator(sphere_series):
    edges, hs, lams = sphere_series
    measured = (2.5e-2, 1.15e-2, 3.7e-3)
    for h, lam, limit in zip(hs, lams, measured):
        R = cutoff_radius(h)
        err = max_sphere_error(lam, lambda l: sphere_belkin_eigenvalue(l, h, R))
        assert err <= 1.5 * limit
    # the bias of the continuum operator is what separates it from l(l+1):
    # lambda_l(h) / (l (l + 1)) - 1 = -(l - 1)(l + 2) h / 2 + O(h^2), -5 h for l = 3
    for h in hs[1:]:
        bias = sphere_belkin_eigenvalue(3, h, cutoff_radius(h)) / 12.0 - 1.0
        assert bias == pytest.approx(-5.0 * h, rel=0.1)


def test_sphere_eigenvalues_converge_to_l_l_plus_1_at_a_fitted_rate(sphere_series):
    edges, hs, lams = sphere_series
    for l, g in SPHERE_L:
        errors = [np.abs(lam[g] - l * (l + 1)).max() / (l * (l + 1)) for lam in lams]
        slope = np.polyfit(np.log(edges), np.log(errors), 1)[0]
        assert 1.6 <= slope <= 2.4, (l, slope, errors)
        assert errors[-1] < 0.035
    assert np.count_nonzero(lams[-1] == 0.0) == 1


def test_sliver_heavy_remesh_belkin_beats_cotan():
    v, f = lantern_sphere(24, 60)
    angles = np.degrees(np.arctan2(1.0, trifem.cotangents(v, f)))
    assert np.mean(angles.max(axis=1) > 90) > 0.7                 # a mesh of obtuse triangles
    cot = Domain.from_mesh(v, f, laplacian="cotan")
    C = cot.stiffness()
    assert ((C - sp.diags(C.diagonal())) > 0).sum() / 2 > 0.2 * (3 * len(f) / 2)   # negative cotan weights
    errors = {
        "belkin": max_sphere_error(compute_eigenbasis(Domain.from_mesh(v, f, laplacian="belkin"), 16).eigenvalues),
        "cotan": max_sphere_error(compute_eigenbasis(cot, 16).eigenvalues),
        "cotan lumped": max_sphere_error(compute_eigenbasis(cot, 16, lumped=True).eigenvalues),
    }
    # measured 0.077, 0.20, 0.11
    assert errors["belkin"] < 0.09
    assert errors["cotan"] > 2.0 * errors["belkin"]
    assert errors["cotan lumped"] > 1.3 * errors["belkin"]


def test_on_a_well_shaped_mesh_cotan_is_the_more_accurate(icosphere, sphere_series):
    # the other side of the trade-off: Belkin's O(h) bias dominates on a good mesh
    v, f = icosphere(1.0, 4)
    cotan = max_sphere_error(compute_eigenbasis(Domain.from_mesh(v, f, laplacian="cotan"), 16).eigenvalues)
    belkin = max_sphere_error(sphere_series[2][-1])
    assert cotan < 0.5 * belkin


# ------------------------------------------------------------- every method works unchanged
def test_spectral_exact_hks_and_geodesics_work_on_it(icosphere):
    v, f = icosphere(1.0, 3)
    dom = Domain.from_mesh(v, f, laplacian="belkin")
    full = compute_eigenbasis(dom, dom.n_points, dense=True)
    # the exact method's bound covers the whole spectrum
    assert dom.spectral_upper_bound() >= full.eigenvalues[-1]
    rng = np.random.default_rng(0)
    values = v[:, 2] + 0.3 * rng.standard_normal(len(v))
    spectral = hk.heat_kernel_smooth(values, full, 0.05)
    exact = hk.heat_kernel_smooth(values, dom, 0.05, method="exact", tol=1e-8)
    np.testing.assert_allclose(exact, spectral, atol=1e-6 * np.abs(values).max())
    # conservation (Neumann) and a real smoothing: the noise drops below half
    assert dom.point_masses @ exact == pytest.approx(dom.point_masses @ values, rel=1e-9)
    assert np.std(exact - np.exp(-2 * 0.05) * v[:, 2]) < 0.5 * 0.3
    # HKS integrates to the heat trace (lumped mass)
    times = hk.default_times(full.truncate(100), 5)
    np.testing.assert_allclose(dom.point_masses @ hk.hks(full, times), hk.heat_trace(full, times), rtol=1e-10)
    # heat-method geodesics: the great-circle distance from the north pole to 5% of pi
    pole = int(np.argmax(v[:, 2]))
    d = hk.geodesic_distance(dom, pole)
    great = np.arccos(np.clip(v @ v[pole], -1, 1))
    assert np.abs(d - great).max() < 0.05 * math.pi


def test_command_line_offers_belkin(icosphere, tmp_path, capsys):
    from clihelpers import run_cli

    from hksmooth.io import save_surface

    v, f = icosphere(1.0, 2)
    mesh = save_surface(tmp_path / "sphere.vtk", v, f)
    out = tmp_path / "hks.npy"
    code, _, err = run_cli(["hks", mesh, "--laplacian", "belkin", "--times", "0.1", "1", "--n-eigs", "30", "-o", out],
                           capsys)
    assert code == 0, err
    basis = compute_eigenbasis(Domain.from_mesh(v, f, laplacian="belkin"), 30)
    np.testing.assert_allclose(np.load(out), hk.hks(basis, [0.1, 1.0]), rtol=1e-8)
    code, _, err = run_cli(["surface", mesh, "--data", "coords", "--sigma", "0.1", "--laplacian", "belkin",
                            "-o", tmp_path / "smooth.vtk"], capsys)
    assert code == 0, err
