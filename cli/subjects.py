"""The subjects of a group test, shared by ``hksmooth ttest`` and ``hksmooth glm``.

Volume subjects (one NIfTI image per subject on the grid of ``--mask``) or
surface subjects (one per-vertex data file per subject of ``--surface``),
smoothed first with one operator (``--sigma``/``--fwhm``), tested by
permutations (``--n-perm``, ``--seed``, ``--tail``, ``--alpha``, ``--tfce``,
``--scheduler``/``--workers``), written as maps under an output prefix (all
or none).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from hksmooth.choices import DEFAULT_LAPLACIAN, LAPLACIANS, TAILS, VERTEX_OUTPUT_SUFFIXES
from hksmooth.errors import DomainError, InputDataError

if TYPE_CHECKING:  # for annotations: the command imports NumPy and the library when it runs
    import numpy as np

    from hksmooth.analysis.tfce import TFCE
    from hksmooth.domains import Domain

from .main import (
    UsageError,
    add_fwhm_convention_argument,
    add_method_arguments,
    fwhm_float,
    lumped_from_args,
    positive_float,
    positive_int,
    tolerance,
)
from .surface import build_domain, smooth_values

__all__ = [
    "MAP_NAMES",
    "TFCE_MAP_NAMES",
    "SURFACE_DEFAULT_SUFFIX",
    "Subjects",
    "add_domain_arguments",
    "add_permutation_arguments",
    "check_distinct",
    "output_paths",
    "load_subjects",
    "smooth_subjects",
    "permutation_client",
    "tfce_from_args",
    "map_names",
    "print_summary",
]

#: output maps: suffix -> (attribute of PermutationResult, GIfTI intent)
MAP_NAMES = {
    "t": ("t", "NIFTI_INTENT_TTEST"),
    "p": ("p_uncorrected", "NIFTI_INTENT_PVAL"),
    "pfwer": ("p_fwer", "NIFTI_INTENT_PVAL"),
    "pfdr": ("p_fdr", "NIFTI_INTENT_PVAL"),
}
#: the maps ``--tfce`` adds
TFCE_MAP_NAMES = {
    "tfce": ("tfce", "NIFTI_INTENT_NONE"),
    "pfwer_tfce": ("p_fwer_tfce", "NIFTI_INTENT_PVAL"),
}

#: default per-vertex output format
SURFACE_DEFAULT_SUFFIX = ".func.gii"


def map_names(args) -> dict:
    """The output maps of a run: the four of every test, and TFCE's two with ``--tfce``."""
    return {**MAP_NAMES, **(TFCE_MAP_NAMES if args.tfce else {})}


