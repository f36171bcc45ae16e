"""Smoothing a cohort on Dask: one domain and operator per distinct mask, one task per subject.

:func:`smooth_cohort` reads no subject itself.  It builds, once per distinct
mask (by content) or surface, the domain with its eigenbasis or exact
operator (an :class:`~hksmooth.image.ImageSmoother` or a
:class:`~hksmooth.smoothing.HeatSmoother`), sends that object to every worker
once (``Client.scatter(..., broadcast=True)``), and submits one task per
input that names the input and output paths: the worker reads the subject,
smooths it with the shared object and writes the output atomically.  A worker
thread therefore holds one subject at a time plus the shared object, and no
image passes through the scheduler or the client.

A task that fails (corrupt file, wrong grid, NaN inside the domain) fails
alone: its row of the manifest says why and every other subject is done.  A
task whose worker dies is run again by Dask.  Outputs appear at their final
path only when complete (:func:`hksmooth.io.atomic_write`).  The manifest
(:mod:`hksmooth.cohort.manifest`) is written before the first task starts and
rewritten as tasks finish, so an interrupted batch leaves the rows of what
was done, and ``resume=True`` skips them.
"""

from __future__ import annotations

import glob
import json
import logging
import math
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..choices import DEFAULT_LAPLACIAN
from ..domains import Domain
from ..errors import HKSmoothError, InputDataError
from ..bandwidth import resolve_sigma
from ..image import ImageSmoother, smooth_image
from ..io import (
    InputFileError,
    OutputFileError,
    check_output_path,
    file_sha256,
    load_nifti,
    load_surface,
    load_vertex_data,
    nifti_output_name,
    nifti_sidecar,
    nifti_suffix,
    save_nifti,
    save_sidecar,
    save_vertex_data,
    vertex_output_name,
    write_all_or_none,
)
from ..io.cache import content_key
from ..io import atomic_write
from ..io.files import ProtectedFiles, temporary_files
from ..provenance import bids_fields, make_provenance, output_record, smoothing_provenance
from ..smoothing import HeatSmoother
from ..validation import check_bc, check_dtype, check_fwhm_convention, check_lumped, check_method, check_tol
from .cluster import check_not_starting_a_worker, cohort_client, import_distributed
from .manifest import MANIFEST_NAME, CohortRecord, read_manifest, records_as_dicts, write_manifest

__all__ = ["smooth_cohort", "CohortSummary", "CohortProgress", "expand_inputs", "read_input_list"]

logger = logging.getLogger(__name__)

#: the manifest is rewritten at most this often while tasks finish (and at the end)
MANIFEST_FLUSH_SECONDS = 1.0
#: times Dask runs a task again after an error raised out of it (a dead worker is retried anyway)
TASK_RETRIES = 1
#: times a subject is submitted in all when its worker died with the only copies of the shared
#: object (a one-worker cluster): the object is sent again and the subject resubmitted
TASK_ATTEMPTS = 3
_GLOB_CHARS = set("*?[")


# ------------------------------------------------------------------ inputs
def expand_inputs(inputs) -> list:
    """Paths from paths and glob patterns (``sub-*/anat/*.nii.gz``, ``**`` recursive), in order.

    A pattern's matches are sorted; a pattern that matches nothing is an
    error, a plain path is kept even if missing (its row fails).
    """
    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    out = []
    for item in inputs:
        text = os.fspath(item)
        if _GLOB_CHARS & set(text):
            matches = sorted(glob.glob(text, recursive=True))
            matches = [m for m in matches if not os.path.isdir(m)]
            if not matches:
                raise InputDataError(f"input pattern {text!r} matches no file; check the pattern and quote it")
            out.extend(Path(m) for m in matches)
        else:
            out.append(Path(text))
    if not out:
        raise InputDataError("no inputs given")
    seen = {}
    for p in out:
        key = os.path.abspath(p)
        if key in seen:
            raise InputDataError(f"input {p} is given twice (also as {seen[key]}); give each file once")
        seen[key] = p
    return out


def read_input_list(path):
    """Inputs of a list file: one path per line, optionally ``PATH<TAB>MASK``.

    Blank lines and lines starting with ``#`` are skipped; relative paths are
    relative to the list file's directory.  Names are taken exactly as
    written between the tabs: spaces inside or at either end belong to them.

    Returns
    -------
    inputs : list of Path
    masks : list of (Path or None)
        The mask of each line (``None`` where the line names none).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputFileError(f"input list {p}: no such file; check the path") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"input list {p}: cannot be read ({exc})") from None
    inputs, masks = [], []
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split("\t")  # a file name may end in a space: nothing is stripped
        if len(parts) > 2 or not parts[0]:
            raise InputFileError(f"input list {p}: line {line!r} must be PATH or PATH<TAB>MASK")
        inputs.append(p.parent / parts[0])
        masks.append(p.parent / parts[1] if len(parts) == 2 and parts[1] else None)
    if not inputs:
        raise InputFileError(f"input list {p}: lists no input")
    return inputs, masks


def _output_paths(inputs, out_dir: Path, tag: str, surface: bool, domain: str = "voxel"):
    """Output of each input in ``out_dir``, keeping the inputs' layout below their common directory."""
    parents = [os.path.dirname(os.path.abspath(p)) for p in inputs]
    common = os.path.commonpath(parents)
    outs, seen = [], {}
    for p, parent in zip(inputs, parents):
        name = vertex_output_name(p, tag, surface=False).name if surface else \
            nifti_output_name(p, tag, domain=domain).name
        out = out_dir / os.path.relpath(parent, common) / name
        out = Path(os.path.normpath(out))
        key = os.path.abspath(out)
        if key in seen:
            raise InputDataError(f"inputs {seen[key]} and {p} would both be written to {out}; rename one of them")
        seen[key] = p
        outs.append(out)
    return outs


