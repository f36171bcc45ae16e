"""Cohorts on Dask distributed: many subjects, one domain and operator per distinct mask.

* :mod:`~hksmooth.cohort.batch`: :func:`smooth_cohort` (``hksmooth batch``),
  its manifest and restarts;
* :mod:`~hksmooth.cohort.manifest`: the manifest rows (:class:`CohortRecord`);
* :mod:`~hksmooth.cohort.cluster`: the Dask client (a local cluster by
  default, a scheduler by address, or the caller's client).
"""

from .batch import CohortProgress, CohortSummary, expand_inputs, read_input_list, smooth_cohort
from .cluster import cohort_client, dashboard_address, default_n_workers
from .manifest import COLUMNS, MANIFEST_NAME, STATUSES, CohortRecord, read_manifest, write_manifest

__all__ = [
    "smooth_cohort",
    "CohortSummary",
    "CohortProgress",
    "CohortRecord",
    "expand_inputs",
    "read_input_list",
    "cohort_client",
    "dashboard_address",
    "default_n_workers",
    "read_manifest",
    "write_manifest",
    "MANIFEST_NAME",
    "COLUMNS",
    "STATUSES",
]
