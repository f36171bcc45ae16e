"""Heat-kernel smoothing of a lung-vessel-like tree up to the large-bandwidth limit (Chung and Wang, fig. 6)
=========================================================================================================


The sample ``examples/data/vessels.nii.gz`` holds, inside the 7-piece vessel
mask ``vessels_mask.nii.gz`` (96^3, 1 mm), the normalised coordinate
``(i + j + k) / (3 (n - 1))`` plus Gaussian noise (sd 0.1).  The script
smooths it with Neumann conditions at ``sigma = 0.01, 0.1, 1`` and ``10000``
mm^2 and draws the four results in one PNG (the surface voxels of the tree,
seen from one side, coloured by the smoothed value).  At ``sigma = 10^4`` the
signal is constant on each piece (Theorem 4.3: the limit is the mean over
each connected component), so the last panel is coloured by component: the
pieces are counted and labelled by :func:`hksmooth.find_components`, which
cross-checks the multiplicity of the zero eigenvalue, the constants of the
large-sigma smoothing and ``scipy.ndimage.label``.

Small sigmas are smoothed exactly (Chebyshev action of
``exp(-sigma A^-1 C)``, :func:`hksmooth.heat_kernel_smooth` with ``method='exact'``); sigma = 10^4 with
the low Neumann modes (the other modes are damped by ``exp(-10^4 lambda_1)``,
about ``1e-24`` here).

Usage::

    python examples/plot_vessel_components.py                # examples/output/vessel_components.png
    python examples/plot_vessel_components.py --out-dir /tmp/figs --connectivity 26

It takes a few seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth
from hksmooth.io import load_nifti
from hksmooth.qc import figures, style

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()
DEFAULT_IMAGE = HERE / "data" / "vessels.nii.gz"
DEFAULT_MASK = HERE / "data" / "vessels_mask.nii.gz"
DEFAULT_OUT = HERE / "output"
SIGMAS = (0.01, 0.1, 1.0, 1e4)


def smooth_small_sigmas(domain, values, sigmas):
    """Exact smoothing (Chebyshev, no eigenvectors) at the small bandwidths."""
    result, info = hksmooth.heat_kernel_smooth(values, domain, list(sigmas), method="exact", return_info=True)
    return result, f"{info.method}, Chebyshev degree {info.degree}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    parser.add_argument("--image", type=Path, default=DEFAULT_IMAGE, help="noisy signal (NIfTI)")
    parser.add_argument("--mask", type=Path, default=DEFAULT_MASK, help="vessel mask (NIfTI)")
    parser.add_argument("--out-dir", type=Path, default=DEFAULT_OUT, help=f"directory of the PNG (default {DEFAULT_OUT})")
    parser.add_argument("--connectivity", type=int, choices=(6, 18, 26), default=6, help="voxel neighbours")
    parser.add_argument("--view", type=float, nargs=2, default=(22.0, -60.0), metavar=("ELEV", "AZIM"))
    args = parser.parse_args(argv)
    t_start = time.perf_counter()

    img, data = load_nifti(args.image)
    mask_img, mask = load_nifti(args.mask, what="mask")
    domain = hksmooth.Domain.from_mask(mask, affine=mask_img.affine, connectivity=args.connectivity)
    values = domain.from_volume(data).astype(float)

    t0 = time.perf_counter()
    small = SIGMAS[:-1]
    smoothed, how = smooth_small_sigmas(domain, values, small)
    t_small = time.perf_counter() - t0

    t0 = time.perf_counter()
    comps = hksmooth.find_components(domain, sigma=SIGMAS[-1])
    basis = hksmooth.compute_eigenbasis(domain, comps.n_components + 4, low_modes=True)
    limit = hksmooth.heat_kernel_smooth(values, basis, SIGMAS[-1])
    t_large = time.perf_counter() - t0

    labels = comps.labels
    means = np.bincount(labels, weights=values) / np.bincount(labels)
    spread = max(float(np.ptp(limit[labels == c])) for c in range(comps.n_components))
    deviation = float(np.abs(limit - means[labels]).max())

    # ---------------------------------------------------------------- figure
    shown = domain.boundary  # surface voxels are what one sees
    pts = domain.points[shown]
    fig = figures.new_figure(17.0, 6.4)
    fig.set_layout_engine("none")  # 3D axes: placed by hand
    vmin, vmax = np.percentile(values, [1, 99])
    panels = [(smoothed[:, i], rf"$\sigma$ = {s:g} mm$^2$" + "\n" + f"(FWHM {hksmooth.sigma_to_fwhm(s):.2g} mm)")
              for i, s in enumerate(small)]
    panels.append((None, rf"$\sigma$ = {SIGMAS[-1]:g} mm$^2$" + "\n"
                   + f"constant on each of the {comps.n_components} pieces"))
    colours = style.label_colours(comps.n_components)
    axes = []
    for j, (vals, title) in enumerate(panels):
        ax = fig.add_axes((0.005 + 0.25 * j, 0.22, 0.235, 0.62), projection="3d")
        axes.append(ax)
        if vals is None:
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=[colours[c] for c in labels[shown]], s=3,
                       depthshade=True, linewidths=0)
            from matplotlib.patches import Patch

            fig.legend(handles=[Patch(color=colours[c], label=f"piece {c + 1}: mean {means[c]:.3f}")
                                for c in range(comps.n_components)], loc="lower right", ncols=3, fontsize=9,
                       bbox_to_anchor=(0.995, 0.005), title="connected piece (hksmooth.find_components): its mean")
        else:
            sc = ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=vals[shown], cmap=style.VALUE_CMAP, vmin=vmin,
                            vmax=vmax, s=3, depthshade=True, linewidths=0)
        ax.set_title(title)
        ax.view_init(*args.view)
        ax.set_box_aspect(np.ptp(domain.points, axis=0))
        for setter, name in ((ax.set_xlabel, "x"), (ax.set_ylabel, "y"), (ax.set_zlabel, "z")):
            setter(f"{name} (mm)", labelpad=-8)
        ax.tick_params(labelsize=7, pad=-2)
    cax = fig.add_axes((0.06, 0.09, 0.44, 0.035))
    fig.colorbar(sc, cax=cax, orientation="horizontal",
                 label="smoothed value (image units: the normalised coordinate plus noise)")
    figures.suptitle(fig, "Heat-kernel smoothing of a noisy coordinate on a 7-piece vessel tree (Neumann): the "
                          "large-sigma limit is the mean of each connected piece")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    out = args.out_dir / "vessel_components.png"
    out.write_bytes(figures.png_bytes(fig))

    print(f"{domain.n_points} voxels, connectivity {domain.grid.connectivity}")
    print(f"sigma {', '.join(f'{s:g}' for s in small)}: {how}, {t_small:.2f} s")
    print(comps.summary())
    print(
        f"sigma {SIGMAS[-1]:g}: largest spread within a piece {spread:.2e}, "
        f"largest deviation from the piece mean {deviation:.2e} ({t_large:.2f} s)"
    )
    print(f"piece means: {', '.join(f'{m:.4f}' for m in means)}")
    print(f"wrote {out} in {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
