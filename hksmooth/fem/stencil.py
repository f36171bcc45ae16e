"""Finite-difference operators on the voxel graph of a binary mask.

The stiffness ``C`` is the graph Laplacian ``D - W`` of the neighbour graph of
the mask's voxels, with edge weights ``V w_o`` (``V`` the voxel volume, ``w_o``
the finite-difference weight of the offset, ``1 / h_axis^2`` for face
neighbours) so that ``A^-1 C`` approximates ``-Laplace`` in physical units
(``A = V I``, the voxel volume on the diagonal):

* connectivity 6 (2D: 4): the second-order stencil, weight ``1 / h_axis^2``;
* connectivity 18 and 26 (2D: 8): face, edge and corner neighbours with
  weights satisfying the consistency condition
  ``sum_o w_o o o^T = 2 I`` (sum over all offsets ``o`` of the stencil), so the
  stencil is still a second-order approximation of the Laplacian in the
  interior.  For isotropic voxels the weights are the classical isotropic
  stencils (2D: 2/3 and 1/6; 3D-18: 1/3 and 1/6; 3D-26: 14/30, 3/30, 1/30, all
  over ``h^2``).  For strongly anisotropic voxels the off-axis weights are
  scaled down just enough that every face weight keeps at least a quarter of
  its 6-neighbour value: all weights stay positive (maximum principle) and
  face neighbours stay connected.

Boundary conditions:

* Neumann: no flux through the outer faces of the mask's voxels.  Face edges
  that leave the mask are dropped.  An edge or corner edge ``p -> p + o``
  that leaves the mask is reflected back into it (the ghost value mirrors
  the value across the wall): the components of ``o`` along every axis whose
  face neighbour ``p + o_i e_i`` is outside are set to 0, and the edge joins
  ``p`` to ``r = p + o'`` with half its weight (the energy
  ``1/2 w (u_p - u_r)^2`` of the ghost edge, so the stiffness stays
  symmetric).  Dropping those edges instead makes 8/18/26-connected Neumann
  graphs first-order accurate; reflecting them restores second order (see
  :func:`reflected_neumann_edges`).
* Dirichlet puts the boundary on the outer faces of the mask's voxels: the
  ghost value across every exterior edge is the mirror ``-u``, so each
  exterior edge of weight ``w`` adds ``2 w`` to the diagonal.  This is
  second-order accurate (the simpler "ghost = 0" rule moves the boundary half
  a voxel outwards and is first-order).

A diagonal conductivity ``D = diag(k)`` (``div(D grad u)`` instead of the
Laplacian, for anisotropic smoothing) is the isotropic stencil of the
spacing ``h_a / sqrt(k_a)`` (see :func:`voxel_stencil`); the boundary rules
above apply to its weights unchanged.

Everything is vectorised: the CSR matrix is written row by row directly from
shifted views of a padded index volume, without sorting.
"""

from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import DomainError

__all__ = [
    "VoxelStencil",
    "voxel_stencil",
    "assemble_voxel_stiffness",
    "reflected_neumann_edges",
    "label_cut_edges",
    "stencil_structure",
    "VoxelBlockLayout",
    "voxel_block_layout",
    "VALID_CONNECTIVITY",
]

logger = logging.getLogger(__name__)

#: largest share of the per-axis consistency budget given to off-axis
#: neighbours (isotropic stencils use 1/3, 2/3 and 16/30)
MAX_OFF_AXIS = 0.75

#: allowed connectivities per dimension
VALID_CONNECTIVITY = {2: (4, 8), 3: (6, 18, 26)}


@dataclass(frozen=True)
class VoxelStencil:
    """Half of a symmetric stencil: one offset of each ``+o / -o`` pair.

    Attributes
    ----------
    offsets : ndarray, shape (p, ndim)
        Integer voxel offsets (one of each antipodal pair).
    weights : ndarray, shape (p,)
        Edge weight of each offset, in 1 / length^2.
    """

    offsets: np.ndarray
    weights: np.ndarray

    @property
    def total_weight(self) -> float:
        """Sum of the weights of all offsets of the full stencil (both signs)."""
        return float(2.0 * self.weights.sum())