def _refuse_protected(paths, outputs, manifest_path, protected: ProtectedFiles):
    """No output (nor the manifest) may be a file the batch reads: an input, a mask, a list, a report.

    ``--force`` replaces earlier outputs, never these: one input's output named like another
    input (``x.nii.gz`` and ``x_hksmooth-fwhm4.nii.gz`` smoothed into their own directory)
    would otherwise be overwritten and then smoothed again.
    """
    sidecars = [(src, nifti_sidecar(out)) for src, out in zip(paths, outputs) if nifti_suffix(out)]
    for src, out in [*zip(paths, outputs), *sidecars, (None, manifest_path)]:
        hit = protected.role_of(out)
        if hit is None:
            continue
        role, path = hit
        what = f"output {out} (of input {src})" if src is not None else f"the manifest {out}"
        same = "is that input itself" if src is not None and role == "input" and str(path) == str(src) else \
            f"is also the {role} {path}"
        raise OutputFileError(
            f"{what} {same}; an input, a mask, an input list or a report is never overwritten, even with "
            "--force: choose another output directory"
        )


def _given_outputs(inputs, outputs):
    """Explicit output paths, one per input: distinct, and none of them an input."""
    outputs = [Path(o) for o in outputs]
    if len(outputs) != len(inputs):
        raise InputDataError(f"outputs: {len(outputs)} given for {len(inputs)} inputs; give one per input")
    seen, sources = {}, {os.path.abspath(p) for p in inputs}
    for p, out in zip(inputs, outputs):
        key = os.path.abspath(out)
        if key in seen:
            raise InputDataError(f"inputs {seen[key]} and {p} would both be written to {out}; rename one of them")
        if key in sources:
            raise InputDataError(f"output {out} is an input; choose another output directory")
        seen[key] = p
    return outputs


# ---------------------------------------------------------- shared objects
def _write_sidecar(sidecar, provenance: dict):
    """The JSON sidecar of an output: ``(path, fields)``, the fields then the provenance (BIDS keys)."""
    path, fields = sidecar
    text = json.dumps({**fields, **bids_fields(provenance)}, indent=2) + "\n"
    atomic_write(Path(path), lambda tmp: Path(tmp).write_text(text, encoding="utf-8"), suffix=".json", force=True)


class _VolumeWork:
    """Smooths NIfTI files on one mask with a prebuilt :class:`ImageSmoother` (sent to the workers once).

    Without a smoother, each image is smoothed inside its own finite nonzero
    voxels by :func:`smooth_image` with ``options`` (no mask: nothing to share).
    ``parameters`` are the run's, for the provenance of each output.
    """

    def __init__(self, smoother: ImageSmoother | None = None, options: dict | None = None, parameters=None,
                 mask_inputs=(), command: str = "hksmooth.smooth_cohort"):
        self.smoother = smoother
        self.options = options
        self.parameters = dict(parameters or {})
        #: ``(role, path, sha256)`` of the mask, for the outputs' sidecars (hashed once, not per subject)
        self.mask_inputs = tuple(mask_inputs)
        #: the command line of the batch (the client's, not the worker's), for the sidecars
        self.command = command

    def smooth_file(self, src: Path, out: Path, sidecar=None, digest: str = "") -> dict:
        img, data = load_nifti(src, what="image")
        try:
            if self.smoother is not None:
                result = self.smoother.smooth(img, data=data)
            else:
                result = smooth_image(img, **self.options)
        except InputDataError as exc:
            raise InputDataError(f"image {src}: {exc}") from None
        report = result.hksmooth_report
        if sidecar is not None:  # before the output: an output that exists has its sidecar (resume skips both)
            _write_sidecar(sidecar, smoothing_provenance(report, **self.parameters))
            save_nifti(result, out, force=True)
            return _report_fields(report)
        # the default sidecar OUT.json beside the output, with the run's inputs: the image and its sidecar,
        # or neither
        run = make_provenance(command=self.command, inputs=[("image", src, digest), *self.mask_inputs])
        with write_all_or_none():
            save_nifti(result, out, force=True)
            save_sidecar(out, output_record(report, run=run, output=out, **self.parameters), force=True)
        return _report_fields(report)


class _SurfaceWork:
    """Smooths per-vertex data files of one surface with a prebuilt :class:`HeatSmoother`."""

    def __init__(self, smoother: HeatSmoother, vertices, faces, mesh: str, laplacian: str, parameters=None):
        self.smoother = smoother
        self.vertices = vertices
        self.faces = faces
        self.mesh = mesh
        self.laplacian = laplacian
        self.parameters = dict(parameters or {})

    def smooth_file(self, src: Path, out: Path, sidecar=None, digest: str = "") -> dict:
        vd = load_vertex_data(src, n_vertices=len(self.vertices), mesh_name=self.mesh)
        try:
            result, info = self.smoother.smooth(vd.values)
        except InputDataError as exc:
            raise InputDataError(f"data {src}: {exc}") from None
        fields = {
            "sigma": self.smoother.sigma, "bc": info.bc, "mass": info.mass, "method": info.method,
            "error_bound": float(np.max(info.error_estimate)),
        }
        meta = smoothing_provenance(info, sigma=self.smoother.sigma, laplacian=self.laplacian, **self.parameters,
                                    mesh=Path(self.mesh).name, data=src.name)
        if sidecar is not None:
            _write_sidecar(sidecar, meta)
        save_vertex_data(out, result, names=vd.names, meta=meta, vertices=self.vertices, faces=self.faces, force=True)
        return fields


