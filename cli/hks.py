"""``hksmooth hks MESH -o OUT``: heat kernel signatures of every vertex.

One column per time, ``HKS(x, t) = sum_j exp(-lambda_j t) psi_j(x)^2``
(1 / length^2), or divided by the heat trace with ``--scaled``.  The default
times are 100 log-spaced values from ``4 ln 10 / lambda_max`` to
``4 ln 10 / lambda_1`` of the computed basis.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import hksmooth
from hksmooth.choices import DEFAULT_LAPLACIAN, LAPLACIANS, VERTEX_OUTPUT_SUFFIXES
from hksmooth.errors import HKSmoothError

from .main import (
    EXIT_OK,
    UsageError,
    positive_float,
    positive_int,
    add_basis_cache_arguments,
    register_subcommand,
)
from .surface import check_output_kind, build_domain

__all__ = ["build", "run"]

logger = logging.getLogger("hksmooth")


def build(p):
    p.description = (
        "Heat kernel signatures (Sun, Ovsjanikov and Guibas) of every vertex of a surface: one column "
        "per diffusion time t (units^2)."
    )
    p.epilog = "Example: hksmooth hks lh.white --n-times 16 -o lh.white_hks.func.gii"
    p.add_argument("mesh", help="surface: GIfTI (.surf.gii), FreeSurfer (lh.white, ...), .vtk/.vtp/.ply/.obj/.stl")
    p.add_argument(
        "-o",
        "--output",
        required=True,
        help="output (" + ", ".join(VERTEX_OUTPUT_SUFFIXES) + "); one column per time",
    )
    p.add_argument("--times", type=positive_float, nargs="+", help="diffusion times (units^2); default log-spaced")
    p.add_argument("--n-times", type=positive_int, default=100, help="number of default times (default 100)")
    p.add_argument("--n-eigs", type=positive_int, default=200, help="eigenmodes (default 200, at most vertices - 3)")
    p.add_argument("--scaled", action="store_true", help="divide by the heat trace (scale-normalised HKS)")
    p.add_argument("--bc", choices=("neumann", "dirichlet"), default="neumann", help="boundary condition (default neumann)")
    p.add_argument("--laplacian", choices=LAPLACIANS, default=DEFAULT_LAPLACIAN, help=f"operators (default {DEFAULT_LAPLACIAN}: intrinsic Delaunay, monotone)")
    p.add_argument("--lumped", action="store_true", help="lumped (diagonal) mass matrix")
    p.add_argument("--repair", action="store_true", help="remove unreferenced vertices and degenerate faces first")
    add_basis_cache_arguments(p)
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show stage timings (-vv: debug)")


def run(args) -> int:
    import numpy as np
    from hksmooth.analysis.signature import default_times, hks, scaled_hks
    from hksmooth.io import check_output_path, load_surface, save_vertex_data
    from hksmooth.io.surfaces import check_output_columns
    from hksmooth.solvers.eigen import compute_eigenbasis

    t_start = time.perf_counter()
    mesh_path = Path(args.mesh)
    v_all, f_all = load_surface(mesh_path)
    out = Path(args.output)
    check_output_kind(out, surface=False)
    check_output_path(out, force=args.force, inputs=[mesh_path])
    if args.n_times < 2 and args.times is None:
        raise UsageError("hksmooth hks: --n-times must be at least 2")
    # one column per time: refused now if the output holds fewer, not after the eigen-solve
    check_output_columns(out, len(args.times) if args.times else args.n_times)
    domain, fix = build_domain(v_all, f_all, mesh_path, repair=args.repair, laplacian=args.laplacian)
    n_free = int(len(domain.operators(args.bc).free))
    k = min(args.n_eigs, max(1, n_free - 3))
    if k < args.n_eigs:
        logger.warning("%d modes requested, the mesh allows %d", args.n_eigs, k)
    try:
        basis = compute_eigenbasis(
            domain, k, bc=args.bc, lumped=args.lumped, cache=args.cache_basis, cache_dir=args.cache_dir
        )
        times = np.sort(np.asarray(args.times, dtype=float)) if args.times else default_times(basis, args.n_times)
        values = (scaled_hks if args.scaled else hks)(basis, times)
    except HKSmoothError as exc:
        raise type(exc)(f"mesh {mesh_path}: {exc}") from None
    if fix is not None:
        values = fix.unmap(values)
    names = [f"t={t:.6g}" for t in times]
    meta = {
        "hksmooth_version": hksmooth.__version__,
        "quantity": "scaled heat kernel signature" if args.scaled else "heat kernel signature",
        "times": " ".join(f"{t:.8g}" for t in times),
        "n_eigs": basis.n_eigs,
        "bc": basis.bc,
        "laplacian": args.laplacian,
        "method": "spectral",
        "mesh": mesh_path.name,
    }
    save_vertex_data(
        out,
        values,
        names=names,
        meta=meta,
        vertices=v_all,
        faces=f_all[fix.kept_faces] if fix is not None else f_all,
        intent="NIFTI_INTENT_NONE",
        force=args.force,
    )
    logger.info(
        "done in %.2f s: %s (%d times in [%.4g, %.4g], %d modes)",
        time.perf_counter() - t_start,
        out,
        times.size,
        times[0],
        times[-1],
        basis.n_eigs,
    )
    print(str(out))
    return EXIT_OK


register_subcommand("hks", build, run)
