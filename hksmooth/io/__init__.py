"""File input and output: the only package that touches files.

* :mod:`~hksmooth.io.files`: output checks before any work, atomic writes,
  the file errors;
* :mod:`~hksmooth.io.nifti`: NIfTI images;
* :mod:`~hksmooth.io.surfaces`: surfaces and per-vertex data;
* :mod:`~hksmooth.io.tetmesh`: tetrahedral meshes;
* :mod:`~hksmooth.io.tables`: labels files and CSV tables;
* :mod:`~hksmooth.io.cache`: the on-disk cache of meshes and eigenbases.
"""

from .files import (
    InputFileError,
    OutputFileError,
    atomic_write,
    check_output_path,
    file_sha256,
    record_outputs,
    write_all_or_none,
)
from .nifti import NIFTI_SUFFIXES, load_nifti, nifti_output_name, nifti_sidecar, nifti_suffix, save_nifti, save_sidecar
from .surfaces import (
    PYVISTA_SUFFIXES,
    SURFACE_OUTPUT_SUFFIXES,
    VERTEX_DATA_SUFFIXES,
    VERTEX_OUTPUT_SUFFIXES,
    VertexData,
    freesurfer_style_name,
    load_surface,
    load_vertex_data,
    save_surface,
    save_vertex_data,
    vertex_output_name,
)
from .tables import load_labels, save_table
from .tetmesh import TET_MESH_SUFFIXES, check_tet_mesh_path, save_tet_mesh

__all__ = [
    "InputFileError",
    "OutputFileError",
    "NIFTI_SUFFIXES",
    "nifti_suffix",
    "nifti_output_name",
    "load_nifti",
    "check_output_path",
    "save_nifti",
    "nifti_sidecar",
    "save_sidecar",
    "atomic_write",
    "write_all_or_none",
    "record_outputs",
    "file_sha256",
    "VertexData",
    "load_surface",
    "load_vertex_data",
    "save_vertex_data",
    "save_surface",
    "vertex_output_name",
    "freesurfer_style_name",
    "PYVISTA_SUFFIXES",
    "VERTEX_DATA_SUFFIXES",
    "VERTEX_OUTPUT_SUFFIXES",
    "SURFACE_OUTPUT_SUFFIXES",
    "TET_MESH_SUFFIXES",
    "check_tet_mesh_path",
    "save_tet_mesh",
    "load_labels",
    "save_table",
]
