"""The intrinsic Delaunay triangulation of a triangle mesh, and its cotan operators.

The surface is re-triangulated *intrinsically*: edges are flipped along the
surface (the geometry, and the vertex set, never change) until every edge is
Delaunay, ``cot alpha + cot beta >= 0`` for the two angles opposite it
(Bobenko and Springborn 2007; Fisher, Springborn, Schroeder and Bobenko 2006).
Every cotan weight is then non-negative, so the stiffness is an M-matrix; with
the lumped mass (a third of each intrinsic triangle's area at each corner) the
heat flow keeps positivity and the maximum principle on any mesh.

A mesh with boundary is first doubled into its *tufted cover* (Sharp and
Crane, "A Laplacian for nonmanifold triangle meshes", 2020): every face has a
mirror copy with the same vertices, glued to it along the boundary edges, so
that a boundary edge opposite an obtuse angle can be flipped too (in the cover
the flip makes a loop from the apex to itself, which carries no weight).  The
operators of the cover are halved.  This is the construction of the
``robust-laplacian`` package, with the same intrinsic mollification; on a
manifold mesh the two agree to rounding (``tests/test_intrinsic.py``).

Everything is vectorised: each round flips an independent set of the
non-Delaunay edges (no two share a face) with array operations, and the next
round tests only the edges of the faces that changed.  The triangulation is
a halfedge structure on arrays: halfedge ``3 f + c`` is the side of face
``f`` opposite its corner ``c``, from ``F[f, c+1]`` to ``F[f, c+2]``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import DomainError

__all__ = ["IntrinsicTriangulation", "intrinsic_delaunay", "intrinsic_operators", "intrinsic_delaunay_operators"]

logger = logging.getLogger(__name__)

#: an edge is flipped when ``cot alpha + cot beta`` is below minus this; weights within it of 0
#: are rounding of a co-circular quad and are set to 0
DELAUNAY_TOL = 1e-10
#: most flip rounds before giving up (meshes of 10^5 vertices need a few dozen)
MAX_ROUNDS = 10_000


@dataclass(frozen=True)
class IntrinsicTriangulation:
    """An intrinsic triangulation: faces (vertex triples) and the lengths of their sides.

    Attributes
    ----------
    faces : ndarray of int, shape (m, 3)
        Vertices of each intrinsic triangle (a vertex may repeat in a
        triangle of a tufted cover).
    lengths : ndarray, shape (m, 3)
        ``lengths[f, c]``: length of the side opposite corner ``c``.
    n_vertices : int
    sheets : int
        2 for the tufted cover of a mesh with boundary (operators are halved), else 1.
    flips : int
        Edges flipped to make it Delaunay.
    """

    faces: np.ndarray
    lengths: np.ndarray
    n_vertices: int
    sheets: int
    flips: int = 0

    @property
    def areas(self) -> np.ndarray:
        """Area of every intrinsic triangle, ``(m,)`` (Heron, in the stable ordering)."""
        return _areas(self.lengths)

    @property
    def cotangents(self) -> np.ndarray:
        """``cot`` of the angle at every corner, ``(m, 3)``."""
        return _cotangents(self.lengths, self.areas)


def _areas(L):
    s = np.sort(L, axis=1)[:, ::-1]  # a >= b >= c: Kahan's stable Heron formula
    a, b, c = s[:, 0], s[:, 1], s[:, 2]
    q = (a + (b + c)) * (c - (a - b)) * (c + (a - b)) * (a + (b - c))
    return 0.25 * np.sqrt(np.maximum(q, 0.0))


def _cotangents(L, areas):
    L2 = L * L
    num = L2[:, [1, 2, 0]] + L2[:, [2, 0, 1]] - L2  # b^2 + c^2 - a^2 at the corner opposite a
    return num / (4.0 * areas[:, None])


def _twins(faces, n_vertices):
    """Halfedge twins of a manifold, consistently oriented mesh, ``(3m,)``; -1 on the boundary."""
    m = len(faces)
    tail = faces[:, [1, 2, 0]].ravel()  # halfedge 3f + c runs F[f, c+1] -> F[f, c+2]
    head = faces[:, [2, 0, 1]].ravel()
    key = tail.astype(np.int64) * n_vertices + head
    rkey = head.astype(np.int64) * n_vertices + tail
    order = np.argsort(key, kind="stable")
    sk = key[order]
    if np.any(sk[1:] == sk[:-1]):
        raise DomainError("the mesh is not consistently oriented or not manifold: an edge is traversed twice "
                          "in the same direction")
    pos = np.searchsorted(sk, rkey)
    pos = np.minimum(pos, 3 * m - 1)
    found = sk[pos] == rkey
    twin = np.where(found, order[pos], -1)
    return twin


def _tufted(faces, lengths, twin):
    """The tufted cover: mirror faces glued to the originals along the boundary."""
    m = len(faces)
    # mirror face m + f: vertices reversed, (a, b, d) -> (a, d, b); its corner c' opposite the same side
    # as corner c of f: corner 0 -> 0, 1 -> 2, 2 -> 1
    mirror_corner = np.array([0, 2, 1])
    faces2 = np.concatenate([faces, faces[:, mirror_corner]])
    lengths2 = np.concatenate([lengths, lengths[:, mirror_corner]])
    h = np.arange(3 * m)
    f, c = np.divmod(h, 3)
    mirror_h = 3 * (m + f) + mirror_corner[c]
    twin2 = np.empty(6 * m, dtype=np.int64)
    inner = twin >= 0
    # original sheet: interior edges as they were, boundary edges glued to the mirror face
    twin2[:3 * m] = np.where(inner, twin, mirror_h)
    # mirror sheet: interior edges glued to the mirrors of the neighbours, boundary edges to the original
    tf, tc = np.divmod(np.where(inner, twin, 0), 3)
    twin2[mirror_h] = np.where(inner, 3 * (m + tf) + mirror_corner[tc], h)
    return faces2, lengths2, twin2


def _mollify(lengths, factor):
    """Lengthen every edge by the least ``eps`` that gives every corner a triangle-inequality margin of
    ``factor`` times the mean edge length (``robust-laplacian``'s intrinsic mollification; 0 for a
    mesh without near-degenerate triangles)."""
    if factor <= 0:
        return lengths
    delta = factor * float(lengths.mean())
    margin = lengths[:, [1, 2, 0]] + lengths[:, [2, 0, 1]] - lengths  # b + c - a at every corner
    eps = max(0.0, float(np.max(delta - margin)))
    return lengths + eps if eps > 0 else lengths


def intrinsic_delaunay(vertices, faces, *, mollify_factor: float = 1e-5, twins=None) -> IntrinsicTriangulation:
    """Flip the edges of a mesh intrinsically until every edge is Delaunay.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
    faces : ndarray of int, shape (m, 3)
        A manifold, consistently oriented mesh (:func:`hksmooth.orient_faces`).
    mollify_factor : float
        Intrinsic mollification, as a fraction of the mean edge length.
    twins : ndarray of int, shape (3m,), optional
        The halfedge twins of ``faces`` (-1 on the boundary), where known
        (:class:`hksmooth.domains.meshcheck.MeshTopology`); found from the
        faces otherwise.

    Returns
    -------
    IntrinsicTriangulation
    """
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces, dtype=np.int64)
    n = len(V)
    lengths = np.linalg.norm(V[F[:, [2, 0, 1]]] - V[F[:, [1, 2, 0]]], axis=2)  # side opposite corner c
    lengths = _mollify(lengths, mollify_factor)
    twin = _twins(F, n) if twins is None else np.array(twins, dtype=np.int64)
    sheets = 1
    if np.any(twin < 0):
        F, lengths, twin = _tufted(F, lengths, twin)
        sheets = 2
    F = F.copy()
    L = lengths.copy()
    m = len(F)
    rng = np.random.default_rng(0)  # priorities of the independent sets (any choice gives the same result)
    cand = np.arange(3 * m)
    mark = np.zeros(3 * m, dtype=bool)
    flips = 0
    for _ in range(MAX_ROUNDS):
        cand = cand[cand < twin[cand]]  # each edge once
        if cand.size == 0:
            break
        f, c = np.divmod(cand, 3)
        g, e = np.divmod(twin[cand], 3)
        s = _corner_cot(L, f, c) + _corner_cot(L, g, e)
        bad = s < -DELAUNAY_TOL
        if not bad.any():
            break
        h, f, c, g, e = cand[bad], f[bad], c[bad], g[bad], e[bad]
        # an independent set: an edge flips when its priority is the largest of the bad edges of both its faces
        prio = rng.random(h.size)
        best = np.full(m, -1.0)
        np.maximum.at(best, f, prio)
        np.maximum.at(best, g, prio)
        take = (best[f] == prio) & (best[g] == prio) & (f != g)
        h, f, c, g, e = h[take], f[take], c[take], g[take], e[take]
        _flip(F, L, twin, f, c, g, e)
        flips += h.size
        cand = np.concatenate([3 * f, 3 * f + 1, 3 * f + 2, 3 * g, 3 * g + 1, 3 * g + 2])
        mark[np.minimum(cand, twin[cand])] = True
        cand = np.flatnonzero(mark)
        mark[cand] = False
    else:  # pragma: no cover - flips terminate on any mesh (Bobenko and Springborn)
        raise DomainError(f"the intrinsic Delaunay flips did not finish in {MAX_ROUNDS} rounds")
    logger.debug("intrinsic Delaunay: %d flips, %d sheet(s)", flips, sheets)
    return IntrinsicTriangulation(faces=F, lengths=L, n_vertices=n, sheets=sheets, flips=flips)


def _corner_cot(L, f, c):
    a = L[f, c]
    b = L[f, (c + 1) % 3]
    d = L[f, (c + 2) % 3]
    area = _areas(np.column_stack([a, b, d]))
    return (b * b + d * d - a * a) / (4.0 * area)


def _flip(F, L, twin, f, c, g, e):
    """Flip the edges opposite corner ``c`` of ``f`` and corner ``e`` of ``g`` (disjoint faces), in place.

    Face ``f`` is ``(a, b, d)`` from corner ``c``, face ``g`` is ``(x, d, b)`` from corner ``e``; the
    new faces are ``(a, b, x)`` and ``(x, d, a)`` at the same corners, their sides opposite the
    unchanged corners ``c + 2`` and ``e + 2`` keep their slots, the new diagonal ``a - x`` is opposite
    ``c + 1`` and ``e + 1``.
    """
    c1, c2 = (c + 1) % 3, (c + 2) % 3
    e1, e2 = (e + 1) % 3, (e + 2) % 3
    a, b, d, x = F[f, c], F[f, c1], F[f, c2], F[g, e]
    l0, l1, l2 = L[f, c], L[f, c1], L[f, c2]  # |bd|, |da|, |ab|
    m1, m2 = L[g, e1], L[g, e2]  # |bx|, |xd|
    # unfold the quad: b at 0, d at (l0, 0), a above and x below the axis
    ax = (l2 * l2 + l0 * l0 - l1 * l1) / (2.0 * l0)
    xx = (m1 * m1 + l0 * l0 - m2 * m2) / (2.0 * l0)
    ay = 2.0 * _areas(np.column_stack([l0, l1, l2])) / l0
    xy = -2.0 * _areas(np.column_stack([l0, m1, m2])) / l0
    diag = np.hypot(ax - xx, ay - xy)
    # old halfedge -> new slot: t1 = (g, e1) -> (f, c); h1 = (f, c1) -> (g, e); h -> (f, c1); t -> (g, e1)
    hf = 3 * f
    hg = 3 * g
    old = np.concatenate([hg + e1, hf + c1, hf + c, hg + e])
    new = np.concatenate([hf + c, hg + e, hf + c1, hg + e1])
    pos = np.arange(twin.size)
    pos[old] = new
    # twin_new[pos[s]] = pos[twin_old[s]] for every slot s (the others keep theirs, re-pointed)
    touched = np.concatenate([old, hf + c2, hg + e2])
    partners = twin[touched]
    twin[pos[touched]] = pos[partners]
    twin[pos[partners]] = pos[touched]
    Lf = L.reshape(-1)
    Lf[hf + c] = m1  # b -> x
    Lf[hg + e] = l1  # d -> a
    Lf[hf + c1] = diag
    Lf[hg + e1] = diag
    F[f, c1], F[f, c2] = b, x
    F[f, c] = a
    F[g, e], F[g, e1], F[g, e2] = x, d, a


def intrinsic_operators(tri: IntrinsicTriangulation):
    """Cotan stiffness and lumped mass of an intrinsic triangulation.

    Returns
    -------
    stiffness : scipy.sparse.csr_matrix, shape (n, n)
        Symmetric, zero row sums, non-positive off-diagonal (weights of
        Delaunay edges within :data:`DELAUNAY_TOL` of 0 are 0).
    masses : ndarray, shape (n,)
        A third of each intrinsic triangle's area at each corner (total = area).
    spectral_bound : float
        ``max_e lambda_max(C_e, D_e)`` over the intrinsic triangles: a rigorous
        bound on the spectrum of ``D^-1 C``.
    """
    F, L, n = tri.faces, tri.lengths, tri.n_vertices
    areas = tri.areas
    if not np.all(areas > 0):
        raise DomainError("an intrinsic triangle has zero area: the mesh is degenerate")
    cot = _cotangents(L, areas)
    half = 1.0 / tri.sheets
    rows, cols, vals = [], [], []
    for k in range(3):
        i = F[:, (k + 1) % 3]
        j = F[:, (k + 2) % 3]
        keep = i != j  # a loop of the tufted cover carries no weight
        rows.append(i[keep])
        cols.append(j[keep])
        vals.append(0.5 * half * cot[keep, k])
    rows = np.concatenate(rows)
    cols = np.concatenate(cols)
    vals = np.concatenate(vals)
    W = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsr()
    W = (W + W.T).tocsr()
    W.sum_duplicates()
    # an edge's weight is the sum over its two triangles: Delaunay makes it >= -DELAUNAY_TOL / 2
    W.data[np.abs(W.data) <= DELAUNAY_TOL] = np.maximum(W.data[np.abs(W.data) <= DELAUNAY_TOL], 0.0)
    W.eliminate_zeros()
    if W.nnz and W.data.min() < 0:  # pragma: no cover - the flips guarantee it
        raise DomainError("an intrinsic Delaunay edge has a negative weight")
    C = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
    masses = np.zeros(n)
    np.add.at(masses, F.ravel(), np.repeat(areas * (half / 3.0), 3))
    # element bound (trifem.element_spectral_bound): l^2 - 2 s l + 3 p = 0 with w = cot / 2
    w = 0.5 * cot
    s = w.sum(axis=1)
    p = w[:, 0] * w[:, 1] + w[:, 1] * w[:, 2] + w[:, 0] * w[:, 2]
    lam_e = s + np.sqrt(np.maximum(s * s - 3.0 * p, 0.0))
    bound = float(np.max(3.0 * lam_e / areas))
    return C, masses, bound


def intrinsic_delaunay_operators(vertices, faces, *, oriented=None, twins=None, mollify_factor: float = 1e-5):
    """Stiffness, lumped mass and element bound of the intrinsic Delaunay triangulation of a mesh.

    With ``oriented`` (the faces oriented consistently, and optionally their
    halfedge ``twins``: :class:`hksmooth.domains.meshcheck.MeshTopology`),
    hksmooth's own flips (:func:`intrinsic_delaunay`); without (a
    non-orientable mesh), the ``robust-laplacian`` package, which builds the
    same operators (to rounding) where both apply but no element bound
    (``inf``).

    Returns
    -------
    stiffness : scipy.sparse.csr_matrix, shape (n, n)
        Symmetric positive semi-definite, non-positive off-diagonal.
    masses : ndarray, shape (n,)
        Lumped vertex areas of the intrinsic triangulation (total = surface area).
    bound : float
        ``max_e lambda_max(C_e, D_e)`` over the intrinsic triangles.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    if oriented is not None:
        try:
            return intrinsic_operators(intrinsic_delaunay(v, oriented, mollify_factor=mollify_factor, twins=twins))
        except DomainError as exc:  # pragma: no cover - a fold the flips cannot resolve
            logger.info("intrinsic Delaunay flips failed (%s): using robust-laplacian", exc)
    try:
        import robust_laplacian
    except ImportError:
        raise ImportError(
            "the intrinsic Delaunay operators of a non-orientable mesh need the robust-laplacian package: "
            "pip install robust-laplacian"
        ) from None
    L, M = robust_laplacian.mesh_laplacian(v, np.ascontiguousarray(faces, dtype=np.int64),
                                           mollify_factor=mollify_factor)
    C = sp.csr_matrix(L, dtype=float)
    C = (0.5 * (C + C.T)).tocsr()
    return C, np.asarray(M.diagonal(), dtype=float), float("inf")
