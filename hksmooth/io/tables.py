"""Small text tables: a labels file for a collection of files, and CSV results.

* :func:`load_labels`: ``name,label`` lines (CSV, or TSV / whitespace), an
  optional header, ``#`` comments;
* :func:`save_table`: rows under a header, written atomically.
"""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path

from .files import InputFileError, atomic_write, check_output_path

__all__ = ["load_labels", "save_table"]

logger = logging.getLogger(__name__)

#: header words recognised in the first line of a labels file
_HEADER_NAMES = {"mesh", "file", "name", "path", "shape", "filename"}


def load_labels(path) -> dict:
    """Read a labels file: one ``name,label`` pair per line.

    Parameters
    ----------
    path : str or Path
        Comma-, tab- or whitespace-separated text; blank lines and lines
        starting with ``#`` are skipped; a first line whose first field is
        ``mesh``, ``file``, ``name``, ``path``, ``shape`` or ``filename`` is a header.

    Returns
    -------
    dict
        ``name -> label`` (both strings, stripped), in file order.
    """
    p = Path(path)
    if not p.is_file():
        raise InputFileError(f"labels file {p}: does not exist")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"labels file {p}: cannot be read as text ({exc})") from None
    labels = {}
    first = True
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if "," in stripped:
            fields = next(csv.reader([stripped]))
        elif "\t" in stripped:
            fields = stripped.split("\t")
        else:
            fields = stripped.split()
        fields = [x.strip() for x in fields]
        if first and fields and fields[0].lower() in _HEADER_NAMES:
            first = False
            continue
        first = False
        if len(fields) != 2 or not fields[0] or not fields[1]:
            raise InputFileError(f"labels file {p}: line {number} is not 'name,label': {line!r}")
        name, label = fields
        if name in labels and labels[name] != label:
            raise InputFileError(f"labels file {p}: {name} has two labels ({labels[name]!r}, {label!r})")
        labels[name] = label
    if not labels:
        raise InputFileError(f"labels file {p}: no 'name,label' lines")
    return labels


def save_table(path, header, rows, *, force: bool = False) -> Path:
    """Write ``rows`` under ``header`` as CSV, atomically; refuses to overwrite without ``force``.

    Floats are written with 10 significant digits.
    """
    out = check_output_path(path, force=force)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([f"{x:.10g}" if isinstance(x, float) else x for x in row])
    text = buf.getvalue()
    return atomic_write(out, lambda tmp: Path(tmp).write_text(text), suffix=".csv", force=force)
