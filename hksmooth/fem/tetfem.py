"""P1 finite-element operators on tetrahedral meshes (vectorised).

For a tetrahedron with vertices ``0..3`` let ``N_a`` be the outward
area-vector of the face opposite vertex ``a`` (area times unit normal) and
``V`` its volume.  The barycentric gradients are ``grad lambda_a = -N_a / (3 V)``.

* Stiffness: the cotangent formula for tets.  An edge ``ij`` of a tet gets
  ``C_ij = -(1/6) l_kl cot theta_kl``, where ``kl`` is the opposite edge,
  ``l_kl`` its length and ``theta_kl`` the dihedral angle of the tet at
  ``kl``; ``C_ii = -sum_j C_ij``.  This equals ``V grad lambda_i . grad lambda_j``
  (the usual P1 element matrix), is symmetric positive semi-definite, and has
  the constants in its kernel.  Off-diagonal entries are non-positive (the
  weights non-negative) exactly when no dihedral angle is obtuse -- true for
  the Kuhn (Freudenthal) subdivision of a box (:func:`box_tets`), not for
  general unstructured meshes.
* Consistent mass: ``V / 20 * (1 + delta_ab)`` per tet.
* Lumped mass: a quarter of each tet's volume to each of its vertices.

Tets must be positively oriented (``det[x1 - x0, x2 - x0, x3 - x0] > 0``);
:func:`orient_tets` fixes the orientation and :func:`validate_tets` rejects
inverted or zero-volume tets.  Points are rows: ``vertices (n, 3)``,
``tets (m, 4)``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import DomainError
from ..validation import check_coordinate_range

__all__ = [
    "TetQuality",
    "validate_tets",
    "signed_volumes",
    "orient_tets",
    "tet_quality",
    "dihedral_angles",
    "cotan_stiffness",
    "gradient_stiffness",
    "consistent_mass",
    "lumped_mass",
    "boundary_faces",
    "boundary_vertices",
    "box_tets",
]

#: the six edges of a tet as vertex pairs, and the opposite edge of each
EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
OPPOSITE = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]])

#: relative volume below which a tet counts as degenerate
DEGENERATE_RTOL = 1e-12


@dataclass(frozen=True)
class TetQuality:
    """Quality figures of a tetrahedral mesh.

    Attributes
    ----------
    n_vertices, n_tets : int
    volume : float
        Total volume (length^3).
    min_volume : float
        Smallest signed tet volume (length^3); positive for a valid mesh.
    min_dihedral_deg, max_dihedral_deg : float
        Extreme dihedral angles in degrees.
    n_obtuse_dihedral : int
        Dihedral angles above 90 degrees: each gives a negative cotan weight
        contribution, so the maximum principle can fail.
    n_negative_weights : int
        Edges whose assembled cotan weight ``-C_ij`` is negative.
    """

    n_vertices: int
    n_tets: int
    volume: float
    min_volume: float
    min_dihedral_deg: float
    max_dihedral_deg: float
    n_obtuse_dihedral: int
    n_negative_weights: int

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def signed_volumes(vertices, tets) -> np.ndarray:
    """Signed volume of every tet, ``(m,)`` (positive when positively oriented)."""
    v = vertices
    a = v[tets[:, 1]] - v[tets[:, 0]]
    b = v[tets[:, 2]] - v[tets[:, 0]]
    c = v[tets[:, 3]] - v[tets[:, 0]]
    return np.einsum("ij,ij->i", np.cross(a, b), c) / 6.0


def orient_tets(vertices, tets) -> np.ndarray:
    """Tets with columns 2 and 3 swapped where the signed volume is negative.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
    tets : ndarray of int, shape (m, 4)

    Returns
    -------
    ndarray of int64, shape (m, 4)
        A new array; every non-degenerate tet is positively oriented.
    """
    t = np.array(tets, dtype=np.int64, copy=True)
    neg = signed_volumes(vertices, t) < 0
    t[neg, 2], t[neg, 3] = t[neg, 3].copy(), t[neg, 2].copy()
    return t


def validate_tets(vertices, tets, *, orient: bool = False):
    """Check a tet mesh and return float64 ``vertices (n, 3)`` and int64 ``tets (m, 4)``.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
    tets : array_like of int, shape (m, 4)
    orient : bool
        Re-orient negatively oriented tets instead of rejecting them.

    Raises
    ------
    DomainError
        Bad shapes, non-finite coordinates, indices out of range, repeated
        vertices, unreferenced vertices, inverted or zero-volume tets.
    """
    v = np.asarray(vertices, dtype=float)
    t = np.asarray(tets)
    if v.ndim != 2 or v.shape[1] != 3:
        raise DomainError(f"vertices must have shape (n, 3), got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 4:
        raise DomainError(f"tets must have shape (m, 4), got {t.shape}")
    if t.size == 0:
        raise DomainError("the mesh has no tetrahedra")
    if not np.issubdtype(t.dtype, np.integer):
        if not np.all(np.mod(t, 1) == 0):
            raise DomainError("tets must hold integer vertex indices")
    t = t.astype(np.int64)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise DomainError(f"vertex coordinates contain NaN or Inf (first at vertex {bad})")
    check_coordinate_range(v, "tet mesh")
    if t.min() < 0 or t.max() >= len(v):
        raise DomainError(f"tet indices must lie in [0, {len(v) - 1}], got [{t.min()}, {t.max()}]")
    s = np.sort(t, axis=1)
    repeated = np.any(s[:, 1:] == s[:, :-1], axis=1)
    if repeated.any():
        raise DomainError(
            f"{int(repeated.sum())} tets repeat a vertex (first: tet {int(np.flatnonzero(repeated)[0])})"
        )
    used = np.zeros(len(v), dtype=bool)
    used[t.ravel()] = True
    if not used.all():
        raise DomainError(
            f"{int((~used).sum())} vertices are not referenced by any tet "
            f"(first: vertex {int(np.flatnonzero(~used)[0])}); remove them"
        )
    if orient:
        t = orient_tets(v, t)
    vol = signed_volumes(v, t)
    scale = max(float(np.abs(vol).max()), 1e-300)
    tiny = np.abs(vol) <= DEGENERATE_RTOL * scale
    if tiny.any():
        raise DomainError(
            f"{int(tiny.sum())} tets have zero volume (first: tet {int(np.flatnonzero(tiny)[0])}); "
            "the mesh is degenerate"
        )
    if np.any(vol < 0):
        neg = vol < 0
        raise DomainError(
            f"{int(neg.sum())} tets are inverted (negative volume; first: tet "
            f"{int(np.flatnonzero(neg)[0])}); orient them (hksmooth.fem.tetfem.orient_tets)"
        )
    return v, t


def _face_normals(vertices, tets):
    """Outward area-vectors ``N_a`` of the faces opposite each vertex, ``(m, 4, 3)``.

    For a positively oriented tet ``N_a = -3 V grad lambda_a``.
    """
    x = vertices[tets]  # (m, 4, 3)
    e1 = x[:, 1] - x[:, 0]
    e2 = x[:, 2] - x[:, 0]
    e3 = x[:, 3] - x[:, 0]
    vol6 = np.einsum("ij,ij->i", np.cross(e1, e2), e3)  # 6 V
    # grad lambda_1..3 are the rows of inv([e1 e2 e3]^T)^T: cross products / 6V
    g1 = np.cross(e2, e3) / vol6[:, None]
    g2 = np.cross(e3, e1) / vol6[:, None]
    g3 = np.cross(e1, e2) / vol6[:, None]
    g0 = -(g1 + g2 + g3)
    grads = np.stack([g0, g1, g2, g3], axis=1)  # (m, 4, 3)
    vol = vol6 / 6.0
    return -3.0 * vol[:, None, None] * grads, vol


def dihedral_angles(vertices, tets) -> np.ndarray:
    """Dihedral angle at each of the six edges ``EDGES`` of every tet, radians, ``(m, 6)``.

    The angle at edge ``ij`` is between the two faces that contain it, i.e. the
    faces opposite the two other vertices ``k, l``.
    """
    N, _ = _face_normals(vertices, tets)
    n = N / np.linalg.norm(N, axis=2, keepdims=True)
    a, b = OPPOSITE[:, 0], OPPOSITE[:, 1]  # faces opposite k and l contain edge ij
    cos = -np.einsum("mej,mej->me", n[:, a], n[:, b])
    return np.arccos(np.clip(cos, -1.0, 1.0))


def _cotan_weights(vertices, tets):
    """Per-tet weights ``w_ij = (1/6) l_kl cot theta_kl`` at the six edges, ``(m, 6)``."""
    N, _ = _face_normals(vertices, tets)
    area = np.linalg.norm(N, axis=2)
    n = N / area[:, :, None]
    i, j = EDGES[:, 0], EDGES[:, 1]
    k, l = OPPOSITE[:, 0], OPPOSITE[:, 1]
    # dihedral angle at the opposite edge kl: between the faces opposite i and j
    cos = -np.einsum("mej,mej->me", n[:, i], n[:, j])
    sin = np.linalg.norm(np.cross(n[:, i], n[:, j]), axis=2)
    x = vertices[tets]
    length = np.linalg.norm(x[:, l] - x[:, k], axis=2)
    return length * cos / sin / 6.0


def _assemble_edges(n, tets, weights):
    """Symmetric Laplacian-type matrix from per-tet edge weights ``(m, 6)``."""
    i = tets[:, EDGES[:, 0]].ravel()
    j = tets[:, EDGES[:, 1]].ravel()
    w = weights.ravel()
    off = sp.coo_matrix((np.concatenate([-w, -w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n)).tocsr()
    off.sum_duplicates()
    diag = -np.asarray(off.sum(axis=1)).ravel()
    return (off + sp.diags(diag)).tocsr()


def cotan_stiffness(vertices, tets) -> sp.csr_matrix:
    """P1 stiffness by the cotangent formula for tets, ``(n, n)`` CSR.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
        Physical coordinates (length).
    tets : ndarray of int, shape (m, 4)
        Positively oriented tetrahedra.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (n, n)
        Symmetric positive semi-definite, units of length (``int grad u . grad v``).
    """
    return _assemble_edges(len(vertices), tets, _cotan_weights(vertices, tets))


def gradient_stiffness(vertices, tets) -> sp.csr_matrix:
    """P1 stiffness from barycentric gradients, ``sum V grad lambda_a . grad lambda_b``.

    The same matrix as :func:`cotan_stiffness` (an independent formula, used
    to check it).
    """
    N, vol = _face_normals(vertices, tets)
    G = N / (-3.0 * vol[:, None, None])
    K = vol[:, None, None] * np.einsum("mad,mbd->mab", G, G)
    n = len(vertices)
    rows = np.repeat(tets, 4, axis=1).ravel()
    cols = np.tile(tets, (1, 4)).ravel()
    return sp.csr_matrix((K.ravel(), (rows, cols)), shape=(n, n))


def consistent_mass(vertices, tets) -> sp.csr_matrix:
    """Consistent P1 mass, ``(n, n)`` CSR, SPD, units length^3."""
    n = len(vertices)
    vol = signed_volumes(vertices, tets)
    local = (np.ones((4, 4)) + np.eye(4)) / 20.0
    vals = vol[:, None, None] * local[None]
    rows = np.repeat(tets, 4, axis=1).ravel()
    cols = np.tile(tets, (1, 4)).ravel()
    return sp.csr_matrix((vals.ravel(), (rows, cols)), shape=(n, n))


def lumped_mass(vertices, tets) -> np.ndarray:
    """Lumped vertex volumes (a quarter of each tet), ``(n,)``, length^3."""
    vol = signed_volumes(vertices, tets)
    return np.bincount(tets.ravel(), weights=np.repeat(vol / 4.0, 4), minlength=len(vertices))


def boundary_faces(tets) -> np.ndarray:
    """Triangles used by exactly one tet, ``(b, 3)``, oriented outwards.

    Parameters
    ----------
    tets : ndarray of int, shape (m, 4)
        Positively oriented tets.
    """
    # faces opposite vertex 0..3 with outward orientation for a positive tet
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    faces = tets[:, local].reshape(-1, 3)
    srt = np.sort(faces, axis=1).astype(np.int64)
    n = int(srt.max()) + 1 if srt.size else 1
    if n < (1 << 21):
        # one int64 per face (n^3 < 2^63): np.unique of integers, several times faster than
        # the row-wise np.unique(axis=0)
        key = (srt[:, 0] * n + srt[:, 1]) * n + srt[:, 2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(srt, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inverse.ravel()] == 1]


def boundary_vertices(n_vertices: int, tets) -> np.ndarray:
    """Vertices on the boundary surface (a face used by one tet), ``(n,)`` bool."""
    out = np.zeros(n_vertices, dtype=bool)
    out[boundary_faces(tets).ravel()] = True
    return out


def tet_quality(vertices, tets, stiffness=None) -> TetQuality:
    """Volume, orientation and dihedral-angle figures of a tet mesh.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
    tets : ndarray of int, shape (m, 4)
    stiffness : scipy.sparse matrix, optional
        The cotan stiffness, to count negative weights (computed if absent).
    """
    vol = signed_volumes(vertices, tets)
    if np.any(vol <= 0):
        ang = np.zeros((len(tets), 6))
        ok = vol > 0
        if ok.any():
            ang[ok] = dihedral_angles(vertices, tets[ok])
    else:
        ang = dihedral_angles(vertices, tets)
    if stiffness is None:
        stiffness = cotan_stiffness(vertices, tets) if np.all(vol > 0) else None
    n_neg = 0
    if stiffness is not None:
        off = sp.triu(stiffness, k=1).tocoo()
        scale = max(float(np.abs(off.data).max()) if off.nnz else 0.0, 1e-300)
        n_neg = int(np.sum(off.data > 1e-12 * scale))
    deg = np.degrees(ang)
    return TetQuality(
        n_vertices=int(len(vertices)),
        n_tets=int(len(tets)),
        volume=float(vol.sum()),
        min_volume=float(vol.min()),
        min_dihedral_deg=float(deg.min()),
        max_dihedral_deg=float(deg.max()),
        n_obtuse_dihedral=int(np.sum(deg > 90.0 + 1e-9)),
        n_negative_weights=n_neg,
    )


def box_tets(shape, size=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0)):
    """Kuhn (Freudenthal) tetrahedralization of a box: 6 tets per cell.

    Every cell ``[0, 1]^3`` is split into the six tets ``x_pi(0) <= x_pi(1) <= x_pi(2)``
    (one per permutation ``pi``), all sharing the cell's main diagonal; the
    subdivision is conforming across cells, symmetric under permutations of
    the axes, and for cubic cells has dihedral angles of 45, 60 and 90 degrees
    only, so all cotan weights are non-negative.

    Parameters
    ----------
    shape : tuple of 3 int
        Cells per axis ``(nx, ny, nz)``.
    size : tuple of 3 float
        Side lengths of the box (length).
    origin : tuple of 3 float
        Lowest corner.

    Returns
    -------
    vertices : ndarray, shape ((nx+1)(ny+1)(nz+1), 3)
    tets : ndarray of int64, shape (6 nx ny nz, 4)
        Positively oriented.
    """
    nx, ny, nz = (int(s) for s in shape)
    if min(nx, ny, nz) < 1:
        raise DomainError(f"box_tets needs at least one cell per axis, got {shape}")
    axes = [origin[a] + np.linspace(0.0, size[a], n + 1) for a, n in enumerate((nx, ny, nz))]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    vertices = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    strides = np.array([(ny + 1) * (nz + 1), nz + 1, 1])
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    base = (np.column_stack([i.ravel(), j.ravel(), k.ravel()]) @ strides).astype(np.int64)
    tets = []
    for perm in itertools.permutations(range(3)):
        corner = np.zeros(3, dtype=np.int64)
        cols = [base.copy()]
        for axis in perm:
            corner[axis] += 1
            cols.append(base + int(corner @ strides))
        tets.append(np.column_stack(cols))
    tets = np.vstack(tets)
    return vertices, orient_tets(vertices, tets)