def _normalise_connectivity(ndim: int, connectivity: int) -> int:
    """Map 3D-style connectivity numbers to their 2D equivalents and validate."""
    if ndim == 2 and connectivity in (6, 18, 26):
        connectivity = {6: 4, 18: 8, 26: 8}[connectivity]
    if ndim not in VALID_CONNECTIVITY or connectivity not in VALID_CONNECTIVITY[ndim]:
        allowed = VALID_CONNECTIVITY.get(ndim, ())
        raise DomainError(
            f"connectivity {connectivity} is not valid for a {ndim}D mask; use one of {allowed}"
        )
    return connectivity


def voxel_stencil(spacing, connectivity: int, *, conductivity=None) -> VoxelStencil:
    """Consistent Laplacian stencil weights for a voxel grid.

    Parameters
    ----------
    spacing : sequence of float, length 2 or 3
        Voxel size along each axis (physical units).
    connectivity : int
        2D: 4 or 8; 3D: 6, 18 or 26 (6 in 2D means 4).
    conductivity : sequence of float, optional
        Diagonal conductivity ``D = diag(k_1, ..., k_d)`` (dimensionless,
        positive): the stencil approximates ``div(D grad u) = sum_a k_a
        d^2u/dx_a^2`` instead of the Laplacian (default: all ``k_a = 1``).

    Returns
    -------
    VoxelStencil

    Notes
    -----
    With ``y_a = x_a / sqrt(k_a)`` the operator ``sum_a k_a d^2/dx_a^2`` is
    the Laplacian in ``y``, and the grid is a grid of spacing
    ``h_a / sqrt(k_a)`` in ``y``.  The stencil with conductivity is
    therefore the isotropic-medium stencil of that spacing, offset by
    offset: it satisfies the consistency condition
    ``sum_o w_o o_a o_b h_a h_b = 2 k_a delta_ab`` (full stencil), so it is a
    second-order approximation of ``div(D grad u)`` for connectivity 6, 18
    and 26 alike, and its weights stay positive.  On the infinite lattice
    the heat kernel of ``du/dt = div(D grad u)`` has per-axis variance
    ``2 k_a t`` exactly (the second moment of any consistent stencil).
    """
    h = np.asarray(spacing, dtype=float)
    ndim = h.size
    if conductivity is not None:
        k = np.asarray(conductivity, dtype=float).ravel()
        if k.size != ndim or not np.all(np.isfinite(k)) or np.any(k <= 0):
            raise DomainError(f"conductivity must be {ndim} positive finite numbers, got {k.tolist()}")
        h = h / np.sqrt(k)
    connectivity = _normalise_connectivity(ndim, connectivity)
    h2 = h**2
    # half-stencil offsets: those whose first non-zero entry is positive
    offsets = []
    for o in itertools.product((-1, 0, 1), repeat=ndim):
        o = np.array(o)
        nz = np.flatnonzero(o)
        if nz.size == 0 or o[nz[0]] < 0:
            continue
        offsets.append(o)
    offsets = np.array(offsets)
    order = np.abs(offsets).sum(axis=1)  # 1 face, 2 edge, 3 corner
    max_order = {4: 1, 6: 1, 8: 2, 18: 2, 26: 3}[connectivity]
    offsets = offsets[order <= max_order]
    order = np.abs(offsets).sum(axis=1)

    # off-axis weights (isotropic values over the mean h^2 of the axes involved)
    if ndim == 2:
        edge_coef, corner_coef = 1.0 / 6.0, 0.0
    elif connectivity == 18:
        edge_coef, corner_coef = 1.0 / 6.0, 0.0
    else:
        edge_coef, corner_coef = 3.0 / 30.0, 1.0 / 30.0
    weights = np.zeros(len(offsets))
    for i, o in enumerate(offsets):
        axes = np.flatnonzero(o)
        if order[i] == 2:
            weights[i] = edge_coef / h2[axes].mean()
        elif order[i] == 3:
            weights[i] = corner_coef / h2[axes].mean()
    # face weights from the consistency condition sum_o w_o o_i^2 = 2 / (2 h_i^2)
    # per axis (half stencil: sum over half offsets of w o_i^2 h_i^2 = 1)
    off_axis = np.zeros(ndim)
    for i, o in enumerate(offsets):
        if order[i] > 1:
            off_axis += weights[i] * (o != 0) * h2
    # face weight a_i = (1 - off_axis_i) / h_i^2; keep a_i >= a quarter of the
    # 6-neighbour weight, so face neighbours always stay connected (a one-voxel
    # thick structure along the long axis must conduct heat, and components
    # must agree with scipy.ndimage.label at the same connectivity)
    if np.any(off_axis > MAX_OFF_AXIS):
        scale = MAX_OFF_AXIS / off_axis.max()
        weights[order > 1] *= scale
        off_axis *= scale
        logger.info(
            "anisotropic spacing %s (h / sqrt(conductivity)): off-axis stencil weights scaled by %.3f to keep "
            "face weights non-negative",
            tuple(h),
            scale,
        )
    for i, o in enumerate(offsets):
        if order[i] == 1:
            axis = int(np.flatnonzero(o)[0])
            weights[i] = (1.0 - off_axis[axis]) / h2[axis]
    return VoxelStencil(offsets=offsets, weights=weights)


