"""Mesh validation, explicit repair, and the robust (intrinsic-Delaunay) operators."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.linalg as la
import scipy.sparse as sp

from hksmooth import Domain, MeshError, MeshWarning, check_mesh, compute_eigenbasis, orient_faces, repair_mesh
from hksmooth.errors import DomainError


def _strip(n=4):
    """Flat rectangle strip, ``(vertices, faces)``, 2 (n+1) vertices."""
    x = np.arange(n + 1.0)
    v = np.column_stack([np.concatenate([x, x]), np.repeat([0.0, 1.0], n + 1), np.zeros(2 * n + 2)])
    f = []
    for i in range(n):
        a, b, c, d = i, i + 1, n + 1 + i, n + 2 + i
        f += [[a, b, d], [a, d, c]]
    return v, np.array(f)


# ------------------------------------------------------------ valid meshes
def test_report_of_a_closed_sphere_and_an_open_strip(icosphere):
    v, f = icosphere(1.0, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = check_mesh(v, f)
    assert (r.n_vertices, r.n_faces, r.n_components) == (162, 320, 1)
    assert r.closed and r.euler_characteristic == 2 and r.orientable and r.n_misoriented_faces == 0
    r = check_mesh(*_strip(4))
    assert r.n_boundary_edges == 10 and r.euler_characteristic == 1 and not r.closed


def test_several_components_are_allowed_and_reported(icosphere, caplog):
    v, f = icosphere(1.0, 1)
    vv, ff = np.vstack([v, v + 3.0]), np.vstack([f, f + len(v)])
    with caplog.at_level("INFO", logger="hksmooth"):
        r = check_mesh(vv, ff)
    assert r.n_components == 2 and r.euler_characteristic == 4
    assert "2 connected components" in caplog.text
    assert Domain.from_mesh(vv, ff).n_components == 2


def test_inconsistent_orientation_is_a_warning_with_count_and_first_face(icosphere):
    v, f = icosphere(1.0, 2)
    g = f.copy()
    g[[7, 30]] = g[[7, 30], ::-1]
    with pytest.warns(MeshWarning, match=r"2 faces are oriented opposite .*first: face 7"):
        r = check_mesh(v, g)
    assert r.n_misoriented_faces == 2 and r.first_misoriented_face == 7
    np.testing.assert_array_equal(orient_faces(v, g), f)
    # the operators do not depend on orientation
    with pytest.warns(MeshWarning):
        C = Domain.from_mesh(v, g).operators().stiffness
    assert abs(C - Domain.from_mesh(v, f).operators().stiffness).max() < 1e-14


def test_a_moebius_strip_is_non_orientable_but_usable():
    n = 24
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rows = []
    for s in (-0.3, 0.3):
        r = 1 + s * np.cos(t / 2)
        rows.append(np.column_stack([r * np.cos(t), r * np.sin(t), s * np.sin(t / 2)]))
    v = np.vstack(rows)
    f = []
    for i in range(n):
        j = i + 1
        if j < n:
            a, b, c, d = i, j, i + n, j + n
        else:  # the half twist swaps the two sides
            a, b, c, d = i, n, i + n, 0
        f += [[a, b, d], [a, d, c]]
    with pytest.warns(MeshWarning, match="non-orientable"):
        r = check_mesh(v, np.array(f))
    assert not r.orientable and r.euler_characteristic == 0 and r.n_boundary_edges == 2 * n


# ------------------------------------------------------------------ errors
def test_nan_coordinates_name_the_vertex(icosphere):
    v, f = icosphere(1.0, 1)
    v = v.copy()
    v[[9, 20]] = np.nan
    with pytest.raises(MeshError, match=r"NaN or Inf \(first at vertex 9\)"):
        check_mesh(v, f)


def test_faces_that_repeat_a_vertex(icosphere):
    v, f = icosphere(1.0, 1)
    g = np.vstack([f, [[3, 3, 4]], [[5, 6, 6]]])
    with pytest.raises(MeshError, match=r"2 faces repeat a vertex \(first: face 80\).*--repair"):
        check_mesh(v, g)


def test_zero_area_faces():
    v, f = _strip(3)
    v = np.vstack([v, [[0.5, 0.0, 0.0]]])  # collinear with vertices 0 and 1
    g = np.vstack([f, [[0, 8, 1]]])
    with pytest.raises(MeshError, match=r"1 faces have zero area \(first: face 6\)"):
        check_mesh(v, g)


def test_duplicate_faces_in_any_order(icosphere):
    v, f = icosphere(1.0, 1)
    g = np.vstack([f, f[11][[2, 0, 1]], f[12][::-1]])
    with pytest.raises(MeshError, match=r"2 duplicate faces \(first: face 80"):
        check_mesh(v, g)


def test_non_manifold_edge_names_edge_and_faces():
    # three triangles on the edge (0, 1): a "book" of three pages
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1.0]])
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(MeshError, match=r"1 non-manifold edges .*first: edge \(0, 1\) in faces \[0, 1, 2\]"):
        check_mesh(v, f)
    with pytest.raises(DomainError):  # Domain.from_mesh refuses it too
        Domain.from_mesh(v, f)


def test_non_manifold_vertex_bow_tie():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [-1, 0, 0], [-1, -1, 0.0]])
    f = np.array([[0, 1, 2], [0, 3, 4]])
    with pytest.raises(MeshError, match=r"1 non-manifold vertices .*first: vertex 0, 2 sheets"):
        check_mesh(v, f)


def test_two_spheres_touching_at_one_vertex_is_non_manifold(icosphere):
    v, f = icosphere(1.0, 1)
    shift = 2 * v[0]
    v2 = np.vstack([v, -v[1:] + shift])  # point reflection through v[0] maps v[0] to itself
    idx = np.concatenate([[0], np.arange(len(v), 2 * len(v) - 1)])
    f2 = idx[f]
    with pytest.raises(MeshError, match=r"first: vertex 0"):
        check_mesh(v2, np.vstack([f, f2]))


def test_unreferenced_vertices(icosphere):
    v, f = icosphere(1.0, 1)
    v2 = np.vstack([v[:10], [[5.0, 5, 5]], v[10:], [[6.0, 6, 6]]])
    f2 = np.where(f >= 10, f + 1, f)
    with pytest.raises(MeshError, match=r"2 vertices are not referenced by any face \(first: vertex 10\)"):
        check_mesh(v2, f2)
    with pytest.raises(DomainError, match="not referenced"):
        Domain.from_mesh(v2, f2)


@pytest.mark.parametrize(
    "vertices, faces, message",
    [
        (np.zeros((4, 2, 2)), np.array([[0, 1, 2]]), "vertices must have shape"),
        (np.eye(3), np.array([[0, 1]]), "faces must have shape"),
        (np.eye(3), np.array([[0, 1, 3]]), "face indices must lie"),
        (np.eye(3), np.array([[0, 1, 1.5]]), "integer"),
    ],
)
def test_bad_arrays(vertices, faces, message):
    with pytest.raises(MeshError, match=message):
        check_mesh(vertices, faces)


# ------------------------------------------------------------------ repair
def test_repair_removes_what_it_promises_and_remaps_data(icosphere):
    v, f = icosphere(1.0, 2)
    n = len(v)
    # unreferenced vertices at 5 and at the end, a repeated-vertex face, a zero-area face, a duplicate
    v_bad = np.vstack([v[:5], [[9.0, 9, 9]], v[5:], [[8.0, 8, 8]]])
    f_ok = np.where(f >= 5, f + 1, f)
    collinear = np.vstack([v_bad, 0.5 * (v_bad[0] + v_bad[1])])
    f_bad = np.vstack([f_ok, [[0, 0, 1]], [[0, len(v_bad), 1]], f_ok[3][::-1]])
    with pytest.raises(MeshError):
        check_mesh(collinear, f_bad)
    fix = repair_mesh(collinear, f_bad)
    assert (fix.n_removed_unreferenced, fix.n_removed_degenerate, fix.n_removed_duplicate) == (3, 2, 1)
    assert fix.vertices.shape == (n, 3) and fix.faces.shape == f.shape
    np.testing.assert_array_equal(fix.vertices, v)
    np.testing.assert_array_equal(fix.faces, f)
    check_mesh(fix.vertices, fix.faces)
    data = np.arange(len(collinear), dtype=float)
    kept = fix.remap(data)
    np.testing.assert_array_equal(kept, data[fix.kept_vertices])
    back = fix.unmap(kept)
    assert np.isnan(back[[5, n + 1, n + 2]]).all()
    np.testing.assert_array_equal(back[fix.kept_vertices], kept)
    with pytest.raises(MeshError, match="rows"):
        fix.remap(data[:-1])


def test_repair_leaves_a_clean_mesh_alone(icosphere):
    v, f = icosphere(1.0, 1)
    fix = repair_mesh(v, f)
    assert not fix.changed
    np.testing.assert_array_equal(fix.faces, f)


def test_repair_does_not_hide_non_manifold_edges():
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 1.0], [7.0, 7, 7]])
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    fix = repair_mesh(v, f)
    assert fix.n_removed_unreferenced == 1
    with pytest.raises(MeshError, match="non-manifold edges"):
        check_mesh(fix.vertices, fix.faces)


# ------------------------------------------------------- robust operators
def _heat(C, masses, t):
    """``expm(-t M^-1 C)`` with a lumped mass, via the symmetric form."""
    s = 1.0 / np.sqrt(masses)
    S = (s[:, None] * C.toarray()) * s[None, :]
    lam, Q = la.eigh(0.5 * (S + S.T))
    lam = np.maximum(lam, 0.0)
    return (s[:, None] * Q) @ (np.exp(-t * lam)[:, None] * Q.T) / s[None, :]


def test_robust_restores_the_maximum_principle_on_an_obtuse_mesh(obtuse_mesh):
    v, f = obtuse_mesh
    cot = Domain.from_mesh(v, f, laplacian="cotan")
    rob = Domain.from_mesh(v, f, laplacian="robust")
    assert rob.laplacian == "robust" and cot.laplacian == "cotan"
    Cc = cot.operators().stiffness
    Cr = rob.operators().stiffness
    offc = Cc - sp.diags(Cc.diagonal())
    offr = Cr - sp.diags(Cr.diagonal())
    assert offc.max() > 0.5  # strongly negative cotan weights
    assert offr.max() <= 1e-12  # intrinsic Delaunay: non-negative weights
    # same surface: same total area, constants in the kernel, PSD
    np.testing.assert_allclose(rob.measure, cot.measure, rtol=1e-9)
    assert abs(Cr @ np.ones(rob.n_points)).max() < 1e-10
    assert la.eigvalsh(Cr.toarray()).min() > -1e-10
    # the robust mass is the lumped diagonal, whichever is asked for
    np.testing.assert_allclose(rob.operators(lumped=False).mass.toarray(), np.diag(rob.point_masses))
    assert compute_eigenbasis(rob, 5).lumped

    worst_cot, worst_rob = 0.0, 0.0
    for t in (1e-4, 1e-3, 1e-2, 0.1):
        Kc = _heat(Cc, cot.point_masses, t)
        Kr = _heat(Cr, rob.point_masses, t)
        # data in [0, 1]: the indicator of each vertex in turn (columns of K)
        worst_cot = min(worst_cot, Kc.min())
        worst_rob = min(worst_rob, Kr.min())
        assert Kr.min() >= -1e-12  # positivity, hence max principle: K 1 = 1 and K >= 0
        np.testing.assert_allclose(Kr.sum(axis=1), 1.0, atol=1e-10)
    assert worst_cot < -0.05  # cotan heat flow creates negative values (undershoot)
    assert worst_rob >= -1e-12


def test_robust_equals_cotan_on_a_delaunay_mesh(icosphere):
    v, f = icosphere(1.0, 2)  # icosphere triangles are acute: already Delaunay
    rob = Domain.from_mesh(v, f, laplacian="robust")
    cot = Domain.from_mesh(v, f, laplacian="cotan")
    Cr, Cc = rob.operators().stiffness, cot.operators().stiffness
    assert abs(Cr - Cc).max() < 1e-3 * abs(Cc).max()  # mollification changes lengths by ~1e-5
    lr = compute_eigenbasis(rob, 9).eigenvalues
    lc = compute_eigenbasis(cot, 9, lumped=True).eigenvalues
    np.testing.assert_allclose(lr[1:], lc[1:], rtol=1e-3)


def test_unknown_laplacian_is_refused(icosphere):
    with pytest.raises(DomainError, match="laplacian must be"):
        Domain.from_mesh(*icosphere(1.0, 1), laplacian="fem")
