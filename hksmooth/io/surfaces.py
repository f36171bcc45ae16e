"""Surfaces and per-vertex data files (GIfTI, FreeSurfer, MGH, VTK family, npy, csv)."""

from __future__ import annotations

import gzip
import logging
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..choices import PYVISTA_SUFFIXES, VERTEX_OUTPUT_SUFFIXES
from .nifti import verify_gzip
from .files import (
    InputFileError,
    OutputFileError,
    atomic_write,
    check_input_path,
    has_suffix,
    meta_strings,
    output_suffix,
    refuse_existing,
)

__all__ = [
    "VertexData",
    "load_surface",
    "load_vertex_data",
    "load_roi",
    "save_vertex_data",
    "save_surface",
    "PYVISTA_SUFFIXES",
    "VERTEX_DATA_SUFFIXES",
    "VERTEX_OUTPUT_SUFFIXES",
    "SURFACE_OUTPUT_SUFFIXES",
    "check_output_columns",
    "vertex_output_name",
    "freesurfer_style_name",
]

logger = logging.getLogger(__name__)

# ======================================================================
# Surfaces and per-vertex data
# ======================================================================
#
# Meshes: GIfTI (.gii, .gii.gz; the POINTSET and TRIANGLE arrays are found by
# intent), FreeSurfer geometry (lh.white, rh.pial, ...: recognised by its
# magic number), and VTK / VTP / PLY / OBJ / STL through pyvista.
# Per-vertex data: GIfTI func/shape arrays, FreeSurfer morphometry
# (lh.thickness, lh.curv: "new curv" format), MGH/MGZ, .npy, .csv / .tsv /
# .txt (one column per signal), VTK / VTP point data.

#: suffixes of per-vertex data files (besides FreeSurfer morphometry files)
VERTEX_DATA_SUFFIXES = (".gii", ".gii.gz", ".mgh", ".mgz", ".npy", ".csv", ".tsv", ".txt", ".vtk", ".vtp")

_FS_TRIANGLE_MAGIC = b"\xff\xff\xfe"
_FS_CURV_MAGIC = b"\xff\xff\xff"
_GIFTI_POINTSET = 1008
_GIFTI_TRIANGLE = 1009
#: GIfTI intents accepted as per-vertex data: none, the statistics (2-24),
#: estimate, displacement / vector, dimensionless, time series, shape
_GIFTI_DATA_INTENTS = frozenset([0, *range(2, 25), 1001, 1006, 1007, 1011, 2001, 2005])
_GIFTI_SURFACE_NOTE = "a surface file (POINTSET / TRIANGLE arrays), not per-vertex data"


class VertexData(NamedTuple):
    """Per-vertex values read from a file.

    Attributes
    ----------
    values : ndarray, shape (n,) or (n, m)
        float64, one column per signal.
    names : tuple of str
        One name per column.
    """

    values: np.ndarray
    names: tuple


def _lower_name(path) -> str:
    return Path(path).name.lower()


def _magic(p: Path) -> bytes:
    try:
        with open(p, "rb") as fh:
            return fh.read(3)
    except OSError as exc:
        raise InputFileError(f"{p}: cannot be opened ({exc.strerror})") from None


def _intent_name(code: int) -> str:
    import nibabel as nib

    try:
        return nib.nifti1.intent_codes.niistring[int(code)]
    except KeyError:
        return f"intent {int(code)}"


def _load_gifti(p: Path, what: str):
    import nibabel as nib

    if p.name.lower().endswith(".gz"):
        verify_gzip(p, what)
    try:
        img = nib.load(str(p))
    except Exception as exc:  # nibabel raises many kinds on bad XML
        raise InputFileError(f"{what} {p}: not a readable GIfTI file ({type(exc).__name__}: {exc})") from None
    if not isinstance(img, nib.gifti.GiftiImage):
        raise InputFileError(f"{what} {p}: is a {type(img).__name__}, not GIfTI")
    if not img.darrays:
        raise InputFileError(f"{what} {p}: the GIfTI file has no data arrays")
    return img


