"""The provenance of a smoothing: one dictionary behind every record of it, and the run's own.

A NIfTI output's JSON sidecar (``OUT.json``), its ``descrip`` summary, the
metadata of GIfTI and VTK outputs and the rows of a batch all come from
:func:`smoothing_provenance`: the fields of the
:class:`~hksmooth.smoothing.SmoothingInfo` (every field, read generically,
so that one added there appears everywhere) and the run's own parameters.
Values are plain JSON: numbers, strings, lists and dicts; NaN and infinity
become ``None`` (JSON has no NaN).  :func:`make_provenance` is the run's part
(the command line, the input files and their SHA-256, the date), which the
sidecars and the quality-control reports share.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._version import __version__
from .io.files import file_sha256

__all__ = ["smoothing_provenance", "output_record", "record_of", "jsonable", "make_provenance", "Provenance",
           "InputFile"]


def jsonable(value):
    """``value`` as plain JSON data.

    Numpy scalars and arrays become numbers and lists (an array of one
    element its number), tuples lists, paths strings, objects with
    ``as_dict()`` and dataclasses dicts; NaN and infinities ``None``.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, np.ndarray):
        return jsonable(value.item()) if value.size == 1 else [jsonable(v) for v in value.tolist()]
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    as_dict = getattr(value, "as_dict", None)  # an object's own record first (a Bandwidth's, a Provenance's)
    if callable(as_dict):
        return jsonable(as_dict())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return record_of(value)
    return str(value)


def record_of(obj, *, skip=()) -> dict:
    """The fields of a dataclass as JSON data, in their order.

    Fields declared with ``compare=False`` (objects such as the domain, kept
    for convenience, not a result) and the names in ``skip`` are left out.
    """
    return {
        f.name: jsonable(getattr(obj, f.name))
        for f in dataclasses.fields(obj)
        if f.compare and f.name not in skip
    }


def smoothing_provenance(info=None, **run) -> dict:
    """The one provenance dictionary of a smoothing.

    Parameters
    ----------
    info : SmoothingInfo, optional
        What smoothed (method, bandwidth, boundary condition, mass, error
        bound, ...): every field of it, read generically, plus ``mass``.
    **run
        The run's own parameters (the input and output files, the domain,
        the options): added after the info's fields, and replacing those of
        the same name.  ``None`` values are kept (as JSON ``null``).

    Returns
    -------
    dict
        ``hksmooth_version`` first, then the info's fields, then ``run``.
    """
    out = {"hksmooth_version": __version__}
    if info is not None:
        out.update(record_of(info))
        mass = getattr(info, "mass", None)
        if mass is not None:
            out["mass"] = mass
    out.update({str(k): jsonable(v) for k, v in run.items()})
    return out


def output_record(report, *, run=None, **extra) -> dict:
    """The JSON sidecar of a smoothed image (BIDS style): the report's provenance and the run's.

    Parameters
    ----------
    report : SmoothingReport
        ``img.hksmooth_report`` of the output (:meth:`SmoothingReport.provenance`).
    run : Provenance, optional
        The command line, the input files with their SHA-256, the date
        (:func:`make_provenance`).
    **extra
        Added last (the output's path, per-volume lists of a stack).

    Returns
    -------
    dict
        BIDS' ``Description`` and ``Sources`` (the input files) first, then
        every field of the smoothing (:func:`smoothing_provenance`), the
        run's command, inputs, date and Python, and ``extra``.
    """
    out = {"Description": "heat-kernel smoothing inside a domain, by hksmooth"}
    if run is not None:
        out["Sources"] = [f.path for f in run.inputs]
    out.update(report.provenance())
    if run is not None:
        out.update(run.as_dict())
    out.update({str(k): jsonable(v) for k, v in extra.items()})
    return out


# ------------------------------------------------------- the run's own
@dataclass(frozen=True)
class InputFile:
    """An input of the run: its role (``'image'``, ``'mask'``, ...), path and SHA-256."""

    role: str
    path: str
    sha256: str
    size: int


@dataclass(frozen=True)
class Provenance:
    """Where a report's results come from.

    Attributes
    ----------
    version : str
        hksmooth's version.
    command : str
        The full command line (shell-quoted), or a description of the Python call.
    inputs : tuple of InputFile
    created : str
        Date and time of the report, ISO 8601 in UTC.
    python : str
        Python version and platform.
    """

    version: str
    command: str
    inputs: tuple = ()
    created: str = ""
    python: str = ""

    def as_dict(self) -> dict:
        return {
            "hksmooth_version": self.version,
            "command": self.command,
            "inputs": [
                {"role": f.role, "path": f.path, "sha256": f.sha256, "bytes": f.size} for f in self.inputs
            ],
            "created": self.created,
            "python": self.python,
        }


def make_provenance(*, command=None, inputs=()) -> Provenance:
    """The provenance of a run now.

    Parameters
    ----------
    command : str or sequence of str, optional
        The command line (a sequence is shell-quoted); default ``sys.argv``.
    inputs : iterable of (role, path) or (role, path, sha256)
        Input files; each is hashed (SHA-256) unless its hash is given (a
        batch's manifest has them).  ``None`` paths are skipped.
    """
    import shlex

    if command is None:
        command = [Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"] + sys.argv[1:]
    if not isinstance(command, str):
        command = shlex.join(str(c) for c in command)
    files = []
    for role, path, *known in inputs:
        if path is None:
            continue
        p = Path(path)
        digest = known[0] if known else file_sha256(p, what=str(role))
        files.append(InputFile(role=str(role), path=str(p), sha256=digest, size=p.stat().st_size))
    now = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    return Provenance(
        version=__version__,
        command=command,
        inputs=tuple(files),
        created=now.isoformat(),
        python=f"Python {platform.python_version()} on {platform.platform(terse=True)}",
    )