def _report_fields(report) -> dict:
    return {"sigma": report.sigma, "bc": report.bc, "mass": report.mass, "method": report.method,
            "error_bound": float(report.error_estimate)}


@dataclass(frozen=True)
class _Job:
    input: str
    output: str
    #: resume: the earlier row's record of the input and of the output it wrote; the job is skipped
    #: only when the input still has this hash and the output still has this size and hash
    expected_sha256: str = ""
    expected_output_bytes: int | None = None
    expected_output_sha256: str = ""
    sidecar: str = ""  # a JSON sidecar written with the output (hksmooth bids): its path,
    sidecar_fields: str = ""  # and its fields before the provenance (JSON text)

    @property
    def resumed(self) -> bool:
        return bool(self.expected_sha256)


def _stale(job: _Job, digest: str) -> str:
    """Why the earlier output of a resumed job cannot be kept (empty: it can)."""
    if digest != job.expected_sha256:
        return "redone: the input changed since the earlier run"
    if not job.expected_output_sha256 or job.expected_output_bytes is None:
        return "redone: the earlier manifest recorded no size and hash of the output"
    try:
        size = os.path.getsize(job.output)
    except OSError:
        return "redone: the output was missing"
    sidecar = job.sidecar or (str(nifti_sidecar(job.output)) if nifti_suffix(job.output) else "")
    if sidecar and not os.path.exists(sidecar):
        return "redone: the output's JSON sidecar was missing"
    if size != job.expected_output_bytes:
        return f"redone: the output had {size} bytes, the earlier run wrote {job.expected_output_bytes}"
    if file_sha256(job.output, what="output") != job.expected_output_sha256:
        return "redone: the output's content changed since the earlier run"
    return ""


def run_job(job: _Job, work) -> dict:
    """Run one input on a worker: hash, (skip,) read, smooth, write.  Never raises for a bad input.

    A resumed job is skipped only when its input and its output are still
    what the earlier run recorded (the whole input's SHA-256, the output's
    size and SHA-256); otherwise it is smoothed again and its row says why.
    """
    t0 = time.perf_counter()
    digest = ""
    try:
        digest = file_sha256(job.input, what="input")
        why = _stale(job, digest) if job.resumed else ""
        if job.resumed and not why:
            return {"status": "skipped", "input_sha256": digest}
        sidecar = (job.sidecar, json.loads(job.sidecar_fields or "{}")) if job.sidecar else None
        fields = work.smooth_file(Path(job.input), Path(job.output), sidecar=sidecar, digest=digest)
        written = {"output_bytes": os.path.getsize(job.output),
                   "output_sha256": file_sha256(job.output, what="output")}
        return {"status": "done", "input_sha256": digest, "seconds": time.perf_counter() - t0, "message": why,
                **fields, **written}
    except HKSmoothError as exc:
        message = str(exc)
    except MemoryError:
        message = "out of memory on the worker; give the workers more memory or use fewer threads per worker"
    except Exception as exc:  # an internal error fails this input, not the batch
        message = f"internal error: {type(exc).__name__}: {exc} (please report it)"
    return {"status": "failed", "message": message, "input_sha256": digest, "seconds": time.perf_counter() - t0}


# ----------------------------------------------------------------- results
@dataclass(frozen=True)
class CohortProgress:
    """Where a batch stands: counts of inputs and an estimated time to the end (seconds, NaN until known)."""

    done: int
    failed: int
    skipped: int
    total: int
    elapsed: float
    eta: float

    @property
    def remaining(self) -> int:
        return self.total - self.done - self.failed - self.skipped


@dataclass(frozen=True)
class CohortSummary:
    """The result of :func:`smooth_cohort`: one :class:`CohortRecord` per input, in input order.

    A sequence of records (``len``, indexing, iteration); :meth:`to_frame`
    gives a pandas DataFrame when pandas is installed.

    Attributes
    ----------
    records : tuple of CohortRecord
    manifest : Path
        The manifest written in the output directory.
    elapsed : float
        Wall-clock seconds of the batch.
    earlier : tuple of CohortRecord
        Rows of an earlier batch (``resume``) for inputs not given now: the
        manifest keeps them after :attr:`records`, so that it lists
        ``len(records) + len(earlier)`` rows.
    """

    records: tuple
    manifest: Path
    elapsed: float = 0.0
    earlier: tuple = ()

    def __len__(self):
        return len(self.records)

    def __iter__(self):
        return iter(self.records)

    def __getitem__(self, i):
        return self.records[i]

    def count(self, status: str) -> int:
        """Inputs with this status (``'done'``, ``'skipped'``, ``'failed'``, ``'pending'``)."""
        return sum(r.status == status for r in self.records)

    @property
    def failed(self) -> list:
        """The records of the inputs that failed."""
        return [r for r in self.records if r.status == "failed"]

    @property
    def ok(self) -> bool:
        """Whether every input has its output (done now or skipped as already done)."""
        return all(r.ok for r in self.records)

    @property
    def redone(self) -> list:
        """The records of resumed inputs smoothed again (their input or output changed; ``message`` says which)."""
        return [r for r in self.records if r.status == "done" and r.message.startswith("redone:")]

    def describe(self) -> str:
        """One line: counts by status (they add up to the rows of the manifest) and where the manifest is."""
        parts = []
        for s in ("done", "skipped", "failed", "pending"):
            if self.count(s):
                redone = len(self.redone) if s == "done" else 0
                parts.append(f"{self.count(s)} {s}" + (f" ({redone} redone: input or output changed)" if redone
                                                         else ""))
        text = f"{len(self)} inputs: {', '.join(parts) or 'none'} in {self.elapsed:.1f} s"
        if self.earlier:
            text += f"; {len(self.earlier)} more rows of an earlier batch for inputs not given now"
        return text + f" (manifest {self.manifest})"

    def to_frame(self):
        """The records as a ``pandas.DataFrame`` (pandas is not a dependency of hksmooth)."""
        try:
            import pandas as pd
        except ImportError as exc:
            raise ImportError("CohortSummary.to_frame needs pandas: pip install pandas") from exc
        return pd.DataFrame(records_as_dicts(self.records))


