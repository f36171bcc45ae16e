"""Heat-kernel smoothing of the coordinates of a noisy closed surface at four bandwidths.

Chung and Wang smooth the vertex coordinates of a hippocampus surface with
the heat kernel: the noise goes first, then finer and finer features, and at
large ``sigma`` the surface shrinks towards an ellipsoid-like blob (every
coordinate tends to its mean; the Neumann integral of each coordinate, i.e.
the area-weighted centroid, is conserved).  Here the surface is a synthetic
"hippocampus" (a curved, tapered tube with ridges, about 10k vertices)
with Gaussian noise along the normals, or any closed mesh given with
``--mesh``.  The smoothing is the exact heat operator ``expm(-sigma A^-1 C)``
applied by a Chebyshev expansion (lumped mass, error bound 1e-8): the
smallest bandwidth would need thousands of eigenmodes.

The PNG shows the noisy surface and the four smoothed ones, coloured by the
distance moved from the noisy surface (mesh units).

Usage::

    python examples/plot_surface_smoothing.py                    # examples/output/surface_smoothing.png
    python examples/plot_surface_smoothing.py --mesh lh.white --sigmas 1 5 20 80

The same smoothing from the shell:
``hksmooth surface noisy.vtk --data coords --sigma 0.01 -o smooth.vtk``.
If off-screen rendering is impossible, the smoothed meshes are written as
``.vtk`` files beside the PNG instead, with a message.  About 10-40 s.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth
from hksmooth.io import load_surface, save_surface

DEFAULT_OUT = Path(__file__).resolve().parent / "output" / "surface_smoothing.png"
DEFAULT_SIGMAS = (0.002, 0.01, 0.05, 0.25)


def hippocampus(nsub: int = 5, noise: float = 0.02, seed: int = 0):
    """A curved, tapered tube with ridges (a closed surface), plus normal noise.

    Returns ``(noisy_vertices, faces, clean_vertices)``.
    """
    import pyvista as pv

    sphere = pv.Icosphere(radius=1.0, nsub=nsub)
    u = np.asarray(sphere.points, dtype=float)
    f = np.asarray(sphere.regular_faces, dtype=np.int64)
    x, y, z = u.T
    # tapered ellipsoid along x (head thicker than tail) with ridges ("digitations") on the head
    width = 0.35 * (1.0 + 0.35 * x) * (1.0 + 0.08 * np.cos(9.0 * np.arctan2(z, y)) * (x > 0.2))
    v = np.column_stack([1.6 * x, width * y, width * z])
    # bend along an arc of radius 1.2 in the x-y plane
    R = 1.2
    theta = v[:, 0] / R
    rr = R + v[:, 1]
    clean = np.column_stack([rr * np.sin(theta), R - rr * np.cos(theta), v[:, 2]])
    mesh = pv.PolyData(clean, np.column_stack([np.full(len(f), 3), f]).ravel())
    normals = np.asarray(mesh.compute_normals(point_normals=True, cell_normals=False).point_data["Normals"])
    rng = np.random.default_rng(seed)
    noisy = clean + noise * rng.standard_normal(len(clean))[:, None] * normals
    return noisy, f, clean


def smooth_coordinates(vertices, faces, sigmas, tol=1e-8):
    """The coordinates smoothed at every sigma, exactly (Chebyshev action of the heat operator).

    A truncated eigenbasis would need thousands of modes for the smallest
    sigma (Weyl's law); the exact method needs none and applies all four
    bandwidths in one recurrence.
    """
    from hksmooth.solvers.exact import heat_apply

    dom = hksmooth.Domain.from_mesh(vertices, faces)
    t0 = time.perf_counter()
    out, info = heat_apply(dom, vertices, list(sigmas), tol=tol)  # (n, 3, s)
    print(
        f"exact smoothing: Chebyshev degree {info.degree}, error bound {np.max(info.error_estimate):.1e}, "
        f"{time.perf_counter() - t0:.2f} s",
        file=sys.stderr,
    )
    return [out[:, :, k] for k in range(len(sigmas))], dom


def render(noisy, faces, smoothed, sigmas, out: Path):
    import pyvista as pv

    pv.OFF_SCREEN = True
    cells = np.column_stack([np.full(len(faces), 3), faces]).ravel()
    n = 1 + len(smoothed)
    p = pv.Plotter(shape=(1, n), off_screen=True, window_size=(420 * n, 460), border=False)
    centre = noisy.mean(axis=0)
    extent = np.ptp(noisy, axis=0).max()
    for k in range(n):
        p.subplot(0, k)
        pts = noisy if k == 0 else smoothed[k - 1]
        m = pv.PolyData(pts, cells)
        if k == 0:
            p.add_mesh(m, color="lightgrey", smooth_shading=False)
            p.add_text("noisy surface", font_size=9)
        else:
            label = f"moved (sigma={sigmas[k - 1]:g})"
            m.point_data[label] = np.linalg.norm(pts - noisy, axis=1)
            p.add_mesh(m, scalars=label, cmap="magma", smooth_shading=True, scalar_bar_args={"title": label, "n_labels": 3})
            p.add_text(f"sigma = {sigmas[k - 1]:g}, FWHM = {hksmooth.sigma_to_fwhm(sigmas[k - 1]):.3g}", font_size=9)
    # one camera for all panels, fitted to the noisy surface, so that the shrinkage shows
    p.subplot(0, 0)
    p.camera_position = [tuple(centre + [0.0, -0.8 * extent, 1.6 * extent]), tuple(centre), (0.0, 1.0, 0.0)]
    p.reset_camera()
    p.camera.zoom(1.1)
    for k in range(1, n):
        p.renderers[k].camera = p.renderers[0].camera.copy()
    p.screenshot(str(out))
    p.close()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", help="closed surface file (default: the synthetic hippocampus with noise)")
    ap.add_argument("--sigmas", type=float, nargs=4, default=DEFAULT_SIGMAS, help="four bandwidths (units^2)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="output PNG")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.mesh:
        noisy, faces = load_surface(args.mesh)
    else:
        noisy, faces, _ = hippocampus()
    sigmas = tuple(sorted(args.sigmas))
    smoothed, dom = smooth_coordinates(noisy, faces, sigmas)
    A = dom.operators(lumped=True).mass
    for s, pts in zip(sigmas, smoothed):
        drift = np.abs(np.sum(A @ pts, axis=0) - np.sum(A @ noisy, axis=0)).max()
        print(f"sigma {s:g}: mean displacement {np.linalg.norm(pts - noisy, axis=1).mean():.4g}, "
              f"integral of the coordinates conserved to {drift:.1e}", file=sys.stderr)
    try:
        render(noisy, faces, smoothed, sigmas, out)
    except Exception as exc:  # no OpenGL context, no display, broken VTK build
        paths = []
        for s, pts in zip(sigmas, smoothed):
            paths.append(save_surface(out.with_name(f"smoothed_sigma{s:g}.vtk"), pts, faces, force=True))
        print(
            f"plot_surface_smoothing: off-screen rendering is not possible here ({type(exc).__name__}: {exc}); "
            f"wrote {', '.join(str(p) for p in paths)} instead. Install an OpenGL stack (e.g. apt-get install "
            "libgl1-mesa-dri xvfb, or the OSMesa VTK wheel) to get the PNG.",
            file=sys.stderr,
        )
        return 0
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
