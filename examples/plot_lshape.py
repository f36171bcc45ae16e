"""Dirichlet eigenfunctions and heat kernels of the L-shaped domain (Chung and Wang, figs. 2-3)
============================================================================================


The L-shape is ``[-1, 1]^2`` minus the quadrant ``x > 0, y < 0``, sampled on
a 128 x 128 grid of spacing ``h = 2 / 128`` (voxel centres ``(i + 0.5) h - 1``),
as in ``examples/make_sample_data.py``.  The script computes a Dirichlet
eigenbasis with enough modes that ``exp(-sigma lambda_k) < tol`` at
``sigma = 0.01`` and writes two PNGs:

* ``lshape_eigenfunctions.png``: the first 4 eigenfunctions ``psi_1 .. psi_4``
  (signed, symmetric colour range), titled with their eigenvalues and the
  continuum values 9.6397, 15.1973, 19.7392 = 2 pi^2 and 29.5215 (the voxel
  graph is within about 0.1%);
* ``lshape_heat_kernel.png``: the heat kernel ``K_sigma(p, .)`` from one
  point ``p`` (the cross) at ``sigma = 0.01`` and ``sigma = 0.1``, with its
  integral (below 1: heat leaves through the Dirichlet boundary).

Values outside the domain are grey.  The L-shape is unitless: lengths in
units of the square's half-side.

Usage::

    python examples/plot_lshape.py                        # writes examples/output/lshape_*.png
    python examples/plot_lshape.py --out-dir /tmp/figs --tol 1e-2
    python examples/plot_lshape.py --mask examples/data/lshape_mask.nii.gz

It takes about 5-30 s (most of it in the ~200-mode eigen-solve); ``--tol 1e-2``
is faster.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth
from hksmooth.qc import figures, style

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()

N = 128
H = 2.0 / N
DEFAULT_OUT = HERE / "output"
#: Dirichlet eigenvalues of the continuum L-shape [-1, 1]^2 minus a quadrant
#: (Fox, Henrici and Moler; Trefethen and Betcke)
REFERENCE_EIGENVALUES = (9.6397238440, 15.1972519266, 19.7392088022, 29.5214811142)
SIGMAS = (0.01, 0.1)


def lshape_mask_and_affine():
    """The L-shape mask on the 128 x 128 grid and its voxel-to-world affine."""
    c = (np.arange(N) + 0.5) * H - 1.0
    x, y = np.meshgrid(c, c, indexing="ij")
    mask = ~((x > 0) & (y < 0))
    affine = np.diag([H, H, H, 1.0])
    affine[:2, 3] = -1.0 + 0.5 * H
    return mask, affine


def load_mask(path):
    import nibabel as nib

    img = nib.load(str(path))
    mask = np.asanyarray(img.dataobj)
    if mask.ndim == 3 and mask.shape[2] == 1:
        mask = mask[:, :, 0]
    return mask, img.affine


def _panel(fig, ax, domain, values, extent, *, title, cmap, lim, label, marker=None):
    image = domain.to_volume(values, fill=np.nan)  # axis 0 = x
    im = ax.imshow(image.T, origin="lower", cmap=figures.colormap(cmap), extent=extent, vmin=lim[0], vmax=lim[1],
                   interpolation="nearest")
    ax.set_title(title)
    ax.set_xlabel("x (length unit)")
    ax.set_ylabel("y (length unit)")
    ax.set_aspect("equal")
    if marker is not None:
        ax.plot(*marker, "+", color="cyan", ms=14, mew=2)
    fig.colorbar(im, ax=ax, label=label, shrink=0.85)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    parser.add_argument("--out-dir", type=Path, default=DEFAULT_OUT, help=f"directory of the PNGs (default {DEFAULT_OUT})")
    parser.add_argument("--mask", type=Path, help="read the L-shape mask from this NIfTI file instead of building it")
    parser.add_argument("--point", type=float, nargs=2, default=(0.25, 0.25), metavar=("X", "Y"),
                        help="source point of the heat kernels (default 0.25 0.25)")
    parser.add_argument("--tol", type=float, default=1e-4,
                        help="truncation weight exp(-sigma lambda_k) at sigma = 0.01 (default 1e-4)")
    args = parser.parse_args(argv)
    t_start = time.perf_counter()

    mask, affine = load_mask(args.mask) if args.mask else lshape_mask_and_affine()
    spacing = tuple(np.linalg.norm(affine[:3, :2], axis=0))
    domain = hksmooth.Domain.from_mask(mask, spacing=spacing, affine=affine)

    t0 = time.perf_counter()
    basis = hksmooth.compute_eigenbasis(domain, None, sigma=min(SIGMAS), tol=args.tol, bc="dirichlet")
    t_eig = time.perf_counter() - t0
    lam, psi = basis.eigenvalues, basis.eigenfunctions
    xy = domain.points[:, :2]
    p = int(np.argmin(np.sum((xy - np.asarray(args.point)) ** 2, axis=1)))
    kernels = [hksmooth.heat_kernel(basis, s, rows=p) for s in SIGMAS]
    lo = affine[:2, 3] - 0.5 * np.asarray(spacing)
    hi = lo + np.asarray(spacing) * np.asarray(mask.shape)
    extent = (lo[0], hi[0], lo[1], hi[1])
    args.out_dir.mkdir(parents=True, exist_ok=True)
    written = []

    # ------------------------------------------------------------ eigenfunctions
    fig = figures.new_figure(10.5, 9.0)
    axes = fig.subplots(2, 2).ravel()
    for j, ax in enumerate(axes):
        m = float(np.abs(psi[:, j]).max())
        ref = f", continuum {REFERENCE_EIGENVALUES[j]:.4f}" if j < len(REFERENCE_EIGENVALUES) else ""
        _panel(fig, ax, domain, psi[:, j], extent, title=rf"$\psi_{j + 1}$: $\lambda_{j + 1}$ = {lam[j]:.4f}{ref}",
               cmap=style.SIGNED_CMAP, lim=(-m, m), label=rf"$\psi_{j + 1}$ (mass-normalised, 1/length)")
    figures.suptitle(fig, f"The first four Dirichlet eigenfunctions of the L-shaped domain (voxel graph, h = 2/{N})")
    written.append(args.out_dir / "lshape_eigenfunctions.png")
    written[-1].write_bytes(figures.png_bytes(fig))

    # ------------------------------------------------------------ heat kernels
    fig = figures.new_figure(11.0, 5.0)
    axes = fig.subplots(1, 2)
    masses = [float(k @ domain.point_masses) for k in kernels]
    for ax, s, k, total in zip(axes, SIGMAS, kernels, masses):
        _panel(fig, ax, domain, k, extent, title=rf"$K_\sigma(p, \cdot)$, $\sigma$ = {s:g}: integral {total:.3f}",
               cmap=style.MAGNITUDE_CMAP, lim=(0.0, float(k.max())), label="kernel density (1/area)",
               marker=xy[p])
    figures.suptitle(fig, f"Dirichlet heat kernel of the L-shape from p = ({xy[p, 0]:.3f}, {xy[p, 1]:.3f}) at two "
                          "bandwidths: it spreads inside the L and heat leaves through the boundary")
    written.append(args.out_dir / "lshape_heat_kernel.png")
    written[-1].write_bytes(figures.png_bytes(fig))

    print(f"eigenbasis: {lam.size} Dirichlet modes in {t_eig:.1f} s, lambda_k = {lam[-1]:.1f}, "
          f"exp(-0.01 lambda_k) = {np.exp(-min(SIGMAS) * lam[-1]):.2e}, max residual {basis.residuals.max():.1e}")
    for j, ref in enumerate(REFERENCE_EIGENVALUES):
        print(f"lambda_{j + 1} = {lam[j]:.5f}  (continuum {ref:.5f}, relative difference {(lam[j] - ref) / ref:+.2e})")
    for s, k, total in zip(SIGMAS, kernels, masses):
        print(f"sigma = {s:g}: K(p, p) = {k[p]:.3f}, integral of K(p, .) = {total:.4f} (< 1: heat leaks at the boundary)")
    for path in written:
        print(f"wrote {path}")
    print(f"done in {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
