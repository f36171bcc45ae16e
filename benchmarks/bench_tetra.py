"""Tetrahedral domains: meshing time, tet count, quality and a 100-mode eigen-solve.

Prints JSON.  For the shipped vessel sample (96^3, 1 mm, 7 pieces) and an
L-shaped block (``--lshape N``: an ``N x N x N/2`` box of 1 mm voxels minus
the quadrant ``i, j >= N/2``), it reports:

* ``meshing``: wall and CPU seconds of :meth:`hksmooth.Domain.from_mask_tetra`
  without the cache (marching cubes, smoothing, pytetwild in its child
  process, orientation, checks, transfer weights, the monotone fit), of a
  call that reads the mesh from the cache but fits the monotone stiffness
  again, and of one that reads both;
* ``mesh``: vertex and tet counts, pieces, volume against the voxel volume,
  dihedral-angle range, obtuse dihedral angles and negative cotan weights
  (pytetwild output varies from run to run: counts are indicative);
* ``eigen``: seconds for ``--k`` Neumann and Dirichlet modes of the tet
  domain (consistent mass) and, for comparison, Neumann modes of the voxel
  graph of the same mask, with the first nonzero eigenvalues of both.

CPU seconds include child processes (pytetwild runs in one), so on a shared
machine they are the steadier figure.

    python benchmarks/bench_tetra.py [--k 100] [--edge-length 1.5] [--threads 1] [--lshape 32] [--ball 28]

``--ball R`` adds a voxelised ball of radius ``R`` voxels (R = 28: about
47,000 vertices).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import nibabel as nib
import numpy as np

import hksmooth as hk

HERE = Path(__file__).resolve().parent
DATA = HERE.parent / "examples" / "data"


def _cpu():
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _timed(fn):
    w0, c0 = time.perf_counter(), _cpu()
    out = fn()
    return out, time.perf_counter() - w0, _cpu() - c0


def _cases(lshape: int, ball: int | None):
    img = nib.load(str(DATA / "vessels_mask.nii.gz"))
    yield "vessels", np.asanyarray(img.dataobj) > 0, img.affine
    n = lshape
    m = np.ones((n, n, max(2, n // 2)), bool)
    m[n // 2 :, n // 2 :, :] = False
    yield f"lshape_block_{n}", m, np.eye(4)
    if ball:
        g = np.indices((2 * ball + 3,) * 3) - (ball + 1)
        yield f"ball_{ball}", (g**2).sum(axis=0) <= ball * ball, np.eye(4)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=100, help="eigenmodes (default 100)")
    ap.add_argument("--edge-length", type=float, help="tet edge length, mm (default 1.5 voxels)")
    ap.add_argument("--threads", type=int, default=1, help="pytetwild threads (0: all cores; default 1)")
    ap.add_argument("--lshape", type=int, default=32, help="side of the L-shaped block, voxels (default 32)")
    ap.add_argument("--ball", type=int, help="also a voxelised ball of this radius, voxels")
    args = ap.parse_args()
    results = {
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
        "n_eigs": args.k,
        "pytetwild_threads": args.threads,
        "cases": {},
    }
    for name, mask, affine in _cases(args.lshape, args.ball):
        with tempfile.TemporaryDirectory() as cache:
            kw = dict(affine=affine, edge_length=args.edge_length, num_threads=args.threads, cache_dir=cache)
            dom, wall, cpu = _timed(lambda: hk.Domain.from_mask_tetra(mask, **kw))
            shutil.rmtree(Path(cache) / "monotone", ignore_errors=True)
            _, wall_fit, _ = _timed(lambda: hk.Domain.from_mask_tetra(mask, **kw))
            _, wall_cached, _ = _timed(lambda: hk.Domain.from_mask_tetra(mask, **kw))
        q = dom.quality
        voxel_volume = float(mask.sum() * abs(np.linalg.det(np.asarray(affine)[:3, :3])))
        case = {
            "n_voxels": int(mask.sum()),
            "meshing": {"wall_s": wall, "cpu_s": cpu, "mesh_from_cache_wall_s": wall_fit,
                        "from_cache_wall_s": wall_cached},
            "mesh": {
                "n_vertices": q.n_vertices,
                "n_tets": q.n_tets,
                "n_boundary_vertices": int(dom.boundary.sum()),
                "n_pieces": dom.n_components,
                "volume": q.volume,
                "voxel_volume": voxel_volume,
                "min_dihedral_deg": q.min_dihedral_deg,
                "max_dihedral_deg": q.max_dihedral_deg,
                "n_obtuse_dihedral": q.n_obtuse_dihedral,
                "n_negative_weights": q.n_negative_weights,
                "mask_voxels_inside_tets": float(dom.transfer.inside.mean()),
            },
            "eigen": {},
        }
        for bc in ("neumann", "dirichlet"):
            basis, wall, cpu = _timed(lambda: hk.compute_eigenbasis(dom, args.k, bc=bc))
            lam = basis.eigenvalues
            case["eigen"][f"tet_{bc}"] = {
                "wall_s": wall,
                "cpu_s": cpu,
                "n_modes": basis.n_eigs,
                "first_nonzero": float(lam[lam > 1e-8][0]),
                "last": float(lam[-1]),
                "max_residual": float(basis.residuals.max()),
            }
        vox = hk.Domain.from_mask(mask, affine=affine)
        basis, wall, cpu = _timed(lambda: hk.compute_eigenbasis(vox, args.k, bc="neumann"))
        lam = basis.eigenvalues
        case["eigen"]["voxel_neumann"] = {
            "wall_s": wall,
            "cpu_s": cpu,
            "n_points": vox.n_points,
            "n_modes": basis.n_eigs,
            "first_nonzero": float(lam[lam > 1e-8][0]),
            "last": float(lam[-1]),
        }
        results["cases"][name] = case
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
