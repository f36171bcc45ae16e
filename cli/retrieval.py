"""``hksmooth retrieval MESHES... --labels LABELS -o PR.csv``: shape retrieval and classification.

Every mesh gets a Laplace-Beltrami eigenbasis and heat-kernel-signature
descriptors at the Shape Google times ``t0 alpha^(i-1)`` (scaled by the mesh's
area over ``--reference-area``, so that the result does not depend on the
meshes' scale); a k-means vocabulary of all descriptors (no labels) gives one
bag of features per mesh.  Then leave-one-out retrieval (precision and recall
at every top-K, per class and overall, mean average precision) and a
leave-one-out k-nearest-neighbour classification.  Writes the curves as CSV
and, unless ``--no-png``, a PNG of them (needs matplotlib).  Everything is read
and checked (labels, outputs) before the first eigen-solve.
"""

from __future__ import annotations

import io
import logging
import time
import warnings
from pathlib import Path

from hksmooth.choices import BOF_PRESETS, DEFAULT_LAPLACIAN, LAPLACIANS, METRICS, PYVISTA_SUFFIXES
from hksmooth.errors import HKSmoothError

from .main import EXIT_OK, UsageError, positive_float, positive_int, register_subcommand
from .surface import build_domain

__all__ = ["build", "run", "MESH_SUFFIXES"]

logger = logging.getLogger("hksmooth")

#: files a folder argument contributes (FreeSurfer geometry has no suffix: list those files)
MESH_SUFFIXES = (".surf.gii", ".gii", ".gii.gz") + PYVISTA_SUFFIXES


def build(p):
    p.description = (
        "Shape retrieval and classification with bags of heat-kernel-signature features (Shape Google): "
        "leave-one-out precision-recall curves per class and overall, mean average precision, and "
        "k-nearest-neighbour accuracy."
    )
    p.epilog = (
        "Example: hksmooth retrieval shapes/ --labels shapes/labels.csv -o shapes_pr.csv "
        "(also writes shapes_pr.png). The labels file has one 'mesh,label' line per mesh (file name, "
        "with or without its suffix)."
    )
    p.add_argument("meshes", nargs="+", help="mesh files, or one folder (its " + ", ".join(MESH_SUFFIXES) + " files)")
    p.add_argument("--labels", required=True, help="CSV/TSV of 'mesh,label' lines (optional header, # comments)")
    p.add_argument("-o", "--output", required=True, help="CSV of the curves: class, rank, precision, recall, average_precision")
    png = p.add_mutually_exclusive_group()
    png.add_argument("--png", help="PNG of the curves (default: the CSV name with .png)")
    png.add_argument("--no-png", action="store_true", help="write no PNG")
    p.add_argument("--n-eigs", type=positive_int, default=100, help="eigenmodes per mesh (default 100)")
    p.add_argument("--laplacian", choices=LAPLACIANS, default=DEFAULT_LAPLACIAN,
                   help=f"surface operators (default {DEFAULT_LAPLACIAN}: intrinsic Delaunay, monotone)")
    p.add_argument("--lumped", action="store_true", help="lumped (diagonal) mass matrix")
    p.add_argument(
        "--preset", choices=tuple(BOF_PRESETS), default="hksmooth",
        help="defaults of the bag of features: hksmooth (32 words, times scaled by the mesh's area, bags that "
        "sum to 1, one k-means run) or seed (the seed's: 10 words, t0 10, alpha 1.32, no area normalisation of "
        "the times or the bags, 10 k-means restarts); the options below override it (default hksmooth)",
    )
    p.add_argument("--t0", type=positive_float, help="first descriptor time (units^2, default 10)")
    p.add_argument("--alpha", type=positive_float, help="ratio of successive times (default 1.32)")
    p.add_argument("--n-times", type=positive_int, help="descriptor times (default 6)")
    p.add_argument(
        "--reference-area",
        type=positive_float,
        help="the times are for a mesh of this area; a mesh of area A uses t * A / reference (default 1000; "
        "none with --preset seed)",
    )
    p.add_argument("--no-area-scaling", action="store_true", help="use the times as given for every mesh")
    p.add_argument("--n-words", type=positive_int, help="vocabulary size (default 32, 10 with --preset seed)")
    p.add_argument("--k", type=positive_int, default=11, help="neighbours of the k-NN classifier (default 11)")
    p.add_argument("--metric", choices=tuple(METRICS), default="l1", help="distance between bags (default l1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the k-means vocabulary (default 0)")
    p.add_argument("--repair", action="store_true", help="remove unreferenced vertices and degenerate faces first")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("-v", "--verbose", action="count", default=0, help="show stage timings (-vv: debug)")


def _mesh_paths(items):
    paths = [Path(x) for x in items]
    if len(paths) == 1 and paths[0].is_dir():
        folder = paths[0]
        found = sorted(q for q in folder.iterdir() if q.is_file() and q.name.lower().endswith(MESH_SUFFIXES))
        if not found:
            raise UsageError(f"hksmooth retrieval: folder {folder} holds no mesh ({', '.join(MESH_SUFFIXES)})")
        return found
    for q in paths:
        if q.is_dir():
            raise UsageError(f"hksmooth retrieval: {q} is a folder; give one folder or a list of mesh files")
        if not q.is_file():
            raise UsageError(f"hksmooth retrieval: mesh {q} does not exist")
    if len({q.resolve() for q in paths}) != len(paths):
        raise UsageError("hksmooth retrieval: a mesh is listed twice")
    return paths


def _stem(path: Path) -> str:
    name = path.name
    for s in MESH_SUFFIXES:
        if name.lower().endswith(s):
            return name[: len(name) - len(s)]
    return name


