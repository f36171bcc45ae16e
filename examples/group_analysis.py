"""A simulated two-group imaging study, end to end with ``hksmooth ttest``.

The script

1. builds a 3D "brain" domain (an ellipsoid with a cut-out ventricle-like
   hole, 3 mm voxels) and writes its mask;
2. simulates 12 + 12 subjects: a smooth random field per subject (white
   noise smoothed at FWHM 6 mm, then scaled to unit variance) plus, for
   group A only, an effect of 1.2 sd in a ball of radius 9 mm; every
   subject is a NIfTI file (float32, 0 outside the mask);
3. runs the command line, in a separate process::

       hksmooth ttest --a A01.nii.gz ... --b B01.nii.gz ... --mask mask.nii.gz \\
                      --fwhm 8 --n-perm 999 --seed 1 -o OUT/group

4. reads the corrected maps back and prints the result: the peak, the
   FWER-significant voxels inside and outside the true effect, and the same
   for FDR.

Usage::

    python examples/group_analysis.py                      # files under examples/output/group_study/
    python examples/group_analysis.py --out /tmp/study --n-perm 199

It takes about 10-30 s (most of it starting the CLI process and smoothing).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

import nibabel as nib
import numpy as np

import hksmooth

HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "output" / "group_study"
SEED = 20261216
VOXEL = 3.0  # mm
SHAPE = (30, 36, 28)
N_PER_GROUP = 12
EFFECT_SD = 1.2
EFFECT_RADIUS = 9.0  # mm
EFFECT_CENTRE = (-18.0, 12.0, 6.0)  # mm, world coordinates


def affine():
    a = np.diag([VOXEL, VOXEL, VOXEL, 1.0])
    a[:3, 3] = -VOXEL * (np.asarray(SHAPE) - 1) / 2.0  # origin at the centre of the volume
    return a


def brain_mask():
    """An ellipsoid (semi-axes 42, 51, 39 mm) minus a central ellipsoidal hole."""
    ijk = np.indices(SHAPE).reshape(3, -1).T.astype(float)
    xyz = ijk @ affine()[:3, :3].T + affine()[:3, 3]
    outer = np.sum((xyz / [42.0, 51.0, 39.0]) ** 2, axis=1) <= 1.0
    hole = np.sum(((xyz - [0.0, 6.0, 3.0]) / [7.0, 18.0, 9.0]) ** 2, axis=1) <= 1.0
    return (outer & ~hole).reshape(SHAPE)


def save(path, data):
    img = nib.Nifti1Image(np.asarray(data), affine())
    img.set_qform(affine(), code=1)
    img.set_sform(affine(), code=1)
    img.header.set_xyzt_units("mm")
    img.to_filename(str(path))


def simulate(out: Path, rng):
    mask = brain_mask()
    domain = hksmooth.Domain.from_mask(mask, affine=affine())
    effect = np.sum((domain.points - EFFECT_CENTRE) ** 2, axis=1) <= EFFECT_RADIUS**2
    # subject variability: white noise smoothed at FWHM 6 mm, unit variance
    from hksmooth.solvers.exact import heat_apply

    noise = rng.standard_normal((domain.n_points, 2 * N_PER_GROUP))
    fields, _ = heat_apply(domain, noise, hksmooth.fwhm_to_sigma(6.0))
    fields /= fields.std(axis=0, keepdims=True)
    save(out / "mask.nii.gz", mask.astype(np.uint8))
    paths = {"A": [], "B": []}
    for j in range(2 * N_PER_GROUP):
        group = "A" if j < N_PER_GROUP else "B"
        values = fields[:, j] + (EFFECT_SD * effect if group == "A" else 0.0)
        p = out / f"{group}{len(paths[group]) + 1:02d}.nii.gz"
        save(p, domain.to_volume(values.astype(np.float32), fill=np.float32(0.0)))
        paths[group].append(p)
    return domain, effect, paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"study directory (default {DEFAULT_OUT})")
    parser.add_argument("--n-perm", type=int, default=999, help="permutations (default 999)")
    parser.add_argument("--fwhm", type=float, default=8.0, help="analysis smoothing FWHM in mm (default 8)")
    args = parser.parse_args(argv)
    t_start = time.perf_counter()

    if args.out.exists():
        shutil.rmtree(args.out)
    (args.out / "results").mkdir(parents=True)
    domain, effect, paths = simulate(args.out, np.random.default_rng(SEED))
    print(
        f"simulated {N_PER_GROUP} + {N_PER_GROUP} subjects on a {domain.n_points}-voxel mask "
        f"({VOXEL:g} mm voxels); effect {EFFECT_SD} sd in {int(effect.sum())} voxels of group A"
    )

    # run in the study directory, with relative file names
    rel = {g: [p.name for p in ps] for g, ps in paths.items()}
    cli_args = [
        "ttest",
        "--a", *rel["A"],
        "--b", *rel["B"],
        "--mask", "mask.nii.gz",
        "--fwhm", f"{args.fwhm:g}",
        "--n-perm", str(args.n_perm),
        "--seed", "1",
        "-o", "results/group",
    ]
    short = " ".join(cli_args).replace(" ".join(rel["A"]), f"{rel['A'][0]} ... {rel['A'][-1]}")
    short = short.replace(" ".join(rel["B"]), f"{rel['B'][0]} ... {rel['B'][-1]}")
    print(f"$ cd {args.out} && hksmooth {short}")
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "hksmooth_cli", *cli_args], capture_output=True, text=True, cwd=args.out)
    print(run.stdout.rstrip())
    if run.returncode != 0:
        print(run.stderr.rstrip(), file=sys.stderr)
        return run.returncode
    t_cli = time.perf_counter() - t0

    # ---- read the corrected result back
    def load(key):
        return domain.from_volume(np.asanyarray(nib.load(str(args.out / "results" / f"group_{key}.nii.gz")).dataobj))

    t, pfwer, pfdr = load("t"), load("pfwer"), load("pfdr")
    peak = int(np.argmax(np.abs(t)))
    sig = pfwer <= 0.05
    fdr = pfdr <= 0.05
    print()
    print("corrected result (alpha 0.05):")
    print(
        f"  peak t {t[peak]:.2f} at ({', '.join(f'{c:.1f}' for c in domain.points[peak])}) mm "
        f"(true centre {EFFECT_CENTRE}), p FWER {pfwer[peak]:.4f}"
    )
    print(
        f"  FWER: {int(sig.sum())} significant voxels, {int((sig & effect).sum())} of the {int(effect.sum())} "
        f"effect voxels ({(sig & effect).sum() / effect.sum():.0%}), {int((sig & ~effect).sum())} outside the effect"
    )
    print(
        f"  FDR:  {int(fdr.sum())} voxels, {int((fdr & effect).sum())} in the effect, "
        f"{int((fdr & ~effect).sum())} outside"
    )
    print(f"  ttest CLI {t_cli:.1f} s, total {time.perf_counter() - t_start:.1f} s; maps in {args.out / 'results'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