def stencil_structure(stencil: VoxelStencil) -> np.ndarray:
    """Boolean ``3 x 3 (x 3)`` structuring element of the stencil's neighbours and centre.

    Every stencil weight is positive, so this is the voxel graph's
    connectivity (for ``scipy.ndimage.label`` and ``binary_erosion``).
    """
    ndim = stencil.offsets.shape[1]
    structure = np.zeros((3,) * ndim, dtype=bool)
    structure[(1,) * ndim] = True
    for o in stencil.offsets:
        structure[tuple(1 + o)] = True
        structure[tuple(1 - o)] = True
    return structure


def assemble_voxel_stiffness(mask: np.ndarray, stencil: VoxelStencil, *, cell_volume: float = 1.0, labels=None):
    """Stiffness matrix of the voxel graph of ``mask``.

    Parameters
    ----------
    mask : ndarray of bool, 2D or 3D
        The domain; unknowns are the ``True`` voxels in C order.
    stencil : VoxelStencil
        Offsets and weights (see :func:`voxel_stencil`).
    cell_volume : float
        Voxel volume ``V``.  The stiffness is ``V`` times the finite-difference
        Laplacian (edge weight ``V w_o``; for connectivity 6 that is face area
        over centre distance), so that with the mass ``A = V I`` the operator
        ``A^-1 C`` is the finite-difference ``-Laplace`` in physical units.
    labels : ndarray of int, shape of ``mask``, optional
        A label per voxel: only voxels of the same label are joined, so an
        edge between two labels counts as an edge that leaves the mask (in
        ``exterior`` too): every label is a domain of its own.

    Returns
    -------
    stiffness : scipy.sparse.csr_matrix, shape (n, n)
        Neumann stiffness (in-mask edges only), symmetric positive semi-definite.
    exterior : ndarray, shape (n,)
        Total weight of each voxel's stencil edges that leave the mask.  The
        mirror-ghost Dirichlet stiffness is ``stiffness + 2 diag(exterior)``.
    """
    t0 = time.perf_counter()
    mask = np.asarray(mask, dtype=bool)
    n = int(np.count_nonzero(mask))
    if n == 0:
        raise DomainError("the mask is empty: no voxel is inside the domain")
    pad = np.pad(mask, 1)
    itype = np.int64 if n >= 2**31 - 1 else np.int32
    index = np.full(pad.size, -1, dtype=itype)
    where = np.flatnonzero(pad)  # flat positions of the domain's voxels (C order)
    index[where] = np.arange(n, dtype=itype)
    strides = np.array([int(np.prod(pad.shape[i + 1 :])) for i in range(mask.ndim)])
    lab = None if labels is None else np.pad(np.asarray(labels), 1).ravel()
    own = None if lab is None else lab[where]

    # full stencil (both signs) plus the centre, sorted by flat offset so that
    # column indices come out sorted within every row
    full_w = cell_volume * np.concatenate([stencil.weights, stencil.weights])
    flat = np.concatenate([-stencil.offsets, stencil.offsets]) @ strides
    order = np.argsort(flat)
    full_w, flat = full_w[order], flat[order]
    n_left = int(np.sum(flat < 0))

    n_slots = len(flat) + 1
    columns = np.empty((n, n_slots), dtype=itype)
    weights = np.empty((n, n_slots))
    degree = np.zeros(n)
    slot = 0
    for j in range(len(flat)):
        if j == n_left:
            slot += 1  # diagonal slot
        nb = index[where + flat[j]]
        if lab is not None:  # another label's voxel is outside this voxel's domain
            nb[lab[where + flat[j]] != own] = -1
        columns[:, slot] = nb
        inside = nb >= 0
        weights[:, slot] = np.multiply(inside, -full_w[j])
        degree += np.multiply(inside, full_w[j])
        slot += 1
    columns[:, n_left] = np.arange(n, dtype=itype)
    total = cell_volume * stencil.total_weight
    exterior = total - degree
    exterior[exterior < 1e-12 * total] = 0.0
    weights[:, n_left] = degree
    valid = columns >= 0
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.count_nonzero(valid, axis=1), out=indptr[1:])
    keep = np.flatnonzero(valid.ravel())
    if indptr[-1] < 2**31 - 1:
        indptr = indptr.astype(np.int32)
    C = sp.csr_matrix(
        (weights.ravel()[keep], columns.ravel()[keep], indptr), shape=(n, n), copy=False
    )
    C.has_sorted_indices = True
    logger.debug("voxel stiffness assembled: %d voxels, %d nonzeros in %.3f s", n, C.nnz, time.perf_counter() - t0)
    return C, exterior


