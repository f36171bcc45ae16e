"""The common base of every domain, and the operators a domain hands out.

A domain owns everything that differs by kind: its points, boundary and
connected pieces, its stiffness ``C`` and masses (consistent and lumped), the
default mass, a rigorous upper bound on the spectrum of ``A^-1 C`` for the
Chebyshev method, the operator the exact method applies (a matrix-free
stencil or CSR), the neighbour pairs for smoothness estimates, and its
transfer to and from an image where it has one.  Nothing outside the
``domains`` package asks which kind a domain is.

The constructors live on :class:`Domain` (``Domain.from_mask``,
``Domain.from_mesh``, ...); each is provided by the subclass that builds that
kind of domain, which registers it when its module is imported.
"""

from __future__ import annotations

import logging
import warnings
from functools import cached_property
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from ..errors import DomainError, InputDataError
from ..validation import check_bc, check_lumped, check_sigma

__all__ = ["Domain", "Operators", "readonly", "is_monotone_pair", "anderson_morley_bound"]

logger = logging.getLogger(__name__)


def readonly(a) -> np.ndarray:
    """``a`` as an array that cannot be written."""
    a = np.asarray(a)
    a.setflags(write=False)
    return a


def canonical_labels(labels) -> np.ndarray:
    """Relabel ``0 .. K-1`` in order of first occurrence."""
    labels = np.asarray(labels)
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(first.size)
    return rank[inverse.ravel()]


def anderson_morley_bound(stiffness, masses) -> float:
    """``max over edges (d_u / m_u + d_v / m_v) + max (e_i / m_i)``: a bound on the spectrum of ``D^-1 C``.

    For ``C = B W B^T + E`` with edge weights ``W >= 0`` (off-diagonals
    ``-w_uv``), weighted degrees ``d_u = sum_v w_uv`` and a non-negative
    diagonal excess ``E`` (Dirichlet terms), ``D^-1/2 B W B^T D^-1/2`` has the
    nonzero spectrum of ``W^1/2 B^T D^-1 B W^1/2``, whose rows, scaled by
    ``w_e``, sum to ``d_u / m_u + d_v / m_v`` (Anderson and Morley's bound,
    weighted); ``E`` adds at most ``max e_i / m_i``.  ``inf`` where an
    off-diagonal is positive or the excess negative (the bound does not apply).
    Never above Gershgorin's ``2 max (C_ii / m_i)`` on such a matrix, and
    smaller where the largest degrees are not neighbours (163,842-vertex
    surface: 28,545 against Gershgorin's 31,337; the largest eigenvalue is 27,877).
    """
    C = sp.coo_matrix(stiffness)
    m = np.asarray(masses, dtype=float)
    off = C.row != C.col
    if C.data[off].size and C.data[off].max() > 0:
        return float("inf")
    degree = np.zeros(C.shape[0])
    np.add.at(degree, C.row[off], -C.data[off])
    excess = np.asarray(sp.csr_matrix(stiffness).diagonal()) - degree
    if excess.size and excess.min() < -1e-12 * max(float(degree.max(initial=0.0)), 1e-300):
        return float("inf")
    ratio = degree / m
    edges = float(np.max(ratio[C.row[off]] + ratio[C.col[off]], initial=0.0))
    return edges + float(np.max(np.maximum(excess, 0.0) / m, initial=0.0))


def is_monotone_pair(stiffness, mass) -> bool:
    """Whether ``(C, A)`` is a monotone pair: ``A`` diagonal and positive, ``C`` with no positive off-diagonal.

    Then ``C`` is an M-matrix up to its kernel and ``exp(-sigma A^-1 C)`` is
    entrywise non-negative for every ``sigma``, with unit row sums where the
    rows of ``C`` sum to zero (Neumann): positivity, the maximum principle and
    L1 contraction hold exactly (Chung and Wang, Theorems 4.5, 4.7, 5.3).
    Read off the matrices' entries, not inferred from a name: a stored
    positive off-diagonal or an off-diagonal mass entry of any size, however
    small, makes the pair not monotone.

    Parameters
    ----------
    stiffness, mass : scipy.sparse matrix, shape (n, n)
    """
    A = sp.coo_matrix(mass)
    off = A.row != A.col
    if np.any(A.data[off] != 0):
        return False
    diag = np.asarray(sp.csr_matrix(mass).diagonal())
    if diag.size and not np.all(diag > 0):
        return False
    C = sp.coo_matrix(stiffness)
    return not bool(np.any(C.data[C.row != C.col] > 0))


