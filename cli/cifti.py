"""``hksmooth cifti IN.dscalar.nii|IN.dtseries.nii (--sigma S | --fwhm F) --left LH --right RH``.

Smooths a dense CIFTI-2 file structure by structure (:func:`hksmooth.smooth_cifti`):
the cortical surfaces on their meshes, restricted to the vertices the file
has (the medial wall is outside), the subcortical structures each in its own
voxel mask.  Everything is read and checked before any work; the output
keeps the input's header and axes, float32, written atomically, with a JSON
sidecar (``OUT.json``: the provenance of every structure); ``--report`` adds
the quality-control page.
"""

from __future__ import annotations

import logging
import time
import warnings
from pathlib import Path

from hksmooth.choices import DEFAULT_LAPLACIAN, LAPLACIANS, NAN_POLICIES
from hksmooth.errors import HKSmoothError


from .main import (
    EXIT_OK,
    UsageError,
    add_fwhm_convention_argument,
    add_method_arguments,
    add_report_argument,
    check_report_argument,
    fwhm_float,
    lumped_from_args,
    positive_float,
    register_subcommand,
)
from .surface import build_domain

__all__ = ["build", "run"]

logger = logging.getLogger("hksmooth")


def build(p):
    p.description = (
        "Heat-kernel smoothing of a dense CIFTI-2 file (.dscalar.nii, .dtseries.nii): each cortical surface on "
        "its mesh, restricted to the vertices the file has (the medial wall is outside the domain, its border "
        "insulated under Neumann conditions), each subcortical structure in its own voxel mask. Nothing crosses "
        "between structures. sigma is diffusion time in mm^2; FWHM = 4 sqrt(sigma ln 2)."
    )
    p.epilog = (
        "Example: hksmooth cifti sub.dscalar.nii --fwhm 4 --left L.midthickness.32k_fs_LR.surf.gii "
        "--right R.midthickness.32k_fs_LR.surf.gii -o sub_fwhm4.dscalar.nii"
    )
    p.add_argument("cifti", help="dense CIFTI-2 input: .dscalar.nii or .dtseries.nii")
    bw = p.add_mutually_exclusive_group(required=True)
    bw.add_argument("--sigma", type=positive_float, help="bandwidth as diffusion time (mm^2)")
    bw.add_argument("--fwhm", type=fwhm_float, help="bandwidth as full width at half maximum (mm; on the "
                    "volume structures the effective FWHM, see --fwhm-convention; on the surfaces the continuum law)")
    add_fwhm_convention_argument(p)
    p.add_argument("--left", metavar="MESH", help="surface of CORTEX_LEFT (e.g. L.midthickness.32k_fs_LR.surf.gii)")
    p.add_argument("--right", metavar="MESH", help="surface of CORTEX_RIGHT (e.g. R.midthickness.32k_fs_LR.surf.gii)")
    p.add_argument(
        "--unsmoothed",
        metavar="STRUCTURE",
        action="append",
        default=[],
        help="copy this structure unchanged (repeatable; e.g. CORTEX_RIGHT when its mesh is not at hand, or "
        "CEREBELLUM_LEFT); a surface structure with neither a mesh nor this option is an error",
    )
    p.add_argument(
        "-o",
        "--output",
        help="output file (.dscalar.nii or .dtseries.nii; default: IN_hksmooth-sigma<S>.<same suffix> in the "
        "current directory; the path written is printed)",
    )
    p.add_argument("--bc", choices=("neumann", "dirichlet"), default="neumann",
                   help="boundary condition on the border of every structure (default neumann)")
    add_method_arguments(p)
    p.add_argument("--laplacian", choices=LAPLACIANS, default=DEFAULT_LAPLACIAN, help=f"surface operators (default {DEFAULT_LAPLACIAN}: intrinsic Delaunay, monotone)")
    p.add_argument("--connectivity", type=int, choices=(6, 18, 26), default=6,
                   help="voxel neighbours of the volume structures (default 6)")
    p.add_argument("--nan", choices=NAN_POLICIES, default="error",
                   help="NaN/Inf in a smoothed structure: an error (default), or 'exclude': those grayordinates "
                   "are left out of the domain (holes with the boundary condition) and stay NaN")
    add_report_argument(p)
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show stage timings (-vv: debug)")


