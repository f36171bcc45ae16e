"""The vessel tree as a tetrahedral mesh, coloured by a heat-kernel smoothed signal
================================================================================


The sample ``examples/data/vessels_mask.nii.gz`` (96^3, 1 mm, 7 separate
trees of tubes of radius 1.7-3 voxels) is tetrahedralized with
:meth:`hksmooth.Domain.from_mask_tetra`: marching cubes at level 0.5 in
physical coordinates, a light constrained smoothing of the surface, then
pytetwild, one piece at a time (edge length 1.5 mm by default).  The mesh's
boundary follows the round tubes instead of the voxel staircase.  The image
``vessels.nii.gz`` (the normalised coordinate ``(i + j + k) / (3 (n - 1))``
plus noise of sd 0.1 inside the mask) is interpolated to the mesh vertices
(trilinear, from the mask's voxels only) and smoothed with the P1 tet heat
kernel, Neumann conditions, ``sigma = 4 mm^2`` (FWHM 6.7 mm).

The script renders off screen with pyvista, in one PNG of three panels: the
noisy data at the vertices, the smoothed signal on the mesh's boundary
surface, and every piece cut through its own centre (so that all seven
show), with the tets' edges, coloured by the smoothed signal; one colour
range and one colour bar for the three.  It prints the mesh figures
(pieces, tets, volume against the voxel volume, minimum dihedral angle) and
the timings.  The mesh is cached (``--cache-dir``, default
``$HKSMOOTH_CACHE_DIR`` or ``~/.cache/hksmooth``), so a second run skips the
meshing; ``--no-cache`` turns that off.

Usage::

    python examples/plot_vessel_tet.py                   # examples/output/vessel_tet.png
    python examples/plot_vessel_tet.py --out-dir /tmp/figs --edge-length 1.0 --save-mesh /tmp/v.vtu

A failed off-screen render is an error (exit 1).  Meshing takes about
10-40 s on two cores (once; then the cache).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import nibabel as nib
import numpy as np

import hksmooth

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()
DATA = HERE / "data"
DEFAULT_OUT = HERE / "output"
SIGMA = 4.0  # mm^2


def compute(edge_length=None, sigma=SIGMA, cache=True, cache_dir=None):
    img = nib.load(str(DATA / "vessels.nii.gz"))
    mask_img = nib.load(str(DATA / "vessels_mask.nii.gz"))
    data = np.asanyarray(img.dataobj).astype(np.float64)
    mask = np.asanyarray(mask_img.dataobj) > 0
    t0 = time.perf_counter()
    dom = hksmooth.Domain.from_mask_tetra(
        mask, affine=mask_img.affine, edge_length=edge_length, cache=cache, cache_dir=cache_dir
    )
    t_mesh = time.perf_counter() - t0
    raw = dom.from_volume(data)
    t0 = time.perf_counter()
    smoothed, info = hksmooth.heat_kernel_smooth(raw, dom, sigma, bc="neumann", return_info=True)
    t_smooth = time.perf_counter() - t0
    q = dom.quality
    voxel_volume = float(mask.sum() * abs(np.linalg.det(mask_img.affine[:3, :3])))
    print(
        f"tet mesh: {dom.n_components} pieces, {dom.n_points} vertices, {q.n_tets} tets, "
        f"volume {dom.measure:.0f} mm^3 (voxels {voxel_volume:.0f} mm^3), dihedral angles "
        f"{q.min_dihedral_deg:.1f}-{q.max_dihedral_deg:.1f} deg, {t_mesh:.1f} s; "
        f"smoothing ({info.method}) {t_smooth:.2f} s",
        file=sys.stderr,
    )
    return dom, raw, smoothed


def render(dom, raw, smoothed, out: Path, sigma=SIGMA):
    """Three panels: data and smoothed signal on the boundary surface, and every piece clipped through its centre."""
    import pyvista as pv

    from hksmooth.qc import figures, render, style

    cells = np.column_stack([np.full(len(dom.tets), 4), dom.tets]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(len(dom.tets), pv.CellType.TETRA, dtype=np.uint8), dom.points)
    grid.point_data["data"] = raw
    grid.point_data["smoothed"] = smoothed
    lim = tuple(float(v) for v in np.percentile(raw, [1, 99]))
    surface = grid.extract_surface(algorithm="dataset_surface")
    # every piece cut through its own centre, so that the tets of all 7 show
    labels = np.asarray(dom.component_labels)
    cut = []
    for c in range(dom.n_components):
        keep = np.flatnonzero(np.all(labels[dom.tets] == c, axis=1))
        piece = grid.extract_cells(keep)
        centre = dom.points[labels == c].mean(axis=0)
        cut.append(piece.clip(normal=(0, 0, 1), origin=centre, crinkle=True))
    clipped = cut[0].merge(cut[1:]) if len(cut) > 1 else cut[0]
    view = [("oblique", np.array([150.0, -190.0, 130.0]) / np.linalg.norm([150.0, -190.0, 130.0]), (0.0, 0.0, 1.0))]
    panels = [
        ("noisy data at the mesh vertices", surface, "data", False),
        (f"heat-kernel smoothed, sigma = {sigma:g} mm\u00b2 (FWHM {hksmooth.sigma_to_fwhm(sigma):.2g} mm)",
         surface, "smoothed", False),
        (f"all {dom.n_components} pieces cut through their centres: the tets, smoothed", clipped, "smoothed", True),
    ]
    images = []
    for _, mesh, scalars, edges in panels:
        def add(p, mesh=mesh, scalars=scalars, edges=edges):
            p.add_mesh(mesh.copy(), scalars=scalars, clim=lim, cmap=style.VALUE_CMAP, show_edges=edges,
                       edge_color="black", line_width=0.3, smooth_shading=not edges, show_scalar_bar=False)
        images += render.render_scene(add, views=view, size=(640, 560), centre=dom.points.mean(axis=0),
                                      extent=float(np.ptp(dom.points, axis=0).max()))
    fig = figures.panel_grid(
        images, [t for t, *_ in panels], n_cols=3, panel_width=4.8,
        colourbars=[(style.VALUE_CMAP, lim, "value (image units: the normalised coordinate plus noise)", [0, 1, 2])],
        title=f"The vessel tree as a tetrahedral mesh ({dom.n_components} pieces, {len(dom.tets)} tets): "
              "the noisy signal, its P1 heat-kernel smoothing, and the tets inside",
    )
    out.write_bytes(figures.png_bytes(fig))


def main(argv=None):
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--out-dir", type=Path, default=DEFAULT_OUT, help=f"directory of the PNG (default {DEFAULT_OUT})")
    ap.add_argument("--edge-length", type=float, help="target tet edge length, mm (default 1.5)")
    ap.add_argument("--sigma", type=float, default=SIGMA, help="diffusion time, mm^2 (default 4)")
    ap.add_argument("--cache-dir", help="mesh cache directory")
    ap.add_argument("--no-cache", action="store_true", help="do not read or write the mesh cache")
    ap.add_argument("--save-mesh", help="also write the mesh with both signals as a .vtu file")
    args = ap.parse_args(argv)
    out = args.out_dir / "vessel_tet.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    dom, raw, smoothed = compute(args.edge_length, args.sigma, not args.no_cache, args.cache_dir)
    if args.save_mesh:
        from hksmooth.io import save_tet_mesh

        save_tet_mesh(args.save_mesh, dom.points, dom.tets, point_data={"data": raw, "smoothed": smoothed}, force=True)
    render(dom, raw, smoothed, out, args.sigma)  # a failed render raises hksmooth.qc.RenderError
    print(out)
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
