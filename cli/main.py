"""The ``hksmooth`` command line: a thin layer over the library.

``hksmooth IMAGE (--sigma S | --fwhm F) [options]`` smooths a NIfTI image.
A first argument naming a subcommand (see ``SUBCOMMAND_MODULES``) runs that
subcommand instead; anything else is taken as the image path.  Only the
module of the command that runs is imported, and the numerical libraries only
once its arguments are parsed: ``hksmooth --help`` and ``hksmooth SUBCOMMAND
--help`` load no NumPy (``tests/test_startup.py``).

Exit codes: 0 success, 2 bad usage or bad input (one line on stderr,
``hksmooth: error: ...``, naming the file, the problem and the fix), 1 internal
failure, 130 interrupted (SIGINT), 143 terminated (SIGTERM); an interrupted or
terminated run removes its temporary files and leaves each command's outputs
complete or absent.
"""

from __future__ import annotations

import argparse
import errno
import logging
import math
import re
import signal
import sys
import threading
import time
from pathlib import Path

import hksmooth  # lazy (hksmooth/__init__.py): loads nothing numerical until a name is used
from hksmooth.choices import FWHM_CONVENTIONS, METHODS, NAN_POLICIES
from hksmooth.errors import ConvergenceError, HKSmoothError, MaskError

__all__ = [
    "main",
    "error_line",
    "mask_message",
    "Terminated",
    "interrupted_exit_code",
    "SUBCOMMANDS",
    "SUBCOMMAND_MODULES",
    "load_subcommand",
    "register_subcommand",
    "add_method_arguments",
    "add_basis_cache_arguments",
    "add_report_argument",
    "add_dtype_argument",
    "check_report_argument",
    "lumped_from_args",
    "smoothing_options",
    "add_fwhm_convention_argument",
    "fwhm_float",
]

#: name -> (build_parser(subparser), run(args) -> int)
SUBCOMMANDS: dict = {}

#: the subcommands: ``hksmooth NAME`` imports module ``hksmooth_cli.NAME``, which registers NAME
SUBCOMMAND_MODULES = ("components", "surface", "hks", "ttest", "glm", "retrieval", "batch", "bids", "fwhm", "cifti")

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad command-line usage (exit code 2)."""


def register_subcommand(name, build, run):
    """Register ``hksmooth NAME ...``: ``build(parser)`` adds arguments, ``run(args)`` returns the exit code."""
    SUBCOMMANDS[name] = (build, run)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # raise instead of exiting, so main() returns a code
        raise UsageError(f"{message} (see {self.prog} --help)")


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like SIGINT's KeyboardInterrupt so that cleanup runs."""


#: the one form of every error line
ERROR_PREFIX = "hksmooth: error: "

# "hksmooth: ", "hksmooth ttest: ", "hksmooth: error: " at the start of a message
_PREFIX = re.compile(r"^hksmooth(?: [a-z][\w-]*)?:\s*(?:error:\s*)?")


def error_line(message) -> str:
    """``message`` as the one stderr line of a failed command: ``hksmooth: error: ...``.

    Whitespace (newlines of third-party messages included) is collapsed and a
    prefix the message already has (``hksmooth ttest: ...``) is replaced, so
    every command reports errors in the same form.
    """
    text = " ".join(str(message).split())
    return ERROR_PREFIX + _PREFIX.sub("", text, count=1)


#: file-system errors that are the user's to fix (exit 2, not an internal error)
_USER_OS_ERRORS = frozenset(
    getattr(errno, name) for name in
    ("EACCES", "EPERM", "ENOENT", "ENOTDIR", "EISDIR", "ENAMETOOLONG", "EROFS", "ENOSPC", "EDQUOT", "ELOOP", "EEXIST")
    if hasattr(errno, name)
)


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
    return value


def fwhm_float(text: str) -> float:
    """An FWHM on the command line: positive, finite, and in :data:`hksmooth.heat.FWHM_RANGE`."""
    from hksmooth.heat import FWHM_RANGE

    value = positive_float(text)
    lo, hi = FWHM_RANGE
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(
            f"must lie between {lo:g} and {hi:g} (the FWHM's square, the diffusion time, must be a finite "
            f"positive number), got {text}"
        )
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text}")
    return value


def tolerance(text: str) -> float:
    value = positive_float(text)
    if value >= 1:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1), got {text}")
    return value


