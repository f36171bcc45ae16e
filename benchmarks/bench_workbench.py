"""``hksmooth surface`` against Connectome Workbench's ``wb_command -metric-smoothing``, whole processes.

Issue 25's targets.  Surfaces: fsaverage5's left pial surface (10,242
vertices, bundled with nilearn) and the same surface subdivided twice
(163,842 vertices, the size of fsaverage), written as GIfTI with white noise as
the data.  Each run is a whole process, timed with its peak resident memory
(``/usr/bin/time``), one thread (``OMP_NUM_THREADS=1``, ``OPENBLAS_NUM_THREADS=1``),
Workbench and hksmooth taking turns; the figure is the best of ``--repeats``.

    python benchmarks/bench_workbench.py [--fwhm 6,12,20] [--wb-max-fwhm 12] [--repeats 2] [--out FILE]

Workbench's geodesic Gaussian grows with FWHM^2 (at FWHM 20 on 164k vertices
it took 272 s and 12.5 GB in the issue), so it runs up to ``--wb-max-fwhm``;
hksmooth runs at every FWHM.  Skipped (exit 0, a note) where ``wb_command`` is
missing.  Prints one JSON object per row: seconds and peak GB of each, and the
ratio hksmooth / Workbench.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

TARGETS = {("163842", 6.0): 0.25, ("163842", 12.0): 0.10, ("10242", 6.0): 3.0}


def _write_inputs(tmp: Path):
    import nibabel as nib

    from bench_surface import _subdivide, surface_10k

    _, v, f = surface_10k()
    rng = np.random.default_rng(0)
    out = []
    for levels in (0, 2):
        vv, ff = (v, f) if levels == 0 else _subdivide(v, f, levels)
        tag = str(len(vv))
        surf = tmp / f"lh.{tag}.surf.gii"
        data = tmp / f"noise{tag}.func.gii"
        nib.save(nib.gifti.GiftiImage(darrays=[
            nib.gifti.GiftiDataArray(vv.astype(np.float32), intent="NIFTI_INTENT_POINTSET"),
            nib.gifti.GiftiDataArray(ff.astype(np.int32), intent="NIFTI_INTENT_TRIANGLE")]), str(surf))
        nib.save(nib.gifti.GiftiImage(darrays=[nib.gifti.GiftiDataArray(
            rng.standard_normal(len(vv)).astype(np.float32), intent="NIFTI_INTENT_SHAPE")]), str(data))
        out.append((tag, surf, data))
    return out


def _timed(cmd, env):
    """``(seconds, peak GB)`` of a whole process, from GNU time."""
    res = subprocess.run(["/usr/bin/time", "-f", "%e %M"] + [str(c) for c in cmd], env=env,
                         capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{cmd[0]} failed ({res.returncode}): {res.stderr[-2000:]}")
    seconds, kb = res.stderr.strip().splitlines()[-1].split()
    return float(seconds), int(kb) / 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fwhm", default="6,12,20")
    ap.add_argument("--wb-max-fwhm", type=float, default=12.0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--sizes", default="10242,163842")
    ap.add_argument("--out")
    args = ap.parse_args()
    wb = shutil.which("wb_command")
    if wb is None or not Path("/usr/bin/time").exists():
        print(json.dumps({"skipped": "wb_command or /usr/bin/time is missing (apt-get install connectome-workbench)"}))
        return 0
    hk = shutil.which("hksmooth") or str(Path(sys.executable).with_name("hksmooth"))
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    import re

    text = subprocess.run([wb, "-version"], capture_output=True, text=True).stdout
    found = re.search(r"Version:?\s*([0-9][0-9.]*)", text)
    version = found.group(1) if found else "unknown"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for tag, surf, data in _write_inputs(tmp):
            if tag not in args.sizes.split(","):
                continue
            for fwhm in (float(x) for x in args.fwhm.split(",")):
                best = {"hksmooth": (np.inf, 0.0), "workbench": (np.inf, 0.0)}
                for _ in range(args.repeats):
                    t = _timed([hk, "surface", surf, "--data", data, "--fwhm", fwhm, "-o", tmp / "hk.func.gii",
                                "--force"], env)
                    best["hksmooth"] = min(best["hksmooth"], t)
                    if fwhm <= args.wb_max_fwhm:
                        t = _timed([wb, "-metric-smoothing", surf, data, fwhm, tmp / "wb.func.gii", "-fwhm"], env)
                        best["workbench"] = min(best["workbench"], t)
                row = {"vertices": int(tag), "fwhm": fwhm, "hksmooth_s": round(best["hksmooth"][0], 3),
                       "hksmooth_peak_gb": round(best["hksmooth"][1], 3), "load": round(os.getloadavg()[0], 2),
                       "threads": 1, "workbench": version}
                if np.isfinite(best["workbench"][0]):
                    ratio = best["hksmooth"][0] / best["workbench"][0]
                    row.update(workbench_s=round(best["workbench"][0], 3),
                               workbench_peak_gb=round(best["workbench"][1], 3), ratio=round(ratio, 3))
                    target = TARGETS.get((tag, fwhm))
                    if target is not None:
                        row.update(target_ratio=target, holds=bool(ratio <= target))
                if tag == "163842" and fwhm == 20.0:
                    row.update(target="< 30 s, < 2 GB",
                               holds=bool(best["hksmooth"][0] < 30 and best["hksmooth"][1] < 2))
                print(json.dumps(row), flush=True)
                rows.append(row)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
