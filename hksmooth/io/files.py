"""Output files: checks before any work, atomic writes, the errors of file I/O.

Writing goes to a temporary file in the destination directory and is moved
into place, so an interrupted run never leaves a half-written output, and an
existing file is never replaced unless asked.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import hashlib
import logging
import os
import signal
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from ..errors import HKSmoothError

__all__ = [
    "InputFileError",
    "OutputFileError",
    "check_output_path",
    "check_input_path",
    "atomic_write",
    "write_all_or_none",
    "record_outputs",
    "signals_held",
    "file_sha256",
    "ProtectedFiles",
    "temporary_files",
    "has_suffix",
    "meta_strings",
    "output_suffix",
    "refuse_existing",
    "write_json",
]

logger = logging.getLogger(__name__)

class InputFileError(HKSmoothError):
    """An input file is missing, unreadable, corrupt or of the wrong kind."""


class OutputFileError(HKSmoothError):
    """An output file cannot be written where asked."""


def check_input_path(path, what: str, *, expected: str = "a file") -> Path:
    """An input file that exists and is not a directory; one-line errors that name it.

    Parameters
    ----------
    path : str or Path
    what : str
        Role of the file in messages (``'image'``, ``'mesh'``, ``'data'``).
    expected : str
        What to give instead of a directory, e.g. ``'a .nii or .nii.gz file'``.

    Raises
    ------
    InputFileError
        Missing, a directory, or a path the file system refuses (a name too
        long, a directory on the way that cannot be searched).
    """
    p = Path(path)
    try:
        if not p.exists():
            raise InputFileError(f"{what} {p}: no such file; check the path")
        if p.is_dir():
            raise InputFileError(f"{what} {p}: is a directory; give {expected}")
    except OSError as exc:
        raise InputFileError(f"{what} {p}: cannot be opened ({exc.strerror or exc}); check the path") from None
    return p


def _identities(path) -> set:
    """Keys that two names of one file share: the resolved path, and (device, inode) when it exists."""
    p = Path(path)
    keys = {("path", os.path.realpath(p))}
    try:
        st = os.stat(p)
    except OSError:
        return keys
    keys.add(("inode", st.st_dev, st.st_ino))
    return keys


class ProtectedFiles:
    """Files that no output may replace, whatever ``force`` says: the inputs of a run.

    A name is the same file as a protected one when it resolves to the same
    path (symbolic links, ``..``) or names the same inode (hard links).

    Examples
    --------
    >>> keep = ProtectedFiles([("input", "in/x.nii.gz"), ("mask", "m.nii.gz")])   # doctest: +SKIP
    >>> keep.role_of("in/./x.nii.gz")                                            # doctest: +SKIP
    ('input', 'in/x.nii.gz')
    """

    def __init__(self, files=()):
        self._by_key = {}
        for role, path in files:
            self.add(role, path)

    def add(self, role: str, path) -> None:
        if path is None:
            return
        for key in _identities(path):
            self._by_key.setdefault(key, (str(role), str(path)))

    def role_of(self, path):
        """``(role, protected path)`` when ``path`` is a protected file, else ``None``."""
        for key in _identities(path):
            if key in self._by_key:
                return self._by_key[key]
        return None


def check_output_path(path, *, force: bool = False, inputs=(), flag: str = "-o") -> Path:
    """Validate an output path before any work is done.

    Refuses an output equal to one of ``inputs``, an existing file without
    ``force``, a missing or non-directory parent, a name the file system
    cannot hold, and a directory that cannot be written (checked by creating
    and removing a temporary file).  This is an early check only: the final
    move into place (:func:`atomic_write`) refuses an existing file again,
    atomically, so that of two runs racing for one name exactly one wins.

    ``flag`` is the option that names this output in messages (``'-o'``,
    ``'--report'``, ``'--json'``).
    """
    out = Path(path)
    try:
        if ProtectedFiles(("input", src) for src in inputs).role_of(out) is not None:
            raise OutputFileError(f"output {out}: is the input file; choose another output name with {flag}")
        if out.is_dir():
            raise OutputFileError(f"output {out}: is a directory; give a file name")
        if out.exists() and not force:
            raise OutputFileError(
                f"output {out}: already exists; use --force to overwrite it or {flag} to choose another name"
            )
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.exists():
            raise OutputFileError(f"output {out}: directory {parent} does not exist; create it first")
        if not parent.is_dir():
            raise OutputFileError(f"output {out}: {parent} is not a directory")
    except OSError as exc:  # e.g. ENAMETOOLONG, EACCES on a parent directory
        raise OutputFileError(f"output {out}: {_os_problem(exc)}") from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".hksmooth-probe-", dir=parent)
    except OSError as exc:
        raise OutputFileError(
            f"output {out}: directory {parent} is not writable ({exc.strerror}); choose another {flag}") from None
    os.close(fd)
    os.unlink(probe)
    return out


def _os_problem(exc: OSError) -> str:
    """A short description of a file-system error, with the usual remedy."""
    if exc.errno == errno.ENAMETOOLONG:
        return "the name is too long for the file system; choose a shorter name"
    if exc.errno in (errno.EACCES, errno.EPERM):
        return f"permission denied ({exc.strerror}); check the permissions of the file and its directories"
    return f"{exc.strerror or exc}"


#: errors of ``os.link`` on file systems without hard links
_NO_HARD_LINKS = frozenset(
    code for code in (getattr(errno, name, None) for name in ("EPERM", "EOPNOTSUPP", "ENOTSUP", "EXDEV", "EMLINK", "ENOSYS"))
    if code is not None
)

#: outputs moved into place inside :func:`write_all_or_none` wait here
_PENDING: contextvars.ContextVar = contextvars.ContextVar("hksmooth_pending_outputs", default=None)
#: lists that record the outputs moved into place (:func:`record_outputs`)
_RECORDERS: contextvars.ContextVar = contextvars.ContextVar("hksmooth_output_recorders", default=())


@dataclass(frozen=True)
class _Pending:
    tmp: str
    out: Path
    force: bool


def _remove(path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _already_exists(out: Path) -> OutputFileError:
    return OutputFileError(f"output {out}: already exists; use --force to overwrite it or -o to choose another name")


#: the signals that stop a run (Ctrl-C, a batch system's time limit); held over the steps of a write
_STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM") if hasattr(signal, name))


@contextlib.contextmanager
def signals_held():
    """SIGINT and SIGTERM wait until the block has ended, then act as they would have.

    The steps of a write that must not be cut in two (creating a temporary
    file and remembering its name, moving outputs into place, removing
    temporary files after a failure) run inside: a Ctrl-C there is delivered
    right after the step, when it can be cleaned up after.  Python runs
    signal handlers in the main thread only, so elsewhere this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []

    def hold(signum, frame):
        caught.append(signum)

    previous = []
    try:
        for sig in _STOP_SIGNALS:
            handler = signal.getsignal(sig)
            if handler is None or handler == signal.SIG_IGN:  # installed outside Python, or ignored: leave it
                continue
            previous.append((sig, signal.signal(sig, hold)))
        yield
    finally:
        for sig, handler in reversed(previous):
            signal.signal(sig, handler)
        if caught:  # delivered now, to the handler that was there (KeyboardInterrupt, the CLI's SIGTERM ...)
            signal.raise_signal(caught[0])


