"""Communities of a graph from its heat-kernel embedding (Xiao, Wilson and Hancock)
================================================================================


A planted-partition graph (stochastic block model, fixed seed): three blocks
of 60 nodes, an edge inside a block with probability ``p_in``, across with
``p_out``.  Every node is embedded as ``y(x) = (exp(-t lambda_j / 2)
psi_j(x))_j`` (``hksmooth.heat_kernel_embedding``, ``L = D - W``, unit mass,
the full basis), so that Euclidean distances between embedded nodes are
heat-kernel distances; k-means of the embedded nodes
(``hksmooth.heat_kernel_clusters``) gives the communities, scored by the
adjusted Rand index against the planted blocks.  The time is
``t = 2 / lambda_1`` (the first non-zero eigenvalue): modes far above
``lambda_1`` (the noise) are damped.

The figure (``examples/output/graph_embedding.png``): the classical MDS map of
the heat-kernel distances coloured by planted block, the same map coloured by
the recovered cluster, and the ARI as the signal-to-noise ratio
``(a - b)^2 / (a + 2 b)`` (mean degrees ``a`` inside, ``b`` to each other
block) grows from 0 through the detectability threshold 1.

Usage::

    python examples/plot_graph_embedding.py                 # examples/output/graph_embedding.png
    python examples/plot_graph_embedding.py --out /tmp/g.png --block-size 40
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import hksmooth as hk
from hksmooth.datasets import planted_partition

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()

DEFAULT_OUT = HERE / "output" / "graph_embedding.png"
N_BLOCKS = 3


def snr(block_size, p_in, p_out, k=N_BLOCKS):
    """Signal-to-noise ratio of a symmetric k-block model: ``(a - b)^2 / (a + (k - 1) b)``."""
    a, b = block_size * p_in, block_size * p_out
    return (a - b) ** 2 / (a + (k - 1) * b)


def embed_and_cluster(block_size, p_in, p_out, seed=0):
    W, blocks = planted_partition([block_size] * N_BLOCKS, p_in, p_out, seed=seed)
    domain = hk.Domain.from_graph(W)
    basis = hk.compute_eigenbasis(domain, domain.n_points, dense=True)
    lam = basis.eigenvalues
    t = 2.0 / lam[lam > 0][0]          # the first non-zero eigenvalue (one zero per connected piece)
    labels = hk.heat_kernel_clusters(basis, t, N_BLOCKS, seed=seed)
    return basis, t, blocks, labels, hk.adjusted_rand_index(blocks, labels), domain.n_components


def main(argv=None):
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="output PNG")
    ap.add_argument("--block-size", type=int, default=60, help="nodes per block (default 60)")
    ap.add_argument("--p-in", type=float, default=0.25)
    ap.add_argument("--p-out", type=float, default=0.025)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    n = args.block_size
    basis, t, blocks, labels, ari, pieces = embed_and_cluster(n, args.p_in, args.p_out, args.seed)
    D = hk.heat_kernel_distance(basis, t)
    # name each cluster after the block it overlaps most, so that the two panels share colours
    from scipy.optimize import linear_sum_assignment

    overlap = np.zeros((N_BLOCKS, N_BLOCKS))
    np.add.at(overlap, (labels, blocks), 1)
    rows, cols = linear_sum_assignment(-overlap)
    labels = cols[np.argsort(rows)][labels]
    xy, _ = hk.classical_mds(0.5 * (D + D.T), 2)
    print(f"planted partition: {N_BLOCKS} blocks x {n} nodes, p_in {args.p_in}, p_out {args.p_out}, "
          f"SNR {snr(n, args.p_in, args.p_out):.2f}, {pieces} connected piece(s)")
    print(f"t = 2 / lambda_1 = {t:.4g}: adjusted Rand index {ari:.3f}")

    # ARI across the detectability threshold: fixed mean degree, p_out from 0 to p_in
    mean_degree = n * (args.p_in + (N_BLOCKS - 1) * args.p_out)
    sweep = []
    for ratio in np.linspace(0.0, 1.0, 11):           # p_out / p_in
        p_in = mean_degree / (n * (1 + (N_BLOCKS - 1) * ratio))
        p_out = ratio * p_in
        _, _, _, _, a, _ = embed_and_cluster(n, p_in, p_out, args.seed)
        sweep.append((snr(n, p_in, p_out), a))
        print(f"  p_out / p_in = {ratio:.1f}: SNR {sweep[-1][0]:7.2f}, ARI {a:.3f}")
    sweep = np.array(sweep)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))
    for ax, colour, title in ((axes[0], blocks, "planted blocks"), (axes[1], labels, f"clusters (ARI {ari:.3f})")):
        ax.scatter(xy[:, 0], xy[:, 1], c=colour, cmap="tab10", vmin=0, vmax=9, s=18, edgecolor="k", linewidth=0.3)
        ax.set_title(f"MDS of heat-kernel distances, t = {t:.3g}: {title}")
        ax.set_xlabel("MDS 1")
        ax.set_ylabel("MDS 2")
        ax.set_aspect("equal", adjustable="datalim")
    ax = axes[2]
    ax.semilogx(np.maximum(sweep[:, 0], 1e-2), sweep[:, 1], "o-")
    ax.axvline(1.0, color="grey", ls="--", label="detectability threshold (SNR = 1)")
    ax.set_xlabel("signal-to-noise ratio (a - b)^2 / (a + 2b)")
    ax.set_ylabel("adjusted Rand index")
    ax.set_title(f"mean degree {mean_degree:.1f}, {N_BLOCKS} x {n} nodes")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