def reflected_neumann_edges(mask: np.ndarray, stencil: VoxelStencil, *, cell_volume: float = 1.0, labels=None):
    """Neumann ghost edges of the off-axis stencil neighbours, reflected into the mask.

    For every voxel ``p`` and off-axis offset ``o`` (edge or corner
    neighbour) with ``p + o`` outside the mask, the components of ``o`` along
    the axes whose face neighbour ``p + o_i e_i`` is outside are zeroed
    (mirror across those walls).  If the reflected neighbour ``r = p + o'``
    is a different voxel of the mask, the pair ``(p, r)`` gets weight
    ``V w_o / 2``; otherwise (the mirror is ``p`` itself, or a re-entrant
    corner leaves ``r`` outside) the edge carries no flux.

    Parameters
    ----------
    mask : ndarray of bool, 2D or 3D
    stencil : VoxelStencil
    cell_volume : float
    labels : ndarray of int, shape of ``mask``, optional
        A label per voxel: a voxel of another label is outside (walls
        between labels reflect like the mask's outer walls).

    Returns
    -------
    scipy.sparse.csr_matrix, shape (n, n)
        Symmetric, zero row sums, non-positive off-diagonal: a graph
        Laplacian to add to the Neumann stiffness.
    """
    mask = np.asarray(mask, dtype=bool)
    n = int(np.count_nonzero(mask))
    pad = np.pad(mask, 1)
    index = np.full(pad.shape, -1, dtype=np.int64)
    index[pad] = np.arange(n)
    where = np.nonzero(pad)
    coords = np.column_stack(where)
    # a voxel's own label (1 without labels; 0 outside the mask): any other label is outside
    lab = pad.astype(np.int8) if labels is None else np.where(pad, np.pad(np.asarray(labels), 1), 0)
    own = lab[where]
    rows, cols, vals = [], [], []
    for o, w in zip(stencil.offsets, stencil.weights):
        if np.count_nonzero(o) < 2 or w == 0:
            continue
        for sign in (1, -1):
            oo = sign * np.asarray(o)
            q = coords + oo
            out = lab[tuple(q.T)] != own
            if not out.any():
                continue
            p = coords[out]
            p_own = own[out]
            red = np.broadcast_to(oo, p.shape).copy()
            for axis in np.flatnonzero(oo):
                face = p.copy()
                face[:, axis] += oo[axis]
                wall = lab[tuple(face.T)] != p_own
                red[wall, axis] = 0
            r = p + red
            target = index[tuple(r.T)]
            ok = (lab[tuple(r.T)] == p_own) & np.any(red != 0, axis=1)
            src = index[tuple(p[ok].T)]
            rows.append(src)
            cols.append(target[ok])
            vals.append(np.full(int(ok.sum()), 0.5 * cell_volume * float(w)))
    if not rows:
        return sp.csr_matrix((n, n))
    r_, c_, v_ = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    W = sp.coo_matrix((v_, (r_, c_)), shape=(n, n)).tocsr()
    # a one-sided ghost edge adds 1/4 w (u_p - u_r)^2 to the energy 1/2 u'Cu, an
    # undirected edge of weight w/2; where r reflects back to p as well, the two
    # halves add up to the row-form weight w
    W = (W + W.T).tocsr()
    degree = np.asarray(W.sum(axis=1)).ravel()
    return (sp.diags(degree) - W).tocsr()


