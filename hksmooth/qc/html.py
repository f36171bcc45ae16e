"""Self-contained HTML reports: sections, PNG figures as data URIs, no script, no network.

A :class:`Report` is a title, a few key facts shown first, sections of HTML
and the :class:`Provenance` of the run (hksmooth version, command line, the
SHA-256 of every input file, the date).  :meth:`Report.to_html` makes one
page that opens from the file with JavaScript off: images are embedded as
``data:image/png;base64`` URIs, the style is inline, and nothing is fetched.
The provenance is also embedded as JSON (``<script type="application/json"
id="hksmooth-provenance">``, which browsers never execute) so that tools can
read it back (:func:`read_provenance`).
"""

from __future__ import annotations

import base64
import html
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InputDataError
from ..io.files import OutputFileError, atomic_write, check_output_path, file_sha256, has_suffix
from ..provenance import InputFile, Provenance, make_provenance

__all__ = [
    "REPORT_SUFFIXES",
    "InputFile",
    "Provenance",
    "Section",
    "Report",
    "make_provenance",
    "file_sha256",
    "check_report_path",
    "read_provenance",
    "png_data_uri",
    "figure_html",
    "table_html",
    "raw",
    "escape",
]

REPORT_SUFFIXES = (".html", ".htm")

_CSS = """
:root { color-scheme: light; }
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif;
       font-size: 16px; line-height: 1.45; color: #1b1b1b; background: #ffffff;
       margin: 0 auto; max-width: 1200px; padding: 16px 24px 48px; }
h1 { font-size: 1.7em; margin: 0.4em 0 0.2em; }
h2 { font-size: 1.3em; margin: 1.6em 0 0.4em; border-bottom: 2px solid #d0d7de; padding-bottom: 0.15em; }
p.lead { font-size: 1.05em; color: #333; margin-top: 0.2em; }
nav { background: #f3f5f7; border: 1px solid #d0d7de; border-radius: 6px; padding: 6px 12px; margin: 12px 0; }
nav a { margin-right: 1.1em; white-space: nowrap; }
dl.facts { display: grid; grid-template-columns: max-content 1fr; gap: 2px 16px; margin: 8px 0 4px; }
dl.facts dt { font-weight: 600; }
dl.facts dd { margin: 0; }
figure { margin: 12px 0 20px; }
figure img { max-width: 100%; height: auto; border: 1px solid #e1e4e8; }
figcaption { font-size: 0.95em; color: #333; margin-top: 4px; max-width: 60em; }
table { border-collapse: collapse; margin: 8px 0 16px; font-size: 0.95em; }
th, td { border: 1px solid #d0d7de; padding: 4px 10px; text-align: left; vertical-align: top; }
th { background: #f3f5f7; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
caption { caption-side: top; text-align: left; font-weight: 600; padding-bottom: 4px; }
code, .mono { font-family: ui-monospace, "DejaVu Sans Mono", monospace; font-size: 0.92em; word-break: break-all; }
.status-ok { color: #116329; font-weight: 600; }
.status-failed { color: #b00020; font-weight: 700; }
.note { color: #444; font-size: 0.95em; }
img.thumb { width: 160px; height: auto; border: 1px solid #e1e4e8; }
"""


def escape(text) -> str:
    """HTML-escaped ``str(text)``."""
    return html.escape(str(text), quote=True)


# ------------------------------------------------------------ provenance
# the run's provenance (command, inputs and their hashes, date) is hksmooth.provenance's: one place
_PROVENANCE_RE = re.compile(
    r'<script type="application/json" id="hksmooth-provenance">(.*?)</script>', re.DOTALL
)


def read_provenance(text: str) -> dict:
    """The provenance embedded in a report's HTML, as a dict (see :meth:`Provenance.as_dict`)."""
    m = _PROVENANCE_RE.search(text)
    if m is None:
        raise InputDataError("no hksmooth provenance found in this HTML")
    return json.loads(m.group(1).replace("<\\/", "</"))


# ------------------------------------------------------------ building blocks
def png_data_uri(png: bytes) -> str:
    """``data:image/png;base64,...`` for PNG bytes."""
    if not isinstance(png, (bytes, bytearray)) or not bytes(png[:8]) == b"\x89PNG\r\n\x1a\n":
        raise InputDataError("figures must be PNG bytes")
    return "data:image/png;base64," + base64.b64encode(bytes(png)).decode("ascii")


def _png_size(png: bytes):
    """``(width, height)`` in pixels from a PNG's IHDR chunk."""
    return int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")


def figure_html(png: bytes, *, alt: str, caption: str = "", css_class: str = "") -> str:
    """A ``<figure>`` with the PNG embedded (its pixel size as width and height) and a caption."""
    w, h = _png_size(png)
    cls = f' class="{escape(css_class)}"' if css_class else ""
    out = (
        f'<figure><img{cls} src="{png_data_uri(png)}" width="{w}" height="{h}" alt="{escape(alt)}">'
    )
    if caption:
        out += f"<figcaption>{caption}</figcaption>"
    return out + "</figure>"


