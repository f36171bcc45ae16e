"""Values between a tet mesh and the image grid of the mask it was made from.

Image to vertices: trilinear interpolation restricted to the mask's voxels.
Vertices to voxels: barycentric interpolation in the tet that contains each
mask voxel's centre (the nearest vertex for centres outside every tet).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import InputDataError

__all__ = ["TetTransfer", "build_transfer"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class TetTransfer:
    """Where a tet domain sits in its image grid, and the interpolation between them.

    Attributes
    ----------
    mask : ndarray of bool, 3D
        The mask the mesh was made from (read-only).
    affine : ndarray (4, 4)
        Voxel-to-world transform.
    sample : scipy.sparse.csr_matrix, shape (n_vertices, n_mask_voxels)
        Image values at the mask voxels (C order) to vertex values: trilinear
        weights restricted to the mask, rows summing to 1.
    scatter : scipy.sparse.csr_matrix, shape (n_mask_voxels, n_vertices)
        Vertex values to mask voxels: barycentric weights in the containing
        tet (nearest vertex outside every tet), rows summing to 1.
    inside : ndarray of bool, shape (n_mask_voxels,)
        Mask voxels whose centre lies in some tet.
    """

    mask: np.ndarray
    affine: np.ndarray
    sample: sp.csr_matrix
    scatter: sp.csr_matrix
    inside: np.ndarray

    @property
    def shape(self) -> tuple:
        return self.mask.shape

    @property
    def spacing(self) -> tuple:
        return tuple(float(s) for s in np.linalg.norm(self.affine[:3, :3], axis=0))

    @property
    def n_vertices(self) -> int:
        return self.sample.shape[0]

    def from_volume(self, volume) -> np.ndarray:
        """Vertex values of an image.

        Parameters
        ----------
        volume : array_like, shape ``mask.shape`` or ``mask.shape + (m,)``

        Returns
        -------
        ndarray of float, shape (n_vertices,) or (n_vertices, m)
        """
        vol = np.asarray(volume)
        if vol.shape[:3] != self.shape:
            raise InputDataError(f"volume shape {vol.shape} does not match the domain grid {self.shape}")
        inside = vol[self.mask]
        if inside.dtype.kind not in "biuf":
            raise InputDataError(f"volume must be numeric, got dtype {vol.dtype}")
        flat = inside.reshape(len(inside), -1).astype(float)
        out = self.sample @ flat
        return out.reshape((self.n_vertices,) + vol.shape[3:])

    def to_volume(self, values, *, fill=0.0) -> np.ndarray:
        """Voxel values (barycentric in the containing tet) of vertex values.

        Parameters
        ----------
        values : array_like, shape (n_vertices,) or (n_vertices, ...)
        fill : scalar or ndarray of shape ``mask.shape + values.shape[1:]``
            Values outside the mask.

        Returns
        -------
        ndarray, shape ``mask.shape + values.shape[1:]``
        """
        values = np.asarray(values)
        if values.shape[0] != self.n_vertices:
            raise InputDataError(f"values have {values.shape[0]} rows, the domain has {self.n_vertices} points")
        shape = self.shape + values.shape[1:]
        dtype = np.result_type(values.dtype, np.asarray(fill).dtype, np.float64)
        if np.ndim(fill) == 0:
            out = np.full(shape, fill, dtype=dtype)
        else:
            out = np.array(fill, dtype=dtype, copy=True)
            if out.shape != shape:
                raise InputDataError(f"fill has shape {out.shape}, expected {shape}")
        flat = values.reshape(len(values), -1).astype(float)
        out[self.mask] = (self.scatter @ flat).reshape((-1,) + values.shape[1:])
        return out


def _voxel_coordinates(points, affine):
    """World points to continuous voxel indices, ``(n, 3)``."""
    Ainv = np.linalg.inv(affine)
    return points @ Ainv[:3, :3].T + Ainv[:3, 3]


def _trilinear_matrix(vertices, mask, affine):
    """Sparse ``(n_vertices, n_mask)`` trilinear weights restricted to the mask."""
    n_mask = int(mask.sum())
    index = np.full(mask.shape, -1, dtype=np.int64)
    index[mask] = np.arange(n_mask)
    ijk = _voxel_coordinates(vertices, affine)
    base = np.floor(ijk).astype(np.int64)
    frac = ijk - base
    shape = np.array(mask.shape)
    rows, cols, vals = [], [], []
    n = len(vertices)
    for corner in np.ndindex(2, 2, 2):
        c = base + np.array(corner)
        w = np.prod(np.where(np.array(corner) == 1, frac, 1.0 - frac), axis=1)
        ok = np.all((c >= 0) & (c < shape), axis=1)
        col = np.full(n, -1, dtype=np.int64)
        col[ok] = index[c[ok, 0], c[ok, 1], c[ok, 2]]
        keep = (col >= 0) & (w > 0)
        rows.append(np.flatnonzero(keep))
        cols.append(col[keep])
        vals.append(w[keep])
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    total = np.bincount(rows, weights=vals, minlength=n)
    orphan = total <= 1e-9
    good = ~orphan[rows]
    rows, cols, vals = rows[good], cols[good], vals[good] / total[rows[good]]
    if orphan.any():
        from scipy.spatial import cKDTree

        centres = np.column_stack(np.nonzero(mask)).astype(float) @ affine[:3, :3].T + affine[:3, 3]
        _, nearest = cKDTree(centres).query(vertices[orphan])
        rows = np.concatenate([rows, np.flatnonzero(orphan)])
        cols = np.concatenate([cols, nearest])
        vals = np.concatenate([vals, np.ones(int(orphan.sum()))])
        logger.debug("%d vertices have no mask voxel among their trilinear corners: nearest voxel used", int(orphan.sum()))
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, n_mask))


def _barycentric_matrix(vertices, tets, mask, affine, *, chunk: int = 100_000):
    """Sparse ``(n_mask, n_vertices)`` barycentric weights of mask voxel centres.

    Returns the matrix and the ``inside`` flags of the mask voxels.
    """
    n_mask = int(mask.sum())
    n = len(vertices)
    index = np.full(mask.shape, -1, dtype=np.int64)
    index[mask] = np.arange(n_mask)
    shape = np.array(mask.shape)
    ijk = _voxel_coordinates(vertices, affine)  # barycentric coordinates are affine-invariant
    best_tet = np.full(n_mask, -1, dtype=np.int64)
    best_lam = np.zeros((n_mask, 4))
    best_min = np.full(n_mask, -np.inf)
    tol = 1e-9
    for start in range(0, len(tets), chunk):
        T = tets[start : start + chunk]
        X = ijk[T]  # (c, 4, 3)
        lo = np.maximum(np.ceil(X.min(axis=1) - tol).astype(np.int64), 0)
        hi = np.minimum(np.floor(X.max(axis=1) + tol).astype(np.int64), shape - 1)
        ext = np.maximum(hi - lo + 1, 0)
        count = ext.prod(axis=1)
        if count.sum() == 0:
            continue
        tet_of = np.repeat(np.arange(len(T)), count)
        # local index within each tet's box -> (di, dj, dk)
        first = np.repeat(np.cumsum(count) - count, count)
        local = np.arange(count.sum()) - first
        e = ext[tet_of]
        di = local // (e[:, 1] * e[:, 2])
        dj = (local // e[:, 2]) % e[:, 1]
        dk = local % e[:, 2]
        p = lo[tet_of] + np.column_stack([di, dj, dk])
        vox = index[p[:, 0], p[:, 1], p[:, 2]]
        sel = vox >= 0
        tet_of, p, vox = tet_of[sel], p[sel], vox[sel]
        if len(vox) == 0:
            continue
        E = np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1))  # (c, 3, 3) columns x_a - x_0
        Einv = np.linalg.inv(E)
        rel = p - X[tet_of, 0]
        lam123 = np.einsum("nij,nj->ni", Einv[tet_of], rel)
        lam = np.column_stack([1.0 - lam123.sum(axis=1), lam123])
        mn = lam.min(axis=1)
        ok = mn >= -tol
        tet_of, vox, lam, mn = tet_of[ok], vox[ok], lam[ok], mn[ok]
        # keep, per voxel, the tet in which it lies deepest
        order = np.lexsort((-mn, vox))
        vox, tet_of, lam, mn = vox[order], tet_of[order], lam[order], mn[order]
        firsts = np.ones(len(vox), dtype=bool)
        firsts[1:] = vox[1:] != vox[:-1]
        vox, tet_of, lam, mn = vox[firsts], tet_of[firsts], lam[firsts], mn[firsts]
        better = mn > best_min[vox]
        vox, tet_of, lam, mn = vox[better], tet_of[better], lam[better], mn[better]
        best_tet[vox] = tet_of + start
        best_lam[vox] = np.clip(lam, 0.0, None)
        best_min[vox] = mn
    inside = best_tet >= 0
    best_lam[inside] /= best_lam[inside].sum(axis=1, keepdims=True)
    rows = np.repeat(np.flatnonzero(inside), 4)
    cols = tets[best_tet[inside]].ravel()
    vals = best_lam[inside].ravel()
    if not inside.all():
        from scipy.spatial import cKDTree

        centres = np.column_stack(np.nonzero(mask))[~inside].astype(float) @ affine[:3, :3].T + affine[:3, 3]
        _, nearest = cKDTree(vertices).query(centres)
        rows = np.concatenate([rows, np.flatnonzero(~inside)])
        cols = np.concatenate([cols, nearest])
        vals = np.concatenate([vals, np.ones(int((~inside).sum()))])
    M = sp.csr_matrix((vals, (rows, cols)), shape=(n_mask, n))
    M.eliminate_zeros()
    return M, inside


def build_transfer(vertices, tets, mask, affine) -> TetTransfer:
    """The :class:`TetTransfer` of a mesh and the mask it was made from."""
    m = np.array(mask, dtype=bool, copy=True)
    m.setflags(write=False)
    A = np.array(affine, dtype=float, copy=True)
    A.setflags(write=False)
    sample = _trilinear_matrix(vertices, m, A)
    scatter, inside = _barycentric_matrix(vertices, tets, m, A)
    inside.setflags(write=False)
    return TetTransfer(mask=m, affine=A, sample=sample, scatter=scatter, inside=inside)
