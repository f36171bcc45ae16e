"""Speed of one whole-brain TFCE map: the compiled union-find TFCE against the scipy reference.

One two-sided TFCE map (``TFCE(t+) - TFCE(t-)``, ``E = 0.5, H = 2``,
``dh = max / 100`` of each tail, extent = volume) on nilearn's 2 mm MNI152
brain mask with a smooth random field (white noise smoothed by a Gaussian of
``--fwhm`` mm, scaled to unit standard deviation inside the mask, times
``--scale``), computed by the compiled implementation
(:mod:`hksmooth_native.ctfce`) and by the scipy ``connected_components``
reference in the same process.  Times are the minimum over ``--repeats`` runs
of the process CPU time (robust on a shared machine) with the wall time of
that run; the graph's CSR form is built once, outside the timing (as in a
permutation test, where one ``TFCE`` serves every permutation).  Prints JSON:
both times, their ratio, the largest relative difference of the two maps, and
the projected time of 1000 permutations (1000 maps, compiled).

    python benchmarks/bench_tfce_speed.py [--connectivity 6] [--fwhm 6] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy import ndimage

import hksmooth as hk
from hksmooth.analysis.tfce import TFCE

SEED = 20261215


def brain_mask():
    from nilearn.datasets import load_mni152_brain_mask

    img = load_mni152_brain_mask(resolution=2)
    mask = np.asarray(img.get_fdata()) > 0.5
    return mask, tuple(float(z) for z in img.header.get_zooms()[:3])


def timed(fn, repeats):
    """``(result, cpu seconds, wall seconds)`` of the run with the least CPU time."""
    best = None
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        c, w = time.process_time() - c0, time.perf_counter() - w0
        if best is None or c < best[1]:
            best = (out, c, w)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connectivity", type=int, default=6, choices=(6, 18, 26))
    ap.add_argument("--fwhm", type=float, default=6.0, help="smoothness of the random field, mm")
    ap.add_argument("--scale", type=float, default=3.0, help="standard deviation of the field (a t-map)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    mask, spacing = brain_mask()
    dom = hk.Domain.from_mask(mask, spacing=spacing, connectivity=args.connectivity)
    rng = np.random.default_rng(SEED)
    sd = [args.fwhm / (np.sqrt(8 * np.log(2)) * s) for s in spacing]
    field = ndimage.gaussian_filter(rng.standard_normal(mask.shape), sd)[mask]
    t = args.scale * (field - field.mean()) / field.std()

    fast = TFCE.from_domain(dom)
    ref = TFCE.from_domain(dom, use_compiled=False)
    if fast.implementation != "compiled":
        raise SystemExit("hksmooth_native.ctfce is not built: python setup.py build_ext --inplace")
    fast.neighbours  # noqa: B018 - build the CSR graph once, outside the timing
    a, cpu_c, wall_c = timed(lambda: fast(t, tail="two-sided"), args.repeats)
    b, cpu_s, wall_s = timed(lambda: ref(t, tail="two-sided"), max(1, min(args.repeats, 3)))
    nz = b != 0
    rel = float(np.max(np.abs(a - b)[nz] / np.abs(b[nz]))) if nz.any() else 0.0
    print(json.dumps({
        "mask": "MNI152 brain mask 2 mm (nilearn)",
        "n_points": dom.n_points,
        "n_edges": int(fast.p.size),
        "connectivity": args.connectivity,
        "fwhm_mm": args.fwhm,
        "tail": "two-sided",
        "compiled_s": round(cpu_c, 4),
        "compiled_wall_s": round(wall_c, 4),
        "scipy_s": round(cpu_s, 4),
        "scipy_wall_s": round(wall_s, 4),
        "ratio": round(cpu_s / cpu_c, 1),
        "max_relative_difference": rel,
        "identical_zero_sets": bool(np.array_equal(a == 0, b == 0)),
        "projected_1000_permutations_s": {"compiled": round(1000 * cpu_c, 1), "scipy": round(1000 * cpu_s, 1)},
        "target": {"ratio_at_least": 20, "compiled_below_s": 0.1,
                   "met": bool(cpu_s / cpu_c >= 20 and cpu_c < 0.1)},
    }, indent=2))


if __name__ == "__main__":
    main()
