"""``hksmooth ttest``: two-sample t-test of heat-kernel smoothed images or surface data.

``hksmooth ttest --a A1.nii.gz A2.nii.gz ... --b B1.nii.gz ... --mask MASK
(--sigma S | --fwhm F) [--n-perm N] -o OUT_PREFIX`` smooths every subject
inside the mask with one operator, computes the pooled two-sample t-map
(A minus B), and writes ``OUT_PREFIX_t``, ``_p`` (uncorrected, parametric),
``_pfwer`` (permutation max-statistic, family-wise error) and ``_pfdr``
(Benjamini-Hochberg) maps as float32 NIfTI (NaN outside the mask).

With ``--surface MESH`` instead of ``--mask`` the subjects are per-vertex
data files of that mesh (GIfTI func/shape, FreeSurfer morphometry, .mgh,
.npy, .csv/.txt, VTK point data) and the four maps are per-vertex files
(default ``.func.gii``; ``--suffix`` picks another format).

``--scheduler tcp://host:port`` (a running Dask cluster) or ``--workers N``
(a local one) spreads the permutations over the workers; with a fixed
``--seed`` the maps are identical to the single-process run.
"""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path

import numpy as np

from hksmooth.domains import Domain
from hksmooth.domains.surface import LAPLACIANS
from hksmooth.errors import DomainError, InputDataError
from hksmooth.image import image_like, resolve_sigma
from hksmooth.io import (
    VERTEX_OUTPUT_SUFFIXES,
    check_output_path,
    load_nifti,
    load_surface,
    load_vertex_data,
    nifti_suffix,
    save_nifti,
    save_vertex_data,
    write_all_or_none,
)
from hksmooth.analysis.inference import TAILS, plan_permutations, two_sample_test
from hksmooth.cohort import cohort_client

from .main import (
    EXIT_OK,
    UsageError,
    positive_float,
    positive_int,
    tolerance,
    add_method_arguments,
    lumped_from_args,
    register_subcommand,
)
from .surface import build_domain, smooth_values

__all__ = ["build", "run", "MAP_NAMES"]

#: output maps: suffix -> (attribute of PermutationResult, GIfTI intent)
MAP_NAMES = {
    "t": ("t", "NIFTI_INTENT_TTEST"),
    "p": ("p_uncorrected", "NIFTI_INTENT_PVAL"),
    "pfwer": ("p_fwer", "NIFTI_INTENT_PVAL"),
    "pfdr": ("p_fdr", "NIFTI_INTENT_PVAL"),
}

#: default per-vertex output format
SURFACE_DEFAULT_SUFFIX = ".func.gii"


def _alpha(text: str) -> float:
    return tolerance(text)


