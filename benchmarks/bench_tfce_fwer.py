"""Family-wise error rate of TFCE (and of the maximum t) under the null, by simulation.

Each simulated study draws subjects from one distribution (white noise
smoothed with the heat kernel at sigma on an irregular 2D voxel domain, 8-connected),
runs the permutation test with ``tfce=`` and ``n_perm`` seeded random
permutations, and records whether any point has ``p_fwer_tfce <= alpha``
(and ``p_fwer <= alpha``).  Three designs: two-sample 8 + 8
(:func:`hksmooth.two_sample_test`), paired with 12 subjects (sign flips,
:func:`hksmooth.paired_test`), and a GLM with a nuisance covariate that
explains much of the data (Freedman-Lane, :func:`hksmooth.permutation_test`).
Prints JSON: the measured FWER, its Clopper-Pearson 95 % interval and the
central 99.9 % binomial range of ``n_sim`` studies at ``alpha``, the runtime.

    python benchmarks/bench_tfce_fwer.py [--n-sim 1000] [--n-perm 199] [--sigma 0.1]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth as hk

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_fwer  # noqa: E402 (the null fields and the binomial summary are bench_fwer's)
from bench_fwer import fields, summary  # noqa: E402

SEED = 20261215


def domain_basis():
    return bench_fwer.domain_basis(connectivity=8)


def run(design, basis, tf, args, rng):
    hits_tfce = hits_t = 0
    t0 = time.perf_counter()
    for i in range(args.n_sim):
        if design == "two_sample":
            y = fields(basis, rng, 16, args.sigma)
            res = hk.two_sample_test(y[:8], y[8:], n_perm=args.n_perm, seed=1000 + i, alpha=args.alpha, tfce=tf)
        elif design == "paired":
            d = fields(basis, rng, 12, args.sigma)
            res = hk.paired_test(d, np.zeros_like(d), n_perm=args.n_perm, seed=2000 + i, alpha=args.alpha, tfce=tf)
        else:
            N = 14
            age = rng.normal(0, 1, N)
            X = np.column_stack([np.ones(N), np.repeat([1.0, 0.0], N // 2), age])
            Y = fields(basis, rng, N, args.sigma) + 2.0 * age[:, None]
            res = hk.permutation_test(Y, X, [0, 1, 0], n_perm=args.n_perm, seed=3000 + i, alpha=args.alpha, tfce=tf)
        hits_tfce += bool(np.any(res.p_fwer_tfce <= args.alpha))
        hits_t += bool(np.any(res.p_fwer <= args.alpha))
    return {
        "tfce": summary(hits_tfce, args.n_sim, args.alpha),
        "max_t": summary(hits_t, args.n_sim, args.alpha),
        "seconds": round(time.perf_counter() - t0, 2),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n-sim", type=int, default=1000)
    p.add_argument("--n-perm", type=int, default=199)
    p.add_argument("--sigma", type=float, default=0.1)
    p.add_argument("--alpha", type=float, default=0.05)
    p.add_argument("--designs", nargs="+", default=["two_sample", "paired", "glm_with_covariate"])
    args = p.parse_args(argv)
    basis = domain_basis()
    tf = hk.TFCE.from_domain(basis.domain)  # E = 0.5, H = 2, dh = max / 100, extent = area
    out = {"n_points": basis.n_points, "n_sim": args.n_sim, "n_perm": args.n_perm, "sigma": args.sigma,
           "alpha": args.alpha, "tfce": {"E": tf.E, "H": tf.H, "n_steps": tf.n_steps}}
    for k, design in enumerate(args.designs):
        out[design] = run(design, basis, tf, args, np.random.default_rng(SEED + k))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