# --------------------------------------------------------------- the batch
def _options_text(**options) -> str:
    """``key=value`` pairs (sorted) of the options that determine an output."""
    def fmt(v):
        return f"{v:.10g}" if isinstance(v, float) else str(v)
    return " ".join(f"{k}={fmt(v)}" for k, v in sorted(options.items()))


def _mask_key(mask, threshold):
    """``(key, mask_object)``: a content hash of a mask given as a path, an image or an array."""
    import nibabel as nib

    if isinstance(mask, (str, os.PathLike)):
        img, data = load_nifti(mask, what="mask")
        obj, affine = img, img.affine
    elif isinstance(mask, nib.spatialimages.SpatialImage):
        obj, affine, data = mask, mask.affine, np.asanyarray(mask.dataobj)
    else:
        obj = data = np.asarray(mask)
        affine = np.eye(4)
    key = content_key({"affine": np.round(np.asarray(affine, float), 6).tolist(), "threshold": threshold}, data)
    return key, obj


def _earlier_rows(manifest_path: Path, out_dir: Path, *, resume: bool, force: bool) -> dict:
    """The rows of an earlier batch's manifest by input (``resume``), or ``{}``.

    Without ``resume`` or ``force`` an earlier manifest is refused, unless
    it records nothing done (every row ``pending``: a batch that died before
    finishing any subject), which blocks nothing.
    """
    if not manifest_path.exists():
        return {}
    if resume:
        return {os.path.abspath(r.input): r for r in read_manifest(manifest_path)}
    if force:
        return {}
    try:
        rows = read_manifest(manifest_path)
    except InputFileError:
        rows = None
    if rows is not None and all(r.status == "pending" for r in rows):
        logger.info("cohort: %s records no finished subject (an earlier batch that did nothing); replacing it",
                    manifest_path)
        return {}
    raise OutputFileError(
        f"output directory {out_dir}: holds the manifest of an earlier batch; use --resume (resume=True) "
        "to continue it, --force to start again, or another directory"
    )


def _per_input_masks(mask, n):
    if isinstance(mask, (list, tuple)):
        if len(mask) != n:
            raise InputDataError(f"mask: {len(mask)} masks given for {n} inputs; give one mask, or one per input")
        return list(mask)
    return [mask] * n