def add_method_arguments(p):
    """``--method``, ``--n-eigs``, ``--allow-truncation`` and ``--tol``: the same for every smoothing command."""
    p.add_argument(
        "--method",
        choices=METHODS,
        default="auto",
        help="spectral (eigenbasis), exact (Chebyshev action of the heat operator, no eigenvectors) "
        "or auto: the cheaper by estimated cost (eigen-solve and its factorisation fill against the Chebyshev "
        "degree; a cached basis is free; -v says why) (default auto)",
    )
    p.add_argument(
        "--n-eigs", type=positive_int, help="eigenmodes of the spectral method (default: from sigma and --tol); "
        "too few for sigma (error bound exp(-sigma lambda_k) above --tol) is refused without --allow-truncation"
    )
    p.add_argument(
        "--allow-truncation", action="store_true",
        help="accept a spectral result whose error bound exceeds --tol (--n-eigs too small); the bound is "
        "recorded in the output's metadata and the report",
    )
    p.add_argument(
        "--tol",
        type=tolerance,
        default=1e-6,
        help="truncation weight exp(-sigma lambda_k) (spectral) or relative error bound (exact) (default 1e-6)",
    )
    p.add_argument(
        "--mass",
        choices=("consistent", "lumped"),
        help="mass matrix of every method (default: the operator pair's: lumped for the default surface "
        "operators (intrinsic Delaunay, whose only mass it is) and voxel graphs, consistent for "
        "--laplacian cotan on surfaces, --laplacian fem on tets)",
    )


def smoothing_options(args) -> dict:
    """The smoothing keywords of ``smooth_image`` / ``smooth_cohort`` from the shared volume flags."""
    import numpy as np

    return dict(
        sigma=args.sigma,
        fwhm=args.fwhm,
        mask_threshold=args.mask_threshold,
        bc=args.bc,
        n_eigs=args.n_eigs,
        allow_truncation=args.allow_truncation,
        tol=args.tol,
        connectivity=args.connectivity,
        method=args.method,
        lumped=lumped_from_args(args),
        dtype=np.float32 if args.precision == "float32" else np.float64,
        fwhm_convention=args.fwhm_convention,
        output_dtype=None if args.dtype == "auto" else args.dtype,
    )


def add_fwhm_convention_argument(p):
    """``--fwhm-convention``: what ``--fwhm`` means on a voxel grid."""
    p.add_argument(
        "--fwhm-convention",
        choices=FWHM_CONVENTIONS,
        default="effective",
        help="what --fwhm (and --fwhm-xyz) means: effective, the smoothness a Gaussian of that FWHM gives, as "
        "hksmooth fwhm (AFNI 3dFWHMx) measures it, with sigma calibrated per axis to the voxel grid; or "
        "continuum, sigma = FWHM^2 / (16 ln 2) on every grid (smooths less on coarse voxels: 5.4 mm for --fwhm "
        "6 on 2 mm voxels) (default effective)",
    )


def add_dtype_argument(p):
    """``--dtype auto|float32|float64``: the type of the output images."""
    p.add_argument(
        "--dtype",
        choices=("auto", "float32", "float64"),
        default="auto",
        help="type of the output data: auto keeps the input's precision (float64 for float64 input, so that "
        "outside the domain the output is the input bit for bit; float32 for float32; integers as float32 when "
        "every value is exactly a float32, else float64) (default auto)",
    )


def lumped_from_args(args):
    """``lumped=`` for the library from ``--mass`` (None: the domain's default)."""
    mass = getattr(args, "mass", None)
    return None if mass is None else mass == "lumped"


def add_basis_cache_arguments(p, *, cache_dir: bool = True):
    """``--cache-basis`` (and ``--cache-dir``): keep eigenbases in the on-disk cache."""
    p.add_argument(
        "--cache-basis",
        action="store_true",
        help="keep the eigenbasis of the spectral method in the on-disk cache and reuse it on the next run "
        "with the same domain and options (an entry takes points x modes x 8 bytes)",
    )
    if cache_dir:
        p.add_argument("--cache-dir", help="cache directory (default $HKSMOOTH_CACHE_DIR, else ~/.cache/hksmooth)")


def _usage() -> str:
    subcommands = ",".join(sorted(SUBCOMMAND_MODULES))
    return (
        "%(prog)s [-h] [--version] IMAGE (--sigma S | --fwhm F) [options]\n"
        f"       %(prog)s {{{subcommands}}} ...   (%(prog)s SUBCOMMAND --help: its options)"
    )


