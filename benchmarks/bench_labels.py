"""Labelled voxel domain (issue 14 part 1), exact method: the stencil with the cut correction against CSR.

100^3 grid, a ball of radius 48 cut into the Voronoi cells of 50 random seeds (48 labels inside the
ball), one signal, sigma 4, tol 1e-8; both operators on the same labelled domain, best of 3 applies.
Run: PYTHONPATH=. python benchmarks/bench_labels.py
"""
import time, numpy as np
from scipy.spatial import cKDTree
from hksmooth import Domain
from hksmooth.solvers.exact import ExactHeatSmoother
rng = np.random.default_rng(0)
n = 100
zz, yy, xx = np.mgrid[:n, :n, :n]
ball = (xx - 49.5)**2 + (yy - 49.5)**2 + (zz - 49.5)**2 < 48**2
pts = np.column_stack(np.nonzero(ball))
_, idx = cKDTree(rng.uniform(5, 95, size=(50, 3))).query(pts)
lab = np.zeros((n, n, n), np.int64); lab[tuple(pts.T)] = idx + 1
f = rng.standard_normal(int(ball.sum()))
sigma = 4.0
for conn in (6, 26):
    for bc in ("neumann", "dirichlet"):
        res = {}
        for kind in ("stencil", "csr"):
            dom = Domain.from_mask(ball, labels=lab, connectivity=conn)
            ex = ExactHeatSmoother(dom, bc=bc, operator=kind)
            t = time.perf_counter(); ex.lambda_max; tb = time.perf_counter() - t
            out, info = ex.apply(f, sigma, tol=1e-8)
            ts = []
            for _ in range(3):
                t = time.perf_counter(); ex.apply(f, sigma, tol=1e-8); ts.append(time.perf_counter() - t)
            res[kind] = out
            print(f"conn {conn:2d} {bc:9s} {kind:7s}: {dom.n_points} voxels, {dom.n_labels} labels: operator built in "
                  f"{tb:.2f} s, apply (degree {info.degree}) best of 3 {min(ts):.3f} s")
        print(f"   max |stencil - csr| = {np.abs(res['stencil'] - res['csr']).max():.1e}")
