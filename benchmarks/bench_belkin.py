"""Cost of the Belkin mesh Laplace operator against cotan on the same surface, same process.

Prints JSON: for the fsaverage5 left pial surface (10242 vertices, bundled
with nilearn; an icosphere of the same size without it), the time and peak
Python-heap memory (``tracemalloc``) of

* ``Domain.from_mesh(v, f)`` (cotan) and ``Domain.from_mesh(v, f, laplacian='belkin')``
  (k-d tree, Gaussian weights within the cut-off radius);
* ``compute_eigenbasis(domain, K, lumped=True)`` for both (shift-invert Lanczos);

the stiffness entries per row, the Belkin cut-off radius, and the ratios
Belkin / cotan.  Run with ``OPENBLAS_NUM_THREADS=1`` on a shared machine.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_belkin.py [--k 100]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import tracemalloc

import numpy as np

import hksmooth as hk
from bench_surface import surface_10k  # the same surface as the cotan benchmark (run from benchmarks/ or as a script)
from hksmooth.fem.belkin import cutoff_radius


def _measure(fn):
    tracemalloc.start()
    t0 = time.perf_counter()
    out = fn()
    elapsed = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, round(elapsed, 3), round(peak / 1024**2, 1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=100, help="eigenmodes (default 100)")
    args = ap.parse_args()
    name, v, f = surface_10k()
    out = {
        "surface": name,
        "n_vertices": int(len(v)),
        "n_eigs": args.k,
        "cpu_count": os.cpu_count(),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
        "python": platform.python_version(),
        "hksmooth": hk.__version__,
    }
    for kind in ("cotan", "belkin"):
        dom, t_dom, m_dom = _measure(lambda: hk.Domain.from_mesh(v, f, laplacian=kind))
        basis, t_eig, m_eig = _measure(lambda: hk.compute_eigenbasis(dom, args.k, lumped=True, dense=False))
        out[kind] = {
            "domain_s": t_dom,
            "domain_peak_MiB": m_dom,
            "eigenbasis_s": t_eig,
            "eigenbasis_peak_MiB": m_eig,
            "stiffness_entries_per_row": round(dom.stiffness().nnz / dom.n_points, 1),
            "lambda_1": float(basis.eigenvalues[1]),
            "lambda_k": float(basis.eigenvalues[args.k - 1]),
        }
        if kind == "belkin":
            out[kind]["h"] = dom.h
            out[kind]["cutoff_radius"] = cutoff_radius(dom.h)
    out["ratio_belkin_over_cotan"] = {
        key: round(out["belkin"][key] / max(out["cotan"][key], 1e-9), 2)
        for key in ("domain_s", "eigenbasis_s", "eigenbasis_peak_MiB")
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
