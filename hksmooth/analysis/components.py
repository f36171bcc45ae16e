"""Connected components of a domain from its heat kernel (Chung and Wang, Theorem 4.3).

Under Neumann conditions the constants of every connected piece are in the
kernel of the stiffness ``C``: the zero eigenvalue has one eigenfunction per
piece, and as ``sigma -> inf`` the heat kernel smoothing of any signal
converges, at rate ``exp(-lambda_1 sigma)``, to its mean over each piece.
:func:`find_components` counts and labels the pieces both ways

1. the multiplicity of the zero eigenvalue, from a few shift-invert
   eigenpairs near 0 (never the full spectrum), extended until the first
   clearly non-zero eigenvalue is found;
2. smoothing a generic signal (the coordinates plus two seeded random
   fields) at a very large ``sigma`` and grouping the points whose smoothed
   values coincide,

and cross-checks both against a graph search (``scipy.ndimage.label`` with
the same connectivity for a voxel mask, ``scipy.sparse.csgraph`` otherwise).
Any disagreement raises :class:`ComponentMismatchError`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..domains import Domain
from ..domains.base import canonical_labels
from ..errors import ConvergenceError, DomainError, HKSmoothError, InputDataError
from ..solvers.coarse import coarse_kernel
from ..solvers.eigen import ZERO_RTOL, compute_eigenbasis
from ..solvers.exact import heat_apply
from ..validation import check_sigma

__all__ = [
    "ComponentAnalysis",
    "ComponentMismatchError",
    "find_components",
    "mask_components",
    "reference_labels",
    "canonical_labels",
    "DEFAULT_LARGE_SIGMA",
    "COARSE_MIN_POINTS",
    "ZERO_MODE_METHODS",
]

logger = logging.getLogger(__name__)

#: the smallest bandwidth used for the large-sigma limit (length^2)
DEFAULT_LARGE_SIGMA = 1e4
#: ``exp(-sigma lambda_1)`` the automatic sigma aims at
_TARGET_DECAY = 1e-12
#: ``exp(-sigma lambda_1)`` above which a given sigma is refused
_MAX_DECAY = 1e-8
#: eigenvalues above ``NONZERO_RTOL * scale`` are clearly not zero
NONZERO_RTOL = 1e-8
#: relative tolerance for grouping the smoothed constants
_GROUP_RTOL = 1e-6
#: ``zero_modes='auto'`` counts the zero modes on a coarse Galerkin operator from this many points
#: on: a shift-invert solve needs a sparse factorisation, which fills in on large 3D masks (the 1 mm
#: MNI152 brain did not finish in 15 minutes at 7.7 GB; the coarse count takes seconds)
COARSE_MIN_POINTS = 100_000
ZERO_MODE_METHODS = ("auto", "shift-invert", "coarse")


class ComponentMismatchError(HKSmoothError):
    """The ways of counting the connected pieces of a domain disagree."""


@dataclass(frozen=True, eq=False)
class ComponentAnalysis:
    """Connected pieces of a domain, counted three ways.

    Attributes
    ----------
    n_components : int
        Number of pieces (all methods agree, or an error was raised).
    labels : ndarray of int, shape (n_points,)
        Piece of every point, ``0 .. n_components - 1``, numbered by the first
        point of each piece (for a mask: raster order, as ``scipy.ndimage.label``).
    sizes : ndarray of int, shape (n_components,)
        Points per piece.
    n_zero_eigenvalues : int
        Multiplicity of the zero Neumann eigenvalue.
    n_smoothed_groups : int
        Distinct constants of the large-sigma smoothed signal.
    n_reference : int
        Pieces found by the graph search.
    reference : str
        The graph search used (``'scipy.ndimage.label'`` or ``'scipy.sparse.csgraph'``).
    eigenvalues : ndarray, shape (k,)
        The computed low eigenvalues (1 / length^2).
    first_nonzero_eigenvalue : float
        ``lambda_1``, the smallest non-zero eigenvalue found.
    sigma : float
        Bandwidth of the large-sigma smoothing (length^2).
    decay : float
        ``exp(-sigma lambda_1)``, the relative size of what is left of the
        non-constant part of the signal.
    smoothing_method : str
        ``'spectral'`` (the low modes) or ``'exact'``.
    connectivity : int or None
        Voxel connectivity (voxel domains).
    timings : dict
        Seconds per stage.
    """

    n_components: int
    labels: np.ndarray
    sizes: np.ndarray
    n_zero_eigenvalues: int
    n_smoothed_groups: int
    n_reference: int
    reference: str
    eigenvalues: np.ndarray
    first_nonzero_eigenvalue: float
    sigma: float
    decay: float
    smoothing_method: str
    connectivity: int | None
    timings: dict
    domain: Domain | None = field(default=None, repr=False)

    def label_volume(self, *, background: int = 0) -> np.ndarray:
        """Image-grid labels ``1`` to ``n_components`` (``background`` outside), int32."""
        if self.domain is None:
            raise DomainError("label_volume needs the domain the components were found on")
        return self.domain.labels_to_volume(self.labels + 1, background=background)

    def summary(self) -> str:
        """Several lines of text describing the three counts."""
        lines = [
            f"{self.n_components} connected component(s)"
            + (f" (connectivity {self.connectivity})" if self.connectivity else ""),
            f"  zero Neumann eigenvalues: {self.n_zero_eigenvalues} "
            f"(first non-zero eigenvalue {self.first_nonzero_eigenvalue:.6g})",
            f"  large-sigma smoothing: {self.n_smoothed_groups} constant group(s) "
            f"(sigma {self.sigma:.4g}, {self.smoothing_method}, exp(-sigma lambda_1) = {self.decay:.2e})",
            f"  {self.reference}: {self.n_reference}",
            "  sizes: " + ", ".join(str(int(s)) for s in self.sizes),
        ]
        return "\n".join(lines)


# ---------------------------------------------------------------- helpers
def reference_labels(domain: Domain):
    """Components by a graph search, independent of the operators.

    The domain's own search (:attr:`hksmooth.Domain.component_labels`):
    ``scipy.ndimage.label`` of the mask with the stencil's connectivity for a
    voxel domain, ``scipy.sparse.csgraph`` on the mesh or graph edges
    otherwise.

    Returns
    -------
    labels : ndarray of int, shape (n_points,)
        Canonical labels (first-occurrence order).
    method : str
    """
    return np.asarray(domain.component_labels), domain.component_method


def _group_rows(values: np.ndarray, tol: float) -> np.ndarray:
    """Group rows whose values agree within ``tol`` in every column.

    Single linkage per column: sort by (current group, value) and start a new
    group wherever the group changes or the value jumps by more than ``tol``.
    Returns canonical labels.
    """
    n = values.shape[0]
    labels = np.zeros(n, dtype=np.int64)
    for j in range(values.shape[1]):
        col = values[:, j]
        order = np.lexsort((col, labels))
        lab_s = labels[order]
        col_s = col[order]
        new = np.empty(n, dtype=bool)
        new[0] = True
        new[1:] = (lab_s[1:] != lab_s[:-1]) | (np.diff(col_s) > tol)
        grouped = np.cumsum(new) - 1
        labels = np.empty(n, dtype=np.int64)
        labels[order] = grouped
    return canonical_labels(labels)


def _generic_signal(domain: Domain, seed: int) -> np.ndarray:
    """Coordinates (scaled to [0, 1]) and two seeded uniform random fields, ``(n, d + 2)``."""
    rng = np.random.default_rng(seed)
    cols = []
    pts = domain.points
    for j in range(pts.shape[1]):
        x = pts[:, j]
        span = float(x.max() - x.min())
        if span > 0:
            cols.append((x - x.min()) / span)
    cols.append(rng.random(domain.n_points))
    cols.append(rng.random(domain.n_points))
    return np.column_stack(cols)


def _same_partition(a, b) -> bool:
    return a.shape == b.shape and bool(np.array_equal(canonical_labels(a), canonical_labels(b)))


def find_components(
    domain: Domain,
    *,
    sigma: float | None = None,
    seed: int = 0,
    method: str = "spectral",
    memory_budget=None,
    zero_modes: str = "auto",
) -> ComponentAnalysis:
    """Count and label the connected pieces of a domain, cross-checked three ways.

    Parameters
    ----------
    domain : Domain
    sigma : float, optional
        Bandwidth (length^2) of the large-sigma smoothing.  Default:
        ``max(1e4, 27.6 / lambda_1)`` so that ``exp(-sigma lambda_1) <= 1e-12``.
        A given sigma with ``exp(-sigma lambda_1) > 1e-8`` is refused (the
        smoothed signal would not yet be constant on the pieces).
    seed : int
        Seed of the random part of the generic signal.
    method : {'spectral', 'exact'}
        How the generic signal is smoothed: with the computed low modes, or
        with :func:`hksmooth.solvers.exact.heat_apply` (no eigenvectors).
    memory_budget : int, optional
        Bytes allowed for the eigenfunctions.
    zero_modes : {'auto', 'shift-invert', 'coarse'}
        How the zero Neumann eigenvalues are counted: ``'shift-invert'``, a
        few eigenpairs near 0 (Lanczos on a sparse factorisation);
        ``'coarse'``, the zero eigenvalues of the Galerkin operator
        ``P^T C P`` on connected aggregates of a coarse grid
        (:func:`hksmooth.solvers.coarse.coarse_kernel`: the same kernel,
        exactly, in seconds on millions of voxels).  With ``'coarse'`` the
        large-sigma smoothing is its limit, the projection onto the kernel
        (``sigma = inf``), and ``first_nonzero_eigenvalue`` is the coarse
        operator's, an upper bound of the fine one.  ``'auto'``: coarse from
        :data:`COARSE_MIN_POINTS` points on.

    Returns
    -------
    ComponentAnalysis

    Raises
    ------
    ComponentMismatchError
        The zero-eigenvalue multiplicity, the large-sigma groups and the graph
        search do not give the same pieces.
    ConvergenceError
        An eigenvalue is too close to 0 to decide whether it is zero.
    """
    if not isinstance(domain, Domain):
        raise InputDataError(f"domain must be a hksmooth.Domain, got {type(domain).__name__}")
    if method not in ("spectral", "exact"):
        raise InputDataError(f"method must be 'spectral' or 'exact', got {method!r}")
    if sigma is not None:
        sigma = check_sigma(sigma, what="find_components")
    timings = {}
    n = domain.n_points

    # 3. graph search (also the first guess for the number of modes to compute)
    t0 = time.perf_counter()
    ref, ref_name = reference_labels(domain)
    n_ref = int(ref.max()) + 1
    timings["graph search"] = time.perf_counter() - t0

    # 1. multiplicity of the zero eigenvalue
    t0 = time.perf_counter()
    scale = domain.stiffness_scale
    zero_tol, nonzero_tol = ZERO_RTOL * scale, NONZERO_RTOL * scale
    if zero_modes not in ZERO_MODE_METHODS:
        raise InputDataError(f"zero_modes must be one of {', '.join(map(repr, ZERO_MODE_METHODS))}, got {zero_modes!r}")
    if zero_modes == "auto":
        zero_modes = "coarse" if n >= COARSE_MIN_POINTS and sigma is None else "shift-invert"
    if zero_modes == "coarse":
        ops = domain.operators("neumann")
        ck = coarse_kernel(ops.stiffness, ops.mass, domain.points, zero_tol=zero_tol)
        lam = ck.eigenvalues
        zero_basis = ck.basis
        n_zero = ck.n_zero
        if ck.kernel_residual > 1e-10:
            raise ComponentMismatchError(
                f"the coarse kernel vectors are not annihilated by the stiffness (relative {ck.kernel_residual:.2e}); "
                "please report it"
            )
    else:
        k = min(n, n_ref + 4)
        while True:
            basis = compute_eigenbasis(domain, k, bc="neumann", low_modes=True, memory_budget=memory_budget)
            lam = basis.eigenvalues
            nonzero = np.flatnonzero(lam > zero_tol)
            if nonzero.size or k >= n:
                break
            k = min(n, 2 * k)
            logger.info("all %d computed eigenvalues are zero: extending to %d modes", lam.size, k)
        n_zero = int(np.sum(lam <= zero_tol))
        zero_basis = np.asarray(basis.eigenfunctions[:, :n_zero])
    nonzero = np.flatnonzero(lam > zero_tol)
    if nonzero.size:
        lam1 = float(lam[nonzero[0]])
        if lam1 <= nonzero_tol:
            raise ConvergenceError(
                f"eigenvalue {lam1:.3g} is too close to 0 (scale {scale:.3g}) to decide whether it is zero: "
                "the domain may be nearly disconnected; count components with scipy.ndimage.label"
            )
    else:
        lam1 = math.inf  # every point is its own piece
    timings["eigenvalues"] = time.perf_counter() - t0

    # 2. large-sigma smoothing of a generic signal
    t0 = time.perf_counter()
    signal = _generic_signal(domain, seed)
    if zero_modes == "coarse":
        # the limit sigma -> inf: the A-orthogonal projection onto the kernel
        if sigma is not None:
            raise InputDataError("sigma applies to zero_modes='shift-invert' (the coarse count smooths at sigma = inf)")
        sig, decay, used = math.inf, 0.0, "kernel projection"
        mass = domain.operators("neumann").mass
        smoothed = zero_basis @ (zero_basis.T @ (mass @ signal))
    else:
        if sigma is None:
            sig = DEFAULT_LARGE_SIGMA if not math.isfinite(lam1) else max(DEFAULT_LARGE_SIGMA, math.log(1 / _TARGET_DECAY) / lam1)
        else:
            sig = sigma
        decay = 0.0 if not math.isfinite(lam1) else math.exp(-sig * lam1)
        if sigma is not None and decay > _MAX_DECAY:
            raise InputDataError(
                f"sigma = {sigma:g} is too small for the large-bandwidth limit: the first non-zero eigenvalue "
                f"is {lam1:.4g}, so exp(-sigma lambda_1) = {decay:.3g}; use sigma >= {math.log(1 / _TARGET_DECAY) / lam1:.4g} "
                "or leave sigma unset"
            )
        used = "spectral"
        if method == "exact":
            smoothed, _info = heat_apply(domain, signal, sig, bc="neumann")
            used = "exact"
        else:
            smoothed = basis.smooth(signal, np.array([sig]))[..., 0]
    groups = _group_rows(smoothed, _GROUP_RTOL)
    n_groups = int(groups.max()) + 1
    timings["smoothing"] = time.perf_counter() - t0

    counts = {"zero eigenvalues": n_zero, "large-sigma groups": n_groups, ref_name: n_ref}
    if len(set(counts.values())) != 1:
        raise ComponentMismatchError(
            "the component counts disagree: "
            + ", ".join(f"{key} {val}" for key, val in counts.items())
            + f" (first non-zero eigenvalue {lam1:.4g}, sigma {sig:.4g}); "
            "this is a numerical failure or a mask whose stencil drops neighbours: please report it"
        )
    if not _same_partition(groups, ref):
        raise ComponentMismatchError(
            f"the large-sigma groups and {ref_name} both find {n_ref} pieces but assign points differently; "
            "please report it"
        )
    # the zero eigenfunctions must be constant on every piece: then, being
    # n_ref independent piecewise constants, they span the piece indicators
    sizes = np.bincount(ref, minlength=n_ref)
    if n_zero:
        Z = zero_basis
        means = np.zeros((n_ref, n_zero))
        np.add.at(means, ref, Z)
        means /= sizes[:, None]
        err = float(np.abs(Z - means[ref]).max() / max(float(np.abs(Z).max()), 1e-300))
        if err > 1e-6:
            raise ComponentMismatchError(
                f"the {n_zero} zero eigenfunctions are not constant on the {n_ref} pieces "
                f"(relative deviation {err:.2e}); please report it"
            )
    conn = domain.connectivity
    logger.info(
        "%d components (%s): zero eigenvalues %d, large-sigma groups %d (sigma %.4g), %s %d; %s",
        n_ref,
        f"connectivity {conn}" if conn else domain.description,
        n_zero,
        n_groups,
        sig,
        ref_name,
        n_ref,
        ", ".join(f"{key} {val:.3f} s" for key, val in timings.items()),
    )
    return ComponentAnalysis(
        n_components=n_ref,
        labels=ref,
        sizes=sizes,
        n_zero_eigenvalues=n_zero,
        n_smoothed_groups=n_groups,
        n_reference=n_ref,
        reference=ref_name,
        eigenvalues=np.asarray(lam),
        first_nonzero_eigenvalue=lam1,
        sigma=float(sig),
        decay=decay,
        smoothing_method=used,
        connectivity=conn,
        timings=timings,
        domain=domain,
    )


def mask_components(mask, *, connectivity: int = 6, spacing=None, affine=None, sigma=None, seed: int = 0) -> ComponentAnalysis:
    """:func:`find_components` of the voxel graph of a binary mask.

    Parameters
    ----------
    mask : array_like of bool or 0/1, 2D or 3D
    connectivity : int
        3D: 6, 18 or 26; 2D: 4 or 8.
    spacing, affine
        As in :meth:`Domain.from_mask`.
    sigma, seed
        As in :func:`find_components`.

    Returns
    -------
    ComponentAnalysis
        ``label_volume()`` gives the labels on the image grid.
    """
    domain = Domain.from_mask(mask, spacing=spacing, affine=affine, connectivity=connectivity)
    return find_components(domain, sigma=sigma, seed=seed)
