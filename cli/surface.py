"""``hksmooth surface MESH --data DATA (--sigma S | --fwhm F)``: smooth per-vertex data on a surface.

``--data coords`` smooths the vertex coordinates themselves and writes the
smoothed mesh (Chung and Wang's hippocampus figure).  ``--roi`` restricts the
domain to a set of vertices (the cortex without the medial wall) and
``--nan exclude`` leaves non-finite vertices out of it (one code path:
:func:`hksmooth.smooth_surface`); the vertices outside keep their values.
Everything is read and
checked (mesh validity, data length, NaN, output path) before any work; the
output is written atomically and an existing file is kept unless ``--force``.
"""

from __future__ import annotations

import logging
import time
import warnings
from pathlib import Path

import hksmooth
from hksmooth.choices import DEFAULT_LAPLACIAN, LAPLACIANS, NAN_POLICIES
from hksmooth.errors import HKSmoothError, InputDataError

from .main import (
    EXIT_OK,
    UsageError,
    positive_float,
    add_basis_cache_arguments,
    add_method_arguments,
    fwhm_float,
    add_report_argument,
    check_report_argument,
    lumped_from_args,
    register_subcommand,
)

__all__ = ["build", "run", "build_domain", "smooth_values", "hemisphere_of"]

logger = logging.getLogger("hksmooth")

