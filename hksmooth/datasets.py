"""Generated test data, made offline with a fixed seed (nothing is downloaded or shipped).

* :func:`deformed_shapes`: classes of closed triangle surfaces, each class a
  base shape under random near-isometric deformations (articulation of its
  arms, a mild global bend, a small stretch, vertex noise, a rigid motion):
  a small benchmark for shape retrieval and classification in the manner of
  SHREC, built from an icosphere (``pyvista.Icosphere``) and a torus grid.
* :func:`planted_partition`: a stochastic block model graph with its planted
  blocks, for clustering from the heat-kernel embedding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .errors import InputDataError
from .validation import check_positive_int

__all__ = ["ShapeSet", "SHAPE_CLASSES", "deformed_shapes", "planted_partition"]

#: base shapes: name -> arms as ((direction), length) on the unit sphere, or "torus"
SHAPE_CLASSES = {
    "club": (((1, 0, 0), 1.5),),
    "dumbbell": (((1, 0, 0), 1.2), ((-1, 0, 0), 1.2)),
    "tripod": tuple(((np.cos(a), np.sin(a), 0.0), 1.0) for a in 2 * np.pi * np.arange(3) / 3),
    "propeller": tuple(((np.cos(a), np.sin(a), 0.0), 1.4) for a in 2 * np.pi * np.arange(3) / 3),
    "tetrapod": tuple((d, 1.0) for d in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))),
    "cross": (((1, 0, 0), 1.4), ((-1, 0, 0), 1.4), ((0, 1, 0), 0.5), ((0, -1, 0), 0.5)),
    "star": tuple(((np.cos(a), np.sin(a), 0.0), 0.9) for a in 2 * np.pi * np.arange(5) / 5),
    "jack": tuple((d, 0.8) for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))),
    "torus": "torus",
}

#: angular half-width of an arm (radians)
ARM_WIDTH = 0.3
#: deformations: arm turn (degrees, standard deviation), arm length change (fraction, uniform),
#: bend curvature (uniform in +-), axis scaling (fraction, uniform), normal noise (mean edges)
ARTICULATION, ARM_STRETCH, BEND, STRETCH, NOISE = 15.0, 0.1, 0.15, 0.05, 0.03


@dataclass(frozen=True)
class ShapeSet:
    """A labelled collection of triangle surfaces.

    Attributes
    ----------
    meshes : tuple of (vertices (n_i, 3), faces (m_i, 3))
    labels : ndarray of int, shape (N,)
        Class index of every shape, ``0 .. C-1``.
    class_names : tuple of str, length C
    """

    meshes: tuple
    labels: np.ndarray
    class_names: tuple

    def __len__(self) -> int:
        return len(self.meshes)


def _icosphere(subdivisions: int):
    import pyvista

    s = pyvista.Icosphere(radius=1.0, nsub=int(subdivisions))
    v = np.asarray(s.points, dtype=float)
    return v / np.linalg.norm(v, axis=1, keepdims=True), np.asarray(s.regular_faces, dtype=np.int64)


def _torus(n_around: int, n_tube: int, ring=1.0, tube=0.4):
    u = 2 * np.pi * np.arange(n_around) / n_around
    w = 2 * np.pi * np.arange(n_tube) / n_tube
    U, W = np.meshgrid(u, w, indexing="ij")
    v = np.column_stack([((ring + tube * np.cos(W)) * np.cos(U)).ravel(),
                         ((ring + tube * np.cos(W)) * np.sin(U)).ravel(), (tube * np.sin(W)).ravel()])
    i, j = np.meshgrid(np.arange(n_around), np.arange(n_tube), indexing="ij")
    a = i * n_tube + j
    b = ((i + 1) % n_around) * n_tube + j
    c = ((i + 1) % n_around) * n_tube + (j + 1) % n_tube
    d = i * n_tube + (j + 1) % n_tube
    f = np.concatenate([np.column_stack([a.ravel(), b.ravel(), c.ravel()]),
                        np.column_stack([a.ravel(), c.ravel(), d.ravel()])])
    return v, f


def _random_rotation(rng, angle_scale=None):
    """A uniformly random rotation, or one of angle ~ N(0, angle_scale) about a random axis."""
    if angle_scale is None:
        q, r = np.linalg.qr(rng.standard_normal((3, 3)))
        q = q * np.sign(np.diag(r))
        return q if np.linalg.det(q) > 0 else -q
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = rng.normal(0.0, angle_scale)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _bend(v, curvature):
    """Bend the x axis into a circle of radius 1 / curvature (in the x-y plane)."""
    if abs(curvature) < 1e-12:
        return v
    R = 1.0 / curvature
    theta = v[:, 0] / R
    out = v.copy()
    out[:, 0] = (R - v[:, 1]) * np.sin(theta)
    out[:, 1] = R - (R - v[:, 1]) * np.cos(theta)
    return out


def _vertex_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def deformed_shapes(n_per_class: int = 10, *, classes=None, subdivisions: int = 3, seed: int = 0) -> ShapeSet:
    """Classes of near-isometric deformations of distinct base shapes (offline, deterministic).

    Base shapes (:data:`SHAPE_CLASSES`): a unit sphere with one to six arms
    (radial bumps ``r = 1 + sum_k L_k exp(-(angle_k / 0.3)^2)`` in the given
    directions) and a torus (ring radius 1, tube 0.4).  Each instance gets,
    with a seeded generator:

    * articulation: every arm direction turned by a random angle of standard
      deviation 15 degrees (the arm moves over the sphere, keeping its shape),
      and its length changed by up to 10%;
    * bending: the x axis bent into a circle of curvature ``U(-0.15, 0.15)``
      (at curvature 0.15 edge lengths change by about 2% in the median and
      by 9-11% at the 95th percentile, up to 24% at the tips of the jack);
    * a small stretch: independent axis scalings in ``[0.95, 1.05]``;
    * noise: Gaussian displacement along the normals, 3% of the mean edge length;
    * a uniformly random rotation and a translation (HKS ignores both).

    The magnitudes are the module constants ``ARTICULATION``, ``ARM_STRETCH``,
    ``BEND``, ``STRETCH`` and ``NOISE``.

    Parameters
    ----------
    n_per_class : int
        Shapes per class.
    classes : sequence of str, optional
        Names from :data:`SHAPE_CLASSES` (default all nine).
    subdivisions : int
        Icosphere subdivisions of the base sphere (3: 642 vertices; the torus
        gets a grid of about as many).
    seed : int

    Returns
    -------
    ShapeSet
        Shapes ordered class by class; vertices in arbitrary length units
        (about 2 to 5 across).
    """
    n_per_class = check_positive_int(n_per_class, "n_per_class")
    subdivisions = check_positive_int(subdivisions, "subdivisions")
    names = tuple(SHAPE_CLASSES) if classes is None else tuple(classes)
    for name in names:
        if name not in SHAPE_CLASSES:
            raise InputDataError(f"unknown shape class {name!r}; choose from {', '.join(SHAPE_CLASSES)}")
    rng = np.random.default_rng(seed)
    sphere_v, sphere_f = _icosphere(subdivisions)
    side = int(round(np.sqrt(len(sphere_v) / 2.5)))
    torus_v, torus_f = _torus(int(round(2.5 * side)), side)
    meshes, labels = [], []
    for label, name in enumerate(names):
        spec = SHAPE_CLASSES[name]
        for _ in range(n_per_class):
            if spec == "torus":
                v, f = torus_v.copy(), torus_f
            else:
                radius = np.ones(len(sphere_v))
                for direction, length in spec:
                    d = np.asarray(direction, dtype=float)
                    d = _random_rotation(rng, np.radians(ARTICULATION)) @ (d / np.linalg.norm(d))
                    angle = np.arccos(np.clip(sphere_v @ d, -1.0, 1.0))
                    radius += length * rng.uniform(1 - ARM_STRETCH, 1 + ARM_STRETCH) * np.exp(-((angle / ARM_WIDTH) ** 2))
                v, f = sphere_v * radius[:, None], sphere_f
            v = _bend(v, rng.uniform(-BEND, BEND))
            v = v * rng.uniform(1 - STRETCH, 1 + STRETCH, size=3)
            edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).mean()
            v = v + NOISE * edge * rng.standard_normal((len(v), 1)) * _vertex_normals(v, f)
            v = v @ _random_rotation(rng).T + rng.normal(0.0, 1.0, size=3)
            meshes.append((v, f.copy()))
            labels.append(label)
    return ShapeSet(meshes=tuple(meshes), labels=np.asarray(labels, dtype=np.int64), class_names=names)


def planted_partition(sizes, p_in: float, p_out: float, *, seed: int = 0):
    """A stochastic block model graph: edges inside a block with probability ``p_in``, across with ``p_out``.

    Parameters
    ----------
    sizes : sequence of int
        Nodes per block.
    p_in, p_out : float
        Edge probabilities in ``[0, 1]``.
    seed : int

    Returns
    -------
    adjacency : scipy.sparse.csr_matrix, shape (n, n)
        Symmetric 0/1 weights, zero diagonal.
    blocks : ndarray of int, shape (n,)
        The planted block of every node, ``0 .. len(sizes) - 1``.

    Notes
    -----
    With ``k`` equal blocks of ``n / k`` nodes, mean degrees ``a = n p_in / k``
    inside and ``b = n p_out / k`` to each other block, the signal-to-noise
    ratio ``(a - b)^2 / (a + (k - 1) b)`` must exceed 1 for any method to
    find the blocks (the Kesten-Stigum threshold).
    """
    sizes = [check_positive_int(s, "block size") for s in sizes]
    for name, p in (("p_in", p_in), ("p_out", p_out)):
        if not (0.0 <= float(p) <= 1.0):
            raise InputDataError(f"{name} must lie in [0, 1], got {p!r}")
    rng = np.random.default_rng(seed)
    blocks = np.repeat(np.arange(len(sizes)), sizes)
    n = blocks.size
    i, j = np.triu_indices(n, k=1)
    p = np.where(blocks[i] == blocks[j], float(p_in), float(p_out))
    keep = rng.random(i.size) < p
    i, j = i[keep], j[keep]
    W = sp.coo_matrix((np.ones(2 * i.size), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
    return W.tocsr(), blocks
