"""The ``hksmooth`` command line: a thin layer over the library.

``hksmooth IMAGE (--sigma S | --fwhm F) [options]`` smooths a NIfTI image.
A first argument naming a registered subcommand (see ``SUBCOMMANDS``) runs
that subcommand instead; anything else is taken as the image path.

Exit codes: 0 success, 2 bad usage or bad input (one line on stderr naming the
file, the problem and the fix), 1 internal failure.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth
from hksmooth.errors import HKSmoothError
from hksmooth.io import check_output_path, load_nifti, nifti_output_name, nifti_suffix, save_nifti

__all__ = [
    "main",
    "SUBCOMMANDS",
    "register_subcommand",
    "add_method_arguments",
    "add_basis_cache_arguments",
    "lumped_from_args",
]

#: name -> (build_parser(subparser), run(args) -> int)
SUBCOMMANDS: dict = {}

#: modules of ``hksmooth_cli`` that register subcommands when imported
SUBCOMMAND_MODULES = ("components", "surface", "hks", "ttest", "batch")

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad command-line usage (exit code 2)."""


def register_subcommand(name, build, run):
    """Register ``hksmooth NAME ...``: ``build(parser)`` adds arguments, ``run(args)`` returns the exit code."""
    SUBCOMMANDS[name] = (build, run)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # raise instead of exiting, so main() returns a code
        raise UsageError(f"{self.prog}: {message} (see {self.prog} --help)")


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text}")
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
    """``--method``, ``--n-eigs`` and ``--tol``: the same for every smoothing command."""
    from hksmooth.smoothing import AUTO_MAX_MODES, METHODS

    p.add_argument(
        "--method",
        choices=METHODS,
        default="auto",
        help="spectral (eigenbasis), exact (Chebyshev action of the heat operator, no eigenvectors) "
        f"or auto: spectral when Weyl's law needs at most {AUTO_MAX_MODES} modes, exact otherwise (default auto)",
    )
    p.add_argument(
        "--n-eigs", type=positive_int, help="eigenmodes of the spectral method (default: from sigma and --tol)"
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
        help="mass matrix of every method (default: the domain's, consistent for meshes, the voxel "
        "volume for voxel graphs, which have no other)",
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


def _smooth_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="hksmooth",
        description=(
            "Heat-kernel smoothing of a NIfTI image inside a domain (a mask, or the finite "
            "nonzero voxels). sigma is diffusion time in the image's units squared (mm^2); "
            "FWHM = 4 sqrt(sigma ln 2)."
        ),
        epilog=(
            "subcommands: " + (", ".join(sorted(SUBCOMMANDS)) if SUBCOMMANDS else "(none yet)")
            + ". Example: hksmooth image.nii --sigma 0.1"
        ),
    )
    p.add_argument("image", help="input NIfTI image (.nii or .nii.gz), 2D, 3D or 4D")
    bw = p.add_mutually_exclusive_group(required=True)
    bw.add_argument("--sigma", type=positive_float, help="bandwidth as diffusion time (units^2)")
    bw.add_argument("--fwhm", type=positive_float, help="bandwidth as full width at half maximum (units)")
    p.add_argument("--mask", help="domain mask (0/1 NIfTI on the image grid); default: finite nonzero voxels")
    p.add_argument(
        "--mask-threshold",
        type=float,
        help="use MASK > T as the domain (for a probability or label map; without it the mask must be 0/1)",
    )
    p.add_argument("-o", "--output", help="output file (default: IMAGE_hksmooth-sigma<S>.nii[.gz] beside the input)")
    p.add_argument("--bc", choices=("neumann", "dirichlet"), default="neumann", help="boundary condition (default neumann)")
    add_method_arguments(p)
    p.add_argument(
        "--precision",
        choices=("float64", "float32"),
        default="float64",
        help="arithmetic of the exact method: float32 is about 3x faster, with a rounding bound near "
        "1e-4 relative that is part of its reported error (use with --tol 1e-4) (default float64)",
    )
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
        "--save-mesh",
        metavar="MESH.vtu",
        help="also write the tet mesh with the smoothed values as point data (.vtu or .vtk; --domain tet)",
    )
    add_basis_cache_arguments(p, cache_dir=False)
    p.add_argument(
        "--cache-dir",
        help="cache directory for tet meshes and eigenbases (default $HKSMOOTH_CACHE_DIR, else ~/.cache/hksmooth)",
    )
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the tet mesh cache")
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


