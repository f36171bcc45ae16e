"""The provenance of a smoothed output: one dictionary, from the run's result and parameters.

:func:`smoothing_provenance` turns the record of what ran (a
:class:`~hksmooth.smoothing.SmoothingInfo`, or the
:class:`~hksmooth.image.SmoothingReport` of an image) and the run's
parameters into one JSON-ready dictionary.  It takes every field of the
record, so a field added there (the operator pair, whether it is monotone)
appears in every output built from it: the JSON sidecar ``OUT.json`` beside
every smoothed NIfTI (:func:`output_record`), those of ``hksmooth bids``
(:func:`bids_fields`), the GIfTI metadata of surface and cohort outputs.
:func:`make_provenance` is the run's own part (the command line, the input
files and their SHA-256, the date), which the sidecars and the
quality-control reports share.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from ._version import __version__
from .io.files import file_sha256

__all__ = ["smoothing_provenance", "bids_fields", "PROVENANCE_RENAMES", "output_record", "make_provenance",
           "Provenance", "InputFile"]

#: fields of the run's record that say how long it took, not what it computed (left out: an output's
#: provenance is the same however loaded the machine was)
_NOT_PROVENANCE = frozenset({"timings", "elapsed", "smoothed_domain"})
#: record field -> provenance key
PROVENANCE_RENAMES = {"error_estimate": "error_bound", "degree": "chebyshev_degree"}
#: provenance key -> BIDS sidecar key, where CamelCase of the words is not the usual spelling
_BIDS_KEYS = {"bc": "BoundaryCondition", "n_eigs": "NumberOfEigenmodes", "tol": "Tolerance"}
#: words spelled as they are usually spelled (``fwhm_requested`` -> ``FWHMRequested``)
_BIDS_WORDS = {"fwhm": "FWHM", "hksmooth": "HKSmooth", "xyz": "PerAxis"}


def _plain(value):
    """A JSON value: NumPy scalars and arrays to Python numbers and lists, a one-element array to its number,
    a path to its text."""
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        value = [_plain(v) for v in value]
        return value[0] if len(value) == 1 else value
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def smoothing_provenance(record, **parameters) -> dict:
    """What produced an output, as one JSON-ready dictionary.

    Parameters
    ----------
    record : SmoothingInfo or SmoothingReport
        What ran (a dataclass); every field is kept except timings, under its
        own name (``error_estimate`` as ``error_bound``, ``degree`` as
        ``chebyshev_degree``), with the ``mass`` (``'lumped'`` or
        ``'consistent'``).  A field that is a record itself (the
        :class:`~hksmooth.bandwidth.Bandwidth`) contributes its ``as_dict()``:
        the FWHM asked for, its convention, the sigma per axis, the effective
        FWHM.  ``None`` fields are left out.
    **parameters
        The run's parameters (the requested ``fwhm``, the surface operator,
        file names); they take precedence over the record's fields.

    Returns
    -------
    dict
        ``hksmooth_version``, ``sigma`` (length^2), ``fwhm`` (the requested
        one; else, where the record has no effective FWHM of its grid,
        ``4 sqrt(sigma ln 2)``), then the record's fields and the parameters.
    """
    from .heat import sigma_to_fwhm

    out = {"hksmooth_version": __version__}
    for f in dataclasses.fields(record):
        if f.name in _NOT_PROVENANCE or not f.repr:
            continue
        value = getattr(record, f.name)
        if hasattr(value, "as_dict"):
            out.update({k: _plain(v) for k, v in value.as_dict().items() if v is not None})
            continue
        value = _plain(value)
        if value is not None:
            out[PROVENANCE_RENAMES.get(f.name, f.name)] = value
    mass = getattr(record, "mass", None)
    if mass is not None:
        out["mass"] = mass
    for key, value in parameters.items():
        if value is not None:
            out[key] = _plain(value)
    if "fwhm" not in out and "fwhm_effective" not in out and isinstance(out.get("sigma"), (int, float)):
        out["fwhm"] = float(sigma_to_fwhm(out["sigma"]))
    first = ("hksmooth_version", "sigma", "fwhm")
    return {k: out[k] for k in first if k in out} | {k: v for k, v in out.items() if k not in first}


def _bids_key(key: str) -> str:
    if key in _BIDS_KEYS:
        return _BIDS_KEYS[key]
    return "".join(_BIDS_WORDS.get(word, word[:1].upper() + word[1:]) for word in re.split(r"_+", key))


def bids_fields(provenance: dict) -> dict:
    """A provenance dictionary with BIDS sidecar keys (CamelCase: ``FWHM``, ``Sigma``, ``ErrorBound``, ...)."""
    return {_bids_key(k): v for k, v in provenance.items()}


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
        every field of the smoothing (:meth:`SmoothingReport.provenance`:
        :func:`smoothing_provenance` of its SmoothingInfo and of itself), the
        run's command, inputs, date and Python, and ``extra``.
    """
    out = {"Description": "heat-kernel smoothing inside a domain, by hksmooth"}
    if run is not None:
        out["Sources"] = [f.path for f in run.inputs]
    out.update(report.provenance())
    if run is not None:
        out.update(run.as_dict())
    out.update({str(k): _plain(v) for k, v in extra.items()})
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
