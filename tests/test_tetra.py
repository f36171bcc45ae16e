"""Tetrahedral domains: P1 tet FEM, the mask -> marching cubes -> pytetwild pipeline, transfer, cache.

pytetwild is not deterministic from run to run, so tests of meshed masks
assert invariants (volume, spectrum, orientation, quality, agreement with the
voxel domain), never vertex or tet counts.  Spectra of the structured Kuhn
tetrahedralization of the unit cube are compared with the continuum values
``pi^2 (l^2 + m^2 + n^2)`` and their convergence rate is a fitted slope.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.linalg as la
from scipy.spatial import Delaunay

import hksmooth as hk
from hksmooth.fem import tetfem as tetmesh
from hksmooth.meshing import tetrahedralize as tetra
from hksmooth.errors import DomainError, InputDataError

PI2 = math.pi**2
#: Dirichlet eigenvalues of the unit ball: squares of the zeros of spherical
#: Bessel functions, j_0 (1), j_1 (x3), j_2 (x5)
BALL_DIRICHLET = np.array([9.8696044] + [20.1907286] * 3 + [33.2174564] * 5)
BALL_RADII = (4, 6, 9)  # radius in voxels of the voxelised unit ball


# ----------------------------------------------------------------- helpers
def box_spectrum(bc, k):
    start = 1 if bc == "dirichlet" else 0
    r = range(start, 6)
    return np.sort([PI2 * (l * l + m * m + n * n) for l in r for m in r for n in r])[:k]


def fitted_slope(h, err):
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


def ball_mask(R, pad=1):
    """Voxelised unit ball: radius ``R`` voxels, spacing ``1/R``, centred at the origin."""
    n = 2 * R + 2 * pad + 1
    c = np.arange(n) - (n - 1) / 2
    X, Y, Z = np.meshgrid(c, c, c, indexing="ij")
    mask = X**2 + Y**2 + Z**2 <= R**2
    affine = np.diag([1.0 / R, 1.0 / R, 1.0 / R, 1.0])
    affine[:3, 3] = c[0] / R
    return mask, affine


def corner_chain(n=10):
    """Voxels ``(i, i, i)``: one 26-connected piece that no tet mesh resolves."""
    m = np.zeros((n + 2,) * 3, bool)
    for i in range(1, n + 1):
        m[i, i, i] = True
    return m


def world_grid(shape, affine):
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1)
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def smooth_signal(P):
    return P[..., 0] + 0.5 * P[..., 1] ** 2 + np.sin(2.0 * P[..., 2])


def dense_kernel(domain, sigma, *, lumped, bc="neumann"):
    """``expm(-sigma A^-1 C)`` on the free unknowns, dense."""
    C, A = domain.operators(bc, lumped=lumped).reduced
    return la.expm(-sigma * la.solve(A.toarray(), C.toarray()))


@pytest.fixture(scope="module")
def balls():
    """Tet domains of the voxelised unit ball at the radii ``BALL_RADII`` (meshed once)."""
    out = {}
    for R in BALL_RADII:
        mask, affine = ball_mask(R)
        # the FEM pair: most tests here are of the P1 FEM; the default pair is built from the same meshes
        out[R] = (hk.Domain.from_mask_tetra(mask, affine=affine, cache=False, num_threads=1, laplacian="fem"), mask,
                  affine)
    return out


@pytest.fixture(scope="module")
def small_ball(balls):
    return balls[BALL_RADII[1]][0]


@pytest.fixture(scope="module")
def monotone_balls(balls):
    """The default operators (moment-matched monotone stiffness, lumped mass) on the same meshes."""
    return {R: hk.Domain.from_tets(dom.points, dom.tets, transfer=dom.transfer, quality=dom.quality)
            for R, (dom, _, _) in balls.items()}


# --------------------------------------------------------------- tet FEM
def test_cotan_formula_equals_gradient_formula_and_is_psd():
    rng = np.random.default_rng(0)
    v = rng.standard_normal((40, 3))
    t = tetmesh.orient_tets(v, Delaunay(v).simplices)
    C = tetmesh.cotan_stiffness(v, t)
    G = tetmesh.gradient_stiffness(v, t)
    scale = abs(C).max()
    assert abs(C - G).max() <= 1e-12 * scale
    assert abs(C - C.T).max() <= 1e-14 * scale
    assert np.abs(C @ np.ones(len(v))).max() <= 1e-12 * scale
    # Dirichlet energy of a linear function is |grad|^2 times the volume
    g = np.array([0.3, -1.2, 2.0])
    u = v @ g
    vol = tetmesh.signed_volumes(v, t).sum()
    assert u @ C @ u == pytest.approx(g @ g * vol, rel=1e-12)
    assert la.eigvalsh(C.toarray()).min() >= -1e-12 * scale
    M = tetmesh.consistent_mass(v, t)
    assert M.sum() == pytest.approx(vol, rel=1e-12)
    assert la.eigvalsh(M.toarray()).min() > 0
    assert tetmesh.lumped_mass(v, t).sum() == pytest.approx(vol, rel=1e-12)
    # the random Delaunay mesh has obtuse dihedral angles, hence negative weights
    q = tetmesh.tet_quality(v, t)
    assert q.n_obtuse_dihedral > 0 and q.n_negative_weights > 0


def test_orientation_and_validation():
    v, t = tetmesh.box_tets((2, 2, 2))
    assert np.all(tetmesh.signed_volumes(v, t) > 0)
    flipped = t[:, [0, 1, 3, 2]]
    assert np.all(tetmesh.signed_volumes(v, flipped) < 0)  # pytetwild-like ordering
    with pytest.raises(DomainError, match="inverted"):
        tetmesh.validate_tets(v, flipped)
    v2, t2 = tetmesh.validate_tets(v, flipped, orient=True)
    assert np.all(tetmesh.signed_volumes(v2, t2) > 0)
    dom = hk.Domain.from_tets(v, flipped)  # re-oriented on construction
    assert isinstance(dom, hk.TetDomain) and dom.dim == 3 and dom.measure == pytest.approx(1.0)
    assert np.all(tetmesh.signed_volumes(dom.points, dom.tets) > 0)
    flat = v.copy()
    flat[:, 2] = 0.0
    with pytest.raises(DomainError, match="zero volume"):
        tetmesh.validate_tets(flat, t)
    with pytest.raises(DomainError, match="repeat a vertex"):
        tetmesh.validate_tets(v, np.array([[0, 1, 1, 2]]))
    with pytest.raises(DomainError, match="shape"):
        tetmesh.validate_tets(v, t[:, :3])
    with pytest.raises(DomainError, match="not referenced"):
        tetmesh.validate_tets(np.vstack([v, [[5.0, 5, 5]]]), t)
    # boundary faces of the box: 2 triangles per cell face, oriented outwards
    bf = tetmesh.boundary_faces(t)
    assert len(bf) == 6 * 4 * 2
    x = v[bf]
    assert np.einsum("ij,ij->i", x[:, 0], np.cross(x[:, 1], x[:, 2])).sum() / 6 == pytest.approx(1.0)
    assert dom.boundary.sum() == 27 - 1
    # Kuhn cells: dihedral angles 45-90 degrees, no negative weight
    assert dom.quality.max_dihedral_deg <= 90 + 1e-9 and dom.quality.n_negative_weights == 0


def _last_in_its_boundary_faces(tets, v, boundary_faces):
    """``tets`` with each tet holding ``v`` reordered (an even permutation: the orientation is kept) so that
    ``v`` is the last vertex of the tet and its boundary face through ``v`` is the one opposite the first:
    ``v`` then comes third in every boundary face the library lists for it."""
    out = tets.copy()
    for i, t in enumerate(tets.tolist()):
        if v not in t:
            continue
        others = [w for w in t if w != v]
        opposite = [w for w in others if tuple(sorted(set(t) - {w})) in boundary_faces]
        assert len(opposite) <= 1  # a vertex in the middle of a box face: one boundary face per tet at most
        first = opposite[0] if opposite else others[0]
        a, b = [w for w in others if w != first]
        for order in ([first, a, b, v], [first, b, a, v]):
            perm = [t.index(w) for w in order]
            inversions = sum(perm[x] > perm[y] for x in range(4) for y in range(x + 1, 4))
            if inversions % 2 == 0:
                out[i] = order
                break
    return out


def test_tet_boundary_is_every_vertex_of_a_face_used_by_one_tet():
    """Issue 24: a mutant that marked only the first two vertices of each boundary face passed the suite.
    The vertex in the middle of a box face is put last in its boundary faces (the tets reordered by even
    permutations) and the boundary is compared, as a set, with an independent count of the faces; then the
    same on a random, non-convex Delaunay mesh."""
    from collections import Counter

    def by_face_count(tets):  # vertices of the faces used by exactly one tet
        count = Counter(tuple(sorted(set(t) - {w})) for t in tets.tolist() for w in t)
        return {face for face, c in count.items() if c == 1}

    v, t = tetmesh.box_tets((2, 2, 2))
    centre = int(np.flatnonzero(np.all(np.isclose(v, [0.5, 0.5, 0.0]), axis=1))[0])
    t = _last_in_its_boundary_faces(t, centre, by_face_count(t))
    rng = np.random.default_rng(3)
    pts = rng.standard_normal((120, 3))
    pts /= np.maximum(1.0, np.linalg.norm(pts, axis=1))[:, None]
    tets = Delaunay(pts).simplices
    tets = tets[pts[tets].mean(axis=1)[:, 0] < 0.3]  # a non-convex cut: new boundary faces inside the hull
    used = np.unique(tets)
    remap = np.full(len(pts), -1)
    remap[used] = np.arange(used.size)
    for verts, cells in ((v, t), (pts[used], remap[tets])):
        dom = hk.Domain.from_tets(verts, cells)
        expected = {w for face in by_face_count(dom.tets) for w in face}
        assert set(np.flatnonzero(dom.boundary).tolist()) == expected
        assert 0 < len(expected) < dom.n_points
        assert set(dom.operators("dirichlet").free.tolist()) == set(range(dom.n_points)) - expected
    assert np.array_equal(hk.Domain.from_tets(v, t).tets, t)  # the order chosen above was kept


@pytest.mark.parametrize("bc", ["dirichlet", "neumann"])
def test_unit_cube_spectrum_converges_at_rate_two_from_above(bc):
    k = 7
    exact = box_spectrum(bc, k)
    sizes = (4, 6, 8, 12)
    errors, lumped_first = [], []
    for n in sizes:
        dom = hk.Domain.from_tets(*tetmesh.box_tets((n, n, n)), laplacian="fem")
        if bc == "dirichlet":
            assert len(dom.operators(bc).free) == (n - 1) ** 3  # boundary vertices eliminated
        lam = hk.compute_eigenbasis(dom, k, bc=bc).eigenvalues[:k]
        if bc == "neumann":
            assert lam[0] == 0.0
        # conforming P1 with the consistent mass: upper bounds (min-max principle)
        assert np.all(lam >= exact - 1e-9 * exact.max())
        j = 0 if bc == "dirichlet" else 1
        errors.append(lam[j] / exact[j] - 1)
        lumped_first.append(hk.compute_eigenbasis(dom, k, bc=bc, lumped=True).eigenvalues[j])
    assert np.allclose(lam, exact, rtol=0.1, atol=1e-9)  # n = 12: all seven within 10%
    slope = fitted_slope(1.0 / np.array(sizes), np.array(errors))
    assert 1.8 <= slope <= 2.2, slope
    # the lumped mass is not an upper bound and converges too
    assert abs(lumped_first[-1] / exact[j] - 1) < abs(lumped_first[0] / exact[j] - 1)


def test_box_tets_are_conforming_and_anisotropic_boxes_work():
    v, t = tetmesh.box_tets((10, 3, 2), size=(2.0, 1.0, 0.5), origin=(1.0, -1.0, 0.0))
    dom = hk.Domain.from_tets(v, t)
    assert dom.measure == pytest.approx(1.0)
    assert dom.n_components == 1
    # interior faces are shared by exactly two tets (conforming)
    faces = np.sort(t[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    _, counts = np.unique(faces, axis=0, return_counts=True)
    assert set(counts.tolist()) <= {1, 2}
    lam = hk.compute_eigenbasis(dom, 2, bc="neumann").eigenvalues
    assert lam[1] == pytest.approx(PI2 / 4.0, rel=0.05)  # longest side 2


# ------------------------------------------------------- through the pipeline
def test_ball_pipeline_dirichlet_spectrum_and_volume_converge(balls):
    ball_volume = 4.0 / 3.0 * math.pi
    mean_errors, volume_errors = [], []
    for R in BALL_RADII:
        dom, mask, _ = balls[R]
        q = dom.quality
        assert isinstance(dom, hk.TetDomain) and dom.dim == 3 and dom.n_components == 1
        assert np.all(tetmesh.signed_volumes(dom.points, dom.tets) > 0)
        assert q.min_volume > 0 and q.min_dihedral_deg > 1.0
        assert dom.measure == pytest.approx(q.volume)
        volume_errors.append(abs(dom.measure / ball_volume - 1))
        lam = hk.compute_eigenbasis(dom, 9, bc="dirichlet").eigenvalues[:9]
        mean_errors.append(float(np.mean(np.abs(lam / BALL_DIRICHLET - 1))))
        # multiplicities 1, 3, 5: clusters are tight compared with their gaps
        assert np.ptp(lam[1:4]) < 0.25 * (lam[4] - lam[3])
        assert lam[1] - lam[0] > 5 * np.ptp(lam[1:4])
    assert volume_errors[0] < 0.12 and max(volume_errors[1:]) < 0.02, volume_errors
    assert mean_errors[0] > mean_errors[1] > mean_errors[2], mean_errors
    dom = balls[BALL_RADII[-1]][0]
    lam = hk.compute_eigenbasis(dom, 9, bc="dirichlet").eigenvalues
    assert lam[0] == pytest.approx(BALL_DIRICHLET[0], rel=0.04)
    assert lam[1:4].mean() == pytest.approx(BALL_DIRICHLET[1], rel=0.07)
    assert lam[4:9].mean() == pytest.approx(BALL_DIRICHLET[4], rel=0.12)


def test_voxel_and_tet_smoothing_agree_better_with_resolution(balls):
    sigma = 0.01
    errors = []
    for R in BALL_RADII:
        dom, mask, affine = balls[R]
        f = smooth_signal(world_grid(mask.shape, affine))
        vox = hk.Domain.from_mask(mask, affine=affine)
        uv = hk.heat_kernel_smooth(vox.from_volume(f), vox, sigma, method="exact", tol=1e-8)
        ut = hk.heat_kernel_smooth(dom.from_volume(f), dom, sigma, method="exact", tol=1e-8)
        ut_vox = dom.to_volume(ut)[mask]
        errors.append(np.linalg.norm(ut_vox - uv) / np.linalg.norm(uv - uv.mean()))
    assert errors[0] > errors[1] > errors[2], errors
    assert errors[-1] < 0.035, errors
    assert fitted_slope(1.0 / np.array(BALL_RADII), np.array(errors)) > 0.8


def test_multiple_pieces_stay_multiple_pieces():
    mask = np.zeros((14, 8, 8), dtype=bool)
    mask[1:6, 1:6, 1:6] = True
    mask[8:13, 2:7, 1:7] = True
    dom = hk.Domain.from_mask_tetra(mask, spacing=(1.0, 0.8, 1.2), cache=False, num_threads=1)
    assert dom.n_components == 2
    lam = hk.compute_eigenbasis(dom, 3, bc="neumann").eigenvalues
    assert np.count_nonzero(lam < 1e-8) == 2 and lam[2] > 0.05
    labels = dom.component_labels
    centres = [dom.points[labels == k].mean(axis=0) for k in range(2)]
    assert sorted(round(c[0] / 1.0) for c in centres) == [3, 10]


def test_affine_with_rotation_and_flip(balls):
    mask, _ = ball_mask(4)
    theta = 0.4
    rot = np.array([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag([-1.5, 1.5, 2.0])  # negative determinant (radiological)
    affine[:3, 3] = [10.0, -5.0, 3.0]
    # the FEM pair: the tolerances below were measured with it; the default (moment-matched) pair's
    # lambda_1 differs more between two meshings this coarse (3.2 % seen once)
    dom = hk.Domain.from_mask_tetra(mask, affine=affine, cache=False, num_threads=1, laplacian="fem")
    ref = hk.Domain.from_mask_tetra(mask, spacing=(1.5, 1.5, 2.0), cache=False, num_threads=1, laplacian="fem")
    assert dom.measure == pytest.approx(ref.measure, rel=0.02)
    assert dom.measure == pytest.approx(mask.sum() * 4.5, rel=0.12)
    centre = affine[:3, :3] @ ((np.array(mask.shape) - 1) / 2) + affine[:3, 3]
    # the volume centroid is a property of the shape (the vertex mean is not:
    # pytetwild places vertices differently from run to run)
    corners = dom.points[dom.tets]  # (m, 4, 3)
    vol = np.abs(np.einsum("ij,ij->i", corners[:, 1] - corners[:, 0],
                           np.cross(corners[:, 2] - corners[:, 0], corners[:, 3] - corners[:, 0]))) / 6.0
    centroid = (vol[:, None] * corners.mean(axis=1)).sum(axis=0) / vol.sum()
    assert np.allclose(centroid, centre, atol=0.3)
    lam = hk.compute_eigenbasis(dom, 4, bc="dirichlet").eigenvalues
    lam_ref = hk.compute_eigenbasis(ref, 4, bc="dirichlet").eigenvalues
    # two independent pytetwild meshings of this coarse (radius 4 voxels)
    # ellipsoid differ by up to ~5% in modes 3-4 (measured 5.1% in one of 10
    # runs) and below 1% in the first; a mishandled rotation, flip or spacing
    # changes the shape and these eigenvalues by far more
    assert lam[0] == pytest.approx(lam_ref[0], rel=0.03)
    assert np.allclose(lam, lam_ref, rtol=0.10)


# -------------------------------------------------------------- theorems
def test_theorems_on_a_tet_domain(small_ball):
    dom = small_ball
    rng = np.random.default_rng(1)
    f = rng.standard_normal(dom.n_points) + dom.points[:, 0]
    for lumped in (False, True):
        basis = hk.compute_eigenbasis(dom, 60, bc="neumann", lumped=lumped)
        A = basis.mass
        # conservation of the integral (Neumann)
        for sigma in (0.003, 0.05, 1.0):
            u = hk.heat_kernel_smooth(f, basis, sigma)
            assert np.ones(dom.n_points) @ (A @ u) == pytest.approx(np.ones(dom.n_points) @ (A @ f), rel=1e-10)
        # semigroup K_s K_t = K_{s+t} (exact for any A-orthonormal basis)
        s, t = 0.01, 0.03
        ks_kt = hk.heat_kernel_smooth(hk.heat_kernel_smooth(f, basis, t), basis, s)
        assert np.allclose(ks_kt, hk.heat_kernel_smooth(f, basis, s + t), atol=1e-10 * np.abs(f).max())
        # L2 (mass norm) contraction, monotone in sigma
        norms = [math.sqrt(u @ (A @ u)) for u in (hk.heat_kernel_smooth(f, basis, sg) for sg in (0.0, 0.01, 0.1, 1.0))]
        assert all(a >= b - 1e-12 for a, b in zip(norms, norms[1:]))
        # large sigma: the mean
        u = hk.heat_kernel_smooth(f, basis, 50.0)
        mean = (np.ones(dom.n_points) @ (A @ f)) / dom.measure if lumped else None
        if lumped:
            assert np.allclose(u, mean, atol=1e-8)
    # Dirichlet: heat leaks out, the boundary stays at zero
    basis = hk.compute_eigenbasis(dom, 30, bc="dirichlet")
    u = hk.heat_kernel_smooth(np.abs(f), basis, 0.05)
    assert np.all(u[dom.boundary] == 0)
    assert np.ones(dom.n_points) @ (basis.mass @ u) < np.ones(dom.n_points) @ (basis.mass @ np.abs(f))


def test_maximum_principle_holds_only_with_non_negative_weights_and_lumped_mass(small_ball):
    rng = np.random.default_rng(2)
    kuhn = hk.Domain.from_tets(*tetmesh.box_tets((5, 5, 5)), laplacian="fem")
    assert kuhn.quality.n_negative_weights == 0
    for sigma in (1e-4, 1e-2, 0.3):
        K = dense_kernel(kuhn, sigma, lumped=True)
        assert K.min() >= -1e-12  # positive kernel: the maximum principle holds
        f = rng.uniform(-1, 2, kuhn.n_points)
        u = K @ f
        assert u.min() >= f.min() - 1e-12 and u.max() <= f.max() + 1e-12
    # the consistent mass breaks positivity even with non-negative weights
    assert dense_kernel(kuhn, 1e-3, lumped=False).min() < -1e-3
    # pytetwild meshes have obtuse dihedral angles: negative cotan weights, and
    # the lumped heat kernel takes negative values at small sigma
    dom = small_ball
    assert dom.quality.n_obtuse_dihedral > 0 and dom.quality.n_negative_weights > 0
    K = dense_kernel(dom, 1e-3, lumped=True)
    assert K.min() < -1e-5
    j = int(np.unravel_index(np.argmin(K), K.shape)[1])
    delta = np.zeros(dom.n_points)
    delta[j] = 1.0
    assert (K @ delta).min() < 0  # smoothing a non-negative signal gives a negative value


def test_default_pair_is_monotone_and_as_accurate_as_fem_on_the_ball(balls, monotone_balls):
    """The default tet operators keep the maximum principle and the Dirichlet spectrum of the ball.

    Measured on these meshes (two meshings each): the error of each of the first nine eigenvalues is
    0.40-1.40x the FEM pair's (lambda_1: 4.9-6.3 %, 3.9-4.1 %, 0.65-0.77 % against the FEM's 11.4-11.8 %,
    2.8-2.9 %, 1.6-1.7 % at radius 4, 6, 9 voxels); dropping the wrong-signed FEM weights instead is
    4x the FEM's lambda_1 error at radius 9.
    """
    mean_errors = []
    for R in BALL_RADII:
        fem, mono = balls[R][0], monotone_balls[R]
        assert mono.operator_name() == "monotone+lumped" and mono.is_monotone()
        assert fem.operator_name() == "fem+consistent" and not fem.is_monotone()
        C = mono.stiffness()
        assert (C - sp.diags(C.diagonal())).max() <= 0.0
        np.testing.assert_allclose(np.asarray(C.sum(axis=1)).ravel(), 0.0, atol=1e-12 * abs(C).max())
        assert mono.n_components == 1
        err_fem = np.abs(hk.compute_eigenbasis(fem, 9, bc="dirichlet").eigenvalues[:9] / BALL_DIRICHLET - 1)
        err = np.abs(hk.compute_eigenbasis(mono, 9, bc="dirichlet").eigenvalues[:9] / BALL_DIRICHLET - 1)
        assert np.all(err <= 2.0 * err_fem), (R, err / err_fem)
        mean_errors.append(err.mean())
        # Neumann: one zero mode, then the l = 1 cluster at j'_1 = 2.0816^2; measured mean errors of the
        # cluster 2.3-2.6 %, 1.1-1.2 %, 0.3-0.6 % (FEM: 8.6 %, 1.0 %, 0.7 %) at radius 4, 6, 9
        lam = hk.compute_eigenbasis(mono, 4, bc="neumann").eigenvalues
        assert abs(lam[0]) < 1e-8 * lam[1]
        lam_fem = hk.compute_eigenbasis(fem, 4, bc="neumann").eigenvalues
        exact = 2.0815759778**2
        err_neu, err_neu_fem = abs(lam[1:4].mean() / exact - 1), abs(lam_fem[1:4].mean() / exact - 1)
        assert err_neu <= max(2.0 * err_neu_fem, 0.015), (R, err_neu, err_neu_fem)
    assert mean_errors[0] > mean_errors[1] > mean_errors[2], mean_errors  # converges


def test_the_default_pair_keeps_the_maximum_principle_where_fem_does_not(small_ball, monotone_balls):
    mono = monotone_balls[BALL_RADII[1]]
    for sigma in (1e-4, 1e-3, 1e-2, 0.3):
        K = dense_kernel(mono, sigma, lumped=None)
        assert K.min() >= -1e-12 * K.max()
        np.testing.assert_allclose(K.sum(axis=1), 1.0, rtol=1e-10)  # unit row sums (Neumann)
        f = np.random.default_rng(3).uniform(-1, 2, mono.n_points)
        u = hk.heat_kernel_smooth(f, mono, sigma, method="exact", tol=1e-12)
        assert u.min() >= f.min() - 1e-10 and u.max() <= f.max() + 1e-10
    assert dense_kernel(small_ball, 1e-3, lumped=False).min() < -1e-3  # the FEM pair on the same mesh


def test_exact_and_spectral_agree_on_a_tet_domain(small_ball):
    from hksmooth.solvers.exact import heat_apply

    dom = small_ball
    f = np.cos(3 * dom.points[:, 0]) + dom.points[:, 1] ** 2
    for bc in ("neumann", "dirichlet"):
        for lumped in (True, False):
            basis = hk.compute_eigenbasis(dom, len(dom.operators(bc).free), bc=bc, lumped=lumped)
            assert basis.complete and basis.lumped == lumped
            for sigma in (0.002, 0.05):
                exact, info = heat_apply(dom, f, sigma, bc=bc, lumped=lumped, tol=1e-10)
                assert info.lumped == lumped
                spectral = hk.heat_kernel_smooth(f, basis, sigma)
                assert np.allclose(exact, spectral, atol=1e-8 * np.abs(f).max()), (bc, lumped, sigma)


# --------------------------------------------------------------- transfer
def test_transfer_reproduces_linear_functions(balls):
    dom, mask, affine = balls[BALL_RADII[1]]
    P = world_grid(mask.shape, affine)
    g = np.array([0.5, -2.0, 1.0])
    lin = P @ g + 3.0
    image = np.where(mask, lin, np.nan)  # NaN outside the mask must not leak in
    at_vertices = dom.from_volume(image)
    assert np.all(np.isfinite(at_vertices))
    exact = dom.points @ g + 3.0
    # vertices with all 8 trilinear corners in the mask: exact
    ijk = (dom.points - affine[:3, 3]) @ np.linalg.inv(affine[:3, :3]).T
    base = np.floor(ijk).astype(int)
    full = np.ones(dom.n_points, bool)
    for corner in np.ndindex(2, 2, 2):
        c = base + np.array(corner)
        full &= mask[c[:, 0], c[:, 1], c[:, 2]]
    assert full.sum() > 0.3 * dom.n_points
    assert np.allclose(at_vertices[full], exact[full], atol=1e-9)
    h = 1.0 / BALL_RADII[1]
    assert np.abs(at_vertices - exact).max() < 2.0 * h * np.linalg.norm(g)
    # constants are reproduced everywhere, both ways
    assert np.allclose(dom.from_volume(np.where(mask, 2.5, np.nan)), 2.5)
    back = dom.to_volume(np.full(dom.n_points, 2.5), fill=np.nan)
    assert np.allclose(back[mask], 2.5) and np.all(np.isnan(back[~mask]))
    # barycentric interpolation reproduces linear vertex values at the voxels inside a tet
    back = dom.to_volume(exact)
    tr = dom.transfer
    assert tr.inside.mean() > 0.95
    assert np.allclose(back[mask][tr.inside], lin[mask][tr.inside], atol=1e-9)
    # trailing axes (a 4D series) and a fill image
    series = np.stack([image, 2 * image], axis=-1)
    vv = dom.from_volume(series)
    assert vv.shape == (dom.n_points, 2) and np.allclose(vv[:, 1], 2 * vv[:, 0])
    out = dom.to_volume(vv, fill=np.zeros(mask.shape + (2,)))
    assert out.shape == mask.shape + (2,) and np.all(out[~mask] == 0)
    with pytest.raises(InputDataError):
        dom.from_volume(np.zeros((3, 3, 3)))
    with pytest.raises(InputDataError):
        dom.to_volume(np.zeros(dom.n_points + 1))


# ------------------------------------------------------------------ cache
def test_cache_roundtrip_key_and_corruption(tmp_path, caplog, monkeypatch):
    mask, affine = ball_mask(3)
    kw = dict(affine=affine, num_threads=1, cache_dir=tmp_path)
    first = tetra.tetrahedralize_mask(mask, **kw)
    files = list((tmp_path / "tetra").glob("*.npz"))
    assert len(files) == 1 and not first.from_cache
    assert not list((tmp_path / "tetra").glob(".*"))  # no temporary left
    second = tetra.tetrahedralize_mask(mask, **kw)
    assert second.from_cache
    assert np.array_equal(first.vertices, second.vertices) and np.array_equal(first.tets, second.tets)
    # another option or another affine is another key
    tetra.tetrahedralize_mask(mask, edge_length=0.4, **kw)  # the default is 0.5
    shifted = affine.copy()
    shifted[0, 3] += 1.0
    tetra.tetrahedralize_mask(mask, **{**kw, "affine": shifted})
    assert len(list((tmp_path / "tetra").glob("*.npz"))) == 3
    # a corrupt file is ignored (warning), meshed again and rewritten
    files[0].write_bytes(b"not a zip file")
    with caplog.at_level(logging.WARNING, logger="hksmooth"):
        third = tetra.tetrahedralize_mask(mask, **kw)
    assert not third.from_cache and "unreadable mesh cache" in caplog.text
    assert tetra.tetrahedralize_mask(mask, **kw).from_cache
    # the documented default directory and the environment variable
    monkeypatch.setenv(tetra.CACHE_ENV, str(tmp_path / "env"))
    assert tetra.resolve_cache_dir() == tmp_path / "env"
    hk.Domain.from_mask_tetra(mask, affine=affine, num_threads=1)
    assert len(list((tmp_path / "env" / "tetra").glob("*.npz"))) == 1
    monkeypatch.delenv(tetra.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert tetra.resolve_cache_dir() == tmp_path / "xdg" / "hksmooth"
    assert tetra.resolve_cache_dir("/somewhere") == tetra.Path("/somewhere")


def test_no_cache_writes_nothing(tmp_path):
    mask, affine = ball_mask(3)
    tetra.tetrahedralize_mask(mask, affine=affine, num_threads=1, cache=False, cache_dir=tmp_path)
    assert not any(tmp_path.iterdir())


# -------------------------------------------------------------- bad input
def test_bad_masks_raise_clear_errors(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cache = tmp_path / "cache"
    with pytest.raises(DomainError, match="empty"):
        hk.Domain.from_mask_tetra(np.zeros((5, 5, 5), bool), cache_dir=cache)
    with pytest.raises(DomainError, match="3D"):
        hk.Domain.from_mask_tetra(np.ones((5, 5), bool), cache_dir=cache)
    with pytest.raises(DomainError, match="single slice"):
        hk.Domain.from_mask_tetra(np.ones((5, 5, 1), bool), cache_dir=cache)
    with pytest.raises(DomainError, match="not binary"):
        hk.Domain.from_mask_tetra(np.full((5, 5, 5), 2), cache_dir=cache)
    with pytest.raises(DomainError, match="affine or spacing"):
        hk.Domain.from_mask_tetra(np.ones((3, 3, 3), bool), affine=np.eye(4), spacing=1.0, cache_dir=cache)
    with pytest.raises(InputDataError, match="edge_length"):
        hk.Domain.from_mask_tetra(np.ones((3, 3, 3), bool), edge_length=-1.0, cache_dir=cache)
    # too thin: a chain of voxels touching at their corners is one tet thick
    with pytest.raises(DomainError, match="too thin"):
        hk.Domain.from_mask_tetra(corner_chain(), cache_dir=cache, num_threads=1)
    assert not cache.exists()  # nothing written
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # pytetwild's scratch file is not left behind


def test_pytetwild_failure_is_a_domain_error_and_writes_nothing(tmp_path, monkeypatch):
    import pytetwild

    mask, affine = ball_mask(3)

    def boom(*args, **kwargs):
        raise RuntimeError("simulated fTetWild crash")

    monkeypatch.setattr(pytetwild, "tetrahedralize", boom)
    with pytest.raises(DomainError, match="pytetwild failed.*simulated"):
        hk.Domain.from_mask_tetra(mask, affine=affine, cache_dir=tmp_path, isolate=False)
    assert not any(tmp_path.iterdir())

    def empty(*args, **kwargs):
        return np.zeros((0, 3)), np.zeros((0, 4), dtype=np.int32)

    monkeypatch.setattr(pytetwild, "tetrahedralize", empty)
    with pytest.raises(DomainError, match="too thin to mesh"):
        hk.Domain.from_mask_tetra(mask, affine=affine, cache_dir=tmp_path, isolate=False)

    def inverted(vertices, faces, **kwargs):  # a flat, zero-volume "mesh"
        v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])
        return v, np.array([[0, 1, 2, 3]], dtype=np.int32)

    monkeypatch.setattr(pytetwild, "tetrahedralize", inverted)
    with pytest.raises(DomainError, match="too thin to mesh|quality"):
        hk.Domain.from_mask_tetra(mask, affine=affine, cache_dir=tmp_path, isolate=False)
    assert not any(tmp_path.iterdir())


CRASH_ONCE = """
import os, runpy, sys
marker = sys.argv[2]
if not os.path.exists(marker):
    open(marker, "w").close()
    sys.stderr.write("double free or corruption (out)\\n")
    sys.stderr.flush()
    os.abort()
