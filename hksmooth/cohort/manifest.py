"""The manifest of a cohort batch: one tab-separated row per input, in the output directory.

Columns (:data:`COLUMNS`): ``input``, ``output``, ``sigma`` (diffusion time,
length^2), ``bc``, ``mass``, ``method``, ``error_bound`` (relative, in the
mass norm), ``seconds`` (on the worker), ``status`` (:data:`STATUSES`),
``message`` (why a row failed, or why a resumed row was smoothed again),
``input_sha256`` (content hash of the whole input file), ``options``
(everything that determines the output; a resumed batch skips a row only when
these match), and ``output_bytes`` and ``output_sha256`` (size and content hash
of the output as written: a resumed batch skips a row only when its output
still has them).  The file is rewritten atomically, so a crash leaves the
previous complete version.

Cells are written as they are (file names keep their spaces, tabs and
newlines); a cell holding a tab, a line break or a double quote is quoted as
in CSV (``"..."``, quotes doubled), which :func:`read_manifest`, Python's
``csv`` module, pandas and R read back unchanged.
"""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from ..io.files import InputFileError, atomic_write

__all__ = ["MANIFEST_NAME", "COLUMNS", "STATUSES", "CohortRecord", "read_manifest", "write_manifest", "records_as_dicts"]

MANIFEST_NAME = "manifest.tsv"

#: ``done``: smoothed by this run; ``skipped``: output of an earlier run with the
#: same options and input (``--resume``); ``failed``: see ``message``;
#: ``pending``: not run (the batch was interrupted)
STATUSES = ("done", "skipped", "failed", "pending")


@dataclass(frozen=True)
class CohortRecord:
    """One input of a cohort batch (one row of the manifest).

    Attributes
    ----------
    input, output : str
        Paths of the input file and of its smoothed output.
    sigma : float
        Diffusion time (length^2).
    bc : str
        Boundary condition used.
    mass : str
        ``'lumped'`` or ``'consistent'`` (empty if the input failed first).
    method : str
        ``'spectral'``, ``'exact'``, ... (empty if the input failed first).
    error_bound : float
        Relative error bound of the smoothing in the mass norm (NaN if none).
    seconds : float
        Wall-clock seconds on the worker (reading, smoothing, writing).
    status : str
        One of :data:`STATUSES`.
    message : str
        Why the input failed (or was not run), or why a resumed input was
        smoothed again; else empty.
    input_sha256 : str
        SHA-256 of the whole input file as smoothed.
    options : str
        The options that determine the output, ``key=value`` separated by spaces.
    output_bytes : int or None
        Size of the output file as written (None if none was written).
    output_sha256 : str
        SHA-256 of the output file as written (empty if none was written).
    """

    input: str
    output: str
    sigma: float
    bc: str
    mass: str = ""
    method: str = ""
    error_bound: float = math.nan
    seconds: float = math.nan
    status: str = "pending"
    message: str = ""
    input_sha256: str = ""
    options: str = ""
    output_bytes: int | None = None
    output_sha256: str = ""

    @property
    def ok(self) -> bool:
        """Whether the output exists for these options (``done`` or ``skipped``)."""
        return self.status in ("done", "skipped")

    def updated(self, **changes) -> "CohortRecord":
        return replace(self, **changes)


COLUMNS = tuple(f.name for f in fields(CohortRecord))
#: the columns of manifests written before the output's size and hash were recorded (read, never written)
_COLUMNS_V1 = COLUMNS[:12]
_FLOATS = {"sigma", "error_bound", "seconds"}
_INTS = {"output_bytes"}
#: characters that make a cell quoted
_SPECIAL = ("\t", "\n", "\r", '"')
#: file names are written byte for byte (POSIX names need not be valid UTF-8)
_ENCODING = dict(encoding="utf-8", errors="surrogateescape")


def _cell(name, value) -> str:
    if name in _FLOATS:
        return "" if value is None or not math.isfinite(float(value)) else repr(float(value))  # round-trips
    if name in _INTS:
        return "" if value is None else str(int(value))
    text = str(value)
    if name == "message":  # free text for people: one line
        text = " ".join(text.split())
    if any(c in text for c in _SPECIAL):  # CSV quoting: the reader gives back exactly this text
        return '"' + text.replace('"', '""') + '"'
    return text


def write_manifest(path, records) -> Path:
    """Write the records as a TSV file with a header row, atomically.

    Every cell round-trips through :func:`read_manifest`: file names are kept
    exactly (two spaces, a tab, a newline, a trailing space), quoted as in
    CSV where they hold a tab, a line break or a double quote.
    """
    lines = ["\t".join(COLUMNS)]
    lines += ["\t".join(_cell(name, getattr(r, name)) for name in COLUMNS) for r in records]
    text = "\n".join(lines) + "\n"

    def write(tmp):
        with open(tmp, "w", newline="", **_ENCODING) as fh:
            fh.write(text)

    return atomic_write(path, write, suffix=".tsv", force=True)  # the batch owns and rewrites its manifest


def read_manifest(path) -> list:
    """The records of a manifest written by :func:`write_manifest`.

    Raises
    ------
    InputFileError
        Missing file, or not a manifest of this version (other columns).
    """
    p = Path(path)
    try:
        with open(p, newline="", **_ENCODING) as fh:
            rows = list(csv.reader(fh, delimiter="\t"))
    except FileNotFoundError:
        raise InputFileError(f"manifest {p}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputFileError(f"manifest {p}: cannot be read ({exc}); delete it and run without --resume") from None
    if not rows or tuple(rows[0]) not in (COLUMNS, _COLUMNS_V1):
        raise InputFileError(
            f"manifest {p}: is not a hksmooth batch manifest (header {rows[0] if rows else 'missing'}); "
            "delete it or choose another output directory"
        )
    header = tuple(rows[0])
    records = []
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise InputFileError(f"manifest {p}: row {i} has {len(row)} fields, expected {len(header)}")
        values = dict(zip(header, row))
        try:
            for name in _FLOATS:
                values[name] = float(values[name]) if values[name] else math.nan
            for name in _INTS & set(header):
                values[name] = int(values[name]) if values[name] else None
        except ValueError:
            raise InputFileError(f"manifest {p}: row {i} has a non-numeric {name}") from None
        if values["status"] not in STATUSES:
            raise InputFileError(f"manifest {p}: line {i} has an unknown status {values['status']!r}")
        records.append(CohortRecord(**values))
    return records


def records_as_dicts(records) -> list:
    """The records as plain dicts (for a DataFrame or JSON)."""
    return [asdict(r) for r in records]