def _surface_from_gifti(p: Path):
    img = _load_gifti(p, "mesh")
    intents = [int(d.intent) for d in img.darrays]
    points = [d for d in img.darrays if int(d.intent) == _GIFTI_POINTSET]
    tris = [d for d in img.darrays if int(d.intent) == _GIFTI_TRIANGLE]
    found = ", ".join(sorted({_intent_name(c) for c in intents}))
    if not points or not tris:
        missing = " and ".join(
            name for name, arr in (("NIFTI_INTENT_POINTSET", points), ("NIFTI_INTENT_TRIANGLE", tris)) if not arr
        )
        raise InputFileError(
            f"mesh {p}: no {missing} data array (found {found}); this looks like a per-vertex data "
            "file: give it with --data and the surface (e.g. lh.white.surf.gii) as the mesh"
        )
    if len(points) > 1 or len(tris) > 1:
        raise InputFileError(
            f"mesh {p}: {len(points)} POINTSET and {len(tris)} TRIANGLE arrays; a surface file must hold one of each"
        )
    v = np.asarray(points[0].data, dtype=float)
    f = np.asarray(tris[0].data)
    return v, f


def _vtk_messages(catcher) -> str:
    """The first line of each message VTK reported while reading (errors first), joined."""
    lines = []
    for event in list(catcher.error_events) + list(catcher.warning_events):
        text = str(getattr(event, "alert", event)).strip().splitlines()
        if text and text[0] not in lines:
            lines.append(text[0])
    # "Algorithm vtkXReader (0x...) returned failure for request ..." only says that a reader failed
    specific = [line for line in lines if not line.startswith("Algorithm ")]
    return "; ".join((specific or lines)[:2])


def _read_with_pyvista(p: Path):
    """``pyvista`` reader of ``p`` with VTK's own output silenced.

    VTK prints its errors and warnings to the terminal (its output window
    and its logger: a dozen lines for one bad file) and pyvista adds a
    warning; here they are caught, and returned as one line for the error
    message.  Returns ``(mesh or None, vtk_messages, exception or None)``.
    """
    import contextlib
    import warnings

    import pyvista as pv

    verbosity = getattr(pv, "vtk_verbosity", None)  # pyvista >= 0.45
    quiet = verbosity("off") if verbosity is not None else contextlib.nullcontext()
    mesh, error = None, None
    with quiet, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pv.VtkErrorCatcher(send_to_logging=False) as catcher:
            try:
                mesh = pv.get_reader(str(p)).read()
            except Exception as exc:
                error = exc
    return mesh, _vtk_messages(catcher), error


def _surface_from_pyvista(p: Path):
    import pyvista as pv

    mesh, vtk_says, error = _read_with_pyvista(p)
    detail = f" (VTK: {vtk_says})" if vtk_says else ""
    if error is not None:
        message = " ".join(f"{type(error).__name__}: {error}".split())
        raise InputFileError(f"mesh {p}: cannot be read ({message}){detail}") from None
    if mesh is None:
        raise InputFileError(f"mesh {p}: cannot be read{detail}")
    if not isinstance(mesh, pv.PolyData):
        if hasattr(mesh, "extract_surface"):
            mesh = mesh.extract_surface()
        else:
            raise InputFileError(f"mesh {p}: holds a {type(mesh).__name__}, not a surface")
    if mesh.n_points == 0 or mesh.n_cells == 0:
        raise InputFileError(f"mesh {p}: no points or cells (empty, corrupt or not a mesh){detail}")
    if np.asarray(mesh.faces).size == 0:
        raise InputFileError(f"mesh {p}: has no polygons (only points or lines)")
    if not mesh.is_all_triangles:
        logger.info("mesh %s: polygons split into triangles", p)
        mesh = mesh.triangulate()
    f = np.asarray(mesh.regular_faces)
    return np.asarray(mesh.points, dtype=float), f, mesh


def _surface_from_freesurfer(p: Path):
    import nibabel as nib

    try:
        v, f = nib.freesurfer.read_geometry(str(p))
    except Exception as exc:
        raise InputFileError(f"mesh {p}: not a readable FreeSurfer surface ({type(exc).__name__}: {exc})") from None
    return np.asarray(v, dtype=float), np.asarray(f)


