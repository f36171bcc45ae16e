"""P1 finite-element operators on triangle surfaces (vectorised).

* Stiffness: the cotangent formula, ``C_ij = -(cot a_ij + cot b_ij) / 2`` for
  an edge ``ij`` with opposite angles ``a_ij, b_ij``; ``C_ii = -sum_j C_ij``.
  Symmetric positive semi-definite, constants in its kernel.
* Consistent mass: ``area / 12 * [[2, 1, 1], [1, 2, 1], [1, 1, 2]]`` per face.
* Lumped mass: a third of each face's area to each of its vertices.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import DomainError
from ..validation import check_coordinate_range

__all__ = [
    "validate_triangles",
    "degenerate_faces",
    "face_areas",
    "mean_edge_length",
    "cotangents",
    "element_spectral_bound",
    "cotan_stiffness",
    "consistent_mass",
    "lumped_mass",
    "boundary_vertices",
    "edge_table",
    "edge_adjacency",
]


def validate_triangles(vertices, faces, *, allow_degenerate=False):
    """Check array shapes and values of a triangle mesh.

    Returns float64 vertices ``(n, 3)`` (2D input is padded with ``z = 0``) and
    int64 faces ``(m, 3)``.  With ``allow_degenerate`` the faces that repeat a
    vertex or have zero area (see :func:`degenerate_faces`) are not refused.
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] not in (2, 3):
        raise DomainError(f"vertices must have shape (n, 3) or (n, 2), got {v.shape}")
    if v.shape[1] == 2:
        v = np.column_stack([v, np.zeros(len(v))])
    if f.ndim != 2 or f.shape[1] != 3:
        raise DomainError(f"faces must have shape (m, 3), got {f.shape}")
    if f.size == 0:
        raise DomainError("the mesh has no faces")
    if not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.mod(f, 1) == 0):
            raise DomainError("faces must hold integer vertex indices")
    f = f.astype(np.int64)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v).all(axis=1))[0])
        raise DomainError(f"vertex coordinates contain NaN or Inf (first at vertex {bad})")
    check_coordinate_range(v)
    if f.min() < 0 or f.max() >= len(v):
        raise DomainError(f"face indices must lie in [0, {len(v) - 1}], got [{f.min()}, {f.max()}]")
    if allow_degenerate:
        return v, f
    degenerate, tiny = degenerate_faces(v, f)
    if degenerate.any():
        raise DomainError(
            f"{int(degenerate.sum())} faces repeat a vertex (first: face {int(np.flatnonzero(degenerate)[0])})"
        )
    if tiny.any():
        raise DomainError(
            f"{int(tiny.sum())} faces have zero area (first: face {int(np.flatnonzero(tiny)[0])})"
        )
    return v, f


def degenerate_faces(vertices, faces):
    """Faces that repeat a vertex, and faces of zero area.

    Returns
    -------
    repeated : ndarray of bool, shape (m,)
        The face lists one vertex twice.
    zero_area : ndarray of bool, shape (m,)
        Area at most ``1e-14`` times the largest face area (``repeated``
        faces included).
    """
    f = faces
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    areas = face_areas(vertices, f)
    zero_area = areas <= 1e-14 * max(areas.max(), 1e-300)
    return repeated, zero_area


