"""Spectra of cotan P1 surfaces: rectangles and spheres, with convergence rates.

* Rectangle ``[0, a] x [0, b]``: ``pi^2 (m^2 / a^2 + n^2 / b^2)`` with
  ``m, n >= 1`` (Dirichlet) or ``m, n >= 0`` (Neumann); P1 eigenvalues
  converge at ``O(h^2)``.  With the consistent mass the discrete problem is a
  conforming Rayleigh-Ritz approximation, so every eigenvalue is an upper
  bound, and on nested meshes it decreases under refinement (min-max).
* Sphere of radius ``r``: ``l (l + 1) / r^2`` with multiplicity ``2 l + 1``.
  An icosphere only has icosahedral symmetry, so the ``2l + 1`` copies split
  slightly (e.g. 3 + 4 for ``l = 3``): they are compared as groups, with a
  tolerance for the group spread that is small against the gap between groups.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from hksmooth import Domain, compute_eigenbasis


def rectangle_eigenvalues(a: float, b: float, bc: str, k: int) -> np.ndarray:
    r = range(1, 12) if bc == "dirichlet" else range(0, 12)
    values = sorted(np.pi**2 * (m * m / a**2 + n * n / b**2) for m, n in itertools.product(r, r))
    return np.array(values[:k])


def sphere_eigenvalues(radius: float, l_max: int) -> np.ndarray:
    ls = np.repeat(np.arange(l_max + 1), 2 * np.arange(l_max + 1) + 1)
    return ls * (ls + 1) / radius**2


def fitted_slope(h, err) -> float:
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


# ------------------------------------------------------------- rectangles
N_MODES = 8
RESOLUTIONS = (16, 32, 64)  # cells per unit length (square cells); nested meshes

# Measured per-mode slopes of the relative error of the first 8 non-zero
# eigenvalues, h = 1/16, 1/32, 1/64:
#   [0,1]x[0,1.5]  Dirichlet consistent 1.90..2.11, lumped 1.99..2.00
#                  Neumann   consistent 2.00..2.00, lumped 2.00..2.01
#   [0,2]x[0,1]    Dirichlet consistent 2.00..2.01, Neumann consistent 1.99..2.01
# Asserted: every per-mode slope in [1.8, 2.2], and the finest max error below
# 1.5x the measured value (2.4e-3, 1.7e-3, 8.1e-4, 8.0e-4, 6.1e-3, 2.7e-3).
RECTANGLE_CASES = [
    (1.0, 1.5, "dirichlet", False, 3.6e-3),
    (1.0, 1.5, "dirichlet", True, 2.6e-3),
    (1.0, 1.5, "neumann", False, 1.2e-3),
    (1.0, 1.5, "neumann", True, 1.2e-3),
    (2.0, 1.0, "dirichlet", False, 9.1e-3),
    (2.0, 1.0, "neumann", False, 4.1e-3),
]


@pytest.fixture(scope="module")
def rectangle_spectra(rectangle_mesh):
    """Computed eigenvalues (non-zero ones) per case and resolution."""
    cache = {}

    def get(a, b, bc, lumped):
        key = (a, b, bc, lumped)
        if key not in cache:
            rows = []
            for n in RESOLUTIONS:
                vertices, faces = rectangle_mesh(a, b, int(round(a * n)), int(round(b * n)))
                dom = Domain.from_mesh(vertices, faces, laplacian="cotan")
                k = N_MODES + (bc == "neumann")
                basis = compute_eigenbasis(dom, k, bc=bc, lumped=lumped, dense=False)
                assert basis.bc == bc
                lam = basis.eigenvalues[:k]
                if bc == "neumann":
                    assert lam[0] == 0.0 and lam[1] > 0.1
                    lam = lam[1:]
                rows.append(lam)
            cache[key] = np.array(rows)
        return cache[key]

    return get


@pytest.mark.parametrize("a, b, bc, lumped, finest_error", RECTANGLE_CASES)
def test_rectangle_converges_at_second_order(rectangle_spectra, a, b, bc, lumped, finest_error):
    computed = rectangle_spectra(a, b, bc, lumped)
    exact = rectangle_eigenvalues(a, b, bc, N_MODES + (bc == "neumann"))
    exact = exact[1:] if bc == "neumann" else exact
    errors = np.abs(computed - exact) / exact  # (resolution, mode)
    h = 1.0 / np.array(RESOLUTIONS)
    slopes = np.array([fitted_slope(h, errors[:, j]) for j in range(N_MODES)])
    assert np.all((slopes >= 1.8) & (slopes <= 2.2)), slopes
    assert errors[-1].max() < finest_error
    assert np.all(np.diff(errors.max(axis=1)) < 0)


@pytest.mark.parametrize("a, b, bc", [(1.0, 1.5, "dirichlet"), (2.0, 1.0, "dirichlet"), (1.0, 1.5, "neumann")])
def test_consistent_mass_gives_monotone_upper_bounds(rectangle_spectra, a, b, bc):
    computed = rectangle_spectra(a, b, bc, False)
    exact = rectangle_eigenvalues(a, b, bc, N_MODES + (bc == "neumann"))
    exact = exact[1:] if bc == "neumann" else exact
    assert np.all(computed > exact)
    # nested P1 spaces: Ritz values decrease under refinement
    assert np.all(np.diff(computed, axis=0) < 0)


def test_lumped_mass_is_not_an_upper_bound(rectangle_spectra):
    """The bound is a property of the consistent (Galerkin) mass only."""
    lumped = rectangle_spectra(1.0, 1.5, "dirichlet", True)
    exact = rectangle_eigenvalues(1.0, 1.5, "dirichlet", N_MODES)
    assert np.any(lumped < exact)


# ----------------------------------------------------------------- spheres
L_MAX = 4
# Measured at nsub = 4 (2562 vertices), max relative error per l = 1..4:
#   consistent 1.4e-3, 2.9e-3, 5.3e-3, 8.0e-3; lumped 2e-7, 1.4e-3, 4.3e-3, 6.5e-3;
#   group spread / l(l+1) at most 4.2e-4 (consistent) and 1.2e-3 (lumped, l = 3).
# Asserted: error < 1.2e-2, spread < 3e-3, against gaps between groups >= 0.5.


@pytest.mark.parametrize("lumped", [False, True])
@pytest.mark.parametrize("radius", [1.0, 2.5])
def test_sphere_spectrum_and_multiplicities(icosphere, radius, lumped):
    vertices, faces = icosphere(radius, 4)
    dom = Domain.from_mesh(vertices, faces, laplacian="cotan")
    assert not dom.has_boundary
    n_modes = (L_MAX + 1) ** 2
    basis = compute_eigenbasis(dom, n_modes, lumped=lumped, dense=False)
    lam = basis.eigenvalues
    assert lam.size == n_modes  # the l = 4 cluster ends the request: nothing added
    assert lam[0] == 0.0 and lam[1] > 0.5 / radius**2
    exact = sphere_eigenvalues(radius, L_MAX)
    for l in range(1, L_MAX + 1):
        target = l * (l + 1) / radius**2
        group = lam[l * l : (l + 1) ** 2]
        assert np.max(np.abs(group - target)) / target < 1.2e-2
        assert np.ptp(group) / target < 3e-3
        # multiplicity, independent of the ordering: eigenvalues within 5%
        assert np.count_nonzero(np.abs(lam - target) < 0.05 * target) == 2 * l + 1
    # and the first eigenvalue above the request belongs to l = 5
    more = compute_eigenbasis(dom, n_modes + 1, lumped=lumped, dense=False)
    assert more.n_eigs >= n_modes + 1
    assert abs(more.eigenvalues[n_modes] - 30 / radius**2) < 0.03 * 30 / radius**2
    np.testing.assert_allclose(more.eigenvalues[:n_modes], lam, rtol=1e-9, atol=1e-12)
    assert np.all(np.abs(lam - exact) <= 1.2e-2 * np.maximum(exact, 1.0))


def test_sphere_eigenvalues_scale_as_inverse_radius_squared(icosphere):
    lam = {}
    for r in (1.0, 3.0):
        dom = Domain.from_mesh(*icosphere(r, 3), laplacian="cotan")
        lam[r] = compute_eigenbasis(dom, 16, dense=False).eigenvalues
    # pyvista builds the icosphere in single precision: agreement to ~1e-7
    np.testing.assert_allclose(lam[3.0] * 9.0, lam[1.0], rtol=1e-5, atol=1e-9)


def test_sphere_converges_at_second_order(icosphere):
    # each subdivision halves the edge length; measured slopes of the max
    # error per l (consistent mass, nsub = 2, 3, 4): l=1 2.00, l=2 2.01,
    # l=3 2.02, l=4 2.03.  Asserted in [1.8, 2.2].
    errors = []
    for nsub in (2, 3, 4):
        dom = Domain.from_mesh(*icosphere(1.0, nsub), laplacian="cotan")
        lam = compute_eigenbasis(dom, (L_MAX + 1) ** 2, dense=False).eigenvalues
        err = np.abs(lam - sphere_eigenvalues(1.0, L_MAX))[1:] / sphere_eigenvalues(1.0, L_MAX)[1:]
        errors.append([err[l * l - 1 : (l + 1) ** 2 - 1].max() for l in range(1, L_MAX + 1)])
    errors = np.array(errors)
    h = 2.0 ** -np.arange(3)
    for l in range(L_MAX):
        slope = fitted_slope(h, errors[:, l])
        assert 1.8 <= slope <= 2.2, (l + 1, slope)


def test_default_surface_pair_converges_at_second_order_and_beats_the_fem_pair(icosphere):
    """The default operators (intrinsic Delaunay weights, lumped mass) are monotone and converge to
    ``l(l+1)`` at second order, with errors no larger than the FEM pair's (cotan, consistent mass).

    Measured, max relative error of the l = 4 cluster at nsub = 3, 4, 5: default 0.0257, 0.00650,
    0.00163; FEM pair 0.0323, 0.00803, 0.00200.  Fitted slopes over nsub 3-5: l = 1 3.65 (its
    error is 2.8e-6 at nsub 3: the lumped pair superconverges there), l = 2-4 1.92-2.00.
    """
    errors, fem = [], []
    for nsub in (3, 4, 5):
        dom = Domain.from_mesh(*icosphere(1.0, nsub))
        assert dom.operator_name() == "robust+lumped" and dom.is_monotone()
        lam = compute_eigenbasis(dom, (L_MAX + 1) ** 2, dense=False).eigenvalues
        exact = sphere_eigenvalues(1.0, L_MAX)
        err = np.abs(lam - exact)[1:] / exact[1:]
        errors.append([err[l * l - 1 : (l + 1) ** 2 - 1].max() for l in range(1, L_MAX + 1)])
        cot = Domain.from_mesh(*icosphere(1.0, nsub), laplacian="cotan")
        assert cot.operator_name() == "cotan+consistent"
        lam_fem = compute_eigenbasis(cot, (L_MAX + 1) ** 2, dense=False).eigenvalues
        fem.append(np.abs(lam_fem - exact)[1:].max() / exact[-1])
    errors = np.array(errors)
    h = 2.0 ** -np.arange(3)
    for l in range(L_MAX):
        assert fitted_slope(h, errors[:, l]) >= 1.8, (l + 1, errors[:, l])
    for l in range(1, L_MAX):
        assert fitted_slope(h, errors[:, l]) <= 2.2, (l + 1, errors[:, l])
    assert np.all(errors[:, -1] <= np.array(fem))