def load_surface(path):
    """Read a triangle surface.

    Parameters
    ----------
    path : str or Path
        GIfTI (``.gii``, ``.gii.gz``: the NIFTI_INTENT_POINTSET and
        NIFTI_INTENT_TRIANGLE arrays, found by intent), FreeSurfer geometry
        (``lh.white``, ``rh.pial``, ...: any name, recognised by its magic
        number), or ``.vtk`` / ``.vtp`` / ``.ply`` / ``.obj`` / ``.stl``
        (pyvista; polygons are split into triangles).

    Returns
    -------
    vertices : ndarray, shape (n, 3)
        float64 coordinates as stored (no transform applied; mm for
        FreeSurfer and most GIfTI surfaces).
    faces : ndarray, shape (m, 3)
        int64 vertex indices.

    Raises
    ------
    InputFileError
        Missing, unreadable or corrupt file, wrong GIfTI intents, an
        unsupported format.  The mesh is not validated here (see
        :func:`hksmooth.check_mesh`).
    """
    p = Path(path)
    check_input_path(p, "mesh")
    suffix = has_suffix(p, (".gii", ".gii.gz") + PYVISTA_SUFFIXES)
    if suffix in (".gii", ".gii.gz"):
        v, f = _surface_from_gifti(p)
    elif suffix:
        v, f, _ = _surface_from_pyvista(p)
    else:
        magic = _magic(p)
        if magic == _FS_TRIANGLE_MAGIC:
            v, f = _surface_from_freesurfer(p)
        elif magic == _FS_CURV_MAGIC:
            raise InputFileError(
                f"mesh {p}: is a FreeSurfer morphometry file (per-vertex data such as lh.thickness), "
                "not a surface; give it with --data"
            )
        else:
            raise InputFileError(
                f"mesh {p}: unknown surface format; use GIfTI (.surf.gii), FreeSurfer geometry "
                f"(lh.white), or {', '.join(PYVISTA_SUFFIXES)}"
            )
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise InputFileError(f"mesh {p}: vertices {v.shape} and faces {f.shape} are not (n, 3) and (m, 3)")
    if not np.issubdtype(f.dtype, np.integer):
        raise InputFileError(f"mesh {p}: triangle indices are not integers (dtype {f.dtype})")
    logger.info("read mesh %s: %d vertices, %d faces", p, len(v), len(f))
    return v, f.astype(np.int64)


def _data_from_gifti(p: Path):
    img = _load_gifti(p, "data")
    columns, names = [], []
    for k, d in enumerate(img.darrays):
        code = int(d.intent)
        if code in (_GIFTI_POINTSET, _GIFTI_TRIANGLE):
            raise InputFileError(
                f"data {p}: array {k} has intent {_intent_name(code)}: this is {_GIFTI_SURFACE_NOTE}; "
                "give it as the mesh and a .func.gii / .shape.gii file with --data"
            )
        if code not in _GIFTI_DATA_INTENTS:
            hint = " (labels cannot be smoothed; smooth an indicator per label instead)" if code == 1002 else ""
            raise InputFileError(
                f"data {p}: array {k} has intent {_intent_name(code)}, which is not per-vertex "
                f"measurement data{hint}; expected NIFTI_INTENT_SHAPE, NONE, TIME_SERIES or a statistic"
            )
        a = np.asarray(d.data)
        if a.dtype.kind not in "biuf":
            raise InputFileError(f"data {p}: array {k} is of type {a.dtype}, not numeric")
        a = a.astype(float)
        if a.ndim == 1:
            a = a[:, None]
        if a.ndim != 2:
            raise InputFileError(f"data {p}: array {k} has shape {a.shape}; expected (n,) or (n, m)")
        base = d.meta.get("Name") if d.meta is not None else None
        base = Path(base).name if base else f"{_intent_name(code).replace('NIFTI_INTENT_', '').lower()}{k}"
        for j in range(a.shape[1]):
            names.append(base if a.shape[1] == 1 else f"{base}_{j}")
        columns.append(a)
    lengths = {c.shape[0] for c in columns}
    if len(lengths) > 1:
        raise InputFileError(f"data {p}: data arrays have different lengths {sorted(lengths)}")
    return np.hstack(columns), names


