"""``hksmooth components MASK``: count and label the connected pieces of a mask.

The pieces are counted three ways (multiplicity of the zero Neumann
eigenvalue, constants of a generic signal smoothed at a very large sigma, and
``scipy.ndimage.label`` with the same connectivity); any disagreement is an
error (exit code 2).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from hksmooth.errors import DomainError, HKSmoothError, InputDataError, MaskError

from .main import (
    EXIT_OK,
    UsageError,
    add_report_argument,
    check_report_argument,
    mask_message,
    positive_float,
    register_subcommand,
)

__all__ = ["build", "run"]


def build(p):
    p.description = (
        "Count and label the disconnected pieces of a binary mask by the multiplicity of the zero "
        "Neumann eigenvalue and by heat-kernel smoothing at a very large sigma, cross-checked "
        "against scipy.ndimage.label with the same connectivity (a disagreement is an error)."
    )
    p.epilog = "Example: hksmooth components vessels_mask.nii.gz --connectivity 26 -o labels.nii.gz"
    p.add_argument("mask", help="binary mask (0/1 NIfTI, 2D or 3D)")
    p.add_argument(
        "--connectivity",
        type=int,
        choices=(4, 6, 8, 18, 26),
        default=6,
        help="voxel neighbours (3D: 6/18/26, 2D: 4/8; default 6)",
    )
    p.add_argument(
        "--mask-threshold", type=float, metavar="T",
        help="use MASK > T as the mask (for a probability or label map; without it the mask must be 0/1)",
    )
    p.add_argument("-o", "--output", help="write the labels (int32 NIfTI, 1..K inside, 0 outside)")
    p.add_argument(
        "--sigma",
        type=positive_float,
        help="bandwidth of the large-sigma smoothing (default: max(1e4, 27.6 / lambda_1))",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random part of the generic signal (default 0)")
    add_report_argument(p)
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show stage timings (-vv: debug)")


def _label_image(mask_img, labels):
    import numpy as np
    from hksmooth.image import image_like

    return image_like(mask_img, labels, dtype=np.int32, descrip="hksmooth components")


def run(args) -> int:
    import numpy as np
    from hksmooth.analysis.components import find_components
    from hksmooth.domains import Domain
    from hksmooth.image import threshold_mask
    from hksmooth.io import check_output_path, load_nifti, nifti_suffix, save_nifti

    t_start = time.perf_counter()
    path = Path(args.mask)
    img, data = load_nifti(path, what="mask")
    out = None
    if args.output:
        out = Path(args.output)
        if not nifti_suffix(out):
            raise UsageError(f"hksmooth components: output {out}: name must end in .nii or .nii.gz")
        check_output_path(out, force=args.force, inputs=[path])
    report_out = check_report_argument(args, inputs=[path], outputs=[out])
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim not in (2, 3):
        raise InputDataError(f"mask {path}: must be 2D or 3D, got shape {data.shape}")
    if args.mask_threshold is not None:  # NaN is outside, as for smooth_image's mask_threshold
        try:
            data = threshold_mask(data, args.mask_threshold)
        except MaskError as exc:
            raise HKSmoothError(mask_message(path, exc, {"mask_threshold": "--mask-threshold T"})) from None
    if data.dtype.kind == "f" and not np.all(np.isfinite(data)):
        raise InputDataError(f"mask {path}: contains NaN or Inf; a mask holds 0 and 1 only (or give "
                             "--mask-threshold T: NaN is then outside)")
    try:
        domain = Domain.from_mask(data, affine=img.affine, connectivity=args.connectivity)
    except DomainError as exc:
        hint = " (--mask-threshold T keeps the voxels above T)" if "not binary" in str(exc) else ""
        raise InputDataError(f"mask {path}: {exc}{hint}") from None
    result = find_components(domain, sigma=args.sigma, seed=args.seed)
    qc = None
    if report_out is not None:
        from hksmooth.qc import components_report, make_provenance

        qc = components_report(result, img, provenance=make_provenance(command=args.command_line,
                                                                       inputs=[("mask", path)]))
    if out is not None:
        labels = result.label_volume().reshape(data.shape)
        save_nifti(_label_image(img, labels), out, force=args.force)
    if qc is not None:
        qc.write(report_out, force=args.force)
    print(f"{path}: " + result.summary())
    if out is not None:
        print(f"labels: {out}")
    if report_out is not None:
        print(f"report: {report_out}")
    logging.getLogger("hksmooth").info("done in %.2f s", time.perf_counter() - t_start)
    return EXIT_OK


register_subcommand("components", build, run)
