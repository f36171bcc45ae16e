"""Output files: checks before any work, atomic writes, the errors of file I/O.

Writing goes to a temporary file in the destination directory and is moved
into place, so an interrupted run never leaves a half-written output, and an
existing file is never replaced unless asked.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from pathlib import Path

from ..errors import HKSmoothError

__all__ = [
    "InputFileError",
    "OutputFileError",
    "check_output_path",
    "atomic_write",
    "file_sha256",
    "has_suffix",
    "meta_strings",
    "output_suffix",
    "refuse_existing",
]

logger = logging.getLogger(__name__)

class InputFileError(HKSmoothError):
    """An input file is missing, unreadable, corrupt or of the wrong kind."""


class OutputFileError(HKSmoothError):
    """An output file cannot be written where asked."""


def check_output_path(path, *, force: bool = False, inputs=()) -> Path:
    """Validate an output path before any work is done.

    Refuses an output equal to one of ``inputs``, an existing file without
    ``force``, a missing or non-directory parent, and a directory that cannot
    be written (checked by creating and removing a temporary file).
    """
    out = Path(path)
    for src in inputs:
        src = Path(src)
        same = out.resolve() == src.resolve()
        if not same and out.exists() and src.exists():
            same = os.path.samefile(out, src)
        if same:
            raise OutputFileError(f"output {out}: is the input file; choose another output name with -o")
    if out.is_dir():
        raise OutputFileError(f"output {out}: is a directory; give a file name")
    if out.exists() and not force:
        raise OutputFileError(f"output {out}: already exists; use --force to overwrite it or -o to choose another name")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.exists():
        raise OutputFileError(f"output {out}: directory {parent} does not exist; create it first")
    if not parent.is_dir():
        raise OutputFileError(f"output {out}: {parent} is not a directory")
    try:
        fd, probe = tempfile.mkstemp(prefix=".hksmooth-probe-", dir=parent)
    except OSError as exc:
        raise OutputFileError(f"output {out}: directory {parent} is not writable ({exc.strerror}); choose another -o") from None
    os.close(fd)
    os.unlink(probe)
    return out


def atomic_write(path, write, *, suffix: str = "") -> Path:
    """Call ``write(tmp_path)`` and move the temporary file onto ``path``.

    The temporary file lives in the destination directory (so the final
    rename is atomic) and is removed if ``write`` fails.
    """
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=f".tmp{suffix}", dir=parent)
    except OSError as exc:
        raise OutputFileError(f"output {out}: cannot create a file in {parent} ({exc.strerror})") from None
    os.close(fd)
    try:
        write(tmp)
        # mkstemp creates the file owner-only (0600); give the output the
        # permissions of an ordinary new file (0666 less the umask)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, out)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    logger.info("wrote %s", out)
    return out


def file_sha256(path, *, what: str = "input") -> str:
    """SHA-256 (hex) of a file's bytes.

    Raises
    ------
    InputFileError
        The file is missing, a directory or unreadable.
    """
    p = Path(path)
    h = hashlib.sha256()
    try:
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except FileNotFoundError:
        raise InputFileError(f"{what} {p}: no such file; check the path") from None
    except IsADirectoryError:
        raise InputFileError(f"{what} {p}: is a directory, not a file") from None
    except OSError as exc:
        raise InputFileError(f"{what} {p}: cannot be read ({exc.strerror})") from None
    return h.hexdigest()


def has_suffix(path, suffixes) -> str:
    """The longest of ``suffixes`` that the file name ends with (case-insensitive), or ``''``."""
    name = Path(path).name.lower()
    for s in sorted(suffixes, key=len, reverse=True):
        if name.endswith(s):
            return s
    return ""


def meta_strings(meta) -> dict:
    return {str(k): (f"{v:.10g}" if isinstance(v, float) else str(v)) for k, v in (meta or {}).items()}


def output_suffix(path, allowed, what) -> str:
    suffix = has_suffix(path, allowed)
    if not suffix:
        raise OutputFileError(f"output {path}: cannot write {what} to this file type; use one of {', '.join(allowed)}")
    return suffix


def refuse_existing(out: Path, force: bool):
    if out.exists() and not force:
        raise OutputFileError(f"output {out}: already exists; use --force to overwrite it")
