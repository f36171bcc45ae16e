"""Tetrahedral meshes as VTK unstructured grids."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .files import OutputFileError, atomic_write, check_output_path, meta_strings, output_suffix, refuse_existing

__all__ = ["TET_MESH_SUFFIXES", "check_tet_mesh_path", "save_tet_mesh"]

TET_MESH_SUFFIXES = (".vtu", ".vtk")


def check_tet_mesh_path(path, *, force: bool = False, inputs=()) -> Path:
    """Validate a tet-mesh output path (suffix ``.vtu`` or ``.vtk``) before any work."""
    out = Path(path)
    output_suffix(out, TET_MESH_SUFFIXES, "a tetrahedral mesh")
    return check_output_path(out, force=force, inputs=inputs)


def save_tet_mesh(path, vertices, tets, *, point_data=None, meta=None, force: bool = False) -> Path:
    """Write a tetrahedral mesh as a VTK unstructured grid (``.vtu`` or legacy ``.vtk``).

    Parameters
    ----------
    path : str or Path
    vertices : ndarray, shape (n, 3)
        Coordinates (length units).
    tets : ndarray of int, shape (m, 4)
    point_data : dict of str -> ndarray (n,) or (n, k), optional
        Per-vertex arrays (stored as float32).
    meta : dict, optional
        Provenance (sigma, bc, method, ...), stored as field data.
    force : bool
        Overwrite an existing file.

    Returns
    -------
    Path
    """
    import pyvista as pv

    out = Path(path)
    suffix = output_suffix(out, TET_MESH_SUFFIXES, "a tetrahedral mesh")
    refuse_existing(out, force)
    v = np.asarray(vertices, dtype=float)
    t = np.asarray(tets, dtype=np.int64)
    n = len(v)
    arrays = {}
    for name, arr in (point_data or {}).items():
        a = np.asarray(arr, dtype=np.float32)
        if a.shape[0] != n:
            raise OutputFileError(f"point data {name!r} has {a.shape[0]} rows, the mesh has {n} vertices")
        arrays[str(name)] = a
    meta = meta_strings(meta)

    def write(tmp):
        cells = np.column_stack([np.full(len(t), 4, dtype=np.int64), t]).ravel()
        grid = pv.UnstructuredGrid(cells, np.full(len(t), pv.CellType.TETRA, dtype=np.uint8), v)
        for name, a in arrays.items():
            grid.point_data[name] = a
        for k, val in meta.items():
            grid.field_data[k] = [val]
        grid.save(tmp, binary=True)

    return atomic_write(out, write, suffix=suffix, force=force)
