"""Triangle-surface domains: P1 (cotan), intrinsic-Delaunay or Belkin stiffness, consistent and lumped mass."""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from ..choices import DEFAULT_LAPLACIAN, LAPLACIANS
from ..errors import DomainError, InputDataError
from ..fem import belkin, trifem
from ..fem.intrinsic import intrinsic_delaunay_operators
from .base import Domain, readonly
from .meshcheck import mesh_topology

__all__ = ["SurfaceDomain", "LAPLACIANS", "DEFAULT_LAPLACIAN"]

logger = logging.getLogger(__name__)



class SurfaceDomain(Domain):
    """A triangle surface (open or closed) with P1 operators.

    Build it with :meth:`Domain.from_mesh`.  The default,
    ``laplacian='robust'``, has the intrinsic-Delaunay stiffness with its
    lumped mass as the only mass: a monotone pair (non-negative edge weights,
    diagonal mass), so smoothing keeps positivity, the maximum principle and
    L1 contraction on every mesh.  ``laplacian='cotan'`` is the FEM pair of
    the papers, LaPy and Chung's MATLAB code: the cotan stiffness with the
    consistent P1 mass (its default) or its lumped diagonal; its weights are
    negative on obtuse triangles, so it does not keep the maximum principle.
    ``laplacian='belkin'`` is the Belkin-Sun-Wang mesh Laplace operator with
    the lumped mass.  Dirichlet eliminates the boundary vertices.

    Attributes
    ----------
    faces : ndarray of int, shape (m, 3)
    laplacian : str
        ``'cotan'``, ``'robust'`` or ``'belkin'``.
    h : float or None
        Diffusion time of the Belkin operator's Gaussian (length^2); None
        for the other operators.
    """

    provides = ("from_mesh",)
    description = "surface"
    default_lumped = False
    simplex_dim = 2
    tfce_extent_exponent = 1.0

    def __init__(self, vertices, faces, stiffness, point_masses, consistent_mass, laplacian, h=None, *,
                 element_bound=None, boundary=None):
        super().__init__(
            boundary=trifem.boundary_vertices(len(vertices), faces) if boundary is None else boundary,
            point_masses=point_masses,
            dim=2,
            consistent_mass=consistent_mass,
        )
        self._points = readonly(vertices)
        self.faces = readonly(faces)
        self._stiffness = stiffness
        self.laplacian = laplacian
        self.h = h
        #: ``max_e lambda_max(C_e, D_e)`` over the triangles the stiffness was built on (the intrinsic
        #: ones for ``'robust'``), or None: computed from the mesh (cotan) or not known (belkin)
        self._element_bound = element_bound

    @classmethod
    def from_mesh(cls, vertices, faces, *, laplacian: str = DEFAULT_LAPLACIAN,
                  h: float | None = None) -> "SurfaceDomain":
        """Triangle-surface domain with P1 stiffness and mass.

        The mesh is validated first (:func:`hksmooth.check_mesh`):
        non-manifold edges or vertices, unreferenced vertices, duplicate or
        degenerate faces and NaN coordinates are refused.

        Parameters
        ----------
        vertices : array_like, shape (n, 3) (or (n, 2) for a planar mesh)
            Coordinates (length units).
        faces : array_like of int, shape (m, 3)
        laplacian : {'robust', 'cotan', 'belkin'}
            ``'robust'`` (default): the cotangent stiffness of the intrinsic
            Delaunay triangulation of the same surface (Fisher et al. 2006;
            Sharp and Crane 2020), whose off-diagonal weights are never
            positive, with its lumped (diagonal) mass as the only mass:
            together a monotone pair, so heat flow keeps positivity and the
            maximum principle on meshes with obtuse triangles, where plain
            cotan weights can be negative.  ``'cotan'``: cotangent stiffness
            on the given triangles with the consistent P1 mass (lumped on
            request), the FEM pair of LaPy and Chung's FEM.m; it does not
            keep the maximum principle on obtuse meshes.
            ``'belkin'``: the mesh Laplace operator of Belkin, Sun and Wang
            (2008), Gaussian weights ``exp(-|p - w|^2 / (4 h))`` between all
            vertices of a piece within the cut-off radius
            (:mod:`hksmooth.fem.belkin`), with the lumped area as the only
            mass; its weights are non-negative, it uses the triangles only for
            the vertex areas, and it converges pointwise on meshes where cotan
            does not.  Its ``O(h)`` smoothing bias makes it less accurate than
            cotan on well-shaped meshes.
        h : float, optional
            Diffusion time of the Belkin Gaussian (length^2); default the
            squared mean edge length (:func:`hksmooth.fem.belkin.default_h`).
            Only for ``laplacian='belkin'``.

        Returns
        -------
        SurfaceDomain
        """
        t0 = time.perf_counter()
        if laplacian not in LAPLACIANS:
            raise DomainError(f"laplacian must be one of {', '.join(map(repr, LAPLACIANS))}, got {laplacian!r}")
        if h is not None and laplacian != "belkin":
            raise DomainError(f"h is the diffusion time of laplacian='belkin'; it does not apply to {laplacian!r}")
        v, f = trifem.validate_triangles(vertices, faces, allow_degenerate=True)
        _, topology = mesh_topology(v, f)
        consistent = None
        bound = None
        if laplacian == "cotan":
            C = trifem.cotan_stiffness(v, f)
            lumped = trifem.lumped_mass(v, f)
            consistent = trifem.consistent_mass(v, f)
        elif laplacian == "robust":
            C, lumped, bound = intrinsic_delaunay_operators(
                v, f, oriented=topology.faces if topology.orientable else None, twins=topology.twins)
        else:
            h = belkin.default_h(v, f) if h is None else h
            C, lumped = belkin.belkin_operators(v, f, h)
            h = float(h)
        dom = cls(v, f, C, lumped, consistent, laplacian, h, element_bound=bound, boundary=topology.boundary)
        logger.info(
            "surface domain: %d vertices, %d faces, %d boundary vertices, %s operators, assembled in %.3f s",
            len(v), len(f), int(dom.boundary.sum()), laplacian, time.perf_counter() - t0,
        )
        return dom

    @property
    def points(self) -> np.ndarray:
        return self._points

    def stiffness(self) -> sp.csr_matrix:
        return self._stiffness

    @property
    def stiffness_name(self) -> str:
        return self.laplacian

    def _lumped_bound(self, C, masses, ops) -> float:
        """The smaller of Gershgorin and the element bound ``max_e lambda_max(C_e, D_e)``."""
        gershgorin = super()._lumped_bound(C, masses, ops)
        if self._element_bound is None and self.laplacian == "cotan":
            self._element_bound = trifem.element_spectral_bound(self._points, self.faces)
        return gershgorin if self._element_bound is None else min(gershgorin, self._element_bound)

    component_method = "scipy.sparse.csgraph"

    def _adjacency(self):
        return trifem.edge_adjacency(self.n_points, self.faces)

    def submesh(self, vertex_mask):
        """The surface on a subset of the vertices, with the same operator kind.

        The sub-mesh keeps the faces whose three vertices are all in the mask;
        a face that straddles the mask (one or two vertices outside) is
        dropped, so the edges it shared with kept faces become boundary edges
        of the sub-mesh.  Mask vertices left without a face are dropped too
        (``index`` says which vertices remain).  Dirichlet conditions on
        the sub-domain then hold on the cut, Neumann conditions leave it
        insulated.  The operators are rebuilt on the sub-mesh: ``'cotan'``
        and ``'robust'`` from its triangles, ``'belkin'`` with the same ``h``
        as this domain and weights only between the kept vertices.

        Parameters
        ----------
        vertex_mask : array_like of bool, shape (n,), or of int
            The vertices to keep (a boolean mask, or vertex indices).

        Returns
        -------
        domain : SurfaceDomain
            The sub-surface.  It is validated like any mesh: a mask whose
            faces meet only at a vertex (a non-manifold "bow tie") is refused.
        index : ndarray of int, shape (n_sub,)
            Vertex ``k`` of the sub-domain is vertex ``index[k]`` of this
            domain (ascending), so ``values[index]`` restricts per-vertex
            values and ``full[index] = sub_values`` extends them back.
        """
        n = self.n_points
        mask = np.asarray(vertex_mask)
        if mask.dtype != bool:
            if mask.size and not np.issubdtype(mask.dtype, np.integer):
                raise InputDataError("vertex_mask must be a boolean mask or integer vertex indices")
            idx = mask.astype(np.int64).ravel()
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise InputDataError(f"vertex indices must lie in [0, {n - 1}]")
            mask = np.zeros(n, dtype=bool)
            mask[idx] = True
        elif mask.shape != (n,):
            raise InputDataError(f"vertex_mask has shape {mask.shape}, the surface has {n} vertices")
        kept = mask[self.faces].all(axis=1)
        if not kept.any():
            raise DomainError("no face has all three vertices in the mask: the sub-mesh would be empty")
        faces = self.faces[kept]
        index = np.unique(faces)
        renumber = np.full(n, -1, dtype=np.int64)
        renumber[index] = np.arange(index.size)
        dropped = int(mask.sum()) - index.size
        if dropped:
            logger.info("submesh: %d mask vertices lie on no face inside the mask and are dropped", dropped)
        sub = type(self).from_mesh(self._points[index], renumber[faces], laplacian=self.laplacian, h=self.h)
        return sub, index
