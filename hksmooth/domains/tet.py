"""Tetrahedral-volume domains: P1 stiffness, consistent and lumped mass."""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from ..fem import tetfem
from .base import Domain, readonly

__all__ = ["TetDomain"]

logger = logging.getLogger(__name__)


class TetDomain(Domain):
    """A tetrahedral mesh of a volume with P1 operators.

    Build it with :meth:`Domain.from_tets` or :meth:`Domain.from_mask_tetra`.
    The default mass is the consistent P1 mass (lumped on request);
    Dirichlet eliminates the vertices of the boundary surface, Neumann is
    natural; ``measure`` is the mesh volume.

    Attributes
    ----------
    tets : ndarray (m, 4)
        Positively oriented tetrahedra.
    transfer : hksmooth.meshing.transfer.TetTransfer or None
        Image grid of a domain made from a mask, with the interpolation
        between voxels and vertices.
    quality : hksmooth.fem.tetfem.TetQuality
        Volume and dihedral-angle figures.
    """

    provides = ("from_tets", "from_mask_tetra")
    description = "tet"
    default_lumped = False
    simplex_dim = 3

    def __init__(self, vertices, tets, stiffness, quality, transfer=None):
        super().__init__(
            boundary=tetfem.boundary_vertices(len(vertices), tets),
            point_masses=tetfem.lumped_mass(vertices, tets),
            dim=3,
            consistent_mass=tetfem.consistent_mass(vertices, tets),
        )
        self._points = readonly(vertices)
        self.tets = readonly(tets)
        self._stiffness = stiffness
        self.quality = quality
        self.transfer = transfer

    @classmethod
    def from_tets(cls, vertices, tets, *, transfer=None, quality=None) -> "TetDomain":
        """Tetrahedral-volume domain with P1 cotan stiffness and P1 mass.

        Parameters
        ----------
        vertices : array_like, shape (n, 3)
            Coordinates (length units).
        tets : array_like of int, shape (m, 4)
            Tetrahedra; negatively oriented ones are re-oriented (pytetwild's
            default ordering), zero-volume ones are refused.
        transfer : hksmooth.meshing.transfer.TetTransfer, optional
            Image grid and interpolation weights (set by :meth:`from_mask_tetra`).
        quality : hksmooth.fem.tetfem.TetQuality, optional
            Computed if not given.

        Returns
        -------
        TetDomain
        """
        t0 = time.perf_counter()
        v, t = tetfem.validate_tets(vertices, tets, orient=True)
        C = tetfem.cotan_stiffness(v, t)
        if quality is None:
            quality = tetfem.tet_quality(v, t, stiffness=C)
        dom = cls(v, t, C, quality, transfer)
        logger.info(
            "tet domain: %d vertices, %d tets, %d boundary vertices, volume %.6g, "
            "dihedral angles %.2f-%.2f deg, assembled in %.3f s",
            len(v), len(t), int(dom.boundary.sum()), dom.measure,
            quality.min_dihedral_deg, quality.max_dihedral_deg, time.perf_counter() - t0,
        )
        return dom

    @classmethod
    def from_mask_tetra(cls, mask, *, affine=None, spacing=None, edge_length=None, **options) -> "TetDomain":
        """Tetrahedral domain of a 3D binary mask (marching cubes + pytetwild, P1 FEM).

        The boundary follows the shape of the mask instead of its voxel
        staircase.  See :func:`hksmooth.meshing.tetrahedralize.tetrahedralize_mask`
        for the pipeline, the checks, the cache and the remaining ``options``
        (``envelope``, ``smooth_iterations``, ``stop_energy``, ``optimize``,
        ``num_threads``, ``cache``, ``cache_dir``).

        Parameters
        ----------
        mask : array_like of bool, 3D
        affine : ndarray (4, 4), optional
            Voxel-to-world transform; vertices are world coordinates.
        spacing : sequence of 3 float, optional
            Voxel size when no affine is given (default 1).
        edge_length : float, optional
            Target tet edge length in physical units (default 1.5 mean voxel
            sizes, which resolves the mask).

        Returns
        -------
        TetDomain
            With :meth:`from_volume` (trilinear, restricted to the mask) and
            :meth:`to_volume` (barycentric) to and from the mask's image grid.
        """
        from ..meshing.tetrahedralize import check_affine, check_mask, tetrahedralize_mask
        from ..meshing.transfer import build_transfer

        t0 = time.perf_counter()
        m = check_mask(mask)
        A = check_affine(affine, spacing)
        mesh = tetrahedralize_mask(m, affine=A, edge_length=edge_length, **options)
        transfer = build_transfer(mesh.vertices, mesh.tets, m, A)
        dom = cls.from_tets(mesh.vertices, mesh.tets, transfer=transfer, quality=mesh.quality)
        logger.info(
            "tet domain: %d vertices (%d on the boundary), %d tets, %d pieces, volume %.6g; "
            "%d of %d mask voxels inside a tet; %.2f s",
            dom.n_points, int(dom.boundary.sum()), len(mesh.tets), dom.n_components, dom.measure,
            int(transfer.inside.sum()), transfer.inside.size, time.perf_counter() - t0,
        )
        return dom

    @property
    def points(self) -> np.ndarray:
        return self._points

    def stiffness(self) -> sp.csr_matrix:
        return self._stiffness

    component_method = "scipy.sparse.csgraph"

    def _adjacency(self):
        t = self.tets
        n = self.n_points
        pairs = tetfem.EDGES
        rows = np.concatenate([t[:, a] for a, _ in pairs])
        cols = np.concatenate([t[:, b] for _, b in pairs])
        return sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n)).tocsr()

    # ------------------------------------------------------------ images
    def _require_transfer(self):
        if self.transfer is None:
            raise self._no_grid()
        return self.transfer

    @property
    def grid_shape(self):
        return None if self.transfer is None else self.transfer.shape

    @property
    def grid_mask(self) -> np.ndarray:
        return self._require_transfer().mask

    def from_volume(self, volume) -> np.ndarray:
        """Vertex values of an image: trilinear, from the mask's voxels only."""
        return self._require_transfer().from_volume(volume)

    def _nearest_point_of_mask_voxels(self) -> np.ndarray:
        S = self._require_transfer().scatter.tocsr()
        best = np.empty(S.shape[0], dtype=np.int64)
        rows = np.repeat(np.arange(S.shape[0]), np.diff(S.indptr))
        order = np.lexsort((-S.data, rows))
        first = np.r_[0, np.flatnonzero(np.diff(rows[order])) + 1]
        best[rows[order][first]] = S.indices[order][first]
        return best

    def to_mask_values(self, values) -> np.ndarray:
        """Mask-voxel values of vertex values: barycentric in the containing tet."""
        values = np.asarray(values)
        flat = values.reshape(len(values), -1).astype(float)
        return (self._require_transfer().scatter @ flat).reshape((-1,) + values.shape[1:])
