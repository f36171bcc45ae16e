"""``hksmooth bids BIDS_DIR OUTPUT_DIR participant``: a BIDS-App over the cohort engine.

Smooths the selected files of a BIDS dataset (fMRIPrep derivatives or raw
data) into a BIDS derivatives dataset: the same paths and entities with a
``desc`` of their own (``desc-preprocHKS6mm``), a JSON sidecar per output,
``dataset_description.json``, and the manifest of ``hksmooth batch``
(``--resume``).  The work is :func:`hksmooth.bids.smooth_bids`.
"""

from __future__ import annotations

from pathlib import Path

from .batch import add_cohort_arguments, cohort_options, run_cohort
from .main import UsageError, register_subcommand

__all__ = ["build", "run"]


def build(p):
    p.description = (
        "Heat-kernel smoothing of a BIDS dataset (fMRIPrep derivatives, or raw BIDS) into BIDS derivatives, "
        "the BIDS-App way: volumes inside the brain mask that shares their entities (desc-brain_mask), hemi-L/R "
        "GIfTI data on their surface. Outputs keep the input's path and entities with desc-<desc>HKS<F>mm "
        "(desc-preproc at --fwhm 6: desc-preprocHKS6mm; --sigma S: desc-<desc>HKSsigma<S>, '.' written 'p'), "
        "each with a JSON sidecar (the input sidecar's fields, Sources, FWHM, Sigma, Method, operators, "
        "BoundaryCondition, ErrorBound), and OUTPUT_DIR/dataset_description.json. Runs on Dask like hksmooth "
        "batch (OUTPUT_DIR/manifest.tsv, --resume)."
    )
    p.epilog = (
        "Example: hksmooth bids /data/fmriprep /data/hksmooth participant --participant-label 01 02 --fwhm 6. "
        "Surfaces: --surface-dir DIR (its *_hemi-L_*midthickness.surf.gii and hemi-R), else nilearn's fsaverage5 "
        "for space-fsaverage5, else the subject's anat/sub-XX_hemi-L_midthickness.surf.gii. "
        "Exit codes: 0 all done, 2 bad usage, a bad dataset (nothing written) or some inputs failed (see the "
        "manifest), 130 interrupted."
    )
    p.add_argument("bids_dir", metavar="BIDS_DIR", help="the BIDS dataset (the folder of dataset_description.json)")
    p.add_argument("output_dir", metavar="OUTPUT_DIR", help="the derivatives dataset to write (created if missing)")
    p.add_argument("analysis_level", choices=("participant",), help="participant: smooth each subject's files")
    p.add_argument("--participant-label", "--participant_label", nargs="+", metavar="LABEL",
                   help="subjects to smooth, with or without sub- (default: all)")
    p.add_argument("--task", nargs="+", metavar="LABEL", help="keep the files of these tasks")
    p.add_argument("--space", nargs="+", metavar="LABEL",
                   help="keep the files in these spaces (MNI152NLin2009cAsym, fsaverage5, T1w, ...)")
    p.add_argument("--desc", default="auto",
                   help="desc label of the inputs (default: preproc in a derivatives dataset, none in a raw one; "
                   "'none' for files without desc)")
    p.add_argument("--suffix", default="bold", help="BIDS suffix of the inputs: bold, T1w, dwi, ... (default bold)")
    p.add_argument("--mask", help="domain of every volume (0/1 NIfTI on their grid), instead of each one's brain mask")
    p.add_argument("--surface-dir", metavar="DIR",
                   help="folder of the surfaces of hemi-L/R GIfTI data: its one *_hemi-L_*midthickness.surf.gii "
                   "and hemi-R file")
    add_cohort_arguments(p)


def run(args) -> int:
    from hksmooth.bids import smooth_bids

    if args.scheduler and args.workers:
        raise UsageError(f"{args.prog}: --workers sizes the local cluster; a --scheduler has its own workers")
    if args.edge_length is not None and args.domain != "tet":
        raise UsageError(f"{args.prog}: --edge-length needs --domain tet")
    out_dir = Path(args.output_dir)
    desc = None if args.desc == "none" else args.desc
    return run_cohort(args, out_dir, lambda progress, protect: smooth_bids(
        args.bids_dir,
        out_dir,
        participant_label=args.participant_label,
        task=args.task,
        space=args.space,
        desc=desc,
        suffix=args.suffix,
        mask=args.mask,
        surface_dir=args.surface_dir,
        command=args.command_line,
        **cohort_options(args),
        progress=progress,
        protect=protect,
    ), read=[Path(args.bids_dir)] if Path(args.bids_dir).is_file() else [])


register_subcommand("bids", build, run)