def build(p):
    p.description = (
        "Heat-kernel smoothing of per-vertex data on a triangle surface (cotan or intrinsic-Delaunay "
        "operators). sigma is diffusion time in the mesh units squared (mm^2); --fwhm maps by the continuum law "
        "FWHM = 4 sqrt(sigma ln 2) (on coarse meshes the effective FWHM differs: see the README). "
        "--data coords smooths the surface itself."
    )
    p.epilog = (
        "Examples: hksmooth surface lh.white --data lh.thickness --fwhm 10 -o thick10.func.gii; "
        "hksmooth surface hippocampus.vtk --data coords --sigma 2 -o smooth.vtk"
    )
    p.add_argument("mesh", help="surface: GIfTI (.surf.gii), FreeSurfer (lh.white, lh.pial, ...), .vtk/.vtp/.ply/.obj/.stl")
    p.add_argument(
        "--data",
        required=True,
        help="per-vertex data (.func.gii/.shape.gii, lh.thickness/lh.curv, .mgh/.mgz, .npy, .csv/.txt "
        "with one column per signal, VTK point data), or 'coords' to smooth the vertex coordinates",
    )
    bw = p.add_mutually_exclusive_group(required=True)
    bw.add_argument("--sigma", type=positive_float, help="bandwidth as diffusion time (units^2)")
    bw.add_argument("--fwhm", type=fwhm_float, help="bandwidth as full width at half maximum (units)")
    p.add_argument(
        "-o",
        "--output",
        help="output file; the format follows the suffix: .func.gii/.shape.gii, .vtk/.vtp, .npy, .csv/.tsv/.txt, "
        ".mgh/.mgz, lh.* (FreeSurfer); with --data coords a surface (.surf.gii, .vtk, .ply, ..., lh.*). "
        "Default: DATA_hksmooth-sigma<S> (MESH_hksmooth-sigma<S> with --data coords) in the current directory, "
        "named after the input file; the path written is printed",
    )
    p.add_argument("--bc", choices=("neumann", "dirichlet"), default="neumann", help="boundary condition on open surfaces (default neumann)")
    p.add_argument(
        "--roi",
        metavar="ROI|nonzero",
        help="smooth only inside a region of interest and leave every other vertex at its input value: a "
        "FreeSurfer .label, a GIfTI .label.gii (nonzero keys), .shape.gii/.func.gii (nonzero values), a .npy "
        "mask or vertex indices, or 'nonzero' (the vertices where the data are nonzero in at least one column: "
        "FreeSurfer's medial wall is zero). The ROI's border is a boundary of the domain: Neumann insulates it "
        "(no values cross it, the integral over the ROI is kept), Dirichlet holds it at 0",
    )
    p.add_argument(
        "--nan",
        choices=NAN_POLICIES,
        default="error",
        help="vertices with NaN or Inf (in any column): error (default) refuses them; exclude leaves them out "
        "of the domain (like an ROI of the finite vertices) and keeps them NaN in the output",
    )
    add_method_arguments(p)
    p.add_argument(
        "--laplacian",
        choices=LAPLACIANS,
        default=DEFAULT_LAPLACIAN,
        help="robust: the intrinsic Delaunay weights with the lumped mass, a monotone pair (non-negative "
        "weights: positivity, maximum principle and L1 contraction on any mesh); cotan: cotan weights on the "
        "given triangles with the consistent mass (the FEM pair of LaPy and FEM.m; it does not keep the "
        "maximum principle on obtuse meshes); belkin: the Belkin-Sun-Wang mesh Laplace operator (Gaussian "
        f"weights, h = mean edge length squared; lumped mass) (default {DEFAULT_LAPLACIAN})",
    )
    p.add_argument(
        "--repair",
        action="store_true",
        help="remove unreferenced vertices and degenerate or duplicate faces before smoothing (removed vertices get NaN)",
    )
    add_basis_cache_arguments(p)
    add_report_argument(p)
    p.add_argument(
        "--hemisphere",
        choices=("left", "right"),
        help="the report's views are lateral and medial for a hemisphere (default: from an lh./rh. or "
        "left/right file name, else two views along the surface's thinnest axis)",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show stage timings (-vv: debug)")


# --------------------------------------------------------------- helpers
def check_output_kind(out: Path, *, surface: bool):
    from hksmooth.io import SURFACE_OUTPUT_SUFFIXES, VERTEX_OUTPUT_SUFFIXES, freesurfer_style_name

    low = out.name.lower()
    if surface:
        ok = freesurfer_style_name(out) or any(low.endswith(s) for s in SURFACE_OUTPUT_SUFFIXES)
        allowed = ", ".join(SURFACE_OUTPUT_SUFFIXES) + ", lh.* / rh.* (FreeSurfer)"
        if not ok:
            raise UsageError(f"hksmooth surface: output {out}: --data coords writes a surface; use one of {allowed}")
    else:
        ok = freesurfer_style_name(out) or any(low.endswith(s) for s in VERTEX_OUTPUT_SUFFIXES)
        allowed = ", ".join(VERTEX_OUTPUT_SUFFIXES) + ", lh.* / rh.* (FreeSurfer morphometry)"
        if not ok:
            raise UsageError(f"hksmooth surface: output {out}: unknown per-vertex format; use one of {allowed}")


def build_domain(vertices, faces, path: Path, *, repair: bool, laplacian: str):
    """Validate a mesh read from ``path`` (repairing it on request) and build its domain.

    Returns ``(domain, repair_or_None)``; problems are errors that name the file.
    """
    from hksmooth.domains import Domain
    from hksmooth.domains.meshcheck import MeshWarning, repair_mesh

    fix = None
    try:
        if repair:
            fix = repair_mesh(vertices, faces, what=f"mesh {path}")
            if fix.changed:
                logger.warning("mesh %s: %s", path, fix.describe())
            vertices, faces = fix.vertices, fix.faces
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MeshWarning)  # logged as well; shown once by the CLI handler
            domain = Domain.from_mesh(vertices, faces, laplacian=laplacian)
    except HKSmoothError as exc:
        msg = str(exc)
        if msg.startswith("mesh: "):
            msg = msg[len("mesh: "):]
        raise type(exc)(msg if msg.startswith(f"mesh {path}") else f"mesh {path}: {msg}") from None
    if domain.n_components > 1:
        logger.warning("mesh %s has %d connected components; values do not mix between them", path, domain.n_components)
    return domain, fix


