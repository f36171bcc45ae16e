"""Independent references for the TFCE tests: explicit neighbour lists and a breadth-first search."""

from __future__ import annotations

import itertools
from collections import deque

import numpy as np


def grid_neighbours(mask, connectivity):
    """Explicit neighbour lists of a mask's voxels for 6/18/26 (3D) or 4/8 (2D) connectivity."""
    idx = -np.ones(mask.shape, dtype=int)
    idx[mask] = np.arange(int(mask.sum()))
    order = {4: 1, 6: 1, 8: 2, 18: 2, 26: 3}[connectivity]  # max number of nonzero offset components
    offsets = [o for o in itertools.product((-1, 0, 1), repeat=mask.ndim) if 0 < sum(map(abs, o)) <= order]
    nbrs = [[] for _ in range(int(mask.sum()))]
    for v in np.argwhere(mask):
        for o in offsets:
            w = v + np.array(o)
            if np.all(w >= 0) and np.all(w < mask.shape) and mask[tuple(w)]:
                nbrs[idx[tuple(v)]].append(idx[tuple(w)])
    return nbrs


def mesh_neighbours(n_vertices, faces):
    """Neighbour lists of a triangle mesh's vertices (its edges)."""
    nbrs = [set() for _ in range(n_vertices)]
    for a, b in itertools.combinations(range(3), 2):
        for i, j in zip(faces[:, a], faces[:, b]):
            nbrs[i].add(j)
            nbrs[j].add(i)
    return [sorted(s) for s in nbrs]


def brute_tfce(stat, nbrs, weights, E, H, dh):
    """TFCE by a breadth-first search of {stat >= h} at every threshold h = k dh (k = 1, 2, ...)."""
    n = len(stat)
    out = np.zeros(n)
    k = 1
    eps = 1e-9 * dh  # the library's convention: s >= h - 1e-9 dh counts as above h
    while k * dh <= max(stat) + eps:
        h = k * dh
        above = [s >= h - eps for s in stat]
        seen = [False] * n
        for start in range(n):
            if not above[start] or seen[start]:
                continue
            comp, queue = [], deque([start])
            seen[start] = True
            while queue:
                v = queue.popleft()
                comp.append(v)
                for w in nbrs[v]:
                    if above[w] and not seen[w]:
                        seen[w] = True
                        queue.append(w)
            ext = sum(weights[v] for v in comp)
            for v in comp:
                out[v] += ext**E * h**H * dh
        k += 1
    return out