def _sidecar_record(structures, run, sigma, out) -> dict:
    """The output's JSON sidecar: the run's provenance and, per structure, the one provenance dict."""
    import hksmooth
    from hksmooth.provenance import smoothing_provenance

    def structure(s):
        own = dict(name=s.name, model=s.model, n_grayordinates=s.n_grayordinates, n_smoothed=s.n_smoothed,
                   smoothed=s.info is not None)
        return smoothing_provenance(s.info, **own) if s.info is not None else own

    record = {"Description": "heat-kernel smoothing of a dense CIFTI-2 file, each structure on its own domain, "
                             "by hksmooth",
              "Sources": [f.path for f in run.inputs],
              "hksmooth_version": hksmooth.__version__, "sigma": float(sigma), "output": str(out),
              "structures": [structure(s) for s in structures]}
    record.update(run.as_dict())
    return record


def run(args) -> int:
    from hksmooth.bandwidth import resolve_sigma
    from hksmooth.cifti import cifti_structure_name
    from hksmooth.cifti import smooth_cifti
    from hksmooth.io import check_output_path, load_surface, write_all_or_none
    from hksmooth.io.cifti import cifti_output_name, cifti_sidecar, cifti_suffix, load_cifti, save_cifti
    from hksmooth.io.files import write_json
    from hksmooth.provenance import make_provenance

    t_start = time.perf_counter()
    src = Path(args.cifti)
    sigma = resolve_sigma(args.sigma, args.fwhm)
    tag = f"sigma{args.sigma:g}" if args.sigma is not None else f"fwhm{args.fwhm:g}"
    out = Path(args.output) if args.output else cifti_output_name(src, tag)
    if not cifti_suffix(out):
        raise UsageError(f"hksmooth cifti: output {out}: name must end in .dscalar.nii or .dtseries.nii")
    # read and check everything before any work
    img = load_cifti(src)
    inputs = [src]
    meshes = {cifti_structure_name(side): Path(mesh) for side, mesh in (("left", args.left), ("right", args.right))
              if mesh}
    flags = {name: f"--{side} {meshes[name]}" for side, name in (("left", cifti_structure_name("left")),
                                                                 ("right", cifti_structure_name("right")))
             if name in meshes}
    inputs += list(meshes.values())
    sidecar = cifti_sidecar(out)
    for path in (out, sidecar):
        check_output_path(path, force=args.force, inputs=inputs)
    report_out = check_report_argument(args, inputs=inputs, outputs=[out, sidecar])
    surfaces, drawn = {}, {}
    for name, mesh in meshes.items():  # validated, errors name the file
        v, f = load_surface(mesh)
        surfaces[name], _ = build_domain(v, f, mesh, repair=False, laplacian=args.laplacian)
        drawn[name] = (v, f)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # also logged, and shown once by the CLI handler
            result, infos = smooth_cifti(
                img, surfaces, **({"sigma": sigma} if args.fwhm is None else {"fwhm": args.fwhm}),
                fwhm_convention=args.fwhm_convention, unsmoothed=args.unsmoothed, method=args.method, bc=args.bc,
                lumped=lumped_from_args(args), tol=args.tol, n_eigs=args.n_eigs, laplacian=args.laplacian,
                connectivity=args.connectivity, nan=args.nan, return_info=True,
                allow_truncation=args.allow_truncation,
            )
    except HKSmoothError as exc:
        msg = str(exc)
        if "no mesh for the surface structure" in msg:
            msg += " (--left MESH / --right MESH, or --unsmoothed STRUCTURE)"
        for name, flag in flags.items():
            if msg.startswith(f"{name}: the mesh has"):
                msg += f" ({flag})"
        raise type(exc)(f"cifti {src}: {msg}") from None
    run_prov = make_provenance(command=args.command_line,
                               inputs=[("cifti", src)] + [(f"mesh {n.replace('CIFTI_STRUCTURE_', '')}", m)
                                                          for n, m in meshes.items()])
    qc = None
    if report_out is not None:
        from hksmooth.qc import cifti_report

        qc = cifti_report(img, result, infos, meshes=drawn, sigma=sigma, provenance=run_prov)
    with write_all_or_none():  # the file, its sidecar and the report: all or none
        save_cifti(result, out, force=args.force)
        write_json(sidecar, _sidecar_record(infos, run_prov, sigma, out), force=args.force)
        if qc is not None:
            qc.write(report_out, force=args.force)
    logger.info(
        "done in %.2f s: %s (sigma %g, bc %s; %s)", time.perf_counter() - t_start, out, sigma, args.bc,
        ", ".join(f"{s.name.replace('CIFTI_STRUCTURE_', '')} {s.info.method if s.info else 'unsmoothed'}"
                  for s in infos),
    )
    print(str(out))
    if report_out is not None:
        print(str(report_out))
    return EXIT_OK


register_subcommand("cifti", build, run)
