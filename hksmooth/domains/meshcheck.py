"""Triangle-mesh validation and explicit repair.

:func:`check_mesh` runs before any work on a surface (``Domain.from_mesh``
calls it).  A problem that makes the cotan operators meaningless is a
:class:`MeshError` naming the count and the first offending index:

* array shapes, integer indices in range, NaN / Inf coordinates, faces that
  repeat a vertex or have zero area (via :func:`hksmooth.fem.trifem.validate_triangles`
  and :func:`hksmooth.fem.trifem.degenerate_faces`),
* duplicate faces (the same three vertices twice, in any order),
* non-manifold edges (shared by more than two faces),
* non-manifold vertices (whose faces form more than one fan, a "bow tie"),
* unreferenced vertices (they would get zero mass).

Harmless findings are reported and do not stop the work: faces whose
orientation disagrees with a neighbour's (a :class:`MeshWarning`; the
Laplace-Beltrami operators do not depend on orientation, normals and
renderings do), a non-orientable surface, several connected components
(heat does not flow between them; each has its own zero eigenvalue under
Neumann conditions).

:func:`repair_mesh` is never applied implicitly: it removes unreferenced
vertices, faces that repeat a vertex or have zero area, and duplicate faces,
and returns the index map needed to carry per-vertex data along.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..fem import trifem
from ..errors import DomainError

__all__ = [
    "MeshError",
    "MeshWarning",
    "MeshReport",
    "MeshRepair",
    "check_mesh",
    "repair_mesh",
    "orient_faces",
    "oriented_faces",
    "mesh_topology",
    "MeshTopology",
]

logger = logging.getLogger(__name__)

_REPAIR_HINT = "repair it (hksmooth.repair_mesh, or --repair on the command line)"


class MeshError(DomainError):
    """The triangle mesh cannot be used (non-manifold, degenerate, ...)."""


class MeshWarning(UserWarning):
    """A harmless irregularity of a mesh (for example inconsistent orientation)."""


@dataclass(frozen=True)
class MeshReport:
    """What :func:`check_mesh` found on a valid mesh.

    Attributes
    ----------
    n_vertices, n_faces, n_edges : int
    n_components : int
        Connected components (several are allowed).
    n_boundary_edges : int
        Edges used by exactly one face.
    euler_characteristic : int
        ``V - E + F`` (2 for a sphere, 0 for a torus or an annulus).
    n_misoriented_faces : int
        Faces that must be flipped to orient every component consistently
        (the smaller side of each component); 0 when consistently oriented.
    first_misoriented_face : int or None
    orientable : bool
        False when some component is non-orientable (a Moebius strip).
    warnings : tuple of str
        The harmless findings, as messages.
    """

    n_vertices: int
    n_faces: int
    n_edges: int
    n_components: int
    n_boundary_edges: int
    euler_characteristic: int
    n_misoriented_faces: int
    first_misoriented_face: int | None
    orientable: bool
    warnings: tuple = ()

    @property
    def closed(self) -> bool:
        """True when no edge lies on a boundary."""
        return self.n_boundary_edges == 0

    def describe(self) -> str:
        """One line: counts, components, boundary, orientation."""
        text = (
            f"{self.n_vertices} vertices, {self.n_faces} faces, {self.n_components} "
            f"component{'s' if self.n_components != 1 else ''}, "
            f"{'closed' if self.closed else f'{self.n_boundary_edges} boundary edges'}, "
            f"Euler characteristic {self.euler_characteristic}"
        )
        if not self.orientable:
            text += ", non-orientable"
        elif self.n_misoriented_faces:
            text += f", {self.n_misoriented_faces} misoriented faces"
        return text


@dataclass(frozen=True, eq=False)
class MeshRepair:
    """The result of :func:`repair_mesh`.

    Attributes
    ----------
    vertices : ndarray, shape (n', 3)
    faces : ndarray of int, shape (m', 3)
        Indices into the repaired ``vertices``.
    kept_vertices : ndarray of int, shape (n',)
        Original index of every repaired vertex.
    kept_faces : ndarray of int, shape (m',)
        Original index of every repaired face.
    n_original_vertices : int
    n_removed_unreferenced, n_removed_degenerate, n_removed_duplicate : int
    """

    vertices: np.ndarray
    faces: np.ndarray
    kept_vertices: np.ndarray
    kept_faces: np.ndarray
    n_original_vertices: int
    n_removed_unreferenced: int
    n_removed_degenerate: int
    n_removed_duplicate: int

    @property
    def changed(self) -> bool:
        return bool(self.n_removed_unreferenced or self.n_removed_degenerate or self.n_removed_duplicate)

    def remap(self, values) -> np.ndarray:
        """Per-vertex values of the original mesh, ``(n, ...)``, restricted to the repaired mesh ``(n', ...)``."""
        values = np.asarray(values)
        if values.shape[0] != self.n_original_vertices:
            raise MeshError(
                f"values have {values.shape[0]} rows, the mesh before repair had {self.n_original_vertices} vertices"
            )
        return values[self.kept_vertices]

    def unmap(self, values, *, fill=np.nan) -> np.ndarray:
        """Values on the repaired mesh ``(n', ...)`` scattered back to the original vertices (``fill`` elsewhere)."""
        values = np.asarray(values)
        if values.shape[0] != len(self.kept_vertices):
            raise MeshError(f"values have {values.shape[0]} rows, the repaired mesh has {len(self.kept_vertices)} vertices")
        out = np.full((self.n_original_vertices,) + values.shape[1:], fill, dtype=np.result_type(values, fill))
        out[self.kept_vertices] = values
        return out

    def describe(self) -> str:
        return (
            f"removed {self.n_removed_unreferenced} unreferenced vertices, "
            f"{self.n_removed_degenerate} degenerate faces and {self.n_removed_duplicate} duplicate faces"
        )


# ------------------------------------------------------------------ edges
def _pairs(edge_id, counts):
    """For manifold interior edges: the two half-edges ``(h1, h2)`` of each."""
    order = np.argsort(edge_id, kind="stable")
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    two = np.flatnonzero(counts == 2)
    h1 = order[first[two]]
    h2 = order[first[two] + 1]
    return h1, h2


def _face_orientation(m, h1, h2, start):
    """Orientation analysis of the face graph.

    Two faces sharing an edge agree when they traverse it in opposite
    directions.  Returns ``flip`` (m,) bool (faces to flip so that each
    component agrees with its lowest-numbered face, or the smaller side of
    it), ``orientable`` (bool) and face component labels.
    """
    f1, f2 = h1 // 3, h2 // 3
    same_dir = start[h1] == start[h2]  # the two faces disagree across this edge
    # doubled graph: node f is face f as given, node m + f is face f flipped;
    # agreeing neighbours join (f1, f2) and (f1', f2'), disagreeing ones (f1, f2') and (f1', f2)
    rows = np.concatenate([f1, m + f1])
    cols = np.concatenate([np.where(same_dir, m + f2, f2), np.where(same_dir, f2, m + f2)])
    g = sp.coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(2 * m, 2 * m))
    _, lab2 = connected_components(g, directed=False)
    faces_graph = sp.coo_matrix((np.ones(f1.size, dtype=np.int8), (f1, f2)), shape=(m, m))
    n_comp, comp = connected_components(faces_graph, directed=False)
    orientable = not np.any(lab2[:m] == lab2[m:])
    # reference face of each component: its lowest index
    ref = np.full(n_comp, m, dtype=np.int64)
    np.minimum.at(ref, comp, np.arange(m))
    flip = lab2[:m] != lab2[ref[comp]]
    if orientable:
        # flip the smaller side of each component
        n_flip = np.bincount(comp, weights=flip, minlength=n_comp)
        size = np.bincount(comp, minlength=n_comp)
        invert = n_flip > size - n_flip
        flip = flip ^ invert[comp]
    else:
        flip = np.zeros(m, dtype=bool)
    return flip, orientable, comp


def orient_faces(vertices, faces):
    """Faces reordered so that neighbours agree on orientation.

    Each connected piece keeps the orientation of the majority of its faces.
    A non-orientable piece (a Moebius strip) is returned unchanged.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
    faces : array_like of int, shape (m, 3)

    Returns
    -------
    ndarray of int, shape (m, 3)
    """
    oriented, f = _orient(vertices, faces)
    return f if oriented is None else oriented


def oriented_faces(vertices, faces):
    """Faces reordered so that neighbours agree on orientation, or None if a piece is non-orientable.

    Like :func:`orient_faces`, for code that needs a consistent orientation
    (the halfedges of :mod:`hksmooth.fem.intrinsic`).
    """
    return _orient(vertices, faces)[0]


def _orient(vertices, faces):
    """``(oriented faces or None, validated faces)``."""
    v, f = trifem.validate_triangles(vertices, faces, allow_degenerate=True)
    start, _, edge_id, counts, _ = trifem.edge_table(f, len(v))
    h1, h2 = _pairs(edge_id, counts)
    flip, orientable, _ = _face_orientation(len(f), h1, h2, start)
    if not orientable:
        return None, f
    out = f.copy()
    out[flip] = out[flip][:, ::-1]
    return out, f


# ------------------------------------------------------------------ check
@dataclass(frozen=True, eq=False)
class MeshTopology:
    """What :func:`check_mesh` learned of a valid mesh's connectivity, for the operators built on it.

    Attributes
    ----------
    faces : ndarray of int, shape (m, 3)
        The faces oriented consistently per piece (as given for a
        non-orientable mesh).
    orientable : bool
    twins : ndarray of int, shape (3m,) or None
        Halfedge twins of ``faces``: halfedge ``3 f + c`` is the side of face
        ``f`` opposite its corner ``c``; -1 on the boundary (the convention of
        :mod:`hksmooth.fem.intrinsic`).  None for a non-orientable mesh.
    boundary : ndarray of bool, shape (n,)
        Vertices on a boundary edge.
    """

    faces: np.ndarray
    orientable: bool
    twins: np.ndarray | None
    boundary: np.ndarray


def check_mesh(vertices, faces, *, what: str = "mesh") -> MeshReport:
    """Validate a triangle mesh before any work is done on it.

    Parameters
    ----------
    vertices : array_like, shape (n, 3) (or (n, 2))
        Coordinates (length units).
    faces : array_like of int, shape (m, 3)
        Vertex indices of every triangle.
    what : str
        Name of the mesh in messages (for example the file name).

    Returns
    -------
    MeshReport
        Counts and the harmless findings (also logged; inconsistent
        orientation is also a :class:`MeshWarning`).

    Raises
    ------
    MeshError
        Bad shapes or indices, NaN / Inf coordinates, faces that repeat a
        vertex or have zero area, duplicate faces, non-manifold edges or
        vertices, unreferenced vertices.  The message gives the count, the
        first offending index and the fix.
    """
    return mesh_topology(vertices, faces, what=what)[0]


def mesh_topology(vertices, faces, *, what: str = "mesh"):
    """:func:`check_mesh` and what it learned: ``(MeshReport, MeshTopology)``.

    The operators of a surface need the same edge table, orientation and
    boundary that the checks compute; :meth:`hksmooth.Domain.from_mesh`
    takes them from here instead of computing them again.
    """
    try:
        v, f = trifem.validate_triangles(vertices, faces, allow_degenerate=True)
    except MeshError:
        raise
    except DomainError as exc:
        raise MeshError(f"{what}: {exc}") from None
    n, m = len(v), len(f)

    repeated, zero_area = trifem.degenerate_faces(v, f)
    if repeated.any():
        raise MeshError(
            f"{what}: {int(repeated.sum())} faces repeat a vertex (first: face {int(np.flatnonzero(repeated)[0])}); "
            + _REPAIR_HINT
        )
    if zero_area.any():
        raise MeshError(
            f"{what}: {int(zero_area.sum())} faces have zero area (first: face {int(np.flatnonzero(zero_area)[0])}); "
            + _REPAIR_HINT
        )
    dup = _duplicate_faces(f, n)
    if dup.any():
        first = int(np.flatnonzero(dup)[0])
        raise MeshError(
            f"{what}: {int(dup.sum())} duplicate faces (first: face {first}, vertices {f[first].tolist()}); "
            + _REPAIR_HINT
        )

    start, end, edge_id, counts, uniq = trifem.edge_table(f, n)
    bad_edges = np.flatnonzero(counts > 2)
    if bad_edges.size:
        e = int(bad_edges[0])
        i, j = divmod(int(uniq[e]), n)
        faces_of = np.unique(np.flatnonzero(edge_id == e) // 3)
        raise MeshError(
            f"{what}: {bad_edges.size} non-manifold edges shared by more than two faces "
            f"(first: edge ({i}, {j}) in faces {faces_of.tolist()}); split the surface into "
            "manifold pieces or remesh it"
        )

    used = np.zeros(n, dtype=bool)
    used[f.ravel()] = True
    if not used.all():
        raise MeshError(
            f"{what}: {int((~used).sum())} vertices are not referenced by any face "
            f"(first: vertex {int(np.flatnonzero(~used)[0])}); " + _REPAIR_HINT
        )

    h1, h2 = _pairs(edge_id, counts)
    fans = _fans_per_vertex(n, m, h1, h2, start, end)
    bad_vertices = np.flatnonzero(fans > 1)
    if bad_vertices.size:
        raise MeshError(
            f"{what}: {bad_vertices.size} non-manifold vertices where separate sheets of faces touch "
            f"(first: vertex {int(bad_vertices[0])}, {int(fans[bad_vertices[0]])} sheets); "
            "duplicate the vertex for each sheet or remesh the surface"
        )

    flip, orientable, _ = _face_orientation(m, h1, h2, start)
    ei, ej = np.divmod(uniq, n)
    vgraph = sp.coo_matrix((np.ones(ei.size, dtype=np.int8), (ei, ej)), shape=(n, n))
    n_components, _ = connected_components(vgraph, directed=False)
    n_edges = int(uniq.size)
    notes = []
    if not orientable:
        notes.append(f"{what}: the surface is non-orientable (a Moebius-like piece); the operators do not need an orientation")
    elif flip.any():
        notes.append(
            f"{what}: {int(flip.sum())} faces are oriented opposite to their neighbours "
            f"(first: face {int(np.flatnonzero(flip)[0])}); harmless for smoothing, but normals and "
            "renderings will be wrong (hksmooth.orient_faces fixes it)"
        )
    for note in notes:
        warnings.warn(note, MeshWarning, stacklevel=2)
        logger.warning(note)
    report = MeshReport(
        n_vertices=n,
        n_faces=m,
        n_edges=n_edges,
        n_components=int(n_components),
        n_boundary_edges=int(np.count_nonzero(counts == 1)),
        euler_characteristic=int(n - n_edges + m),
        n_misoriented_faces=int(flip.sum()),
        first_misoriented_face=int(np.flatnonzero(flip)[0]) if flip.any() else None,
        orientable=bool(orientable),
        warnings=tuple(notes),
    )
    if report.n_components > 1:
        logger.info("%s: %d connected components; heat does not flow between them", what, report.n_components)
    logger.debug("%s: %s", what, report.describe())
    boundary = np.zeros(n, dtype=bool)
    single = uniq[counts == 1]
    boundary[single // n] = True
    boundary[single % n] = True
    oriented, twins = f, None
    if orientable:
        oriented = f.copy()
        oriented[flip] = oriented[flip][:, ::-1]
        twins = _twins_of_pairs(m, h1, h2, flip)
    return report, MeshTopology(faces=oriented, orientable=bool(orientable), twins=twins, boundary=boundary)


def _twins_of_pairs(m, h1, h2, flip):
    """Halfedge twins, in the convention of :mod:`hksmooth.fem.intrinsic`, of the oriented faces.

    ``h1, h2`` are the edge table's halfedges (``3 f + k`` from corner ``k`` to ``k + 1`` of the face as
    given, opposite corner ``k + 2``); reversing a face takes its corner ``j`` to ``2 - j``.
    """
    twins = np.full(3 * m, -1, dtype=np.int64)
    f1, k1 = np.divmod(h1, 3)
    f2, k2 = np.divmod(h2, 3)
    o1, o2 = (k1 + 2) % 3, (k2 + 2) % 3
    o1 = np.where(flip[f1], 2 - o1, o1)
    o2 = np.where(flip[f2], 2 - o2, o2)
    t1, t2 = 3 * f1 + o1, 3 * f2 + o2
    twins[t1] = t2
    twins[t2] = t1
    return twins


def _duplicate_faces(f, n):
    """Faces with the same vertex set as an earlier face, ``(m,)`` bool."""
    s = np.sort(f, axis=1)
    key = (s[:, 0] * np.int64(n) + s[:, 1]) * np.int64(n) + s[:, 2]
    if n >= 2_000_000:  # avoid int64 overflow of n^3
        _, first = np.unique(s, axis=0, return_index=True)
    else:
        _, first = np.unique(key, return_index=True)
    dup = np.ones(len(f), dtype=bool)
    dup[first] = False
    return dup


def _fans_per_vertex(n, m, h1, h2, start, end):
    """Number of face fans ("sheets") around every vertex, ``(n,)``.

    Corners ``3 f + k`` of the same vertex are joined when their faces share
    an edge through that vertex; a manifold vertex has one group of corners.
    """
    same_dir = start[h1] == start[h2]
    # half-edge h runs from corner h to corner next(h) of its face
    nxt = lambda h: 3 * (h // 3) + (h % 3 + 1) % 3  # noqa: E731
    c1s, c1e = h1, nxt(h1)
    c2s, c2e = h2, nxt(h2)
    a = np.concatenate([c1s, c1e])
    b = np.concatenate([np.where(same_dir, c2s, c2e), np.where(same_dir, c2e, c2s)])
    g = sp.coo_matrix((np.ones(a.size, dtype=np.int8), (a, b)), shape=(3 * m, 3 * m))
    _, lab = connected_components(g, directed=False)
    corner_vertex = start  # start of half-edge 3f+k is corner k of face f
    pairs = np.unique(corner_vertex * np.int64(3 * m) + lab)
    return np.bincount(pairs // (3 * m), minlength=n)


# ----------------------------------------------------------------- repair
def repair_mesh(vertices, faces, *, what: str = "mesh") -> MeshRepair:
    """Remove unreferenced vertices and degenerate or duplicate faces.

    Faces that repeat a vertex, faces of zero area and repeated faces (the
    same three vertices as an earlier face) are dropped, then vertices no
    face uses, and the faces are renumbered.  Nothing else is changed:
    non-manifold edges or vertices still fail :func:`check_mesh`.

    Parameters
    ----------
    vertices : array_like, shape (n, 3)
    faces : array_like of int, shape (m, 3)
    what : str
        Name of the mesh in messages.

    Returns
    -------
    MeshRepair
        The repaired arrays and the index maps (``remap`` carries
        per-vertex data of the original mesh over).
    """
    try:
        v, f = trifem.validate_triangles(vertices, faces, allow_degenerate=True)
    except DomainError as exc:
        raise MeshError(f"{what}: {exc}") from None
    n = len(v)
    repeated, zero_area = trifem.degenerate_faces(v, f)
    degenerate = repeated | zero_area
    keep = ~degenerate
    dup = np.zeros(len(f), dtype=bool)
    if keep.any():
        dup[keep] = _duplicate_faces(f[keep], n)
    keep &= ~dup
    if not keep.any():
        raise MeshError(f"{what}: every face is degenerate; nothing is left after repair")
    kept_faces = np.flatnonzero(keep)
    f2 = f[kept_faces]
    used = np.zeros(n, dtype=bool)
    used[f2.ravel()] = True
    kept_vertices = np.flatnonzero(used)
    new_index = np.full(n, -1, dtype=np.int64)
    new_index[kept_vertices] = np.arange(kept_vertices.size)
    result = MeshRepair(
        vertices=v[kept_vertices],
        faces=new_index[f2],
        kept_vertices=kept_vertices,
        kept_faces=kept_faces,
        n_original_vertices=n,
        n_removed_unreferenced=int(n - kept_vertices.size),
        n_removed_degenerate=int(degenerate.sum()),
        n_removed_duplicate=int(dup.sum()),
    )
    logger.info("%s: repair %s", what, result.describe())
    return result