def _cell(value) -> str:
    if isinstance(value, float):
        return f'<td class="num">{escape(f"{value:.4g}")}</td>'
    if isinstance(value, int) and not isinstance(value, bool):
        return f'<td class="num">{value}</td>'
    if isinstance(value, _Raw):
        return f"<td>{value.html}</td>"
    return f"<td>{escape(value)}</td>"


@dataclass(frozen=True)
class _Raw:
    html: str


def raw(markup: str) -> _Raw:
    """Mark a table cell as HTML (not escaped)."""
    return _Raw(markup)


def table_html(header, rows, *, caption: str = "", table_id: str = "") -> str:
    """A table; floats get 4 significant digits, ``raw(...)`` cells are HTML."""
    tid = f' id="{escape(table_id)}"' if table_id else ""
    out = [f"<table{tid}>"]
    if caption:
        out.append(f"<caption>{escape(caption)}</caption>")
    out.append("<tr>" + "".join(f"<th>{escape(h)}</th>" for h in header) + "</tr>")
    for row in rows:
        out.append("<tr>" + "".join(_cell(v) for v in row) + "</tr>")
    out.append("</table>")
    return "".join(out)


@dataclass(frozen=True)
class Section:
    """One part of a report: an anchor ``key``, a title and its HTML body."""

    key: str
    title: str
    body: str


# ------------------------------------------------------------ the page
def check_report_path(path, *, force: bool = False, inputs=()) -> Path:
    """Validate a report's path before any work.

    It must end in ``.html``/``.htm``, be writable, not be an input, and not
    exist unless ``force``.
    """
    out = Path(path)
    if not has_suffix(out, REPORT_SUFFIXES):
        raise OutputFileError(f"report {out}: name must end in .html (a self-contained HTML page)")
    return check_output_path(out, force=force, inputs=inputs, flag="--report")


@dataclass(frozen=True)
class Report:
    """A quality-control report, written as one self-contained HTML page.

    Attributes
    ----------
    title : str
    lead : str
        One sentence under the title saying what the run did.
    facts : tuple of (str, str)
        Key facts shown first (method, bandwidth, error bound, status ...).
    sections : tuple of Section
    provenance : Provenance
    kind : str
        ``'volume'``, ``'surface'``, ``'components'`` or ``'batch'``.
    """

    title: str
    lead: str
    facts: tuple
    sections: tuple
    provenance: Provenance
    kind: str = ""
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def section(self, key: str) -> Section:
        for s in self.sections:
            if s.key == key:
                return s
        raise KeyError(key)

    def to_html(self) -> str:
        """The page, as text."""
        prov = self.provenance
        nav = "".join(f'<a href="#{escape(s.key)}">{escape(s.title)}</a>' for s in self.sections)
        nav += '<a href="#provenance">Provenance</a>'
        facts = "".join(
            f"<dt>{escape(k)}</dt><dd>{v.html if isinstance(v, _Raw) else escape(v)}</dd>" for k, v in self.facts
        )
        body = []
        for s in self.sections:
            body.append(f'<section id="{escape(s.key)}"><h2>{escape(s.title)}</h2>{s.body}</section>')
        rows = [
            ("hksmooth version", prov.version),
            ("command line", raw(f"<code>{escape(prov.command)}</code>")),
            ("date (UTC)", prov.created),
            ("Python", prov.python),
        ]
        prov_table = table_html(("item", "value"), rows, table_id="provenance-table")
        files = table_html(
            ("input", "path", "bytes", "SHA-256"),
            [(f.role, raw(f"<code>{escape(f.path)}</code>"), f.size, raw(f'<code class="sha256">{f.sha256}</code>'))
             for f in prov.inputs],
            table_id="inputs",
        ) if prov.inputs else '<p class="note">No input files (data given in memory).</p>'
        blob = json.dumps(prov.as_dict(), indent=1).replace("</", "<\\/")
        return "".join([
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">",
            '<meta name="viewport" content="width=device-width, initial-scale=1">',
            f'<meta name="generator" content="hksmooth {escape(prov.version)}">',
            '<link rel="icon" href="data:,">',
            f"<title>{escape(self.title)}</title><style>{_CSS}</style></head><body>",
            f'<header><h1>{escape(self.title)}</h1><p class="lead">{escape(self.lead)}</p>',
            f'<dl class="facts" id="facts">{facts}</dl><nav>{nav}</nav></header><main>',
            "".join(body),
            f'<section id="provenance"><h2>Provenance</h2>{prov_table}{files}</section>',
            f'</main><script type="application/json" id="hksmooth-provenance">{blob}</script>',
            "</body></html>\n",
        ])

    def write(self, path, *, force: bool = False, inputs=()) -> Path:
        """Write the page to ``path`` atomically (an existing file only with ``force``)."""
        out = check_report_path(path, force=force, inputs=inputs)
        text = self.to_html()

        def write(tmp):
            Path(tmp).write_text(text, encoding="utf-8")

        return atomic_write(out, write, suffix=".html", force=force)