def add_report_argument(p):
    """``--report PATH.html``: the quality-control report of the run (one self-contained HTML page)."""
    p.add_argument(
        "--report",
        metavar="PATH.html",
        help="also write a quality-control report: one self-contained HTML page (figures embedded, no "
        "JavaScript, nothing fetched) with the input, output, heat kernel, effective smoothness, method and "
        "provenance; its path is printed after the output's",
    )


def check_report_argument(args, *, inputs=(), outputs=()):
    """The report path of ``--report``, validated before any work (or None)."""
    if not getattr(args, "report", None):
        return None
    from hksmooth.qc import check_report_path

    path = Path(args.report)
    for other in outputs:
        if other is not None and path.resolve() == Path(other).resolve():
            raise UsageError(f"{_prog(args)}: --report {path} is also another output; choose another name")
    return check_report_path(path, force=args.force, inputs=inputs)


def _prog(args) -> str:
    return getattr(args, "prog", "hksmooth")


def _smooth_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="hksmooth",
        usage=_usage(),
        description=(
            "Heat-kernel smoothing of a NIfTI image inside a domain (a mask, or the finite "
            "nonzero voxels). sigma is diffusion time in the image's units squared (mm^2); "
            "--fwhm F is the effective FWHM (what a Gaussian of FWHM F gives, as hksmooth fwhm measures it): "
            "sigma is calibrated per axis to the voxel grid (on fine grids FWHM = 4 sqrt(sigma ln 2))."
        ),
        epilog=(
            "subcommands: " + ", ".join(sorted(SUBCOMMAND_MODULES))
            + ". Example: hksmooth image.nii --sigma 0.1"
        ),
    )
    p.add_argument("image", help="input NIfTI image (.nii or .nii.gz), 2D, 3D or 4D")
    bw = p.add_mutually_exclusive_group(required=True)
    bw.add_argument(
        "--sigma", type=positive_float, nargs="+", metavar="S",
        help="bandwidth as diffusion time (units^2); several distinct values write one output each (or one "
        "4D image with --stack), from one domain and one solve",
    )
    bw.add_argument(
        "--fwhm", type=fwhm_float, nargs="+", metavar="F",
        help="bandwidth as full width at half maximum (units), the effective FWHM (see --fwhm-convention); "
        "several values as for --sigma",
    )
    bw.add_argument(
        "--fwhm-xyz",
        type=fwhm_float,
        nargs="+",
        metavar="F",
        help="anisotropic bandwidth: one FWHM per image axis i j k (units; 2 values for a 2D image), a "
        "diffusion-tensor heat kernel (voxel domain)",
    )
    bw.add_argument(
        "--to-fwhm",
        type=fwhm_float,
        metavar="F",
        help="smooth until the data's estimated smoothness (geometric-mean FWHM, as hksmooth fwhm reports "
        "it) is F, by exact steps (like AFNI 3dBlurToFWHM; -v shows the steps)",
    )
    add_fwhm_convention_argument(p)
    p.add_argument("--mask", help="domain mask (0/1 NIfTI on the image grid); default: finite nonzero voxels")
    p.add_argument(
        "--labels",
        metavar="LABELS",
        help="integer label volume on the image grid (e.g. an atlas, aparc+aseg): smooth inside every nonzero "
        "label separately, nothing crosses between labels and each label's integral is kept (Neumann), like "
        "AFNI 3dBlurInMask -Mmask; with --mask, the labelled voxels inside the mask",
    )
    p.add_argument(
        "--nan",
        choices=NAN_POLICIES,
        default="error",
        help="NaN/Inf voxels inside the mask or labels (in any volume): error, or exclude them from the domain "
        "(holes with the boundary condition, not zeros; they stay NaN in the output; the count is in the "
        "NIfTI descrip) (default error)",
    )
    p.add_argument(
        "--stack",
        action="store_true",
        help="with several bandwidths: write one 4D image whose 4th axis is the bandwidth (3D input only), "
        "in the order given; its JSON sidecar (same name, .json) lists sigma and fwhm per volume",
    )
    p.add_argument(
        "--mask-threshold",
        type=float,
        help="use MASK > T as the domain (for a probability or label map; without it the mask must be 0/1)",
    )
    p.add_argument(
        "-o",
        "--output",
        help="output file (default: IMAGE_hksmooth-sigma<S>.nii[.gz] in the current directory, named after the "
        "input file; the path written is printed). With several bandwidths (and no --stack): a name containing "
        "{sigma} or {fwhm} (replaced by each value, e.g. out_fwhm{fwhm}.nii.gz), or an existing directory "
        "for the default names",
    )
    p.add_argument("--bc", choices=("neumann", "dirichlet"), default="neumann", help="boundary condition (default neumann)")
    add_method_arguments(p)
    p.add_argument(
        "--precision",
        choices=("float64", "float32"),
        default="float64",
        help="arithmetic of the exact method: float32 is about 3x faster, with a rounding bound near "
        "1e-4 relative that is part of its reported error (use with --tol 1e-4) (default float64)",
    )
    add_dtype_argument(p)
    p.add_argument("--connectivity", type=int, choices=(4, 6, 8, 18, 26), default=6, help="voxel neighbours (3D: 6/18/26, 2D: 4/8)")
    p.add_argument(
        "--domain",
        choices=("voxel", "tet"),
        default="voxel",
        help="voxel graph of the mask, or a tetrahedral mesh of it (marching cubes + pytetwild, 3D "
        "only) whose boundary follows the mask's shape (default voxel)",
    )
    p.add_argument(
        "--edge-length",
        type=positive_float,
        help="target tet edge length in the image's units (--domain tet; default 1.5 voxel sizes)",
    )
    p.add_argument(
        "--laplacian",
        choices=("monotone", "fem"),
        help="operators of the tet mesh (--domain tet): monotone, non-negative edge weights matched to the "
        "FEM stiffness's moments with the lumped mass (positivity and the maximum principle hold); fem, the "
        "P1 cotan stiffness with the consistent mass (does not keep the maximum principle) (default monotone)",
    )
    p.add_argument(
        "--save-mesh",
        metavar="MESH.vtu",
        help="also write the tet mesh with the smoothed values as point data (.vtu or .vtk; --domain tet)",
    )
    add_basis_cache_arguments(p, cache_dir=False)
    p.add_argument(
        "--cache-dir",
        help="cache directory for tet meshes and eigenbases (default $HKSMOOTH_CACHE_DIR, else ~/.cache/hksmooth)",
    )
    p.add_argument("--no-cache", action="store_true",
                   help="neither read nor write the tet mesh cache (the meshes and their monotone stiffnesses)")
    add_report_argument(p)
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show stage timings (-vv: debug)")
    p.add_argument("--version", action="version", version=f"hksmooth {hksmooth.__version__}")
    return p