def _write_temporary(out: Path, write, suffix: str) -> str:
    """``write(tmp)`` into a new hidden file beside ``out``; the file is removed if ``write`` fails.

    A signal (Ctrl-C) at any point, even right after the file was created,
    removes the file.
    """
    parent = out.parent if str(out.parent) else Path(".")
    prefix = _temporary_prefix(out)
    tmp = None
    try:
        with signals_held():  # the file and its name come into being together
            try:
                fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=f".tmp{suffix}", dir=parent)
            except OSError as exc:
                raise OutputFileError(f"output {out}: cannot create a file in {parent} ({exc.strerror})") from None
            os.close(fd)
        write(tmp)
        # mkstemp creates the file owner-only (0600); give the output the
        # permissions of an ordinary new file (0666 less the umask)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
    except BaseException:
        if tmp is not None:
            with signals_held():  # a second Ctrl-C waits until the file is gone
                _remove(tmp)
        raise
    return tmp


def _move_into_place(tmp: str, out: Path, force: bool) -> None:
    """Rename ``tmp`` to ``out``; without ``force`` atomically refuse an existing ``out``.

    The exists-check and the rename are one step: a hard link fails if the
    name exists (``EEXIST``), whoever created it and whenever.  On file
    systems without hard links the name is claimed with ``O_CREAT | O_EXCL``
    and then replaced.  ``tmp`` is gone afterwards, whatever happens.
    """
    try:
        if force:
            os.replace(tmp, out)
            return
        try:
            os.link(tmp, out)
        except FileExistsError:
            raise _already_exists(out) from None
        except OSError as exc:
            if exc.errno not in _NO_HARD_LINKS:
                raise
            try:
                fd = os.open(out, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
            except FileExistsError:
                raise _already_exists(out) from None
            os.close(fd)
            try:
                os.replace(tmp, out)
            except BaseException:
                _remove(out)
                raise
    finally:
        _remove(tmp)


def _committed(out: Path) -> None:
    for written in _RECORDERS.get():
        written.append(out)
    logger.info("wrote %s", out)


def _temporary_prefix(out: Path) -> str:
    # the temporary name must fit the file system's limit whenever the output name does
    return f".{out.name[:64]}."


def temporary_files(path) -> list:
    """The temporary files :func:`atomic_write` may have left beside ``path`` (a killed writer)."""
    import glob

    out = Path(path)
    pattern = os.path.join(glob.escape(str(out.parent)), glob.escape(_temporary_prefix(out)) + "*.tmp*")
    return sorted(glob.glob(pattern))


def atomic_write(path, write, *, suffix: str = "", force: bool = False) -> Path:
    """Call ``write(tmp_path)`` and move the temporary file onto ``path``.

    Parameters
    ----------
    path : str or Path
        The output file.
    write : callable
        ``write(tmp_path)`` writes the whole file to ``tmp_path`` (a new
        hidden file in the destination directory, so that the final rename is
        atomic).  If it fails, the temporary file is removed.
    suffix : str
        Ending of the temporary name (for writers that choose the format by
        the suffix, e.g. ``'.nii.gz'``).
    force : bool
        Replace an existing ``path``.  Without it an existing file is never
        replaced: the check and the move are one atomic step, so when two
        processes write the same new name, one succeeds and the other raises
        :class:`OutputFileError`.

    Returns
    -------
    Path

    Notes
    -----
    Inside :func:`write_all_or_none` the temporary file is kept and moved into
    place together with the other outputs of the block.
    """
    out = Path(path)
    tmp = _write_temporary(out, write, suffix)
    pending = _PENDING.get()
    if pending is not None:
        pending.append(_Pending(tmp, out, bool(force)))
        return out
    with signals_held():  # moved and recorded, or neither
        _move_into_place(tmp, out, bool(force))
        _committed(out)
    return out


@contextlib.contextmanager
def write_all_or_none():
    """Write several outputs so that either all of them appear or none.

    Every :func:`atomic_write` (and so every ``save_*`` function of
    :mod:`hksmooth.io`) inside the block writes its temporary file only; when
    the block ends normally, all files are moved into place.  If the block
    raises (or is interrupted), or one of the moves fails (an output created
    meanwhile by another process), the temporary files are removed and the
    outputs already moved are taken back: new ones deleted, replaced ones
    (``force``) restored.

    Examples
    --------
    >>> with write_all_or_none():                      # doctest: +SKIP
    ...     save_nifti(t_map, "group_t.nii.gz")
    ...     save_nifti(p_map, "group_p.nii.gz")
    """
    if _PENDING.get() is not None:  # nested: the outer block decides
        yield
        return
    pending: list = []
    token = _PENDING.set(pending)
    try:
        yield
    except BaseException:
        with signals_held():  # a second Ctrl-C waits until every temporary file is gone
            for item in pending:
                _remove(item.tmp)
        raise
    finally:
        _PENDING.reset(token)
    with signals_held():  # all moved into place, or all taken back: never some
        _commit_all(pending)


def _commit_all(pending) -> None:
    placed = []  # (out, backup of the file it replaced, or None)
    try:
        for k, item in enumerate(pending):
            backup = None
            if item.force and os.path.lexists(item.out):
                backup = f"{item.tmp}.previous"
                try:
                    os.link(item.out, backup)
                except OSError:
                    backup = None  # no hard links here: a replaced file cannot be restored
            try:
                _move_into_place(item.tmp, item.out, item.force)
            except BaseException:
                if backup is not None:
                    _remove(backup)
                raise
            placed.append((item.out, backup))
    except BaseException:
        for out, backup in reversed(placed):
            if backup is not None:
                os.replace(backup, out)
            else:
                _remove(out)
        for item in pending:
            _remove(item.tmp)
        raise
    for out, backup in placed:
        if backup is not None:
            _remove(backup)
        _committed(out)


@contextlib.contextmanager
def record_outputs():
    """Collect the paths that :func:`atomic_write` moves into place inside the block.

    Yields a list that grows as outputs appear (a command line uses it to say
    truthfully what an interrupted run left behind).
    """
    written: list = []
    token = _RECORDERS.set(_RECORDERS.get() + (written,))
    try:
        yield written
    finally:
        _RECORDERS.reset(token)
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
    """Metadata as strings (GIfTI, VTK field data): floats to 10 digits, lists and dicts as JSON, no ``None``."""
    import json

    def text(v):
        if isinstance(v, float):
            return f"{v:.10g}"
        if isinstance(v, (list, dict)):
            return json.dumps(v)
        return str(v)

    return {str(k): text(v) for k, v in (meta or {}).items() if v is not None}


def output_suffix(path, allowed, what) -> str:
    suffix = has_suffix(path, allowed)
    if not suffix:
        raise OutputFileError(f"output {path}: cannot write {what} to this file type; use one of {', '.join(allowed)}")
    return suffix


def refuse_existing(out: Path, force: bool):
    """Early check (before the work of writing): ``out`` exists and ``force`` is not given."""
    if out.exists() and not force:
        raise OutputFileError(f"output {out}: already exists; use --force to overwrite it")


def write_json(path, record, *, force: bool = False) -> Path:
    """Write ``record`` as strict JSON (NaN or infinity is an error: give ``None``), atomically."""
    import json

    out = Path(path)
    refuse_existing(out, force)
    text = json.dumps(record, indent=2, allow_nan=False) + "\n"
    return atomic_write(out, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"), suffix=".json", force=force)
