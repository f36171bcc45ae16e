"""NIfTI images: read everything up front (corrupt or truncated files are caught
before anything is written), write atomically."""

from __future__ import annotations

import gzip
import logging
import zlib
from pathlib import Path

import numpy as np

from .files import InputFileError, OutputFileError, atomic_write

__all__ = ["NIFTI_SUFFIXES", "nifti_suffix", "nifti_output_name", "load_nifti", "save_nifti", "verify_gzip"]

logger = logging.getLogger(__name__)

NIFTI_SUFFIXES = (".nii.gz", ".nii")


def nifti_suffix(path) -> str:
    """``'.nii.gz'`` or ``'.nii'`` (case-insensitive), ``''`` otherwise."""
    name = str(path).lower()
    for suffix in NIFTI_SUFFIXES:
        if name.endswith(suffix):
            return suffix
    return ""


def nifti_output_name(image, tag: str) -> Path:
    """Output name beside ``image``: ``STEM_hksmooth-TAG`` with the input's NIfTI suffix (default ``.nii.gz``).

    ``tag`` names the bandwidth, e.g. ``'fwhm6'`` or ``'sigma0.1'``.
    """
    image = Path(image)
    suffix = nifti_suffix(image) or ".nii.gz"
    stem = image.name[: len(image.name) - len(suffix)] if nifti_suffix(image) else image.stem
    return image.with_name(f"{stem}_hksmooth-{tag}{suffix}")


def verify_gzip(p: Path, what: str):
    """Decompress a gzip file to its end so that truncation and CRC errors surface now.

    nibabel reads only the bytes the header asks for and never reaches the
    gzip trailer, so a corrupt stream could otherwise go unnoticed.
    """
    with open(p, "rb") as fh:
        if fh.read(2) != b"\x1f\x8b":
            return
    try:
        with gzip.open(p, "rb") as fh:
            while fh.read(1 << 24):
                pass
    except (OSError, EOFError, zlib.error) as exc:
        raise InputFileError(
            f"{what} {p}: corrupt or truncated gzip data ({exc}); re-export or re-download the file"
        ) from None


def load_nifti(path, *, what: str = "image"):
    """Load a NIfTI-1/2 image and its data, fully decompressed.

    Parameters
    ----------
    path : str or Path
    what : str
        Role of the file in messages (``'image'``, ``'mask'``).

    Returns
    -------
    img : nibabel.Nifti1Image or nibabel.Nifti2Image
    data : ndarray
        The stored data array (``img.dataobj`` with scaling applied).

    Raises
    ------
    InputFileError
        Missing file, a directory, not NIfTI, corrupt or truncated data.
    """
    import nibabel as nib

    p = Path(path)
    if not p.exists():
        raise InputFileError(f"{what} {p}: no such file; check the path")
    if p.is_dir():
        raise InputFileError(f"{what} {p}: is a directory, not a NIfTI file; give a .nii or .nii.gz file")
    verify_gzip(p, what)
    try:
        img = nib.load(str(p))
    except nib.filebasedimages.ImageFileError as exc:
        raise InputFileError(
            f"{what} {p}: not a NIfTI image ({exc}); convert it to .nii or .nii.gz"
        ) from None
    except (OSError, EOFError, zlib.error, gzip.BadGzipFile, ValueError) as exc:
        raise InputFileError(f"{what} {p}: cannot be read ({exc}); the file may be corrupt or truncated") from None
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise InputFileError(
            f"{what} {p}: is a {type(img).__name__}, not a NIfTI image; convert it to .nii or .nii.gz"
        )
    try:
        data = np.asanyarray(img.dataobj)
    except (OSError, EOFError, zlib.error, gzip.BadGzipFile, ValueError) as exc:
        raise InputFileError(
            f"{what} {p}: the data cannot be read ({exc}); the file is corrupt or truncated"
        ) from None
    logger.info("read %s %s: shape %s, dtype %s", what, p, data.shape, data.dtype)
    return img, data


def save_nifti(img, path, *, force: bool = False) -> Path:
    """Write a nibabel image atomically (temporary file, then rename).

    The compression follows the suffix of ``path`` (``.nii.gz`` or ``.nii``).
    """
    out = Path(path)
    suffix = nifti_suffix(out)
    if not suffix:
        raise OutputFileError(f"output {out}: name must end in .nii or .nii.gz")
    if out.exists() and not force:
        raise OutputFileError(f"output {out}: already exists; use --force to overwrite it")
    return atomic_write(out, lambda tmp: img.to_filename(tmp), suffix=suffix)
