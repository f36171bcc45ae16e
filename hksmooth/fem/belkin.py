"""The mesh Laplace operator of Belkin, Sun and Wang (2008): arrays in, sparse matrices out.

For a function ``f`` on the vertices of a triangle mesh,

    L f(w) = 1 / (4 pi h^2) sum_t Area(t) / 3 sum_{p in t} exp(-|p - w|^2 / (4 h)) (f(p) - f(w)),

a Gaussian-weighted average of the differences ``f(p) - f(w)`` over the whole
surface (not only the neighbours of ``w``), with quadrature weights a third of
the area of every triangle.  ``h`` is a diffusion time (length^2): the
Gaussian has per-axis variance ``2 h``.  ``L f -> Delta f`` pointwise as
``h -> 0`` on arbitrary meshes (also with obtuse or needle-shaped triangles)
when the mesh size goes to 0 fast enough against ``h`` (Belkin, Sun and
Wang); the cotan scheme converges only weakly there.  The operator is the one Sun, Ovsjanikov and
Guibas use for the heat kernel signature.

Because ``sum_t Area(t)/3 sum_{p in t} g(p) = sum_p m_p g(p)`` with ``m_p``
the lumped (barycentric) vertex area, ``-L = D^-1 C`` exactly, with ``D =
diag(m)`` and the stiffness

    C_wp = -m_w m_p exp(-|p - w|^2 / (4 h)) / (4 pi h^2)   (w != p),   C_ww = -sum_{p != w} C_wp,

a weighted graph Laplacian with non-negative weights: symmetric, positive
semi-definite, non-positive off the diagonal (an M-matrix), constants in its
kernel.  The eigenproblem ``C psi = lambda D psi`` is the eigenproblem of
``-L``; its only mass is the lumped area.

Errors
------
* Smoothing bias: on a smooth surface the continuum operator differs from the
  Laplace-Beltrami operator by ``O(h)``.  On the unit sphere its eigenfunctions
  are the spherical harmonics with eigenvalues
  ``lambda_l(h) = (1 / (2 h^2)) int_{-1}^{1} exp(-(1 - u) / (2 h)) (1 - P_l(u)) du
  = l (l + 1) (1 - (l - 1)(l + 2) h / 2 + O(h^2))``.
* Quadrature: the vertex sum approximates the surface integral; on a smooth,
  quasi-uniform mesh this is far below the bias when ``sqrt(h)`` exceeds the
  edge length, and grows like ``(edge / sqrt(h))^2`` on irregular meshes.
* Truncation: weights between vertices farther apart than
  ``R = sqrt(4 h U)`` are dropped, with ``U`` the root of
  ``(1 + U) exp(-U) = rtol``.  ``(1 + U) exp(-U)`` is the fraction of the
  Gaussian's second moment beyond ``R`` in the plane, so the relative error
  of ``L f`` for a smooth ``f`` (to leading order in ``h``) is at most
  ``rtol``; dropping non-negative terms lowers ``C`` in the Loewner order, so
  truncation can only lower eigenvalues, by a relative ``rtol`` at most for the
  smooth low modes.  The default ``rtol = 1e-4`` gives ``R = 6.9 sqrt(h)``.
  Neighbours are found with a k-d tree (``scipy.spatial.cKDTree``).

Default ``h``: the squared mean edge length, ``h = e^2`` (a Gaussian of
standard deviation ``sqrt(2) e``), the rule of Sun's MeshLP code used for the
HKS paper (Gaussian width ``2 e`` with ``width^2 = 4 h``).  Smaller ``h``
lowers the bias and raises the quadrature error; about 175 neighbours per
vertex fall inside ``R`` at the default.

Only pairs of vertices on the same connected piece of the mesh are coupled.
Parts of one piece that are closer than ``R`` in space but far apart along
the surface (two fingers, the two sides of a thin sheet, the banks of a
sulcus) are coupled by the Euclidean kernel: keep ``h`` small against such
gaps.  On the fsaverage5 pial surface at the default ``h`` (``R = 21 mm``)
the first non-zero eigenvalue is 2.45 times the cotan one for that reason.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..errors import DomainError
from . import trifem

__all__ = [
    "BELKIN_RTOL",
    "default_h",
    "cutoff_radius",
    "belkin_operators",
]

logger = logging.getLogger(__name__)

#: default truncation tolerance of the Gaussian weights (see the module docstring)
BELKIN_RTOL = 1e-4


def default_h(vertices, faces) -> float:
    """The default diffusion time of the Belkin operator: the squared mean edge length (length^2)."""
    return trifem.mean_edge_length(vertices, faces) ** 2


def _tail_parameter(rtol: float) -> float:
    """``U > 0`` with ``(1 + U) exp(-U) = rtol`` (fixed point of ``U = log((1 + U) / rtol))``, a contraction)."""
    u = math.log(1.0 / rtol)
    for _ in range(200):
        nxt = math.log((1.0 + u) / rtol)
        if abs(nxt - u) <= 1e-14 * nxt:
            return nxt
        u = nxt
    return u  # pragma: no cover - the iteration contracts by 1 / (1 + U) < 1


def cutoff_radius(h: float, rtol: float = BELKIN_RTOL) -> float:
    """Radius beyond which the Gaussian weights ``exp(-r^2 / (4 h))`` are dropped (length units).

    ``R = sqrt(4 h U)`` with ``(1 + U) exp(-U) = rtol``: the dropped weights
    carry a fraction ``rtol`` of the kernel's second moment in the plane.
    """
    if not (0.0 < rtol < 1.0):
        raise DomainError(f"rtol must lie in (0, 1), got {rtol!r}")
    return math.sqrt(4.0 * h * _tail_parameter(rtol))


def belkin_operators(vertices, faces, h: float, *, rtol: float = BELKIN_RTOL):
    """Stiffness and lumped mass of the Belkin-Sun-Wang mesh Laplace operator.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
    faces : ndarray of int, shape (m, 3)
    h : float
        Diffusion time of the Gaussian (length^2), positive.
    rtol : float
        Truncation tolerance of the Gaussian (see :func:`cutoff_radius`).

    Returns
    -------
    stiffness : scipy.sparse.csr_matrix, shape (n, n)
        ``C`` (dimensionless: length^2 x length^2 / length^4), symmetric
        positive semi-definite, non-positive off the diagonal, zero row sums.
    masses : ndarray, shape (n,)
        Lumped (barycentric) vertex areas, length^2; ``D^-1 C = -L``.
    """
    try:
        h = float(h)
    except (TypeError, ValueError):
        raise DomainError(f"h must be a positive number (length^2), got {h!r}") from None
    if not (math.isfinite(h) and h > 0):
        raise DomainError(f"h must be a positive finite number (length^2), got {h!r}")
    from scipy.spatial import cKDTree

    t0 = time.perf_counter()
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v)
    masses = trifem.lumped_mass(v, f)
    radius = cutoff_radius(h, rtol)
    pairs = cKDTree(v).query_pairs(radius, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    n_comp, labels = connected_components(trifem.edge_adjacency(n, f), directed=False)
    if n_comp > 1:
        same = labels[i] == labels[j]
        i, j = i[same], j[same]
    d2 = np.einsum("ij,ij->i", v[i] - v[j], v[i] - v[j])
    w = masses[i] * masses[j] * np.exp(-d2 / (4.0 * h)) / (4.0 * math.pi * h * h)
    W = sp.coo_matrix((np.concatenate([w, w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
    W = W.tocsr()
    C = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
    logger.info(
        "Belkin operator: h = %.4g, cut-off radius %.4g (rtol %.1g), %.1f neighbours per vertex, %.3f s",
        h, radius, rtol, 2.0 * i.size / max(n, 1), time.perf_counter() - t0,
    )
    return C, masses