def label_cut_edges(labels: np.ndarray, stencil: VoxelStencil, *, cell_volume: float = 1.0):
    """Graph Laplacian of the stencil edges between voxels of two different nonzero labels.

    These are the edges a labelled domain cuts (see
    :func:`assemble_voxel_stiffness` with ``labels``): the stiffness of the
    labelled domain is that of the union of the labels minus this Laplacian
    (plus the mirror ghosts or reflected edges of the new walls).

    Parameters
    ----------
    labels : ndarray of int, 2D or 3D
        0 outside the domain; the unknowns are the nonzero voxels in C order.
    stencil : VoxelStencil
    cell_volume : float

    Returns
    -------
    scipy.sparse.csr_matrix, shape (n, n)
        Symmetric, zero row sums, weights ``V w_o`` on the cut edges.
    """
    lab = np.asarray(labels)
    mask = lab != 0
    n = int(np.count_nonzero(mask))
    index = np.full(lab.shape, -1, dtype=np.int64)
    index[mask] = np.arange(n)
    lab_p, index_p = np.pad(lab, 1), np.pad(index, 1, constant_values=-1)
    centre = (slice(1, -1),) * lab.ndim
    a_lab, a_idx = lab_p[centre], index_p[centre]
    rows, cols, vals = [], [], []
    for o, w in zip(stencil.offsets, stencil.weights):
        if w == 0:
            continue
        shifted = tuple(slice(1 + int(d), 1 + int(d) + size) for d, size in zip(o, lab.shape))
        b_lab = lab_p[shifted]
        cut = (a_lab != 0) & (b_lab != 0) & (a_lab != b_lab)
        rows.append(a_idx[cut])
        cols.append(index_p[shifted][cut])
        vals.append(np.full(int(cut.sum()), cell_volume * float(w)))
    r_, c_, v_ = (np.concatenate(x) if x else np.zeros(0) for x in (rows, cols, vals))
    W = sp.coo_matrix((v_, (r_.astype(np.int64), c_.astype(np.int64))), shape=(n, n)).tocsr()
    W = (W + W.T).tocsr()
    degree = np.asarray(W.sum(axis=1)).ravel()
    return (sp.diags(degree) - W).tocsr()


@dataclass(frozen=True, eq=False)
class VoxelBlockLayout:
    """Blocked storage of a mask for matrix-free stencil products.

    The last image axis (``z``, shifted by one so that index 0 is padding) is
    cut into blocks of ``block`` voxels; a block is stored if it contains a
    voxel of the mask, or if a mask voxel in the neighbouring block of the
    same line touches it.  Stored blocks are rows of a ``(n_blocks, block)``
    array in C order of ``(line, block)``, so the mask's voxels appear in
    their usual C order.  A stencil product is then

    * a shift of the flat array by one voxel for the pure ``z`` neighbours
      (the closure rule makes the shift across a row end read the next block
      of the same line whenever it matters), and
    * for the other offsets, grouped by their ``z`` component ``dz``, a
      product with a block-row adjacency matrix applied to all ``block``
      voxels of a row at once, followed by a shift by ``dz``.

    Attributes
    ----------
    block : int
        Voxels per block (``B``).
    n_blocks : int
        Stored blocks (``R``); the layout holds ``R * B`` values.
    n_points : int
        Voxels of the mask.
    positions : ndarray of int, shape (n_points,)
        Flat layout index of each mask voxel (mask voxels in C order).
    inside : ndarray of bool, shape (R * B,)
        Whether a layout slot is a voxel of the mask.
    z_weight : float
        Weight of the pure ``z`` offsets ``(0, ..., 0, +-1)`` (1 / length^2).
    row_adjacency : dict of int -> scipy.sparse.csr_matrix, shape (R, R)
        For each ``dz`` in ``{-1, 0, 1}`` present in the stencil, the weighted
        adjacency of stored blocks under the offsets ``(o_line, dz)`` with
        ``o_line != 0`` (weights in 1 / length^2, float64).
    """

    block: int
    n_blocks: int
    n_points: int
    positions: np.ndarray
    inside: np.ndarray
    z_weight: float
    row_adjacency: dict


