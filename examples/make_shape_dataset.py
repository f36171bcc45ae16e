"""Write the generated shape set (``hksmooth.datasets.deformed_shapes``) as meshes with a labels file.

Nine classes x 10 near-isometric deformations by default, fixed seed: the
same shapes every run, made here (nothing is downloaded or shipped).  The
folder then feeds the command line::

    python examples/make_shape_dataset.py --out shapes/
    hksmooth retrieval shapes/ --labels shapes/labels.csv -o shapes_pr.csv   # and shapes_pr.png

Files: ``<class>_<nn>.ply`` and ``labels.csv`` (``mesh,label`` lines).  An
existing folder with these files is refused unless ``--force``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import hksmooth as hk
from hksmooth.io import save_surface, save_table


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder (created if missing)")
    ap.add_argument("--n-per-class", type=int, default=10, help="shapes per class (default 10)")
    ap.add_argument("--classes", nargs="+", choices=tuple(hk.datasets.SHAPE_CLASSES), help="default all")
    ap.add_argument("--subdivisions", type=int, default=3, help="icosphere subdivisions (default 3: 642 vertices)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--force", action="store_true", help="overwrite existing files")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    shapes = hk.datasets.deformed_shapes(args.n_per_class, classes=args.classes, subdivisions=args.subdivisions,
                                         seed=args.seed)
    names, rows = [], []
    count = {}
    for label in shapes.labels:
        cls = shapes.class_names[label]
        count[cls] = count.get(cls, 0) + 1
        names.append(f"{cls}_{count[cls]:02d}.ply")
        rows.append([names[-1], cls])
    existing = [n for n in names + ["labels.csv"] if (out / n).exists()]
    if existing and not args.force:
        print(f"make_shape_dataset: {out / existing[0]} exists ({len(existing)} files); use --force", file=sys.stderr)
        return 2
    for name, (v, f) in zip(names, shapes.meshes):
        save_surface(out / name, v, f, force=args.force)
    save_table(out / "labels.csv", ["mesh", "label"], rows, force=args.force)
    print(f"{len(names)} meshes ({len(shapes.class_names)} classes) and labels.csv in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
