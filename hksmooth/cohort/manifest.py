"""The manifest of a cohort batch: one tab-separated row per input, in the output directory.

Columns (:data:`COLUMNS`): ``input``, ``output``, ``sigma`` (diffusion time,
length^2), ``bc``, ``mass``, ``method``, ``error_bound`` (relative, in the
mass norm), ``seconds`` (on the worker), ``status`` (:data:`STATUSES`),
``message`` (why a row failed), ``input_sha256`` (content hash of the input
file) and ``options`` (everything that determines the output; a resumed batch
skips a row only when these match).  The file is rewritten atomically, so a
crash leaves the previous complete version.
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
        Why the input failed (or was not run), else empty.
    input_sha256 : str
        SHA-256 of the input file as smoothed.
    options : str
        The options that determine the output, ``key=value`` separated by spaces.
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

    @property
    def ok(self) -> bool:
        """Whether the output exists for these options (``done`` or ``skipped``)."""
        return self.status in ("done", "skipped")

    def updated(self, **changes) -> "CohortRecord":
        return replace(self, **changes)


COLUMNS = tuple(f.name for f in fields(CohortRecord))
_FLOATS = {"sigma", "error_bound", "seconds"}


def _cell(name, value) -> str:
    if name in _FLOATS:
        return "" if value is None or not math.isfinite(float(value)) else repr(float(value))  # round-trips
    return " ".join(str(value).split())  # one line, no tabs


def write_manifest(path, records) -> Path:
    """Write the records as a TSV file with a header row, atomically."""
    rows = [[_cell(name, getattr(r, name)) for name in COLUMNS] for r in records]

    def write(tmp):
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            out = csv.writer(fh, delimiter="\t", lineterminator="\n", quoting=csv.QUOTE_MINIMAL)
            out.writerow(COLUMNS)
            out.writerows(rows)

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
        with open(p, newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh, delimiter="\t"))
    except FileNotFoundError:
        raise InputFileError(f"manifest {p}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputFileError(f"manifest {p}: cannot be read ({exc}); delete it and run without --resume") from None
    if not rows or tuple(rows[0]) != COLUMNS:
        raise InputFileError(
            f"manifest {p}: is not a hksmooth batch manifest (header {rows[0] if rows else 'missing'}); "
            "delete it or choose another output directory"
        )
    records = []
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(COLUMNS):
            raise InputFileError(f"manifest {p}: line {i} has {len(row)} fields, expected {len(COLUMNS)}")
        values = dict(zip(COLUMNS, row))
        try:
            for name in _FLOATS:
                values[name] = float(values[name]) if values[name] else math.nan
        except ValueError:
            raise InputFileError(f"manifest {p}: line {i} has a non-numeric {name}") from None
        if values["status"] not in STATUSES:
            raise InputFileError(f"manifest {p}: line {i} has an unknown status {values['status']!r}")
        records.append(CohortRecord(**values))
    return records


def records_as_dicts(records) -> list:
    """The records as plain dicts (for a DataFrame or JSON)."""
    return [asdict(r) for r in records]