class Operators(NamedTuple):
    """Discrete operators for one boundary condition and one mass.

    Attributes
    ----------
    stiffness : scipy.sparse.csr_matrix, shape (n, n)
        ``C`` over all points of the domain (Dirichlet voxel terms included).
    mass : scipy.sparse.csr_matrix, shape (n, n)
        ``A``, consistent or lumped (diagonal).
    free : ndarray of int, shape (n_free,)
        Indices of the unknowns.  Points not in ``free`` are eliminated
        (Dirichlet boundary vertices of a mesh): eigenfunctions vanish there.
    bc : str
        The boundary condition these operators implement.
    lumped : bool
        Whether ``mass`` is diagonal.
    """

    stiffness: sp.csr_matrix
    mass: sp.csr_matrix
    free: np.ndarray
    bc: str
    lumped: bool

    @property
    def free_mass(self) -> sp.csr_matrix:
        """The mass acting on the free unknowns only, ``(n, n)``: rows and columns of eliminated points are 0.

        With a consistent mass and Dirichlet elimination, ``Psi.T @ free_mass @ f``
        are the coefficients of the eliminated problem (boundary values of ``f``
        do not enter through the mass's off-diagonal entries).
        """
        if len(self.free) == self.stiffness.shape[0]:
            return self.mass
        keep = np.zeros(self.stiffness.shape[0])
        keep[self.free] = 1.0
        D = sp.diags(keep)
        return (D @ self.mass @ D).tocsr()

    @property
    def reduced(self):
        """``(C_ff, A_ff)`` restricted to the free unknowns."""
        if len(self.free) == self.stiffness.shape[0]:
            return self.stiffness, self.mass
        f = self.free
        return self.stiffness[f][:, f].tocsr(), self.mass[f][:, f].tocsr()