sys.argv = [sys.argv[3], sys.argv[1]]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_a_pytetwild_crash_does_not_end_the_process(tmp_path, monkeypatch, caplog):
    import sys

    mask, affine = ball_mask(3)
    # fTetWild aborts the process every time: a clear error, nothing written
    monkeypatch.setattr(tetra, "_worker_command", lambda d: [sys.executable, "-c", "import os; os.abort()"])
    with pytest.raises(DomainError, match="pytetwild crashed.*SIGABRT.*thinner envelope"):
        hk.Domain.from_mask_tetra(mask, affine=affine, cache_dir=tmp_path / "cache")
    assert not (tmp_path / "cache").exists()
    # it aborts once: the piece is meshed again with a thinner envelope
    marker = str(tmp_path / "crashed-once")
    monkeypatch.setattr(
        tetra, "_worker_command", lambda d: [sys.executable, "-c", CRASH_ONCE, str(d), marker, str(tetra.WORKER)]
    )
    with caplog.at_level(logging.WARNING, logger="hksmooth"):
        dom = hk.Domain.from_mask_tetra(mask, affine=affine, cache=False, num_threads=1)
    assert "retrying with a thinner envelope" in caplog.text and "double free" in caplog.text
    assert dom.measure == pytest.approx(4 / 3 * math.pi, rel=0.15)
    # a hung worker is stopped at the timeout
    monkeypatch.setattr(tetra, "_worker_command", lambda d: [sys.executable, "-c", "import time; time.sleep(60)"])
    with pytest.raises(DomainError, match="did not finish within 0.5 s"):
        hk.Domain.from_mask_tetra(mask, affine=affine, cache=False, timeout=0.5)


