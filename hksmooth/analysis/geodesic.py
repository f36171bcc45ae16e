"""Geodesic distance on triangle surfaces by the heat method.

Crane, Weischedel and Wardetzky, "Geodesics in heat" (2013):

1. diffuse heat from the source for a short time ``t``: one backward-Euler
   step ``(M + t C) u = delta_s`` (lumped mass ``M``);
2. normalise its gradient on every triangle, ``X = -grad u / |grad u|``
   (a unit field pointing away from the source, by Varadhan's formula);
3. recover the distance from ``X`` by the Poisson problem
   ``C phi = -div X`` (integrated divergence), shifted so that
   ``phi(source) = 0``.

The heat step needs a non-oscillating operator: where cotan weights are
negative (obtuse triangles) the computed ``u`` undershoots below zero far
from the source and the normalised gradient there is noise, so by default the
heat step then uses the intrinsic-Delaunay operators (Sharp and Crane 2020),
whose solution stays positive.  Both matrices are factorised once (sparse
Cholesky) and reused for every source, so a field costs two triangle solves.  The default time is the mean
edge length squared, ``t = h^2``; the error then decreases like ``h`` as the
mesh is refined.  Points on a connected piece without a source are at
infinite distance.

On a surface with a boundary the heat step needs a boundary condition.
``boundary='neumann'`` (the default) diffuses with no flux through it, and
the distance comes out slightly too large near the boundary;
``boundary='average'`` is Crane et al.'s recommendation (section 3.2.1): the
mean ``(u_N + u_D) / 2`` of the Neumann and the Dirichlet (``u = 0`` on the
boundary) heat steps, whose errors near the boundary largely cancel.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from ..domains import SurfaceDomain
from ..errors import DomainError, InputDataError
from ..fem import trifem
from ..fem.trifem import mean_edge_length
from ..solvers.factor import factorize

__all__ = ["HeatGeodesicSolver", "geodesic_distance", "mean_edge_length", "BOUNDARY_CONDITIONS"]

#: the heat step's condition on a surface's boundary (see the module docstring)
BOUNDARY_CONDITIONS = ("neumann", "average")

logger = logging.getLogger(__name__)


class HeatGeodesicSolver:
    """Reusable heat-method solver: factorise once, query many sources.

    Parameters
    ----------
    domain : Domain
        A surface domain (``Domain.from_mesh``).  The Poisson step uses the
        cotan stiffness of the given triangles, which matches the discrete
        divergence, and their lumped mass.
    t : float, optional
        Diffusion time (length^2); default the mean edge length squared.
        On strongly anisotropic meshes a larger ``t`` (4 to 16 times the
        default) is more accurate.
    heat_operator : {'auto', 'cotan', 'robust'}
        Stiffness and mass of the heat step.  The heat step must not
        oscillate: far from the source ``u`` is tiny, and with negative cotan
        weights (obtuse triangles) rounding and undershoot there point the
        normalised gradient anywhere.  ``'auto'`` uses the intrinsic-Delaunay
        operators (non-negative weights, ``u > 0``) when the mesh has a
        negative cotan weight or the domain is ``laplacian='robust'``, the
        cotan ones otherwise.
    boundary : {'neumann', 'average'}
        The heat step's condition on the surface's boundary: no flux
        (``'neumann'``), or the mean of the Neumann and the Dirichlet heat
        steps (``'average'``, Crane et al.'s recommendation: more accurate
        near the boundary).  Irrelevant on a closed surface.

    Attributes
    ----------
    t : float
    heat_operator : str
        ``'cotan'`` or ``'robust'``, the heat-step operator in use.
    boundary : str
        The boundary condition of the heat step (``'neumann'`` on a closed surface).

    Examples
    --------
    >>> solver = HeatGeodesicSolver(domain)          # doctest: +SKIP
    >>> d = solver.distance([0, 10, 20])             # (n, 3), one column per source
    >>> near = solver.distance_to_set([0, 10, 20])   # (n,), distance to the nearest
    """

    def __init__(self, domain: SurfaceDomain, *, t: float | None = None, heat_operator: str = "auto",
                 boundary: str = "neumann"):
        if not isinstance(domain, SurfaceDomain):
            raise DomainError("geodesic distances need a triangle-surface domain (Domain.from_mesh)")
        t0 = time.perf_counter()
        v = np.asarray(domain.points, dtype=float)
        f = np.asarray(domain.faces, dtype=np.int64)
        self._v, self._f = v, f
        h = mean_edge_length(v, f)
        if t is None:
            t = h * h
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise InputDataError(f"t must be a positive number, got {t!r}") from None
        if not np.isfinite(t) or t <= 0:
            raise InputDataError(f"t must be a positive finite number, got {t!r}")
        self.t = t
        self.mean_edge_length = h
        self.n_points = len(v)
        if heat_operator not in ("auto", "cotan", "robust"):
            raise InputDataError(f"heat_operator must be 'auto', 'cotan' or 'robust', got {heat_operator!r}")
        if boundary not in BOUNDARY_CONDITIONS:
            raise InputDataError(
                f"boundary must be one of {', '.join(map(repr, BOUNDARY_CONDITIONS))}, got {boundary!r}")
        C = domain.operators("neumann").stiffness if domain.laplacian in (None, "cotan") else trifem.cotan_stiffness(v, f)
        M = trifem.lumped_mass(v, f)
        self._mass = M
        negative = int(((C - sp.diags(C.diagonal())) > 0).sum() // 2)
        if domain.laplacian == "robust":
            use = "robust" if heat_operator != "cotan" else "cotan"
        else:
            use = heat_operator if heat_operator != "auto" else ("robust" if negative else "cotan")
        if use == "robust" and domain.laplacian == "robust":
            C_heat, M_heat = domain.operators("neumann").stiffness, np.asarray(domain.point_masses)
        elif use == "robust":
            try:
                from ..domains.meshcheck import oriented_faces
                from ..fem.intrinsic import intrinsic_delaunay_operators

                C_heat, M_heat, _ = intrinsic_delaunay_operators(v, f, oriented=oriented_faces(v, f))
            except ImportError:
                if heat_operator == "robust":
                    raise
                logger.warning(
                    "%d edges have negative cotan weights and robust-laplacian is not installed: "
                    "the heat step may oscillate far from the source (pip install robust-laplacian)",
                    negative,
                )
                use, C_heat, M_heat = "cotan", C, M
        else:
            C_heat, M_heat = C, M
        self.heat_operator = use
        H = (sp.diags(M_heat) + t * C_heat).tocsr()
        self._heat_solve, backend = factorize(H, "auto", dim=domain.dim)
        # the Dirichlet heat step of boundary='average': u = 0 on the boundary, the interior's block solved
        self.boundary = boundary if domain.has_boundary else "neumann"
        self._interior = self._dirichlet_solve = None
        if self.boundary == "average":
            interior = np.flatnonzero(~np.asarray(domain.boundary))
            if interior.size:
                self._interior = interior
                self._dirichlet_solve, _ = factorize(H[interior][:, interior].tocsr(), "auto", dim=domain.dim)
        # C is singular (constants); a tiny mass shift makes it definite and
        # changes the compatible right-hand sides by a relative O(eps / lambda_1)
        eps = 1e-11 * float(np.mean(C.diagonal() / M))
        self._poisson_solve, _ = factorize((C + eps * sp.diags(M)).tocsr(), "auto", dim=domain.dim)
        self._labels = domain.component_labels
        self._n_comp = domain.n_components
        # per-face geometry for gradient and divergence
        p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        n = np.cross(p1 - p0, p2 - p0)
        dbl_area = np.linalg.norm(n, axis=1)
        self._normal = n / dbl_area[:, None]
        self._dbl_area = dbl_area
        # edge opposite corner k, counter-clockwise: e_k = p_{k+2} - p_{k+1}
        self._opp = np.stack([p2 - p1, p0 - p2, p1 - p0], axis=1)  # (m, 3, 3)
        self._cot = trifem.cotangents(v, f)  # (m, 3), angle at corner k
        logger.info(
            "heat-method geodesics: %d vertices, t = %.4g (mean edge %.4g), %s heat step (%s boundary), factorised "
            "with %s in %.3f s",
            len(v),
            t,
            h,
            use,
            self.boundary,
            backend,
            time.perf_counter() - t0,
        )

    # ----------------------------------------------------------- internals
    def _check_sources(self, sources):
        s = np.asarray(sources)
        single = s.ndim == 0
        s = np.atleast_1d(s)
        if s.ndim != 1 or s.size == 0 or not np.issubdtype(s.dtype, np.integer):
            raise InputDataError(f"sources must be vertex indices, got {sources!r}")
        if s.min() < 0 or s.max() >= self.n_points:
            raise InputDataError(f"sources must lie in [0, {self.n_points - 1}], got {sources!r}")
        return s.astype(np.int64), single

    def _phi(self, rhs):
        """Heat step, normalised gradient, divergence and Poisson solve for columns of ``rhs`` (n, k)."""
        f = self._f
        u = self._heat_solve(rhs)
        if u.ndim == 1:
            u = u[:, None]
        if self.boundary == "average":  # Crane et al. 3.2.1: the mean of the Neumann and Dirichlet steps
            u_d = np.zeros_like(u)
            if self._interior is not None:
                sol = self._dirichlet_solve(np.ascontiguousarray(rhs[self._interior]))
                u_d[self._interior] = sol if sol.ndim == 2 else sol[:, None]
            u = 0.5 * (u + u_d)
        k = u.shape[1]
        # grad u on every face: (1 / 2A) sum_c u_c N x e_c     -> (m, k, 3)
        ne = np.cross(self._normal[:, None, :], self._opp)  # (m, 3, 3): N x e_c
        uf = u[f]  # (m, 3, k)
        grad = np.einsum("mck,mcd->mkd", uf, ne) / self._dbl_area[:, None, None]
        norm = np.linalg.norm(grad, axis=2, keepdims=True)
        X = -np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 0)
        # integrated divergence at corner c: 1/2 [cot_{c+2} (p_{c+1}-p_c).X + cot_{c+1} (p_{c+2}-p_c).X]
        div = np.zeros((self.n_points, k))
        v = self._v
        for c in range(3):
            pc, p1, p2 = v[f[:, c]], v[f[:, (c + 1) % 3]], v[f[:, (c + 2) % 3]]
            term = self._cot[:, (c + 2) % 3, None] * np.einsum("md,mkd->mk", p1 - pc, X)
            term += self._cot[:, (c + 1) % 3, None] * np.einsum("md,mkd->mk", p2 - pc, X)
            np.add.at(div, f[:, c], 0.5 * term)
        # make the right-hand side compatible (zero sum on every component)
        b = -div
        if self._n_comp == 1:
            b -= np.outer(self._mass, b.sum(axis=0) / self._mass.sum())
        else:
            for comp in range(self._n_comp):
                sel = self._labels == comp
                b[sel] -= np.outer(self._mass[sel], b[sel].sum(axis=0) / self._mass[sel].sum())
        phi = self._poisson_solve(np.ascontiguousarray(b))
        if phi.ndim == 1:
            phi = phi[:, None]
        return phi, u

    def _finish(self, phi, u, anchors):
        """Shift so that the anchors are at 0, clip rounding below 0, inf where no heat arrived."""
        phi = phi - anchors
        np.maximum(phi, 0.0, out=phi)
        if self._n_comp > 1:
            for comp in range(self._n_comp):
                sel = self._labels == comp
                reached = np.any(u[sel] != 0, axis=0)
                phi[np.ix_(sel, ~reached)] = np.inf
        return phi

    # -------------------------------------------------------------- public
    def distance(self, sources, *, chunk: int = 32) -> np.ndarray:
        """Geodesic distance from each source separately.

        Parameters
        ----------
        sources : int or array_like of int, shape (s,)
            Vertex indices.
        chunk : int
            Sources solved together (memory ``~ 10 * faces * chunk`` floats).

        Returns
        -------
        ndarray, shape (n,) for one source or (n, s)
            Distances (length units); 0 at the source, ``inf`` on pieces the
            source is not on.
        """
        src, single = self._check_sources(sources)
        out = np.empty((self.n_points, src.size))
        for lo in range(0, src.size, max(1, int(chunk))):
            s = src[lo : lo + chunk]
            rhs = np.zeros((self.n_points, s.size))
            rhs[s, np.arange(s.size)] = 1.0
            phi, u = self._phi(rhs)
            out[:, lo : lo + s.size] = self._finish(phi, u, phi[s, np.arange(s.size)])
        return out[:, 0] if single else out

    def distance_to_set(self, sources) -> np.ndarray:
        """Geodesic distance to the nearest of several sources, ``(n,)`` (length units).

        One heat solve from all sources at once; the field is shifted so that
        its smallest value on the sources is 0.
        """
        src, _ = self._check_sources(sources)
        rhs = np.zeros((self.n_points, 1))
        rhs[src, 0] = 1.0
        phi, u = self._phi(rhs)
        return self._finish(phi, u, phi[src, 0].min())[:, 0]


def geodesic_distance(domain: SurfaceDomain, sources, *, t: float | None = None, heat_operator: str = "auto",
                      boundary: str = "neumann") -> np.ndarray:
    """Heat-method geodesic distance on a triangle surface.

    Parameters
    ----------
    domain : Domain
        Surface domain.
    sources : int or array_like of int, shape (s,)
        Source vertices; each gets its own distance field.
    t : float, optional
        Diffusion time (length^2); default the mean edge length squared.
    heat_operator : {'auto', 'cotan', 'robust'}
        See :class:`HeatGeodesicSolver`.
    boundary : {'neumann', 'average'}
        The heat step's condition on a boundary (see :class:`HeatGeodesicSolver`).

    Returns
    -------
    ndarray, shape (n,) for one source or (n, s)
        Distances in length units.  The two sparse factorisations are done
        once and reused for every source; keep a :class:`HeatGeodesicSolver`
        to reuse them across calls.
    """
    return HeatGeodesicSolver(domain, t=t, heat_operator=heat_operator, boundary=boundary).distance(sources)
