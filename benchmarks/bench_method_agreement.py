"""Spectral against exact smoothing on a hippocampus-like closed surface, for both masses.

A white-noise signal on a closed, curved and tapered tube with ridges (the
synthetic hippocampus of ``examples/plot_surface_smoothing.py``, scaled to
about 40 mm, 2,562 vertices) is smoothed at sigma 0.2 and 1 mm^2 by

* ``method='spectral'`` with a complete dense basis of the same operators,
* ``method='exact'`` (Chebyshev; the consistent mass with inner mass solves),

for the lumped and the consistent mass, and each is compared with a dense
``scipy.linalg.expm(-sigma A^-1 C)`` of the same mass.  The row
``mixed`` is what hksmooth did before the one-mass redesign: spectral with
the consistent mass against exact with the lumped mass.  Differences are in
the mass norm ``||u||_A = sqrt(u' A u)``, relative to the input ``||f||_A``
(the norm of the reported error bounds) and, stricter for white noise, to
the smoothed output (``*_of_output``).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_method_agreement.py``
(prints JSON).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg as la

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

import hksmooth as hk  # noqa: E402
from plot_surface_smoothing import hippocampus  # noqa: E402


def a_norm(u, A):
    return float(np.sqrt(u @ (A @ u)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nsub", type=int, default=4, help="icosphere subdivisions of the surface (4: 2562 vertices)")
    ap.add_argument("--scale", type=float, default=12.0, help="length scale (12: about 40 mm long)")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[0.2, 1.0])
    ap.add_argument("--tol", type=float, default=1e-8)
    args = ap.parse_args(argv)

    _, faces, clean = hippocampus(nsub=args.nsub, noise=0.0)
    dom = hk.Domain.from_mesh(args.scale * clean, faces)
    f = np.random.default_rng(0).standard_normal(dom.n_points)
    res = {"vertices": dom.n_points, "area_mm2": dom.measure, "tol": args.tol, "rows": []}
    bases, refs = {}, {}
    for lumped in (True, False):
        C, A = dom.operators(lumped=lumped).reduced
        t0 = time.perf_counter()
        bases[lumped] = hk.compute_eigenbasis(dom, dom.n_points, lumped=lumped, dense=True)
        res[f"dense_basis_seconds_{'lumped' if lumped else 'consistent'}"] = time.perf_counter() - t0
        L = la.solve(A.toarray(), C.toarray())
        refs[lumped] = {s: la.expm(-s * L) @ f for s in args.sigmas}
    for sigma in args.sigmas:
        exact = {}
        for lumped in (True, False):
            A = dom.mass(lumped)
            ref = refs[lumped][sigma]
            spec = hk.heat_kernel_smooth(f, bases[lumped], sigma)
            t0 = time.perf_counter()
            ex, info = hk.heat_kernel_smooth(f, dom, sigma, method="exact", lumped=lumped, tol=args.tol,
                                             return_info=True)
            t_exact = time.perf_counter() - t0
            exact[lumped] = ex
            n, n_out = a_norm(f, A), a_norm(ref, A)
            res["rows"].append({
                "sigma": sigma,
                "mass": "lumped" if lumped else "consistent",
                "spectral_vs_exact": a_norm(spec - ex, A) / n,
                "spectral_vs_exact_of_output": a_norm(spec - ex, A) / n_out,
                "spectral_vs_expm": a_norm(spec - ref, A) / n,
                "exact_vs_expm": a_norm(ex - ref, A) / n,
                "exact_error_bound": float(info.error_estimate[0]),
                "exact_degree": info.degree,
                "exact_seconds": t_exact,
            })
        A = dom.mass(False)
        spec_consistent = hk.heat_kernel_smooth(f, bases[False], sigma)
        res["rows"].append({
            "sigma": sigma,
            "mass": "mixed (before: spectral consistent, exact lumped)",
            "spectral_vs_exact": a_norm(spec_consistent - exact[True], A) / a_norm(f, A),
            "spectral_vs_exact_of_output": a_norm(spec_consistent - exact[True], A) / a_norm(spec_consistent, A),
        })
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
