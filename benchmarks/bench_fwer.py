"""Family-wise error rate of the permutation max-statistic test, by simulation.

Each simulated study draws 8 + 8 subjects from one distribution (white noise
smoothed with the heat kernel at sigma on an irregular 2D voxel domain, the
same setting as ``tests/test_stats.py::test_fwer_under_the_null_is_nominal``),
runs :func:`hksmooth.two_sample_test` with ``n_perm`` seeded random
permutations, and records whether any point has ``p_fwer <= alpha``.  Prints
JSON: the measured FWER, its Clopper-Pearson 95 % interval, the central
99.9 % binomial range the test accepts, and the runtime.  Also the same with a
nuisance covariate (Freedman-Lane, :func:`hksmooth.permutation_test`).

    python benchmarks/bench_fwer.py [--n-sim 200] [--n-perm 199] [--sigma 0.1]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy import stats

import hksmooth as hk

SEED = 20261214


def domain_basis(connectivity=4):
    """The full eigenbasis of a small L-shaped 2D mask with a hole (anisotropic pixels)."""
    m = np.ones((15, 13), bool)
    m[8:, 7:] = False
    m[3:5, 2:4] = False
    d = hk.Domain.from_mask(m, spacing=(0.5, 0.7), connectivity=connectivity)
    return hk.compute_eigenbasis(d, d.n_points)


def fields(basis, rng, n, sigma):
    e = rng.standard_normal((basis.n_points, n)) / np.sqrt(basis.domain.point_masses)[:, None]
    return hk.heat_kernel_smooth(e, basis, sigma).T


def summary(hits, n_sim, alpha, elapsed=None):
    """The FWER of ``hits`` false-positive studies in ``n_sim``, its Clopper-Pearson 95 % interval and
    the central 99.9 % binomial range at ``alpha`` (and the runtime, when given)."""
    lo, hi = stats.binomtest(hits, n_sim).proportion_ci(0.95, method="exact")
    accept = (stats.binom.ppf(0.0005, n_sim, alpha) / n_sim, stats.binom.isf(0.0005, n_sim, alpha) / n_sim)
    out = {
        "fwer": hits / n_sim,
        "false_positive_studies": hits,
        "n_sim": n_sim,
        "ci95": [round(lo, 4), round(hi, 4)],
        "accepted_range_99.9": [round(accept[0], 4), round(accept[1], 4)],
        "within_range": bool(accept[0] <= hits / n_sim <= accept[1]),
    }
    if elapsed is not None:
        out["seconds"] = round(elapsed, 2)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-sim", type=int, default=200)
    p.add_argument("--n-perm", type=int, default=199)
    p.add_argument("--sigma", type=float, default=0.1)
    p.add_argument("--alpha", type=float, default=0.05)
    args = p.parse_args(argv)
    basis = domain_basis()
    out = {"n_points": basis.n_points, "n_perm": args.n_perm, "sigma": args.sigma, "alpha": args.alpha}

    rng = np.random.default_rng(SEED + 4)
    t0 = time.perf_counter()
    y = fields(basis, rng, 16 * args.n_sim, args.sigma).reshape(args.n_sim, 16, -1)
    hits = 0
    for i in range(args.n_sim):
        res = hk.two_sample_test(y[i, :8], y[i, 8:], n_perm=args.n_perm, seed=1000 + i, alpha=args.alpha)
        hits += bool(np.any(res.p_fwer <= args.alpha))
    out["two_sample"] = summary(hits, args.n_sim, args.alpha, time.perf_counter() - t0)

    rng = np.random.default_rng(SEED + 5)
    t0 = time.perf_counter()
    hits = 0
    N = 14
    for i in range(args.n_sim):
        age = rng.normal(0, 1, N)
        X = np.column_stack([np.ones(N), np.repeat([1.0, 0.0], N // 2), age])
        Y = fields(basis, rng, N, args.sigma) + 2.0 * age[:, None]
        res = hk.permutation_test(Y, X, [0, 1, 0], n_perm=args.n_perm, seed=i, alpha=args.alpha)
        hits += bool(np.any(res.p_fwer <= args.alpha))
    out["glm_with_covariate"] = summary(hits, args.n_sim, args.alpha, time.perf_counter() - t0)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
