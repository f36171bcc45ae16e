"""Operators of the exact (Chebyshev) method: ``2 S~ = (4 / lambda_max) A^-1 C - 2 I``.

Each applies one step of the Chebyshev recurrence to a block of signals and
accumulates the weighted sums; the domain chooses which one it hands out
(:meth:`hksmooth.Domain.heat_operator`):

* :class:`VoxelStencilHeatOperator`: matrix-free on a block layout of a mask
  (lumped mass ``V I``).  The last image axis is cut into blocks of ``B``
  voxels; only blocks that touch the mask are stored.  Neighbours along the
  last axis are a shift of the flat array; neighbours along the other axes
  are whole rows, applied for all ``B`` voxels at once by a tiny
  block-adjacency matrix.  Measured on the 1 mm MNI152 brain mask (1.9
  million voxels, FWHM 6 mm, float32): 0.13 s per smoothing against 0.31 s
  with a float32 CSR product (``benchmarks/bench_volume.py``).  Where the
  C extension :mod:`hksmooth_native.cstencil` is built (``setup.py``, any C
  compiler; optional), a step is one fused pass over the memory instead of
  about ten NumPy passes, and several steps share one sweep (``step_sweep``: the
  step i runs i times a fixed number of block rows behind the first, in place,
  each visiting :data:`SWEEP_ROWS` rows at a time; rows of 16 voxels are summed in
  vector registers); on a 1.86M-voxel ellipsoid, float64, 4.4 ms per step (four
  per sweep) against 10.9 ms with one row per visit and scalar-loop rows (AMD
  EPYC, one thread).  The
  NumPy step is the fallback and the reference (``tests/test_cstencil.py``).
* :class:`CsrHeatOperator`: CSR products with ``M^-1/2 C M^-1/2`` for a
  diagonal (lumped) mass ``M``.
* :class:`ConsistentMassHeatOperator`: CSR products with ``C`` and an inner
  solve with the consistent mass ``A`` (Jacobi-preconditioned conjugate
  gradients, stopped by a rigorous bound on the solve's error in the
  ``A``-norm), so that the exact method smooths the same discrete heat
  equation as the spectral method with the consistent mass.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from ..errors import ConvergenceError, InputDataError
from ..fem.stencil import VoxelBlockLayout, voxel_block_layout

try:  # private, but stable for a decade; accumulate y += A x without a temporary
    from scipy.sparse import _sparsetools as _spt

    _csr_matvec = _spt.csr_matvec
    _csr_matvecs = _spt.csr_matvecs
except (ImportError, AttributeError):  # pragma: no cover - depends on scipy internals
    _csr_matvec = _csr_matvecs = None

try:  # the fused step in C (setup.py builds it when a compiler is there); NumPy otherwise
    from hksmooth_native import cstencil
except ImportError:  # pragma: no cover - depends on the build
    cstencil = None

try:  # the fused CSR steps and sweeps in C; scipy's product otherwise
    from hksmooth_native import ccheb
except ImportError:  # pragma: no cover - depends on the build
    ccheb = None


__all__ = [
    "VoxelStencilHeatOperator",
    "CsrHeatOperator",
    "ConsistentMassHeatOperator",
    "STENCIL_MAX_COLUMNS",
]

logger = logging.getLogger(__name__)

#: voxel domains, ``operator='auto'``: the stencil (one column at a time) for
#: fewer signals than this, CSR (all columns at once) for more.  Measured on
#: MNI152 masks: per column the stencil is 1.5-2x faster than CSR for one
#: signal, CSR about 2x faster per signal from 8-16 signals on (2 mm), but its
#: assembly costs as much as about ten stencil applications.
STENCIL_MAX_COLUMNS = 16
#: cache the fronts of one compiled sweep may keep busy (bytes): the steps per sweep
#: (2 to 4) are chosen so that they fit
SWEEP_CACHE_BYTES = 1 << 22
#: block rows a front of a compiled sweep does per visit: runs long enough for the
#: hardware prefetchers (one row per visit was 1.5x slower than single steps on an
#: AMD EPYC), short enough to stay in cache (32 to 512 measured alike there)
SWEEP_ROWS = 64
#: CSR operators of at least this many unknowns are put in reverse Cuthill-McKee order for the
#: compiled sweeps (below it every vector fits in cache anyway)
CSR_REORDER_MIN = 2048
#: most fused steps per compiled CSR sweep, and the rows a front does per visit: on the 163,842-vertex
#: surface (half-bandwidth 1,040) 1.05 ms per step with 16 steps of 1,024 rows, 1.11 ms with 8 of 256,
#: 1.85 ms one step at a time (scipy's product alone: 1.0-1.7 ms)
CSR_MAX_SWEEP = 16
CSR_SWEEP_ROWS = 1024
#: most bandwidths (sums) the compiled CSR kernel takes at once (the C code's MAX_ACCS)
CCHEB_MAX_SUMS = 16
#: target number of scalars per chunk of the voxel stencil (cache blocking)
_CHUNK_SCALARS = 1 << 17


class VoxelStencilHeatOperator:
    """``2 S~ = (4 / lambda) A^-1 C - 2 I`` of a voxel graph, matrix-free on a block layout."""

    kind = "voxel-stencil"
    #: relative local error per step besides rounding (none: no inner solve)
    local_error = 0.0
    #: columns per recurrence: the broadcast multi-column stencil was measured
    #: no faster per column than one column at a time (it is supported, though)
    max_batch_columns = 1

    def __init__(self, mask, stencil, bc: str, dtype, *, extra=None, use_compiled: bool = True, block: int = 16):
        """``extra``: a symmetric sparse matrix on the mask voxels (1 / length^2) added to the
        stencil's operator: the reflected ghost edges of off-axis stencils (Neumann), and the
        cuts between the labels of a labelled domain (both bcs).  The sum must keep the
        Gershgorin bounds used here: a graph Laplacian with non-negative weights (Neumann),
        diagonal plus in-domain weights equal to the full stencil's weight (Dirichlet).
        ``use_compiled``: the fused C step where it is built (``False``: the NumPy step,
        the reference it is tested against).  ``block``: voxels per block of the layout
        (:func:`~hksmooth.fem.stencil.voxel_block_layout`; 16, the default, runs the C step's
        vector rows, any other size its scalar rows, which compilers without GCC's vector
        extensions build for every size)."""
        self.dtype = np.dtype(dtype)
        self.bc = bc
        lay: VoxelBlockLayout = voxel_block_layout(mask, stencil, block=block)
        self.layout = lay
        self.n_points = lay.n_points
        dt = self.dtype
        self.B = lay.block
        self.R = lay.n_blocks
        self.E = lay.n_blocks * lay.block
        self.wz = lay.z_weight
        self.ref = lay.z_weight if lay.z_weight > 0 else 1.0
        self.groups = {}
        for dz, A in lay.row_adjacency.items():
            A = A.astype(dt)
            A.data /= dt.type(self.ref)
            self.groups[dz] = A
        self.terms = 2 * len(stencil.offsets) + 1
        inside = lay.inside  # (E,) bool
        degree, degree_range = self._in_mask_degree(lay, compiled=use_compiled)  # in-mask edge weights
        total = stencil.total_weight
        self._extra = None
        if bc == "dirichlet":  # mirror ghost: + 2 w per exterior edge, diag = 2 total - degree
            diag = np.subtract(2.0 * total, degree)
            diag *= inside
        else:
            diag = degree
        off = None  # row sums of the |off-diagonal| terms computed, with a correction
        if extra is not None and extra.nnz:
            extra = sp.csr_matrix(extra, dtype=np.float64)
            rdiag = np.zeros(self.E)
            rdiag[lay.positions] = extra.diagonal()
            diag = diag + rdiag
            W = -(extra - sp.diags(extra.diagonal())).tocsr()
            W.eliminate_zeros()
            wsum = np.zeros(self.E)
            wsum[lay.positions] = np.asarray(abs(W).sum(axis=1)).ravel()
            off = degree + wsum  # the stencil's terms and the correction's (rounding)
            # only the voxels the correction touches take part in it
            rows = np.flatnonzero(np.diff(W.indptr) > 0)
            cols = np.unique(W.indices)
            self._extra = (W[rows][:, cols].tocsr(), lay.positions[rows], lay.positions[cols])
            self.terms += int(np.diff(W.indptr).max(initial=0))
        if bc == "dirichlet":
            lam = 2.0 * total  # Gershgorin: diag + in-domain degree = 2 total on every row (extra keeps that)
        else:
            # Gershgorin: a graph Laplacian's off-diagonal sum is diag
            lam = 2.0 * (max(degree_range[1], 0.0) if degree_range is not None and self._extra is None
                         else float(diag.max(initial=0.0)))
        self.lambda_max = lam * (1.0 + 1e-9) if lam > 0 else 1.0
        al = 4.0 / self.lambda_max
        if self._extra is not None:
            W, rpos, cpos = self._extra
            Wd = W.astype(self.dtype)
            Wd.data *= self.dtype.type(-al)  # neighbours enter 2 S~ with the sign of -C_pq
            self._extra = (Wd, rpos, cpos)
        # row sums of |S~| (rounding bound), <= 1 since the weights are non-negative:
        # |h d - 1| + h o with h = al / 2, d the row's diagonal and o its off-diagonal
        # sum, both affine in the row's value v (Neumann: d = o = v, the degree with
        # the reflected edges; Dirichlet: d = 2 total - v, o = v for the degree v), so
        # the sum is convex in v and its maximum over the rows is at the extreme v
        h = 0.5 * al
        v = degree if bc == "dirichlet" else diag
        if degree_range is not None and (bc == "dirichlet" or self._extra is None):  # v is the degree
            v_lo, v_hi = degree_range
        else:
            v_lo = float(np.min(v, where=inside, initial=np.inf))
            v_hi = float(np.max(v, where=inside, initial=-np.inf))
        if off is not None:  # a correction: row by row (for reflected edges alone off = diag, as below)
            t = np.abs(h * diag - 1.0)
            t += h * off
            self.rho = float(np.max(t, where=inside, initial=0.0))
            del t
        elif v_lo <= v_hi:
            row = (lambda v: abs(h * (2.0 * total - v) - 1.0) + h * v) if bc == "dirichlet" else (
                lambda v: abs(h * v - 1.0) + h * v)
            self.rho = max(row(v_lo), row(v_hi))
        else:
            self.rho = 0.0
        # the diagonal of 2 S~: al d - 2 inside the mask, 0 in the padding slots
        dd = diag
        dd *= al
        dd -= 2.0
        dd *= inside
        self.dd = dd if dd.dtype == dt else dd.astype(dt)
        self.mw = np.multiply(inside, dt.type(-al * self.ref), dtype=dt)
        self.compiled = _compiled_groups(self.groups, self.B) if use_compiled else None
        # two steps per sweep over the memory (the compiled step, no reflected-edge correction,
        # which is applied after a whole step): the second front runs `lag` rows behind
        self.lag = _row_lag(self.compiled, self.R, dt) if self.compiled is not None and self._extra is None else None

    @property
    def implementation(self) -> str:
        """``'compiled'`` (the fused C step) or ``'numpy'``."""
        return "numpy" if self.compiled is None else "compiled"

    @staticmethod
    def _in_mask_degree(lay, compiled: bool = True):
        """Weighted count of each voxel's in-mask neighbours (float64, 0 outside), ``(E,)``, and
        its ``(min, max)`` over the mask's voxels (``None`` where not counted on the way)."""
        B, R = lay.block, lay.n_blocks
        E = R * B
        groups = _compiled_groups(lay.row_adjacency, B) if compiled else None
        if groups is not None:  # one pass over the indicator, no float temporaries
            Z = np.empty(E)
            lo, hi = cstencil.degree(np.ascontiguousarray(lay.inside), groups, float(lay.z_weight), B, R, Z)
            return Z, (lo, hi)
        X = np.zeros(E + 2 * B)
        X[B:-B] = lay.inside
        if lay.z_weight > 0:
            Z = np.empty(E)
            np.add(X[B - 1 : B - 1 + E], X[B + 1 : B + 1 + E], out=Z)
            Z *= lay.z_weight
        else:
            Z = np.zeros(E)
        P = None
        for dz, A in lay.row_adjacency.items():
            if dz == 0:  # no shift: accumulate straight into Z
                _rows_matvecs(A, 0, R, B, X[B:-B], Z)
                continue
            if P is None:
                P = np.zeros(E + 2 * B)
            else:
                P[B:-B] = 0.0
            _rows_matvecs(A, 0, R, B, X[B:-B], P[B:-B])
            Z += P[B + dz : B + dz + E]
        Z *= lay.inside
        return Z, None

    # -- state vectors: flat (R + 2) * B * m with one zero block-row of padding each side
    def new_state(self, m):
        return np.zeros((self.E + 2 * self.B) * m, dtype=self.dtype)

    def scatter(self, values, out):
        """Put (n, m) values into a state vector (zero outside the mask)."""
        m = values.shape[1]
        view = out[self.B * m : (self.B + self.R * self.B) * m].reshape(self.E, m)
        view[self.layout.positions] = values
        return out

    def gather(self, state, m, out):
        """Write the mask voxels of a state vector into ``out`` (n, m)."""
        flat = state[self.B * m : (self.B + self.R * self.B) * m]
        if m == 1 and out.flags.c_contiguous and out.dtype == flat.dtype:
            np.take(flat, self.layout.positions, out=out.reshape(-1))  # no temporary
            return
        out[...] = flat.reshape(self.E, m)[self.layout.positions]

    def make_chunks(self, m):
        rows = max(1, _CHUNK_SCALARS // (self.B * m))
        bounds = list(range(0, self.R, rows)) + [self.R]
        return list(zip(bounds[:-1], bounds[1:]))

    def initial_state(self, values):
        """``(state, owned)``: the values scattered into a new state vector."""
        return self.scatter(values, self.new_state(values.shape[1])), True

    def can_alias_output(self):
        return False

    def step(self, X, T, m, accs, coefs, *, k, out, bufs=None, chunks=None):
        """Chebyshev vector ``k`` into ``out``: ``2 S~ X - T`` (``k = 1``: ``S~ X``).

        ``X`` and ``T`` hold vectors ``k-1`` and ``k-2``; ``out`` may be ``T``.
        Also ``acc_i += coefs_i T_k``.
        """
        half = k == 1
        B, R = self.B, self.R
        Bm = B * m
        dt = self.dtype
        if self.compiled is not None and m == 1:
            cstencil.step(X, T, out, tuple(accs), tuple(float(c) for c in coefs), self.compiled, self.wz > 0,
                        self.dd, self.mw, half, B, R, dt == np.float32)
            self._reflected_step(X, m, accs, coefs, half, out)
            return
        if bufs is None:
            bufs = self.make_buffers(m)
        z_all, z2_all, p_all = bufs
        Xc = X[Bm : Bm + R * Bm]
        for r0, r1 in chunks or self.make_chunks(m):
            a = (r0 + 1) * Bm  # padded coordinates
            b = (r1 + 1) * Bm
            L = b - a
            z = z_all[:L]
            z2 = z2_all[:L]
            if self.wz > 0:
                np.add(X[a - m : b - m], X[a + m : b + m], out=z)
            else:
                z.fill(0)
            for dz, A in self.groups.items():
                if dz == 0:
                    _rows_matvecs(A, r0, r1, Bm, Xc, z)
                    continue
                p = p_all[: L + Bm]
                p.fill(0)
                if dz > 0:  # P on rows r0 .. r1 (one extra), shifted by +1 voxel
                    _rows_matvecs(A, r0, min(r1 + 1, R), Bm, Xc, p[: (min(r1 + 1, R) - r0) * Bm])
                    np.add(z, p[m : m + L], out=z)
                else:  # P on rows r0 - 1 .. r1 - 1, shifted by -1 voxel
                    lo = max(r0 - 1, 0)
                    off = (lo - (r0 - 1)) * Bm
                    _rows_matvecs(A, lo, r1, Bm, Xc, p[off : off + (r1 - lo) * Bm])
                    np.add(z, p[Bm - m : Bm - m + L], out=z)
            mw = self.mw[r0 * B : r1 * B]
            dd = self.dd[r0 * B : r1 * B]
            Xk = X[a:b]
            if m == 1:
                np.multiply(z, mw, out=z)
                np.multiply(Xk, dd, out=z2)
            else:
                z.reshape(-1, m)[...] *= mw[:, None]
                np.multiply(Xk.reshape(-1, m), dd[:, None], out=z2.reshape(-1, m))
            np.add(z, z2, out=z)
            Tk = out[a:b]
            if half:
                np.multiply(z, dt.type(0.5), out=Tk)
            else:
                np.subtract(z, T[a:b], out=Tk)
            for acc, c in zip(accs, coefs):
                np.multiply(Tk, dt.type(c), out=z2)
                ak = acc[a:b]
                np.add(ak, z2, out=ak)
        self._reflected_step(X, m, accs, coefs, half, out)

    @property
    def sweep_steps(self) -> int:
        """How many Chebyshev steps :meth:`step_sweep` does per sweep over the memory (0: none).

        The fronts run ``lag`` block rows apart, so a sweep keeps about
        ``steps * lag`` rows of each array in cache; the count is the most
        that keeps that under :data:`SWEEP_CACHE_BYTES` (at least 2, at most 4).
        """
        if self.lag is None or self.compiled is None:
            return 0
        row_bytes = self.B * self.dtype.itemsize * 5  # the two vectors, one sum, the two diagonals
        return int(min(4, max(2, SWEEP_CACHE_BYTES // max(1, self.lag * row_bytes))))

    def step_sweep(self, P, C, m, accs, coefs, *, first=None):
        """Chebyshev vectors ``k .. k + q - 1`` (``k >= 2``, ``q = len(coefs)``) in one sweep, in place.

        On entry ``P`` and ``C`` hold vectors ``k - 2`` and ``k - 1``; vector
        ``k + i`` replaces vector ``k + i - 2`` (in ``P`` for even ``i``, ``C`` for
        odd ``i``), and ``acc_j += coefs[i][j] T_{k+i}``.  The same arithmetic as
        ``q`` :meth:`step` calls, row by row.

        ``first`` (the coefficients of ``T_0``): the sweep starts the recurrence
        instead; ``P`` holds ``T_0``, vector ``1 + i`` goes into ``C`` for even
        ``i`` and ``P`` for odd ``i``, and the sums are set to
        ``first_j T_0 + sum_i coefs[i][j] T_{1+i}`` (they need no zeroing).
        """
        if self.sweep_steps < 2 or m != 1:
            raise ValueError("step_sweep needs the compiled step, one column and no correction")
        first = None if first is None else tuple(float(c) for c in first)
        cstencil.sweep(P, C, tuple(accs), tuple(tuple(float(c) for c in row) for row in coefs), self.compiled,
                       self.wz > 0, self.dd, self.mw, self.B, self.R, self.lag, self.dtype == np.float32, first,
                       SWEEP_ROWS)

    def _reflected_step(self, X, m, accs, coefs, half, out):
        dt, B, R = self.dtype, self.B, self.R
        Bm = B * m
        if self._extra is not None:
            # reflected ghost edges: - al W x on the rows they touch (W >= 0, stored as -al W)
            W, rpos, cpos = self._extra
            Xv = X[Bm : Bm + R * Bm].reshape(self.E, m)
            corr = W @ Xv[cpos]
            if half:
                corr *= dt.type(0.5)
            Ov = out[Bm : Bm + R * Bm].reshape(self.E, m)
            Ov[rpos] += corr
            for acc, c in zip(accs, coefs):
                Av = acc[Bm : Bm + R * Bm].reshape(self.E, m)
                Av[rpos] += dt.type(c) * corr

    def make_buffers(self, m):
        rows = max(1, _CHUNK_SCALARS // (self.B * m))
        L = rows * self.B * m
        return (np.empty(L, self.dtype), np.empty(L, self.dtype), np.empty(L + self.B * m, self.dtype))


def _compiled_groups(groups, B):
    """The block-row adjacencies as the C step takes them, or ``None`` where it cannot
    (not built, indices beyond int32, blocks over 512 voxels)."""
    if cstencil is None or B > 512 or len(groups) > 3:
        return None
    out = []
    for dz, A in sorted(groups.items()):
        if A.indptr[-1] >= 2**31 - 1 or A.shape[0] >= 2**31 - 1:
            return None
        out.append((int(dz), np.ascontiguousarray(A.indptr, dtype=np.int32),
                    np.ascontiguousarray(A.indices, dtype=np.int32), np.ascontiguousarray(A.data)))
    return tuple(out)


def _row_lag(compiled, R: int, dtype) -> int:
    """The largest distance in block rows between a row and one it reads (at least 1: the
    pure last-axis neighbours of a row's end voxels are in the next and previous rows),
    counted by the C code from the groups as it takes them (``compiled``)."""
    return int(cstencil.lag(compiled, R, np.dtype(dtype) == np.float32))


def _rows_matvecs(A, r0, r1, Bm, Xc, out, data=None):
    """``out += A[r0:r1] @ X`` for a CSR matrix ``A`` and ``X`` of shape (n, Bm), flat.

    ``data`` replaces the values of ``A`` (same structure).  Uses scipy's
    accumulating kernels (no temporary) where available.
    """
    if r1 <= r0:
        return
    ip = A.indptr[r0 : r1 + 1]
    s, e = int(ip[0]), int(ip[-1])
    values = (A.data if data is None else data)[s:e]
    cols = A.indices[s:e]
    if _csr_matvecs is not None:
        if Bm == 1:
            _csr_matvec(r1 - r0, A.shape[1], ip - ip[0], cols, values, Xc, out)
        else:
            _csr_matvecs(r1 - r0, A.shape[1], Bm, ip - ip[0], cols, values, Xc, out)
    else:  # pragma: no cover - public fallback
        sub = sp.csr_matrix((values, cols, ip - ip[0]), shape=(r1 - r0, A.shape[1]))
        out += (sub @ Xc.reshape(A.shape[1], Bm)).ravel()



def _put_free(out, view, free, n_points):
    """``out`` (n_points, m) gets ``view`` at the free unknowns and 0 at eliminated points."""
    if len(free) == n_points:
        out[...] = view
    else:
        out[...] = 0
        out[free] = view


class CsrHeatOperator:
    """``2 S~ = (4 / lambda) M^-1/2 C M^-1/2 - 2 I`` on the free unknowns as a CSR matrix.

    Where the compiled kernel :mod:`hksmooth_native.ccheb` is built, the
    unknowns are put in reverse Cuthill-McKee order (a small bandwidth ``b``)
    and a single signal runs in sweeps of :attr:`sweep_steps` fused steps:
    step ``i`` of a sweep trails step ``i - 1`` by ``b + 1`` rows, so the
    matrix rows it reads are still in cache (:data:`SWEEP_CACHE_BYTES`).  The
    same arithmetic as single steps, row by row.  Elsewhere (several signals,
    no compiler) scipy's product, in the natural order.
    """

    kind = "csr"
    local_error = 0.0
    max_batch_columns = 1 << 30

    def __init__(self, ops, lambda_max: float, dtype, *, use_compiled: bool = True):
        self.dtype = np.dtype(dtype)
        self.bc = ops.bc
        self.free = ops.free
        self.n_points = ops.stiffness.shape[0]
        C, A = ops.reduced
        C = sp.csr_matrix(C, dtype=np.float64)
        C.sum_duplicates()
        mass = np.asarray(A.diagonal(), dtype=float)
        if mass.size and (np.any(mass <= 0) or not np.all(np.isfinite(mass))):
            raise InputDataError("the lumped mass has non-positive entries: the mesh is degenerate")
        n = C.shape[0]
        self.n_free = n
        # reverse Cuthill-McKee order for the compiled sweeps: state row k is free unknown perm[k]
        self.perm = None
        if use_compiled and ccheb is not None and n >= CSR_REORDER_MIN and C.nnz < 2**31 - 1:
            from scipy.sparse.csgraph import reverse_cuthill_mckee

            perm = np.asarray(reverse_cuthill_mckee(C, symmetric_mode=True), dtype=np.int64)
            C = C[perm][:, perm].tocsr()
            C.sort_indices()
            mass = mass[perm]
            self.perm = perm
        self.sqrt_mass = np.sqrt(mass)
        self.uniform = bool(mass.size) and bool(np.all(mass == mass[0]))
        counts = np.diff(C.indptr)
        rowid = np.repeat(np.arange(n, dtype=C.indices.dtype), counts)
        # S = M^-1/2 C M^-1/2, entry by entry
        if self.uniform:
            data = C.data * (1.0 / mass[0])
        else:
            inv = 1.0 / self.sqrt_mass
            data = C.data * inv[rowid]
            data *= inv[C.indices]
        absrow = np.zeros(n)
        rows = np.flatnonzero(counts)
        if rows.size:
            absrow[rows] = np.add.reduceat(np.abs(data), C.indptr[rows])
        diag = C.diagonal() / mass
        # the domain's bound (Gershgorin or tighter), never above Gershgorin
        lam = min(float(lambda_max), float(absrow.max()) if n else 0.0)
        self.lambda_max = lam * (1.0 + 1e-9) if lam > 0 else 1.0
        al = 4.0 / self.lambda_max
        self.rho = float(np.max(np.abs(0.5 * al * diag - 1.0) + 0.5 * al * (absrow - np.abs(diag)), initial=0.0))
        data *= al
        on_diag = np.flatnonzero(C.indices == rowid)
        if on_diag.size == n:  # every row stores its diagonal: shift it in place
            data[on_diag] -= 2.0
            Sh = sp.csr_matrix((data, C.indices, C.indptr), shape=(n, n))
        else:
            Sh = sp.csr_matrix((data, C.indices, C.indptr), shape=(n, n))
            Sh = (Sh - 2.0 * sp.identity(n, format="csr")).tocsr()
            Sh.sum_duplicates()
        idx = np.int32 if Sh.nnz < 2**31 - 1 and n < 2**31 - 1 else np.int64
        self.S_hat = sp.csr_matrix(
            (Sh.data.astype(self.dtype), Sh.indices.astype(idx, copy=False), Sh.indptr.astype(idx, copy=False)),
            shape=(n, n),
        )
        self._neg_data = -self.S_hat.data
        counts = np.diff(self.S_hat.indptr)
        self.terms = int(counts.max()) if counts.size else 1
        self.lag = None
        if self.perm is not None:
            Sh = self.S_hat
            self.lag = int(ccheb.bandwidth(Sh.indptr, Sh.indices)) + 1

    @property
    def implementation(self) -> str:
        """``'compiled'`` (the fused C steps, one signal) or ``'scipy'``."""
        return "scipy" if self.perm is None else "compiled"

    @property
    def sweep_steps(self) -> int:
        """Fused steps per sweep of one signal: as many as keep the ``q + 1`` windows of
        ``lag`` rows that a sweep touches (matrix rows and three vectors) under
        :data:`SWEEP_CACHE_BYTES`, 2 to :data:`CSR_MAX_SWEEP` (0: no compiled sweeps)."""
        if self.perm is None:
            return 0
        item = self.dtype.itemsize
        row_bytes = (self.S_hat.nnz / max(self.n_free, 1)) * (item + 4) + 4 * item
        fit = int(SWEEP_CACHE_BYTES // max(1.0, self.lag * row_bytes)) - 1
        return int(min(CSR_MAX_SWEEP, max(2, fit)))

    def new_state(self, m):
        return np.zeros(self.n_free * m, dtype=self.dtype)

    def _free_values(self, values):
        """The values at the free unknowns, in the state's order."""
        if len(self.free) == self.n_points:
            return values if self.perm is None else values[self.perm]
        return values[self.free if self.perm is None else self.free[self.perm]]

    def scatter(self, values, out):
        """Put ``M^1/2 f`` (free unknowns) of (n, m) values into a state vector."""
        m = values.shape[1]
        view = out.reshape(self.n_free, m)
        sub = self._free_values(values)
        if self.uniform:  # M = m0 I: the scaling cancels
            view[...] = sub
        else:
            np.multiply(sub, self.sqrt_mass[:, None], out=view, casting="unsafe")
        return out

    def gather(self, state, m, out):
        """Write ``M^-1/2`` times a state vector into ``out`` (n, m), zero at eliminated points."""
        view = state.reshape(self.n_free, m)
        if not self.uniform:
            view = view / self.sqrt_mass[:, None].astype(self.dtype)
        if self.perm is not None:
            natural = np.empty_like(view)
            natural[self.perm] = view
            view = natural
        _put_free(out, view, self.free, self.n_points)

    def make_chunks(self, m):
        rows = max(1, _CHUNK_SCALARS // (2 * m))
        bounds = list(range(0, self.n_free, rows)) + [self.n_free]
        return list(zip(bounds[:-1], bounds[1:]))

    def make_buffers(self, m):
        rows = max(1, _CHUNK_SCALARS // (2 * m))
        return (np.empty(rows * m, self.dtype),)

    def initial_state(self, values):
        """``(state, owned)``: the data itself when no scaling is needed (read, never written)."""
        if (self.uniform and self.perm is None and len(self.free) == self.n_points and values.dtype == self.dtype
                and values.flags.c_contiguous):
            return values.reshape(-1), False
        return self.scatter(values, self.new_state(values.shape[1])), True

    def can_alias_output(self):
        return self.uniform and self.perm is None and len(self.free) == self.n_points

    def _compiled(self, m, accs):
        return self.perm is not None and m == 1 and len(accs) <= CCHEB_MAX_SUMS

    def _sweep(self, P, C, accs, coefs, *, start, first=None):
        Sh = self.S_hat
        ccheb.sweep(Sh.indptr, Sh.indices, Sh.data, P, C, tuple(accs),
                    tuple(tuple(float(c) for c in row) for row in coefs), start,
                    None if first is None else tuple(float(c) for c in first),
                    self.lag, CSR_SWEEP_ROWS, self.dtype == np.float32)

    def step(self, X, T, m, accs, coefs, *, k, out, bufs=None, chunks=None):
        """Chebyshev vector ``k`` into ``out`` from vectors ``k-1`` (``X``) and ``k-2`` (``T``).

        Compiled (one signal): one fused pass, ``out = 2S~ X - T`` and
        ``acc_i += coefs_i T_k``.  Otherwise, to save a negation pass per step,
        the buffers hold ``s_k T_k`` with ``s_k = (-1)^(k // 2)``, so that
        ``B_k = e_k 2S~ B_{k-1} + B_{k-2}`` (``e_k = -1`` for even ``k``) is one
        accumulating product with the stored ``2S~`` or ``-2S~``;
        ``acc_i += coefs_i T_k`` uses the true sign.  ``out`` may be ``T`` (in place).
        """
        if self._compiled(m, accs):
            if k == 1:
                self._sweep(X, out, accs, (coefs,), start=True)
            else:
                if out is not T:
                    np.copyto(out, T)
                self._sweep(out, X, accs, (coefs,), start=False)
            return
        dt = self.dtype
        if bufs is None:
            bufs = self.make_buffers(m)
        (tmp_all,) = bufs
        Sh = self.S_hat
        data = Sh.data if (k == 1 or k % 2 == 1) else self._neg_data
        sign = -1.0 if (k // 2) % 2 else 1.0
        for r0, r1 in chunks or self.make_chunks(m):
            a, b = r0 * m, r1 * m
            Ok = out[a:b]
            if k == 1:
                Ok.fill(0)
            elif out is not T:
                np.copyto(Ok, T[a:b])
            _rows_matvecs(Sh, r0, r1, m, X, Ok, data=data)
            if k == 1:
                np.multiply(Ok, dt.type(0.5), out=Ok)
            tmp = tmp_all[: b - a]
            for acc, c in zip(accs, coefs):
                np.multiply(Ok, dt.type(sign * c), out=tmp)
                ak = acc[a:b]
                np.add(ak, tmp, out=ak)

    def step_sweep(self, P, C, m, accs, coefs, *, first=None):
        """Chebyshev vectors ``k .. k + q - 1`` in one sweep, in place (the interface of
        :meth:`VoxelStencilHeatOperator.step_sweep`, compiled only)."""
        if not self._compiled(m, accs) or len(coefs) > CSR_MAX_SWEEP:
            raise ValueError("step_sweep needs the compiled kernel, one column, at most "
                             f"{CCHEB_MAX_SUMS} sums and {CSR_MAX_SWEEP} steps")
        self._sweep(P, C, accs, coefs, start=first is not None, first=first)


class ConsistentMassHeatOperator:
    """``2 S~ = (4 / lambda_max) A^-1 C - 2 I`` with a consistent (non-diagonal) mass ``A``.

    ``A^-1 C`` is self-adjoint in the ``A`` inner product with spectrum in
    ``[0, lambda_max]``, so the Chebyshev bound holds in the ``A``-norm.
    Every step needs ``A^-1 (C x)``: Jacobi-preconditioned conjugate
    gradients in float64, per column, stopped when the true residual ``r``
    satisfies ``sqrt(r' D^-1 r / c0) <= eps sqrt(b' D^-1 b / c1)`` (``D`` the
    lumped mass, ``c0 D <= A <= c1 D``).  A sparse Cholesky factor of ``A``
    (cholespy) is tried first, refined against the same residual test (one
    or two solves per step instead of about 20-25 CG iterations); CG is the
    fallback.  That guarantees
    ``||x - A^-1 b||_A <= eps ||A^-1 b||_A``, so a step's local error is at
    most ``4 eps ||x_k||_A`` (:attr:`local_error`), which the error bound of
    the recurrence propagates like rounding.  For P1 masses
    ``c1 / c0 = d + 2`` (4 for triangles, 5 for tets): CG converges by a
    factor of at least 3 (2.6) per iteration.

    Parameters
    ----------
    ops : hksmooth.domains.Operators
        Consistent-mass operators (``ops.lumped`` false).
    lambda_max : float
        Upper bound on the spectrum of ``A^-1 C`` (1 / length^2).
    dtype : numpy dtype
        Arithmetic of the recurrence (the mass solves are float64).
    mass_bounds : (float, float)
        ``(c0, c1)`` with ``c0 D <= A <= c1 D``.
    lumped_masses : ndarray, shape (n_points,)
        ``D`` (row sums of the consistent mass).
    """

    kind = "csr-consistent"
    max_batch_columns = 1 << 30
    #: CG iterations per solve before giving up (the bound needs far fewer)
    MAX_ITERATIONS = 200

    def __init__(self, ops, lambda_max: float, dtype, *, mass_bounds, lumped_masses):
        self.dtype = np.dtype(dtype)
        self.bc = ops.bc
        self.free = ops.free
        self.n_points = ops.stiffness.shape[0]
        C, A = ops.reduced
        self.C = sp.csr_matrix(C, dtype=np.float64)
        self.A = sp.csr_matrix(A, dtype=np.float64)
        self.n_free = self.C.shape[0]
        d = np.asarray(lumped_masses, dtype=float)[self.free]
        if d.size and (np.any(d <= 0) or not np.all(np.isfinite(d))):
            raise InputDataError("the lumped mass has non-positive entries: the mesh is degenerate")
        self.d_inv = 1.0 / d
        self.c0, self.c1 = (float(c) for c in mass_bounds)
        self.lambda_max = float(lambda_max) if lambda_max > 0 else 1.0
        counts = np.diff(self.C.indptr)
        self.terms = int(counts.max()) if counts.size else 1
        # row sums of |S~| in the D-norm picture, widened by the mass's spread
        self.rho = self.c1 / self.c0
        self.eps = 1e-12
        self.local_error = 4.0 * self.eps
        self.cg_iterations = 0
        self.solves = 0
        self.refinements = 0
        self._factorize()

    def _factorize(self):
        self._factor = None
        try:
            from .factor import factorize

            self._factor, _ = factorize(self.A, "cholespy")
        except (ImportError, RuntimeError, MemoryError, ValueError) as exc:  # pragma: no cover - no cholespy
            logger.info("no sparse Cholesky of the mass (%s): conjugate gradients for the mass solves", exc)

    def __getstate__(self):
        """Pickled without the Cholesky factor (a compiled object): a cohort sends this operator to its workers."""
        return {k: v for k, v in self.__dict__.items() if k != "_factor"}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._factorize()  # each worker factorises the mass once, when the operator arrives

    def set_inner_tolerance(self, eps: float):
        """Relative ``A``-norm accuracy of every mass solve (the local error is ``4 eps``)."""
        self.eps = float(min(max(eps, 1e-15), 1e-2))
        self.local_error = 4.0 * self.eps

    def solve_mass(self, B):
        """``A^-1 B`` for ``B`` of shape (n_free, m), to relative A-norm accuracy :attr:`eps`."""
        B = np.asarray(B, dtype=np.float64)
        dinv = self.d_inv[:, None]
        target = (self.eps**2) * (self.c0 / self.c1) * np.einsum("ij,ij->j", B * dinv, B)
        if self._factor is not None:
            X = self._factor(B)
            for _ in range(3):  # iterative refinement, checked by the rigorous residual test
                R = B - self.A @ X
                if np.all(np.einsum("ij,ij->j", R, R * dinv) <= target):
                    self.solves += 1
                    return X
                X += self._factor(R)
                self.refinements += 1
            logger.debug("Cholesky refinement of the mass solve stalled; finishing with conjugate gradients")
        else:
            X = B * dinv
        R = B - self.A @ X
        Z = R * dinv
        rz = np.einsum("ij,ij->j", R, Z)
        P = Z.copy()
        for it in range(self.MAX_ITERATIONS + 1):
            if np.all(rz <= target):
                # the recursive residual says converged: check the true one
                R_true = B - self.A @ X
                rz_true = np.einsum("ij,ij->j", R_true, R_true * dinv)
                if np.all(rz_true <= target):
                    break
                R = R_true
                Z = R * dinv
                rz = rz_true
                P = Z.copy()
            if it == self.MAX_ITERATIONS:
                raise ConvergenceError(
                    f"the consistent-mass solve did not reach {self.eps:.2g} in {self.MAX_ITERATIONS} "
                    "CG iterations (is the mass matrix positive definite?)"
                )
            Q = self.A @ P
            pq = np.einsum("ij,ij->j", P, Q)
            alpha = np.divide(rz, pq, out=np.zeros_like(rz), where=pq > 0)
            X += P * alpha
            R -= Q * alpha
            Z = R * dinv
            rz_new = np.einsum("ij,ij->j", R, Z)
            beta = np.divide(rz_new, rz, out=np.zeros_like(rz), where=rz > 0)
            P = Z + P * beta
            rz = rz_new
            self.cg_iterations += 1
        self.solves += 1
        return X

    def new_state(self, m):
        return np.zeros(self.n_free * m, dtype=self.dtype)

    def scatter(self, values, out):
        m = values.shape[1]
        view = out.reshape(self.n_free, m)
        view[...] = values if len(self.free) == self.n_points else values[self.free]
        return out

    def gather(self, state, m, out):
        view = state.reshape(self.n_free, m)
        _put_free(out, view, self.free, self.n_points)

    def make_chunks(self, m):
        return [(0, self.n_free)]

    def make_buffers(self, m):
        return ()

    def initial_state(self, values):
        return self.scatter(values, self.new_state(values.shape[1])), True

    def can_alias_output(self):
        return False

    def step(self, X, T, m, accs, coefs, *, k, out, bufs=None, chunks=None):
        """Chebyshev vector ``k`` into ``out``: ``2 S~ X - T`` (``k = 1``: ``S~ X``); ``acc_i += coefs_i T_k``."""
        n = self.n_free
        Xv = X.reshape(n, m)
        Y = self.solve_mass(self.C @ Xv.astype(np.float64, copy=False))  # A^-1 C X
        al = 4.0 / self.lambda_max
        O = out.reshape(n, m)
        if k == 1:
            np.copyto(O, 0.5 * al * Y - Xv, casting="same_kind")
        else:
            np.copyto(O, al * Y - 2.0 * Xv - T.reshape(n, m), casting="same_kind")
        for acc, c in zip(accs, coefs):
            acc += self.dtype.type(c) * out
