"""``SurfaceDomain.submesh``: the surface on a subset of its vertices.

Reference: the hemisphere of the unit sphere has Dirichlet eigenvalues
``l (l + 1)`` for ``l + m`` odd (2; 6, 6; 12, 12, 12) and Neumann eigenvalues
for ``l + m`` even (0; 2, 2; 6, 6, 6).  On the upper half of a 64 x 33 UV
sphere (its equator is a ring of vertices) the P1 eigenvalues are within 1.2%
(measured, consistent mass); the test allows 2%.
"""

from __future__ import annotations

import numpy as np
import pytest

from hksmooth import Domain, compute_eigenbasis
from hksmooth import MeshError
from hksmooth.errors import DomainError, InputDataError


@pytest.fixture(scope="module")
def uv_sphere():
    import pyvista

    s = pyvista.Sphere(radius=1.0, theta_resolution=64, phi_resolution=33)
    return np.asarray(s.points, dtype=float), np.asarray(s.regular_faces, dtype=np.int64)


def test_hemisphere_has_the_analytic_dirichlet_and_neumann_spectrum(uv_sphere):
    v, f = uv_sphere
    dom = Domain.from_mesh(v, f)
    upper = v[:, 2] > -1e-12
    sub, index = dom.submesh(upper)
    assert sub.has_boundary and int(sub.boundary.sum()) == int(np.sum(np.abs(v[:, 2]) < 1e-12))
    assert sub.measure == pytest.approx(dom.measure / 2, rel=1e-12)   # the UV sphere is symmetric in z
    dirichlet = compute_eigenbasis(sub, 6, bc="dirichlet").eigenvalues[:6]
    neumann = compute_eigenbasis(sub, 6, bc="neumann").eigenvalues[:6]
    np.testing.assert_allclose(dirichlet, [2, 6, 6, 12, 12, 12], rtol=0.02)
    np.testing.assert_allclose(neumann[1:], [2, 2, 6, 6, 6], rtol=0.02)
    assert neumann[0] == 0.0


def test_index_map_faces_and_straddling_faces(icosphere):
    v, f = icosphere(1.0, 3)
    dom = Domain.from_mesh(v, f)
    mask = v[:, 0] > 0.2
    sub, index = dom.submesh(mask)
    # vertices and faces are those of the parent, renumbered
    np.testing.assert_array_equal(sub.points, v[index])
    assert np.all(np.diff(index) > 0) and mask[index].all()
    parent_faces = {tuple(sorted(t)) for t in f.tolist()}
    mapped = {tuple(sorted(t)) for t in index[sub.faces].tolist()}
    assert mapped <= parent_faces
    # exactly the faces with all three vertices in the mask; the straddling ones are gone
    inside = mask[f].all(axis=1)
    assert len(sub.faces) == int(inside.sum()) and 0 < int((mask[f].any(axis=1) & ~inside).sum())
    # the cut is the sub-mesh's boundary: each boundary vertex had a neighbour outside the mask
    outside_neighbour = np.zeros(len(v), dtype=bool)
    straddle = f[mask[f].any(axis=1) & ~inside]
    outside_neighbour[straddle.ravel()] = True
    assert np.all(outside_neighbour[index[sub.boundary]])
    # integer indices give the same sub-mesh; values restrict and extend with index
    sub2, index2 = dom.submesh(np.flatnonzero(mask))
    np.testing.assert_array_equal(index2, index)
    np.testing.assert_array_equal(sub2.faces, sub.faces)
    full = np.zeros(len(v))
    full[index] = sub.points[:, 0]
    np.testing.assert_array_equal(full[mask & np.isin(np.arange(len(v)), index)], v[index, 0])


def test_submesh_keeps_the_operator_kind_and_h(icosphere):
    v, f = icosphere(1.0, 3)
    dom = Domain.from_mesh(v, f, laplacian="belkin", h=0.03)
    sub, index = dom.submesh(v[:, 2] > 0.0)
    assert sub.laplacian == "belkin" and sub.h == 0.03
    # interior weights between kept vertices are the parent's
    C, S = dom.stiffness(), sub.stiffness()
    a, b = index[0], index[1]
    assert S[0, 1] == pytest.approx(C[a, b], rel=1e-12)
    rob, _ = Domain.from_mesh(v, f, laplacian="robust").submesh(v[:, 2] > 0.0)
    assert rob.laplacian == "robust" and rob.h is None


def test_bad_masks_are_refused(icosphere):
    v, f = icosphere(1.0, 2)
    dom = Domain.from_mesh(v, f)
    with pytest.raises(InputDataError, match="shape"):
        dom.submesh(np.ones(len(v) - 1, dtype=bool))
    with pytest.raises(InputDataError, match="lie in"):
        dom.submesh([0, len(v)])
    with pytest.raises(InputDataError, match="boolean mask or integer"):
        dom.submesh(np.full(len(v), 0.5))
    with pytest.raises(DomainError, match="no face"):
        dom.submesh(np.arange(len(v)) < 2)
    # two faces meeting only at a vertex: a bow tie is not a manifold
    for t1 in f:
        for t2 in f:
            if len(set(t1) & set(t2)) != 1:
                continue
            bowtie = np.zeros(len(v), dtype=bool)
            bowtie[np.concatenate([t1, t2])] = True
            if bowtie[f].all(axis=1).sum() == 2:
                with pytest.raises(MeshError, match="non-manifold"):
                    dom.submesh(bowtie)
                return
    pytest.fail("no bow tie found")  # pragma: no cover
