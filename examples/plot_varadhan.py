"""Varadhan's formula against the heat method and the exact great-circle distance on the unit sphere
=================================================================================================


``d(x, y) = lim_{t -> 0} sqrt(-4 t log k_t(x, y))`` (``hksmooth.varadhan_distance``,
normalised by ``sqrt(k_t(x, x) k_t(y, y))``) from a truncated eigenbasis, and
the heat method (``hksmooth.geodesic_distance``, Crane et al.), on an
icosphere, for the distances from the north pole.  The figure
(``examples/output/varadhan.png``):

* left: the relative error (rms over the points at great-circle distance 0.3
  to 1.5) as ``t`` decreases: first the bias of a finite ``t`` shrinks, then
  the truncation of the basis takes over once ``exp(-d^2 / 4t)`` falls to
  ``exp(-t lambda_max)``, at about ``t = d / (2 sqrt(lambda_max))``; the plain
  formula (not normalised) carries the extra bias ``4 t log(4 pi t)``; the
  heat method's error is a line;
* right: both estimates against the exact distance, Varadhan at three times.

Usage::

    python examples/plot_varadhan.py                       # examples/output/varadhan.png
    python examples/plot_varadhan.py --nsub 3 --n-eigs 225 --out /tmp/v.png
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth as hk

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()

DEFAULT_OUT = HERE / "output" / "varadhan.png"
BAND = (0.3, 1.5)


def main(argv=None):
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="output PNG")
    ap.add_argument("--nsub", type=int, default=4, help="icosphere subdivisions (default 4: 2562 vertices)")
    ap.add_argument("--n-eigs", type=int, default=400, help="eigenmodes (default 400)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    import pyvista

    sphere = pyvista.Icosphere(radius=1.0, nsub=args.nsub)
    v = np.asarray(sphere.points, dtype=float)
    f = np.asarray(sphere.regular_faces, dtype=np.int64)
    domain = hk.Domain.from_mesh(v, f)
    t0 = time.perf_counter()
    basis = hk.compute_eigenbasis(domain, args.n_eigs, lumped=True)
    lam_max = float(basis.eigenvalues[-1])
    print(f"icosphere nsub {args.nsub}: {len(v)} vertices, {basis.n_eigs} modes (lambda_max {lam_max:.1f}) "
          f"in {time.perf_counter() - t0:.1f} s")
    pole = int(np.argmax(v[:, 2]))
    exact = np.arccos(np.clip(v @ v[pole], -1.0, 1.0))
    band = (exact > BAND[0]) & (exact < BAND[1])

    def rms(d):
        rel = (d[band] - exact[band]) / exact[band]
        return float(np.sqrt(np.mean(np.where(np.isfinite(rel), rel, 1.0) ** 2)))   # NaN counts as 100%

    heat = hk.geodesic_distance(domain, pole)
    times = np.geomspace(0.5, 0.002, 16)
    normalised, plain = [], []
    for t in times:
        normalised.append(rms(hk.varadhan_distance(basis, pole, t)))
        plain.append(rms(hk.varadhan_distance(basis, pole, t, normalize=False)))
    best = int(np.argmin(normalised))
    onset = BAND[1] / (2.0 * np.sqrt(lam_max))
    print(f"heat method: rms relative error {rms(heat):.4f}")
    for t, a, b in zip(times, normalised, plain):
        print(f"t = {t:.4g}: Varadhan rms relative error {a:.4f} (plain formula {b:.4f})")
    print(f"best t = {times[best]:.4g} ({normalised[best]:.4f}); truncation sets in below "
          f"t = d_max / (2 sqrt(lambda_max)) = {onset:.3g} for d_max = {BAND[1]}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a0, a1) = plt.subplots(1, 2, figsize=(12, 4.8))
    a0.loglog(times, normalised, "o-", label="Varadhan, normalised kernel")
    a0.loglog(times, plain, "s--", label="Varadhan, plain formula")
    a0.axhline(rms(heat), color="k", ls=":", label="heat method")
    a0.axvline(onset, color="grey", ls="--", label="d_max / (2 sqrt(lambda_max))")
    a0.invert_xaxis()
    a0.set_xlabel("t (decreasing)")
    a0.set_ylabel(f"rms relative error, d in [{BAND[0]}, {BAND[1]}]")
    a0.set_title(f"{basis.n_eigs} modes: bias, then truncation")
    a0.legend(fontsize=8)
    a0.grid(alpha=0.3, which="both")
    order = np.argsort(exact)
    a1.plot(exact[order], exact[order], "k-", lw=1, label="exact")
    a1.plot(exact, heat, ".", ms=2, label=f"heat method ({rms(heat):.3f})")
    for k in (max(best - 4, 0), best, min(best + 4, len(times) - 1)):
        d = hk.varadhan_distance(basis, pole, times[k])
        a1.plot(exact, d, ".", ms=2, label=f"Varadhan, t = {times[k]:.3g} ({normalised[k]:.3f})")
    a1.set_xlabel("great-circle distance from the north pole")
    a1.set_ylabel("estimate")
    a1.set_title("estimates against the exact distance")
    a1.legend(fontsize=8, markerscale=5)
    a1.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
