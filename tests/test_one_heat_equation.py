"""One discrete heat equation per domain: spectral, exact and auto give the same answer.

For a domain, a boundary condition and a mass, ``method='spectral'`` (with
enough modes), ``'exact'`` and ``'auto'`` all smooth ``A du/dt = -C u``; they
must agree to the stated tolerance in the mass norm, and ``auto`` must not
jump when sigma crosses its threshold.  Each method is also compared with an
independent dense reference, ``scipy.linalg.expm(-sigma A_ff^-1 C_ff)``.
"""

import numpy as np
import pytest
import scipy.linalg as la

import hksmooth as hk
import hksmooth.smoothing as smoothing
from hksmooth.fem.tetfem import box_tets

#: both methods run at this tolerance, so they must agree to about twice it
TOL = 1e-8
#: what the issue asks: agreement to 1e-6 relative in the mass norm
AGREEMENT = 1e-6


def a_norm(u, mass):
    u = np.asarray(u, dtype=float)
    return float(np.sqrt(u @ (mass @ u)))


def dense_reference(domain, f, sigma, bc, lumped):
    """``expm(-sigma A_ff^-1 C_ff) f_f`` (zero at eliminated points), and the free-unknown mass."""
    ops = domain.operators(bc, lumped=lumped)
    C, A = ops.reduced
    L = la.solve(A.toarray(), C.toarray())
    out = np.zeros(domain.n_points)
    out[ops.free] = la.expm(-sigma * L) @ f[ops.free]
    return out, ops.free_mass


def open_hemisphere(icosphere):
    v, f = icosphere(1.0, 3)
    keep = v[:, 2] > -0.2
    faces = f[keep[f].all(axis=1)]
    used = np.unique(faces)
    remap = -np.ones(len(v), dtype=int)
    remap[used] = np.arange(used.size)
    return v[used], remap[faces]


@pytest.fixture(scope="module")
def domains(icosphere):
    rng = np.random.default_rng(0)
    mask = np.zeros((9, 8, 7), bool)
    mask[1:8, 1:7, 1:6] = True
    mask[4:, 4:, 3:] = False  # an L-shaped block with a re-entrant edge
    blob = rng.random((8, 7, 6)) < 0.75
    v, t = box_tets((4, 3, 3), size=(2.0, 1.5, 1.5))
    return {
        "closed surface": hk.Domain.from_mesh(*icosphere(1.0, 2)),
        "open surface": hk.Domain.from_mesh(*open_hemisphere(icosphere)),
        "closed surface, FEM pair": hk.Domain.from_mesh(*icosphere(1.0, 2), laplacian="cotan"),
        "open surface, FEM pair": hk.Domain.from_mesh(*open_hemisphere(icosphere), laplacian="cotan"),
        "tet mesh": hk.Domain.from_tets(v, t),
        "tet mesh, FEM pair": hk.Domain.from_tets(v, t, laplacian="fem"),
        "voxel mask": hk.Domain.from_mask(mask, spacing=(1.0, 0.8, 1.2)),
        "voxel mask, 26-connected": hk.Domain.from_mask(blob, connectivity=26),
    }


CASES = [
    (name, bc, lumped)
    for name in ("closed surface", "open surface", "closed surface, FEM pair", "open surface, FEM pair", "tet mesh",
                 "tet mesh, FEM pair", "voxel mask", "voxel mask, 26-connected")
    for bc in ("neumann", "dirichlet")
    for lumped in (False, True)
    if not (name.startswith("closed surface") and bc == "dirichlet")  # no boundary: see test_exact.py
]


@pytest.mark.parametrize("name, bc, lumped", CASES)
def test_spectral_and_exact_smooth_the_same_heat_equation(domains, name, bc, lumped):
    dom = domains[name]
    f = np.random.default_rng(1).standard_normal(dom.n_points)
    scale = 1.0 / dom.stiffness_scale  # a bandwidth of a few cells
    for sigma in (2.0 * scale, 20.0 * scale):
        spec, sinfo = hk.heat_kernel_smooth(f, dom, sigma, method="spectral", bc=bc, lumped=lumped, tol=TOL,
                                            return_info=True)
        exact, xinfo = hk.heat_kernel_smooth(f, dom, sigma, method="exact", bc=bc, lumped=lumped, tol=TOL,
                                             return_info=True)
        # one mass for both, the one asked for (voxel masses are diagonal whatever is asked)
        assert sinfo.lumped == xinfo.lumped == dom.resolve_lumped(lumped)
        ref, mass = dense_reference(dom, f, sigma, bc, lumped)
        norm = a_norm(f, mass)
        assert a_norm(spec - exact, mass) <= AGREEMENT * norm, (name, bc, lumped, sigma)
        # each is within its own reported bound of the dense reference
        assert a_norm(spec - ref, mass) <= (sinfo.error_estimate[0] + 1e-12) * norm
        assert a_norm(exact - ref, mass) <= (xinfo.error_estimate[0] + 1e-12) * norm