def _data_from_text(p: Path):
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"data {p}: cannot be read as text ({exc})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputFileError(f"data {p}: no values (the file is empty or only comments)")
    suffix = has_suffix(p, (".csv", ".tsv", ".txt"))
    delim = "," if suffix == ".csv" or (suffix == ".txt" and "," in lines[-1]) else ("\t" if suffix == ".tsv" else None)

    def split(line):
        return [tok.strip() for tok in (line.split(delim) if delim else line.split())]

    names = None
    first = split(lines[0])
    try:
        [float(tok) for tok in first]
    except ValueError:
        names = first
        lines = lines[1:]
    if not lines:
        raise InputFileError(f"data {p}: a header line but no values")
    rows = []
    for i, line in enumerate(lines):
        toks = split(line)
        try:
            rows.append([float(tok) for tok in toks])
        except ValueError:
            raise InputFileError(f"data {p}: line {i + 1 + (names is not None)} is not numeric: {line[:60]!r}") from None
    widths = {len(r) for r in rows}
    if len(widths) > 1:
        raise InputFileError(f"data {p}: rows have different numbers of columns {sorted(widths)}")
    a = np.asarray(rows, dtype=float)
    if names is None or len(names) != a.shape[1]:
        names = [f"column{j}" for j in range(a.shape[1])]
    return a, names


def _data_from_pyvista(p: Path):
    _, _, mesh = _surface_from_pyvista(p)
    columns, names = [], []
    for name in mesh.point_data.keys():
        a = np.asarray(mesh.point_data[name])
        if a.dtype.kind not in "biuf":
            continue
        a = a.astype(float).reshape(len(a), -1)
        columns.append(a)
        names += [name] if a.shape[1] == 1 else [f"{name}_{j}" for j in range(a.shape[1])]
    if not columns:
        raise InputFileError(f"data {p}: the mesh has no numeric point-data arrays")
    return np.hstack(columns), names


def _load_npy(p, what: str, not_numeric: str) -> np.ndarray:
    """A numeric ``.npy`` array (no pickles), or an error naming ``what`` and the file
    (``not_numeric`` ends the message for an array of another type)."""
    try:
        a = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputFileError(f"{what} {p}: not a readable .npy array ({exc})") from None
    if a.dtype.kind not in "biuf":
        raise InputFileError(f"{what} {p}: array of type {a.dtype}{not_numeric}")
    return a


