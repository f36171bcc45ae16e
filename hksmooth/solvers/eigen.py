"""Laplace-Beltrami eigenbases: ``C psi = lambda A psi``.

Eigenvalues are ascending and non-negative; eigenfunctions are
mass-orthonormal (``Psi.T @ A @ Psi = I``).  Small problems use dense
``eigh``; larger ones shift-invert Lanczos (``scipy.sparse.linalg.eigsh``)
around a *negative* shift ``-s`` so that ``C + s A`` is positive definite even
for the singular Neumann pencil, factorised once (:mod:`hksmooth.solvers.factor`:
a nested-dissection ``L D L^T`` for a volume, rslab's or PARDISO's, cholespy's
Cholesky for a surface, else SuperLU).  ARPACK's basis is refined by a Rayleigh-Ritz step
on the computed subspace, which makes it A-orthonormal to rounding and gives
eigenvalues to full accuracy; the block Krylov-Schur solver's Ritz vectors
are A-orthonormal already (to about 1e-13, measured) and take their
eigenvalues from their Rayleigh quotients.  Every basis carries the
backward-error residual of every pair.

A truncation never splits a cluster of (near-)repeated eigenvalues: ``k`` is
extended to the end of the cluster.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import re
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .._cpu import usable_cpus
from ..domains import Domain
from ..errors import ConvergenceError, InputDataError, MemoryBudgetError
from ..validation import check_bc, check_lumped, check_positive_int, check_sigma, check_sigmas, check_tol
from .factor import factorize, inertia_count, mkl_local_threads, resolve_backend
from .krylov import (BASIS_FACTOR, BASIS_FACTOR_3D, MassRows, block_fits, block_krylov_schur, converged_prefix,
                     gather_rows)

__all__ = [
    "Eigenbasis",
    "check_basis",
    "cluster_end",
    "ZERO_RTOL",
    "RESIDUAL_TOL",
    "compute_eigenbasis",
    "estimate_n_modes",
    "estimate_eigen_cost",
    "weyl_count",
    "weyl_eigenvalue",
    "default_memory_budget",
    "DENSE_MAX_POINTS",
    "SOLVERS",
    "BLOCK_MIN_MODES",
    "eigen_solve_is_dense",
    "cached_basis_exists",
    "SPECTRAL_MAX_FRACTION",
]

logger = logging.getLogger(__name__)

#: problems with at most this many unknowns are solved with dense ``eigh``
DENSE_MAX_POINTS = 1500
#: an automatic mode count above this fraction of the unknowns (on a domain too
#: large for the dense solver) is refused: it is a full eigen-decomposition in
#: disguise, while the exact method gives the same smoothing in seconds
SPECTRAL_MAX_FRACTION = 0.5
#: seconds per unit of the cost model of :func:`estimate_eigen_cost`, measured on
#: this project's 2-core machines (OPENBLAS_NUM_THREADS=1, MKL_NUM_THREADS=1): ARPACK
#: Lanczos ``n k^2`` (fsaverage5, 200 modes: 6.9 s), dense ``eigh`` ``n^3``, a 3D sparse
#: Cholesky ``n^2`` (cholespy: 151 s on 235,375 voxels), a surface's ``n log2 n``, about 3.5
#: solves per pair (ARPACK).  The block Krylov-Schur solver, re-measured on a 2-core AMD EPYC
#: (2026-12-18, with the compiled mass product and the Weyl shift): its orthogonalisation and
#: restarts ``n k^2`` (163,842 vertices, 200 modes: about 12.5 s; MNI152 2 mm, 100 modes: 9 s),
#: 4 solves per wanted pair (664 for 200, 504-520 for 100), one solve per column ``n^(4/3)``
#: in 3D (PARDISO, 235,375 voxels: 50 ms in blocks of 8) and ``n log2 n`` on surfaces
#: (cholespy: 7.5 ms at 163,842 vertices), PARDISO's 3D factorisation ``n^2`` (13 s) and
#: cholespy's on a surface (2.1 s at 163,842 vertices)
_COST_LANCZOS, _COST_DENSE, _COST_FACTOR_2D = 1.7e-8, 2e-9, 7.4e-7
_COST_BLOCK = 2.5e-9
_COST_SOLVE_2D, _SOLVES_PER_PAIR, _SOLVES_PER_PAIR_BLOCK = 2.6e-9, 3.5, 4.0
#: a 3D factorisation's ``n^2`` and one solve's ``n^(4/3)`` (a column, in blocks of 8) by backend, on the
#: 2 mm MNI152 mask (235,375 voxels): PARDISO 13 s and 50 ms (above); rslab PARDISO's constants, measured
#: in one process against it (ordering and factorisation 12.6 s of CPU against 12.4 s, an 8-column solve
#: 0.32 s against 0.45 s; 100 modes 44-49 s wall at a load of 1-3 on the shared 2-core machine, 62-89 s
#: at 4-5, 496-520 solves); cholespy 107-151 s and about 4 times PARDISO's solve; SuperLU not measured at
#: this size: taken as cholespy
_COST_3D = {"pardiso": (2.35e-10, 3.4e-9), "rslab": (2.35e-10, 3.4e-9), "cholespy": (2.7e-9, 1.36e-8),
            "superlu": (2.7e-9, 1.36e-8)}
#: default budget for the eigenfunction array, bytes (override with
#: the environment variable ``HKSMOOTH_MEMORY_BUDGET``, e.g. ``8G``)
DEFAULT_MEMORY_BUDGET = 4 * 1024**3
#: relative gap below which neighbouring eigenvalues form one cluster
CLUSTER_RTOL = 1e-8
#: eigenvalues below ``ZERO_RTOL`` times the domain's stiffness scale
#: (``mean C_ii / m_i``, independent of how many modes are kept) are zero
ZERO_RTOL = 1e-10
#: a pair whose backward error exceeds this is not an eigenpair (ConvergenceError)
RESIDUAL_TOL = 1e-8


def _parse_bytes(text: str) -> int:
    m = re.fullmatch(r"\s*([0-9.]+)\s*([kKmMgGtT]?)i?[bB]?\s*", text)
    if not m:
        raise InputDataError(f"cannot read a memory size from {text!r} (examples: 4G, 500M, 1e9)")
    scale = {"": 1, "k": 1024, "m": 1024**2, "g": 1024**3, "t": 1024**4}[m.group(2).lower()]
    return int(float(m.group(1)) * scale)


def default_memory_budget() -> int:
    """Bytes allowed for an eigenfunction array (``HKSMOOTH_MEMORY_BUDGET`` or 4 GiB)."""
    env = os.environ.get("HKSMOOTH_MEMORY_BUDGET")
    return _parse_bytes(env) if env else DEFAULT_MEMORY_BUDGET


@dataclass(frozen=True, eq=False)
class Eigenbasis:
    """A mass-orthonormal Laplace-Beltrami eigenbasis of a domain.

    Attributes
    ----------
    eigenvalues : ndarray, shape (k,)
        Ascending, ``>= 0``, in 1 / length^2.
    eigenfunctions : ndarray, shape (n_points, k)
        ``Psi`` with ``Psi.T @ mass @ Psi = I``; zero at eliminated Dirichlet
        vertices.
    mass : scipy.sparse matrix, shape (n_points, n_points)
        The mass matrix ``A`` used (consistent or lumped).
    bc : str
        ``'neumann'`` or ``'dirichlet'``.
    residuals : ndarray, shape (k,)
        Backward errors ``||C psi - lambda A psi|| / ((||C|| + |lambda| ||A||) ||psi||)``.
    lumped : bool
        Whether ``mass`` is the lumped diagonal.
    complete : bool
        True when the basis spans the whole discrete space (``k`` equals the
        number of unknowns): smoothing with it is then exact.
    domain : Domain or None
    inertia : int or None
        The number of eigenvalues of the pencil below the basis's cut-off
        (between the last kept and the first omitted computed eigenvalue),
        counted independently of the eigen-solver by an ``L D L^T`` inertia
        (:func:`hksmooth.solvers.factor.inertia_count`); it equals ``n_eigs``
        when no eigenvalue was missed, which the truncation bound
        ``exp(-sigma lambda_k)`` assumes.  ``None`` when not needed (dense
        solver, complete basis) or not computable.
    """

    eigenvalues: np.ndarray
    eigenfunctions: np.ndarray
    mass: sp.spmatrix
    bc: str
    residuals: np.ndarray
    lumped: bool = False
    complete: bool = False
    domain: Domain | None = field(default=None, repr=False)
    inertia: int | None = None

    @property
    def n_eigs(self) -> int:
        return int(self.eigenvalues.size)

    @property
    def n_points(self) -> int:
        return int(self.eigenfunctions.shape[0])

    def project(self, values) -> np.ndarray:
        """Mass-weighted Fourier coefficients ``Psi.T @ A @ f``.

        Parameters
        ----------
        values : array_like, shape (n_points,) or (n_points, m)

        Returns
        -------
        ndarray, shape (k,) or (k, m)
        """
        f = np.asarray(values, dtype=float)
        if f.shape[0] != self.n_points:
            raise InputDataError(f"values have {f.shape[0]} rows, the basis has {self.n_points} points")
        return self.eigenfunctions.T @ (self.mass @ f)

    def expand(self, coefficients) -> np.ndarray:
        """Values ``Psi @ c`` from coefficients of shape (k,) or (k, m)."""
        return self.eigenfunctions @ np.asarray(coefficients, dtype=float)

    def smooth(self, values, sigmas) -> np.ndarray:
        """Spectral heat-kernel smoothing ``Psi exp(-sigma Lambda) Psi.T A f`` for several sigmas.

        Parameters
        ----------
        values : ndarray, shape (n_points,) or (n_points, m)
            Validated values (float64).
        sigmas : ndarray, shape (s,)
            Validated bandwidths (length^2, ``>= 0``).

        Returns
        -------
        ndarray, shape (n_points, s) or (n_points, m, s)
        """
        coef = self.project(values)  # (k,) or (k, m)
        with np.errstate(over="ignore"):  # sigma lambda beyond the float range is inf: its weight is 0
            weights = np.exp(-np.outer(self.eigenvalues, sigmas))  # (k, s); underflows to 0, never overflows
        if coef.ndim == 1:
            return self.eigenfunctions @ (coef[:, None] * weights)
        return np.einsum("nk,kms->nms", self.eigenfunctions, coef[:, :, None] * weights[:, None, :], optimize=True)

    def truncation_error(self, sigma) -> np.ndarray:
        """Bound on the relative truncation error of :meth:`smooth`, ``exp(-sigma lambda_k)`` (0 if complete).

        In the mass norm: ``||K f - K_k f||_A <= exp(-sigma lambda_k) ||f||_A``
        when no eigenvalue below ``lambda_k`` is missing.
        """
        sigmas, _ = check_sigmas(sigma, allow_zero=True)
        if self.complete:
            return np.zeros_like(sigmas)
        with np.errstate(over="ignore"):  # sigma lambda_k beyond the float range: the weight is 0
            return np.exp(-sigmas * self.eigenvalues[-1])

    def truncate(self, n_eigs: int) -> "Eigenbasis":
        """The first ``n_eigs`` modes, extended to the end of a repeated-eigenvalue cluster."""
        k = cluster_end(self.eigenvalues, int(n_eigs))
        return Eigenbasis(
            eigenvalues=self.eigenvalues[:k],
            eigenfunctions=self.eigenfunctions[:, :k],
            mass=self.mass,
            bc=self.bc,
            residuals=self.residuals[:k],
            lumped=self.lumped,
            complete=self.complete and k == self.n_eigs,
            domain=self.domain,
        )


def check_basis(basis, *, min_modes: int = 0) -> Eigenbasis:
    """``basis`` if it is an :class:`Eigenbasis` with at least ``min_modes`` modes."""
    if not isinstance(basis, Eigenbasis):
        raise InputDataError(f"basis must be an Eigenbasis, got {type(basis).__name__}")
    if basis.n_eigs < min_modes:
        raise InputDataError("the eigenbasis has no modes" if min_modes == 1 else
                             f"the eigenbasis has {basis.n_eigs} modes, at least {min_modes} are needed")
    return basis


# ---------------------------------------------------------------- helpers
def cluster_end(eigenvalues, k: int, rtol: float = CLUSTER_RTOL) -> int:
    """Smallest ``k' >= k`` that does not split a cluster of eigenvalues."""
    lam = np.asarray(eigenvalues)
    if k >= lam.size:
        return int(lam.size)
    atol = rtol * max(float(np.abs(lam).max()), 1e-300)
    while k < lam.size and lam[k] - lam[k - 1] <= rtol * abs(lam[k]) + atol:
        k += 1
    return k