# ------------------------------------------------------------ smooth_image
def test_smooth_image_with_a_tet_domain(tmp_path, balls):
    import nibabel as nib

    _, mask, affine = balls[BALL_RADII[0]]
    f = smooth_signal(world_grid(mask.shape, affine))
    data = np.where(mask, f, np.nan).astype(np.float32)
    img = nib.Nifti1Image(data, affine)
    img.set_qform(affine, code=1)
    out = hk.smooth_image(img, sigma=0.01, mask=mask.astype(np.uint8), domain="tet", cache_dir=tmp_path)
    vox = hk.smooth_image(img, sigma=0.01, mask=mask.astype(np.uint8))
    res, ref = np.asanyarray(out.dataobj), np.asanyarray(vox.dataobj)
    assert res.dtype == np.float32 and res.shape == data.shape
    assert np.allclose(out.affine, affine) and int(out.get_qform(coded=True)[1]) == 1
    assert np.all(np.isnan(res[~mask])) and np.all(np.isfinite(res[mask]))
    assert np.linalg.norm(res[mask] - ref[mask]) / np.linalg.norm(ref[mask] - ref[mask].mean()) < 0.12
    report = out.hksmooth_report
    assert report.domain == "tet" and report.n_voxels == int(mask.sum())
    assert report.n_points == out.hksmooth_domain.n_points
    assert out.hksmooth_vertex_values.shape == (report.n_points, 1)
    # the vertex values are the dense heat kernel of this mesh (the default monotone pair, lumped mass)
    # applied to the interpolated data: a sigma off by 25% or no smoothing fails
    dom = out.hksmooth_domain
    g = dom.from_volume(np.nan_to_num(data).astype(float))
    M = dom.mass().toarray()
    u = out.hksmooth_vertex_values[:, 0]

    def rel(ref):
        d = u - ref
        return np.sqrt(d @ M @ d) / np.sqrt(g @ M @ g)

    assert report.lumped is True and report.operator == "monotone+lumped" and report.monotone
    assert rel(dense_kernel(dom, 0.01, lumped=None) @ g) < 1e-6
    assert rel(dense_kernel(dom, 0.0125, lumped=None) @ g) > 1e-4 and rel(g) > 1e-3
    assert "domain=tet" in out.header["descrip"].tobytes().decode()
    with pytest.raises(InputDataError, match="3D"):
        hk.smooth_image(nib.Nifti1Image(np.ones((6, 6), np.float32), np.eye(4)), sigma=1.0, domain="tet")
    with pytest.raises(InputDataError, match="domain"):
        hk.smooth_image(img, sigma=1.0, domain="mesh")


