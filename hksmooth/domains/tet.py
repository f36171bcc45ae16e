"""Tetrahedral-volume domains: the moment-matched monotone stiffness (default) or the P1 FEM pair."""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from ..errors import DomainError
from ..fem import tetfem
from .base import Domain, readonly

__all__ = ["TetDomain", "TET_LAPLACIANS", "DEFAULT_TET_LAPLACIAN"]

#: stiffness constructions of a tet mesh
TET_LAPLACIANS = ("monotone", "fem")
#: the default: non-negative edge weights matched to the FEM's moments, with the lumped mass (a
#: monotone pair; on the unit ball its Dirichlet eigenvalues are within 1.4x the FEM pair's error)
DEFAULT_TET_LAPLACIAN = "monotone"

logger = logging.getLogger(__name__)


class TetDomain(Domain):
    """A tetrahedral mesh of a volume with P1 operators.

    Build it with :meth:`Domain.from_tets` or :meth:`Domain.from_mask_tetra`.
    The default operators, ``laplacian='monotone'``, are non-negative edge
    weights matched to the P1 stiffness's moments
    (:func:`hksmooth.fem.monotone.moment_matched_stiffness`) with the lumped
    mass as the only mass: a monotone pair (positivity, maximum principle,
    L1 contraction).  ``laplacian='fem'`` is the P1 FEM pair: the cotan
    stiffness with the consistent mass (its default) or its lumped
    diagonal; it does not keep the maximum principle (17-19 % of the weights
    of fTetWild meshes are negative).  Dirichlet eliminates the vertices of
    the boundary surface, Neumann is natural; ``measure`` is the mesh volume.

    Attributes
    ----------
    tets : ndarray (m, 4)
        Positively oriented tetrahedra.
    transfer : hksmooth.meshing.transfer.TetTransfer or None
        Image grid of a domain made from a mask, with the interpolation
        between voxels and vertices.
    quality : hksmooth.fem.tetfem.TetQuality
        Volume and dihedral-angle figures.
    laplacian : str
        ``'monotone'`` or ``'fem'``.
    """

    provides = ("from_tets", "from_mask_tetra")
    description = "tet"
    default_lumped = False
    simplex_dim = 3
    returns_point_values = True  # the mesh vertices are not the image's voxels

    def __init__(self, vertices, tets, stiffness, quality, transfer=None, *, laplacian: str = "fem",
                 point_masses=None):
        super().__init__(
            boundary=tetfem.boundary_vertices(len(vertices), tets),
            point_masses=tetfem.lumped_mass(vertices, tets) if point_masses is None else point_masses,
            dim=3,
            consistent_mass=tetfem.consistent_mass(vertices, tets) if laplacian == "fem" else None,
        )
        self._points = readonly(vertices)
        self.tets = readonly(tets)
        self._stiffness = stiffness
        self.quality = quality
        self.transfer = transfer
        self.laplacian = laplacian

    @property
    def stiffness_name(self) -> str:
        return self.laplacian

    @classmethod
    def from_tets(cls, vertices, tets, *, laplacian: str = DEFAULT_TET_LAPLACIAN, transfer=None,
                  quality=None, cache: bool = False, cache_dir=None) -> "TetDomain":
        """Tetrahedral-volume domain: the monotone pair (default) or the P1 FEM pair.

        Parameters
        ----------
        vertices : array_like, shape (n, 3)
            Coordinates (length units).
        tets : array_like of int, shape (m, 4)
            Tetrahedra; negatively oriented ones are re-oriented (pytetwild's
            default ordering), zero-volume ones are refused.
        laplacian : {'monotone', 'fem'}
            ``'monotone'``: the moment-matched non-negative edge weights with
            the lumped mass (a monotone pair).  ``'fem'``: the P1 cotan
            stiffness with the consistent mass (lumped on request), for
            parity with FEM codes; it does not keep the maximum principle.
        transfer : hksmooth.meshing.transfer.TetTransfer, optional
            Image grid and interpolation weights (set by :meth:`from_mask_tetra`).
        quality : hksmooth.fem.tetfem.TetQuality, optional
            Computed if not given.
        cache : bool
            Keep the monotone stiffness (its fit is most of the time of a
            domain built from a cached mesh: 12.7 s for 46,725 vertices) in the
            on-disk cache, keyed by the vertices, the tets and the fit's
            settings, and reuse it (:meth:`from_mask_tetra` does, with the mesh
            cache's setting).  Not used by ``laplacian='fem'``.
        cache_dir : str or Path, optional
            See :func:`hksmooth.io.cache.resolve_cache_dir`.

        Returns
        -------
        TetDomain
        """
        t0 = time.perf_counter()
        if laplacian not in TET_LAPLACIANS:
            raise DomainError(f"laplacian must be one of {', '.join(map(repr, TET_LAPLACIANS))} for a tet mesh, "
                              f"got {laplacian!r}")
        v, t = tetfem.validate_tets(vertices, tets, orient=True)
        C = tetfem.cotan_stiffness(v, t)
        if quality is None:
            quality = tetfem.tet_quality(v, t, stiffness=C)
        masses = tetfem.lumped_mass(v, t)
        if laplacian == "monotone":
            C = _monotone_stiffness(v, t, C, masses, cache=cache, cache_dir=cache_dir)
        dom = cls(v, t, C, quality, transfer, laplacian=laplacian, point_masses=masses)
        logger.info(
            "tet domain: %d vertices, %d tets, %d boundary vertices, volume %.6g, "
            "dihedral angles %.2f-%.2f deg, %s operators, assembled in %.3f s",
            len(v), len(t), int(dom.boundary.sum()), dom.measure,
            quality.min_dihedral_deg, quality.max_dihedral_deg, laplacian, time.perf_counter() - t0,
        )
        return dom

    @classmethod
    def from_mask_tetra(cls, mask, *, affine=None, spacing=None, edge_length=None,
                        laplacian: str = DEFAULT_TET_LAPLACIAN, **options) -> "TetDomain":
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
        laplacian : {'monotone', 'fem'}
            The operators (see :meth:`from_tets`).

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
        dom = cls.from_tets(mesh.vertices, mesh.tets, laplacian=laplacian, transfer=transfer, quality=mesh.quality,
                            cache=bool(options.get("cache", True)), cache_dir=options.get("cache_dir"))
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