def load_vertex_data(path, *, n_vertices: int | None = None, mesh_name=None, allow_nonfinite: bool = False) -> VertexData:
    """Read per-vertex values and check them against the mesh.

    Parameters
    ----------
    path : str or Path
        GIfTI func / shape (``.func.gii``, ``.shape.gii``, ``.gii.gz``; every
        data array with a measurement intent becomes a column), FreeSurfer
        morphometry (``lh.thickness``, ``lh.curv``, ``lh.sulc``: recognised by
        its magic number), ``.mgh`` / ``.mgz`` (``(n, 1, 1[, m])``), ``.npy``
        (``(n,)`` or ``(n, m)``), ``.csv`` / ``.tsv`` / ``.txt`` (one column per
        signal, an optional header line of names, ``#`` comments), or the
        point data of a ``.vtk`` / ``.vtp`` mesh.
    n_vertices : int, optional
        Vertex count of the mesh the values belong to: a different length is
        an error.
    mesh_name : str, optional
        The mesh file, for messages.
    allow_nonfinite : bool
        Accept NaN and Inf values (for smoothing in an ROI that leaves them
        out, see :func:`hksmooth.smooth_surface`); by default they are an error.

    Returns
    -------
    VertexData
        ``values`` float64 ``(n,)`` for one signal or ``(n, m)``, and names.

    Raises
    ------
    InputFileError
        Unreadable file, wrong GIfTI intent, a length different from
        ``n_vertices``, NaN or Inf values (unless ``allow_nonfinite``).
    """
    import nibabel as nib

    p = Path(path)
    check_input_path(p, "data")
    suffix = has_suffix(p, VERTEX_DATA_SUFFIXES)
    if suffix in (".gii", ".gii.gz"):
        a, names = _data_from_gifti(p)
    elif suffix in (".mgh", ".mgz"):
        if suffix == ".mgz":
            verify_gzip(p, "data")
        try:
            raw = p.read_bytes()
            if raw[:2] == b"\x1f\x8b":
                raw = gzip.decompress(raw)
            img = nib.MGHImage.from_bytes(raw)
            a = np.asarray(img.dataobj, dtype=float)
        except Exception as exc:
            raise InputFileError(f"data {p}: not a readable MGH file ({type(exc).__name__}: {exc})") from None
        if a.ndim < 3 or any(s != 1 for s in a.shape[1:3]):
            raise InputFileError(
                f"data {p}: MGH data of shape {a.shape} is not per-vertex data (expected (n, 1, 1) or (n, 1, 1, m))"
            )
        a = a.reshape(a.shape[0], -1)
        names = ["frame0"] if a.shape[1] == 1 else [f"frame{j}" for j in range(a.shape[1])]
    elif suffix == ".npy":
        a = _load_npy(p, "data", ", not real numbers").astype(float)
        if a.ndim not in (1, 2):
            raise InputFileError(f"data {p}: array of shape {a.shape}; expected (n,) or (n, m)")
        names = None
    elif suffix in (".csv", ".tsv", ".txt"):
        a, names = _data_from_text(p)
    elif suffix in (".vtk", ".vtp"):
        a, names = _data_from_pyvista(p)
    else:
        magic = _magic(p)
        if magic == _FS_CURV_MAGIC:
            try:
                a = np.asarray(nib.freesurfer.read_morph_data(str(p)), dtype=float)
            except Exception as exc:
                raise InputFileError(f"data {p}: not a readable FreeSurfer morphometry file ({exc})") from None
            names = [p.name]
        elif magic == _FS_TRIANGLE_MAGIC:
            raise InputFileError(f"data {p}: is a FreeSurfer surface (geometry), not per-vertex data; give it as the mesh")
        else:
            raise InputFileError(
                f"data {p}: unknown data format; use GIfTI (.func.gii / .shape.gii), FreeSurfer morphometry "
                "(lh.thickness), .mgh/.mgz, .npy, .csv/.txt or VTK point data"
            )
    a = np.asarray(a, dtype=float)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if names is None:
        names = ["values"] if a.ndim == 1 else [f"column{j}" for j in range(a.shape[1])]
    if n_vertices is not None and a.shape[0] != n_vertices:
        where = f"the mesh {mesh_name}" if mesh_name else "the mesh"
        hint = ""
        if a.ndim == 2 and a.shape[1] == n_vertices:
            hint = " (the array looks transposed: give one column per signal)"
        raise InputFileError(
            f"data {p}: {a.shape[0]} values per signal, but {where} has {n_vertices} vertices{hint}; "
            "the data must belong to the same surface (same subject and hemisphere, same resolution)"
        )
    finite = np.isfinite(a.reshape(len(a), -1)).all(axis=1)
    if not finite.all() and not allow_nonfinite:
        raise InputFileError(
            f"data {p}: {int((~finite).sum())} vertices have NaN or Inf values (first: vertex "
            f"{int(np.flatnonzero(~finite)[0])}); fill or remove them before smoothing"
        )
    logger.info("read data %s: %s", p, a.shape)
    return VertexData(a, tuple(str(n) for n in names))


