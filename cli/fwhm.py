"""``hksmooth fwhm IMAGE [--mask M]`` / ``hksmooth fwhm MESH --data DATA``: estimate the smoothness of data.

Like AFNI ``3dFWHMx``: the full width at half maximum of a Gaussian
autocorrelation is estimated from the correlation of neighbouring points of
the data's residuals (:func:`hksmooth.estimate_fwhm`,
:func:`hksmooth.estimate_smoothness`).  For an image: one FWHM per voxel axis
(face neighbours); for a 4D series each voxel's mean (``--detrend linear``:
its linear trend) over time is removed and the volumes are pooled, for a 3D
image the mean inside the mask is removed.  For a surface (``--data``, as in
``hksmooth surface``): one isotropic FWHM from the mesh edges; the columns of
DATA are the fields (several columns: each vertex's mean over them is
removed; one column: the area-weighted mean over the surface).

The numbers are printed; ``--json OUT.json`` writes them instead (never over
an existing file without ``--force``).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import hksmooth
from hksmooth.choices import DETREND_MODES
from hksmooth.errors import HKSmoothError, MaskError

from .main import EXIT_OK, UsageError, mask_message, register_subcommand
from .surface import build_domain

__all__ = ["build", "run"]

logger = logging.getLogger("hksmooth")


def build(p):
    p.description = (
        "Estimate the smoothness (FWHM of a Gaussian autocorrelation) of data from the correlation of "
        "neighbouring points, like AFNI 3dFWHMx: per voxel axis inside a mask for a NIfTI image (a 4D series: "
        "each voxel's mean or trend over time removed, volumes pooled; 3D: the mask's mean removed), or one "
        "isotropic value on a surface with --data (as in hksmooth surface)."
    )
    p.epilog = (
        "Examples: hksmooth fwhm residuals.nii.gz --mask brain.nii.gz; "
        "hksmooth fwhm bold.nii.gz --mask brain.nii.gz --detrend linear --json fwhm.json; "
        "hksmooth fwhm lh.white --data lh.thickness_subjects.mgh"
    )
    p.add_argument(
        "input",
        help="NIfTI image (2D, 3D or a 4D series), or with --data a surface mesh (GIfTI, FreeSurfer, VTK, ...)",
    )
    p.add_argument(
        "--data",
        help="per-vertex data on the surface INPUT (one column per field; formats as in hksmooth surface)",
    )
    p.add_argument("--mask", help="domain mask (0/1 NIfTI on the image grid; default: finite nonzero voxels)")
    p.add_argument(
        "--mask-threshold", type=float, help="use MASK > T as the domain (for a probability or label map)"
    )
    p.add_argument(
        "--detrend",
        choices=DETREND_MODES,
        default="mean",
        help="for several fields (a 4D series, several data columns): remove each point's mean or its "
        "least-squares line over them (linear: at least 3 fields) (default mean)",
    )
    p.add_argument(
        "--repair",
        action="store_true",
        help="remove unreferenced vertices and degenerate or duplicate faces of the mesh first (--data)",
    )
    p.add_argument("--json", metavar="OUT.json", help="write the estimate as JSON instead of printing it")
    p.add_argument("--force", action="store_true", help="overwrite an existing --json file")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show details (-vv: debug)")


def _image_estimate(args, path: Path) -> dict:
    from hksmooth.io import load_nifti

    img, _ = load_nifti(path, what="image")
    mask = None
    if args.mask:
        mask, _ = load_nifti(args.mask, what="mask")
    try:
        sm = hksmooth.estimate_fwhm(img, mask=mask, mask_threshold=args.mask_threshold, detrend=args.detrend)
    except MaskError as exc:
        raise HKSmoothError(mask_message(args.mask, exc, {"mask_threshold": "--mask-threshold T"})) from None
    except HKSmoothError as exc:
        raise HKSmoothError(f"image {path}: {exc}") from None
    shape = img.shape
    n_fields = int(shape[3]) if len(shape) == 4 else 1
    return {
        "kind": "image",
        "input": str(path),
        "mask": args.mask,
        "axes": list("ijk"[: sm.fwhm.size]),
        "fwhm": [float(f) for f in sm.fwhm],
        "fwhm_mean": float(sm.fwhm_mean),
        "n_voxels": int(sm.n_points),
        "n_fields": n_fields,
        "resels": float(sm.resels),
        "n_pairs": int(sm.n_edges),
        "resolved": [bool(r) for r in sm.resolved],
        "detrend": args.detrend if n_fields > 1 else "mean of the domain",
        "units": "mm (the affine's units)",
    }


def _surface_estimate(args, path: Path) -> dict:
    import numpy as np
    from hksmooth.analysis.variance import estimate_smoothness
    from hksmooth.io import load_surface, load_vertex_data

    data_path = Path(args.data)
    vertices, faces = load_surface(path)
    vd = load_vertex_data(data_path, n_vertices=len(vertices), mesh_name=str(path))
    domain, fix = build_domain(vertices, faces, path, repair=args.repair, laplacian="cotan")
    values = fix.remap(vd.values) if fix is not None else vd.values
    try:
        sm = estimate_smoothness(domain, values, detrend=args.detrend)
    except HKSmoothError as exc:
        raise HKSmoothError(f"data {data_path} on mesh {path}: {exc}") from None
    n_fields = 1 if np.ndim(values) == 1 else int(np.shape(values)[1])
    return {
        "kind": "surface",
        "input": str(path),
        "data": str(data_path),
        "fwhm": [float(sm.fwhm_mean)],
        "fwhm_mean": float(sm.fwhm_mean),
        "n_vertices": int(domain.n_points),
        "n_fields": n_fields,
        "resels": float(sm.resels),
        "n_pairs": int(sm.n_edges),
        "resolved": [bool(r) for r in sm.resolved],
        "detrend": args.detrend if n_fields > 1 else "area-weighted mean of the surface",
        "units": "the mesh's units",
    }


def _text(result: dict) -> str:
    if result["kind"] == "image":
        per_axis = "  ".join(f"{a} {f:.4g}" for a, f in zip(result["axes"], result["fwhm"]))
        lines = [
            f"FWHM per axis (mm): {per_axis}",
            f"FWHM geometric mean (mm): {result['fwhm_mean']:.4g}",
            f"voxels: {result['n_voxels']}",
        ]
    else:
        lines = [
            f"FWHM (mesh units, isotropic): {result['fwhm_mean']:.4g}",
            f"vertices: {result['n_vertices']}",
        ]
    lines += [f"fields: {result['n_fields']}", f"resels: {result['resels']:.4g}"]
    return "\n".join(lines)


def run(args) -> int:
    from hksmooth.io import atomic_write, check_output_path

    path = Path(args.input)
    surface = args.data is not None
    if surface and (args.mask or args.mask_threshold is not None):
        raise UsageError("hksmooth fwhm: --mask and --mask-threshold are for images; a surface (--data) has none")
    if not surface and args.repair:
        raise UsageError("hksmooth fwhm: --repair applies to a surface mesh (--data)")
    if args.mask_threshold is not None and not args.mask:
        raise UsageError("hksmooth fwhm: --mask-threshold needs --mask")
    out = None
    if args.json:
        out = Path(args.json)
        if out.suffix.lower() != ".json":
            raise UsageError(f"hksmooth fwhm: --json {out}: the name must end in .json")
        inputs = [path] + [Path(x) for x in (args.mask, args.data) if x]
        check_output_path(out, force=args.force, inputs=inputs)
    result = _surface_estimate(args, path) if surface else _image_estimate(args, path)
    result["hksmooth_version"] = hksmooth.__version__
    bad = [axis for axis, f in zip(result.get("axes", ["surface"]), result["fwhm"]) if not math.isfinite(f)]
    if bad or not math.isfinite(result["resels"]):
        # an infinite FWHM (neighbours perfectly correlated) or NaN is no estimate: refused, as for images
        where = f"along axis {', '.join(bad)}" if result["kind"] == "image" else "on the surface"
        raise HKSmoothError(
            f"{'data ' + str(args.data) if surface else 'image ' + str(path)}: the FWHM {where} is not finite (the "
            "neighbouring residuals are perfectly correlated or zero): the smoothness cannot be estimated"
        )
    logger.info("smoothness of %s from %d neighbour pairs", path, result["n_pairs"])
    if out is None:
        print(_text(result))
        return EXIT_OK

    def write(tmp):
        Path(tmp).write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")  # JSON has no NaN

    atomic_write(out, write, suffix=".json", force=args.force)
    print(str(out))
    return EXIT_OK


register_subcommand("fwhm", build, run)