def weyl_count(measure: float, dim: int, eigenvalue: float) -> float:
    """Weyl's law: the number of eigenvalues below ``eigenvalue``.

    ``|Omega| lambda / (4 pi)`` in 2D, ``|Omega| lambda^(3/2) / (6 pi^2)`` in 3D.
    """
    if dim not in (2, 3):
        raise InputDataError(f"Weyl's law is implemented for dimension 2 and 3, not {dim}")
    # in logarithms: a huge cut-off (tiny sigma) gives inf, never an OverflowError
    if measure <= 0 or eigenvalue <= 0:
        return 0.0
    if dim == 2:
        log_n = math.log(measure) + math.log(eigenvalue) - math.log(4.0 * math.pi)
    else:
        log_n = math.log(measure) + 1.5 * math.log(eigenvalue) - math.log(6.0 * math.pi**2)
    return math.exp(log_n) if log_n < 700 else math.inf


def weyl_eigenvalue(measure: float, dim: int, count: float) -> float:
    """Weyl's law inverted: the eigenvalue below which about ``count`` eigenvalues lie (0 if none)."""
    if dim not in (2, 3):
        raise InputDataError(f"Weyl's law is implemented for dimension 2 and 3, not {dim}")
    if measure <= 0 or count <= 0:
        return 0.0
    if dim == 2:
        return 4.0 * math.pi * count / measure
    return (6.0 * math.pi**2 * count / measure) ** (2.0 / 3.0)


#: the shift-invert shift ``s`` (``C + s A`` is factorised) is at most this fraction of the
#: eigenvalue at the cut (Weyl's estimate), and at most ``_SHIFT_SCALE`` times the stiffness scale.
#: The block solver's convergence at the cut goes with ``(lambda_k+1 - lambda_k) / (lambda_k + s)``:
#: 163,842 vertices, 220 pairs, s / lambda_k = 1.3, 0.43, 0.13, 0.043, 0.013: 968, 768, 688, 664,
#: 656 solves (31.8, 25.7, 22.2, 22.2, 23.0 s); 2 mm MNI152 mask, 110 pairs, 0.094, 0.028, 0.0094:
#: 528, 512, 504 solves.  Not smaller: ``C + s A`` grows ill-conditioned as ``s`` goes to 0
_SHIFT_FRACTION, _SHIFT_SCALE, _SHIFT_LOW_MODES = 0.05, 1e-3, 1e-6