def load_roi(path) -> np.ndarray:
    """Read a surface region of interest: a vertex mask or vertex indices.

    Parameters
    ----------
    path : str or Path
        * FreeSurfer ``.label`` (``lh.cortex.label``): the label's vertex
          indices (:func:`nibabel.freesurfer.read_label`).
        * GIfTI label array (``.label.gii``, intent NIFTI_INTENT_LABEL): the
          vertices with a nonzero key (key 0 is "unknown" / the medial wall).
        * GIfTI shape / func array (``.shape.gii``, ``.func.gii``): the
          vertices where the (one) array is nonzero.
        * ``.npy``: a boolean mask, a 0/1 mask of every vertex, or integer
          vertex indices.

    Returns
    -------
    ndarray
        A boolean mask (GIfTI, boolean or 0/1 ``.npy``) or integer vertex
        indices (``.label``, integer ``.npy``), to be checked against the
        surface with :func:`hksmooth.surface.roi_vertex_mask` (length,
        index range, emptiness).

    Raises
    ------
    InputFileError
        Missing or unreadable file, an unknown format, a GIfTI file with more
        than one data array or a surface in it.
    """
    import nibabel as nib

    p = Path(path)
    check_input_path(p, "roi")
    low = p.name.lower()
    if low.endswith(".label"):
        try:
            with warnings.catch_warnings():  # numpy's "input contained no data": said below, in hksmooth's words
                warnings.simplefilter("ignore", UserWarning)
                idx = nib.freesurfer.read_label(str(p))
        except Exception as exc:
            raise InputFileError(f"roi {p}: not a readable FreeSurfer label file ({type(exc).__name__}: {exc})") from None
        if np.size(idx) == 0:
            raise InputFileError(f"roi {p}: the label file lists no vertex; give a label with at least one vertex")
        return np.asarray(idx, dtype=np.int64)
    suffix = has_suffix(p, (".gii", ".gii.gz", ".npy"))
    if suffix in (".gii", ".gii.gz"):
        img = _load_gifti(p, "roi")
        if any(int(d.intent) in (_GIFTI_POINTSET, _GIFTI_TRIANGLE) for d in img.darrays):
            raise InputFileError(f"roi {p}: is {_GIFTI_SURFACE_NOTE}; give a mask or label file with --roi")
        if len(img.darrays) != 1:
            raise InputFileError(f"roi {p}: {len(img.darrays)} data arrays; an ROI file holds one (a mask or labels)")
        (d,) = img.darrays
        a = np.asarray(d.data)
        if a.dtype.kind not in "biuf":
            raise InputFileError(f"roi {p}: array of type {a.dtype}, not numeric")
        if a.ndim == 2 and a.shape[1] == 1:
            a = a[:, 0]
        if a.ndim != 1:
            raise InputFileError(f"roi {p}: array of shape {a.shape}; an ROI has one value per vertex")
        if not np.isfinite(a.astype(float)).all():
            raise InputFileError(f"roi {p}: NaN or Inf values; an ROI is a 0/1 mask or labels")
        return a != 0  # label arrays: a nonzero key; shape / func arrays: a nonzero value
    if suffix == ".npy":
        return _load_npy(p, "roi", "; expected a boolean mask or vertex indices")
    raise InputFileError(
        f"roi {p}: unknown ROI format; use a FreeSurfer .label, a GIfTI .label.gii / .shape.gii / .func.gii, "
        "a .npy mask or vertex indices, or 'nonzero'"
    )