def build(p):
    p.description = (
        "Two-sample t-test of heat-kernel smoothed images inside a mask, with family-wise error "
        "correction by the permutation distribution of the maximum statistic and Benjamini-Hochberg "
        "FDR. Writes OUT_PREFIX_t, _p (uncorrected), _pfwer and _pfdr maps (NaN outside the mask): all four or, "
        "if the run fails or is interrupted, none."
    )
    p.epilog = (
        "Examples: hksmooth ttest --a a1.nii.gz a2.nii.gz a3.nii.gz --b b1.nii.gz b2.nii.gz b3.nii.gz "
        "--mask mask.nii.gz --fwhm 6 --n-perm 999 -o results/group; "
        "hksmooth ttest --surface lh.white --a s1.thickness s2.thickness --b s3.thickness s4.thickness "
        "--fwhm 10 -o results/thick"
    )
    p.add_argument("--a", nargs="+", required=True, metavar="FILE", help="subjects of group A (at least 2)")
    p.add_argument("--b", nargs="+", required=True, metavar="FILE", help="subjects of group B (at least 2)")
    dom = p.add_mutually_exclusive_group(required=True)
    dom.add_argument("--mask", help="domain mask (0/1 NIfTI on the subjects' grid); subjects are NIfTI images")
    dom.add_argument("--surface", metavar="MESH", help="triangle surface; subjects are per-vertex data files of it")
    bw = p.add_mutually_exclusive_group(required=True)
    bw.add_argument("--sigma", type=positive_float, help="bandwidth as diffusion time (units^2)")
    bw.add_argument("--fwhm", type=positive_float, help="bandwidth as full width at half maximum (units)")
    p.add_argument("-o", "--output", required=True, metavar="OUT_PREFIX", help="prefix of the output maps")
    p.add_argument(
        "--n-perm",
        type=positive_int,
        default=1000,
        help="random permutations (default 1000); when the subjects can be split into the two groups in at most "
        "N_PERM + 1 ways (70 for 4 + 4 subjects), all splits are enumerated instead: an exact test",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the permutations (default 0)")
    p.add_argument("--tail", choices=TAILS, default="two-sided", help="alternative hypothesis (default two-sided)")
    p.add_argument("--alpha", type=_alpha, default=0.05, help="level reported in the summary (default 0.05)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="spread the permutations over a running Dask cluster (tcp://host:port); the result is "
                   "identical to the single-process run")
    p.add_argument("--workers", type=positive_int,
                   help="spread the permutations over a local Dask cluster of N workers started for the test")
    p.add_argument("--bc", choices=("neumann", "dirichlet"), default="neumann", help="boundary condition (default neumann)")
    add_method_arguments(p)
    p.add_argument("--connectivity", type=int, choices=(4, 6, 8, 18, 26), default=6, help="voxel neighbours (--mask)")
    p.add_argument(
        "--laplacian", choices=LAPLACIANS, default="cotan", help="surface operators (--surface; default cotan)"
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


def _output_paths(prefix: str, suffix: str | None, mask_path: Path | None):
    """``{map: path}`` from the prefix; a NIfTI (or per-vertex) suffix on the prefix is moved to the end."""
    base = str(prefix)
    if mask_path is not None:
        given = nifti_suffix(base)
        if suffix is not None and suffix not in (".nii.gz", ".nii"):
            raise UsageError(f"hksmooth ttest: --suffix {suffix} is not a NIfTI suffix; use .nii.gz or .nii")
        suffix = suffix or given or nifti_suffix(mask_path) or ".nii.gz"
    else:
        low = base.lower()
        given = next((s for s in (".func.gii", ".shape.gii") + VERTEX_OUTPUT_SUFFIXES if low.endswith(s)), "")
        suffix = suffix or given or SURFACE_DEFAULT_SUFFIX
        if not any(suffix.lower().endswith(s) for s in VERTEX_OUTPUT_SUFFIXES):
            raise UsageError(
                f"hksmooth ttest: --suffix {suffix} is not a per-vertex format; use one of "
                + ", ".join(VERTEX_OUTPUT_SUFFIXES)
            )
    if given:
        base = base[: len(base) - len(given)]
    if not base or base.endswith(("/", "\\")):
        raise UsageError(f"hksmooth ttest: output prefix {prefix!r} has no file name part (e.g. results/group)")
    return {key: Path(f"{base}_{key}{suffix}") for key in MAP_NAMES}


def _map_image(template, values, descrip: str):
    return image_like(template, values, dtype=np.float32, descrip=descrip)


def _check_groups(args):
    groups = {"A": [Path(p) for p in args.a], "B": [Path(p) for p in args.b]}
    for name, paths in groups.items():
        if len(paths) < 2:
            raise UsageError(
                f"hksmooth ttest: group {name} has {len(paths)} subject; at least 2 per group are needed "
                "for a two-sample t-test"
            )
    seen = {}
    for p in [Path(args.mask or args.surface)] + groups["A"] + groups["B"]:
        key = str(p.resolve())
        if key in seen:
            raise UsageError(f"hksmooth ttest: {p} is given twice (also as {seen[key]}); give each file once")
        seen[key] = p
    return groups


def _load_volumes(args, groups, outputs):
    """Read the mask and every subject image; returns (domain, values (n, N), writer)."""
    mask_path = Path(args.mask)
    mask_img, mask_data = load_nifti(mask_path, what="mask")
    mask_data = _spatial(mask_data, mask_path)
    if mask_data.dtype.kind == "f" and not np.all(np.isfinite(mask_data)):
        raise InputDataError(f"mask {mask_path}: contains NaN or Inf; a mask holds 0 and 1 only")
    subjects = {}
    template = None
    for name, paths in groups.items():
        for p in paths:
            img, data = load_nifti(p, what=f"group {name} image")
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
            subjects[p] = data
            if template is None:
                template = img
    inputs = [mask_path] + list(subjects)
    for p in outputs.values():
        check_output_path(p, force=args.force, inputs=inputs)
    try:
        domain = Domain.from_mask(mask_data, affine=mask_img.affine, connectivity=args.connectivity)
    except DomainError as exc:
        raise InputDataError(f"mask {mask_path}: {exc}") from None
    values = np.empty((domain.n_points, len(subjects)))
    for j, (p, data) in enumerate(subjects.items()):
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
        descrip = f"hksmooth ttest {key}: sigma={meta['sigma']:.6g} {sampled}"
        save_nifti(_map_image(template, vol, descrip), path, force=args.force)

    return domain, values, where, write, "voxels"


def _load_vertex_data(args, groups, outputs):
    """Read the surface and every subject's per-vertex data; returns (domain, values (n, N), writer)."""
    mesh_path = Path(args.surface)
    vertices, faces = load_surface(mesh_path)
    columns = []
    for name, paths in groups.items():
        for p in paths:
            vd = load_vertex_data(p, n_vertices=len(vertices), mesh_name=str(mesh_path))
            v = np.asarray(vd.values, dtype=float)
            if v.ndim == 2 and v.shape[1] != 1:
                raise InputDataError(
                    f"data {p}: holds {v.shape[1]} signals; give one per-vertex signal per subject"
                )
            columns.append(v.reshape(-1))
    inputs = [mesh_path] + groups["A"] + groups["B"]
    for p in outputs.values():
        check_output_path(p, force=args.force, inputs=inputs)
    domain, _ = build_domain(vertices, faces, mesh_path, repair=False, laplacian=args.laplacian)
    values = np.column_stack(columns)

    def where(i):
        return f"vertex {int(i)}"

    def write(key, path, map_values, meta):
        save_vertex_data(
            path,
            map_values,
            names=[key],
            meta=meta,
            vertices=vertices,
            faces=faces,
            intent=MAP_NAMES[key][1],
            force=args.force,
        )

    return domain, values, where, write, "vertices"


def run(args) -> int:
    t_start = time.perf_counter()
    log = logging.getLogger("hksmooth")
    if args.scheduler and args.workers:
        raise UsageError("hksmooth ttest: --workers sizes a local cluster; a --scheduler has its own workers")
    groups = _check_groups(args)
    na, nb = len(groups["A"]), len(groups["B"])
    # the size of the permutation test (and its memory) is known before anything is read
    plan_permutations(args.n_perm, n_subjects=na + nb, group_sizes=(na, nb))
    sigma = resolve_sigma(args.sigma, args.fwhm)
    outputs = _output_paths(args.output, args.suffix, Path(args.mask) if args.mask else None)

    # ---- read and check everything before writing anything
    loader = _load_volumes if args.mask else _load_vertex_data
    domain, values, where, write, unit = loader(args, groups, outputs)
    log.info("%d + %d subjects, %d %s (%d pieces), sigma %g", na, nb, domain.n_points, unit, domain.n_components, sigma)

    # ---- smooth every subject with one operator, test
    t0 = time.perf_counter()
    smoothed, info = smooth_values(
        domain, values, sigma, method=args.method, bc=args.bc, lumped=lumped_from_args(args),
        n_eigs=args.n_eigs, tol=args.tol,
    )
    method = info["method"] + (f" ({info['n_eigs']} modes)" if "n_eigs" in info else "")
    log.info("smoothing (%s, error bound %.2e): %.2f s", method, info["error_bound"], time.perf_counter() - t0)
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        client = None
        if args.scheduler or args.workers:
            client = stack.enter_context(cohort_client(scheduler=args.scheduler, n_workers=args.workers))
        result = two_sample_test(
            smoothed[:, :na].T, smoothed[:, na:].T, n_perm=args.n_perm, seed=args.seed, tail=args.tail,
            alpha=args.alpha, client=client,
        )
    log.info("permutation test: %.2f s", time.perf_counter() - t0)

    # ---- write
    meta = {
        "test": f"two-sample t, A minus B, {args.tail}",
        "sigma": sigma,
        "n_a": na,
        "n_b": nb,
        "df": result.df,
        "n_perm": result.n_perm,
        "exact": result.exact,
        "n_labellings": result.n_labellings,
        "seed": args.seed,
        "smoothing": method,
    }
    with write_all_or_none():  # four complete maps, or none
        for key, path in outputs.items():
            write(key, path, getattr(result, MAP_NAMES[key][0]), meta)

    stat = np.abs(result.t) if args.tail == "two-sided" else (result.t if args.tail == "greater" else -result.t)
    peak = int(np.argmax(stat))
    n_fwer = int(np.sum(result.p_fwer <= args.alpha))
    n_fdr = int(np.sum(result.p_fdr <= args.alpha))
    print(
        f"two-sample t (A minus B, {args.tail}): {na} vs {nb} subjects, df {result.df}, "
        f"{domain.n_points} {unit}, sigma {sigma:.6g} ({method})"
    )
    print(
        f"peak t {result.t[peak]:.4f} at {where(peak)}, p uncorrected {result.p_uncorrected[peak]:.3g}, "
        f"p FWER {result.p_fwer[peak]:.4g}"
    )
    if result.exact:
        print(
            f"exact permutation test: all {result.n_labellings} ways to split {na} + {nb} subjects into the groups "
            f"(at most --n-perm {args.n_perm} + 1); smallest attainable p FWER {result.p_min:.4g}"
        )
        sampled = f"exact, {result.n_labellings} labellings"
    else:
        sampled = f"{result.n_perm} permutations, seed {args.seed}"
    if result.p_min > args.alpha:
        log.warning(
            "no %s can be significant at FWER %g: the smallest attainable p is %.4g (%s); "
            "more subjects are needed", unit, args.alpha, result.p_min, sampled,
        )
    print(
        f"FWER {args.alpha:g} ({sampled}): threshold {result.threshold:.4f}, "
        f"{n_fwer} significant {unit}; FDR {args.alpha:g}: {n_fdr} {unit}"
    )
    for key, path in outputs.items():
        print(f"{key}: {path}")
    log.info("done in %.2f s", time.perf_counter() - t_start)
    return EXIT_OK


register_subcommand("ttest", build, run)