def _shift(domain, k, scale, low_modes):
    """The positive shift ``s`` of the shift-invert operator ``(C + s A)^-1 A`` for ``k`` pairs.

    ``low_modes`` (the eigenvalues nearest 0, component analysis): ``1e-6`` times
    the stiffness scale.  Otherwise :data:`_SHIFT_FRACTION` of Weyl's estimate of
    ``lambda_k``, at most ``1e-3`` times the stiffness scale (graph domains, which
    have no dimension for Weyl's law: that bound alone), and never below the
    low-mode shift.
    """
    floor = max(_SHIFT_LOW_MODES * scale, 1e-300)
    if low_modes:
        return floor
    shift = _SHIFT_SCALE * scale
    if domain.dim in (2, 3):
        lam_k = weyl_eigenvalue(domain.measure, domain.dim, k)
        if math.isfinite(lam_k) and lam_k > 0:
            shift = min(shift, _SHIFT_FRACTION * lam_k)
    return max(shift, floor)


def estimate_n_modes(domain: Domain, sigma: float, tol: float = 1e-6, *, pieces=None) -> int:
    """Modes needed so that the truncation weight ``exp(-sigma lambda_k) < tol``.

    Weyl's law for the cut-off ``lambda* = ln(1/tol) / sigma``, plus one mode per
    connected component and a 20% margin, capped at the number of points.
    Graph domains (no dimension) return the number of points.  ``pieces``
    replaces the domain's component count (``1`` gives a lower bound without
    searching the domain's components).
    """
    sigma = check_sigma(sigma)
    tol = check_tol(tol)
    if domain.dim is None:
        return domain.n_points
    cutoff = math.log(1.0 / tol) / sigma
    pieces = domain.n_components if pieces is None else int(pieces)
    k = 1.2 * weyl_count(domain.measure, domain.dim, cutoff) + pieces + 4
    if not k < domain.n_points:
        return domain.n_points
    return int(math.ceil(k))


def estimate_eigen_cost(n_unknowns: int, k: int, *, dense: bool, dim=None, solver: str = "auto",
                        factorization: str = "auto"):
    """Rough ``(seconds, bytes)`` of an eigen-solve, said before it starts.

    Dense: ``n^3`` (``eigh``); sparse: one factorisation (``n^2`` for a 3D
    volume, with a much smaller constant for the nested dissections of
    PARDISO and rslab than for cholespy's minimum degree: the backend
    ``factorization`` resolves to, :func:`~hksmooth.solvers.factor.resolve_backend`;
    ``n log n`` otherwise), about 3.5 solves per pair, and the Lanczos
    orthogonalisation ``n k^2`` (ARPACK or the block solver).  An order of
    magnitude, calibrated on this project's machines; bytes as
    :func:`memory_needed`.
    """
    n, k = float(n_unknowns), float(k)
    if dense:
        seconds = _COST_DENSE * n**3
    else:
        if dim == 3:
            factor_cost, solve_cost = _COST_3D[resolve_backend(factorization, dim)]
            factor = factor_cost * n * n
            solve = solve_cost * n ** (4.0 / 3.0)
        else:
            factor = _COST_FACTOR_2D * n * math.log2(max(n, 2.0))
            solve = _COST_SOLVE_2D * n * math.log2(max(n, 2.0))
        block = solver == "block" or (solver == "auto" and k >= BLOCK_MIN_MODES)
        per_pair = _SOLVES_PER_PAIR_BLOCK if block else _SOLVES_PER_PAIR
        seconds = factor + per_pair * k * solve + (_COST_BLOCK if block else _COST_LANCZOS) * n * k * k
    return seconds, memory_needed(int(n), int(k), dense_unknowns=int(n) if dense else 0)


