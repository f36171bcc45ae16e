"""Reading a generated HTML report back, as the tests need it (stdlib html.parser)."""

from __future__ import annotations

import base64
import io
from html.parser import HTMLParser

import numpy as np


class ReportPage(HTMLParser):
    """Section ids, images, scripts, links and table rows of a report page."""

    def __init__(self, text: str):
        super().__init__(convert_charrefs=True)
        self.sections, self.images, self.scripts, self.links, self.hrefs = [], [], [], [], []
        self.tables = {}
        self._table = None
        self._row = None
        self._cell = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "section":
            self.sections.append(a.get("id"))
        elif tag == "img":
            self.images.append(a)
        elif tag == "script":
            self.scripts.append(a)
        elif tag == "link":
            self.links.append(a)
        elif tag == "a":
            self.hrefs.append(a.get("href", ""))
        elif tag == "table":
            self._table = a.get("id")
            self.tables.setdefault(self._table, [])
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)

    def table(self, table_id):
        """Rows (lists of cell texts) of a table, header first."""
        return self.tables[table_id]

    def decoded_images(self):
        """Every ``<img>`` as an RGB array (each must be an embedded PNG)."""
        from PIL import Image

        out = []
        for img in self.images:
            src = img["src"]
            assert src.startswith("data:image/png;base64,"), src[:60]
            png = base64.b64decode(src.split(",", 1)[1])
            with Image.open(io.BytesIO(png)) as im:
                assert (im.width, im.height) == (int(img["width"]), int(img["height"]))
                out.append(np.asarray(im.convert("RGB")))
        return out


def assert_self_contained(text: str, page: ReportPage):
    """Nothing fetched, nothing executed: images are data URIs, the only script is the JSON provenance."""
    assert page.images, "the report has no figure"
    for img in page.images:
        assert img["src"].startswith("data:image/png;base64,")
        assert img.get("alt")
    assert [s.get("type") for s in page.scripts] == ["application/json"]
    for link in page.links:
        assert link.get("href", "").startswith("data:")
    for href in page.hrefs:
        assert href.startswith("#") or not href.startswith(("http:", "https:", "//")), href
    assert "http://" not in text.replace("http://www.w3.org", "") and "https://" not in text
