"""Voxel-graph domains of binary masks (finite differences, mirror ghosts).

See :mod:`hksmooth.fem.stencil` for the stencils (6/18/26, 2D 4/8), the
mirror-ghost Dirichlet condition and the reflected Neumann ghost edges.
The mass is the voxel volume on the diagonal (the only mass).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import cached_property, partial

import numpy as np
import scipy.sparse as sp

from ..errors import DomainError, InputDataError
from ..fem.stencil import (
    assemble_voxel_stiffness,
    label_cut_edges,
    reflected_neumann_edges,
    stencil_structure,
    voxel_stencil,
)
from .base import Domain, Operators, canonical_labels, readonly

__all__ = ["VoxelDomain", "VoxelGrid", "ORTHOGONALITY_TOL"]

logger = logging.getLogger(__name__)

#: largest |cos| between two axes of an affine accepted as orthogonal
ORTHOGONALITY_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """Where the unknowns of a voxel domain live in the image grid.

    Attributes
    ----------
    mask : ndarray of bool, 2D or 3D
        The domain's voxels.
    spacing : tuple of float
        Voxel size per axis (physical units).
    affine : ndarray (4, 4) or None
        Voxel-to-world transform, if known.
    connectivity : int
    labels : ndarray of int64 or None
        Per-label domains: the label of every voxel (0 outside ``mask``);
        voxels of different labels are not neighbours.
    """

    mask: np.ndarray
    spacing: tuple
    affine: np.ndarray | None
    connectivity: int
    labels: np.ndarray | None = None

    @property
    def n_labels(self) -> int | None:
        """Number of distinct nonzero labels (None without labels)."""
        return None if self.labels is None else int(np.unique(self.labels[self.mask]).size)

    @property
    def shape(self) -> tuple:
        return self.mask.shape


def _binary_mask(mask) -> np.ndarray:
    m = np.asarray(mask)
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.number) or np.iscomplexobj(m):
            raise DomainError(f"mask must be boolean or 0/1 numbers, got dtype {m.dtype}")
        values = np.unique(m)
        if not np.all(np.isin(values, (0, 1))):
            raise DomainError(
                f"mask is not binary: it holds values other than 0 and 1 "
                f"(e.g. {values[~np.isin(values, (0, 1))][:3].tolist()}); threshold it first"
            )
        m = m.astype(bool)
    if m.ndim == 3 and m.shape[2] == 1:
        m = m[:, :, 0]
    if m.ndim not in (2, 3):
        raise DomainError(f"mask must be 2D or 3D, got {m.ndim}D with shape {m.shape}")
    if not m.any():
        raise DomainError("the mask is empty: no voxel is inside the domain")
    return m


def _label_array(labels, shape) -> np.ndarray:
    """Integer labels of a voxel grid (any nonzero integer is a label), checked."""
    lab = np.asarray(labels)
    if lab.ndim == 3 and lab.shape[2] == 1 and len(shape) == 2:
        lab = lab[:, :, 0]
    if lab.shape != tuple(shape):
        raise DomainError(f"labels have shape {lab.shape}, the mask {tuple(shape)}; give labels on the mask's grid")
    if lab.dtype == bool or lab.dtype.kind not in "iuf":
        raise DomainError(f"labels must be integers (a label volume such as an atlas), got dtype {lab.dtype}")
    if lab.dtype.kind == "f":
        bad = ~np.isfinite(lab) | (lab != np.round(lab))
        if bad.any():
            example = lab[bad][:3].tolist()
            raise DomainError(
                f"labels must be integer-valued: {int(bad.sum())} voxels are not (e.g. {example}); "
                "a label volume holds whole numbers (a probability map is not a label volume)"
            )
        if lab.size and np.abs(lab).max() >= 2**53:
            raise DomainError("labels are too large to be exact integers")
    return lab.astype(np.int64)


def _grid_spacing(affine, spacing, ndim):
    """Voxel sizes per axis; a non-orthogonal (sheared) affine is refused."""
    if affine is not None:
        affine = np.asarray(affine, dtype=float)
        if affine.shape != (4, 4) or not np.all(np.isfinite(affine)):
            raise DomainError(f"affine must be a finite 4x4 matrix, got shape {affine.shape}")
        cols = affine[:3, :ndim]
        norms = np.linalg.norm(cols, axis=0)
        if np.all(norms > 0):
            cos = (cols.T @ cols) / np.outer(norms, norms)
            off = np.abs(cos - np.eye(ndim)).max()
            if off > ORTHOGONALITY_TOL:
                raise DomainError(
                    f"the affine's voxel axes are not orthogonal (sheared: largest |cos| between axes {off:.3g}); "
                    "a voxel graph needs orthogonal axes. Resample the image onto an orthogonal grid, or use "
                    "a tetrahedral domain (--domain tet / Domain.from_mask_tetra), which handles shear"
                )
    if spacing is None:
        spacing = np.linalg.norm(affine[:3, :ndim], axis=0) if affine is not None else np.ones(ndim)
    spacing = np.asarray(spacing, dtype=float).ravel()
    if spacing.size == 1:
        spacing = np.repeat(spacing, ndim)
    if spacing.size != ndim or not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise DomainError(f"spacing must be {ndim} positive numbers, got {spacing.tolist()}")
    return affine, spacing


def _mask_boundary(mask, stencil, labels=None) -> np.ndarray:
    """Mask voxels with a neighbour outside: an erosion with the stencil's structure
    (every stencil weight is positive, so this is the graph's neighbourhood).  With
    ``labels``, a neighbour of another label is outside too."""
    structure = stencil_structure(stencil)
    if labels is None:
        from scipy import ndimage  # on first use: a surface run never needs it (0.15 s of start-up)

        return (mask & ~ndimage.binary_erosion(mask, structure=structure, border_value=0))[mask]
    return _label_boundary(labels, structure)[mask]


def _label_boundary(lab: np.ndarray, structure: np.ndarray) -> np.ndarray:
    """Voxels with a stencil neighbour outside their own label (the volume's edge is outside)."""
    pad = np.pad(lab, 1)
    centre = pad[(slice(1, -1),) * lab.ndim]
    boundary = np.zeros(lab.shape, dtype=bool)
    for o in np.argwhere(structure) - 1:
        if not o.any():
            continue
        view = pad[tuple(slice(1 + int(d), 1 + int(d) + n) for d, n in zip(o, lab.shape))]
        boundary |= view != centre
    return boundary & (lab != 0)


class VoxelDomain(Domain):
    """The voxel graph of a 2D or 3D binary mask.

    Build it with :meth:`Domain.from_mask`.  The unknowns are the mask's
    voxels in C order; the mass is the voxel volume (diagonal, the only
    mass); the stiffness is the finite-difference Laplacian of
    :mod:`hksmooth.fem.stencil` times the voxel volume.  Dirichlet uses
    mirror ghosts on the outer faces of the mask's voxels.
    """

    provides = ("from_mask",)
    description = "voxel"
    default_lumped = True
    heat_operator_kinds = ("stencil", "csr")

    def __init__(self, grid: VoxelGrid, stencil, boundary, conductivity=None):
        volume = float(np.prod(grid.spacing))
        n = int(np.count_nonzero(grid.mask))
        super().__init__(boundary=boundary, point_masses=np.full(n, volume), dim=grid.mask.ndim)
        self.grid = grid
        self.stencil = stencil
        self.voxel_volume = volume
        #: diagonal conductivity ``(k_1, ..., k_d)`` of the stencil, or None (the Laplacian)
        self.conductivity = conductivity

    @classmethod
    def from_mask(cls, mask, *, spacing=None, affine=None, connectivity=6, conductivity=None,
                  labels=None) -> "VoxelDomain":
        """Voxel-graph domain of a 2D or 3D binary mask, optionally cut into labels.

        Parameters
        ----------
        mask : array_like of bool, 2D or 3D
            Domain voxels.  An ``(X, Y, 1)`` mask is treated as 2D.  Only 0/1
            or boolean values are accepted.
        spacing : sequence of float, optional
            Voxel size per axis in physical units.  Default: the column norms
            of ``affine`` if given, else 1.
        affine : ndarray (4, 4), optional
            Voxel-to-world transform; ``points`` are world coordinates.  Its
            voxel axes must be orthogonal (rotations and flips are fine; a
            sheared affine is refused, since the stencil assumes orthogonal
            axes).
        connectivity : int
            3D: 6, 18 or 26; 2D: 4 or 8 (6 means 4).
        conductivity : sequence of float, optional
            Diagonal conductivity ``D = diag(k_1, ..., k_d)`` per image axis
            (dimensionless, positive; default 1 on every axis): the stiffness
            discretises ``-div(D grad u)`` instead of ``-Laplace u``, so the
            heat equation ``du/dt = div(D grad u)`` has, in flat space, a
            Gaussian kernel of per-axis variance ``2 k_a sigma`` (FWHM
            ``4 sqrt(k_a sigma ln 2)`` along axis ``a``).  The mass is
            unchanged.  See :func:`hksmooth.fem.stencil.voxel_stencil`.
        labels : array_like of int, shape of ``mask``, optional
            Per-label domains (like AFNI ``3dBlurInMask -Mmask``): the domain
            is the mask's voxels with a nonzero label, and voxels of
            different labels are not neighbours.  A face (or edge, corner)
            between two labels is a boundary of both, exactly like an outer
            face of the mask (Neumann: no flux, reflected ghost edges;
            Dirichlet: the mirror ghost), so every label is its own domain
            and the operators are block diagonal: one solve smooths all
            labels.  Integer values (float arrays holding whole numbers are
            accepted); ``0`` is background.

        Returns
        -------
        VoxelDomain
        """
        t0 = time.perf_counter()
        m = _binary_mask(mask)
        ndim = m.ndim
        lab = None
        if labels is not None:
            lab = _label_array(labels, m.shape)
            m = m & (lab != 0)
            if not m.any():
                raise DomainError("no voxel of the mask has a nonzero label: the labelled domain is empty")
            lab = np.where(m, lab, 0)
        affine, spacing = _grid_spacing(affine, spacing, ndim)
        if conductivity is not None:
            conductivity = tuple(float(k) for k in np.asarray(conductivity, dtype=float).ravel())
        stencil = voxel_stencil(spacing, connectivity, conductivity=conductivity)
        grid = VoxelGrid(
            mask=readonly(m.copy()),
            spacing=tuple(float(s) for s in spacing),
            affine=None if affine is None else readonly(affine.copy()),
            connectivity=2 * len(stencil.offsets),
            labels=None if lab is None else readonly(lab),
        )
        dom = cls(grid, stencil, partial(_mask_boundary, grid.mask, stencil, grid.labels), conductivity)
        logger.info(
            "voxel domain: %d voxels%s, spacing %s, connectivity %d%s, built in %.3f s",
            dom.n_points, "" if lab is None else f" in {grid.n_labels} labels",
            tuple(round(float(s), 6) for s in spacing), grid.connectivity,
            "" if conductivity is None else f", conductivity {tuple(round(k, 6) for k in conductivity)}",
            time.perf_counter() - t0,
        )
        return dom

    def with_conductivity(self, conductivity) -> "VoxelDomain":
        """The same voxel graph (mask, spacing, labels) with another diagonal conductivity (None: none)."""
        if conductivity is not None:
            conductivity = tuple(float(k) for k in np.asarray(conductivity, dtype=float).ravel())
        if conductivity == self.conductivity:
            return self
        stencil = voxel_stencil(self.grid.spacing, self.grid.connectivity, conductivity=conductivity)
        grid = self.grid
        return type(self)(grid, stencil, partial(_mask_boundary, grid.mask, stencil, grid.labels), conductivity)

    def bandwidth(self, *, sigma=None, fwhm=None, convention: str = "effective"):
        """The :class:`~hksmooth.bandwidth.Bandwidth` of ``sigma`` or ``fwhm`` on this grid.

        ``fwhm`` (one number, or one per image axis) with
        ``convention='effective'`` is the effective FWHM: the per-axis
        diffusion times are those whose heat kernel on this grid's stencil
        gives smoothed white noise the lag-1 correlation of a Gaussian of that
        FWHM along every axis (:func:`hksmooth.fem.lattice.calibrate_diffusion`);
        with ``'continuum'``, ``sigma_a = F_a^2 / (16 ln 2)``.  Unequal
        per-axis times are a conductivity (:meth:`with_conductivity`).  The
        effective FWHM the diffusion gives in the flat interior is recorded
        either way (and for ``sigma``, with this domain's own conductivity).
        """
        from ..bandwidth import Bandwidth, check_fwhm_per_axis, per_axis_diffusion
        from ..fem.lattice import calibrate_diffusion, lattice_fwhm
        from ..heat import fwhm_to_sigma
        from ..validation import check_fwhm_convention, check_sigma

        check_fwhm_convention(convention)
        if (sigma is None) == (fwhm is None):
            raise InputDataError("give the bandwidth as sigma or fwhm (one of them)")
        h = np.asarray(self.grid.spacing, dtype=float)
        if sigma is not None:
            s = check_sigma(sigma, what="the bandwidth")
            k = np.ones(self.dim) if self.conductivity is None else np.asarray(self.conductivity)
            return Bandwidth(sigma=s, sigma_xyz=tuple(float(v) for v in s * k), conductivity=self.conductivity,
                             fwhm_effective=tuple(float(v) for v in lattice_fwhm(self.stencil, s, h)))
        f = np.asarray(fwhm, dtype=float).ravel()
        f = check_fwhm_per_axis(np.repeat(f, self.dim) if f.size == 1 else f, self.dim)
        if convention == "effective":
            per_axis = calibrate_diffusion(f, h, self.grid.connectivity)
        else:
            per_axis = np.asarray(fwhm_to_sigma(f), dtype=float)
        s, k = per_axis_diffusion(per_axis)
        stencil = voxel_stencil(h, self.grid.connectivity, conductivity=k)
        effective = lattice_fwhm(stencil, s, h)
        logger.info("FWHM %s (%s) on spacing %s, connectivity %d: sigma per axis %s, effective FWHM %s",
                    np.array2string(f, precision=4), convention, np.array2string(h, precision=4),
                    self.grid.connectivity, np.array2string(per_axis, precision=5),
                    np.array2string(effective, precision=4))
        return Bandwidth(sigma=s, sigma_xyz=tuple(float(v) for v in per_axis), conductivity=k,
                         fwhm=tuple(float(v) for v in f), convention=convention,
                         fwhm_effective=tuple(float(v) for v in effective))

    @property
    def labels(self) -> np.ndarray | None:
        """The label of every point, ``(n,)`` int64, or None (a domain without labels)."""
        return None if self.grid.labels is None else self.grid.labels[self.grid.mask]

    @property
    def n_labels(self) -> int | None:
        """Number of labels (None without labels)."""
        return self.grid.n_labels

    # ------------------------------------------------------------ geometry
    @cached_property
    def points(self) -> np.ndarray:
        """World coordinates of the voxel centres, ``(n, d)`` (computed on first use)."""
        idx = np.nonzero(self.grid.mask)
        affine = self.grid.affine
        if affine is not None:
            ijk = np.zeros((self.n_points, 3))
            for axis in range(self.dim):
                ijk[:, axis] = idx[axis]
            return readonly(ijk @ affine[:3, :3].T + affine[:3, 3])
        return readonly(np.column_stack(idx) * np.asarray(self.grid.spacing))

    # ------------------------------------------------------------ operators
    @cached_property
    def _reflected(self) -> sp.csr_matrix:
        """The reflected Neumann ghost edges (a graph Laplacian, ``V w`` units)."""
        return reflected_neumann_edges(self.grid.mask, self.stencil, cell_volume=self.voxel_volume,
                                       labels=self.grid.labels)

    @cached_property
    def _assembled(self):
        """Neumann (reflected ghost edges) and mirror-ghost Dirichlet CSR stiffness, built once."""
        t0 = time.perf_counter()
        C_in, exterior = assemble_voxel_stiffness(self.grid.mask, self.stencil, cell_volume=self.voxel_volume,
                                                  labels=self.grid.labels)
        reflected = self._reflected
        C_neu = (C_in + reflected).tocsr() if reflected.nnz else C_in
        C_neu.sort_indices()
        # mirror ghost -u across every exterior edge: + 2 w on the diagonal
        C_dir = C_in.copy()
        C_dir.setdiag(C_in.diagonal() + 2.0 * exterior)
        logger.info("voxel stiffness assembled: %d nonzeros in %.3f s", C_neu.nnz, time.perf_counter() - t0)
        return C_neu, C_dir

    def stiffness(self) -> sp.csr_matrix:
        return self._assembled[0]

    @property
    def stiffness_name(self) -> str:
        """``'voxel6'``, ``'voxel18'``, ``'voxel26'`` (2D: ``'voxel4'``, ``'voxel8'``)."""
        return f"voxel{self.grid.connectivity}"

    def _compute_monotone(self, bc: str, lumped: bool) -> bool:
        """From the stencil, without assembling: the off-diagonals of ``C`` are ``-V w_o`` for the
        stencil's weights ``w_o`` (label cuts only remove edges, the mirror ghosts and reflected
        Neumann edges add to the diagonal and ``+V w_o >= 0`` edges), and the mass is ``V I``."""
        return bool(np.all(self.stencil.weights >= 0)) and self.voxel_volume > 0

    def _dirichlet_operators(self, mass, lumped) -> Operators:
        return Operators(self._assembled[1], mass, np.arange(self.n_points), "dirichlet", True)

    @cached_property
    def stiffness_scale(self) -> float:
        return float(self.stencil.total_weight)

    @property
    def _reflects(self) -> bool:
        """Whether the Neumann stiffness has reflected ghost edges (off-axis stencils)."""
        return bool(np.any(np.count_nonzero(self.stencil.offsets, axis=1) > 1))

    def spectral_upper_bound(self, bc: str = "neumann", *, lumped=None) -> float:
        """Gershgorin bound on the spectrum of ``A^-1 C``: twice the largest row's weight.

        ``2 w_total`` (the full stencil's weight) without assembling anything,
        except for Neumann with reflected ghost edges, where the assembled
        diagonal is used.
        """
        if self.effective_bc(bc) == "neumann" and self._reflects:
            in_mask = 2.0 * self.stencil.total_weight
            bound = in_mask + 2.0 * float(self._reflected.diagonal().max(initial=0.0)) / self.voxel_volume
        else:
            bound = 2.0 * self.stencil.total_weight
        return bound * (1.0 + 1e-9)

    def exact_step_seconds(self, lumped=None) -> float:
        """The matrix-free stencil: about 4.5e-9 s per voxel and step (MNI152 brain masks at 1 and 2 mm,
        float64, compiled sweeps, ``benchmarks/bench_auto.py``: 3.8e-9 and 5.5e-9)."""
        return 4.5e-9

    #: the stencil's block layout, per voxel (MNI152 masks: 2.4e-8 at 2 mm, 8.5e-8 at 1 mm)
    exact_setup_seconds_point = 6e-8

    def exact_memory_bytes(self, lumped=None, *, n_sigmas: int = 1) -> int:
        """The stencil's padded state vectors (three, one sum per sigma, the result, the layout's
        degree and diagonal), about 1.3 slots per voxel; no matrix."""
        return int((6 + 2 * int(n_sigmas)) * 1.3 * self.n_points * 8)

    def _stencil_correction(self, bc: str):
        """What the stencil of the mask must add to be this domain's operator, ``(n, n)`` in 1 / length^2, or None.

        Neumann: the reflected ghost edges (off-axis stencils), and for a
        labelled domain minus the Laplacian of the cut edges.  Dirichlet (labels
        only): a cut edge of weight ``w`` leaves the off-diagonal and puts the
        mirror ghost ``+2 w`` on both diagonals, ``D_cut + W_cut``.
        """
        parts = []
        if bc == "neumann" and self._reflects:
            parts.append(self._reflected)
        if self.grid.labels is not None:
            cut = label_cut_edges(self.grid.labels, self.stencil, cell_volume=self.voxel_volume)
            parts.append(-cut if bc == "neumann" else 2.0 * sp.diags(cut.diagonal()) - cut)
        if not parts:
            return None
        total = parts[0]
        for p in parts[1:]:
            total = total + p
        total = total.tocsr()
        total.eliminate_zeros()
        return total / self.voxel_volume

    def heat_operator(self, bc: str, *, lumped=None, dtype=np.float64, n_columns: int = 1, prefer: str = "auto"):
        """The matrix-free stencil for few signals, CSR for many (or when asked).

        The stencil implements the in-mask edges and the mirror ghosts; the
        reflected Neumann ghost edges of off-axis stencils (boundary voxels
        only) are added to it as a small sparse correction; so are the cuts
        of a labelled domain (the stencil runs on the union of the labels, the
        correction removes the edges between labels and adds their walls).
        """
        from ..solvers.operators import STENCIL_MAX_COLUMNS, CsrHeatOperator, VoxelStencilHeatOperator

        bc = self.effective_bc(bc)
        use_stencil = prefer == "stencil" or (prefer == "auto" and n_columns < STENCIL_MAX_COLUMNS)
        if use_stencil:
            extra = self._stencil_correction(bc)
            return VoxelStencilHeatOperator(self.grid.mask, self.stencil, bc, dtype, extra=extra)
        return CsrHeatOperator(self.operators(bc), self.spectral_upper_bound(bc), dtype)

    # ------------------------------------------------------------ pieces
    @property
    def component_method(self) -> str:
        """The graph search behind :attr:`component_labels`."""
        return "scipy.ndimage.label" if self.grid.labels is None else "scipy.sparse.csgraph (labelled)"

    @cached_property
    def component_labels(self) -> np.ndarray:
        if self.grid.labels is not None:  # pieces of every label: the cut graph's components
            return Domain.component_labels.func(self)
        from scipy import ndimage

        labels, _ = ndimage.label(self.grid.mask, structure=stencil_structure(self.stencil))
        return readonly(canonical_labels(labels[self.grid.mask]))

    def neighbour_pairs(self):
        """Face neighbours per axis (per-axis smoothness on the grid)."""
        mask = self.grid.mask
        index = np.full(mask.shape, -1, dtype=np.int64)
        index[mask] = np.arange(self.n_points)
        ps, qs, axes = [], [], []
        for axis in range(mask.ndim):
            lo = [slice(None)] * mask.ndim
            hi = [slice(None)] * mask.ndim
            lo[axis] = slice(0, -1)
            hi[axis] = slice(1, None)
            a = index[tuple(lo)]
            b = index[tuple(hi)]
            ok = (a >= 0) & (b >= 0)
            if self.grid.labels is not None:
                ok &= self.grid.labels[tuple(lo)] == self.grid.labels[tuple(hi)]
            ps.append(a[ok])
            qs.append(b[ok])
            axes.append(np.full(int(ok.sum()), axis))
        return np.concatenate(ps), np.concatenate(qs), np.concatenate(axes), mask.ndim

    # ------------------------------------------------------------ images
    @property
    def grid_shape(self):
        return self.grid.shape

    @property
    def grid_mask(self) -> np.ndarray:
        return self.grid.mask

    def from_volume(self, volume) -> np.ndarray:
        """Values of an image at the domain's voxels.

        Parameters
        ----------
        volume : array_like, shape ``grid.shape`` or ``grid.shape + (m,)``
            ``(X, Y, 1)`` images of a 2D domain are accepted.

        Returns
        -------
        ndarray, shape (n,) or (n, m)
        """
        vol = np.asarray(volume)
        shape = self.grid.shape
        if len(shape) == 2 and vol.ndim >= 3 and vol.shape[:3] == shape + (1,):
            vol = vol.reshape(shape + vol.shape[3:])
        if vol.shape[: len(shape)] != shape:
            raise InputDataError(f"volume shape {vol.shape} does not match the domain grid {shape}")
        if vol.ndim == len(shape):
            return vol[self.grid.mask]
        # volume by volume: NumPy's boolean index of the spatial axes alone is several
        # times faster than one over spatial axes with a trailing axis
        extra = vol.shape[len(shape):]
        flat = vol.reshape(shape + (-1,))
        out = np.empty((self.n_points, flat.shape[-1]), dtype=vol.dtype)
        for j in range(flat.shape[-1]):
            out[:, j] = flat[..., j][self.grid.mask]
        return out.reshape((self.n_points,) + extra)

    @property
    def connectivity(self) -> int:
        return self.grid.connectivity

    def _nearest_point_of_mask_voxels(self) -> np.ndarray:
        return np.arange(self.n_points)

    def to_mask_values(self, values) -> np.ndarray:
        values = np.asarray(values)
        if values.shape[0] != self.n_points:
            raise InputDataError(f"values have {values.shape[0]} rows, the domain has {self.n_points} points")
        return values
