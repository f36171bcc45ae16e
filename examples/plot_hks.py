"""Heat kernel signatures (Sun, Ovsjanikov and Guibas): three figures on a starfish and its poses
==============================================================================================


The surface is a "starfish" (:func:`sample_surfaces.starfish`): a sphere
with six arms of three lengths (long along x, medium along y, short along
z), about 10k vertices, unitless; the poses bend its arms (nearly
isometric: lengths along the surface barely change).  For each pose the
script computes 200 Laplace-Beltrami modes (lumped mass) and writes:

* ``hks_curves.png``: ``HKS(x, t) = K_t(x, x)`` against ``log t`` at the
  tips of a long, a medium and a short arm and at a point of the body, with
  the flat-plane value ``1 / (4 pi t)`` (small ``t``) and ``1 / area``
  (``t -> infinity``): at small ``t`` the HKS measures curvature, at large
  ``t`` the shape around the point;
* ``hks_distance.png``: the multi-scale scaled-HKS distance
  ``d_[t1, t2](x0, x)`` from the tip ``x0`` of the +x arm for a small, a
  middle and a large time interval (the first 20, 50 and all 100 of the
  log-spaced default times): over a small interval the distance compares
  local curvature (the tips of the medium arms look like ``x0`` too), over
  a large one whole arms (only the tip of the other long arm stays alike);
* ``hks_poses_mds.png``: the poses, and a classical-MDS map of the scaled
  HKS of eight points (six tips, two body points) in every pose: the same
  point lands in the same place whatever the pose (the HKS is invariant
  under isometries), and the tips of equally long arms coincide.

Usage::

    python examples/plot_hks.py                    # examples/output/hks_*.png
    python examples/plot_hks.py --quick            # 2.5k vertices, 80 modes

A failed off-screen render is an error (exit 1).  About 20-60 s (the
eigen-solves; ``--quick`` about 10 s).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth
from hksmooth.qc import figures, render, style

from sample_surfaces import starfish_poses

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()

DEFAULT_OUT = HERE / "output"
#: landmark name -> direction from the centre (the vertex farthest along it)
LANDMARKS = (
    ("+x tip (long arm)", (1, 0, 0)),
    ("-x tip (long arm)", (-1, 0, 0)),
    ("+y tip (medium arm)", (0, 1, 0)),
    ("-y tip (medium arm)", (0, -1, 0)),
    ("+z tip (short arm)", (0, 0, 1)),
    ("-z tip (short arm)", (0, 0, -1)),
    ("body (+x+y+z)", (1, 1, 1)),
    ("body (-x-y+z)", (-1, -1, 1)),
)
VIEW = [("oblique", np.array([0.55, -0.8, 0.65]) / np.linalg.norm([0.55, -0.8, 0.65]), (0.0, 0.0, 1.0))]


def landmarks(vertices):
    """Vertex index of every landmark (on the unbent starfish)."""
    u = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    out = []
    for _, d in LANDMARKS:
        d = np.asarray(d, float) / np.linalg.norm(d)
        out.append(int(np.argmax(u @ d)))
    return np.array(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--out-dir", type=Path, default=DEFAULT_OUT, help=f"directory of the PNGs (default {DEFAULT_OUT})")
    ap.add_argument("--n-eigs", type=int, default=200, help="Laplace-Beltrami modes per pose (default 200)")
    ap.add_argument("--poses", type=int, default=4, help="number of poses, the unbent one first (default 4)")
    ap.add_argument("--quick", action="store_true", help="2.5k vertices and 80 modes, for tests")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    n_eigs = 80 if args.quick else args.n_eigs
    poses, faces = starfish_poses(args.poses, nsub=4 if args.quick else 5)
    bases = []
    for v in poses:
        dom = hksmooth.Domain.from_mesh(v, faces)
        bases.append(hksmooth.compute_eigenbasis(dom, n_eigs, lumped=True))
    print(f"{len(poses)} poses, {len(poses[0])} vertices, {n_eigs} modes each in {time.perf_counter() - t_start:.1f} s")
    basis = bases[0]
    times = hksmooth.default_times(basis, 100)
    marks = landmarks(poses[0])
    args.out_dir.mkdir(parents=True, exist_ok=True)
    written = []

    # ------------------------------------------------------------ HKS against log t
    H = hksmooth.hks(basis, times)
    fig = figures.new_figure(8.5, 5.2)
    ax = fig.subplots()
    colours = style.label_colours(len(LANDMARKS))
    for k in (0, 2, 4, 6):
        ax.loglog(times, H[marks[k]], lw=2.2, color=colours[k], label=LANDMARKS[k][0])
    ax.loglog(times, 1.0 / (4.0 * np.pi * times), "k--", lw=1.2, label="flat plane: 1 / (4 pi t)")
    ax.axhline(1.0 / basis.domain.measure, color="k", ls=":", lw=1.2, label="t -> infinity: 1 / area")
    ax.set_xlabel("diffusion time t (length unit$^2$, log scale)")
    ax.set_ylabel("HKS(x, t) = $K_t(x, x)$ (1/length unit$^2$)")
    ax.set_title("Heat kernel signature at four points of the starfish: curvature at small t, shape at large t")
    ax.legend(loc="lower left")
    ax.grid(alpha=0.3, which="both")
    written.append(args.out_dir / "hks_curves.png")
    written[-1].write_bytes(figures.png_bytes(fig))

    # ------------------------------------------------------------ scaled-HKS distance, three intervals
    source = marks[0]
    images, titles = [], []
    for upto, name in ((20, "small"), (50, "middle"), (100, "large")):
        t = times[:upto]
        d = hksmooth.hks_distance(basis, source, times=t)
        imgs = render.render_surface(poses[0], faces, d / d.max(), cmap=style.MAGNITUDE_CMAP, clim=(0.0, 1.0),
                                     views=VIEW, marker=poses[0][source], marker_radius=0.08)
        images += imgs
        titles.append(f"{name} interval: t in [{t[0]:.2g}, {t[-1]:.2g}]")
    fig = figures.panel_grid(
        images, titles, n_cols=3,
        colourbars=[(style.MAGNITUDE_CMAP, (0.0, 1.0), "scaled-HKS distance from the +x tip / its maximum", [0, 1, 2])],
        title="Multi-scale scaled-HKS distance from the tip of the +x arm (cyan): a small time interval compares "
              "local curvature (the medium arms' tips look alike too), a large one whole arms (only the other long "
              "arm's tip stays alike)",
    )
    written.append(args.out_dir / "hks_distance.png")
    written[-1].write_bytes(figures.png_bytes(fig))

    # ------------------------------------------------------------ poses and their MDS map
    sample = times[::5]
    desc = np.vstack([np.log(hksmooth.scaled_hks(b, sample)[marks]) for b in bases])  # (poses * 8, 20)
    D = np.sqrt(np.sum((desc[:, None, :] - desc[None, :, :]) ** 2, axis=-1))
    xy, _ = hksmooth.classical_mds(D, 2)
    pose_images = []
    for v in poses:
        def add(p, v=v):
            import pyvista as pv

            p.add_mesh(render.polydata(v, faces), color="lightgrey", smooth_shading=True)
            for k, m in enumerate(marks):
                p.add_mesh(pv.Sphere(radius=0.12, center=tuple(v[m])), color=colours[k][:3])
        pose_images += render.render_scene(add, views=VIEW, size=(480, 420))
    fig = figures.new_figure(3.2 * len(poses), 3.0 + 5.4)
    grid = fig.add_gridspec(2, len(poses), height_ratios=(3.0, 5.4))
    for k, img in enumerate(pose_images):
        ax = fig.add_subplot(grid[0, k])
        ax.imshow(img)
        ax.set_axis_off()
        ax.set_title("unbent" if k == 0 else f"pose {k}")
    ax = fig.add_subplot(grid[1, :])
    markers = "osD^v<>p"
    n = len(LANDMARKS)
    for k in range(len(poses)):
        for j in range(n):
            ax.scatter(*xy[k * n + j], s=90, color=colours[j], marker=markers[k % len(markers)],
                       edgecolors="k", linewidths=0.6, label=LANDMARKS[j][0] if k == 0 else None)
    for k in range(len(poses)):
        ax.scatter([], [], color="w", edgecolors="k", marker=markers[k % len(markers)],
                   label="unbent" if k == 0 else f"pose {k}")
    ax.set_xlabel("MDS coordinate 1 (distance of log scaled HKS, dimensionless)")
    ax.set_ylabel("MDS coordinate 2 (dimensionless)")
    ax.set_title("Classical MDS of the log scaled HKS (20 times) of eight points in every pose")
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=9)
    ax.grid(alpha=0.3)
    figures.suptitle(fig, "The HKS of a point barely changes when the starfish bends its arms: each point's four "
                          "poses land together (colours), and the tips of equally long arms coincide")
    written.append(args.out_dir / "hks_poses_mds.png")
    written[-1].write_bytes(figures.png_bytes(fig))

    spread = max(float(np.ptp(xy[j::n], axis=0).max()) for j in range(n))
    print(f"MDS: largest spread of one point over the poses {spread:.3g}, map size {float(np.ptp(xy, axis=0).max()):.3g}")
    for path in written:
        print(f"wrote {path}")
    print(f"done in {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