def _monotone_stiffness(v, t, fem_stiffness, masses, *, cache: bool, cache_dir):
    """The moment-matched monotone stiffness of a tet mesh, from the on-disk cache where ``cache``."""
    from ..fem.monotone import fit_settings, moment_matched_stiffness

    if not cache:
        return moment_matched_stiffness(v, fem_stiffness, masses)[0]
    from ..io.cache import cache_path, content_key, read_entry, resolve_cache_dir, write_entry

    n = len(v)
    key = content_key({"kind": "monotone tet stiffness", **fit_settings()},
                      np.ascontiguousarray(v, dtype="<f8"), np.ascontiguousarray(t, dtype="<i8"))
    path = cache_path(resolve_cache_dir(cache_dir), "monotone", key)
    hit = read_entry(path, key, "monotone stiffness cache")
    if hit is not None:
        try:
            C = sp.csr_matrix((hit["data"], hit["indices"], hit["indptr"]), shape=(n, n))
            C.check_format(full_check=True)
            off = C - sp.diags(C.diagonal())
            if off.nnz and off.data.max() > 0:
                raise ValueError("a positive off-diagonal entry")
        except Exception as exc:
            logger.warning("ignoring unreadable monotone stiffness cache file %s (%s); fitting again", path, exc)
        else:
            logger.info("monotone tet stiffness read from cache %s", path)
            return C
    C, _ = moment_matched_stiffness(v, fem_stiffness, masses)
    write_entry(path, key, "monotone stiffness cache", data=C.data, indices=C.indices, indptr=C.indptr)
    return C
