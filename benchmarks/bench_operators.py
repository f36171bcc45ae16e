"""The operator pairs of every kind of domain: which is monotone, and what accuracy each costs.

For the README's operator table (issue 25).  Surfaces: the first 50 nonzero
eigenvalues of a sphere (analytic ``l(l+1)``), a hippocampus-like surface and
fsaverage5's pial surface (against the FEM pair on the same surface subdivided
twice, 16x the triangles, whose eigenvalues are within about 0.1 % of the
limit there), for the default pair (intrinsic Delaunay weights, lumped mass),
the FEM pair (cotan, consistent mass) and cotan with the lumped mass; and the
smallest value of a smoothed unit impulse (as a fraction of its peak) at a
bandwidth below the edge length.  Tets: the first nine Dirichlet eigenvalues of
the unit ball, meshed from the voxelised ball at the tet tests' radii, for the
default pair (moment-matched monotone weights, lumped mass), the FEM pair and
the FEM weights with the wrong-signed ones dropped.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_operators.py [--rows surfaces,tets] [--out FILE]

Prints one JSON object per row.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp

import hksmooth as hk

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "examples"))

N_MODES = 50
BALL_DIRICHLET = np.array([9.8696044] + [20.1907286] * 3 + [33.2174564] * 5)


def _surfaces():
    import pyvista as pv
    from bench_surface import surface_10k
    from sample_surfaces import hippocampus

    s = pv.Icosphere(radius=1.0, nsub=4)
    yield "sphere (2,562 vertices)", np.asarray(s.points, float), np.asarray(s.regular_faces), "analytic"
    v, f, _ = hippocampus(nsub=4)
    yield f"hippocampus-like ({len(v):,} vertices)", v, f, "subdivided"
    name, v, f = surface_10k()
    yield f"{name} ({len(v):,} vertices)", v, f, "subdivided"


def _sphere_eigenvalues(k):
    lam = []
    l = 1
    while len(lam) < k:
        lam += [l * (l + 1)] * (2 * l + 1)
        l += 1
    return np.array(lam[:k], dtype=float)


def _nonzero_eigenvalues(dom, lumped=None, k=N_MODES):
    lam = hk.compute_eigenbasis(dom, k + dom.n_components, lumped=lumped).eigenvalues
    return lam[dom.n_components : dom.n_components + k]


def _impulse_min(dom, lumped=None):
    """Smallest value of smoothed unit impulses at 20 vertices, relative to each one's peak, at a sigma
    of a quarter of the squared mean edge length (the operators' negative weights show most there)."""
    v, f = dom.points, dom.faces
    h2 = float(np.mean(np.sum((v[f[:, 0]] - v[f[:, 1]]) ** 2, axis=1)))
    rng = np.random.default_rng(0)
    X = np.zeros((dom.n_points, 20))
    X[rng.choice(dom.n_points, 20, replace=False), np.arange(20)] = 1.0
    Y = hk.heat_kernel_smooth(X, dom, 0.25 * h2, method="exact", lumped=lumped, tol=1e-10)
    return float((Y.min(axis=0) / Y.max(axis=0)).min())


def row_surfaces():
    from bench_surface import _subdivide

    rows = []
    for name, v, f, ref_kind in _surfaces():
        t0 = time.perf_counter()
        if ref_kind == "analytic":
            ref = _sphere_eigenvalues(N_MODES)
        else:
            vs, fs = _subdivide(v, f, 2)
            ref = _nonzero_eigenvalues(hk.Domain.from_mesh(vs, fs, laplacian="cotan"))
        pairs = {
            "robust+lumped (default)": (hk.Domain.from_mesh(v, f), None),
            "cotan+consistent (FEM)": (hk.Domain.from_mesh(v, f, laplacian="cotan"), False),
            "cotan+lumped": (hk.Domain.from_mesh(v, f, laplacian="cotan"), True),
        }
        for label, (dom, lumped) in pairs.items():
            lam = _nonzero_eigenvalues(dom, lumped)
            err = np.abs(lam / ref - 1)
            row = {"row": "surface", "surface": name, "pair": label, "monotone": dom.is_monotone(lumped=lumped),
                   "median_rel_error": round(float(np.median(err)), 5), "max_rel_error": round(float(err.max()), 5),
                   "impulse_min_over_peak": _impulse_min(dom, lumped), "reference": ref_kind,
                   "seconds": round(time.perf_counter() - t0, 1)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def _ball_mask(R, pad=1):
    n = 2 * R + 2 * pad + 1
    c = np.arange(n) - (n - 1) / 2
    X, Y, Z = np.meshgrid(c, c, c, indexing="ij")
    affine = np.diag([1.0 / R, 1.0 / R, 1.0 / R, 1.0])
    affine[:3, 3] = c[0] / R
    return X**2 + Y**2 + Z**2 <= R**2, affine


def _dropped(dom):
    """The FEM stiffness with its wrong-signed (positive) off-diagonal entries set to 0, rows re-summed."""
    C = sp.coo_matrix(dom.stiffness())
    keep = (C.row != C.col) & (C.data < 0)
    W = sp.coo_matrix((-C.data[keep], (C.row[keep], C.col[keep])), shape=C.shape).tocsr()
    return (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsr()


def row_tets(repeats=2):
    from scipy.sparse.linalg import eigsh

    rows = []
    for rep in range(repeats):
        for R in (4, 6, 9):
            mask, affine = _ball_mask(R)
            fem = hk.Domain.from_mask_tetra(mask, affine=affine, cache=False, num_threads=1, laplacian="fem")
            t0 = time.perf_counter()
            mono = hk.Domain.from_tets(fem.points, fem.tets, quality=fem.quality)
            fit_seconds = time.perf_counter() - t0
            free = np.flatnonzero(~fem.boundary)
            D = sp.diags(fem.point_masses).tocsr()

            def eig(C, M):
                C, M = C[free][:, free], M[free][:, free]
                return np.sort(eigsh(C, 9, M, sigma=0, which="LM", return_eigenvectors=False))

            errors = {
                "fem+consistent (FEM)": np.abs(eig(fem.stiffness(), fem.mass(False)) / BALL_DIRICHLET - 1),
                "monotone+lumped (default)": np.abs(eig(mono.stiffness(), D) / BALL_DIRICHLET - 1),
                "fem weights >= 0 dropped+lumped": np.abs(eig(_dropped(fem), D) / BALL_DIRICHLET - 1),
            }
            base = errors["fem+consistent (FEM)"]
            for label, err in errors.items():
                row = {"row": "tet ball", "radius_voxels": R, "repeat": rep, "n_vertices": fem.n_points,
                       "pair": label, "lambda1_rel_error": round(float(err[0]), 5),
                       "mean_rel_error_9": round(float(err.mean()), 5),
                       "max_ratio_to_fem": round(float(np.max(err / base)), 3),
                       "fit_seconds": round(fit_seconds, 2) if label.startswith("monotone") else None}
                print(json.dumps(row), flush=True)
                rows.append(row)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="surfaces,tets")
    ap.add_argument("--out", help="also write the rows as JSON here")
    args = ap.parse_args()
    rows = []
    for name in args.rows.split(","):
        rows += {"surfaces": row_surfaces, "tets": row_tets}[name]()
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
