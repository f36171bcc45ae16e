"""The heat kernel is local for small t: the whole surface against a patch with a Dirichlet boundary
=================================================================================================


Sun, Ovsjanikov and Guibas argue that the heat kernel signature at small
times describes the neighbourhood of a point only.  Here the heat kernel
``k_t(x0, .)`` of a point on a bumpy closed surface is computed twice: on the
whole surface (Neumann, no boundary), and on the patch of the vertices
within geodesic distance ``r`` of ``x0`` (``SurfaceDomain.submesh``) with heat
leaking out through a Dirichlet boundary.  Both are the exact heat operator
applied to a unit impulse at ``x0`` (``method='exact'``, lumped mass, error
below 1e-10), so no eigenbasis truncation enters.

For small ``t`` the two agree to the solver's tolerance (1e-10): the heat
has not reached the cut, the difference falls like the Gaussian tail
``exp(-r^2 / 4t)`` (``r`` the distance to the cut) down to that floor; as ``t``
grows the patch loses heat through its boundary and the L2 difference over
the patch grows to the size of the kernel itself.  The figure
(``examples/output/local_heat_kernel.png``): the relative L2 difference
against ``t``, and the two kernels against the geodesic distance from ``x0``
at a small and a large ``t``.

Usage::

    python examples/plot_local_heat_kernel.py              # examples/output/local_heat_kernel.png
    python examples/plot_local_heat_kernel.py --nsub 3 --out /tmp/local.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import hksmooth as hk

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()

DEFAULT_OUT = HERE / "output" / "local_heat_kernel.png"


def bumpy_sphere(nsub):
    """A unit icosphere with smooth radial bumps (deterministic)."""
    import pyvista

    s = pyvista.Icosphere(radius=1.0, nsub=nsub)
    v = np.asarray(s.points, dtype=float)
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    r = 1.0 + 0.15 * np.sin(3 * u[:, 0]) * np.cos(2 * u[:, 1]) + 0.1 * u[:, 2] ** 3
    return u * r[:, None], np.asarray(s.regular_faces, dtype=np.int64)


def kernel_row(domain, point, t, bc):
    """``k_t(., point)``: the exact heat operator applied to an impulse of unit mass at ``point``."""
    impulse = np.zeros(domain.n_points)
    impulse[point] = 1.0 / domain.point_masses[point]
    return hk.heat_kernel_smooth(impulse, domain, t, method="exact", bc=bc, lumped=True, tol=1e-10)


def main(argv=None):
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="output PNG")
    ap.add_argument("--nsub", type=int, default=5, help="icosphere subdivisions (default 5: 10242 vertices)")
    ap.add_argument("--radius", type=float, default=0.6, help="geodesic radius of the patch (default 0.6)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    v, f = bumpy_sphere(args.nsub)
    whole = hk.Domain.from_mesh(v, f)
    x0 = int(np.argmax(v[:, 0]))
    geo = hk.geodesic_distance(whole, x0)
    patch, index = whole.submesh(geo < args.radius)
    local_x0 = int(np.flatnonzero(index == x0)[0])
    r_cut = float(geo[index[patch.boundary]].min())
    print(f"surface: {whole.n_points} vertices; patch: {patch.n_points} vertices within geodesic distance "
          f"{args.radius} of vertex {x0}, boundary at distance >= {r_cut:.3f}")

    interior = ~patch.boundary
    mass = patch.point_masses * interior        # the L2 norm of the patch (its free vertices)
    times = np.geomspace(1e-3, 1.0, 13)
    rel = []
    for t in times:
        g = kernel_row(whole, x0, t, "neumann")[index]
        loc = kernel_row(patch, local_x0, t, "dirichlet")
        rel.append(np.sqrt(mass @ (g - loc) ** 2 / (mass @ g**2)))
        print(f"t = {t:.4g}: relative L2 difference on the patch {rel[-1]:.3e} "
              f"(Gaussian tail exp(-r^2 / 4t) = {np.exp(-r_cut**2 / (4 * t)):.3e})")
    rel = np.array(rel)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    ax = axes[0]
    ax.loglog(times, np.maximum(rel, 1e-13), "o-", label="||k_whole - k_patch|| / ||k_whole|| on the patch")
    ax.loglog(times, np.exp(-r_cut**2 / (4 * times)), "k--", lw=1, label="exp(-r^2 / 4t), r = distance to the cut")
    ax.set_xlabel("t")
    ax.set_ylabel("relative L2 difference")
    ax.axhline(1e-10, color="grey", ls=":", lw=1, label="solver tolerance")
    ax.set_ylim(1e-13, 3)
    ax.set_title("local (Dirichlet patch) against global heat kernel")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3, which="both")
    d = geo[index]
    for ax, t in zip(axes[1:], (0.01, 0.3)):
        g = kernel_row(whole, x0, t, "neumann")[index]
        loc = kernel_row(patch, local_x0, t, "dirichlet")
        ax.plot(d, g, ".", ms=3, label="whole surface")
        ax.plot(d, loc, ".", ms=3, label="patch, Dirichlet")
        ax.axvline(r_cut, color="grey", ls="--", lw=1, label="the cut")
        ax.set_xlabel(f"geodesic distance from vertex {x0}")
        ax.set_ylabel("k_t(x0, x)")
        ax.set_title(f"t = {t}")
        ax.legend(fontsize=8, markerscale=4)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