def _run_smooth(args) -> int:
    t_start = time.perf_counter()
    image = Path(args.image)
    img, _ = load_nifti(image, what="image")
    mask = None
    if args.mask:
        mask, _ = load_nifti(args.mask, what="mask")
    tag = f"sigma{args.sigma:g}" if args.sigma is not None else f"fwhm{args.fwhm:g}"
    out = Path(args.output) if args.output else nifti_output_name(image, tag)
    if not nifti_suffix(out):
        raise UsageError(f"hksmooth: output {out}: name must end in .nii or .nii.gz")
    inputs = [image] + ([Path(args.mask)] if args.mask else [])
    check_output_path(out, force=args.force, inputs=inputs)
    if args.domain != "tet":
        for flag, given in (("--edge-length", args.edge_length is not None), ("--save-mesh", bool(args.save_mesh)),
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
    tet_options = dict(basis_cache=args.cache_basis, cache_dir=args.cache_dir)
    if args.domain == "tet":
        tet_options.update(domain="tet", edge_length=args.edge_length, mesh_cache=not args.no_cache)
    try:
        result = hksmooth.smooth_image(
            img,
            sigma=args.sigma,
            fwhm=args.fwhm,
            mask=mask,
            mask_threshold=args.mask_threshold,
            bc=args.bc,
            n_eigs=args.n_eigs,
            tol=args.tol,
            connectivity=args.connectivity,
            method=args.method,
            lumped=lumped_from_args(args),
            dtype=np.float32 if args.precision == "float32" else np.float64,
            progress=_progress_printer(args.verbose > 0 or sys.stderr.isatty()),
            **tet_options,
        )
    except HKSmoothError as exc:
        raise HKSmoothError(f"image {image}: {exc}") from None
    report = result.hksmooth_report
    if mesh_out is not None:
        from hksmooth.io import save_tet_mesh

        mesh_existed = mesh_out.exists()
        dom = result.hksmooth_domain
        vals = result.hksmooth_vertex_values
        names = ["smoothed"] if vals.shape[1] == 1 else [f"smoothed_{j:04d}" for j in range(vals.shape[1])]
        save_tet_mesh(
            mesh_out,
            dom.points,
            dom.tets,
            point_data={name: vals[:, j] for j, name in enumerate(names)},
            meta={"sigma": report.sigma, "bc": report.bc, "method": report.method, "mass": report.mass,
                  "source": str(image)},
            force=args.force,
        )
    try:
        save_nifti(result, out, force=args.force)
    except BaseException:
        if mesh_out is not None and not mesh_existed and mesh_out.exists():
            mesh_out.unlink()  # nothing half-written: both outputs or neither
        raise
    logging.getLogger("hksmooth").info(
        "done in %.2f s: %s (method %s, sigma %g, bc %s)",
        time.perf_counter() - t_start,
        out,
        report.method,
        report.sigma,
        report.bc,
    )
    print(str(out))
    return EXIT_OK


def _load_subcommands():
    """Import the subcommand modules that exist (each calls :func:`register_subcommand`)."""
    import importlib

    for name in SUBCOMMAND_MODULES:
        # a subcommand that fails to import is a broken installation: an error,
        # never a silently missing subcommand
        importlib.import_module(f"hksmooth_cli.{name}")


def main(argv=None) -> int:
    """Run the command line; returns the exit code (also used by the console script)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    _load_subcommands()
    verbose = sum(a.count("v") for a in argv if a.startswith("-") and not a.startswith("--") and set(a[1:]) == {"v"})
    verbose += argv.count("--verbose")
    handler = setup_logging(verbose)
    try:
        if argv and argv[0] in SUBCOMMANDS:
            build, run = SUBCOMMANDS[argv[0]]
            parser = _Parser(prog=f"hksmooth {argv[0]}")
            build(parser)
            args = parser.parse_args(argv[1:])
            return int(run(args))
        parser = _smooth_parser()
        args = parser.parse_args(argv)
        return _run_smooth(args)
    except SystemExit as exc:  # --help / --version
        return int(exc.code or 0) if isinstance(exc.code, int) or exc.code is None else EXIT_USAGE
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_USAGE
    except HKSmoothError as exc:
        print(f"hksmooth: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("hksmooth: interrupted; no output written", file=sys.stderr)
        return 130
    except Exception as exc:  # internal failure
        logging.getLogger("hksmooth").debug("internal error", exc_info=True)
        print(
            f"hksmooth: internal error: {type(exc).__name__}: {exc} (run with -vv for a traceback; please report it)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL
    finally:
        logging.getLogger("hksmooth").removeHandler(handler)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