def _progress_only(record: logging.LogRecord) -> bool:
    """Without -v: warnings, plus the library's announcements of slow stages."""
    return record.levelno >= logging.WARNING or bool(getattr(record, "progress", False))


def setup_logging(verbose: int, *, interactive: bool | None = None):
    """Library logs to stderr: everything with -v (-vv: debug); otherwise warnings,
    and on a terminal also the start of slow stages (eigen-solve, meshing) as progress."""
    logger = logging.getLogger("hksmooth")
    for h in list(logger.handlers):
        if getattr(h, "_hksmooth_cli", False):
            logger.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("hksmooth: %(message)s"))
    handler._hksmooth_cli = True
    logger.addHandler(handler)
    if interactive is None:
        interactive = sys.stderr.isatty()
    if verbose >= 1:
        logger.setLevel(logging.DEBUG if verbose >= 2 else logging.INFO)
    elif interactive:
        logger.setLevel(logging.INFO)
        handler.addFilter(_progress_only)
    else:
        logger.setLevel(logging.WARNING)
    return handler


def _progress_printer(enabled: bool):
    if not enabled:
        return None

    def show(done, total):
        if total > 1:
            print(f"hksmooth: smoothed {done}/{total} volumes", file=sys.stderr, flush=True)

    return show


def _bandwidths(args, img):
    """``(flag name, values, sigmas, fwhms)`` of ``--sigma`` / ``--fwhm``; repeated values are refused.

    The sigmas of ``--fwhm`` are those the library resolves on ``img``'s grid
    (:func:`hksmooth.image.image_bandwidths`: calibrated per
    ``--fwhm-convention``; their geometric mean on anisotropic voxels), the
    FWHMs of ``--sigma`` the continuum law's.  ``(None, [], [], [])`` for the
    other bandwidth forms (``--fwhm-xyz``, ``--to-fwhm``).
    """
    from hksmooth import sigma_to_fwhm
    from hksmooth.image import image_bandwidths

    if args.sigma is None and args.fwhm is None:
        return None, [], [], []
    name = "sigma" if args.sigma is not None else "fwhm"
    values = [float(v) for v in (args.sigma if args.sigma is not None else args.fwhm)]
    for i, v in enumerate(values):
        if v in values[:i]:
            raise UsageError(f"hksmooth: --{name} {v:g} is given more than once; give distinct bandwidths")
    if name == "sigma":
        sigmas, fwhms = values, [float(sigma_to_fwhm(v)) for v in values]
    else:
        planned = image_bandwidths(img, fwhm=values, connectivity=args.connectivity,
                                   fwhm_convention=args.fwhm_convention, domain=args.domain)
        sigmas, fwhms = [bw.sigma for bw in planned], values
    return name, values, sigmas, fwhms