class Domain:
    """A domain with its points, boundary and discrete operators (immutable).

    Build one with :meth:`from_mask` (voxel graph), :meth:`from_mask_tetra`
    or :meth:`from_tets` (tetrahedral mesh), :meth:`from_mesh` (triangle
    surface) or :meth:`from_graph` (weighted graph); the classes
    :class:`~hksmooth.domains.VoxelDomain`,
    :class:`~hksmooth.domains.SurfaceDomain`,
    :class:`~hksmooth.domains.TetDomain` and
    :class:`~hksmooth.domains.GraphDomain` are the kinds.

    Attributes
    ----------
    points : ndarray, shape (n, d)
        Physical coordinates of the unknowns (``(n, 0)`` for an abstract graph).
    dim : int or None
        Intrinsic dimension (2 for a surface or a 2D mask, 3 for a volume,
        ``None`` for a graph).
    boundary : ndarray of bool, shape (n,)
        Points on the boundary (voxels with an exterior face, vertices of a
        boundary edge or face).
    point_masses : ndarray, shape (n,)
        Lumped mass of every point (voxel volume, vertex area or volume, 1).
    default_lumped : bool
        The mass every method uses when ``lumped=None`` on a domain that has
        both: consistent for the FEM pairs (``laplacian='cotan'`` surfaces,
        tets).  Domains whose only mass is diagonal (voxel graphs, graphs,
        intrinsic-Delaunay and Belkin surfaces) always use it.
    """

    #: ``Domain.<constructor>`` name -> the subclass that provides it
    _constructors: dict = {}
    #: constructors this class provides (registered on import)
    provides: tuple = ()
    #: a word for messages ("voxel", "surface", ...); never used to branch on
    description = "domain"
    #: the mass every method uses by default
    default_lumped = True
    #: simplex dimension of a mesh (``A >= D / (d + 2)`` for its P1 mass), else None
    simplex_dim: int | None = None
    #: neighbour connectivity of a voxel graph, else None
    connectivity: int | None = None
    #: name of the stiffness construction, for reports (``'robust'``, ``'cotan'``, ``'voxel6'``, ...)
    stiffness_name = "graph"
    #: implementations of the exact method's operator this kind offers (``prefer=``)
    heat_operator_kinds: tuple = ("csr",)
    #: whether smoothing an image on this domain also hands back the smoothed values at its points
    #: (``hksmooth_vertex_values`` of :func:`hksmooth.smooth_image`): where the points are not the image's
    #: voxels (a tet mesh's vertices), so that those values are not the output image's
    returns_point_values: bool = False
    #: TFCE extent exponent ``E`` of :func:`hksmooth.analysis.tfce.tfce` (FSL's 0.5 for volumes and
    #: graphs; surfaces use Workbench's 1.0)
    tfce_extent_exponent: float = 0.5

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        for name in cls.__dict__.get("provides", ()):
            Domain._constructors[name] = cls

    @classmethod
    def _provider(cls, name):
        try:
            return Domain._constructors[name]
        except KeyError:  # pragma: no cover - hksmooth.domains registers them all
            raise DomainError(f"Domain.{name} is not available: import hksmooth.domains") from None

    # ------------------------------------------------------------ constructors
    @classmethod
    def from_mask(cls, mask, **options) -> "Domain":
        """Voxel-graph domain of a 2D or 3D binary mask (:meth:`VoxelDomain.from_mask`)."""
        return cls._provider("from_mask").from_mask(mask, **options)

    @classmethod
    def from_mesh(cls, vertices, faces, **options) -> "Domain":
        """Triangle-surface domain (:meth:`SurfaceDomain.from_mesh`)."""
        return cls._provider("from_mesh").from_mesh(vertices, faces, **options)

    @classmethod
    def from_tets(cls, vertices, tets, **options) -> "Domain":
        """Tetrahedral-volume domain (:meth:`TetDomain.from_tets`)."""
        return cls._provider("from_tets").from_tets(vertices, tets, **options)

    @classmethod
    def from_mask_tetra(cls, mask, **options) -> "Domain":
        """Tetrahedral domain of a 3D binary mask (:meth:`TetDomain.from_mask_tetra`)."""
        return cls._provider("from_mask_tetra").from_mask_tetra(mask, **options)

    @classmethod
    def from_graph(cls, adjacency, **options) -> "Domain":
        """Weighted-graph domain (:meth:`GraphDomain.from_graph`)."""
        return cls._provider("from_graph").from_graph(adjacency, **options)

    # ------------------------------------------------------------ state
    def __init__(self, *, boundary, point_masses, dim, consistent_mass=None):
        # boundary: an array, or a function computing it on first use (what a method
        # that never asks for it, like Neumann smoothing of a voxel domain, never pays)
        self._boundary = boundary if callable(boundary) else readonly(np.asarray(boundary, dtype=bool))
        self._point_masses = readonly(np.asarray(point_masses, dtype=float))
        self._dim = dim
        self._consistent_mass = consistent_mass

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_points={self.n_points}, dim={self.dim})"

    @property
    def points(self) -> np.ndarray:
        raise NotImplementedError

    @property
    def dim(self):
        return self._dim

    @property
    def boundary(self) -> np.ndarray:
        if callable(self._boundary):
            self._boundary = readonly(np.asarray(self._boundary(), dtype=bool))
        return self._boundary

    @property
    def point_masses(self) -> np.ndarray:
        """Lumped mass of every point (voxel volume, vertex area, 1), ``(n,)``."""
        return self._point_masses

    @property
    def n_points(self) -> int:
        """Number of unknowns (voxels, vertices or nodes)."""
        return int(self._point_masses.shape[0])

    @property
    def measure(self) -> float:
        """Total volume (voxels, tets), area (surface) or node count (graph)."""
        return float(self._point_masses.sum())

    @property
    def has_boundary(self) -> bool:
        return bool(self.boundary.any())

    @property
    def has_consistent_mass(self) -> bool:
        """Whether a consistent (non-diagonal) mass exists besides the lumped one."""
        return self._consistent_mass is not None

    # ------------------------------------------------------------ operators
    def stiffness(self) -> sp.csr_matrix:
        """The Neumann stiffness ``C``, ``(n, n)`` CSR, symmetric positive semi-definite."""
        raise NotImplementedError

    def resolve_lumped(self, lumped=None) -> bool:
        """The mass choice actually used: ``None`` means :attr:`default_lumped`.

        A domain whose only mass is diagonal (voxels, graphs, intrinsic
        Delaunay surfaces) returns True whatever is asked.
        """
        lumped = check_lumped(lumped)
        if not self.has_consistent_mass:
            return True
        return self.default_lumped if lumped is None else lumped

    def operator_name(self, lumped=None) -> str:
        """The operator pair in words: ``'<stiffness>+<mass>'``, e.g. ``'robust+lumped'``, ``'cotan+consistent'``."""
        return f"{self.stiffness_name}+{'lumped' if self.resolve_lumped(lumped) else 'consistent'}"

    def is_monotone(self, bc: str = "neumann", *, lumped=None) -> bool:
        """Whether the operator pair for ``bc`` and the mass choice is monotone (:func:`is_monotone_pair`).

        Computed once per boundary condition and mass from the matrices the
        methods use (the stiffness and mass restricted to the free unknowns).
        """
        key = (self.effective_bc(bc), self.resolve_lumped(lumped))
        cache = self.__dict__.setdefault("_monotone", {})
        if key not in cache:
            cache[key] = self._compute_monotone(*key)
        return cache[key]

    def _compute_monotone(self, bc: str, lumped: bool) -> bool:
        C, A = self.operators(bc, lumped=lumped).reduced
        return is_monotone_pair(C, A)

    def mass(self, lumped=None) -> sp.csr_matrix:
        """The mass matrix ``A`` for a mass choice (see :meth:`resolve_lumped`)."""
        if self.resolve_lumped(lumped):
            return self._lumped_mass_matrix
        return self._consistent_mass

    @cached_property
    def _lumped_mass_matrix(self) -> sp.csr_matrix:
        return sp.diags(self._point_masses).tocsr()

    def operators(self, bc: str = "neumann", *, lumped=None) -> Operators:
        """Stiffness, mass and free unknowns for a boundary condition.

        Parameters
        ----------
        bc : {'neumann', 'dirichlet'}
        lumped : bool or None
            Mass: ``None`` the domain's default (:attr:`default_lumped`),
            ``True`` lumped (diagonal), ``False`` consistent.

        Returns
        -------
        Operators
        """
        bc = check_bc(bc)
        use_lumped = self.resolve_lumped(lumped)
        mass = self.mass(use_lumped)
        if bc == "neumann":
            return Operators(self.stiffness(), mass, np.arange(self.n_points), "neumann", use_lumped)
        return self._dirichlet_operators(mass, use_lumped)

    def _dirichlet_operators(self, mass, lumped) -> Operators:
        """Dirichlet by elimination of the boundary points (meshes, graphs)."""
        stiffness = self.stiffness()
        if self.effective_bc("dirichlet") == "neumann":
            return Operators(stiffness, mass, np.arange(self.n_points), "neumann", lumped)
        free = np.flatnonzero(~self._boundary)
        if free.size == 0:
            raise DomainError("every point is on the boundary: no Dirichlet unknowns are left")
        return Operators(stiffness, mass, free, "dirichlet", lumped)

    def effective_bc(self, bc: str) -> str:
        """The boundary condition that :meth:`operators` implements for ``bc``.

        Dirichlet on a domain without boundary (a closed surface, a graph) is
        Neumann: said with a warning.
        """
        bc = check_bc(bc)
        if bc == "dirichlet" and not self.has_boundary:
            msg = f"the {self.description} domain has no boundary: Dirichlet is the same as Neumann; using Neumann"
            warnings.warn(msg, stacklevel=3)
            logger.warning(msg)
            return "neumann"
        return bc

    # ------------------------------------------------------------ bandwidth
    def bandwidth(self, *, sigma=None, fwhm=None, convention: str = "effective"):
        """The :class:`~hksmooth.bandwidth.Bandwidth` of ``sigma`` or ``fwhm`` on this domain.

        This base (meshes, graphs) has no lattice to calibrate on: a FWHM
        maps by the continuum law ``sigma = FWHM^2 / (16 ln 2)`` whatever
        ``convention`` says (the recorded convention is ``'continuum'``; the
        README gives the gap measured on fsaverage5).  Voxel domains map an
        effective FWHM to the diffusion time their grid needs
        (:meth:`hksmooth.domains.VoxelDomain.bandwidth`).

        Parameters
        ----------
        sigma : float, optional
            Diffusion time (length^2).
        fwhm : float, optional
            Full width at half maximum (length); give ``sigma`` or ``fwhm``.
        convention : {'effective', 'continuum'}
        """
        from ..bandwidth import Bandwidth
        from ..heat import fwhm_to_sigma
        from ..validation import check_fwhm_convention

        check_fwhm_convention(convention)
        if (sigma is None) == (fwhm is None):
            raise InputDataError("give the bandwidth as sigma or fwhm (one of them)")
        if sigma is not None:
            s = check_sigma(sigma, what="the bandwidth")
            return Bandwidth(sigma=s, sigma_xyz=(s,))
        f = np.unique(np.asarray(fwhm, dtype=float).ravel())
        if f.size != 1:
            raise InputDataError(
                f"a FWHM per axis needs a voxel domain; the {self.description} domain takes one FWHM"
            )
        s = float(fwhm_to_sigma(float(f[0])))
        if convention == "effective":
            logger.info(
                "the %s domain has no lattice calibration: FWHM %g maps to sigma %.4g by the continuum law",
                self.description, float(f[0]), s,
            )
        return Bandwidth(sigma=s, sigma_xyz=(s,), fwhm=(float(f[0]),), convention="continuum")

    def with_conductivity(self, conductivity):
        """This domain with a diagonal conductivity (voxel graphs only; None: this domain)."""
        if conductivity is None:
            return self
        raise InputDataError(f"a per-axis conductivity needs a voxel domain, not a {self.description} domain")

    @cached_property
    def stiffness_scale(self) -> float:
        """``mean(C_ii / m_i)`` (1 / length^2): the size of a typical nonzero eigenvalue's neighbourhood.

        Eigenvalues below ``1e-10`` times this are zero to rounding.
        """
        C = self.stiffness()
        return float(np.mean(C.diagonal() / self._point_masses))

    def spectral_upper_bound(self, bc: str = "neumann", *, lumped=None) -> float:
        """A rigorous upper bound on the spectrum of ``A^-1 C`` (1 / length^2).

        Gershgorin on ``D^-1 C`` for the lumped mass ``D`` (tighter bounds in
        the subclasses); for the consistent P1 mass ``A >= D / (d + 2)``
        (element by element), so the bound is ``d + 2`` times the lumped one.
        """
        ops = self.operators(bc, lumped=True)
        C, D = ops.reduced
        bound = self._lumped_bound(C, D.diagonal(), ops)
        if not self.resolve_lumped(lumped):
            bound *= self.simplex_dim + 2
        return float(bound) * (1.0 + 1e-9) if bound > 0 else 1.0

    def _lumped_bound(self, C, masses, ops) -> float:
        """Gershgorin bound of ``D^-1/2 C D^-1/2`` (the same spectrum as ``D^-1 C``), or the weighted
        Anderson-Morley bound where it is smaller (:func:`anderson_morley_bound`)."""
        C = C.tocsr()
        inv = 1.0 / np.sqrt(masses)
        counts = np.diff(C.indptr)
        rowid = np.repeat(np.arange(C.shape[0]), counts)
        data = np.abs(C.data) * inv[rowid] * inv[C.indices]
        sums = np.zeros(C.shape[0])
        np.add.at(sums, rowid, data)
        return min(float(sums.max(initial=0.0)), anderson_morley_bound(C, masses))

    def mass_bounds(self, lumped=None):
        """``(c0, c1)`` with ``c0 D <= A <= c1 D`` (``D`` the lumped mass).

        ``(1, 1)`` for a diagonal mass; ``(1 / (d + 2), 1)`` for the
        consistent P1 mass of ``d``-simplices (element by element: the
        element mass has eigenvalues ``|e| / (d + 1)`` on the constants and
        ``|e| / ((d + 1)(d + 2))`` on the rest, the lumped one ``|e| / (d + 1)``).
        """
        if self.resolve_lumped(lumped):
            return 1.0, 1.0
        return 1.0 / (self.simplex_dim + 2), 1.0

    #: seconds per point and Chebyshev step of the exact method's CSR operator (lumped mass), one
    #: signal: this per point plus :attr:`exact_step_seconds_nnz` per stored entry; and the set-up
    #: (reverse Cuthill-McKee order, scaling) per point.  Fitted to ``benchmarks/bench_auto.py`` on this
    #: project's 2-core machine (compiled sweeps; fsaverage5 and its 163,842-vertex subdivision, FWHM
    #: 4-40: 6.9-7.8e-9 s per point and step at 7 entries a row, 5-8e-7 s per point of set-up).  The
    #: consistent mass's inner solves cost about ten times more per step.
    exact_step_seconds_csr = 2e-9
    exact_step_seconds_nnz = 0.8e-9
    exact_setup_seconds_point = 6e-7

    def exact_step_seconds(self, lumped=None) -> float:
        """Estimated seconds per point and Chebyshev step of the exact method (one signal), for ``method='auto'``."""
        per_point = self.exact_step_seconds_csr + self.exact_step_seconds_nnz * self._entries_per_row
        return per_point * (1.0 if self.resolve_lumped(lumped) else 10.0)

    def exact_setup_seconds(self, lumped=None) -> float:
        """Estimated seconds to build the exact method's operator (a fixed 3 ms and a cost per point)."""
        return 3e-3 + self.exact_setup_seconds_point * self.n_points

    @cached_property
    def _entries_per_row(self) -> float:
        return self.stiffness().nnz / max(self.n_points, 1)

    def exact_memory_bytes(self, lumped=None, *, n_sigmas: int = 1) -> int:
        """Estimated bytes of the exact method on one signal: the operator (8-byte values, 4-byte
        indices) and the recurrence's vectors (three, one sum per sigma, the result); a consistent
        mass adds its matrix and about three times that for its factor."""
        entries = self.stiffness().nnz
        vectors = (4 + 2 * int(n_sigmas)) * self.n_points * 8
        extra = 0 if self.resolve_lumped(lumped) else 4 * self.mass(False).nnz * 12
        return int(12 * entries + vectors + extra)

    def heat_operator(self, bc: str, *, lumped=None, dtype=np.float64, n_columns: int = 1, prefer: str = "auto"):
        """The operator the exact (Chebyshev) method applies, for ``bc`` and the mass choice.

        Default: CSR products with the lumped mass, or CSR products and an
        inner mass solve with the consistent mass.  Voxel domains override
        this with their matrix-free stencil.
        """
        from ..solvers.operators import ConsistentMassHeatOperator, CsrHeatOperator

        if prefer not in ("auto",) + self.heat_operator_kinds:
            raise InputDataError(f"the {prefer} operator is not available on a {self.description} domain")
        ops = self.operators(bc, lumped=lumped)
        lam = self.spectral_upper_bound(ops.bc, lumped=ops.lumped)
        if ops.lumped:
            return CsrHeatOperator(ops, lam, dtype)
        return ConsistentMassHeatOperator(ops, lam, dtype, mass_bounds=self.mass_bounds(False),
                                          lumped_masses=self._point_masses)

    # ------------------------------------------------------------ pieces
    @cached_property
    def component_labels(self) -> np.ndarray:
        """Connected piece of every point, ``0`` to ``K-1`` in order of first point, ``(n,)``.

        Found by a graph search of the domain's own adjacency (mask
        neighbours, mesh edges, graph edges), independent of the operators.
        """
        _, labels = connected_components(self._adjacency(), directed=False)
        return readonly(canonical_labels(labels))

    #: the graph search behind :attr:`component_labels`
    component_method = "scipy.sparse.csgraph"

    def _adjacency(self) -> sp.spmatrix:
        """Sparse pattern of the neighbour graph (nonzero = connected)."""
        graph = self.stiffness().copy()
        graph.eliminate_zeros()
        return graph

    def adjacency(self) -> sp.csr_matrix:
        """The domain's neighbour graph, ``(n, n)`` sparse, symmetric, 1 between neighbours.

        Voxel neighbours of the mask's connectivity, mesh edges, graph edges:
        the graph :attr:`component_labels` searches (and TFCE's clusters).
        """
        pattern = abs(sp.csr_matrix(self._adjacency()))
        graph = (pattern + pattern.T).tocsr()  # some kinds store each edge once
        graph.setdiag(0)
        graph.eliminate_zeros()
        graph.data[:] = 1.0
        return graph

    @property
    def n_components(self) -> int:
        """Number of connected pieces of the domain."""
        return int(self.component_labels.max()) + 1

    def neighbour_pairs(self):
        """Neighbour pairs for smoothness estimates.

        Returns
        -------
        p, q : ndarray of int
            Endpoints of each pair.
        axis : ndarray of int
            Axis of each pair (per-axis estimates on a grid), else 0.
        n_axes : int
        """
        C = sp.triu(self.stiffness(), k=1).tocoo()
        p, q = C.row.astype(np.int64), C.col.astype(np.int64)
        return p, q, np.zeros(p.size, dtype=np.int64), 1

    # ------------------------------------------------------------ images
    @property
    def grid_shape(self):
        """Shape of the image grid the domain came from, or None."""
        return None

    def _no_grid(self):
        return DomainError(f"a {self.description} domain has no image grid to map values to or from")

    def from_volume(self, volume) -> np.ndarray:
        """Values at the domain's points of an image on its grid (image domains only)."""
        raise self._no_grid()

    def to_mask_values(self, values) -> np.ndarray:
        """Values at the grid's mask voxels (C order) of values at the points (image domains only)."""
        raise self._no_grid()

    @property
    def grid_mask(self) -> np.ndarray:
        """The boolean mask of the image grid (image domains only)."""
        raise self._no_grid()

    def labels_to_volume(self, labels, *, background: int = 0) -> np.ndarray:
        """Integer labels of the points on the image grid (``background`` outside), int32.

        Each mask voxel takes the label of the point that weighs most in its
        interpolation (image domains only).
        """
        mask = self.grid_mask
        out = np.full(mask.shape, background, dtype=np.int32)
        out[mask] = np.asarray(labels)[self._nearest_point_of_mask_voxels()]
        return out

    def _nearest_point_of_mask_voxels(self) -> np.ndarray:
        raise self._no_grid()

    def to_volume(self, values, *, fill=0.0) -> np.ndarray:
        """Values scattered into the image grid (image domains only).

        Parameters
        ----------
        values : array_like, shape (n,) or (n, ...)
        fill : scalar or ndarray of the grid's shape (+ trailing)
            Value outside the domain; an array supplies per-voxel values.

        Returns
        -------
        ndarray, shape ``grid_shape + values.shape[1:]``
        """
        mask = self.grid_mask
        values = np.asarray(values)
        if values.shape[0] != self.n_points:
            raise InputDataError(f"values have {values.shape[0]} rows, the domain has {self.n_points} points")
        inside = self.to_mask_values(values)
        shape = mask.shape + values.shape[1:]
        dtype = np.result_type(inside.dtype, np.asarray(fill).dtype)
        if np.ndim(fill) == 0:
            out = np.full(shape, fill, dtype=dtype)
        else:
            out = np.array(fill, dtype=dtype, copy=True)
            if out.shape != shape:
                raise InputDataError(f"fill has shape {out.shape}, expected {shape}")
        out[mask] = inside
        return out