# ------------------------------------------------------------ arguments
def add_domain_arguments(p):
    """``--mask``/``--surface``, ``--sigma``/``--fwhm``, ``-o`` and the smoothing and output options."""
    dom = p.add_mutually_exclusive_group(required=True)
    dom.add_argument("--mask", help="domain mask (0/1 NIfTI on the subjects' grid); subjects are NIfTI images")
    dom.add_argument("--surface", metavar="MESH", help="triangle surface; subjects are per-vertex data files of it")
    bw = p.add_mutually_exclusive_group(required=True)
    bw.add_argument("--sigma", type=positive_float, help="bandwidth as diffusion time (units^2)")
    bw.add_argument("--fwhm", type=fwhm_float, help="bandwidth as full width at half maximum (units; the "
                    "effective FWHM on a voxel mask, see --fwhm-convention; the continuum law on a surface)")
    add_fwhm_convention_argument(p)
    p.add_argument("-o", "--output", required=True, metavar="OUT_PREFIX", help="prefix of the output maps")
    p.add_argument("--bc", choices=("neumann", "dirichlet"), default="neumann", help="boundary condition (default neumann)")
    add_method_arguments(p)
    p.add_argument("--connectivity", type=int, choices=(4, 6, 8, 18, 26), default=6,
                   help="voxel neighbours (--mask), of the smoothing and of the TFCE clusters")
    p.add_argument(
        "--laplacian", choices=LAPLACIANS, default=DEFAULT_LAPLACIAN, help=f"surface operators (--surface; default {DEFAULT_LAPLACIAN})"
    )
    p.add_argument(
        "--suffix",
        default=None,
        help="output format: .nii.gz or .nii with --mask (default: that of the mask); with --surface one of "
        + ", ".join(VERTEX_OUTPUT_SUFFIXES)
        + f" (default {SURFACE_DEFAULT_SUFFIX})",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show stage timings (-vv: debug)")


def _non_negative_float(text: str) -> float:
    import numpy as np

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not np.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be non-negative and finite, got {text!r}")
    return value


def add_permutation_arguments(p, *, n_perm_help: str):
    """``--n-perm``, ``--seed``, ``--tail``, ``--alpha``, ``--tfce`` (and its E, H, dh), ``--scheduler``, ``--workers``."""

    p.add_argument("--n-perm", type=positive_int, default=1000, help=n_perm_help)
    p.add_argument("--seed", type=int, default=0, help="seed of the permutations (default 0)")
    p.add_argument("--tail", choices=TAILS, default="two-sided", help="alternative hypothesis (default two-sided)")
    p.add_argument("--alpha", type=tolerance, default=0.05, help="level reported in the summary (default 0.05)")
    p.add_argument(
        "--tfce", action="store_true",
        help="also threshold-free cluster enhancement of the t-map on the domain's neighbour graph, with FWER "
        "p-values from the permutation distribution of the maximum TFCE score: writes OUT_PREFIX_tfce and "
        "_pfwer_tfce (cluster extent = volume or area; two-sided: TFCE(t+) - TFCE(t-))",
    )
    p.add_argument("--tfce-E", dest="tfce_E", type=positive_float,
                   help="TFCE extent exponent (default 0.5 for a volume, FSL; 1 for a surface, Workbench)")
    p.add_argument("--tfce-H", dest="tfce_H", type=_non_negative_float, default=2.0,
                   help="TFCE height exponent (default 2)")
    p.add_argument("--tfce-dh", dest="tfce_dh", type=positive_float,
                   help="TFCE threshold step (default: the maximum of each map / 100)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="spread the permutations over a running Dask cluster (tcp://host:port); the result is "
                   "identical to the single-process run")
    p.add_argument("--workers", type=positive_int,
                   help="spread the permutations over a local Dask cluster of N workers started for the test")


def check_distinct(command: str, args, paths):
    """Refuse a file given twice (the domain file and the subjects); ``UsageError`` names both spellings."""
    if args.scheduler and args.workers:
        raise UsageError(f"hksmooth {command}: --workers sizes a local cluster; a --scheduler has its own workers")
    if not args.tfce and (args.tfce_E is not None or args.tfce_dh is not None or args.tfce_H != 2.0):
        raise UsageError(f"hksmooth {command}: --tfce-E, --tfce-H and --tfce-dh need --tfce")
    seen = {}
    for p in [Path(args.mask or args.surface)] + [Path(q) for q in paths]:
        key = str(p.resolve())
        if key in seen:
            raise UsageError(f"hksmooth {command}: {p} is given twice (also as {seen[key]}); give each file once")
        seen[key] = p


def output_paths(command: str, prefix: str, suffix: str | None, mask_path: Path | None, keys):
    """``{map: path}`` from the prefix; a NIfTI (or per-vertex) suffix on the prefix is moved to the end."""
    from hksmooth.io import VERTEX_OUTPUT_SUFFIXES, nifti_suffix

    base = str(prefix)
    if mask_path is not None:
        given = nifti_suffix(base)
        if suffix is not None and suffix not in (".nii.gz", ".nii"):
            raise UsageError(f"hksmooth {command}: --suffix {suffix} is not a NIfTI suffix; use .nii.gz or .nii")
        suffix = suffix or given or nifti_suffix(mask_path) or ".nii.gz"
    else:
        low = base.lower()
        given = next((s for s in (".func.gii", ".shape.gii") + VERTEX_OUTPUT_SUFFIXES if low.endswith(s)), "")
        suffix = suffix or given or SURFACE_DEFAULT_SUFFIX
        if not any(suffix.lower().endswith(s) for s in VERTEX_OUTPUT_SUFFIXES):
            raise UsageError(
                f"hksmooth {command}: --suffix {suffix} is not a per-vertex format; use one of "
                + ", ".join(VERTEX_OUTPUT_SUFFIXES)
            )
    if given:
        base = base[: len(base) - len(given)]
    if not base or base.endswith(("/", "\\")):
        raise UsageError(f"hksmooth {command}: output prefix {prefix!r} has no file name part (e.g. results/group)")
    return {key: Path(f"{base}_{key}{suffix}") for key in keys}


# ------------------------------------------------------------ reading
@dataclass(frozen=True)
class Subjects:
    """The domain and the subjects' values on it.

    Attributes
    ----------
    domain : Domain
    values : ndarray, shape (n, N)
        One column per subject, in the order given.
    where : callable
        ``where(i)``: a point in words (``voxel (i, j, k)``, ``vertex i``).
    write : callable
        ``write(key, path, values, meta)`` writes one map.
    unit : str
        ``'voxels'`` or ``'vertices'``.
    """

    domain: Domain
    values: np.ndarray
    where: Callable
    write: Callable
    unit: str


def _spatial(data, path):
    """Subject data as a 2D or 3D array (a 4D image must hold one volume)."""
    if data.ndim == 4:
        if data.shape[3] != 1:
            raise InputDataError(
                f"image {path}: is 4D with {data.shape[3]} volumes; give one 3D image per subject"
            )
        data = data[..., 0]
    if data.ndim not in (2, 3):
        raise InputDataError(f"image {path}: must be 2D or 3D, got shape {data.shape}")
    if data.dtype.kind not in "biuf":
        raise InputDataError(f"image {path}: data are {data.dtype}; hksmooth tests real scalar images only")
    return data


def _load_volumes(command, args, subjects, outputs, intents) -> Subjects:
    import numpy as np
    from hksmooth.domains import Domain
    from hksmooth.image import image_like
    from hksmooth.io import check_output_path, load_nifti, save_nifti

    mask_path = Path(args.mask)
    mask_img, mask_data = load_nifti(mask_path, what="mask")
    mask_data = _spatial(mask_data, mask_path)
    if mask_data.dtype.kind == "f" and not np.all(np.isfinite(mask_data)):
        raise InputDataError(f"mask {mask_path}: contains NaN or Inf; a mask holds 0 and 1 only")
    images = []
    template = None
    for what, p in subjects:
        img, data = load_nifti(p, what=f"{what} image")
        data = _spatial(data, p)
        if data.shape != mask_data.shape:
            raise InputDataError(
                f"image {p}: shape {data.shape} differs from the mask {mask_path} {mask_data.shape}; "
                "all subjects must be on the mask's grid (resample them first)"
            )
        if not np.allclose(img.affine, mask_img.affine, atol=1e-4, rtol=1e-6):
            raise InputDataError(
                f"image {p}: affine (voxel-to-world transform) differs from the mask {mask_path}; "
                "all subjects must be on the mask's grid (resample them first)"
            )
        images.append((p, data))
        if template is None:
            template = img
    inputs = [mask_path] + [p for p, _ in images]
    for p in outputs.values():
        check_output_path(p, force=args.force, inputs=inputs)
    try:
        domain = Domain.from_mask(mask_data, affine=mask_img.affine, connectivity=args.connectivity)
    except DomainError as exc:
        raise InputDataError(f"mask {mask_path}: {exc}") from None
    values = np.empty((domain.n_points, len(images)))
    for j, (p, data) in enumerate(images):
        v = domain.from_volume(data).astype(float)
        if not np.all(np.isfinite(v)):
            bad = int(np.sum(~np.isfinite(v)))
            raise InputDataError(
                f"image {p}: {bad} voxel(s) inside the mask are NaN or Inf; fix the data or exclude them from the mask"
            )
        values[:, j] = v

    def where(i):
        return "voxel " + str(tuple(int(x) for x in np.argwhere(domain.grid.mask)[i]))

    def write(key, path, map_values, meta):
        vol = domain.to_volume(map_values, fill=np.nan).reshape(mask_data.shape)
        sampled = f"exact={meta['n_labellings']}" if meta["exact"] else f"nperm={meta['n_perm']} seed={meta['seed']}"
        descrip = f"hksmooth {command} {key}: sigma={meta['sigma']:.6g} {sampled}"
        save_nifti(image_like(template, vol, dtype=np.float32, descrip=descrip), path, force=args.force)

    return Subjects(domain, values, where, write, "voxels")


def _load_vertex_data(command, args, subjects, outputs, intents) -> Subjects:
    import numpy as np
    from hksmooth.io import check_output_path, load_surface, load_vertex_data, save_vertex_data

    mesh_path = Path(args.surface)
    vertices, faces = load_surface(mesh_path)
    columns = []
    for _, p in subjects:
        vd = load_vertex_data(p, n_vertices=len(vertices), mesh_name=str(mesh_path))
        v = np.asarray(vd.values, dtype=float)
        if v.ndim == 2 and v.shape[1] != 1:
            raise InputDataError(
                f"data {p}: holds {v.shape[1]} signals; give one per-vertex signal per subject"
            )
        columns.append(v.reshape(-1))
    inputs = [mesh_path] + [p for _, p in subjects]
    for p in outputs.values():
        check_output_path(p, force=args.force, inputs=inputs)
    domain, _ = build_domain(vertices, faces, mesh_path, repair=False, laplacian=args.laplacian)
    values = np.column_stack(columns)

    def where(i):
        return f"vertex {int(i)}"

    def write(key, path, map_values, meta):
        save_vertex_data(path, map_values, names=[key], meta=meta, vertices=vertices, faces=faces,
                         intent=intents[key], force=args.force)

    return Subjects(domain, values, where, write, "vertices")


def load_subjects(command: str, args, subjects, outputs, intents) -> Subjects:
    """Read the domain and every subject, and check the outputs, before any work.

    Parameters
    ----------
    command : str
        ``'ttest'``, ``'glm'``: for messages and the maps' descriptions.
    args : argparse.Namespace
        With ``mask`` or ``surface``, ``connectivity``, ``laplacian``, ``force``.
    subjects : list of (str, Path)
        What each subject is (``'group A'``) and its file, in the order of the test.
    outputs : dict
        ``{map: path}`` of :func:`output_paths`.
    intents : dict
        ``{map: GIfTI intent}`` of the per-vertex outputs.
    """
    loader = _load_volumes if args.mask else _load_vertex_data
    return loader(command, args, subjects, outputs, intents)


# ------------------------------------------------------------ work
def smooth_subjects(args, subjects: Subjects, sigma: float):
    """Every subject smoothed with one operator: ``(smoothed (n, N), method in words, sigma)``.

    ``--fwhm`` on a voxel mask is calibrated to its grid (:func:`hksmooth.bandwidth.domain_bandwidth`,
    ``--fwhm-convention``): the sigma returned is the one that smoothed (``sigma``, the continuum law's, on
    a surface).
    """
    from hksmooth.bandwidth import domain_bandwidth

    log = logging.getLogger("hksmooth")
    t0 = time.perf_counter()
    request = {"sigma": sigma} if args.fwhm is None else {"fwhm": args.fwhm}
    domain, bw = domain_bandwidth(subjects.domain, convention=args.fwhm_convention, **request)
    smoothed, info = smooth_values(
        domain, subjects.values, bw.sigma, method=args.method, bc=args.bc, lumped=lumped_from_args(args),
        n_eigs=args.n_eigs, tol=args.tol, allow_truncation=args.allow_truncation,
    )
    method = info["method"] + (f" ({info['n_eigs']} modes)" if "n_eigs" in info else "")
    log.info("smoothing (%s, sigma per axis %s, error bound %.2e): %.2f s", method,
             ", ".join(f"{v:.4g}" for v in bw.sigma_xyz), info["error_bound"], time.perf_counter() - t0)
    return smoothed, method, bw.sigma


def tfce_from_args(args, domain) -> TFCE | None:
    """The :class:`TFCE` of ``--tfce`` (None without it) on the domain's neighbour graph."""
    from hksmooth.analysis.tfce import TFCE

    if not args.tfce:
        return None
    return TFCE.from_domain(domain, E=args.tfce_E, H=args.tfce_H, dh=args.tfce_dh)


@contextlib.contextmanager
def permutation_client(args):
    """The Dask client of ``--scheduler`` / ``--workers``, or None."""
    from hksmooth.cohort import cohort_client

    if args.scheduler or args.workers:
        with cohort_client(scheduler=args.scheduler, n_workers=args.workers) as client:
            yield client
    else:
        yield None


def write_maps(args, subjects: Subjects, outputs: dict, names: dict, result, *, test: str, sigma: float, method: str,
               **facts):
    """Every map of ``result`` (``names[key][0]`` is its attribute), all complete or none, each with the
    test, the bandwidth, ``facts`` and the permutation facts in its metadata."""
    from hksmooth.io import write_all_or_none

    meta = {"test": test, "sigma": sigma, **facts, "df": result.df, "n_perm": result.n_perm, "exact": result.exact,
            "n_labellings": result.n_labellings, "seed": args.seed, "smoothing": method}
    with write_all_or_none():  # every map complete, or none
        for key, path in outputs.items():
            subjects.write(key, path, getattr(result, names[key][0]), meta)


def print_summary(args, result, subjects: Subjects, *, outputs: dict, what: str, sampled_exact: str,
                  labellings: str = "labellings"):
    """The lines every test prints after its first one: peak, exactness, FWER, FDR, TFCE, the files."""
    import numpy as np

    log = logging.getLogger("hksmooth")
    unit = subjects.unit
    stat = np.abs(result.t) if args.tail == "two-sided" else (result.t if args.tail == "greater" else -result.t)
    peak = int(np.argmax(stat))
    n_fwer = int(np.sum(result.p_fwer <= args.alpha))
    n_fdr = int(np.sum(result.p_fdr <= args.alpha))
    print(
        f"peak t {result.t[peak]:.4f} at {subjects.where(peak)}, p uncorrected {result.p_uncorrected[peak]:.3g}, "
        f"p FWER {result.p_fwer[peak]:.4g}"
    )
    if result.exact:
        print(
            f"exact permutation test: all {result.n_labellings} {sampled_exact} "
            f"(at most --n-perm {args.n_perm} + 1); smallest attainable p FWER {result.p_min:.4g}"
        )
        sampled = f"exact, {result.n_labellings} {labellings}"
    else:
        sampled = f"{result.n_perm} {what}, seed {args.seed}"
    if result.p_min > args.alpha:
        log.warning(
            "no %s can be significant at FWER %g: the smallest attainable p is %.4g (%s); "
            "more subjects are needed", unit, args.alpha, result.p_min, sampled,
        )
    print(
        f"FWER {args.alpha:g} ({sampled}): threshold {result.threshold:.4f}, "
        f"{n_fwer} significant {unit}; FDR {args.alpha:g}: {n_fdr} {unit}"
    )
    if result.tfce is not None:
        score = np.abs(result.tfce)
        top = int(np.argmax(score))
        print(
            f"TFCE: peak {result.tfce[top]:.4g} at {subjects.where(top)}, p FWER {result.p_fwer_tfce[top]:.4g}; "
            f"FWER {args.alpha:g}: threshold {result.threshold_tfce:.4g}, "
            f"{int(np.sum(result.p_fwer_tfce <= args.alpha))} significant {unit}"
        )
    for key, path in outputs.items():
        print(f"{key}: {path}")
