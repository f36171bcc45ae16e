"""Heat-kernel smoothing of the coordinates of a noisy hippocampus-like surface at four bandwidths
===============================================================================================


Chung and Wang smooth the vertex coordinates of a hippocampus surface with
the heat kernel: the noise goes first, then finer and finer features, and at
large ``sigma`` the surface shrinks towards an ellipsoid-like blob (every
coordinate tends to its mean; the Neumann integral of each coordinate, i.e.
the area-weighted centroid, is conserved).  Here the surface is a synthetic
"hippocampus" (a curved, tapered tube with ridges on its head, about 10k
vertices; :func:`sample_surfaces.hippocampus`) with Gaussian noise along the
normals, or any closed mesh given with ``--mesh``.  The smoothing is the
exact heat operator ``expm(-sigma A^-1 C)`` applied by a Chebyshev expansion
(lumped mass, error bound 1e-8): the smallest bandwidth would need thousands of eigenmodes.

``surface_smoothing.png`` shows the noisy surface and the four smoothed
ones from above, coloured by the distance each vertex moved (one colour
range for all), with the same camera so that the shrinkage shows.

Usage::

    python examples/plot_surface_smoothing.py                 # examples/output/surface_smoothing.png
    python examples/plot_surface_smoothing.py --mesh lh.white --sigmas 1 5 20 80

The same smoothing from the shell:
``hksmooth surface noisy.vtk --data coords --sigma 0.01 -o smooth.vtk``.
A failed off-screen render is an error (exit 1).  About 10-40 s.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth
from hksmooth.io import load_surface
from hksmooth.qc import figures, render, style

from sample_surfaces import hippocampus

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()

DEFAULT_OUT = HERE / "output"
DEFAULT_SIGMAS = (0.002, 0.01, 0.05, 0.25)


def smooth_coordinates(vertices, faces, sigmas, tol=1e-8):
    """The coordinates smoothed at every sigma, exactly (Chebyshev action of the heat operator)."""
    dom = hksmooth.Domain.from_mesh(vertices, faces)
    t0 = time.perf_counter()
    out, info = hksmooth.heat_kernel_smooth(vertices, dom, list(sigmas), method="exact", lumped=True, tol=tol,
                                            return_info=True)
    print(f"exact smoothing: Chebyshev degree {info.degree}, error bound {np.max(info.error_estimate):.1e}, "
          f"{time.perf_counter() - t0:.2f} s")
    return [out[:, :, k] for k in range(len(sigmas))], dom


def main(argv=None):
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--mesh", help="closed surface file (default: the synthetic hippocampus with noise)")
    ap.add_argument("--sigmas", type=float, nargs=4, default=DEFAULT_SIGMAS, help="four bandwidths (units^2)")
    ap.add_argument("--out-dir", type=Path, default=DEFAULT_OUT, help=f"directory of the PNG (default {DEFAULT_OUT})")
    ap.add_argument("--quick", action="store_true", help="a coarser surface (2.5k vertices), for tests")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    if args.mesh:
        noisy, faces = load_surface(args.mesh)
    else:
        noisy, faces, _ = hippocampus(nsub=4 if args.quick else 5)
    sigmas = tuple(sorted(args.sigmas))
    smoothed, dom = smooth_coordinates(noisy, faces, sigmas)
    A = dom.mass(lumped=True)
    for s, pts in zip(sigmas, smoothed):
        drift = np.abs(np.sum(A @ pts, axis=0) - np.sum(A @ noisy, axis=0)).max()
        print(f"sigma {s:g}: mean displacement {np.linalg.norm(pts - noisy, axis=1).mean():.4g}, "
              f"integral of the coordinates conserved to {drift:.1e}")

    moved = [np.linalg.norm(pts - noisy, axis=1) for pts in smoothed]
    everything = np.concatenate(moved)
    lim = (float(np.percentile(everything, 1.0)), float(np.percentile(everything, 99.5)))
    top = [("above", np.array([0.0, -0.45, 1.0]) / np.hypot(0.45, 1.0), (0.0, 1.0, 0.0))]
    centre, extent = noisy.mean(axis=0), float(np.ptp(noisy, axis=0).max())

    def scene(points, scalars):
        mesh = render.polydata(points, faces)

        def add(p):
            if scalars is None:
                p.add_mesh(mesh, color="lightgrey", smooth_shading=False)
            else:
                mesh.point_data["moved"] = scalars
                p.add_mesh(mesh, scalars="moved", cmap=style.MAGNITUDE_CMAP, clim=lim, smooth_shading=True,
                           show_scalar_bar=False, log_scale=True)
        # one camera for all panels, fitted to the noisy surface: the shrinkage shows
        return render.render_scene(add, views=top, focus=(centre, 0.5 * extent), size=(600, 360))[0]

    images = [scene(noisy, None)] + [scene(pts, m) for pts, m in zip(smoothed, moved)]
    titles = ["noisy surface"] + [
        f"sigma = {s:g}, FWHM {hksmooth.sigma_to_fwhm(s):.3g}\nmean distance moved {m.mean():.3g}"
        for s, m in zip(sigmas, moved)
    ]
    fig = figures.panel_grid(
        images, titles, n_cols=5,
        colourbars=[(style.MAGNITUDE_CMAP, lim, "distance moved from the noisy surface (mesh units, log scale)",
                     [1, 2, 3, 4], "log")],
        title="Heat-kernel smoothing of a noisy hippocampus-like surface's coordinates: noise first, then detail, "
              "then the shape shrinks towards a blob (sigma in mesh units squared)",
    )
    args.out_dir.mkdir(parents=True, exist_ok=True)
    out = args.out_dir / "surface_smoothing.png"
    out.write_bytes(figures.png_bytes(fig))
    print(f"wrote {out} in {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