def smooth_cohort(
    inputs,
    out_dir,
    *,
    sigma=None,
    fwhm=None,
    mask=None,
    mask_threshold=None,
    surface=None,
    laplacian: str = DEFAULT_LAPLACIAN,
    bc: str = "neumann",
    method: str = "auto",
    n_eigs=None,
    tol: float = 1e-6,
    lumped=None,
    connectivity: int = 6,
    dtype=np.float64,
    output_dtype=None,
    domain: str = "voxel",
    edge_length=None,
    basis_cache: bool = False,
    cache_dir=None,
    client=None,
    scheduler=None,
    n_workers=None,
    resume: bool = False,
    force: bool = False,
    progress=None,
    fwhm_convention: str = "effective",
    allow_truncation: bool = False,
    outputs=None,
    sidecars=None,
    protect=(),
) -> CohortSummary:
    """Heat-kernel smoothing of many subjects on Dask, with a manifest and restarts.

    Parameters
    ----------
    inputs : str, Path or sequence of them
        NIfTI images (or, with ``surface``, per-vertex data files); glob
        patterns are expanded (:func:`expand_inputs`).
    out_dir : str or Path
        Output directory (created if missing).  Outputs are named as
        ``hksmooth`` names them (``STEM_hksmooth-fwhm6.nii.gz``), in the
        inputs' layout below their common directory; ``manifest.tsv`` lists
        every input (:mod:`hksmooth.cohort.manifest`).
    sigma, fwhm : float
        Bandwidth: diffusion time (length^2) or full width at half maximum
        (length); exactly one.  On voxel masks ``fwhm`` is calibrated to the
        grid per ``fwhm_convention``, as :func:`hksmooth.smooth_image` does;
        on a surface it maps by the continuum law.
    mask : path, nibabel image, ndarray, or a list of them, optional
        The domain of every input, or one mask per input.  The domain and its
        operator or eigenbasis are built once per distinct mask (by content)
        and sent to each worker once.  Without a mask, each image is smoothed
        inside its own finite nonzero voxels (nothing is shared).
    mask_threshold : float, optional
        Take ``mask > mask_threshold`` (see :func:`hksmooth.smooth_image`).
    surface : path or (vertices, faces), optional
        A triangle surface: the inputs are per-vertex data files of it,
        smoothed with one :class:`~hksmooth.smoothing.HeatSmoother` (one
        eigenbasis for the spectral method).
    laplacian : {'robust', 'cotan'}
        Surface operators (default ``'robust'``, the monotone intrinsic-Delaunay
        pair; see :meth:`hksmooth.Domain.from_mesh`).
    bc, method, n_eigs, tol, lumped, connectivity, dtype, output_dtype, domain, edge_length, basis_cache, cache_dir,
    allow_truncation
        As in :func:`hksmooth.smooth_image` (``dtype`` is the exact method's
        arithmetic, ``output_dtype`` the type of the output images, by
        default the input's precision; ``domain='tet'`` meshes each mask once).
    client : distributed.Client, optional
        Run on this client's cluster (left open).
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:port``).
    n_workers : int, optional
        Size of the local cluster started (and stopped) when neither
        ``client`` nor ``scheduler`` is given (default: one worker per CPU).
    fwhm_convention : {'effective', 'continuum'}
        What ``fwhm`` means on voxel masks (see :func:`hksmooth.smooth_image`).
    resume : bool
        Skip the inputs whose output exists with a ``done``/``skipped`` row of
        the manifest in ``out_dir`` for the same options and input content.
    force : bool
        Overwrite existing outputs and start a new manifest.  An output (or
        the manifest) that is an input, a mask, the surface or a file in
        ``protect`` is refused even so.
    progress : callable, optional
        ``progress(CohortProgress)`` called as inputs finish.
    outputs : sequence of path, optional
        The output of each input (default: named as ``hksmooth`` names them,
        see ``out_dir``); ``hksmooth bids`` gives BIDS derivative names.
    sidecars : sequence of ``(path, dict)`` or None, optional
        Per input, a JSON sidecar written beside its output (before it, so
        that an output that exists has its sidecar): the dict's fields, then
        the output's provenance (:func:`hksmooth.provenance.smoothing_provenance`
        with BIDS keys: ``Sigma``, ``FWHM``, ``Method``, ``BoundaryCondition``,
        ``ErrorBound``, ...).  Without them every NIfTI output gets its
        sidecar ``OUT.json`` (:func:`hksmooth.provenance.output_record`: the
        provenance and the run's inputs with their SHA-256).
    protect : iterable of (role, path)
        Other files that no output may replace (``('input list',
        'subjects.txt')``, ``('report', 'batch.html')``).

    Returns
    -------
    CohortSummary
        One record per input (status ``done``, ``skipped``, ``failed`` with a
        message); bad inputs fail alone, they never stop the batch.

    Raises
    ------
    InputDataError, InputFileError, OutputFileError
        Bad options, a bad shared mask or surface, outputs that exist
        (without ``force`` or ``resume``): raised before any subject is read.
    KeyboardInterrupt
        After cancelling the tasks, stopping the cluster and writing the
        manifest (unfinished rows ``pending``).
    """
    t_start = time.perf_counter()
    check_not_starting_a_worker()
    # ---- check: the options (cheap checks first), then the inputs and where their outputs go
    opts = _check_cohort_options(sigma=sigma, fwhm=fwhm, fwhm_convention=fwhm_convention, bc=bc, tol=tol,
                                 lumped=lumped, method=method, dtype=dtype, n_eigs=n_eigs, mask=mask, surface=surface,
                                 output_dtype=output_dtype, laplacian=laplacian)
    paths = expand_inputs(inputs)
    out_dir, outputs, sidecar_of = _plan_outputs(paths, out_dir, outputs, sidecars, tag=opts.tag,
                                                 surface=surface is not None, domain=domain)
    manifest_path = out_dir / MANIFEST_NAME
    _refuse_protected(paths, outputs, manifest_path, _protected_files(paths, mask=mask, surface=surface,
                                                                       protect=protect))
    earlier = _earlier_rows(manifest_path, out_dir, resume=resume, force=force)  # what an earlier run left
    # ---- build the domains and plan them: one shared object per distinct mask (or the surface)
    parameters = {"fwhm": fwhm}
    command = make_provenance().command  # this process's command line, for the outputs' sidecars
    if surface is not None:
        groups, works, options, failed = _surface_works(
            surface, len(paths), opts, method=method, n_eigs=n_eigs, laplacian=laplacian, basis_cache=basis_cache,
            cache_dir=cache_dir, allow_truncation=allow_truncation, parameters=parameters)
    else:
        groups, works, options, failed = _volume_works(
            _per_input_masks(mask, len(paths)), opts, method=method, n_eigs=n_eigs, connectivity=connectivity,
            domain=domain, edge_length=edge_length, mask_threshold=mask_threshold, fwhm_convention=fwhm_convention,
            output_dtype=output_dtype, basis_cache=basis_cache, cache_dir=cache_dir,
            allow_truncation=allow_truncation, parameters=parameters, command=command)
    # ---- plan the rows: skip (resume), to do, or failed by a bad mask; refuse outputs in the way
    records, jobs = _plan_rows(paths, outputs, groups, works, options, failed, earlier, sidecar_of,
                               sigma=opts.sigma, bc=opts.bc, force=force)
    kept = _prepare_output_directories(out_dir, outputs, manifest_path, earlier, paths)

    def save():
        write_manifest(manifest_path, records + kept)

    # ---- solve and write: one task per subject on Dask, the manifest as they finish
    n_skip = sum(1 for j in jobs.values() if j.resumed)
    logger.info(
        "cohort: %d inputs in %d group(s), %d to smooth, %d to check for resume, %d failed before starting; "
        "sigma %g, outputs in %s",
        len(paths), len(works), len(jobs) - n_skip, n_skip, sum(r.status == "failed" for r in records),
        opts.sigma, out_dir,
    )
    if jobs:  # the manifest is first written once the cluster is up: a batch that never started leaves none
        _run(jobs, groups, works, records, save, progress, client, scheduler, n_workers, t_start)
    save()
    _remove_stale_temporaries(outputs)
    summary = CohortSummary(records=tuple(records), manifest=manifest_path, elapsed=time.perf_counter() - t_start,
                            earlier=tuple(kept))
    logger.info("cohort: %s", summary.describe())
    return summary


