"""Triangle-surface domains: P1 (cotan) stiffness, consistent and lumped mass."""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from ..errors import DomainError
from ..fem import trifem
from .base import Domain, readonly
from .meshcheck import check_mesh

__all__ = ["SurfaceDomain", "LAPLACIANS"]

logger = logging.getLogger(__name__)

#: stiffness constructions of a surface
LAPLACIANS = ("cotan", "robust")


class SurfaceDomain(Domain):
    """A triangle surface (open or closed) with P1 operators.

    Build it with :meth:`Domain.from_mesh`.  ``laplacian='cotan'`` has the
    consistent P1 mass (the default of every method, as in the papers' FEM,
    LaPy and Chung's MATLAB code) and its lumped diagonal;
    ``laplacian='robust'`` has the intrinsic-Delaunay stiffness with its
    lumped mass as the only mass.  Dirichlet eliminates the boundary vertices.
    """

    provides = ("from_mesh",)
    description = "surface"
    default_lumped = False
    simplex_dim = 2

    def __init__(self, vertices, faces, stiffness, point_masses, consistent_mass, laplacian):
        super().__init__(
            boundary=trifem.boundary_vertices(len(vertices), faces),
            point_masses=point_masses,
            dim=2,
            consistent_mass=consistent_mass,
        )
        self._points = readonly(vertices)
        self.faces = readonly(faces)
        self._stiffness = stiffness
        self.laplacian = laplacian

    @classmethod
    def from_mesh(cls, vertices, faces, *, laplacian: str = "cotan") -> "SurfaceDomain":
        """Triangle-surface domain with P1 stiffness and mass.

        The mesh is validated first (:func:`hksmooth.check_mesh`):
        non-manifold edges or vertices, unreferenced vertices, duplicate or
        degenerate faces and NaN coordinates are refused.

        Parameters
        ----------
        vertices : array_like, shape (n, 3) (or (n, 2) for a planar mesh)
            Coordinates (length units).
        faces : array_like of int, shape (m, 3)
        laplacian : {'cotan', 'robust'}
            ``'cotan'``: cotangent stiffness on the given triangles with the
            consistent P1 mass (lumped on request).  ``'robust'``: the
            cotangent stiffness of the intrinsic Delaunay triangulation of the
            same surface (``robust-laplacian`` package, Sharp and Crane 2020),
            whose off-diagonal weights are never positive, with its lumped
            (diagonal) mass as the only mass: together they restore the
            maximum principle and positivity of heat flow on meshes with
            obtuse triangles, where plain cotan weights can be negative.

        Returns
        -------
        SurfaceDomain
        """
        t0 = time.perf_counter()
        if laplacian not in LAPLACIANS:
            raise DomainError(f"laplacian must be 'cotan' or 'robust', got {laplacian!r}")
        v, f = trifem.validate_triangles(vertices, faces, allow_degenerate=True)
        check_mesh(v, f)
        if laplacian == "cotan":
            C = trifem.cotan_stiffness(v, f)
            lumped = trifem.lumped_mass(v, f)
            consistent = trifem.consistent_mass(v, f)
        else:
            C, lumped = trifem.intrinsic_delaunay_operators(v, f)
            consistent = None
        dom = cls(v, f, C, lumped, consistent, laplacian)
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

    def _lumped_bound(self, C, masses, ops) -> float:
        """The smaller of Gershgorin and the element bound ``max_e lambda_max(C_e, D_e)``."""
        gershgorin = super()._lumped_bound(C, masses, ops)
        if self.laplacian != "cotan":
            return gershgorin
        return min(gershgorin, trifem.element_spectral_bound(self._points, self.faces))

    component_method = "scipy.sparse.csgraph"

    def _adjacency(self):
        f = self.faces
        n = self.n_points
        rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
        cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
        return sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)).tocsr()