def test_monotone_stiffness_cache_roundtrip_key_and_corruption(tmp_path, caplog, monkeypatch):
    """The monotone fit is kept beside the mesh: read back bit for bit (without fitting), refitted when the
    entry is unreadable, tampered with (a positive off-diagonal) or made by another version of the fit."""
    import hksmooth.fem.monotone as monotone

    mask, affine = ball_mask(3)
    kw = dict(affine=affine, num_threads=1, cache_dir=tmp_path)
    first = hk.Domain.from_mask_tetra(mask, **kw)
    files = list((tmp_path / "monotone").glob("*.npz"))
    assert len(files) == 1
    C1 = first.operators("neumann").stiffness
    fits = []
    real_fit = monotone.moment_matched_stiffness

    def counted(*args, **kwargs):
        fits.append(1)
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(monotone, "moment_matched_stiffness", counted)
    second = hk.Domain.from_mask_tetra(mask, **kw)
    C2 = second.operators("neumann").stiffness
    assert fits == []  # read, not fitted
    assert (C1 != C2).nnz == 0 and second.is_monotone("neumann")
    # the stiffness read back gives the same smoothing as the fitted one
    f = np.random.default_rng(3).standard_normal(first.n_points)
    np.testing.assert_array_equal(hk.heat_kernel_smooth(f, first, 0.5), hk.heat_kernel_smooth(f, second, 0.5))
    # unreadable: a warning, fitted again, rewritten
    files[0].write_bytes(b"not a zip file")
    with caplog.at_level(logging.WARNING, logger="hksmooth"):
        third = hk.Domain.from_mask_tetra(mask, **kw)
    assert fits == [1] and "unreadable monotone stiffness cache" in caplog.text
    assert (third.operators("neumann").stiffness != C1).nnz == 0
    # tampered with: an entry that is not an M-matrix is refused
    z = dict(np.load(files[0]))
    data = z["data"].copy()
    indptr, indices = z["indptr"], z["indices"]
    off = np.flatnonzero(indices[: indptr[1]] != 0)[0]  # an off-diagonal entry of row 0
    data[off] = 1.0
    np.savez(files[0], **{**z, "data": data})
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="hksmooth"):
        fourth = hk.Domain.from_mask_tetra(mask, **kw)
    assert fits == [1, 1] and "positive off-diagonal" in caplog.text and fourth.is_monotone("neumann")
    # another version of the fit is another key; cache=False and the FEM pair write and read nothing
    monkeypatch.setattr(monotone, "FIT_FORMAT", monotone.FIT_FORMAT + 1)
    hk.Domain.from_mask_tetra(mask, **kw)
    assert fits == [1, 1, 1] and len(list((tmp_path / "monotone").glob("*.npz"))) == 2
    hk.Domain.from_mask_tetra(mask, **{**kw, "cache": False, "cache_dir": tmp_path / "off"})
    hk.Domain.from_mask_tetra(mask, laplacian="fem", **{**kw, "cache_dir": tmp_path / "fem"})
    assert not (tmp_path / "off").exists() and not (tmp_path / "fem" / "monotone").exists()
    assert fits == [1, 1, 1, 1]
