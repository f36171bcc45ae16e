"""Shape retrieval and classification with bags of heat-kernel-signature features (Shape Google)
=============================================================================================


The shapes are generated offline (``hksmooth.datasets.deformed_shapes``, fixed
seed): nine classes (spheres with one to six arms, and a torus), each shape
a near-isometric deformation of its class's base shape (arms articulated,
the whole bent, stretched by a few percent, noise along the normals, a random
rigid motion).  The pipeline:

1. an eigenbasis per shape (cotan, lumped mass);
2. HKS descriptors at the Shape Google times ``10 * 1.32^(i-1)``, ``i = 1..6``,
   for a shape of area 1000 (scaled by each shape's area: scale invariance),
   unit 2-norm (``hksmooth.hks_descriptors``);
3. a vocabulary of 32 words by k-means over all shapes' descriptors (no labels);
4. one bag of features per shape (soft assignment, integrated over the area);
5. leave-one-out 11-nearest-neighbour classification (L1 distance), the
   precision-recall curves of leave-one-out retrieval per class, the mean
   average precision, and a classical MDS map of the shapes.

The figure (``examples/output/shape_retrieval.png``): one shape of every
class, the precision-recall curves, the MDS map of the bags, and the
confusion matrix of the classifier.

Usage::

    python examples/plot_shape_retrieval.py              # 9 classes x 10 shapes, about 15-30 s
    python examples/plot_shape_retrieval.py --n-per-class 4 --out /tmp/r.png
    python examples/make_shape_dataset.py --out shapes/  # the meshes, for `hksmooth retrieval`
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import hksmooth as hk

try:
    HERE = Path(__file__).resolve().parent
except NameError:  # sphinx-gallery runs the script in its folder, without __file__
    HERE = Path.cwd()

DEFAULT_OUT = HERE / "output" / "shape_retrieval.png"


def main(argv=None):
    ap = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="output PNG")
    ap.add_argument("--n-per-class", type=int, default=10, help="shapes per class (default 10)")
    ap.add_argument("--subdivisions", type=int, default=3, help="icosphere subdivisions (default 3: 642 vertices)")
    ap.add_argument("--n-eigs", type=int, default=100, help="eigenmodes per shape (default 100)")
    ap.add_argument("--n-words", type=int, default=32, help="vocabulary size (default 32)")
    ap.add_argument("--k", type=int, default=11, help="neighbours of the classifier (default 11)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    shapes = hk.datasets.deformed_shapes(args.n_per_class, subdivisions=args.subdivisions, seed=args.seed)
    names = np.array(shapes.class_names)
    labels = names[shapes.labels]
    bases = []
    for v, f in shapes.meshes:
        domain = hk.Domain.from_mesh(v, f)
        bases.append(hk.compute_eigenbasis(domain, min(args.n_eigs, domain.n_points - 3), lumped=True))
    t_basis = time.perf_counter() - t0
    times = hk.shape_google_times()
    bags, vocabulary = hk.shape_bags(bases, times, n_words=args.n_words, seed=args.seed)
    predicted = hk.knn_classify(bags, labels, k=args.k, metric="l1")
    curves = hk.retrieval_precision_recall(bags, labels, metric="l1")
    accuracy = float(np.mean(predicted == labels))
    area = np.median([b.domain.measure for b in bases])
    worst = max(float(np.exp(-times[0] * b.domain.measure / 1000.0 * b.eigenvalues[-1])) for b in bases)
    print(f"{len(shapes)} shapes, {len(names)} classes, median area {area:.1f}: eigenbases in {t_basis:.1f} s; "
          f"descriptor times {times[0]:.3g}..{times[-1]:.3g} at area 1000 "
          f"(truncation weight exp(-t lambda_max) <= {worst:.1e})")
    print(f"leave-one-out {args.k}-NN accuracy (L1): {accuracy:.3f} ({int(np.sum(predicted == labels))}/{len(labels)}; "
          f"chance {1 / len(names):.3f})")
    print(f"mean average precision: {curves.mean_average_precision:.3f}")
    for c, ap_c in zip(curves.classes, curves.class_average_precision):
        print(f"  {c:10s} average precision {ap_c:.3f}")

    D = hk.bag_distances(bags, metric="l1")
    xy, _ = hk.classical_mds(0.5 * (D + D.T), 2)
    confusion = np.zeros((len(names), len(names)), dtype=int)
    index = {str(name): i for i, name in enumerate(curves.classes)}
    for truth, guess in zip(labels, predicted):
        confusion[index[truth], index[guess]] += 1

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # one order and one colour per class in every panel (the sorted labels, matplotlib's default cycle)
    order = [str(c) for c in curves.classes]
    fig = plt.figure(figsize=(15, 10))
    grid = fig.add_gridspec(2, len(order), height_ratios=[1.3, 2.2], hspace=0.05)
    for c, name in enumerate(order):
        ax = fig.add_subplot(grid[0, c], projection="3d")
        v, f = shapes.meshes[int(np.flatnonzero(labels == name)[0])]
        v = v - v.mean(axis=0)
        v = v @ np.linalg.svd(v, full_matrices=False)[2].T      # principal axes (the shapes are randomly rotated)
        ax.plot_trisurf(v[:, 0], v[:, 1], v[:, 2], triangles=f, color=f"C{c % 10}", linewidth=0,
                        antialiased=False, shade=True)
        lim = 0.6 * np.abs(v).max()
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_zlim(-lim, lim)
        ax.view_init(elev=35, azim=-60)
        ax.set_axis_off()
        ax.set_title(name, fontsize=10)
    bottom = grid[1, :].subgridspec(1, 3, wspace=0.3)
    ax = fig.add_subplot(bottom[0, 0])
    hk.plot_precision_recall(curves, ax, title=f"leave-one-out retrieval, mAP {curves.mean_average_precision:.3f}")
    ax = fig.add_subplot(bottom[0, 1])
    for c, name in enumerate(order):
        sel = labels == name
        ax.scatter(xy[sel, 0], xy[sel, 1], color=f"C{c % 10}", s=25, edgecolor="k", linewidth=0.3, label=name)
    ax.set_title("classical MDS of the L1 distances between bags")
    ax.legend(fontsize=7, loc="best")
    ax.set_aspect("equal", adjustable="datalim")
    ax = fig.add_subplot(bottom[0, 2])
    ax.imshow(confusion, cmap="Blues")
    for i in range(len(names)):
        for j in range(len(names)):
            if confusion[i, j]:
                ax.text(j, i, str(confusion[i, j]), ha="center", va="center", fontsize=8,
                        color="white" if confusion[i, j] > confusion.max() / 2 else "black")
    ax.set_xticks(range(len(names)), [str(c) for c in curves.classes], rotation=60, fontsize=7)
    ax.set_yticks(range(len(names)), [str(c) for c in curves.classes], fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(f"{args.k}-NN (L1), leave-one-out accuracy {accuracy:.3f}")
    fig.savefig(out, dpi=100, bbox_inches="tight")
    print(out)
    return 0


if __name__ == "__main__":
    code = main()
    if code:  # a failure ends the script with its code; success runs on (sphinx-gallery executes it)
        sys.exit(code)