class _CohortOptions(NamedTuple):
    """The checked options of :func:`smooth_cohort` that every stage after the check reads."""

    #: the bandwidth by the continuum law (surfaces, and the manifest's rows before a run)
    sigma: float
    #: the bandwidth's part of the output names (``fwhm6``, ``sigma2.5``)
    tag: str
    #: the bandwidth as images get it (``{'sigma': s}`` or ``{'fwhm': f, 'fwhm_convention': c}``): a FWHM is
    #: calibrated to each mask's grid, as :func:`hksmooth.smooth_image` does
    image_bandwidth: dict
    bc: str
    tol: float
    lumped: bool | None
    dtype: np.dtype
    #: the options every output's manifest text records (with the domain's own)
    common: dict


def _check_cohort_options(*, sigma, fwhm, fwhm_convention, bc, tol, lumped, method, dtype, n_eigs, mask, surface,
                          output_dtype, laplacian) -> _CohortOptions:
    """Check stage of :func:`smooth_cohort`: the options, before any file is read (the first problem raises)."""
    sigma = resolve_sigma(sigma, fwhm)  # the continuum law: surfaces, and the rows before a run
    tag = f"fwhm{fwhm:g}" if fwhm is not None else f"sigma{sigma:g}"
    image_bandwidth = {"sigma": sigma} if fwhm is None else {
        "fwhm": float(fwhm), "fwhm_convention": check_fwhm_convention(fwhm_convention)}
    bc = check_bc(bc)
    tol = check_tol(tol)
    lumped = check_lumped(lumped)
    check_method(method)
    dtype = check_dtype(dtype)
    if method == "exact" and n_eigs is not None:
        raise InputDataError("n_eigs applies to the spectral method only (the exact method uses no modes)")
    if surface is not None and mask is not None:
        raise InputDataError("give mask (NIfTI inputs) or surface (per-vertex data inputs), not both")
    if surface is not None and output_dtype is not None:
        raise InputDataError("output_dtype is the type of NIfTI outputs; surface data have their own formats")
    if laplacian not in ("cotan", "robust"):
        raise InputDataError(f"laplacian must be 'cotan' or 'robust', got {laplacian!r}")
    common = {"sigma": sigma, "bc": bc, "method": method, "tol": tol, "n_eigs": n_eigs,
              "mass": {None: "default", True: "lumped", False: "consistent"}[lumped]}
    return _CohortOptions(sigma, tag, image_bandwidth, bc, tol, lumped, dtype, common)


def _plan_outputs(paths, out_dir, outputs, sidecars, *, tag: str, surface: bool, domain: str):
    """``(out_dir, outputs, sidecar_of)``: the output directory, each input's output and its sidecar.

    Outputs are named as ``hksmooth`` names them (:func:`_output_paths`)
    unless given; ``sidecar_of`` is, per input, ``(path, JSON text)`` of a
    sidecar given with it, or ``('', '')``.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputFileError(f"output directory {out_dir}: is a file; give a directory")
    if outputs is None:
        outputs = _output_paths(paths, out_dir, tag, surface, domain)
    else:
        outputs = _given_outputs(paths, outputs)
    if sidecars is not None and len(sidecars) != len(paths):
        raise InputDataError(f"sidecars: {len(sidecars)} given for {len(paths)} inputs; give one (or None) per input")
    sidecar_of = [(str(s[0]), json.dumps(s[1])) if s is not None else ("", "")
                  for s in (sidecars or [None] * len(paths))]
    return out_dir, outputs, sidecar_of


def _protected_files(paths, *, mask=None, surface=None, protect=()) -> ProtectedFiles:
    """The files no output may replace: the inputs, the mask files, a mesh file and ``protect``'s."""
    protected = ProtectedFiles(("input", p) for p in paths)
    for m in (mask if isinstance(mask, (list, tuple)) else [mask]):
        if isinstance(m, (str, os.PathLike)):
            protected.add("mask", m)
    if isinstance(surface, (str, os.PathLike)):  # a mesh file (hksmooth bids gives the mesh's arrays)
        protected.add("surface", surface)
    for role, path in protect:
        protected.add(role, path)
    return protected


