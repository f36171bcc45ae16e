"""``hksmooth batch``: smooth a cohort on Dask, with a manifest and restarts.

``hksmooth batch INPUT... (--sigma S | --fwhm F) [--mask MASK] -o OUTDIR``
smooths every input (paths or glob patterns, or ``--list FILE``) with one
domain and operator per distinct mask, on a local Dask cluster started and
stopped by the command (``--workers N``), or on a running cluster given by
``--scheduler tcp://host:port``.  ``--surface MESH --data A B ...`` smooths
per-vertex data files of one surface (one eigenbasis for all).  Outputs are
named as ``hksmooth`` names them, in OUTDIR, and ``OUTDIR/manifest.tsv`` has
one row per input.  A bad input fails alone (its row says why; exit 2 at
the end); ``--resume`` skips what an earlier run of the same batch did.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from pathlib import Path

from hksmooth.choices import DEFAULT_LAPLACIAN

from .main import (
    EXIT_OK,
    EXIT_USAGE,
    Terminated,
    UsageError,
    interrupted_exit_code,
    add_basis_cache_arguments,
    add_dtype_argument,
    add_fwhm_convention_argument,
    add_method_arguments,
    fwhm_float,
    add_report_argument,
    check_report_argument,
    smoothing_options,
    positive_float,
    positive_int,
    register_subcommand,
)

__all__ = ["build", "run", "add_cohort_arguments", "cohort_options", "run_cohort"]


def build(p):
    p.description = (
        "Heat-kernel smoothing of a cohort on Dask: one domain and operator (or eigenbasis) per distinct "
        "mask, sent to every worker once; one task per subject, read and written by the workers. Writes "
        "the outputs and OUTDIR/manifest.tsv (one row per input: status, method, error bound, seconds)."
    )
    p.epilog = (
        "Examples: hksmooth batch 'sub-*/anat/*_T1w.nii.gz' --mask mask.nii.gz --fwhm 6 -o smoothed; "
        "hksmooth batch --list subjects.txt --fwhm 6 --mask mask.nii.gz -o smoothed --scheduler tcp://node1:8786; "
        "hksmooth batch --surface lh.white --data s1.thickness s2.thickness --fwhm 10 -o thick10. "
        "Exit codes: 0 all done, 2 bad usage or some inputs failed (see the manifest), 130 interrupted "
        "(SIGINT), 143 terminated (SIGTERM, e.g. a batch system's time limit)."
    )
    p.add_argument("inputs", nargs="*", metavar="INPUT", help="input files or glob patterns (quote patterns)")
    p.add_argument("--list", dest="input_list", metavar="FILE",
                   help="file with one input per line (or INPUT<TAB>MASK); # comments and blank lines skipped")
    p.add_argument("--data", nargs="+", metavar="FILE", default=[],
                   help="per-vertex data files of --surface (the same as giving them as INPUT)")
    dom = p.add_mutually_exclusive_group()
    dom.add_argument("--mask", help="domain mask of every input (0/1 NIfTI on the inputs' grid); default: the "
                     "finite nonzero voxels of each input (then nothing is shared between subjects)")
    dom.add_argument("--surface", metavar="MESH", help="triangle surface; the inputs are per-vertex data files of it")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output directory (created if missing)")
    add_cohort_arguments(p)


def add_cohort_arguments(p):
    """The bandwidth, smoothing, cluster, resume, report and output flags of ``batch`` and ``bids``."""
    bw = p.add_mutually_exclusive_group(required=True)
    bw.add_argument("--sigma", type=positive_float, help="bandwidth as diffusion time (units^2)")
    bw.add_argument("--fwhm", type=fwhm_float, help="bandwidth as full width at half maximum (units; the "
                    "effective FWHM on voxel masks, see --fwhm-convention; the continuum law on a surface)")
    add_fwhm_convention_argument(p)
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on a running Dask cluster (tcp://host:port from `dask scheduler` or dask-jobqueue) "
                   "instead of a local one")
    p.add_argument("--workers", type=positive_int, help="workers of the local cluster (default: one per CPU)")
    p.add_argument("--resume", action="store_true",
                   help="skip inputs whose output exists with a done row of OUTDIR/manifest.tsv for the same "
                   "options and the same input content")
    p.add_argument("--mask-threshold", type=float, help="use MASK > T as the domain (probability or label map)")
    p.add_argument("--bc", choices=("neumann", "dirichlet"), default="neumann",
                   help="boundary condition (default neumann)")
    add_method_arguments(p)
    p.add_argument("--precision", choices=("float64", "float32"), default="float64",
                   help="arithmetic of the exact method (as for hksmooth; default float64)")
    add_dtype_argument(p)
    p.add_argument("--connectivity", type=int, choices=(4, 6, 8, 18, 26), default=6,
                   help="voxel neighbours (3D: 6/18/26, 2D: 4/8)")
    p.add_argument("--domain", choices=("voxel", "tet"), default="voxel",
                   help="voxel graph of the mask or a tetrahedral mesh of it, built once per mask (default voxel)")
    p.add_argument("--edge-length", type=positive_float, help="target tet edge length (--domain tet)")
    p.add_argument("--laplacian", choices=("cotan", "robust"), default=DEFAULT_LAPLACIAN,
                   help=f"surface operators (surface data; default {DEFAULT_LAPLACIAN}: intrinsic Delaunay, monotone)")
    add_basis_cache_arguments(p)
    add_report_argument(p)
    p.add_argument("--force", action="store_true", help="overwrite existing outputs and start a new manifest")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show stage timings (-vv: debug)")


def _inputs(args):
    from hksmooth.cohort import read_input_list

    inputs, masks = list(args.inputs) + list(args.data), None
    if args.data and not args.surface:
        raise UsageError("hksmooth batch: --data names per-vertex data files of --surface; give --surface MESH")
    if args.input_list:
        listed, listed_masks = read_input_list(args.input_list)
        if any(m is not None for m in listed_masks):
            if args.surface:
                raise UsageError(f"hksmooth batch: --list {args.input_list} names masks; --surface takes none")
            masks = [None] * len(inputs) + listed_masks
            masks = [m if m is not None else args.mask for m in masks]
            if any(m is None for m in masks) and args.mask is None:
                raise UsageError(
                    f"hksmooth batch: some lines of --list {args.input_list} name a mask and others do not; "
                    "give a mask on every line, or --mask for the others"
                )
        inputs += listed
    if not inputs:
        raise UsageError("hksmooth batch: give the inputs (INPUT..., --data or --list FILE)")
    return inputs, masks if masks is not None else args.mask


def _progress_printer(prog: str, verbose: bool, terminal: bool):
    """``-v``: a line per finished input; on a terminal otherwise: one status line, rewritten in place."""
    if not verbose and not terminal:
        return None
    state = {"last": 0.0}

    def show(p):
        eta = "" if not math.isfinite(p.eta) or not p.remaining else f", about {_duration(p.eta)} left"
        skipped = f", {p.skipped} already done" if p.skipped else ""
        text = f"{prog}: {p.done}/{p.total} done, {p.failed} failed{skipped}, {p.remaining} remaining{eta}"
        if verbose:
            print(text, file=sys.stderr, flush=True)
            return
        now = time.perf_counter()
        if p.remaining and now - state["last"] < 0.1:
            return
        state["last"] = now
        print("\r" + text + "\033[K", end="" if p.remaining else "\n", file=sys.stderr, flush=True)

    return show


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {seconds % 3600 // 60:02d} min"


def run(args) -> int:
    from hksmooth.cohort import smooth_cohort

    if args.mask_threshold is not None and not args.mask and not args.input_list:
        raise UsageError("hksmooth batch: --mask-threshold needs --mask")
    if args.surface and args.domain != "voxel":
        raise UsageError("hksmooth batch: --domain applies to NIfTI inputs, not to --surface")
    if args.surface and args.dtype != "auto":
        raise UsageError("hksmooth batch: --dtype applies to NIfTI outputs, not to --surface")
    if args.edge_length is not None and args.domain != "tet":
        raise UsageError("hksmooth batch: --edge-length needs --domain tet")
    if args.scheduler and args.workers:
        raise UsageError("hksmooth batch: --workers sizes the local cluster; a --scheduler has its own workers")
    inputs, mask = _inputs(args)
    out_dir = Path(args.output)
    # the files the batch reads: no output, manifest or report may replace one of them, even with --force
    from hksmooth.cohort import expand_inputs

    masks = mask if isinstance(mask, list) else [mask]
    read = [*expand_inputs(inputs), *(Path(m) for m in masks if m is not None)]
    read += [Path(p) for p in (args.input_list, args.surface) if p]
    return run_cohort(args, out_dir, lambda progress, protect: smooth_cohort(
        inputs,
        out_dir,
        mask=mask,
        surface=args.surface,
        **cohort_options(args),
        progress=progress,
        protect=[*protect, ("input list", args.input_list)] if args.input_list else protect,
    ), read=read, report_inputs=[*(("mask", m) for m in dict.fromkeys(str(m) for m in masks if m is not None)),
                                 *((role, p) for role, p in (("surface", args.surface),
                                                              ("input list", args.input_list)) if p)])


def cohort_options(args) -> dict:
    """The keywords of :func:`hksmooth.smooth_cohort` from the flags of :func:`add_cohort_arguments`."""
    return dict(
        laplacian=args.laplacian,
        **smoothing_options(args),
        domain=args.domain,
        edge_length=args.edge_length,
        basis_cache=args.cache_basis,
        cache_dir=args.cache_dir,
        scheduler=args.scheduler,
        n_workers=args.workers,
        resume=args.resume,
        force=args.force,
    )


def run_cohort(args, out_dir: Path, call, *, read=(), report_inputs=()) -> int:
    """Run ``call(progress, protect) -> CohortSummary`` as a command: the summary, the report, the exit code.

    ``read``: the files the run reads (the report may not be one of them); ``protect``, given to ``call``,
    names the report for :func:`hksmooth.smooth_cohort`, which no output may replace.  SIGTERM (a batch
    system's time limit) and Ctrl-C stop the run in order: :func:`main` turns them into
    :class:`Terminated` / ``KeyboardInterrupt`` in this thread, the batch cancels its tasks and writes
    its manifest; the exit code is 143 or 130.  ``report_inputs``: ``(role, path)`` of the shared files
    the report's provenance lists after the inputs (masks, the surface, the list).
    """
    from hksmooth.cohort import MANIFEST_NAME

    report_out = check_report_argument(args, inputs=read)
    protect = [("report", report_out)] if report_out is not None else []
    try:
        summary = call(_progress_printer(args.prog, args.verbose > 0, sys.stderr.isatty()), protect)
    except KeyboardInterrupt as exc:
        manifest = out_dir / MANIFEST_NAME
        where = f"; {manifest} lists what was done (continue with --resume)" if manifest.exists() else ""
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"{args.prog}: {what}; the cluster is stopped{where}", file=sys.stderr)
        return interrupted_exit_code(exc)
    print(f"{args.prog}: {summary.describe()}")
    if report_out is not None:
        _write_report(summary, report_out, args, shared=report_inputs)
        print(str(report_out))
    failed = summary.failed
    if failed:
        first = failed[0]
        more = f" (and {len(failed) - 1} more)" if len(failed) > 1 else ""
        print(
            f"{args.prog}: {len(failed)} of {len(summary)} inputs failed; first: {first.message}{more}; "
            f"see {summary.manifest}",
            file=sys.stderr,
        )
        return EXIT_USAGE
    return EXIT_OK


def _write_report(summary, path, args, *, shared=()):
    """The batch's quality-control page: one row per input (failures first), thumbnails of volumes."""
    import nibabel as nib

    from hksmooth.io import nifti_suffix
    from hksmooth.qc import batch_report, make_provenance
    from hksmooth.qc.batch import BatchRecord, volume_thumbnail

    records = []
    for row in summary:
        thumbnail = None
        if row.status in ("done", "skipped") and nifti_suffix(Path(row.output)):
            try:
                thumbnail = volume_thumbnail(nib.load(row.output))
            except Exception as exc:  # a thumbnail is decoration: the row says why it is missing
                logging.getLogger("hksmooth").warning("no thumbnail for %s (%s)", row.output, exc)
        figures = {"method": row.method, "mass": row.mass, "error bound": f"{row.error_bound:.2g}",
                   "seconds": f"{row.seconds:.2f}"}
        # done, or done by an earlier run (--resume): "ok"; failed, pending or cancelled: listed first
        status = "ok" if row.status in ("done", "skipped") else row.status
        message = row.message or ("done by an earlier run (--resume)" if row.status == "skipped" else "")
        records.append(BatchRecord(subject=Path(row.input).name, status=status, figures=figures,
                                   thumbnail=thumbnail, message=message, link=row.output or None))
    # every input with the SHA-256 the workers computed (the manifest's: not hashed again), then the shared files
    inputs = [("input", row.input, row.input_sha256) for row in summary
              if row.input_sha256 and Path(row.input).is_file()]
    inputs += list(shared)
    prov = make_provenance(command=args.command_line, inputs=inputs)
    batch_report(records, title=args.prog, lead=summary.describe(), provenance=prov).write(
        path, force=args.force)


register_subcommand("batch", build, run)
