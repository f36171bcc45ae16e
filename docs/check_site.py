"""Check that the built documentation site renders, in headless Chromium, as a person opens it.

``python docs/check_site.py docs/_build/html`` opens pages of the site from
the files (JavaScript on, as in a browser) and checks, per page: the browser
complained about nothing (console, exceptions, failed loads), nothing but
the site's own files and data URIs was requested (it works offline), every
image decoded, and the full-page screenshot is not blank.  Then: the API
page names every entry of ``hksmooth.__all__``, and the gallery has at least
:data:`MIN_EXECUTED` executed examples, each with its figures.  Run by
``.ci/run`` after ``python -m sphinx -W -b html docs docs/_build/html``;
``--screenshots DIR`` keeps the screenshots.  Exit 0 when every check
passed, 1 otherwise; the last line counts them.
"""

from __future__ import annotations

import argparse
import html
import io
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

from browser import Chromium, find_chromium  # noqa: E402  (tests/browser.py: DevTools over a pipe)

#: executed gallery examples the site must show (issue 23)
MIN_EXECUTED = 8
PAGES = ("index.html", "guide/conventions.html", "guide/bids.html", "auto_examples/index.html",
         "auto_examples/plot_lshape.html", "api.html", "generated/hksmooth.smooth_image.html")


def _blank(png: bytes) -> str | None:
    """Why a screenshot looks blank, or None."""
    import numpy as np
    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        rgb = np.asarray(im.convert("RGB"))
    ink = np.any(rgb < 235, axis=2)
    if rgb.shape[0] < 400 or rgb.shape[1] < 1000:
        return f"screenshot only {rgb.shape[1]}x{rgb.shape[0]}"
    if ink.mean() < 0.02:
        return f"nearly blank ({100 * ink.mean():.1f}% ink)"
    return None


def check_page(browser, site: Path, page: str, keep: Path | None) -> list:
    path = site / page
    if not path.is_file():
        return [f"{page}: not built"]
    browser.open(path.resolve().as_uri(), javascript=True)
    problems = [f"{page}: {c}" for c in browser.complaints()]
    outside = [u for u in browser.requests() if not u.startswith(("file:", "data:"))]
    problems += [f"{page}: requested {u[:80]} (the site must work offline)" for u in outside]
    images = browser.evaluate("Array.from(document.images).map(i => [i.src, i.complete, i.naturalWidth])")
    problems += [f"{page}: image {src[-60:]} did not decode" for src, done, w in images if not (done and w > 0)]
    png = browser.screenshot()
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        (keep / (page.replace("/", "_") + ".png")).write_bytes(png)
    why = _blank(png)
    if why:
        problems.append(f"{page}: {why}")
    return problems


def check_api(site: Path) -> list:
    import hksmooth

    text = html.unescape((site / "api.html").read_text(encoding="utf-8"))
    missing = [n for n in hksmooth.__all__ if n != "__version__" and f"generated/hksmooth.{n}.html" not in text]
    return [f"api.html: no entry for {', '.join(missing)}"] if missing else []


def check_gallery(site: Path) -> list:
    index = (site / "auto_examples" / "index.html").read_text(encoding="utf-8")
    examples = sorted(set(re.findall(r'href="(plot_\w+)\.html"', index)))
    executed = []
    for name in examples:
        page = (site / "auto_examples" / f"{name}.html").read_text(encoding="utf-8")
        if re.search(rf'src="\.\./_images/sphx_glr_{name}_\d+\.png"', page):
            executed.append(name)
    if len(executed) < MIN_EXECUTED:
        return [f"gallery: {len(executed)} executed examples with figures ({', '.join(executed)}), "
                f"fewer than {MIN_EXECUTED}"]
    print(f"check_site: gallery: {len(executed)} of {len(examples)} examples executed with figures")
    return []


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("site", type=Path, help="the built site (docs/_build/html)")
    ap.add_argument("--screenshots", type=Path, help="keep the screenshots in this folder")
    args = ap.parse_args(argv)
    exe = find_chromium()
    if exe is None:
        print("check_site: Chromium is not installed (Debian: apt-get install chromium)", file=sys.stderr)
        return 1
    results = {}
    with Chromium(exe) as browser:
        for page in PAGES:
            results[page] = check_page(browser, args.site, page, args.screenshots)
    results["api names"] = check_api(args.site)
    results["gallery"] = check_gallery(args.site)
    failed = [name for name, problems in results.items() if problems]
    for name in failed:
        for problem in results[name]:
            print(f"check_site: FAILED {problem}", file=sys.stderr)
    print(f"check_site: {len(results) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