def _surface_works(surface, n_inputs: int, opts: _CohortOptions, *, method, n_eigs, laplacian, basis_cache,
                   cache_dir, allow_truncation, parameters):
    """Build stage for per-vertex data: the surface's domain and its :class:`HeatSmoother`, shared by every input.

    ``surface`` is a mesh file or ``(vertices, faces)``.  Returns
    ``(groups, works, options, failed)`` as :func:`_volume_works` does (one
    group; nothing fails before the run).
    """
    if isinstance(surface, tuple):  # (vertices, faces) in memory, e.g. a template's midthickness
        vertices, faces = np.asarray(surface[0], dtype=float), np.asarray(surface[1])
        mesh_name = "the given surface"
    else:
        vertices, faces = load_surface(surface)
        mesh_name = str(surface)
    key = content_key({"laplacian": laplacian}, vertices, faces)
    text = _options_text(**opts.common, surface=key[:16], laplacian=laplacian, precision=opts.dtype.name)
    try:
        dom = Domain.from_mesh(vertices, faces, laplacian=laplacian)
    except HKSmoothError as exc:
        raise type(exc)(f"mesh {mesh_name}: {exc}") from None
    heat = HeatSmoother(dom, opts.sigma, method=method, bc=opts.bc, lumped=opts.lumped, tol=opts.tol, n_eigs=n_eigs,
                        dtype=opts.dtype, cache=basis_cache, cache_dir=cache_dir, allow_truncation=allow_truncation)
    work = _SurfaceWork(heat, vertices, faces, mesh_name, laplacian, parameters)
    return [key] * n_inputs, {key: work}, {key: text}, {}


def _volume_works(masks, opts: _CohortOptions, *, method, n_eigs, connectivity, domain, edge_length, mask_threshold,
                  fwhm_convention, output_dtype, basis_cache, cache_dir, allow_truncation, parameters, command):
    """Build stage for NIfTI inputs: one :class:`_VolumeWork` per distinct mask (by content), built once.

    ``masks`` holds each input's mask (a path, image or array; None: the
    image's own finite nonzero voxels, nothing shared).  Returns ``(groups,
    works, options, failed)``: each input's group key, the work of each
    group, its options text (the manifest's ``options``), and the message
    of each group whose mask is bad (its inputs fail; every group bad
    raises :class:`~hksmooth.errors.InputDataError`).
    """
    image_options = dict(bc=opts.bc, method=method, n_eigs=n_eigs, tol=opts.tol, lumped=opts.lumped,
                         connectivity=connectivity, dtype=opts.dtype, domain=domain, edge_length=edge_length,
                         allow_truncation=allow_truncation, output_dtype=output_dtype)
    volume_opts = dict(opts.common, connectivity=connectivity, precision=opts.dtype.name, domain=domain,
                       edge_length=edge_length, mask_threshold=mask_threshold)
    if "fwhm" in opts.image_bandwidth:
        volume_opts["fwhm_convention"] = fwhm_convention
    if output_dtype is not None:  # an option that changes the output (absent: as before, for resume)
        volume_opts["output_dtype"] = output_dtype
    groups, works, options = [], {}, {}
    failed, keys_of = {}, {}  # keys_of: a mask object or path -> its key, so each is read once
    for m in masks:
        if m is None:
            key = "own"
            if key not in works:
                works[key] = _VolumeWork(options=dict(image_options, **opts.image_bandwidth), parameters=parameters,
                                         command=command)
                options[key] = _options_text(**volume_opts, mask="own")
            groups.append(key)
            continue
        named = isinstance(m, (str, os.PathLike))
        ident = os.path.abspath(m) if named else id(m)
        if ident not in keys_of:
            try:
                keys_of[ident] = _mask_key(m, mask_threshold)
            except HKSmoothError as exc:
                keys_of[ident] = (f"bad:{m}", None)
                failed[f"bad:{m}"] = str(exc)
        key, obj = keys_of[ident]
        if key not in works and key not in failed:
            try:
                smoother = ImageSmoother(obj, **opts.image_bandwidth, mask_threshold=mask_threshold,
                                         basis_cache=basis_cache, cache_dir=cache_dir,
                                         source=f"mask {m}" if named else "the mask", **image_options)
            except HKSmoothError as exc:
                failed[key] = f"mask {m}: {exc}" if named else str(exc)
            else:
                mask_inputs = [("mask", str(m), file_sha256(m, what="mask"))] if named else []
                works[key] = _VolumeWork(smoother, parameters=parameters, mask_inputs=mask_inputs, command=command)
                options[key] = _options_text(**volume_opts, mask=key[:16])
        groups.append(key)
    if failed and all(g in failed for g in groups):
        raise InputDataError(next(iter(failed.values())))
    return groups, works, options, failed


def _plan_rows(paths, outputs, groups, works, options, failed, earlier, sidecar_of, *, sigma, bc, force: bool):
    """``(records, jobs)``: the manifest's row of every input and the job of each one to run.

    A row whose earlier record (``earlier``, by absolute input path) is done
    with the same options and output becomes a job to check on the worker
    (skipped there only if the input and the output are still as recorded);
    an input of a failed group is a failed row; the others are pending jobs.
    An output (or its sidecar) that exists and is not this manifest's row's
    raises :class:`~hksmooth.io.OutputFileError`, unless ``force``.
    """
    records, jobs, in_the_way = [], {}, []
    for i, (src, out, key) in enumerate(zip(paths, outputs, groups)):
        base = CohortRecord(input=str(src), output=str(out), sigma=sigma, bc=bc, options=options.get(key, ""))
        if key not in works:
            records.append(base.updated(status="failed", message=failed[key]))
            continue
        old = earlier.get(os.path.abspath(src))
        if old is not None and old.ok and old.options == base.options and os.path.abspath(old.output) == \
                os.path.abspath(out) and old.input_sha256:
            # checked on the worker: skipped only if the input and the output are still as recorded
            records.append(old.updated(input=str(src), output=str(out)))
            jobs[i] = _Job(str(src), str(out), expected_sha256=old.input_sha256,
                           expected_output_bytes=old.output_bytes, expected_output_sha256=old.output_sha256,
                           sidecar=sidecar_of[i][0], sidecar_fields=sidecar_of[i][1])
            continue
        mine = old is not None and os.path.abspath(old.output) == os.path.abspath(out)
        if not force and not mine:
            in_the_way += [p for p in (out, nifti_sidecar(out) if nifti_suffix(out) else None)
                           if p is not None and p.exists()]
        records.append(base)
        jobs[i] = _Job(str(src), str(out), sidecar=sidecar_of[i][0], sidecar_fields=sidecar_of[i][1])
    if in_the_way:
        raise OutputFileError(
            f"output {in_the_way[0]}: already exists" + (f" (and {len(in_the_way) - 1} more)" if len(in_the_way) > 1
                                                         else "")
            + "; use --force to overwrite, --resume to continue the batch that wrote it, or another directory"
        )
    return records, jobs


