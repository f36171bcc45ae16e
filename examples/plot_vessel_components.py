"""Heat-kernel smoothing of a lung-vessel-like tree up to the large-bandwidth limit (Chung and Wang, fig. 6).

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
    python examples/plot_vessel_components.py --out /tmp/v.png --connectivity 26

It takes a few seconds.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hksmooth  # noqa: E402
from hksmooth.io import load_nifti  # noqa: E402

HERE = Path(__file__).resolve().parent
DEFAULT_IMAGE = HERE / "data" / "vessels.nii.gz"
DEFAULT_MASK = HERE / "data" / "vessels_mask.nii.gz"
DEFAULT_OUT = HERE / "output" / "vessel_components.png"
SIGMAS = (0.01, 0.1, 1.0, 1e4)


def smooth_small_sigmas(domain, values, sigmas):
    """Exact smoothing (Chebyshev, no eigenvectors) at the small bandwidths."""
    result, info = hksmooth.heat_kernel_smooth(values, domain, list(sigmas), method="exact", return_info=True)
    return result, f"{info.method}, Chebyshev degree {info.degree}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--image", type=Path, default=DEFAULT_IMAGE, help="noisy signal (NIfTI)")
    parser.add_argument("--mask", type=Path, default=DEFAULT_MASK, help="vessel mask (NIfTI)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"PNG to write (default {DEFAULT_OUT})")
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
    fig = plt.figure(figsize=(15, 4.4), constrained_layout=True)
    vmin, vmax = np.percentile(values, [1, 99])
    panels = [(smoothed[:, i], rf"$\sigma$ = {s:g} mm$^2$") for i, s in enumerate(small)]
    panels.append((None, rf"$\sigma$ = {SIGMAS[-1]:g} mm$^2$: {comps.n_components} components"))
    for j, (vals, title) in enumerate(panels):
        ax = fig.add_subplot(1, 4, j + 1, projection="3d")
        if vals is None:
            cmap = plt.get_cmap("tab10")
            colours = cmap(labels[shown] % 10)
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=colours, s=3, depthshade=True, linewidths=0)
        else:
            sc = ax.scatter(
                pts[:, 0], pts[:, 1], pts[:, 2], c=vals[shown], cmap="viridis", vmin=vmin, vmax=vmax,
                s=3, depthshade=True, linewidths=0,
            )
        ax.set_title(title, fontsize=11)
        ax.view_init(*args.view)
        ax.set_box_aspect(np.ptp(domain.points, axis=0))
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_zticks([])
    fig.colorbar(sc, ax=fig.axes[:3], shrink=0.6, label="smoothed value", location="bottom")
    fig.suptitle("Heat-kernel smoothing of the noisy coordinate on a 7-piece vessel tree (Neumann)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=130)
    plt.close(fig)

    print(f"{domain.n_points} voxels, connectivity {domain.grid.connectivity}")
    print(f"sigma {', '.join(f'{s:g}' for s in small)}: {how}, {t_small:.2f} s")
    print(comps.summary())
    print(
        f"sigma {SIGMAS[-1]:g}: largest spread within a piece {spread:.2e}, "
        f"largest deviation from the piece mean {deviation:.2e} ({t_large:.2f} s)"
    )
    print(f"piece means: {', '.join(f'{m:.4f}' for m in means)}")
    print(f"wrote {args.out} in {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
