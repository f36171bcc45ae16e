"""Reports as a person sees them: opened from the file in headless Chromium, JavaScript off.

For every kind of page the test takes a full-page screenshot and checks that
it is not blank, that every image decoded, that the browser complained about
nothing (console, exceptions, failed loads) and that nothing but the file
itself and its data URIs was requested.  A deliberately broken page shows
that these checks do catch a missing image and a console error.

Chromium is Debian's ``chromium`` package; ``.ci/run`` installs it when it is
missing.  Without it the tests skip, except on CI (``CI=true``), where a
missing browser is a failure.  ``HKSMOOTH_SCREENSHOT_DIR=DIR`` keeps the
screenshots.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from browser import Chromium, find_chromium
from clihelpers import run_cli
from hksmooth.qc import BatchRecord, batch_report, volume_thumbnail
from reportparse import ReportPage

DATA = Path(__file__).resolve().parents[1] / "examples" / "data"


@pytest.fixture(scope="module")
def browser():
    exe = find_chromium()
    if exe is None:
        message = ("Chromium is not installed (Debian: apt-get install chromium; .ci/run installs it); "
                   "the browser test cannot run")
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(message)
        pytest.skip(message)
    with Chromium(exe) as b:
        yield b


def _screenshot_checks(png: bytes, name: str):
    """The page rendered: tall, mostly not background, many colours (figures), no large empty band."""
    from PIL import Image

    keep = os.environ.get("HKSMOOTH_SCREENSHOT_DIR")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        (Path(keep) / f"{name}.png").write_bytes(png)
    with Image.open(io.BytesIO(png)) as im:
        rgb = np.asarray(im.convert("RGB"))
    h, w, _ = rgb.shape
    assert w >= 1000 and h >= 600, (w, h)
    ink = np.any(rgb < 235, axis=2)  # anything that is not the white page
    assert ink.mean() > 0.05, f"{name}: the page is nearly blank ({100 * ink.mean():.1f}% ink)"
    colours = np.unique(rgb[::4, ::4].reshape(-1, 3), axis=0).shape[0]
    assert colours > 200, f"{name}: only {colours} colours: the figures did not render"
    rows_with_ink = ink.any(axis=1)
    assert rows_with_ink[: h // 4].any() and rows_with_ink[h // 2:].any()


def _look(browser, path: Path, name: str):
    browser.open(path.resolve().as_uri(), javascript=False)
    n_img = len(ReportPage(path.read_text(encoding="utf-8")).images)
    decoded = browser.evaluate(
        "Array.from(document.images).map(i => [i.complete, i.naturalWidth, i.naturalHeight])"
    )
    assert len(decoded) == n_img > 0
    assert all(done and w > 0 and h > 0 for done, w, h in decoded), decoded
    # laid out at the width the figures were drawn for: no image is squeezed
    widths = browser.evaluate("Array.from(document.images).map(i => [i.clientWidth, i.naturalWidth])")
    assert all(shown > 0.6 * min(nat, 1150) for shown, nat in widths), widths
    png = browser.screenshot()
    _screenshot_checks(png, name)
    assert browser.complaints() == []
    urls = browser.requests()
    assert urls and all(u.startswith(("file:", "data:")) for u in urls), [u[:60] for u in urls]
    return png


def test_reports_render_in_chromium_with_javascript_off(browser, tmp_path, capsys):
    vol = tmp_path / "vessels.html"
    code, _, err = run_cli([DATA / "vessels.nii.gz", "--sigma", "4", "--mask", DATA / "vessels_mask.nii.gz",
                            "-o", tmp_path / "v.nii.gz", "--report", vol], capsys)
    assert code == 0, err
    _look(browser, vol, "report_vessels")

    comp = tmp_path / "components.html"
    code, _, err = run_cli(["components", DATA / "vessels_mask.nii.gz", "--report", comp], capsys)
    assert code == 0, err
    _look(browser, comp, "report_components")

    img = nib.load(str(tmp_path / "v.nii.gz"))
    mask = np.asanyarray(nib.load(str(DATA / "vessels_mask.nii.gz")).dataobj) > 0
    thumb = volume_thumbnail(img, mask)
    records = [BatchRecord(f"sub-{i:02d}", "ok", {"effective FWHM (mm)": 8.9 + 0.1 * i}, thumb, link="vessels.html")
               for i in range(1, 4)]
    records.insert(1, BatchRecord("sub-09", "failed", message="mask is empty"))
    batch = batch_report(records).write(tmp_path / "batch.html")
    _look(browser, batch, "report_batch")


def test_the_browser_checks_catch_a_broken_page(browser, tmp_path):
    page = tmp_path / "broken.html"
    page.write_text('<!DOCTYPE html><html><head><meta charset="utf-8"><link rel="icon" href="data:,"></head>'
                    '<body><p>broken</p><img src="missing.png" alt="missing">'
                    "<script>console.error('something failed')</script></body></html>")
    browser.open(page.resolve().as_uri(), javascript=True)
    decoded = browser.evaluate("Array.from(document.images).map(i => i.naturalWidth)")
    assert decoded == [0]
    complaints = " ".join(browser.complaints())
    assert "something failed" in complaints and "missing.png" in complaints
    png = browser.screenshot()
    with pytest.raises(AssertionError, match="blank"):
        _screenshot_checks(png, "broken")