def _bandwidth_outputs(args, image, name, values, sigmas, fwhms) -> list:
    """The NIfTI output paths: one per bandwidth, or one with ``--stack``.

    Several bandwidths without ``--stack``: the default names
    (``IMAGE_hksmooth-sigma<S>``) in the current directory, or ``-o`` with
    ``{sigma}`` / ``{fwhm}`` replaced by each value, or ``-o DIR`` (an
    existing directory) for the default names there.
    """
    from hksmooth.io import nifti_output_name

    pattern = bool(args.output) and ("{sigma}" in args.output or "{fwhm}" in args.output)
    if args.stack or (len(values) == 1 and not pattern):
        tag = name + "_".join(f"{v:g}" for v in values)
        return [Path(args.output) if args.output else nifti_output_name(image, tag, domain=args.domain)]
    if pattern:
        outs = [Path(args.output.replace("{sigma}", f"{s:g}").replace("{fwhm}", f"{f:g}"))
                for s, f in zip(sigmas, fwhms)]
    elif args.output and Path(args.output).is_dir():
        outs = [Path(args.output) / nifti_output_name(image, f"{name}{v:g}", domain=args.domain) for v in values]
    elif args.output:
        raise UsageError(
            f"hksmooth: -o {args.output}: with {len(values)} bandwidths -o must contain {{sigma}} or {{fwhm}} "
            "(e.g. -o 'out_fwhm{fwhm}.nii.gz'), or name an existing directory; or write one 4D image with --stack"
        )
    else:
        outs = [nifti_output_name(image, f"{name}{v:g}", domain=args.domain) for v in values]
    resolved = [o.resolve() for o in outs]
    if len(set(resolved)) < len(outs):
        raise UsageError(f"hksmooth: two bandwidths give the same output name ({outs[0]}); give values that differ "
                         "in their first 6 digits, or an -o pattern that tells them apart")
    return outs


def _stacked(img, results, sigmas, fwhms):
    """One 4D image whose 4th axis is the bandwidth, and what its sidecar adds to the first bandwidth's record."""
    import numpy as np

    from hksmooth.image import image_like

    spatial = img.shape[:3] if len(img.shape) >= 3 else tuple(img.shape) + (1,)
    dtype = np.asanyarray(results[0].dataobj).dtype  # the input's precision (output_dtype_for), as each result has
    data = np.stack([np.asarray(r.dataobj, dtype=dtype).reshape(spatial) for r in results], axis=3)
    rep = results[0].hksmooth_report
    sigmas = [r.hksmooth_report.sigma for r in results]  # as smoothed (a FWHM calibrated to the grid)
    text = rep.describe(bandwidth="stack sigma=" + ",".join(f"{s:.4g}" for s in sigmas))
    stacked = image_like(img, data, dtype=dtype, descrip=text)
    per_volume = {
        "axis": 3,
        "sigma": [float(s) for s in sigmas],
        "fwhm": [float(f) for f in fwhms],
        "units": "sigma: diffusion time in the affine's units squared (mm^2); fwhm: units (mm)",
        "bandwidths": [r.hksmooth_report.bandwidth.as_dict() for r in results],
        "error_bound": [float(r.hksmooth_report.error_estimate) for r in results],
    }
    return stacked, per_volume


