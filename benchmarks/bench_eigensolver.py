"""Eigen-solve time with cholespy vs SuperLU factorisations.

Prints JSON: for the shipped samples (L-shape, vessel tree) and a ~50k-voxel
ellipsoid mask, the time of ``compute_eigenbasis(domain, k)`` with each
factorisation, the factorisation time alone, the time of 100 solves, and the
ratio cholespy / SuperLU.

    python benchmarks/bench_eigensolver.py [--k 100] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import nibabel as nib
import numpy as np

import hksmooth as hk
from hksmooth.solvers.factor import factorize as _factorize

HERE = Path(__file__).resolve().parent
DATA = HERE.parent / "examples" / "data"


def _best(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _domains():
    out = {}
    for name in ("lshape", "vessels"):
        path = DATA / f"{name}_mask.nii.gz"
        if path.exists():
            img = nib.load(str(path))
            out[name] = hk.Domain.from_mask(np.asanyarray(img.dataobj) > 0, affine=img.affine)
    z, y, x = np.ogrid[:54, :48, :48]
    ell = ((z - 26.5) / 26) ** 2 + ((y - 23.5) / 22) ** 2 + ((x - 23.5) / 22) ** 2 < 1
    out["ellipsoid_50k"] = hk.Domain.from_mask(ell, spacing=(1.0, 1.0, 1.0))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    results = {"cpu_count": os.cpu_count(), "n_eigs": args.k, "cases": {}}
    for name, dom in _domains().items():
        C, A = dom.operators("neumann").reduced
        M = (C + 1e-3 * float(np.mean(C.diagonal() / A.diagonal())) * A).tocsr()
        rhs = np.random.default_rng(0).standard_normal((M.shape[0],))
        case = {"n_points": dom.n_points}
        for backend in ("cholespy", "superlu"):
            fact = _best(lambda: _factorize(M, backend), args.repeats)
            solve, _ = _factorize(M, backend)
            solves = _best(lambda: [solve(rhs) for _ in range(100)], args.repeats)
            eig = _best(lambda: hk.compute_eigenbasis(dom, args.k, factorization=backend, dense=False), args.repeats)
            case[backend] = {"factorisation_s": fact, "100_solves_s": solves, "eigenbasis_s": eig}
        case["ratio_cholespy_over_superlu"] = {
            key: case["cholespy"][key] / case["superlu"][key] for key in case["cholespy"]
        }
        results["cases"][name] = case
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