def voxel_block_layout(mask: np.ndarray, stencil: VoxelStencil, *, block: int = 16) -> VoxelBlockLayout:
    """Build the :class:`VoxelBlockLayout` of a 2D or 3D mask for a stencil.

    Parameters
    ----------
    mask : ndarray of bool, 2D or 3D
    stencil : VoxelStencil
        Offsets (one of each antipodal pair) and weights, see :func:`voxel_stencil`.
    block : int
        Voxels per block along the last axis (16 measured fastest for
        brain masks at 1 mm).

    Returns
    -------
    VoxelBlockLayout
    """
    t0 = time.perf_counter()
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim not in (2, 3):
        raise DomainError(f"mask must be 2D or 3D, got shape {mask.shape}")
    n = int(np.count_nonzero(mask))
    if n == 0:
        raise DomainError("the mask is empty: no voxel is inside the domain")
    B = int(block)
    lines = mask.shape[:-1]
    nz = mask.shape[-1]
    nbz = -(-(nz + 2) // B)
    padded = np.zeros(lines + (nbz * B,), dtype=bool)
    padded[..., 1 : nz + 1] = mask
    blk = padded.reshape(lines + (nbz, B))
    if B % 8 == 0:  # a block is B / 8 words: OR them (NumPy's any over a short last axis is ~15x slower)
        words = padded.view(np.uint64).reshape(lines + (nbz, B // 8))
        acc = words[..., 0].copy()
        for w in range(1, B // 8):
            acc |= words[..., w]
        has = acc != 0
    else:
        has = blk.any(axis=-1)
    # closure: a block whose end voxel is in the mask keeps its z-neighbour block
    has[..., 1:] |= blk[..., :-1, B - 1]
    has[..., :-1] |= blk[..., 1:, 0]
    R = int(np.count_nonzero(has))
    itype = np.int32 if R < 2**31 - 1 else np.int64
    bid = np.full(has.shape, -1, dtype=itype)
    bid[has] = np.arange(R, dtype=itype)
    inside = blk[has].ravel()
    positions = np.flatnonzero(inside)
    if positions.size and positions[-1] < 2**31 - 1:
        positions = positions.astype(np.int32)
    k = len(lines)
    bidp = np.pad(bid, [(1, 1)] * k + [(0, 0)], constant_values=-1)
    z_weight = 0.0
    groups: dict = {}
    for o, w in zip(stencil.offsets, stencil.weights):
        if w == 0:
            continue
        for sign in (1, -1):
            oo = sign * np.asarray(o)
            o_line, dz = oo[:-1], int(oo[-1])
            if not np.any(o_line):
                z_weight = float(w)
                continue
            sl = tuple(slice(1 + int(d), 1 + int(d) + L) for d, L in zip(o_line, lines))
            groups.setdefault(dz, []).append((bidp[sl][has], float(w)))
    adjacency = {}
    for dz, items in sorted(groups.items()):
        cols = np.column_stack([c for c, _ in items])
        wts = np.broadcast_to(np.array([w for _, w in items]), cols.shape)
        valid = cols >= 0
        indptr = np.zeros(R + 1, dtype=np.int64)
        np.cumsum(np.count_nonzero(valid, axis=1), out=indptr[1:])
        if indptr[-1] < 2**31 - 1:
            indptr = indptr.astype(np.int32)
        A = sp.csr_matrix((wts[valid], cols[valid].astype(indptr.dtype), indptr), shape=(R, R), copy=False)
        adjacency[dz] = A
    inside.setflags(write=False)
    positions.setflags(write=False)
    logger.debug(
        "voxel block layout: %d voxels in %d blocks of %d (%.0f%% filled), %.3f s",
        n, R, B, 100.0 * n / max(R * B, 1), time.perf_counter() - t0,
    )
    return VoxelBlockLayout(
        block=B, n_blocks=R, n_points=n, positions=positions, inside=inside,
        z_weight=z_weight, row_adjacency=adjacency,
    )