def _stack_record(report, run, out, per_volume) -> dict:
    """A --stack's sidecar: the first bandwidth's record with the per-volume lists (the per-axis ones live in
    ``bandwidths``)."""
    from hksmooth.provenance import output_record

    record = output_record(report, run=run, output=out, **per_volume)
    for key in ("sigma_xyz", "conductivity", "fwhm_requested", "fwhm_effective"):  # per volume: in bandwidths
        record.pop(key, None)
    return record


def _run_smooth(args) -> int:
    from hksmooth.io import (
        check_output_path,
        load_nifti,
        nifti_output_name,
        nifti_sidecar,
        nifti_suffix,
        save_nifti,
        save_sidecar,
        write_all_or_none,
    )
    from hksmooth.provenance import make_provenance, output_record

    t_start = time.perf_counter()
    image = Path(args.image)
    several = len(args.sigma or args.fwhm or ()) > 1
    for flag, given in (("--report", bool(args.report)), ("--save-mesh", bool(args.save_mesh))):
        if several and given:
            raise UsageError(f"hksmooth: {flag} takes one bandwidth; run once per bandwidth for {flag}")
    if args.stack and args.sigma is None and args.fwhm is None:
        raise UsageError("hksmooth: --stack stacks the bandwidths of --sigma or --fwhm")
    if args.labels and args.domain == "tet":
        raise UsageError("hksmooth: --labels needs the voxel domain (drop --domain tet)")
    if args.labels and args.to_fwhm is not None:
        raise UsageError("hksmooth: --to-fwhm estimates the smoothness of one domain; it does not take --labels")
    img, _ = load_nifti(image, what="image")
    try:
        name, values, sigmas, fwhms = _bandwidths(args, img)
    except HKSmoothError as exc:
        raise HKSmoothError(f"image {image}: {exc}") from None
    if args.stack and len(img.shape) == 4 and img.shape[3] > 1:
        raise UsageError(
            f"hksmooth: --stack needs a 3D image; {image} is 4D with {img.shape[3]} volumes (the stack's 4th axis "
            "is the bandwidth): drop --stack to write one 4D output per bandwidth"
        )
    mask = None
    if args.mask:
        mask, _ = load_nifti(args.mask, what="mask")
    labels = None
    if args.labels:
        labels, _ = load_nifti(args.labels, what="labels")
    if name is None:
        tag = ("fwhm" + "x".join(f"{f:g}" for f in args.fwhm_xyz) if args.fwhm_xyz is not None
               else f"tofwhm{args.to_fwhm:g}")
        outs = [Path(args.output) if args.output else nifti_output_name(image, tag, domain=args.domain)]
    else:
        outs = _bandwidth_outputs(args, image, name, values, sigmas, fwhms)
    for out in outs:
        if not nifti_suffix(out):
            raise UsageError(f"hksmooth: output {out}: name must end in .nii or .nii.gz")
    inputs = [image] + ([Path(args.mask)] if args.mask else []) + ([Path(args.labels)] if args.labels else [])
    # every NIfTI output has its JSON sidecar OUT.json (BIDS style) with the full provenance
    sidecars = [nifti_sidecar(o) for o in outs]
    for path in outs + sidecars:
        check_output_path(path, force=args.force, inputs=inputs)
    out = outs[0]
    if args.domain != "tet":
        for flag, given in (("--edge-length", args.edge_length is not None), ("--save-mesh", bool(args.save_mesh)),
                            ("--laplacian", args.laplacian is not None),
                            ("--cache-dir", bool(args.cache_dir) and not args.cache_basis),
                            ("--no-cache", args.no_cache)):
            if given:
                need = "--domain tet or --cache-basis" if flag == "--cache-dir" else "--domain tet"
                raise UsageError(f"hksmooth: {flag} needs {need}")
    mesh_out = None
    if args.save_mesh:
        from hksmooth.io import check_tet_mesh_path

        mesh_out = Path(args.save_mesh)
        if mesh_out.resolve() == out.resolve():
            raise UsageError(f"hksmooth: --save-mesh {mesh_out} is the NIfTI output; choose another name")
        check_tet_mesh_path(mesh_out, force=args.force, inputs=inputs)
    report_out = check_report_argument(args, inputs=inputs, outputs=[*outs, *sidecars, mesh_out])
    tet_options = dict(basis_cache=args.cache_basis, cache_dir=args.cache_dir)
    for flag, value, keyword in (("--fwhm-xyz", args.fwhm_xyz, "fwhm_xyz"), ("--to-fwhm", args.to_fwhm, "to_fwhm")):
        if value is not None:
            if args.domain != "voxel":
                raise UsageError(f"hksmooth: {flag} needs --domain voxel")
            tet_options[keyword] = value
    if args.to_fwhm is not None and (args.method == "spectral" or args.n_eigs is not None):
        raise UsageError("hksmooth: --to-fwhm smooths by exact steps; drop --method spectral / --n-eigs")
    if args.domain == "tet":
        tet_options.update(domain="tet", edge_length=args.edge_length, mesh_cache=not args.no_cache,
                           laplacian=args.laplacian)
    options = smoothing_options(args)
    if name is not None:
        options.update(sigma=None, fwhm=None)
        options[name] = values if several or args.stack else values[0]
    try:
        result = hksmooth.smooth_image(
            img,
            mask=mask,
            labels=labels,
            nan=args.nan,
            **options,
            progress=_progress_printer(args.verbose > 0 or sys.stderr.isatty()),
            **tet_options,
        )
    except MaskError as exc:
        raise HKSmoothError(mask_message(args.mask, exc, {"mask_threshold": "--mask-threshold T"})) from None
    except HKSmoothError as exc:
        if args.labels and str(exc).startswith("labels"):
            raise HKSmoothError(f"labels {args.labels}: {exc}") from None
        raise HKSmoothError(f"image {image}: {exc}") from None
    except ConvergenceError as exc:
        if args.to_fwhm is None:
            raise
        raise HKSmoothError(f"image {image}: {exc}") from None  # the data's, not an internal failure
    results = result if isinstance(result, list) else [result]
    report = results[0].hksmooth_report
    run_prov = make_provenance(command=args.command_line,
                               inputs=[("image", image), ("mask", args.mask), ("labels", args.labels)])
    qc = None
    if report_out is not None:
        from hksmooth.qc import volume_report

        qc = volume_report(result, img, provenance=run_prov)
    with write_all_or_none():  # the NIfTI(s), their sidecars, the mesh and the report: all or none
        if mesh_out is not None:
            from hksmooth.io import save_tet_mesh
            from hksmooth.provenance import smoothing_provenance

            dom = result.hksmooth_domain
            vals = result.hksmooth_vertex_values
            names = ["smoothed"] if vals.shape[1] == 1 else [f"smoothed_{j:04d}" for j in range(vals.shape[1])]
            save_tet_mesh(
                mesh_out,
                dom.points,
                dom.tets,
                point_data={name: vals[:, j] for j, name in enumerate(names)},
                meta=smoothing_provenance(report, source=str(image)),
                force=args.force,
            )
        if args.stack:
            stacked, per_volume = _stacked(img, results, sigmas, fwhms)
            save_nifti(stacked, out, force=args.force)
            save_sidecar(out, _stack_record(report, run_prov, out, per_volume), force=args.force)
        else:
            for res, path in zip(results, outs):
                save_nifti(res, path, force=args.force)
                save_sidecar(path, output_record(res.hksmooth_report, run=run_prov, output=path), force=args.force)
        if qc is not None:
            qc.write(report_out, force=args.force)
    logging.getLogger("hksmooth").info(
        "done in %.2f s: %s (method %s, sigma %s, bc %s)",
        time.perf_counter() - t_start,
        ", ".join(str(o) for o in outs),
        report.method,
        ", ".join(f"{s:g}" for s in (sigmas or [report.sigma])),
        report.bc,
    )
    for path in outs:  # the sidecar of each is OUT.json beside it (a --stack's is printed, as it always was)
        print(str(path))
    if args.stack:
        print(str(sidecars[0]))
    if report_out is not None:
        print(str(report_out))
    return EXIT_OK


