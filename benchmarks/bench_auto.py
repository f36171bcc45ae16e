"""``method='auto'``'s cost model: predicted against measured seconds of both methods (issue 25).

Domains: fsaverage5's pial surface (10,242 vertices) and the same surface
subdivided twice (163,842 vertices), the MNI152 brain mask at 2 mm (about 0.23M
voxels) and at 1 mm (1.9M voxels), all with their default operators; FWHM 4
to 40 (the continuum mapping ``sigma = FWHM^2 / (16 ln 2)``, which is what the
cost model sees).  For every pair: :func:`hksmooth.smoothing.estimate_method_costs`
(the prediction), then the exact method timed (always: seconds at most) and the
spectral method timed where its prediction is below ``--spectral-limit``
seconds (an eigen-solve predicted at minutes is not run; its row says so), and
what ``auto`` chose against what was faster.  The target: predictions within
2x of the measurements, and auto never choosing a method more than 1.5x slower
than the other.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_auto.py [--domains surface_10k,surface_164k,mni2,mni1]
        [--fwhm 4,8,12,20,40] [--spectral-limit 120] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth as hk
from hksmooth.smoothing import choose_method, estimate_method_costs

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _domains(names):
    from bench_surface import _subdivide, surface_10k

    for name in names:
        if name.startswith("surface"):
            _, v, f = surface_10k()
            if name == "surface_164k":
                v, f = _subdivide(v, f, 2)
            yield name, hk.Domain.from_mesh(v, f)
        else:
            from nilearn import datasets

            res = 1 if name == "mni1" else 2
            img = datasets.load_mni152_brain_mask(resolution=res)
            mask = np.asanyarray(img.dataobj) > 0
            yield name, hk.Domain.from_mask(mask, affine=img.affine)


def _timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--domains", default="surface_10k,surface_164k,mni2,mni1")
    ap.add_argument("--fwhm", default="4,8,12,20,40")
    ap.add_argument("--spectral-limit", type=float, default=120.0)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--out")
    args = ap.parse_args()
    rows = []
    for name, dom in _domains(args.domains.split(",")):
        x = np.random.default_rng(0).standard_normal(dom.n_points)
        hk.heat_kernel_smooth(x, dom, 1.0, method="exact", tol=args.tol)  # warm: operators, caches
        for fwhm in (float(v) for v in args.fwhm.split(",")):
            sigma = fwhm**2 / (16.0 * math.log(2.0))  # the continuum law (the cost model's view)
            cost = estimate_method_costs(dom, sigma, tol=args.tol)
            chosen, reason = choose_method(dom, sigma, tol=args.tol)
            exact_s = min(_timed(lambda: hk.heat_kernel_smooth(x, dom, sigma, method="exact", tol=args.tol))
                          for _ in range(2))
            row = {"domain": name, "n_points": dom.n_points, "fwhm": fwhm, "sigma": round(sigma, 4),
                   "exact_predicted_s": round(cost["exact_s"], 4), "exact_measured_s": round(exact_s, 4),
                   "exact_ratio": round(cost["exact_s"] / exact_s, 2), "exact_path_degree": cost["degree"],
                   "spectral_predicted_s": (round(cost["spectral_s"], 3) if math.isfinite(cost["spectral_s"])
                                            else "not feasible"),
                   "n_modes": cost["n_modes"], "auto": chosen, "load": round(os.getloadavg()[0], 2)}
            if math.isfinite(cost["spectral_s"]) and cost["spectral_s"] <= args.spectral_limit:
                spectral_s = _timed(lambda: hk.heat_kernel_smooth(x, dom, sigma, method="spectral", tol=args.tol))
                row.update(spectral_measured_s=round(spectral_s, 3),
                           spectral_ratio=round(cost["spectral_s"] / spectral_s, 2))
                faster = "spectral" if spectral_s < exact_s else "exact"
                chosen_s = spectral_s if chosen == "spectral" else exact_s
                row.update(faster=faster, auto_over_faster=round(chosen_s / min(spectral_s, exact_s), 2))
            else:
                row.update(spectral_measured_s=None, faster="exact (spectral not run)")
            print(json.dumps(row), flush=True)
            rows.append(row)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
