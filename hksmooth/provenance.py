"""The provenance of a smoothed output: one dictionary, from the run's result and parameters.

:func:`smoothing_provenance` turns the record of what ran (a
:class:`~hksmooth.smoothing.SmoothingInfo`, or the
:class:`~hksmooth.image.SmoothingReport` of an image) and the run's
parameters into one JSON-ready dictionary.  It takes every field of the
record, so a field added there (the operator pair, whether it is monotone)
appears in every output built from it: the JSON sidecars of ``hksmooth bids``
(:func:`bids_fields`) and the GIfTI metadata of cohort outputs.
"""

from __future__ import annotations

import dataclasses
import math
import re

from ._version import __version__

__all__ = ["smoothing_provenance", "bids_fields", "PROVENANCE_RENAMES"]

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
    """A JSON value: NumPy scalars and arrays to Python numbers and lists, a one-element array to its number."""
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
