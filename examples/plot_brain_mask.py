"""Heat-kernel smoothing inside a brain mask vs a Gaussian blur of the whole box
=============================================================================


A 2 mm brain mask (nilearn's bundled MNI152 mask when nilearn is installed,
else an ellipsoid), a noisy signal that is high inside the brain and zero
outside, smoothed at FWHM 8 mm two ways:

* hksmooth's exact heat-kernel smoothing restricted to the mask (Neumann: no
  flux through the boundary, the mean inside is conserved);
* ``scipy.ndimage.gaussian_filter`` of the whole box (per-axis sigma
  ``sqrt(2 sigma)`` in voxels), which mixes the zeros outside into the brain
  and smears signal out of it.

The figure shows an axial slice of the noisy data, both results and a
profile across the boundary, and prints the leakage (the signal lost from the
mask and the signal found outside it).

    python examples/plot_brain_mask.py [--out-dir examples/output]     # writes brain_mask.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy import ndimage

import hksmooth as hk

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()


def brain_mask():
    """(mask, affine, label): the MNI152 2 mm brain mask, or an ellipsoid."""
    try:
        from nilearn.datasets import load_mni152_brain_mask

        img = load_mni152_brain_mask(resolution=2)
        return np.asanyarray(img.dataobj) > 0, img.affine, "MNI152 brain mask, 2 mm (nilearn)"
    except Exception:  # nilearn missing or its data unavailable
        shape = (99, 117, 95)
        z, y, x = np.ogrid[: shape[0], : shape[1], : shape[2]]
        mask = ((z - 49) / 36) ** 2 + ((y - 58) / 45) ** 2 + ((x - 47) / 34) ** 2 < 1
        return mask, np.diag([2.0, 2.0, 2.0, 1.0]), "synthetic ellipsoid, 2 mm"


def main():
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--out-dir", type=Path, default=HERE / "output",
                    help="directory of the PNG (default examples/output)")
    ap.add_argument("--fwhm", type=float, default=8.0, help="FWHM in mm (default 8)")
    args = ap.parse_args()

    from hksmooth.qc import figures, style

    mask, affine, label = brain_mask()
    spacing = np.linalg.norm(affine[:3, :3], axis=0)
    sigma = hk.fwhm_to_sigma(args.fwhm)
    rng = np.random.default_rng(0)
    noisy = np.where(mask, 100.0 + 20.0 * rng.standard_normal(mask.shape), 0.0)

    domain = hk.Domain.from_mask(mask, affine=affine)
    smooth, info = hk.heat_kernel_smooth(
        domain.from_volume(noisy), domain, sigma, method="exact", return_info=True
    )
    heat = domain.to_volume(smooth, fill=0.0)
    blur = ndimage.gaussian_filter(noisy, sigma=np.sqrt(2.0 * sigma) / spacing)

    total = noisy[mask].sum()
    edge = mask & ~ndimage.binary_erosion(mask)
    leak = {}
    for name, img in (("heat kernel", heat), ("gaussian_filter", blur)):
        lost = 1.0 - img[mask].sum() / total
        outside = img[~mask].sum() / total
        leak[name] = (lost, outside, img[edge].mean())
        print(
            f"{name:15s}: signal lost from the mask {100 * lost:6.2f}%, found outside {100 * outside:6.2f}%, "
            f"mean on the boundary voxels {img[edge].mean():6.1f} (inside truth 100)"
        )
    print(f"{label}: {domain.n_points} voxels; {info.method}, Chebyshev degree {info.degree}, "
          f"error <= {info.error_estimate[0]:.1e}")

    k = int(np.argmax(mask.sum(axis=(0, 1))))  # axial slice with most brain
    row = int(np.argmax(mask[:, :, k].sum(axis=0)))
    extent = (0, mask.shape[0] * spacing[0], 0, mask.shape[1] * spacing[1])
    fig = figures.new_figure(19.0, 5.4)
    axes = fig.subplots(1, 4, width_ratios=(1, 1, 1, 1.35))
    vmin, vmax = 0, 140
    panels = (
        (noisy, "noisy data (100 + noise inside, 0 outside)"),
        (heat, f"heat kernel in the mask, FWHM {args.fwhm:g} mm\n"
               f"signal lost from the mask: {100 * leak['heat kernel'][0]:.2f}%"),
        (blur, f"gaussian_filter of the box, FWHM {args.fwhm:g} mm\n"
               f"signal lost from the mask: {100 * leak['gaussian_filter'][0]:.2f}%"),
    )
    cmap = figures.colormap(style.VALUE_CMAP)
    for ax, (img, title) in zip(axes[:3], panels):
        plane = np.where(mask[:, :, k] | (img[:, :, k] != 0), img[:, :, k], np.nan)
        im = ax.imshow(plane.T, origin="lower", cmap=cmap, vmin=vmin, vmax=vmax, extent=extent)
        x = (np.arange(mask.shape[0]) + 0.5) * spacing[0]
        y = (np.arange(mask.shape[1]) + 0.5) * spacing[1]
        ax.contour(x, y, mask[:, :, k].T.astype(float), levels=[0.5], colors=style.OUTLINE_COLOUR, linewidths=1.0)
        ax.axhline((row + 0.5) * spacing[1], color="r", lw=1.0)
        ax.set_title(title)
        ax.set_xlabel("along i (mm)")
        ax.set_ylabel("along j (mm)")
    fig.colorbar(im, ax=list(axes[:3]), label="value (arbitrary image units)", shrink=0.85)
    x = (np.arange(mask.shape[0]) + 0.5) * spacing[0]
    ax = axes[3]
    outside = ~mask[:, row, k]
    ax.fill_between(x, 0, 140, where=outside, color="0.9", label="outside the mask", step="mid")
    ax.plot(x, noisy[:, row, k], color="0.55", lw=0.8, label="noisy")
    ax.plot(x, np.where(mask[:, row, k], heat[:, row, k], np.nan), lw=2.2, label="heat kernel (mask)")
    ax.plot(x, blur[:, row, k], lw=2.2, label="gaussian_filter (box)")
    ax.set_ylim(0, 140)
    ax.set_xlabel("along i (mm), on the red line")
    ax.set_ylabel("value (arbitrary image units)")
    ax.set_title(f"profile along the red line; mean on the boundary voxels:\n"
                 f"box blur {leak['gaussian_filter'][2]:.0f}, heat kernel {leak['heat kernel'][2]:.0f} (truth 100)")
    ax.legend(loc="lower center")
    ax.grid(alpha=0.3)
    figures.suptitle(fig, f"{label}, axial slice k = {k}: heat-kernel smoothing stays inside the domain; a Gaussian "
                          f"blur of the whole box loses {100 * leak['gaussian_filter'][0]:.1f}% of the signal across "
                          "its boundary")
    out = args.out_dir / "brain_mask.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(figures.png_bytes(fig))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
