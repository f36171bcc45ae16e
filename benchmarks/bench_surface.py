"""Eigenbasis time on cortical surfaces: hksmooth vs LaPy ``Solver.eigs``, same process.

Prints JSON: for a ~10k-vertex surface (fsaverage5 left pial from the
installed nilearn; an icosphere of the same size without it) and the same
surface subdivided twice (linear 4-to-1 splits: ~160k vertices), the time of

* ``Domain.from_mesh`` (validation + cotan stiffness + P1 masses) and
  ``compute_eigenbasis(domain, K)`` (consistent mass, shift-invert Lanczos on
  a cholespy factorisation);
* LaPy's ``Solver(TriaMesh(v, f))`` (assembly) and ``Solver.eigs(k=K)``
  (consistent mass, shift-invert ``eigsh``), when LaPy is installed
  (``pip install lapy``: a benchmark-only dependency);

and the largest relative difference of the K eigenvalues (both solve the same
cotan / P1 pencil).  The BLAS thread count is recorded: on a small shared
machine run with ``OPENBLAS_NUM_THREADS=1`` (oversubscribed BLAS threads can be
several times slower).

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_surface.py [--k 200] [--repeats 1] [--skip-large]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

import hksmooth as hk


def surface_10k():
    try:
        from nilearn import datasets

        from hksmooth.io import load_surface

        fs = datasets.fetch_surf_fsaverage("fsaverage5")  # bundled with nilearn: no download
        v, f = load_surface(fs["pial_left"])
        return "fsaverage5_pial_left", v, f
    except ImportError:
        import pyvista as pv

        s = pv.Icosphere(radius=100.0, nsub=5)
        return "icosphere_nsub5_r100", np.asarray(s.points, float), np.asarray(s.regular_faces)


def _subdivide(v, f, levels):
    import pyvista as pv

    mesh = pv.PolyData(v, np.column_stack([np.full(len(f), 3), f]).ravel())
    mesh = mesh.subdivide(levels, subfilter="linear")
    return np.asarray(mesh.points, float), np.asarray(mesh.regular_faces, dtype=np.int64)


def _best(fn, repeats):
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def _blas_threads():
    try:
        from threadpoolctl import threadpool_info

        return {i.get("internal_api", "?"): i.get("num_threads") for i in threadpool_info()}
    except ImportError:  # pragma: no cover
        return {"OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}


def _case(name, v, f, k, repeats):
    case = {"surface": name, "n_vertices": int(len(v)), "n_faces": int(len(f)), "n_eigs": k}
    t_dom, dom = _best(lambda: hk.Domain.from_mesh(v, f), repeats)
    t_eig, basis = _best(lambda: hk.compute_eigenbasis(dom, k, dense=False), repeats)
    case["hksmooth"] = {
        "domain_s": round(t_dom, 3),
        "eigenbasis_s": round(t_eig, 3),
        "n_modes_returned": basis.n_eigs,
        "max_residual": float(basis.residuals.max()),
        "lambda_max": float(basis.eigenvalues[k - 1]),
    }
    try:
        from lapy import Solver, TriaMesh
    except ImportError:
        case["lapy"] = "not installed (pip install lapy)"
        return case
    t_asm, solver = _best(lambda: Solver(TriaMesh(v, f)), repeats)
    t_lap, (lam, _) = _best(lambda: solver.eigs(k=k), repeats)
    lam = np.sort(lam)
    scale = float(basis.eigenvalues[k - 1])
    case["lapy"] = {"solver_assembly_s": round(t_asm, 3), "eigs_s": round(t_lap, 3)}
    case["max_eigenvalue_difference_rel"] = float(np.max(np.abs(lam[:k] - basis.eigenvalues[:k])) / scale)
    case["speedup_eigs_lapy_over_hksmooth"] = round(t_lap / t_eig, 2)
    return case


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--skip-large", action="store_true", help="only the 10k surface")
    args = ap.parse_args()
    name, v, f = surface_10k()
    results = {
        "cpu_count": os.cpu_count(),
        "blas_threads": _blas_threads(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "hksmooth": hk.__version__,
        "cases": [_case(name, v, f, args.k, args.repeats)],
    }
    if not args.skip_large:
        v2, f2 = _subdivide(v, f, 2)
        results["cases"].append(_case(f"{name}_subdivided2", v2, f2, args.k, args.repeats))
    try:
        import lapy

        results["lapy_version"] = lapy.__version__
    except ImportError:
        pass
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