def smooth_values(domain, values, sigma, *, method, bc, lumped=None, n_eigs=None, tol=1e-6, cache=False,
                  cache_dir=None, roi=None, nan="error", return_info=False, allow_truncation=False):
    """Smooth with the chosen method; returns ``(result, meta)`` (meta: method, n_eigs, error bound).

    The work is :func:`hksmooth.smooth_surface` (``roi``, ``nan``: there);
    the choice of method (``'auto'``) is the library's
    (:func:`hksmooth.smoothing.choose_method`).  With ``return_info`` also
    the :class:`~hksmooth.surface.SurfaceSmoothingInfo`: ``(result, meta, info)``.
    """
    import numpy as np

    from hksmooth.provenance import smoothing_provenance
    from hksmooth.surface import smooth_surface

    result, sinfo = smooth_surface(
        values, domain, sigma, roi=roi, nan=nan, method=method, bc=bc, lumped=lumped, tol=tol, n_eigs=n_eigs,
        return_info=True, cache=cache, cache_dir=cache_dir, allow_truncation=allow_truncation,
    )
    info = sinfo.smoothing
    meta = smoothing_provenance(info)  # every field of the SmoothingInfo: method, operator, monotone, bounds
    meta["error_bound"] = float(np.max(info.error_estimate))
    if sinfo.n_unsmoothed:
        meta.update(smoothed_vertices=sinfo.n_smoothed, roi_vertices=sinfo.n_roi,
                    nonfinite_excluded=sinfo.n_nonfinite, roi_vertices_not_smoothed=sinfo.n_dropped)
    return (result, meta, sinfo) if return_info else (result, meta)


def hemisphere_of(path: Path):
    """``'left'`` / ``'right'`` from a FreeSurfer (``lh.``/``rh.``) or a left/right file name, else None."""
    low = path.name.lower()
    if low.startswith("lh.") or "_left" in low or "left_" in low or "hemi-l" in low or ".left." in low:
        return "left"
    if low.startswith("rh.") or "_right" in low or "right_" in low or "hemi-r" in low or ".right." in low:
        return "right"
    return None