def mask_message(mask_path, exc: MaskError, flags: dict) -> str:
    """The CLI's words for a library :class:`~hksmooth.errors.MaskError`: the mask file, and flags, not keywords.

    ``flags`` maps the library's keyword arguments to this command's options
    (``{"mask_threshold": "--mask-threshold T"}``).
    """
    text = f"mask {mask_path}: {exc.problem}"
    if exc.remedy:
        text += f"; {exc.remedy}"
        if exc.parameter in flags:
            text += f" ({flags[exc.parameter]})"
    return text


def load_subcommand(name):
    """``(build, run)`` of subcommand ``name``, importing its module (which registers it) on first use."""
    import importlib

    if name not in SUBCOMMANDS:
        # a subcommand that fails to import is a broken installation: an error, never a missing subcommand
        importlib.import_module(f"hksmooth_cli.{name}")
    return SUBCOMMANDS[name]


def _parse(argv):
    """``(run, args)`` of a command line; ``--help`` and ``--version`` exit here, before any numerical import."""
    if argv and argv[0] in SUBCOMMAND_MODULES:
        build, run = load_subcommand(argv[0])
        parser = _Parser(prog=f"hksmooth {argv[0]}")
        build(parser)
        args = parser.parse_args(argv[1:])
    else:
        run, parser = _run_smooth, _smooth_parser()
        args = parser.parse_args(argv)
    args.command_line, args.prog = ["hksmooth", *argv], parser.prog
    return run, args