def _prepare_output_directories(out_dir: Path, outputs, manifest_path: Path, earlier: dict, paths) -> list:
    """Create the output directories; the earlier manifest's rows of inputs not given now (kept in it)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for d in sorted({o.parent for o in outputs}):
        d.mkdir(parents=True, exist_ok=True)
    check_output_path(manifest_path, force=True)
    this = {os.path.abspath(p) for p in paths}
    kept = [r for k, r in earlier.items() if k not in this]  # rows of an earlier batch's other inputs
    if kept:
        logger.info(  # the summary says so too (describe); hksmooth bids fills one manifest group by group
            "cohort: the manifest keeps %d row(s) of an earlier batch for inputs not given now (first: %s)",
            len(kept), kept[0].input,
        )
    return kept


def _run(jobs, groups, works, records, save, progress, client, scheduler, n_workers, t_start):
    distributed = import_distributed()
    token = uuid.uuid4().hex[:8]
    counts = {"done": 0, "failed": 0, "skipped": 0}
    counts["failed"] = sum(r.status == "failed" for r in records)
    total = len(records)
    with cohort_client(client, scheduler=scheduler, n_workers=n_workers) as c:
        save()  # before the first task: an interrupted batch leaves the rows of what it did
        t_run = time.perf_counter()
        shared = {}
        for key in sorted({groups[i] for i in jobs}):
            # sent to every worker once; each task names it instead of carrying it
            shared[key] = c.scatter(works[key], broadcast=True, hash=False)
        futures, attempts = {}, {}

        def submit(i):
            attempts[i] = attempts.get(i, 0) + 1
            fut = c.submit(run_job, jobs[i], shared[groups[i]], key=f"hksmooth-batch-{token}-{i}-{attempts[i]}",
                           pure=False, retries=TASK_RETRIES)
            futures[fut] = i
            return fut

        for i in jobs:
            submit(i)
        last_save = time.perf_counter()
        n_work = 0
        try:
            pending = distributed.as_completed(list(futures))
            for fut in pending:
                i = futures.pop(fut)
                try:
                    res = fut.result()
                except Exception as exc:  # the task itself never raises: a lost worker, a cancelled task
                    key = groups[i]
                    if shared[key].status != "finished" and attempts[i] < TASK_ATTEMPTS:
                        # every worker holding the shared object died: send it again, run the subject again
                        logger.warning("the workers holding the shared domain were lost; sending it again")
                        shared[key] = c.scatter(works[key], broadcast=True, hash=False)
                    if fut.status == "cancelled" and attempts[i] < TASK_ATTEMPTS:
                        pending.add(submit(i))
                        continue
                    res = {"status": "failed", "message": f"the worker running it failed ({type(exc).__name__}: "
                                                          f"{exc}); run again with --resume"}
                records[i] = _merge(records[i], res)
                counts[res["status"]] += 1
                if res["status"] != "skipped":
                    n_work += 1
                fut.release()
                now = time.perf_counter()
                if now - last_save >= MANIFEST_FLUSH_SECONDS:
                    save()
                    last_save = now
                if progress is not None:
                    remaining = total - sum(counts.values())
                    rate = n_work / max(now - t_run, 1e-9)
                    eta = remaining / rate if n_work else math.nan
                    progress(CohortProgress(done=counts["done"], failed=counts["failed"], skipped=counts["skipped"],
                                            total=total, elapsed=now - t_start, eta=eta))
        except BaseException:
            c.cancel(list(futures))
            for i in futures.values():
                if records[i].status == "pending":  # a row to check for resume keeps its earlier status
                    records[i] = records[i].updated(message="not run: the batch was interrupted")
            save()
            raise
        finally:
            for fut in shared.values():
                fut.release()


def _merge(record: CohortRecord, res: dict) -> CohortRecord:
    status = res["status"]
    if status == "skipped":  # the earlier run's row, still valid
        return record.updated(status="skipped", message="", input_sha256=res["input_sha256"])
    changes = {k: res[k] for k in ("sigma", "bc", "mass", "method", "error_bound", "seconds") if k in res}
    # a failed row names no output: whatever an earlier run wrote there is not this row's
    return record.updated(status=status, message=res.get("message", ""), input_sha256=res.get("input_sha256", ""),
                          output_bytes=res.get("output_bytes"), output_sha256=res.get("output_sha256", ""),
                          **changes)


def _remove_stale_temporaries(outputs):
    """Temporary files of :func:`hksmooth.io.atomic_write` left by workers that were killed mid-write."""
    for out in outputs:
        for tmp in temporary_files(out):
            try:
                os.unlink(tmp)
            except OSError:
                pass
