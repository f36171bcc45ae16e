"""Geodesic distance from one point by the heat method (Crane, Weischedel and Wardetzky)
=====================================================================================


The surface is the marching-cubes boundary of the MNI152 2 mm brain mask
that nilearn ships (:func:`sample_surfaces.brain_surface`), or any mesh given
with ``--mesh``.  :func:`hksmooth.geodesic_distance` diffuses heat from the
source for a short time ``t = h^2`` (``h`` the mean edge length), normalises
the gradient of the result and integrates it back with one Poisson solve:
two sparse factorisations, no front propagation.  The PNG shows the distance
in mm from a point at the frontal pole, from the left and from above, with
isolines every 20 mm; the distance grows smoothly along the surface and
follows it into the folds, not through the air.

Usage::

    python examples/plot_geodesic.py                          # examples/output/geodesic.png
    python examples/plot_geodesic.py --mesh lh.pial --source 1234

It prints the heat-method distance against the shortest path along the
mesh's edges (Dijkstra), which is longer by a few percent (edge paths
zig-zag).  A failed off-screen render is an error (exit 1).  About 10 s.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth
from hksmooth.qc import figures, render, style

from sample_surfaces import mesh_or_brain

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()

DEFAULT_OUT = HERE / "output"
STEP = 20.0  # mm between isolines


def edge_path_distance(vertices, faces, source):
    """Shortest path along the mesh's edges (an upper bound of the geodesic distance)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import dijkstra

    e = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    graph = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return dijkstra(graph, directed=False, indices=source)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--mesh", help="surface file (default: the MNI152 brain mask surface from nilearn)")
    ap.add_argument("--source", type=int, help="source vertex (default: the frontal pole, largest y)")
    ap.add_argument("--out-dir", type=Path, default=DEFAULT_OUT, help=f"directory of the PNG (default {DEFAULT_OUT})")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    vertices, faces, label = mesh_or_brain(args.mesh)
    source = int(np.argmax(vertices[:, 1])) if args.source is None else args.source
    dom = hksmooth.Domain.from_mesh(vertices, faces)
    t0 = time.perf_counter()
    dist = hksmooth.geodesic_distance(dom, source)
    t_geo = time.perf_counter() - t0
    graph = edge_path_distance(vertices, faces, source)
    far = graph > 5 * STEP
    ratio = np.median(graph[far] / dist[far])

    lim = (0.0, float(dist.max()))
    mesh = render.polydata(vertices, faces)
    mesh.point_data["distance"] = dist
    isolines = mesh.contour(isosurfaces=np.arange(STEP, dist.max(), STEP), scalars="distance")

    def add(p):
        import pyvista as pv

        p.add_mesh(mesh, scalars="distance", cmap=style.MAGNITUDE_CMAP, clim=lim, smooth_shading=True,
                   show_scalar_bar=False)
        if isolines.n_points:
            p.add_mesh(isolines, color="white", line_width=3.0)
        p.add_mesh(pv.Sphere(radius=3.0, center=tuple(vertices[source])), color="cyan")

    views = [("from the left", (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)), ("from above", (0.0, 0.0, 1.0), (0.0, 1.0, 0.0))]
    images = render.render_scene(add, views=views, size=(640, 520))
    fig = figures.panel_grid(
        images, [f"seen {name}" for name, _, _ in views], n_cols=2, panel_width=4.6,
        colourbars=[(style.MAGNITUDE_CMAP, lim, f"geodesic distance from the source (mm), isolines every {STEP:g} mm",
                     [0, 1])],
        title=f"Heat-method geodesic distance on the {label} from a point at the frontal pole (cyan)",
    )
    args.out_dir.mkdir(parents=True, exist_ok=True)
    out = args.out_dir / "geodesic.png"
    out.write_bytes(figures.png_bytes(fig))
    print(f"{label}: {dom.n_points} vertices; heat-method distance in {t_geo:.2f} s, up to {dist.max():.1f} mm")
    print(f"shortest edge path / heat-method distance (median, beyond {5 * STEP:g} mm): {ratio:.3f}")
    print(f"wrote {out} in {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
