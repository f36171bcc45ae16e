"""CIFTI-2 dense scalar and series files (``.dscalar.nii``, ``.dtseries.nii``): read, check, write.

A dense CIFTI-2 file holds one row per map (scalar) or time point (series)
and one column per grayordinate; its brain-model axis says which surface
vertices and which voxels each column is (HCP: CORTEX_LEFT / CORTEX_RIGHT
vertices without the medial wall, and subcortical voxel structures).  The
reading and writing are nibabel's (:mod:`nibabel.cifti2`); here the file is
checked before any work and written atomically with its header, axes and
intent kept.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .files import InputFileError, OutputFileError, atomic_write, check_input_path, refuse_existing

__all__ = ["CIFTI_SUFFIXES", "cifti_suffix", "cifti_output_name", "cifti_sidecar", "load_cifti", "save_cifti",
           "cifti_like"]

logger = logging.getLogger(__name__)

#: dense CIFTI-2 files that can be smoothed
CIFTI_SUFFIXES = (".dscalar.nii", ".dtseries.nii")


def cifti_suffix(path) -> str:
    """``'.dscalar.nii'`` or ``'.dtseries.nii'`` when ``path`` ends in one (any case), else ``''``."""
    low = Path(path).name.lower()
    return next((s for s in CIFTI_SUFFIXES if low.endswith(s)), "")


def cifti_output_name(path, tag: str) -> Path:
    """The default output name of ``path``: ``STEM_hksmooth-TAG.dscalar.nii`` (or ``.dtseries.nii``).

    A bare name, without a directory: the command line writes it in the
    current directory.
    """
    p = Path(path)
    suffix = cifti_suffix(p) or ".dscalar.nii"
    stem = p.name[: len(p.name) - len(suffix)] if cifti_suffix(p) else p.name.split(".")[0]
    return Path(f"{stem}_hksmooth-{tag}{suffix}")


def cifti_sidecar(path) -> Path:
    """The JSON sidecar of a CIFTI file, BIDS style: ``OUT.dscalar.nii`` -> ``OUT.json`` (same folder)."""
    p = Path(path)
    suffix = cifti_suffix(p)
    return p.with_name((p.name[: len(p.name) - len(suffix)] if suffix else p.stem) + ".json")


def load_cifti(path):
    """Read a dense CIFTI-2 scalar or series file and check that it can be smoothed.

    Parameters
    ----------
    path : str or Path
        ``.dscalar.nii`` or ``.dtseries.nii``: two axes, maps (a
        ``ScalarAxis`` or ``SeriesAxis``) by grayordinates (a
        ``BrainModelAxis``).

    Returns
    -------
    nibabel.cifti2.Cifti2Image

    Raises
    ------
    InputFileError
        Missing or unreadable file, not CIFTI-2, a label file (``.dlabel``:
        labels cannot be smoothed), a parcellated or connectivity file
        (no brain-model axis along the columns, or one along the rows).
    """
    import nibabel as nib
    from nibabel import cifti2

    p = Path(path)
    check_input_path(p, "cifti")
    try:
        img = nib.load(str(p))
    except Exception as exc:  # nibabel raises many kinds on bad files
        raise InputFileError(f"cifti {p}: not a readable CIFTI-2 file ({type(exc).__name__}: {exc})") from None
    if not isinstance(img, cifti2.Cifti2Image):
        raise InputFileError(
            f"cifti {p}: is a {type(img).__name__}, not CIFTI-2 (a NIfTI-2 file with a CIFTI extension: "
            ".dscalar.nii or .dtseries.nii)"
        )
    if len(img.shape) != 2:
        raise InputFileError(f"cifti {p}: {len(img.shape)} axes; a dense scalar or series file has two")
    try:
        rows, columns = img.header.get_axis(0), img.header.get_axis(1)
    except Exception as exc:
        raise InputFileError(f"cifti {p}: its CIFTI header cannot be read ({type(exc).__name__}: {exc})") from None
    if isinstance(rows, cifti2.LabelAxis):
        raise InputFileError(f"cifti {p}: is a label file (dlabel); labels cannot be smoothed")
    if not isinstance(columns, cifti2.BrainModelAxis) or isinstance(rows, cifti2.BrainModelAxis):
        raise InputFileError(
            f"cifti {p}: axes {type(rows).__name__} x {type(columns).__name__}; hksmooth smooths dense files "
            "(.dscalar.nii, .dtseries.nii: maps x grayordinates), not parcellated or connectivity files"
        )
    if not isinstance(rows, (cifti2.ScalarAxis, cifti2.SeriesAxis)):
        raise InputFileError(f"cifti {p}: rows are a {type(rows).__name__}; expected scalar maps or a series")
    if img.shape[0] == 0:
        what = "time points" if isinstance(rows, cifti2.SeriesAxis) else "maps"
        raise InputFileError(f"cifti {p}: holds no {what} (0 rows of {img.shape[1]} grayordinates); nothing to smooth")
    try:  # read everything now (cached, as smooth_cifti reads it): a truncated file is refused before any work
        img.get_fdata(dtype=np.float64)
    except (OSError, EOFError, ValueError) as exc:
        raise InputFileError(
            f"cifti {p}: its data cannot be read ({type(exc).__name__}: {' '.join(str(exc).split())}); the file is "
            "corrupt or truncated"
        ) from None
    logger.info("read cifti %s: %d maps x %d grayordinates", p, img.shape[0], img.shape[1])
    return img


def cifti_like(template, data):
    """A CIFTI-2 image with ``template``'s header (axes) and NIfTI header (intent), and new float32 data."""
    from nibabel import cifti2

    data = np.asarray(data, dtype=np.float32)
    if data.shape != tuple(template.shape):
        raise OutputFileError(f"data of shape {data.shape} for a CIFTI image of shape {tuple(template.shape)}")
    new = cifti2.Cifti2Image(data, header=template.header, nifti_header=template.nifti_header)
    new.set_data_dtype(np.float32)
    return new


def save_cifti(img, path, *, force: bool = False) -> Path:
    """Write a CIFTI-2 image atomically (temporary file, then rename); an existing file is kept unless ``force``."""
    out = Path(path)
    suffix = cifti_suffix(out)
    if not suffix:
        raise OutputFileError(f"output {out}: name must end in {' or '.join(CIFTI_SUFFIXES)}")
    refuse_existing(out, force)
    return atomic_write(out, lambda tmp: img.to_filename(tmp), suffix=suffix, force=force)