def face_areas(vertices, faces):
    """Area of every triangle, shape ``(m,)``."""
    e1 = vertices[faces[:, 1]] - vertices[faces[:, 0]]
    e2 = vertices[faces[:, 2]] - vertices[faces[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def mean_edge_length(vertices, faces) -> float:
    """Mean length of the (undirected) edges of a triangle mesh (length units)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return float(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1).mean())


def cotangents(vertices, faces):
    """Cotangent of the angle at each corner, shape ``(m, 3)``."""
    cots = np.empty((len(faces), 3))
    for k in range(3):
        a = vertices[faces[:, k]]
        b = vertices[faces[:, (k + 1) % 3]]
        c = vertices[faces[:, (k + 2) % 3]]
        u, w = b - a, c - a
        cots[:, k] = np.einsum("ij,ij->i", u, w) / np.linalg.norm(np.cross(u, w), axis=1)
    return cots


def element_spectral_bound(vertices, faces) -> float:
    """``max_e lambda_max(C_e, D_e)``: a bound on the spectrum of ``D^-1 C`` (lumped mass ``D``).

    With ``C = sum_e C_e`` and ``D = sum_e D_e`` (``D_e`` a third of the area
    at each corner), ``x' C x <= max_e lambda_e x' D x`` for every ``x``: a
    rigorous bound on the spectrum of the cotan pencil, also after Dirichlet
    elimination, usually tighter than Gershgorin.  For a triangle with edge
    weights ``w_k = cot(angle_k) / 2`` the nonzero eigenvalues of ``C_e``
    solve ``l^2 - 2 s l + 3 p = 0`` with ``s = sum w``, ``p = sum w_i w_j``.
    Returns ``inf`` when an angle or area is not finite and positive.
    """
    w = 0.5 * cotangents(vertices, faces)
    areas = face_areas(vertices, faces)
    if not (np.all(np.isfinite(w)) and np.all(areas > 0)):
        return float("inf")
    s = w.sum(axis=1)
    p = w[:, 0] * w[:, 1] + w[:, 1] * w[:, 2] + w[:, 0] * w[:, 2]
    lam_e = s + np.sqrt(np.maximum(s * s - 3.0 * p, 0.0))
    return float(np.max(3.0 * lam_e / areas))


def cotan_stiffness(vertices, faces):
    """Cotangent stiffness matrix, ``(n, n)`` CSR, symmetric PSD for Delaunay meshes."""
    n = len(vertices)
    cots = cotangents(vertices, faces)
    rows, cols, vals = [], [], []
    for k in range(3):
        i = faces[:, (k + 1) % 3]
        j = faces[:, (k + 2) % 3]
        w = 0.5 * cots[:, k]  # angle at corner k is opposite edge (i, j)
        rows += [i, j]
        cols += [j, i]
        vals += [-w, -w]
    rows = np.concatenate(rows)
    cols = np.concatenate(cols)
    vals = np.concatenate(vals)
    off = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    diag = -np.asarray(off.sum(axis=1)).ravel()
    return (off + sp.diags(diag)).tocsr()


def consistent_mass(vertices, faces):
    """Consistent P1 mass matrix, ``(n, n)`` CSR, symmetric positive definite."""
    n = len(vertices)
    areas = face_areas(vertices, faces)
    rows, cols, vals = [], [], []
    for a in range(3):
        for b in range(3):
            rows.append(faces[:, a])
            cols.append(faces[:, b])
            vals.append(areas * (2.0 if a == b else 1.0) / 12.0)
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )


def lumped_mass(vertices, faces):
    """Lumped (barycentric) vertex areas, shape ``(n,)``."""
    areas = face_areas(vertices, faces)
    return np.bincount(faces.ravel(), weights=np.repeat(areas / 3.0, 3), minlength=len(vertices))


def edge_table(faces, n_vertices):
    """Half-edges of every face and their undirected edge ids.

    Returns ``start, end`` (3m,) vertex indices of half-edge ``3 f + k`` (from
    corner ``k`` to corner ``k + 1`` of face ``f``), ``edge_id`` (3m,) into the
    sorted unique undirected edges, ``counts`` (E,) faces per edge, and
    ``keys`` (E,) the edges as ``lo * n_vertices + hi``: one int64 per edge, so
    that ``np.unique`` sorts integers (the row-wise ``np.unique(axis=0)`` took
    1.0 s on 163,842 vertices, this 0.1 s).
    """
    faces = np.asarray(faces)
    start = faces.ravel()
    end = np.roll(faces, -1, axis=1).ravel()
    lo = np.minimum(start, end).astype(np.int64)
    hi = np.maximum(start, end)
    uniq, edge_id, counts = np.unique(lo * np.int64(n_vertices) + hi, return_inverse=True, return_counts=True)
    return start, end, edge_id, counts, uniq


def boundary_vertices(n_vertices, faces):
    """Vertices on a boundary edge (an edge used by exactly one face), ``(n,)`` bool."""
    _, _, _, counts, keys = edge_table(faces, n_vertices)
    single = keys[counts == 1]
    on_boundary = np.zeros(n_vertices, dtype=bool)
    on_boundary[single // n_vertices] = True
    on_boundary[single % n_vertices] = True
    return on_boundary


def edge_adjacency(n_vertices, faces):
    """Sparse pattern of the mesh edges, ``(n, n)`` CSR (nonzero where two vertices share an edge)."""
    f = faces
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    return sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n_vertices, n_vertices)).tocsr()

