"""Quality-control reports: one self-contained HTML page per run.

* :func:`report` / :func:`volume_report`: a :func:`hksmooth.smooth_image` run
  (``hksmooth IMAGE --report run.html``);
* :func:`surface_report`: per-vertex smoothing on a surface
  (``hksmooth surface ... --report``);
* :func:`components_report`: the connected pieces of a mask
  (``hksmooth components ... --report``);
* :func:`cifti_report`: a dense CIFTI-2 file, structure by structure
  (``hksmooth cifti ... --report``);
* :func:`batch_report`: one row per subject of a batch of runs.

Pages embed their figures as PNG data URIs and need neither JavaScript nor a
network; :mod:`~hksmooth.qc.style` is the one look of every figure (also the
example gallery's).  matplotlib (and pyvista, for surfaces) are imported only
when a report is made.
"""

from .batch import BatchRecord, batch_report, volume_thumbnail
from .cifti import cifti_report
from .components import components_report
from .html import (
    REPORT_SUFFIXES,
    InputFile,
    Provenance,
    Report,
    Section,
    check_report_path,
    file_sha256,
    make_provenance,
    read_provenance,
)
from .render import RenderError
from .surface import surface_report
from .volume import report, volume_report

__all__ = [
    "report",
    "volume_report",
    "surface_report",
    "components_report",
    "cifti_report",
    "batch_report",
    "BatchRecord",
    "volume_thumbnail",
    "Report",
    "Section",
    "Provenance",
    "InputFile",
    "make_provenance",
    "file_sha256",
    "read_provenance",
    "check_report_path",
    "REPORT_SUFFIXES",
    "RenderError",
]
