"""Run every gallery script and make the README's thumbnails (``docs/gallery_*.png``).

Each ``plot_*.py`` writes its full-size PNGs into ``examples/output/``; this
script then writes a small, palette-reduced copy of each into ``docs/``
(width 360 px) and, when Debian's ``chromium`` is installed, a screenshot of
the top of the report of ``hksmooth examples/data/vessels.nii.gz --sigma 4
--mask examples/data/vessels_mask.nii.gz --report`` (``docs/report_vessels.png``).

Usage::

    python examples/make_gallery.py              # all scripts, then the thumbnails
    python examples/make_gallery.py --thumbnails-only

It takes about two minutes (the tet meshing and the eigen-solves).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OUT = HERE / "output"
DOCS = ROOT / "docs"
#: script -> the PNGs it writes, in gallery order
SCRIPTS = {
    "plot_lshape.py": ("lshape_eigenfunctions.png", "lshape_heat_kernel.png"),
    "plot_eigenfunctions.py": ("brain_eigenfunctions.png",),
    "plot_vessel_components.py": ("vessel_components.png",),
    "plot_surface_smoothing.py": ("surface_smoothing.png",),
    "plot_hks.py": ("hks_curves.png", "hks_distance.png", "hks_poses_mds.png"),
    "plot_geodesic.py": ("geodesic.png",),
    "plot_brain_mask.py": ("brain_mask.png",),
    "plot_vessel_tet.py": ("vessel_tet.png",),
}
THUMB_WIDTH = 360


def thumbnail(src: Path, dst: Path, width: int = THUMB_WIDTH, colours: int = 256):
    from PIL import Image

    with Image.open(src) as im:
        im = im.convert("RGB")
        height = max(1, round(im.height * width / im.width))
        small = im.resize((width, height), Image.LANCZOS).quantize(colours, method=Image.Quantize.FASTOCTREE)
        small.save(dst, optimize=True)
    return dst


def report_screenshot(dst: Path, width: int = 900, height_css: int = 1500):
    """The top of the vessel report, as a person's browser shows it (headless chromium)."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        print("make_gallery: chromium is not installed (apt-get install chromium); no report screenshot",
              file=sys.stderr)
        return None
    from PIL import Image

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        report = tmp / "vessels.html"
        subprocess.run(
            [sys.executable, "-m", "hksmooth_cli", str(HERE / "data" / "vessels.nii.gz"), "--sigma", "4", "--mask",
             str(HERE / "data" / "vessels_mask.nii.gz"), "-o", str(tmp / "v.nii.gz"), "--report", str(report)],
            check=True, cwd=ROOT,
        )
        shot = tmp / "shot.png"
        subprocess.run(
            [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp / 'profile'}", "--hide-scrollbars", f"--window-size=1280,{height_css}",
             f"--screenshot={shot}", report.as_uri()],
            check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        with Image.open(shot) as im:
            im = im.convert("RGB")
            small = im.resize((width, round(im.height * width / im.width)), Image.LANCZOS)
            small.quantize(256, method=Image.Quantize.FASTOCTREE).save(dst, optimize=True)
    return dst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--thumbnails-only", action="store_true", help="do not run the scripts, only make thumbnails")
    args = ap.parse_args(argv)
    env = dict(os.environ, MPLBACKEND="Agg")
    if not args.thumbnails_only:
        for script in SCRIPTS:
            print(f"make_gallery: {script}", flush=True)
            subprocess.run([sys.executable, str(HERE / script), "--out-dir", str(OUT)], check=True, env=env,
                           stdout=subprocess.DEVNULL)
    DOCS.mkdir(exist_ok=True)
    total = 0
    for pngs in SCRIPTS.values():
        for png in pngs:
            dst = thumbnail(OUT / png, DOCS / f"gallery_{png}")
            total += dst.stat().st_size
            print(f"wrote {dst} ({dst.stat().st_size // 1024} KiB)")
    shot = report_screenshot(DOCS / "report_vessels.png")
    if shot is not None:
        total += shot.stat().st_size
        print(f"wrote {shot} ({shot.stat().st_size // 1024} KiB)")
    print(f"docs/ images: {total // 1024} KiB in total")
    return 0


if __name__ == "__main__":
    sys.exit(main())