def test_the_methods_differ_when_the_masses_differ(domains):
    """The check above is not vacuous: lumped and consistent heat equations are different."""
    dom = domains["closed surface, FEM pair"]
    f = np.random.default_rng(2).standard_normal(dom.n_points)
    sigma = 5.0 / dom.stiffness_scale
    consistent = hk.heat_kernel_smooth(f, dom, sigma, method="exact", lumped=False, tol=TOL)
    lumped = hk.heat_kernel_smooth(f, dom, sigma, method="exact", lumped=True, tol=TOL)
    mass = dom.mass(False)
    assert a_norm(consistent - lumped, mass) > 100 * AGREEMENT * a_norm(f, mass)


@pytest.mark.parametrize("name, default_lumped", [
    ("closed surface", True), ("open surface", True), ("closed surface, FEM pair", False),
    ("open surface, FEM pair", False), ("tet mesh", True), ("tet mesh, FEM pair", False), ("voxel mask", True),
])
def test_mass_defaults(domains, name, default_lumped):
    """The default surfaces (intrinsic Delaunay), tets (moment-matched) and voxel graphs have only the lumped
    mass; the FEM pairs (cotan surfaces, FEM tets) default to the consistent P1 mass; every method agrees."""
    dom = domains[name]
    assert dom.resolve_lumped(None) is default_lumped
    f = np.random.default_rng(3).standard_normal(dom.n_points)
    sigma = 3.0 / dom.stiffness_scale
    infos = [hk.heat_kernel_smooth(f, dom, sigma, method=m, return_info=True)[1] for m in ("spectral", "exact", "auto")]
    assert {i.lumped for i in infos} == {default_lumped}
    basis = hk.compute_eigenbasis(dom, 10)
    assert basis.lumped is default_lumped


def test_graph_mass_is_the_identity():
    W = np.zeros((6, 6))
    for i in range(5):
        W[i, i + 1] = W[i + 1, i] = 1.0 + i
    dom = hk.Domain.from_graph(W)
    assert dom.resolve_lumped(None) and dom.resolve_lumped(False)  # its only mass
    f = np.arange(6.0)
    spec = hk.heat_kernel_smooth(f, dom, 0.3, method="spectral", tol=TOL)
    exact = hk.heat_kernel_smooth(f, dom, 0.3, method="exact", tol=TOL)
    ref = la.expm(-0.3 * dom.stiffness().toarray()) @ f
    np.testing.assert_allclose(spec, ref, atol=1e-7)
    np.testing.assert_allclose(exact, ref, atol=1e-7)


@pytest.mark.parametrize("lumped", [None, True])
def test_auto_is_continuous_across_its_threshold(icosphere, monkeypatch, lumped):
    """Sweep sigma across the point where auto switches method: auto equals exact at every step."""
    dom = hk.Domain.from_mesh(*icosphere(1.0, 3))  # 642 vertices
    # auto chooses by estimated cost; a cost crossing at 40 modes keeps the spectral side cheap
    # (the property does not depend on where the crossing is)
    real = smoothing.estimate_method_costs

    def costs(*args, **kwargs):
        c = dict(real(*args, **kwargs))
        c["spectral_s"], c["exact_s"] = float(c["n_modes"]), 40.0 / smoothing.AUTO_SPECTRAL_MARGIN
        return c

    monkeypatch.setattr(smoothing, "estimate_method_costs", costs)
    f = np.random.default_rng(4).standard_normal(dom.n_points)
    mass = dom.mass(lumped)
    norm = a_norm(f, mass)
    k = [hk.estimate_n_modes(dom, s, TOL) for s in np.geomspace(0.01, 1.0, 30)]
    crossing = np.geomspace(0.01, 1.0, 30)[int(np.argmax(np.asarray(k) <= 40))]
    sigmas = crossing * np.geomspace(0.8, 1.25, 7)
    used = set()
    for sigma in sigmas:
        auto, info = hk.heat_kernel_smooth(f, dom, sigma, lumped=lumped, tol=TOL, return_info=True)
        exact = hk.heat_kernel_smooth(f, dom, sigma, method="exact", lumped=lumped, tol=TOL)
        used.add(info.method)
        assert a_norm(auto - exact, mass) <= AGREEMENT * norm, (sigma, info.method)
    assert used == {"spectral", "exact"}  # the sweep does cross the threshold