def _columns(values, names):
    a = np.asarray(values, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise OutputFileError(f"values to write must have shape (n,) or (n, m), got {a.shape}")
    if names is None:
        names = ["values"] if a.shape[1] == 1 else [f"column{j}" for j in range(a.shape[1])]
    names = [str(n) for n in names]
    if len(names) != a.shape[1]:
        raise OutputFileError(f"{len(names)} names for {a.shape[1]} columns")
    return a, names


def _polydata(vertices, faces):
    import pyvista as pv

    f = np.asarray(faces, dtype=np.int64)
    cells = np.column_stack([np.full(len(f), 3, dtype=np.int64), f]).ravel()
    return pv.PolyData(np.asarray(vertices, dtype=float), cells)


def save_vertex_data(
    path,
    values,
    *,
    names=None,
    meta=None,
    vertices=None,
    faces=None,
    intent: str = "NIFTI_INTENT_SHAPE",
    force: bool = False,
) -> Path:
    """Write per-vertex results; the format follows the suffix of ``path``.

    * ``.gii`` (e.g. ``.func.gii``, ``.shape.gii``): one float32 data array per
      column with ``intent``, the column name and ``meta`` in each array's
      metadata and in the file's.
    * ``.vtk`` / ``.vtp``: the mesh (``vertices``, ``faces`` required) with one
      float32 point-data array per column and ``meta`` as field data.
    * ``.npy``: the float64 array ``(n,)`` or ``(n, m)`` (no metadata).
    * ``.csv`` / ``.tsv`` / ``.txt``: ``#`` comment lines with ``meta``, a header
      of names and one column per signal (10 significant digits).
    * ``.mgh`` / ``.mgz``: float32 ``(n, 1, 1, m)``.
    * ``lh.*`` / ``rh.*`` without one of those suffixes: FreeSurfer
      morphometry ("curv" format, one signal, no metadata).

    The file is written to a temporary name and moved into place; an
    existing file is kept unless ``force``.

    Parameters
    ----------
    path : str or Path
    values : array_like, shape (n,) or (n, m)
    names : sequence of str, optional
        One name per column.
    meta : dict, optional
        Provenance, e.g. ``{"sigma": 2.0, "bc": "neumann", "method": "spectral"}``.
    vertices, faces : ndarray, optional
        The surface (for VTK outputs).
    intent : str
        GIfTI intent of the data arrays.
    force : bool
        Overwrite an existing file.

    Returns
    -------
    Path
    """
    import nibabel as nib

    out = Path(path)
    fs = freesurfer_style_name(out)
    suffix = "" if fs else output_suffix(out, VERTEX_OUTPUT_SUFFIXES, "per-vertex data")
    refuse_existing(out, force)
    a, names = _columns(values, names)
    meta = meta_strings(meta)
    if fs:
        check_output_columns(out, a.shape[1])

        def write(tmp):
            nib.freesurfer.write_morph_data(tmp, a[:, 0].astype(np.float32))
    elif suffix == ".gii":
        def write(tmp):
            img = nib.gifti.GiftiImage(meta=nib.gifti.GiftiMetaData(meta))
            for j, name in enumerate(names):
                darray = nib.gifti.GiftiDataArray(
                    np.ascontiguousarray(a[:, j], dtype=np.float32),
                    intent=intent,
                    datatype="NIFTI_TYPE_FLOAT32",
                    meta=nib.gifti.GiftiMetaData({"Name": name, **meta}),
                )
                img.add_gifti_data_array(darray)
            nib.save(img, tmp)
    elif suffix in (".vtk", ".vtp"):
        if vertices is None or faces is None:
            raise OutputFileError(f"output {out}: VTK output needs the mesh (vertices and faces)")
        if len(vertices) != len(a):
            raise OutputFileError(f"output {out}: {len(a)} values for a mesh of {len(vertices)} vertices")

        def write(tmp):
            mesh = _polydata(vertices, faces)
            for j, name in enumerate(names):
                mesh.point_data[name] = a[:, j].astype(np.float32)
            for k, v in meta.items():
                mesh.field_data[k] = [v]
            mesh.save(tmp, binary=True)
    elif suffix == ".npy":
        def write(tmp):
            with open(tmp, "wb") as fh:
                np.save(fh, a[:, 0] if a.shape[1] == 1 else a)
    elif suffix in (".csv", ".tsv", ".txt"):
        delim = "," if suffix == ".csv" else "\t"

        def write(tmp):
            header = "".join(f"# {k}: {v}\n" for k, v in meta.items())
            with open(tmp, "w") as fh:
                fh.write(header)
                fh.write(delim.join(names) + "\n")
                np.savetxt(fh, a, fmt="%.10g", delimiter=delim)
    else:  # .mgh / .mgz
        def write(tmp):
            shape = (len(a), 1, 1) + ((a.shape[1],) if a.shape[1] > 1 else ())
            img = nib.MGHImage(a.astype(np.float32).reshape(shape), np.eye(4))
            nib.save(img, tmp)
    return atomic_write(out, write, suffix=suffix or ".fs", force=force)


#: suffixes to which a surface can be written (FreeSurfer geometry: lh.* / rh.* names)
SURFACE_OUTPUT_SUFFIXES = (".gii",) + PYVISTA_SUFFIXES


def check_output_columns(path, n_columns: int):
    """Refuse, before any work, more signals than the output format holds.

    A FreeSurfer morphometry file (``lh.*`` / ``rh.*``) holds one signal;
    the other per-vertex formats hold any number.
    """
    out = Path(path)
    if freesurfer_style_name(out) and int(n_columns) != 1:
        raise OutputFileError(
            f"output {out}: a FreeSurfer morphometry file holds one signal, got {int(n_columns)}; "
            "write .func.gii, .npy or .csv instead"
        )


def save_surface(path, vertices, faces, *, meta=None, point_data=None, force: bool = False) -> Path:
    """Write a triangle surface; the format follows the name of ``path``.

    ``.gii`` (``.surf.gii``): float32 POINTSET and int32 TRIANGLE arrays,
    ``meta`` in the file's metadata; ``.vtk`` / ``.vtp`` / ``.ply`` / ``.obj`` /
    ``.stl`` through pyvista (``meta`` as field data where the format has it);
    ``lh.*`` / ``rh.*`` without one of those suffixes: FreeSurfer geometry.

    Parameters
    ----------
    path : str or Path
    vertices : ndarray, shape (n, 3)
    faces : ndarray of int, shape (m, 3)
    meta : dict, optional
        Provenance (sigma, bc, method, ...).
    point_data : dict of str -> ndarray (n,), optional
        Extra per-vertex arrays (VTK formats only).
    force : bool
        Overwrite an existing file.

    Returns
    -------
    Path
    """
    import nibabel as nib

    out = Path(path)
    fs = freesurfer_style_name(out)
    suffix = "" if fs else output_suffix(out, SURFACE_OUTPUT_SUFFIXES, "a surface")
    refuse_existing(out, force)
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    meta = meta_strings(meta)
    if fs:
        def write(tmp):
            nib.freesurfer.write_geometry(tmp, v, f.astype(np.int32), create_stamp="created by hksmooth")
    elif suffix == ".gii":
        def write(tmp):
            img = nib.gifti.GiftiImage(meta=nib.gifti.GiftiMetaData(meta))
            img.add_gifti_data_array(
                nib.gifti.GiftiDataArray(v.astype(np.float32), intent="NIFTI_INTENT_POINTSET", datatype="NIFTI_TYPE_FLOAT32")
            )
            img.add_gifti_data_array(
                nib.gifti.GiftiDataArray(f.astype(np.int32), intent="NIFTI_INTENT_TRIANGLE", datatype="NIFTI_TYPE_INT32")
            )
            nib.save(img, tmp)
    else:
        def write(tmp):
            mesh = _polydata(v, f)
            for name, arr in (point_data or {}).items():
                mesh.point_data[name] = np.asarray(arr, dtype=np.float32)
            if suffix in (".vtk", ".vtp"):
                for k, val in meta.items():
                    mesh.field_data[k] = [val]
            mesh.save(tmp)
    return atomic_write(out, write, suffix=suffix or ".fs", force=force)


#: suffixes of tetrahedral-mesh outputs (pyvista / VTK unstructured grids)


# ======================================================================
# Output names
# ======================================================================
_COMPOUND = (".func.gii", ".shape.gii", ".surf.gii", ".label.gii", ".gii.gz", ".gii")


def _split_name(path: Path):
    """``(stem, suffix)`` keeping compound suffixes such as ``.func.gii`` together."""
    name = path.name
    low = name.lower()
    for s in _COMPOUND + PYVISTA_SUFFIXES + tuple(VERTEX_OUTPUT_SUFFIXES):
        if low.endswith(s):
            return name[: len(name) - len(s)], name[len(name) - len(s):]
    return name, ""


def freesurfer_style_name(path: Path) -> bool:
    """Whether a file name is FreeSurfer style: ``lh.*`` / ``rh.*`` with no known suffix."""
    path = Path(path)
    low = path.name.lower()
    return low.startswith(("lh.", "rh.")) and not _split_name(path)[1]


def vertex_output_name(source: Path, tag: str, *, surface: bool) -> Path:
    """The default output file name for ``source``: ``STEM_hksmooth-TAG`` plus a writable suffix.

    A bare name, without a directory (the command line writes it in the
    current directory, a batch in its output directory).

    ``surface=True`` for a smoothed mesh (a surface format), else per-vertex
    data (GIfTI func by default); FreeSurfer-style names (``lh.thickness``)
    get the tag appended.
    """
    source = Path(source)
    stem, suffix = _split_name(source)
    low = suffix.lower()
    if freesurfer_style_name(source):
        return Path(f"{source.name}_hksmooth-{tag}")
    if surface:
        if low == ".gii.gz" or low.endswith(".gii"):
            low = ".surf.gii"
        elif low not in PYVISTA_SUFFIXES:
            low = ".surf.gii"
    else:
        if low in (".gii.gz", ".surf.gii", ".label.gii", ".gii"):
            low = ".func.gii"
        elif not low or not any(low.endswith(s) for s in VERTEX_OUTPUT_SUFFIXES):
            low = ".func.gii"
    return Path(f"{stem}_hksmooth-{tag}{low}")