def run(args) -> int:
    import numpy as np
    from hksmooth.bandwidth import resolve_sigma
    from hksmooth.io import (
        check_output_path,
        load_surface,
        load_vertex_data,
        save_surface,
        save_vertex_data,
        vertex_output_name,
    )
    from hksmooth.io.surfaces import check_output_columns, load_roi
    from hksmooth.surface import roi_vertex_mask

    t_start = time.perf_counter()
    mesh_path = Path(args.mesh)
    coords = args.data == "coords"
    if coords and args.bc == "dirichlet":
        raise UsageError(
            "hksmooth surface: --data coords needs --bc neumann (Dirichlet conditions would pull the "
            "boundary of the surface to the origin)"
        )
    sigma = resolve_sigma(args.sigma, args.fwhm)
    tag = f"sigma{args.sigma:g}" if args.sigma is not None else f"fwhm{args.fwhm:g}"

    # read and check everything before any work
    v_all, f_all = load_surface(mesh_path)
    inputs = [mesh_path]
    if coords:
        if args.roi == "nonzero" or args.nan != "error":
            flag = "--roi nonzero" if args.roi == "nonzero" else "--nan exclude"
            raise UsageError(f"hksmooth surface: {flag} applies to per-vertex data, not to --data coords")
        names = ("x", "y", "z")
        data = None
    else:
        data_path = Path(args.data)
        inputs.append(data_path)
        vd = load_vertex_data(data_path, n_vertices=len(v_all), mesh_name=str(mesh_path),
                              allow_nonfinite=args.roi is not None or args.nan == "exclude")
        data, names = vd.values, vd.names
    roi = None
    if args.roi is not None:
        if args.roi == "nonzero":
            roi = roi_vertex_mask("nonzero", len(v_all), values=data)
        else:
            roi_path = Path(args.roi)
            inputs.append(roi_path)
            try:
                roi = roi_vertex_mask(load_roi(roi_path), len(v_all))
            except InputDataError as exc:
                raise InputDataError(f"roi {roi_path}: {exc} (mesh {mesh_path})") from None
    if data is not None and args.nan == "error":
        bad = ~np.isfinite(data.reshape(len(data), -1)).all(axis=1)
        if roi is not None:
            bad &= roi
        if bad.any():
            raise InputDataError(
                f"data {args.data}: {int(bad.sum())} vertices {'inside the ROI ' if roi is not None else ''}have "
                f"NaN or Inf values (first: vertex {int(np.flatnonzero(bad)[0])}); fill them, or leave them out "
                "of the domain with --nan exclude"
            )
    source = mesh_path if coords else Path(args.data)
    out = Path(args.output) if args.output else vertex_output_name(source, tag, surface=coords)
    check_output_kind(out, surface=coords)
    check_output_path(out, force=args.force, inputs=inputs)
    if not coords:
        check_output_columns(out, 1 if data.ndim == 1 else data.shape[1])
    report_out = check_report_argument(args, inputs=inputs, outputs=[out])

    domain, fix = build_domain(v_all, f_all, mesh_path, repair=args.repair, laplacian=args.laplacian)
    if coords:
        values = np.asarray(domain.points, dtype=float)
    else:
        values = fix.remap(data) if fix is not None else data
    if roi is not None and fix is not None:
        roi = fix.remap(roi)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # also logged, and shown once by the CLI handler
            result, meta, sinfo = smooth_values(
                domain, values, sigma, method=args.method, bc=args.bc, lumped=lumped_from_args(args),
                n_eigs=args.n_eigs, tol=args.tol, roi=roi, nan=args.nan, allow_truncation=args.allow_truncation,
                cache=args.cache_basis, cache_dir=args.cache_dir, return_info=True,
            )
    except (HKSmoothError, InputDataError) as exc:
        raise type(exc)(f"mesh {mesh_path}: {exc}") from None
    qc = None
    if report_out is not None:
        from hksmooth.qc import make_provenance, surface_report

        prov = make_provenance(command=args.command_line,
                               inputs=[("mesh", mesh_path)] + ([] if coords else [("data", Path(args.data))]))
        # the report shows the domain that was smoothed (the ROI's sub-surface with --roi / --nan exclude)
        qc = surface_report(
            sinfo.domain, values[sinfo.index], result[sinfo.index], sinfo.smoothing, sigma=sigma, data_name="coordinates" if coords else Path(args.data).name,
            mesh_name=mesh_path.name, coordinates=coords, hemisphere=args.hemisphere or hemisphere_of(mesh_path),
            units="mm", provenance=prov, roi=sinfo.domain.n_points < sinfo.n_vertices,
        )
    meta = {
        "hksmooth_version": hksmooth.__version__,
        "sigma": sigma,
        "fwhm": float(hksmooth.sigma_to_fwhm(sigma)),
        **({} if args.fwhm is None else {"fwhm_requested": float(args.fwhm), "fwhm_convention": "continuum"}),
        "laplacian": args.laplacian,
        **meta,  # method, bc actually used (a closed surface has no Dirichlet boundary), error bound
        "mesh": mesh_path.name,
        "data": "coords" if coords else Path(args.data).name,
    }
    if coords:
        save_surface(out, result, domain.faces, meta=meta, force=args.force)
    else:
        full = fix.unmap(result) if fix is not None else result
        faces = fix.kept_faces if fix is not None else None
        save_vertex_data(
            out,
            full,
            names=names,
            meta=meta,
            vertices=v_all,
            faces=f_all[faces] if faces is not None else f_all,
            force=args.force,
        )
    if qc is not None:
        qc.write(report_out, force=args.force)
    logger.info(
        "done in %.2f s: %s (method %s, sigma %g, bc %s, %s operators)",
        time.perf_counter() - t_start,
        out,
        meta["method"],
        sigma,
        meta["bc"],
        args.laplacian,
    )
    print(str(out))
    if report_out is not None:
        print(str(report_out))
    return EXIT_OK


register_subcommand("surface", build, run)
