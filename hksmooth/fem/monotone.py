"""A monotone stiffness for tetrahedral meshes: non-negative edge weights matched to the FEM's moments.

The P1 (cotan) stiffness of a tetrahedral mesh has positive off-diagonal
entries wherever the dihedral angles opposite an edge are obtuse enough (17-19 %
of the entries of fTetWild meshes of masks), so ``exp(-sigma A^-1 C)`` is not
entrywise non-negative and the maximum principle fails.  Unlike triangle
meshes, no intrinsic flip fixes this in 3D (even Delaunay tetrahedralisations
have such edges).  Dropping the wrong-signed entries into the diagonal gives an
M-matrix, but an inconsistent one: the Dirichlet ``lambda_1`` of the unit ball
is then 5-7 % high where the FEM pair is 1.7 % off.

What makes a stiffness consistent is its moments at each vertex ``i``: with
edge weights ``w_ij`` (``C_ij = -w_ij``),

* ``sum_j w_ij (x_j - x_i)``, which reproduces linear functions
  (``C x = `` the boundary flux of a linear field, 0 inside), and
* ``sum_j w_ij (x_j - x_i)(x_j - x_i)^T``, whose trace against a Hessian is
  ``-C`` applied to a quadratic (``2 m_i I`` for the Laplacian in the bulk).

:func:`moment_matched_stiffness` chooses non-negative weights on the mesh's
edges whose first and second moments are, in least squares, those of the FEM
stiffness (per vertex, scaled by the vertex's lumped mass), by an accelerated
projected-gradient (FISTA) solve of the bound-constrained least-squares
problem, started from the FEM weights with the wrong-signed ones set to 0.  The
result is an M-matrix with zero row sums: with the lumped mass a monotone pair.
Measured on the fTetWild meshes of the voxelised unit ball at the tet tests'
resolutions (radius 4, 6 and 9 voxels), the first nine Dirichlet eigenvalues
are within 0.4-1.4x the FEM pair's error (``tests/test_tetra.py``).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import scipy.sparse as sp

__all__ = ["moment_matched_stiffness", "MAX_ITERATIONS", "fit_settings"]

logger = logging.getLogger(__name__)

#: most projected-gradient iterations (the fit stops changing after about 200 on the test meshes)
MAX_ITERATIONS = 600
#: stop when an iteration changes the residual norm by less than this fraction
RTOL = 1e-7
#: every mesh edge keeps at least this fraction of the mean weight, so that the operator's graph is the
#: mesh's (no vertex is cut off by a weight of exactly 0)
WEIGHT_FLOOR = 1e-6

_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))

#: the version of the fit; raise it whenever the fit changes (it is part of the cache key)
FIT_FORMAT = 1


def fit_settings() -> dict:
    """What a fit depends on besides the mesh (part of the cache key of :meth:`hksmooth.TetDomain.from_tets`)."""
    return {"format": FIT_FORMAT, "max_iterations": MAX_ITERATIONS, "rtol": RTOL, "weight_floor": WEIGHT_FLOOR}


def moment_matched_stiffness(vertices, stiffness, masses):
    """Non-negative edge weights with the first and second vertex moments of ``stiffness``.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
    stiffness : scipy.sparse matrix, shape (n, n)
        The FEM stiffness (symmetric, zero row sums); its stored off-diagonal
        entries are the edges that may carry weight.
    masses : ndarray, shape (n,)
        Lumped vertex masses (the scale of each vertex's equations).

    Returns
    -------
    stiffness : scipy.sparse.csr_matrix, shape (n, n)
        Symmetric, zero row sums, no positive off-diagonal entry.
    info : dict
        ``residual`` (relative, of the moment equations), ``fem_residual``
        (the same for the FEM weights with the wrong-signed ones dropped),
        ``iterations``, ``seconds``.
    """
    t0 = time.perf_counter()
    v = np.asarray(vertices, dtype=float)
    m = np.asarray(masses, dtype=float)
    n = len(v)
    upper = sp.triu(sp.csr_matrix(stiffness), k=1).tocoo()
    i, j = upper.row.astype(np.int64), upper.col.astype(np.int64)
    w_fem = -upper.data
    n_edges = i.size
    d = v[j] - v[i]
    h = float(np.sqrt((d * d).sum(axis=1)).mean()) if n_edges else 1.0
    dd = np.stack([d[:, a] * d[:, b] for a, b in _PAIRS], axis=1)
    # the FEM's moments at every vertex (the targets), and the matrix of the moments of weights w
    first = np.zeros((n, 3))
    np.add.at(first, i, w_fem[:, None] * d)
    np.add.at(first, j, -w_fem[:, None] * d)
    second = np.zeros((n, 6))
    np.add.at(second, i, w_fem[:, None] * dd)
    np.add.at(second, j, w_fem[:, None] * dd)
    s1, s2 = h / m, 1.0 / m  # first moments ~ m / h, second ~ m: both scaled to O(1)
    rows, vals = [], []
    edge = np.arange(n_edges)
    for c in range(3):
        rows += [c * n + i, c * n + j]
        vals += [d[:, c] * s1[i], -d[:, c] * s1[j]]
    for c in range(6):
        rows += [(3 + c) * n + i, (3 + c) * n + j]
        vals += [dd[:, c] * s2[i], dd[:, c] * s2[j]]
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.tile(edge, 18))), shape=(9 * n, n_edges))
    b = np.concatenate([(first * s1[:, None]).T.ravel(), (second * s2[:, None]).T.ravel()])
    w0 = np.maximum(w_fem, 0.0)
    w, iterations = _nnls_fista(A, b, w0)
    w = w + WEIGHT_FLOOR * float(w.mean() if w.size else 0.0)
    norm_b = float(np.linalg.norm(b)) or 1.0
    info = {
        "residual": float(np.linalg.norm(A @ w - b)) / norm_b,
        "fem_residual": float(np.linalg.norm(A @ w0 - b)) / norm_b,
        "iterations": iterations,
        "seconds": time.perf_counter() - t0,
    }
    W = sp.coo_matrix((w, (i, j)), shape=(n, n)).tocsr()
    W = (W + W.T).tocsr()
    C = (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()
    C.sort_indices()
    logger.info(
        "moment-matched monotone stiffness: %d edges, moment residual %.3g (FEM with its %d wrong-signed "
        "weights dropped: %.3g), %d iterations, %.2f s",
        n_edges, info["residual"], int(np.count_nonzero(w_fem < 0)), info["fem_residual"], iterations,
        info["seconds"],
    )
    return C, info


def _nnls_fista(A, b, x0):
    """``argmin ||A x - b||`` over ``x >= 0`` by FISTA with column scaling, from ``x0 >= 0``."""
    norms = np.sqrt(np.asarray(A.multiply(A).sum(axis=0)).ravel())
    norms[norms == 0] = 1.0
    As = (A @ sp.diags(1.0 / norms)).tocsr()
    At = As.T.tocsr()
    # the Lipschitz constant of the gradient, ||As||^2, by power iteration (with a margin)
    z = np.random.default_rng(0).random(As.shape[1]) + 0.5
    lip = 1.0
    for _ in range(30):
        z = At @ (As @ z)
        lip = float(np.linalg.norm(z))
        if lip == 0:
            return x0, 0
        z /= lip
    lip *= 1.1
    x = x0 * norms
    y = x.copy()
    t = 1.0
    previous = math.inf
    it = 0
    for it in range(1, MAX_ITERATIONS + 1):
        r = As @ y - b
        x_new = np.maximum(y - (At @ r) / lip, 0.0)
        t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
        y = x_new + ((t - 1.0) / t_new) * (x_new - x)
        x, t = x_new, t_new
        if it % 20 == 0:
            res = float(np.linalg.norm(As @ x - b))
            if abs(previous - res) <= RTOL * max(res, 1e-300):
                break
            previous = res
    return x / norms, it
