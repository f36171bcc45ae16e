"""Laplace-Beltrami eigenfunctions on a brain structure's surface
==============================================================


The surface is the marching-cubes boundary of the MNI152 2 mm brain mask
that nilearn ships (:func:`sample_surfaces.brain_surface`, about 33k
vertices, lightly smoothed), or any closed mesh given with ``--mesh``.  The
script computes the first Laplace-Beltrami eigenpairs ``C psi = lambda A psi``
(cotan stiffness, consistent mass, shift-invert Lanczos) and renders
``psi_1 .. psi_6`` off screen from two views, each with a symmetric colour
range and its eigenvalue in 1/mm^2 (``psi_0`` is the constant).  The low
modes are the surface's smoothest patterns: front to back, left to right,
top to bottom, then their products; heat-kernel smoothing keeps the low
modes and damps mode ``j`` by ``exp(-sigma lambda_j)``.

Usage::

    python examples/plot_eigenfunctions.py                     # examples/output/brain_eigenfunctions.png
    python examples/plot_eigenfunctions.py --mesh lh.white --out-dir /tmp/figs

Writes ``brain_eigenfunctions.png``.  A failed off-screen render is an error
(exit 1).  About 5-10 s.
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
N_SHOWN = 6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--mesh", help="closed surface file (default: the MNI152 brain mask surface from nilearn)")
    ap.add_argument("--out-dir", type=Path, default=DEFAULT_OUT, help=f"directory of the PNG (default {DEFAULT_OUT})")
    ap.add_argument("--resolution", type=int, choices=(1, 2), default=2, help="MNI152 mask resolution, mm (default 2)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    vertices, faces, label = mesh_or_brain(args.mesh, args.resolution)
    dom = hksmooth.Domain.from_mesh(vertices, faces)
    t0 = time.perf_counter()
    basis = hksmooth.compute_eigenbasis(dom, N_SHOWN + 1)
    t_eig = time.perf_counter() - t0
    lam, psi = basis.eigenvalues, basis.eigenfunctions

    views = [("left", (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)), ("top", (0.0, 0.0, 1.0), (0.0, 1.0, 0.0))]
    images, titles = [], []
    for j in range(1, N_SHOWN + 1):
        m = float(np.abs(psi[:, j]).max())
        imgs = render.render_surface(vertices, faces, psi[:, j] / m, cmap=style.SIGNED_CMAP, clim=(-1.0, 1.0),
                                     views=views, size=(520, 420))
        for (vname, _, _), img in zip(views, imgs):
            images.append(img)
            titles.append(rf"$\psi_{j}$ seen from the {vname}" + "\n" + rf"$\lambda_{j}$ = {lam[j]:.3g} mm$^{{-2}}$")
    fig = figures.panel_grid(
        images, titles, n_cols=4, colourbars=[(style.SIGNED_CMAP, (-1.0, 1.0), r"$\psi_j$ / max $|\psi_j|$",
                                              list(range(len(images))))],
        title=f"Laplace-Beltrami eigenfunctions 1-{N_SHOWN} of the {label}: the smoothest patterns of the "
              "surface, the first modes heat-kernel smoothing keeps",
    )
    args.out_dir.mkdir(parents=True, exist_ok=True)
    out = args.out_dir / "brain_eigenfunctions.png"
    out.write_bytes(figures.png_bytes(fig))
    print(f"{label}: {dom.n_points} vertices, area {dom.measure:.0f} mm^2; {basis.n_eigs} modes in {t_eig:.1f} s")
    print("eigenvalues (1/mm^2): " + ", ".join(f"{v:.4g}" for v in lam))
    print(f"wrote {out} in {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