class _StopSignals:
    """SIGINT and SIGTERM while :func:`main` runs (main thread only).

    The first stops the run: ``KeyboardInterrupt`` (SIGINT) or
    :class:`Terminated` (SIGTERM) is raised where the run is, so that its
    cleanup runs (temporary files removed, a batch's tasks cancelled and its
    manifest written).  Every later one, such as a second Ctrl-C while that
    cleanup runs, is ignored until :func:`main` returns: no traceback, no
    death by the signal, nothing left half-removed.
    """

    def __init__(self):
        self.stopping = False
        self.previous = {}

    def __call__(self, signum, frame):
        if self.stopping:
            return
        self.stopping = True
        raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()

    def install(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self.previous[sig] = signal.signal(sig, self)
        return self

    def restore(self):
        for sig, handler in self.previous.items():
            if handler is None:  # installed outside Python, which cannot be put back: Python's default
                handler = signal.default_int_handler if sig == signal.SIGINT else signal.SIG_DFL
            signal.signal(sig, handler)


def interrupted_exit_code(exc: KeyboardInterrupt) -> int:
    """143 for SIGTERM (:class:`Terminated`), 130 for SIGINT: 128 + the signal's number, as shells report it."""
    return 143 if isinstance(exc, Terminated) else 130


def _interrupted(exc: KeyboardInterrupt, written) -> int:
    what = "terminated" if isinstance(exc, Terminated) else "interrupted"
    # outputs appear whole or not at all: what was moved into place is complete, nothing else is left
    left = f"already written: {', '.join(str(p) for p in written)}" if written else "no output written"
    print(error_line(f"{what}; {left}"), file=sys.stderr)
    return interrupted_exit_code(exc)


def main(argv=None) -> int:
    """Run the command line; returns the exit code (also used by the console script).

    SIGTERM is handled like SIGINT while it runs (in the main thread): the
    temporary files of unfinished outputs are removed before it returns, and
    a second signal during that cleanup waits for it (:class:`_StopSignals`).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = sum(a.count("v") for a in argv if a.startswith("-") and not a.startswith("--") and set(a[1:]) == {"v"})
    verbose += argv.count("--verbose")
    handler = setup_logging(verbose)
    in_main_thread = threading.current_thread() is threading.main_thread()  # signals can be handled there only
    stop = _StopSignals().install() if in_main_thread else None
    try:
        try:
            run, args = _parse(argv)
        except KeyboardInterrupt as exc:
            return _interrupted(exc, [])
        from hksmooth.io import record_outputs

        with record_outputs() as written:
            try:
                return int(run(args))
            except KeyboardInterrupt as exc:
                return _interrupted(exc, written)
    except SystemExit as exc:  # --help / --version
        return int(exc.code or 0) if isinstance(exc.code, int) or exc.code is None else EXIT_USAGE
    except (UsageError, HKSmoothError) as exc:
        print(error_line(exc), file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        if exc.errno not in _USER_OS_ERRORS:
            return _internal_error(exc)
        # a file the user named cannot be read or written: their problem to fix, one line
        where = f"{exc.filename}: " if exc.filename else ""
        print(error_line(f"{where}{exc.strerror or exc}; check the path and its permissions"), file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:  # internal failure
        return _internal_error(exc)
    finally:
        if stop is not None:
            stop.restore()
        logging.getLogger("hksmooth").removeHandler(handler)


def _internal_error(exc: Exception) -> int:
    logging.getLogger("hksmooth").debug("internal error", exc_info=True)
    print(
        error_line(f"internal error: {type(exc).__name__}: {exc} (run with -vv for a traceback; please report it)"),
        file=sys.stderr,
    )
    return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
