"""The report of a batch of runs: one row per subject, failures first.

``hksmooth batch`` (and any script looping over subjects) gathers one
:class:`BatchRecord` per subject and calls :func:`batch_report`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputDataError
from . import figures
from .html import Report, Section, escape, figure_html, make_provenance, raw, table_html
from .volume import crop_box, display_planes

__all__ = ["BatchRecord", "batch_report", "volume_thumbnail"]


@dataclass(frozen=True)
class BatchRecord:
    """One subject of a batch.

    Attributes
    ----------
    subject : str
    status : str
        ``'ok'``, or anything else for a failure (``'failed'``, ``'error'``, ...).
    figures : dict
        Named numbers or short texts, one column each (name them with their
        units, e.g. ``{"effective FWHM (mm)": 6.9, "seconds": 1.2}``).
    thumbnail : bytes, optional
        A small PNG (see :func:`volume_thumbnail`).
    message : str
        What went wrong (or a note).
    link : str, optional
        Where this subject's own report is (a relative path or URL).
    """

    subject: str
    status: str
    figures: dict = field(default_factory=dict)
    thumbnail: bytes | None = None
    message: str = ""
    link: str | None = None

    @property
    def failed(self) -> bool:
        return self.status.strip().lower() != "ok"


def volume_thumbnail(img, mask=None, *, size_px: int = 160) -> bytes:
    """A small PNG of an image's first volume: the axial plane the volume report shows, cropped to the domain.

    The plane through the domain's centroid, or the fullest plane where that
    one holds little of the domain (see :func:`hksmooth.qc.volume.display_planes`).
    """
    data = np.asarray(np.asanyarray(img.dataobj), dtype=float)
    if data.ndim == 4:
        data = data[..., 0]
    if data.ndim == 3 and data.shape[2] == 1:
        data = data[..., 0]
    inside = np.asarray(mask, dtype=bool) if mask is not None else (np.isfinite(data) & (data != 0))
    if inside.shape != data.shape:
        raise InputDataError(f"mask shape {inside.shape} differs from the image's {data.shape}")
    if not inside.any():
        raise InputDataError("the image has no domain to show (no finite nonzero voxel and no mask)")
    box = crop_box(inside, 2)
    data, inside = data[box], inside[box]
    if data.ndim == 2:
        return figures.thumbnail(data, inside, size_px=size_px)
    centroid = np.round(np.argwhere(inside).mean(axis=0)).astype(int)
    k = int(display_planes(inside, centroid)[0][2])
    return figures.thumbnail(data[:, :, k], inside[:, :, k], size_px=size_px)


def batch_report(records, *, title: str = "hksmooth batch report", lead: str = "", provenance=None) -> Report:
    """A report with one row per subject: status, thumbnail, figures; failures first.

    Parameters
    ----------
    records : iterable of BatchRecord
    title, lead : str
    provenance : Provenance, optional
        Default: the command line, no input files.

    Returns
    -------
    Report
        Section ``subjects`` (table ``subjects-table``, one row per record,
        the failed ones first in their original order, then the others).
    """
    records = list(records)
    if not records:
        raise InputDataError("a batch report needs at least one record")
    for r in records:
        if not isinstance(r, BatchRecord):
            raise InputDataError(f"records must be BatchRecord, got {type(r).__name__}")
    if provenance is None:
        provenance = make_provenance()
    ordered = [r for r in records if r.failed] + [r for r in records if not r.failed]
    columns = []
    for r in ordered:
        for key in r.figures:
            if key not in columns:
                columns.append(key)
    rows = []
    for r in ordered:
        cls = "status-failed" if r.failed else "status-ok"
        thumb = figure_html(r.thumbnail, alt=f"thumbnail of {r.subject}", css_class="thumb") if r.thumbnail else ""
        subject = escape(r.subject)
        if r.link:
            subject = f'<a href="{escape(r.link)}">{subject}</a>'
        row = [raw(subject), raw(f'<span class="{cls}">{escape(r.status)}</span>'), raw(thumb)]
        row += [r.figures.get(c, "") for c in columns]
        row.append(r.message)
        rows.append(row)
    n_failed = sum(r.failed for r in records)
    body = table_html(["subject", "status", "thumbnail"] + columns + ["message"], rows, table_id="subjects-table")
    facts = (
        ("subjects", str(len(records))),
        ("succeeded", str(len(records) - n_failed)),
        ("failed", raw(f'<span class="{"status-failed" if n_failed else "status-ok"}">{n_failed}</span>')),
    )
    return Report(
        title=title,
        lead=lead or f"{len(records)} subject(s); failures are listed first.",
        facts=facts,
        sections=(Section("subjects", "Subjects", body),),
        provenance=provenance,
        kind="batch",
    )
