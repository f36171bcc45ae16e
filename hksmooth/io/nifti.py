"""NIfTI images: read everything up front (corrupt or truncated files are caught
before anything is written), write atomically."""

from __future__ import annotations

import contextlib
import gzip
import logging
import zlib
from pathlib import Path

import numpy as np

from .files import InputFileError, OutputFileError, atomic_write, check_input_path, write_json

__all__ = ["NIFTI_SUFFIXES", "nifti_suffix", "nifti_output_name", "nifti_sidecar", "load_nifti", "save_nifti",
           "save_sidecar", "verify_gzip"]

logger = logging.getLogger(__name__)

NIFTI_SUFFIXES = (".nii.gz", ".nii")


def nifti_suffix(path) -> str:
    """``'.nii.gz'`` or ``'.nii'`` (case-insensitive), ``''`` otherwise."""
    name = str(path).lower()
    for suffix in NIFTI_SUFFIXES:
        if name.endswith(suffix):
            return suffix
    return ""


def _one_line(exc) -> str:
    """An exception's message on one line (nibabel's messages may span several)."""
    return " ".join(str(exc).split())
def nifti_output_name(image, tag: str, *, domain: str = "voxel") -> Path:
    """The default output file name for ``image``: ``STEM_hksmooth-TAG`` with its NIfTI suffix (default ``.nii.gz``).

    A bare name, without a directory: the command line writes it in the
    current directory (never beside an input that may sit in a read-only
    or package folder), a batch in its output directory.  ``tag`` names the
    bandwidth, e.g. ``'fwhm6'`` or ``'sigma0.1'``; a domain other than the
    voxel graph is named after it (``STEM_hksmooth-fwhm6-tet.nii.gz``), so
    that a tet run and a voxel run of one image never claim one name.
    """
    image = Path(image)
    suffix = nifti_suffix(image) or ".nii.gz"
    stem = image.name[: len(image.name) - len(suffix)] if nifti_suffix(image) else image.stem
    kind = "" if domain == "voxel" else f"-{domain}"
    return Path(f"{stem}_hksmooth-{tag}{kind}{suffix}")


def nifti_sidecar(path) -> Path:
    """The JSON sidecar of a NIfTI file, BIDS style: ``OUT.nii.gz`` -> ``OUT.json`` (same folder)."""
    out = Path(path)
    suffix = nifti_suffix(out)
    stem = out.name[: len(out.name) - len(suffix)] if suffix else out.stem
    return out.with_name(stem + ".json")


def save_sidecar(path, record: dict, *, force: bool = False) -> Path:
    """Write ``record`` (JSON data) as the sidecar of the NIfTI file ``path``, atomically; returns its path.

    Strict JSON: a NaN or infinity in ``record`` is an error (write ``None``).
    """
    return write_json(nifti_sidecar(path), record, force=force)


def verify_gzip(p: Path, what: str):
    """Decompress a gzip file to its end so that truncation and CRC errors surface now.

    nibabel reads only the bytes the header asks for and never reaches the
    gzip trailer, so a corrupt stream could otherwise go unnoticed.
    """
    try:
        with open(p, "rb") as fh:
            if fh.read(2) != b"\x1f\x8b":
                return
    except OSError as exc:
        raise InputFileError(f"{what} {p}: cannot be opened ({exc.strerror or exc}); check that it is a readable file") from None
    try:
        with gzip.open(p, "rb") as fh:
            while fh.read(1 << 24):
                pass
    except (OSError, EOFError, zlib.error) as exc:
        raise InputFileError(
            f"{what} {p}: corrupt or truncated gzip data ({_one_line(exc)}); re-export or re-download the file"
        ) from None


@contextlib.contextmanager
def _quiet_nibabel():
    """Keep nibabel's own header warnings (printed to stderr unprefixed) out of the output.

    :func:`_check_pixdim` says in hksmooth's words what matters of them.
    """
    nib_logger = logging.getLogger("nibabel.global")
    level = nib_logger.level
    nib_logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        nib_logger.setLevel(level)


def _check_pixdim(img, p: Path, what: str):
    """Refuse voxel sizes of 0, and say what is assumed for negative ones, where the affine uses them.

    With an sform code of 0 the affine comes from the qform or, with a qform
    code of 0 as well, from ``pixdim`` alone.  nibabel silently replaces a
    zero voxel size by 1 and a negative one by its absolute value; a wrong
    voxel size changes sigma's meaning (mm^2), so 0 is an error and a
    negative size, whose magnitude is clear, is used as ``|pixdim|`` with a
    warning.  Only axes with more than one voxel count (a length-1 axis has
    no neighbours).
    """
    import nibabel as nib

    try:
        with nib.openers.ImageOpener(str(p)) as fh:
            raw = type(img.header).from_fileobj(fh, check=False)
    except Exception:  # the image loaded, so this cannot fail for a real file; never block on it
        return
    if int(raw["sform_code"]) > 0:
        return
    dims = [int(x) for x in raw["dim"]]
    n_spatial = max(0, min(3, dims[0]))
    axes = [i for i in range(1, n_spatial + 1) if dims[i] > 1]
    pixdim = np.asarray(raw["pixdim"], dtype=float)
    codes = "no sform" if int(raw["qform_code"]) > 0 else "no qform or sform"
    zero = [i for i in axes if not np.isfinite(pixdim[i]) or pixdim[i] == 0]
    if zero:
        sizes = ", ".join(f"pixdim[{i}] = {pixdim[i]:g}" for i in zero)
        raise InputFileError(
            f"{what} {p}: voxel size {sizes} in the header and {codes} to define the grid; "
            "set the true voxel sizes (or an sform) in the header"
        )
    negative = [i for i in axes if pixdim[i] < 0]
    if negative:
        sizes = ", ".join(f"pixdim[{i}] = {pixdim[i]:g}" for i in negative)
        logger.warning(
            "%s %s: negative voxel size %s in the header and %s; using %s",
            what, p, sizes, codes, ", ".join(f"{abs(pixdim[i]):g}" for i in negative),
        )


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
        Missing or unreadable file, a directory, not NIfTI, corrupt or
        truncated data, a voxel size of 0 where the affine depends on it.
        Every message is one line.
    """
    import nibabel as nib

    p = check_input_path(path, what, expected="a .nii or .nii.gz file")
    verify_gzip(p, what)
    try:
        with _quiet_nibabel():
            img = nib.load(str(p))
    except nib.filebasedimages.ImageFileError as exc:
        raise InputFileError(
            f"{what} {p}: not a NIfTI image ({_one_line(exc)}); convert it to .nii or .nii.gz"
        ) from None
    except PermissionError as exc:
        raise InputFileError(f"{what} {p}: cannot be opened ({exc.strerror}); check that it is a readable file") from None
    except (OSError, EOFError, zlib.error, gzip.BadGzipFile, ValueError) as exc:
        raise InputFileError(
            f"{what} {p}: cannot be read ({_one_line(exc)}); the file may be corrupt or truncated"
        ) from None
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise InputFileError(
            f"{what} {p}: is a {type(img).__name__}, not a NIfTI image; convert it to .nii or .nii.gz"
        )
    _check_pixdim(img, p, what)
    try:
        data = np.asanyarray(img.dataobj)
    except (OSError, EOFError, zlib.error, gzip.BadGzipFile, ValueError) as exc:
        raise InputFileError(
            f"{what} {p}: the data cannot be read ({_one_line(exc)}); the file is corrupt or truncated"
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
    return atomic_write(out, lambda tmp: img.to_filename(tmp), suffix=suffix, force=force)