def _labels_for(paths, labels_path):
    import numpy as np
    from hksmooth.io import load_labels

    table = load_labels(labels_path)
    out, used = [], set()
    for q in paths:
        for key in (q.name, _stem(q), str(q)):
            if key in table:
                out.append(table[key])
                used.add(key)
                break
        else:
            raise UsageError(f"hksmooth retrieval: labels file {labels_path} has no label for mesh {q.name}")
    extra = [k for k in table if k not in used]
    if extra:
        logger.warning("labels file %s: %d names match no mesh (first: %s)", labels_path, len(extra), extra[0])
    return np.asarray(out)


def run(args) -> int:
    import numpy as np
    from hksmooth.analysis.retrieval import (
        knn_classify,
        plot_precision_recall,
        retrieval_precision_recall,
        shape_bags,
        shape_google_times,
    )
    from hksmooth.io import atomic_write, check_output_path, load_surface, save_table
    from hksmooth.io.files import write_all_or_none
    from hksmooth.solvers.eigen import compute_eigenbasis

    t_start = time.perf_counter()
    paths = _mesh_paths(args.meshes)
    labels = _labels_for(paths, Path(args.labels))
    classes, counts = np.unique(labels, return_counts=True)
    if len(paths) < 3 or not np.any(counts >= 2):
        raise UsageError("hksmooth retrieval: need at least 3 meshes and a class with two of them")
    if args.k > len(paths) - 1:
        raise UsageError(f"hksmooth retrieval: --k {args.k} needs at least {args.k + 1} meshes, got {len(paths)}")
    preset = BOF_PRESETS[args.preset]
    for name in ("t0", "alpha", "n_times", "n_words"):
        if getattr(args, name) is None:
            setattr(args, name, preset[name])
    if args.reference_area is not None and args.no_area_scaling:
        raise UsageError("hksmooth retrieval: --reference-area and --no-area-scaling contradict each other")
    if args.alpha <= 1:
        raise UsageError("hksmooth retrieval: --alpha must be greater than 1")
    out = Path(args.output)
    if not out.name.lower().endswith(".csv"):
        raise UsageError(f"hksmooth retrieval: output {out}: name must end in .csv")
    inputs = paths + [Path(args.labels)]
    check_output_path(out, force=args.force, inputs=inputs)
    png = None if args.no_png else (Path(args.png) if args.png else out.with_suffix(".png"))
    if png is not None:
        if not png.name.lower().endswith(".png"):
            raise UsageError(f"hksmooth retrieval: --png {png}: name must end in .png")
        check_output_path(png, force=args.force, inputs=inputs)
        try:
            from matplotlib.figure import Figure
        except ImportError:
            raise UsageError("hksmooth retrieval: the PNG needs matplotlib (pip install matplotlib), or use --no-png") from None

    bases = []
    for i, q in enumerate(paths):
        logger.info("mesh %d/%d: %s", i + 1, len(paths), q.name, extra={"progress": True})
        v, f = load_surface(q)
        domain, _ = build_domain(v, f, q, repair=args.repair, laplacian=args.laplacian)
        k = min(args.n_eigs, max(1, int(len(domain.operators("neumann").free)) - 3))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                bases.append(compute_eigenbasis(domain, k, lumped=args.lumped))
        except HKSmoothError as exc:
            raise type(exc)(f"mesh {q}: {exc}") from None
    times = shape_google_times(args.n_times, t0=args.t0, alpha=args.alpha)
    reference = None if args.no_area_scaling else (
        args.reference_area if args.reference_area is not None else preset["reference_area"])
    bags, _ = shape_bags(bases, times, preset=args.preset, n_words=args.n_words, reference_area=reference,
                         seed=args.seed)
    curves = retrieval_precision_recall(bags, labels, metric=args.metric)
    predicted = knn_classify(bags, labels, k=args.k, metric=args.metric)
    accuracy = float(np.mean(predicted == labels))

    rows = []
    for c, name in enumerate(curves.classes):
        if np.all(np.isnan(curves.class_recall[c])):
            continue
        ap = float(curves.class_average_precision[c])
        rows += [[str(name), int(K), float(p), float(r), ap]
                 for K, p, r in zip(curves.ranks, curves.class_precision[c], curves.class_recall[c])]
    rows += [["all", int(K), float(p), float(r), curves.mean_average_precision]
             for K, p, r in zip(curves.ranks, curves.precision, curves.recall)]
    image = None
    if png is not None:  # drawn in memory first: both outputs or neither
        fig = Figure(figsize=(6, 5))
        plot_precision_recall(curves, fig.subplots(), title=f"{len(paths)} meshes, {classes.size} classes, "
                                                           f"{args.k}-NN accuracy {accuracy:.2f}")
        fig.tight_layout()
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=120)
        image = buffer.getvalue()
    with write_all_or_none():  # the CSV and the PNG: both or neither
        save_table(out, ["class", "rank", "precision", "recall", "average_precision"], rows, force=args.force)
        if image is not None:
            atomic_write(png, lambda tmp: Path(tmp).write_bytes(image), suffix=".png", force=args.force)
    logger.info("done in %.2f s: %d meshes, %d classes", time.perf_counter() - t_start, len(paths), classes.size)
    print(f"mean average precision {curves.mean_average_precision:.4f}; leave-one-out {args.k}-NN accuracy "
          f"{accuracy:.4f} ({int(np.sum(predicted == labels))}/{len(paths)}; largest class {np.max(counts) / len(paths):.4f})")
    print(str(out))
    if png is not None:
        print(str(png))
    return EXIT_OK


register_subcommand("retrieval", build, run)
