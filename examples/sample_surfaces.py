"""The surfaces the gallery draws on (deterministic; imported by the ``plot_*.py`` scripts).

* :func:`brain_surface`: marching cubes of the MNI152 2 mm brain mask that
  nilearn ships (a real brain structure, 33k vertices), smoothed a little;
* :func:`hippocampus`: a curved, tapered tube with ridges ("digitations") on
  its head, about 10k vertices, with noise along the normals;
* :func:`starfish` and :func:`starfish_poses`: a sphere with six arms of three
  lengths, and the same mesh with its arms bent (nearly isometric poses).
"""

from __future__ import annotations

import numpy as np

#: (direction (unnormalised), arm length): six arms, three lengths
ARMS = (
    ((1, 0, 0), 1.6),
    ((-1, 0, 0), 1.6),
    ((0, 1, 0), 1.0),
    ((0, -1, 0), 1.0),
    ((0, 0, 1), 0.5),
    ((0, 0, -1), 0.5),
)


def _icosphere(nsub):
    import pyvista as pv

    sphere = pv.Icosphere(radius=1.0, nsub=nsub)
    return np.asarray(sphere.points, dtype=float), np.asarray(sphere.regular_faces, dtype=np.int64)


def brain_surface(resolution: int = 2):
    """``(vertices (mm), faces, label)``: the outer surface of the MNI152 brain mask (nilearn)."""
    from nilearn.datasets import load_mni152_brain_mask

    from hksmooth.meshing.tetrahedralize import mask_surface

    img = load_mni152_brain_mask(resolution=resolution)
    mask = np.asanyarray(img.dataobj) > 0
    v, f = mask_surface(mask, img.affine, smooth_iterations=10)
    return v, f, f"MNI152 brain mask surface, {resolution} mm (nilearn)"


def mesh_or_brain(path=None, resolution: int = 2):
    """``(vertices, faces, label)`` of the mesh file ``path``, or of :func:`brain_surface` when it is None."""
    if path is None:
        return brain_surface(resolution)
    from pathlib import Path

    from hksmooth.io import load_surface

    vertices, faces = load_surface(path)
    return vertices, faces, Path(path).name


def hippocampus(nsub: int = 5, noise: float = 0.02, seed: int = 0):
    """A curved, tapered tube with ridges (a closed surface), plus normal noise.

    Returns ``(noisy_vertices, faces, clean_vertices)``.
    """
    from hksmooth.qc.render import polydata

    u, f = _icosphere(nsub)
    x, y, z = u.T
    # tapered ellipsoid along x (head thicker than tail) with ridges ("digitations") on the head
    width = 0.35 * (1.0 + 0.35 * x) * (1.0 + 0.08 * np.cos(9.0 * np.arctan2(z, y)) * (x > 0.2))
    v = np.column_stack([1.6 * x, width * y, width * z])
    # bend along an arc of radius 1.2 in the x-y plane
    R = 1.2
    theta = v[:, 0] / R
    rr = R + v[:, 1]
    clean = np.column_stack([rr * np.sin(theta), R - rr * np.cos(theta), v[:, 2]])
    mesh = polydata(clean, f)
    normals = np.asarray(mesh.compute_normals(point_normals=True, cell_normals=False).point_data["Normals"])
    rng = np.random.default_rng(seed)
    noisy = clean + noise * rng.standard_normal(len(clean))[:, None] * normals
    return noisy, f, clean


def _arm_weights(u):
    """For every vertex direction ``u``: its arm (0..5) and how far along it it is (0 at the body, 1 at the tip)."""
    dirs = np.array([np.asarray(d, float) / np.linalg.norm(d) for d, _ in ARMS])
    cos = u @ dirs.T
    arm = np.argmax(cos, axis=1)
    angle = np.arccos(np.clip(cos[np.arange(len(u)), arm], -1.0, 1.0))
    return arm, np.exp(-((angle / 0.25) ** 2))


def starfish(nsub: int = 5):
    """Sphere with six protrusions, radial displacement ``sum L exp(-(angle / 0.25)^2)``."""
    u, f = _icosphere(nsub)
    r = np.ones(len(u))
    for direction, length in ARMS:
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        angle = np.arccos(np.clip(u @ d, -1.0, 1.0))
        r += length * np.exp(-((angle / 0.25) ** 2))
    return u * r[:, None], f


def starfish_poses(n_poses: int = 4, nsub: int = 5, seed: int = 1):
    """The starfish and ``n_poses - 1`` poses with bent arms (same faces, nearly isometric).

    Each arm is bent about an axis through its base, perpendicular to it, by
    an angle growing along the arm (a seeded random angle up to 70 degrees
    at the tip): lengths along the surface barely change, the shape does.
    Returns ``(list of vertices (n, 3), faces)``.
    """
    v0, f = starfish(nsub)
    u = v0 / np.linalg.norm(v0, axis=1, keepdims=True)
    arm, weight = _arm_weights(u)
    rng = np.random.default_rng(seed)
    poses = [v0]
    for _ in range(n_poses - 1):
        v = v0.copy()
        for a, (direction, _) in enumerate(ARMS):
            d = np.asarray(direction, float) / np.linalg.norm(direction)
            axis = np.cross(d, rng.normal(size=3))
            axis /= np.linalg.norm(axis)
            bend = np.radians(rng.uniform(30.0, 70.0))
            on = arm == a
            base = 0.9 * d  # the arm leaves the body about here
            rel = v[on] - base
            t = bend * np.clip(weight[on], 0.0, 1.0)
            # Rodrigues rotation of each vertex about the axis through the base, by its own angle
            c, s = np.cos(t)[:, None], np.sin(t)[:, None]
            k = axis[None, :]
            v[on] = base + rel * c + np.cross(k, rel) * s + k * (rel @ axis)[:, None] * (1 - c)
        poses.append(v)
    return poses, f