def eigen_solve_is_dense(n_free: int, k: int) -> bool:
    """Whether :func:`compute_eigenbasis` (``dense=None``) uses the dense solver for ``k`` modes of ``n_free`` unknowns."""
    return n_free <= DENSE_MAX_POINTS or min(n_free, k + max(4, k // 10)) >= n_free - 1


#: an eigen-solve estimated longer than this is announced with a warning before it starts
LONG_SOLVE_SECONDS = 180.0


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{max(seconds, 0.1):.2g} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def memory_needed(n_points: int, k: int, *, dense_unknowns: int = 0) -> int:
    """Bytes an eigen-solve allocates: the eigenfunctions, plus dense ``C``, ``A`` and
    ``eigh``'s workspace (about three ``n x n`` arrays) for the dense solver."""
    return int(n_points) * int(k) * 8 + 3 * int(dense_unknowns) ** 2 * 8


def check_memory(n_points: int, k: int, budget: int, *, sigma=None, dense_unknowns: int = 0):
    """Refuse, before allocating, an eigen-solve that needs more than ``budget`` bytes."""
    need = memory_needed(n_points, k, dense_unknowns=dense_unknowns)
    if need > budget:
        what = f"sigma = {sigma:g} needs about {k} modes" if sigma is not None else f"{k} modes"
        dense = " with the dense solver (dense C, A and workspace included)" if dense_unknowns else ""
        raise MemoryBudgetError(
            f"{what} on {n_points} points{dense}: the eigen-solve would take "
            f"{need / 1024**3:.2f} GiB, above the memory budget of {budget / 1024**3:.2f} GiB. "
            "Use a larger sigma, fewer modes, a coarser mask, the exact method "
            "(method='exact'), or raise the budget (memory_budget=... or "
            "HKSMOOTH_MEMORY_BUDGET=8G)."
        )


#: columns per chunk of the Rayleigh-Ritz and residual products (bounds their workspace)
_COLUMN_CHUNK = 32


def _column_chunks(k):
    return [(c0, min(k, c0 + _COLUMN_CHUNK)) for c0 in range(0, k, _COLUMN_CHUNK)]


def _rayleigh_ritz(C, A, V):
    """A-orthonormal Ritz pairs of the pencil (C, A) on the span of ``V``.

    The products ``C V`` and ``A V`` are formed a few columns at a time and
    ``V`` is rotated in place (row chunks) when it owns its memory, so the
    workspace stays far below one more ``n x k`` array.
    """
    k = V.shape[1]
    Cs = np.empty((k, k))
    As = np.empty((k, k))
    for c0, c1 in _column_chunks(k):
        Vc = V[:, c0:c1]
        Cs[:, c0:c1] = V.T @ (C @ Vc)
        As[:, c0:c1] = V.T @ (A @ Vc)
    Cs = 0.5 * (Cs + Cs.T)
    As = 0.5 * (As + As.T)
    lam, Q = la.eigh(Cs, As)
    if not V.flags.writeable:
        return lam, V @ Q
    rows = max(1, (1 << 21) // max(k, 1))
    for r0 in range(0, V.shape[0], rows):
        V[r0:r0 + rows] = V[r0:r0 + rows] @ Q
    return lam, V


def _residuals(C, A, lam, V, normC, normA, *, quotients=False):
    """Backward errors ``||C v - lam A v|| / ((||C|| + |lam| ||A||) ||v||)`` of the pairs.

    ``quotients=True``: ``lam`` is replaced by the Rayleigh quotients
    ``v.C v / v.A v`` of the columns, formed from the same products (a chunk of
    columns at a time); returns ``(lam, residuals)``.
    """
    num = np.empty(V.shape[1])
    vnorm = np.empty(V.shape[1])
    if quotients:
        lam = np.empty(V.shape[1])
    times_C, times_A = MassRows(C), MassRows(A)
    for c0, c1 in _column_chunks(V.shape[1]):
        R = V[:, c0:c1].T  # the columns as rows: C-ordered where V is the block solver's transposed rows
        CR, AR = times_C(R), times_A(R)
        if quotients:
            lam[c0:c1] = np.einsum("ij,ij->i", R, CR) / np.einsum("ij,ij->i", R, AR)
        CR = CR - AR * lam[c0:c1, None]
        num[c0:c1] = np.linalg.norm(CR, axis=1)
        vnorm[c0:c1] = np.linalg.norm(R, axis=1)  # by chunks: norm(V) of the whole basis squares an n x k copy
    denom = (normC + np.abs(lam) * normA) * vnorm
    # denom is 0 only when C = 0 and lambda = 0, where R = 0 exactly
    res = np.divide(num, denom, out=np.zeros_like(num), where=denom > 0)
    return (lam, res) if quotients else res


def _fix_signs(V):
    """Deterministic signs: the entry of largest magnitude of each column is positive (in place when possible).

    The largest magnitude is found a few columns at a time: ``np.abs(V)`` of
    the whole basis would be one more ``n x k`` array at the solver's peak."""
    idx = np.empty(V.shape[1], dtype=np.intp)
    for c0, c1 in _column_chunks(V.shape[1]):
        idx[c0:c1] = np.argmax(np.abs(V[:, c0:c1]), axis=0)
    signs = np.sign(V[idx, np.arange(V.shape[1])])
    signs[signs == 0] = 1.0
    if V.flags.writeable:
        V *= signs
        return V
    return V * signs


def _solve_dense(C, A, k):
    Cd = C.toarray()
    Ad = A.toarray()
    lam, V = la.eigh(Cd, Ad, subset_by_index=(0, k - 1))
    return lam, V


#: sparse solvers of :func:`compute_eigenbasis`
SOLVERS = ("auto", "block", "lanczos")
#: ``solver='auto'``: the block Krylov-Schur solver from this many computed pairs on, ARPACK below
BLOCK_MIN_MODES = 48


def _solve_sparse(C, A, k, *, shift, backend, timings, solver="lanczos", lumped=False, ahead=None, dim=None,
                  enough=None):
    """``ahead``: an :class:`_InertiaAhead` that the block solver reports to; ``enough``: the block solver's
    early stop (see :func:`~hksmooth.solvers.krylov.block_krylov_schur`)."""
    n = C.shape[0]
    t0 = time.perf_counter()
    M = (C + shift * A).tocsr()
    solve, used = factorize(M, backend, dim=dim)
    del M  # the factor holds what it needs; C + s A is not alive during the iteration (memory peak)
    timings["factorisation"] = time.perf_counter() - t0
    logger.info("factorised C + %.3g A (%d unknowns) with %s in %.3f s", shift, n, used, timings["factorisation"])
    if solver == "block":
        t0 = time.perf_counter()
        parts = {}
        if ahead is not None:
            ahead.share_cores(used, getattr(solve, "analysis", None))
        try:
            # the block solver may stop before the pairs past the cut have converged once the cut is
            # placed (they then only served to speed up the wanted ones and to show the gap)
            lam, V, n_solves = block_krylov_schur(C, A, k, solve=solve, shift=shift, timings=parts,
                                                  a_diag=A.diagonal() if lumped else None, monitor=ahead,
                                                  basis_factor=_basis_factor(dim),
                                                  enough=enough)
        finally:
            if ahead is not None:
                ahead.release_cores()
        timings["eigensolve"] = time.perf_counter() - t0
        logger.info("block Krylov-Schur: %d pairs, %d solves (%s)", k, n_solves,
                    ", ".join(f"{key} {val:.2f} s" for key, val in parts.items()))
        return lam, V, used
    op = spla.LinearOperator((n, n), matvec=solve, matmat=solve, dtype=float)
    v0 = np.random.default_rng(0).standard_normal(n)
    t0 = time.perf_counter()
    try:
        # ncv = 1.5 k: measured 13% faster than scipy's 2k + 1 at k = 220
        # (12288 voxels) and no slower at k = 60; the eigenvalues agree to 3e-15
        ncv = min(n - 1, max(3 * k // 2 + 1, k + 32))
        lam, V = spla.eigsh(C, k=k, M=A, sigma=-shift, which="LM", OPinv=op, v0=v0, tol=0, ncv=ncv)
    except spla.ArpackNoConvergence as exc:  # pragma: no cover - rare
        raise ConvergenceError(f"eigsh did not converge for {k} modes: {exc}") from exc
    timings["eigensolve"] = time.perf_counter() - t0
    order = np.argsort(lam)
    return lam[order], V[:, order], used


def compute_eigenbasis(
    domain: Domain,
    n_eigs: int | None = None,
    *,
    bc: str = "neumann",
    lumped=None,
    sigma: float | None = None,
    tol: float = 1e-6,
    memory_budget: int | None = None,
    factorization: str = "auto",
    dense: bool | None = None,
    cache: bool = False,
    cache_dir=None,
    low_modes: bool = False,
    verify: bool = True,
    solver: str = "auto",
) -> Eigenbasis:
    """Compute the first eigenpairs of ``C psi = lambda A psi`` on a domain.

    Parameters
    ----------
    domain : Domain
    n_eigs : int, optional
        Number of modes (extended to the end of a repeated-eigenvalue
        cluster).  With ``None``, ``sigma`` must be given and the count is
        chosen so that ``exp(-sigma lambda_k) < tol`` (Weyl's law, confirmed
        from the computed eigenvalues).
    bc : {'neumann', 'dirichlet'}
    lumped : bool or None
        Mass: ``None`` the domain's default (consistent for meshes, the
        diagonal for voxels and graphs), ``True`` lumped, ``False`` consistent.
    sigma : float, optional
        Bandwidth (diffusion time, length^2) for the automatic mode count.
    tol : float
        Truncation weight for the automatic mode count.
    memory_budget : int, optional
        Bytes allowed for the solve (default :func:`default_memory_budget`):
        the eigenfunctions, and for the dense solver dense ``C``, ``A`` and
        its workspace.
    factorization : {'auto', 'pardiso', 'rslab', 'cholespy', 'superlu'}
        Sparse factorisation for shift-invert (``'auto'``: the first
        installed of :func:`~hksmooth.solvers.factor.auto_backends` for the
        domain's dimension: PARDISO, then rslab, for a volume; cholespy for
        a surface; see :mod:`hksmooth.solvers.factor`).
    dense : bool, optional
        Force (True) or forbid (False) the dense solver; default by size.
    cache : bool
        Read the basis from, and write it to, the on-disk cache
        (``cache_dir`` or :func:`hksmooth.io.cache.resolve_cache_dir`,
        subfolder ``eigen/``), keyed by a hash of the operators, the boundary
        condition and the request.  An entry read back is checked (shapes,
        dtypes, finiteness, mass-orthonormality); a bad one is discarded with
        a warning and recomputed.
    cache_dir : str or Path, optional
        Cache directory (implies nothing unless ``cache`` is true).
    low_modes : bool
        Tune the solver for the eigenvalues nearest 0 (connected-component
        analysis): shift-invert about ``-1e-6`` times the stiffness scale, so
        that the zero cluster is well separated from ``lambda_1``, and no
        cluster extension (exactly ``n_eigs`` modes).
    verify : bool
        After a sparse (Lanczos) solve, count the eigenvalues below the
        cut-off by an inertia (one more sparse factorisation) and raise
        :class:`ConvergenceError` if the solver missed any
        (:attr:`Eigenbasis.inertia`).
    solver : {'auto', 'block', 'lanczos'}
        Sparse eigen-solver: ``'block'``, thick-restart block Lanczos
        (:func:`hksmooth.solvers.krylov.block_krylov_schur`: multi-vector
        solves, BLAS-3 orthogonalisation, in-place restarts; several times
        faster than ARPACK for hundreds of modes), or ``'lanczos'``, ARPACK's
        shift-invert Lanczos (:func:`scipy.sparse.linalg.eigsh`, the
        reference).  ``'auto'``: block from :data:`BLOCK_MIN_MODES` computed
        pairs on, and ARPACK where the block solver does not converge (said
        at INFO level, ``-v``).  The block solver stops once the pairs up to
        the cut have converged and the value past it is placed: the pairs
        computed past a cut, which may fall inside a cluster of
        (near-)repeated eigenvalues, need not converge.  Both feed the same
        residual guard and inertia check;
        ARPACK's vectors get a Rayleigh-Ritz step first, the block solver's
        (A-orthonormal Ritz vectors already) their Rayleigh quotients.

    Returns
    -------
    Eigenbasis

    Raises
    ------
    ConvergenceError
        A computed pair's backward error exceeds :data:`RESIDUAL_TOL`, or the
        inertia count finds an eigenvalue the solver missed.
    MemoryBudgetError
        The solve would exceed the memory budget (checked before allocating).
    """
    # ---- check, then the operators (Dirichlet unknowns eliminated)
    bc, lumped, tol, sigma, n_eigs = _check_eigen_request(domain, n_eigs, bc=bc, lumped=lumped, sigma=sigma, tol=tol,
                                                          solver=solver)
    auto = n_eigs is None
    ops = domain.operators(bc, lumped=lumped)
    bc = ops.bc
    C, A = ops.reduced
    # ---- plan: the modes to compute (Weyl's estimate for sigma), within the memory budget
    sizes = _SolveSizes(C.shape[0], low_modes=low_modes, dense=dense)
    budget = default_memory_budget() if memory_budget is None else int(memory_budget)
    k = _planned_modes(domain, sizes, n_eigs, sigma=sigma, tol=tol, budget=budget, solver=solver,
                       factorization=factorization)
    entry = None
    if cache:
        entry = _basis_cache_entry(ops, C, A, n_eigs, sigma, tol, cache_dir, low_modes)
        hit = _read_cached_basis(entry, ops, domain, sizes.n_free)
        if hit is not None:
            return hit
    _log_solve_estimate(k, sizes, bc=bc, lumped=ops.lumped, dim=domain.dim, solver=solver,
                        factorization=factorization)
    # ---- solve: until the cut lies inside what was computed
    scale = domain.stiffness_scale
    shift = _shift(domain, sizes.solve_size(k), scale, low_modes)
    keep = functools.partial(_kept_modes, target=k, sigma=sigma if auto else None, tol=tol, scale=scale,
                             n_free=sizes.n_free, n_components=domain.n_components if auto else 1)
    ahead = None
    if verify and not low_modes and INERTIA_AHEAD and usable_cpus() >= 2:
        ahead = _InertiaAhead(C, A, shift, keep, dim=domain.dim)
    timings = {}
    norms = (float(abs(C).sum(axis=0).max()), float(abs(A).sum(axis=0).max()))
    lam, V, res, k_keep, backend = _solve_to_the_cut(
        C, A, k, sizes, keep_count=keep, shift=shift, factorization=factorization, solver=solver, lumped=ops.lumped,
        dim=domain.dim, ahead=ahead, norms=norms, timings=timings, n_points=domain.n_points, budget=budget,
        sigma=sigma if auto else None)
    # ---- the basis: the kept pairs checked (residuals, inertia), then written to the cache
    basis = _checked_basis(lam, V, res, k_keep, C=C, A=A, ops=ops, domain=domain, norms=norms, scale=scale,
                           backend=backend, verify=verify and not low_modes, ahead=ahead, timings=timings)
    if entry is not None:
        _write_cached_basis(entry, basis)
    return basis


def _check_eigen_request(domain, n_eigs, *, bc, lumped, sigma, tol, solver):
    """Check stage of :func:`compute_eigenbasis`: ``(bc, lumped, tol, sigma, n_eigs)`` checked.

    ``n_eigs=None`` needs ``sigma`` (the automatic mode count).
    """
    if not isinstance(domain, Domain):
        raise InputDataError(f"domain must be a hksmooth.Domain, got {type(domain).__name__}")
    bc = check_bc(bc)
    lumped = check_lumped(lumped)
    tol = check_tol(tol)
    if solver not in SOLVERS:
        raise InputDataError(f"solver must be one of {', '.join(map(repr, SOLVERS))}, got {solver!r}")
    if n_eigs is None:
        if sigma is None:
            raise InputDataError("give n_eigs, or sigma for an automatic mode count")
        sigma = check_sigma(sigma)
    else:
        n_eigs = check_positive_int(n_eigs, "n_eigs")
    return bc, lumped, tol, sigma, n_eigs


@dataclass(frozen=True)
class _SolveSizes:
    """How a request for ``k`` pairs of ``n_free`` unknowns is solved: how many pairs, and whether dense."""

    n_free: int
    low_modes: bool = False
    #: force (True) or forbid (False) the dense solver; None: by size
    dense: bool | None = None

    def solve_size(self, k: int) -> int:
        """Pairs computed for ``k`` kept: a tenth more (at least 4) to see past the cut (``k`` for low modes)."""
        return k if self.low_modes else min(self.n_free, k + max(4, k // 10))

    def dense_for(self, k: int) -> bool:
        """Whether ``k`` kept pairs are computed by dense ``eigh``: small problems, or nearly every pair."""
        if self.dense is not None:
            return self.dense
        return self.n_free <= DENSE_MAX_POINTS or self.solve_size(k) >= self.n_free - (2 if self.low_modes else 1)

    def dense_unknowns(self, k: int) -> int:
        """The unknowns of the dense matrices a solve of ``k`` pairs holds (memory), 0 for a sparse one."""
        return self.n_free if self.dense_for(k) else 0


def _planned_modes(domain, sizes: _SolveSizes, n_eigs, *, sigma, tol, budget, solver, factorization) -> int:
    """Plan stage: the pairs to compute first, ``n_eigs`` or (``n_eigs=None``) Weyl's estimate for ``sigma``.

    Refuses more pairs than unknowns, an automatic count above
    :data:`SPECTRAL_MAX_FRACTION` of the unknowns of a sparse problem (the
    exact method is the same smoothing without eigenvectors), and a solve
    beyond ``budget`` bytes (:func:`check_memory`).
    """
    n_free, n = sizes.n_free, domain.n_points
    auto = n_eigs is None
    if auto:
        k = min(n_free, estimate_n_modes(domain, sigma, tol))
        cutoff = math.log(1.0 / tol) / sigma
        logger.info("sigma = %g, tol = %g: Weyl's law estimates %d modes (lambda* = %.4g)", sigma, tol, k, cutoff)
    else:
        k = n_eigs
        if k > n_free:
            raise InputDataError(
                f"n_eigs = {k} exceeds the number of unknowns ({n_free}{' after Dirichlet elimination' if n_free < n else ''})"
            )
    if auto and n_free > DENSE_MAX_POINTS and k > SPECTRAL_MAX_FRACTION * n_free:
        seconds, _ = estimate_eigen_cost(n_free, k, dense=sizes.dense_for(k), dim=domain.dim, solver=solver,
                                         factorization=factorization)
        raise InputDataError(
            f"sigma = {sigma:g} needs about {k} of {n_free} modes (Weyl's law, tol {tol:g}): the spectral "
            f"method would compute nearly the whole spectrum (roughly {_duration(seconds)}); use the exact "
            "method (method='exact', --method exact: the same smoothing without eigenvectors) or a larger sigma"
        )
    check_memory(n, k, budget, sigma=sigma if auto else None, dense_unknowns=sizes.dense_unknowns(k))
    return k


def _log_solve_estimate(k, sizes: _SolveSizes, *, bc, lumped, dim, solver, factorization):
    """Say what the solve will cost (a warning past :data:`LONG_SOLVE_SECONDS`)."""
    n_free = sizes.n_free
    seconds, nbytes = estimate_eigen_cost(n_free, k, dense=sizes.dense_for(k), dim=dim, solver=solver,
                                          factorization=factorization)
    logger.info(
        "computing %d eigenpairs of %d unknowns (bc=%s, %s mass): about %s and %.2g GB...", k, n_free, bc,
        "lumped" if lumped else "consistent", _duration(seconds), nbytes / 1e9, extra={"progress": True},
    )
    if seconds > LONG_SOLVE_SECONDS:
        logger.warning(
            "the eigen-solve for %d modes of %d unknowns is estimated at %s; the exact method (method='exact', "
            "--method exact) smooths without eigenvectors", k, n_free, _duration(seconds),
        )


def _kept_modes(lam, *, target: int, sigma=None, tol: float = 1e-6, scale: float = 1.0, n_free=None,
               n_components: int = 1) -> int:
    """The modes kept of ascending computed eigenvalues ``lam``: ``target``, or with ``sigma`` its cut-off.

    ``target`` (at most ``lam.size``) extended to the end of its cluster
    (:func:`cluster_end`).  With ``sigma`` (the automatic mode count) and
    fewer than ``n_free`` modes: the modes up to the first nonzero
    eigenvalue with ``sigma lambda > ln(1 / tol)``, at least one per
    connected component, to the end of its cluster; ``lam.size`` where the
    cut-off was not reached (more modes are needed).  Eigenvalues within
    :data:`ZERO_RTOL` of the stiffness ``scale`` are zero.
    """
    k_keep = cluster_end(lam, min(target, lam.size))
    if sigma is not None and (n_free is None or k_keep < n_free):
        # a zero eigenvalue computed as 1e-17 is zero (as in the basis returned): with a huge sigma,
        # sigma * 1e-17 would pass the cut-off and the basis stop at the constants, bound exp(0) = 1
        zero = np.abs(lam) <= ZERO_RTOL * scale
        with np.errstate(over="ignore"):  # sigma lambda may overflow to inf: far above the cut-off
            above = np.flatnonzero(~zero & (sigma * np.maximum(lam, 0.0) > math.log(1.0 / tol)))
        if above.size:
            k_keep = cluster_end(lam, max(int(above[0]) + 1, n_components))
        else:
            k_keep = lam.size  # cut-off not reached: need more modes
    return k_keep


def _basis_factor(dim) -> float:
    """Basis columns per wanted pair of the block solver: :data:`BASIS_FACTOR_3D` for a volume."""
    return BASIS_FACTOR_3D if dim == 3 else BASIS_FACTOR


class _BlockStop:
    """The block solver's early stop (its ``enough``) on the way to a cut ``keep_count(lam)``.

    It may stop where the cut is placed by the Ritz values (the one past it
    loosely converged and well apart), every kept pair has converged, and
    the count in the second thread (``ahead``), where there is one, does
    not contradict it; or where the cut lies past the wanted pairs, which
    :attr:`extend` then holds (a larger solve is needed).
    """

    def __init__(self, keep_count, shift, ahead=None):
        self.keep_count, self.shift, self.ahead = keep_count, shift, ahead
        #: the cut found past the wanted pairs by the last solve, or None
        self.extend = None

    def __call__(self, lam, rel_res, n_conv, k_wanted) -> bool:
        k_cut, n_loose, apart = placed_cut(lam, rel_res, self.keep_count, self.shift)
        if k_cut >= n_loose:  # not placed by the values found so far
            if n_loose >= k_wanted:  # ... and past every wanted pair: a larger solve is needed
                self.extend = k_cut
                return True
            return False
        if k_cut > k_wanted:
            self.extend = k_cut
            return True
        if n_conv < k_cut or not apart:
            return False
        return self.ahead is None or self.ahead.confirms(k_cut, float(lam[k_cut - 1]), float(lam[k_cut]))


def _solve_to_the_cut(C, A, k, sizes: _SolveSizes, *, keep_count, shift, factorization, solver, lumped, dim, ahead,
                      norms, timings, n_points, budget, sigma=None):
    """Solve stage of :func:`compute_eigenbasis`: ``(lam, V, res, k_keep, backend)``.

    Computes ``sizes.solve_size(k)`` pairs (dense, block Krylov-Schur or
    ARPACK), and more (1.5 times as many, past the cut) while the cut
    ``keep_count(lam)`` falls at the end of what was computed.  ``res`` are
    the block solver's residuals (None after ARPACK or the dense solver,
    whose pairs had a Rayleigh-Ritz step); ``k_keep`` may exceed ``lam.size``
    where the block solver stopped on a cut past its pairs.
    """
    n_free = sizes.n_free
    stop = None if sizes.low_modes else _BlockStop(keep_count, shift, ahead)
    while True:
        k_solve = sizes.solve_size(k)
        use_dense = sizes.dense_for(k)
        if not use_dense and k_solve >= n_free - 1:
            # ARPACK finds at most n - 2 pairs, and one more than kept is needed
            # to see that a cluster is not cut: without this check the loop
            # below would extend k forever
            if k > n_free - 3:
                raise InputDataError(
                    f"the sparse solver (dense=False) computes at most {max(n_free - 3, 0)} modes "
                    f"of {n_free} unknowns, {k} were needed; use dense=True or dense=None"
                )
            k_solve = n_free - 2
        lam, V, res, backend = _solve_once(C, A, k_solve, dense=use_dense, shift=shift, factorization=factorization,
                                           solver=solver, lumped=lumped, dim=dim, ahead=ahead, stop=stop,
                                           norms=norms, timings=timings)
        if stop is None:  # low modes: exactly the pairs asked for
            return lam, V, res, lam.size, backend
        if stop.extend is not None:  # the block solver stopped: the cut lies past its wanted pairs
            k_keep = max(int(stop.extend), k_solve)
        else:
            k_keep = keep_count(lam)
            if k_keep < lam.size or lam.size >= n_free:
                return lam, V, res, k_keep, backend
        # a cluster (or the cut-off) reaches the end of what was computed
        k = min(n_free, max(k_keep + 1, int(math.ceil(1.5 * k))))
        check_memory(n_points, k, budget, sigma=sigma, dense_unknowns=sizes.dense_unknowns(k))
        logger.info("extending the eigen-solve to %d modes...", k, extra={"progress": True})


def _solve_once(C, A, k_solve, *, dense, shift, factorization, solver, lumped, dim, ahead=None, stop=None, norms,
                timings):
    """``k_solve`` pairs by one solver: ``(lam, V, res, backend)``, the values ascending.

    Dense ``eigh``; or sparse: the block solver (``solver='block'``, or
    ``'auto'`` from :data:`BLOCK_MIN_MODES` pairs where its basis fits),
    stopped early by ``stop`` (a :class:`_BlockStop`, whose ``extend`` is
    reset first), with ARPACK where the default block solver does not
    converge (said at INFO level), or ARPACK.  ARPACK's and eigh's pairs get
    a Rayleigh-Ritz step (``res`` None); the block solver's their Rayleigh
    quotients and residuals.
    """
    if stop is not None:
        stop.extend = None
    t0 = time.perf_counter()
    if dense:
        lam, V = _solve_dense(C, A, k_solve)
        timings["eigensolve"] = time.perf_counter() - t0
        lam, V = _rayleigh_ritz(C, A, V)
        return lam, V, None, "dense"
    kind = solver if solver != "auto" else ("block" if k_solve >= BLOCK_MIN_MODES else "lanczos")
    if kind == "block" and not block_fits(k_solve, C.shape[0], _basis_factor(dim)):
        kind = "lanczos"  # the block basis would not fit: ARPACK handles k close to n
    try:
        lam, V, backend = _solve_sparse(C, A, k_solve, shift=shift, backend=factorization, timings=timings,
                                        solver=kind, lumped=lumped, ahead=ahead, dim=dim, enough=stop)
    except ConvergenceError as exc:
        if kind != "block" or solver == "block":
            raise
        # the default solver failed: the reference solver, said under -v
        logger.info("%s; computing the %d pairs with the reference solver (ARPACK Lanczos) instead", exc, k_solve)
        kind = "lanczos"
        if stop is not None:
            stop.extend = None
        lam, V, backend = _solve_sparse(C, A, k_solve, shift=shift, backend=factorization, timings=timings,
                                        solver=kind, lumped=lumped, ahead=ahead, dim=dim)
    backend = f"{kind}/{backend}"
    if kind != "block":
        lam, V = _rayleigh_ritz(C, A, V)
        return lam, V, None, backend
    # Ritz vectors of an A-orthonormal Krylov basis rotated by an orthogonal matrix: A-orthonormal to
    # rounding already, and each Rayleigh quotient is exact to second order in the pair's residual; a
    # Rayleigh-Ritz step would add two n x k GEMMs and a rotation for nothing measurable (163,842
    # vertices, 220 pairs: 2.3 s of 34).  The quotients come with the residuals, from one set of products.
    lam, res = _residuals(C, A, None, V, *norms, quotients=True)
    if np.any(np.diff(lam) < 0):  # a swap at rounding level inside a cluster
        order = np.argsort(lam, kind="stable")
        gather_rows(V.T, order)
        lam, res = lam[order], res[order]
    return lam, V, res, backend


def _checked_basis(lam, V, res, k_keep, *, C, A, ops, domain, norms, scale, backend, verify, ahead, timings):
    """The :class:`Eigenbasis` of the first ``k_keep`` computed pairs, checked.

    Eigenvalues within :data:`ZERO_RTOL` of the stiffness ``scale`` become
    0, signs are fixed, every pair's backward error must be at most
    :data:`RESIDUAL_TOL`, and (``verify``, a sparse solve with a value past
    the cut) an inertia count must find ``k_keep`` eigenvalues below the
    cut (:func:`_check_inertia`); eliminated (Dirichlet) unknowns get zero
    rows.
    """
    k_keep = min(k_keep, lam.size)
    lam_next = float(lam[k_keep]) if k_keep < lam.size else None
    lam = lam[:k_keep]
    V = V[:, :k_keep]
    # zero to rounding: relative to the domain's stiffness scale, never to the
    # kept modes (with one mode kept that would compare lambda_0 with itself)
    lam = np.where(np.abs(lam) <= ZERO_RTOL * scale, 0.0, lam)
    if lam.min() < 0:
        logger.warning("negative eigenvalue %.3g: the stiffness matrix is not positive semi-definite", lam.min())
    V = _fix_signs(V)
    res = _residuals(C, A, lam, V, *norms) if res is None else res[:k_keep]
    if res.size and float(res.max()) > RESIDUAL_TOL:
        worst = int(np.argmax(res))
        raise ConvergenceError(
            f"eigenpair {worst} (lambda = {lam[worst]:.6g}) has backward error {res[worst]:.2e}, above "
            f"{RESIDUAL_TOL:g}: the {backend} solver did not converge; try dense=True, solver='lanczos' "
            "or another factorization"
        )
    inertia = None
    if backend != "dense" and verify and lam_next is not None:
        inertia = _check_inertia(C, A, lam, lam_next, k_keep, timings, ahead, dim=domain.dim)
    n, n_free = domain.n_points, C.shape[0]
    if n_free < n:
        full = np.zeros((n, V.shape[1]))
        full[ops.free] = V
        V = full
    logger.info(
        "eigenbasis: %d modes (%s, %s, bc=%s), lambda in [%.4g, %.4g], max residual %.2e, %s",
        k_keep, backend, "lumped" if ops.lumped else "consistent", ops.bc, lam[0], lam[-1], res.max(),
        ", ".join(f"{key} {val:.3f} s" for key, val in timings.items()),
    )
    V.setflags(write=False)
    lam.setflags(write=False)
    return Eigenbasis(eigenvalues=lam, eigenfunctions=V, mass=ops.free_mass, bc=ops.bc, residuals=res,
                      lumped=ops.lumped, complete=k_keep == n_free, domain=domain, inertia=inertia)


def _write_cached_basis(entry, basis):
    """Write stage: the basis into its cache entry ``(path, key)``."""
    from ..io.cache import write_entry

    path, key = entry
    if write_entry(path, key, "eigenbasis cache", compress=False, eigenvalues=basis.eigenvalues,
                   eigenfunctions=basis.eigenfunctions, residuals=basis.residuals, complete=np.array(basis.complete)):
        logger.info("eigenbasis written to the cache %s", path)


def cached_basis_exists(domain: Domain, n_eigs=None, *, bc="neumann", lumped=None, sigma=None, tol=1e-6,
                        cache_dir=None) -> bool:
    """Whether :func:`compute_eigenbasis` with ``cache=True`` and these arguments would find a cache entry."""
    ops = domain.operators(check_bc(bc), lumped=check_lumped(lumped))
    C, A = ops.reduced
    path, _ = _basis_cache_entry(ops, C, A, n_eigs, sigma, tol, cache_dir, False)
    return path.exists()


def _check_inertia(C, A, lam, lam_next, k_keep, timings, ahead=None, dim=None):
    """Count the eigenvalues below the cut-off; raise if the solver missed one.

    ``lam_next``: the first computed eigenvalue past the cut (the count is at
    the middle of the gap).  ``ahead``: an :class:`_InertiaAhead` whose count,
    started while the solver iterated, is used when its ``mu`` lies inside the
    final gap."""
    top = float(lam[-1])
    count = ahead.count(top, lam_next, timings) if ahead is not None else None
    if count is not None:
        mu = ahead.mu
    else:
        mu = 0.5 * (top + lam_next)
        t0 = time.perf_counter()
        try:
            count = inertia_count(C, A, mu, dim=dim)
        except (RuntimeError, MemoryError) as exc:  # mu numerically an eigenvalue, or no memory: say so
            logger.warning("could not count the eigenvalues below %.6g (%s); the basis is not verified", mu, exc)
            return None
        timings["inertia"] = time.perf_counter() - t0
    if count != k_keep:
        raise ConvergenceError(
            f"the eigen-solver found {k_keep} eigenvalues below {mu:.6g}, but the inertia of C - mu A counts "
            f"{count}: eigenvalues were missed; try dense=True or another factorization"
        )
    return count


#: count the inertia in a second thread while the block solver converges (where there are 2 or
#: more CPUs): PARDISO's L D L^T (a compiled call that releases the GIL) overlaps the iteration
INERTIA_AHEAD = True
#: Ritz values whose relative residual is below this are good enough to place the cut-off ``mu``
_AHEAD_RTOL = 1e-4


def placed_cut(lam, rel_res, keep_count, shift):
    """The cut of the loosely converged Ritz values (relative residual at most :data:`_AHEAD_RTOL`).

    Returns ``(k_cut, n_loose, apart)``: ``keep_count`` of the ``n_loose``
    leading loose values (``n_loose`` or more: not placed by them), and whether
    the cut and the value past it are loose and a hundred times their error
    bounds ``rel_res (lam + shift)`` apart, so that the gap between them is
    known (an inertia count in its middle verifies the cut).
    """
    n_loose = converged_prefix(rel_res <= _AHEAD_RTOL)
    k_cut = keep_count(lam[:n_loose])
    if not 0 < k_cut < n_loose:
        return k_cut, n_loose, False
    bound = rel_res[:n_loose] * np.abs(lam[:n_loose] + shift)
    gap = float(lam[k_cut]) - float(lam[k_cut - 1])
    return k_cut, n_loose, gap > 100.0 * (bound[k_cut - 1] + bound[k_cut])


class _InertiaAhead:
    """The inertia count of ``C - mu A``, started in a second thread once the cut-off is known.

    The block solver calls it (``monitor``) with its Ritz values and their
    relative residuals.  Once the pairs up to one past the cut are accurate
    to :data:`_AHEAD_RTOL` and the gap at the cut is a hundred times their
    error bounds, ``mu`` is put in the middle of that gap and the count
    starts, overlapping the rest of the iteration.  :meth:`count` returns it
    only where ``mu`` lies in the middle half of the *final* gap (the count
    then verifies exactly what the serial check would); otherwise ``None``
    and the caller counts again at the final midpoint.

    The cores are shared while the count runs: the count's PARDISO
    factorisation takes all but one of MKL's threads (one on 2 cores), and
    where the solver's factor is PARDISO's too, its solves take one
    (:meth:`share_cores`), instead of MKL's default (one per core) in each;
    the solver has them all again once the count has finished.  2 mm MNI152
    mask, 100 modes, 2 cores, MKL's default threads: 38.9 s against 42.4 s
    with the two threads each.
    """

    def __init__(self, C, A, shift, keep_count, dim=None):
        self._C, self._A, self._shift, self._keep_count = C, A, float(shift), keep_count
        self._dim = dim
        self.mu = None
        self._future = None
        self._pool = None
        self._split = False  # share MKL's threads between the count and the solver's PARDISO solves
        self._analysis = None  # the solver's factor's analysis (rslab), which the count reuses
        self._main_threads = None  # the solver thread's MKL setting before the count took a thread

    def share_cores(self, backend, analysis=None):
        """Called with the solver's factorisation backend (and its analysis, ``solve.analysis``, where it has
        one) before it iterates (in the solver's thread)."""
        self._split = backend == "pardiso"
        self._analysis = analysis

    def release_cores(self):
        """The solver's thread gets its MKL threads back (in the solver's thread; idempotent)."""
        if self._main_threads is not None:
            mkl_local_threads(self._main_threads)
            self._main_threads = None

    def __call__(self, lam, rel_res):
        if self._future is not None:
            if self._future.done():
                self.release_cores()
            return
        k_keep, _, apart = placed_cut(lam, rel_res, self._keep_count, self._shift)
        if not apart:
            return  # the cut, or the first value past it, has not converged yet, or they are not apart
        from concurrent.futures import ThreadPoolExecutor

        self.mu = 0.5 * (float(lam[k_keep - 1]) + float(lam[k_keep]))
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="hksmooth-inertia")
        self._future = self._pool.submit(inertia_count, self._C, self._A, self.mu,
                                         threads=max(1, usable_cpus() - 1), dim=self._dim, analysis=self._analysis)
        if self._split:
            self._main_threads = mkl_local_threads(1)
        logger.info("counting the eigenvalues below %.6g in a second thread while the solver converges", self.mu)

    def confirms(self, k_keep, top, nxt) -> bool:
        """Whether the block solver may stop with the cut ``k_keep`` in the gap ``(top, nxt)``, as far as the
        count is concerned: False while it runs, or where it finished inside the middle half of the gap with
        another count (a copy of a multiple eigenvalue is still missing: the solver goes on); True where it
        agrees, and where it cannot tell (not started, failed, ``mu`` outside the gap: the eigen-solve then
        counts again at the end, :func:`_check_inertia`)."""
        if self._future is None:
            return True
        if not self._future.done():
            return False
        if self._future.exception() is not None or not self._inside(top, nxt):
            return True
        return self._future.result() == k_keep

    def _inside(self, top, nxt) -> bool:
        """Whether ``mu`` lies in the middle half of the gap ``(top, nxt)``."""
        gap = nxt - top
        return bool(top + 0.25 * gap < self.mu < nxt - 0.25 * gap)

    def count(self, top, lam_next, timings):
        """The count, where ``mu`` is inside the final gap ``(top, lam_next)``; else ``None``."""
        if self._future is None:
            return None
        if not self._inside(top, lam_next):
            logger.info("the early cut-off %.6g is not inside the final gap (%.6g, %.6g); counting again",
                        self.mu, top, lam_next)
            self.close(wait=False)  # its count is of no use: not waited for
            return None
        t0 = time.perf_counter()
        try:
            count = self._future.result()
        except (RuntimeError, MemoryError) as exc:
            logger.info("the early inertia count failed (%s); counting again", exc)
            return None
        finally:
            self.close()
        timings["inertia_wait"] = time.perf_counter() - t0
        return count

    def close(self, wait=True):
        if self._pool is not None:
            self._pool.shutdown(wait=wait)
            self._pool = None

    def __del__(self):  # an error left the count running: let it finish on its own
        self.close(wait=False)


#: bump when the solver changes what a cached basis holds
BASIS_CACHE_FORMAT = 2


def _basis_cache_entry(ops, C, A, n_eigs, sigma, tol, cache_dir, low_modes):
    """``(path, key)`` of the cache entry for these operators and this request."""
    from .._version import __version__
    from ..io.cache import cache_path, content_key, resolve_cache_dir

    C = C.tocsr()
    A = A.tocsr()
    meta = {
        "format": BASIS_CACHE_FORMAT,
        "version": __version__,
        "bc": ops.bc,
        "lumped": bool(ops.lumped),
        "low_modes": bool(low_modes),
        "request": {"n_eigs": int(n_eigs)} if n_eigs is not None else {"sigma": float(sigma), "tol": float(tol)},
        "cluster_rtol": CLUSTER_RTOL,
    }
    key = content_key(meta, C.indptr, C.indices, C.data, A.indptr, A.indices, A.data, ops.free)
    return cache_path(resolve_cache_dir(cache_dir), "eigen", key), key


#: a cached basis whose sampled columns are further than this from A-orthonormal is discarded
CACHE_ORTHONORMALITY_TOL = 1e-8


def _read_cached_basis(entry, ops, domain, n_free):
    """The cached basis, validated; None (with a warning) if missing or bad."""
    from ..io.cache import read_entry

    path, key = entry
    z = read_entry(path, key, "eigenbasis cache")
    if z is None:
        return None
    problem = _cache_problem(z, domain.n_points, ops)
    if problem:
        logger.warning("ignoring eigenbasis cache file %s (%s); computing again", path, problem)
        return None
    lam, V, res = z["eigenvalues"], z["eigenfunctions"], z["residuals"]
    lam.setflags(write=False)
    V.setflags(write=False)
    logger.info("eigenbasis read from the cache %s: %d modes", path, lam.size)
    return Eigenbasis(
        eigenvalues=lam,
        eigenfunctions=V,
        mass=ops.free_mass,
        bc=ops.bc,
        residuals=res,
        lumped=ops.lumped,
        complete=bool(z["complete"]) and lam.size == n_free,
        domain=domain,
    )


def _cache_problem(z, n_points, ops) -> str:
    """What is wrong with a cache entry's arrays, or ``''``."""
    for name in ("eigenvalues", "eigenfunctions", "residuals", "complete"):
        if name not in z:
            return f"no {name!r} array"
    lam, V, res = z["eigenvalues"], z["eigenfunctions"], z["residuals"]
    for name, a in (("eigenvalues", lam), ("eigenfunctions", V), ("residuals", res)):
        if a.dtype != np.float64:
            return f"{name} are {a.dtype}, not float64"
    if lam.ndim != 1 or V.shape != (n_points, lam.size) or res.shape != lam.shape:
        return "wrong shapes"
    if not (np.all(np.isfinite(lam)) and np.all(np.isfinite(V)) and np.all(np.isfinite(res))):
        return "non-finite values"
    if lam.size and (np.any(np.diff(lam) < 0) or lam[0] < 0):
        return "eigenvalues not ascending and non-negative"
    if lam.size:
        cols = np.unique(np.linspace(0, lam.size - 1, min(lam.size, 8)).astype(int))
        W = V[:, cols]
        G = W.T @ (ops.free_mass @ W)
        if np.abs(G - np.eye(cols.size)).max() > CACHE_ORTHONORMALITY_TOL:
            return "eigenfunctions are not mass-orthonormal"
    return ""
