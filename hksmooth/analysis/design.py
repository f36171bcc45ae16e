"""Design matrices from a table of regressors, and contrasts written as expressions over their names.

A design table has a header row naming the regressors and one row per
subject, in the order of the subjects' data (:func:`load_design` reads a
tab-separated file).  Every column must be numeric: a categorical variable
is refused with a message asking for 0/1 indicator columns (hksmooth does
not guess a coding).  An ``intercept`` column (all ones) is added, first,
unless the constant vector already lies in the span of the columns (an
explicit constant column, or indicator columns of every group, as in
``group`` + ``control``); :attr:`Design.intercept_added` says which.

A contrast is a sum of terms ``[number *] name`` (or ``name / number``)
joined by ``+`` and ``-``: ``"group - control"``, ``"age"``,
``"0.5*a + 0.5*b - c"``, ``"-2e-1 * dose"``.  It is parsed by a small
tokenizer (never ``eval``); a name that is not a column is refused with the
list of columns.  Only names made of letters, digits and ``_`` (not starting
with a digit) can appear in a contrast.
"""

from __future__ import annotations

import csv
import io
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputDataError

__all__ = ["Design", "design_from_columns", "load_design", "parse_contrast", "INTERCEPT"]

logger = logging.getLogger(__name__)

#: name of the added constant column
INTERCEPT = "intercept"
#: cells read as a missing value
_MISSING = {"", "n/a", "na", "nan", "none", "null"}
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_TOKEN = re.compile(
    r"\s*(?:(?P<num>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)|(?P<name>[A-Za-z_][A-Za-z0-9_]*)|(?P<op>[-+*/])|(?P<bad>\S))"
)


@dataclass(frozen=True)
class Design:
    """A design matrix with named columns.

    Attributes
    ----------
    matrix : ndarray, shape (N, p)
        One row per subject.
    columns : tuple of str
        Column names (``'intercept'`` first when it was added).
    intercept_added : bool
        True when the ``intercept`` column was added because no combination
        of the given columns is constant.
    """

    matrix: np.ndarray
    columns: tuple
    intercept_added: bool = False

    @property
    def n_subjects(self) -> int:
        return int(self.matrix.shape[0])

    def contrast(self, expression: str) -> np.ndarray:
        """The contrast vector ``(p,)`` of an expression over the column names (:func:`parse_contrast`)."""
        return parse_contrast(expression, self.columns)


def _spans_constant(X: np.ndarray) -> bool:
    ones = np.ones(X.shape[0])
    if X.shape[1] == 0:
        return False
    coef, *_ = np.linalg.lstsq(X, ones, rcond=None)
    return float(np.linalg.norm(X @ coef - ones)) <= 1e-8 * np.sqrt(X.shape[0])


def design_from_columns(columns, *, intercept="auto", source: str = "design") -> Design:
    """A :class:`Design` from named numeric columns.

    Parameters
    ----------
    columns : dict of str -> array_like, shape (N,)
        Regressors in order; the values must be numbers.
    intercept : {'auto', True, False}
        ``'auto'`` and True add an ``intercept`` column (first) unless the
        constant vector is in the span of the columns; False never adds it.
    source : str
        What the columns came from, for messages (a file name).

    Returns
    -------
    Design
    """
    if intercept not in ("auto", True, False):
        raise InputDataError(f"intercept must be 'auto', True or False, got {intercept!r}")
    if not columns:
        raise InputDataError(f"{source}: has no columns")
    names, cols = [], []
    for name, values in columns.items():
        v = np.asarray(values)
        if v.dtype.kind not in "biuf":
            raise InputDataError(f"{source}: column {name!r} is not numeric; code a categorical variable as 0/1 "
                                 "indicator columns")
        v = v.astype(float).ravel()
        if not np.all(np.isfinite(v)):
            raise InputDataError(f"{source}: column {name!r} has a missing or non-finite value")
        names.append(str(name))
        cols.append(v)
    if len({c.size for c in cols}) != 1:
        raise InputDataError(f"{source}: columns have different lengths")
    X = np.column_stack(cols)
    added = False
    if intercept and not _spans_constant(X):
        if INTERCEPT in names:
            raise InputDataError(f"{source}: a column is named {INTERCEPT!r} but is not constant; rename it")
        X = np.column_stack([np.ones(X.shape[0]), X])
        names = [INTERCEPT] + names
        added = True
        logger.info("%s: no combination of the columns is constant: added an intercept column", source)
    return Design(matrix=X, columns=tuple(names), intercept_added=added)


def load_design(path, *, intercept="auto") -> Design:
    """Read a design table: a header row of regressor names, then one row per subject.

    Parameters
    ----------
    path : str or Path
        Tab-separated text (comma-separated when the header has no tab);
        blank lines and lines starting with ``#`` are skipped.  The rows are
        the subjects in the order of their data files.
    intercept : {'auto', True, False}
        As in :func:`design_from_columns`.

    Returns
    -------
    Design

    Raises
    ------
    InputDataError
        A missing or unreadable file, duplicate or empty column names, a row
        of the wrong length, a non-numeric (categorical) or missing value;
        the message names the file, the row and the column.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputDataError(f"design {path}: cannot be read ({exc})") from None
    lines = [(i + 1, line) for i, line in enumerate(text.splitlines()) if line.strip() and not line.startswith("#")]
    if len(lines) < 2:
        raise InputDataError(f"design {path}: needs a header row and one row per subject")
    delimiter = "\t" if "\t" in lines[0][1] else ","
    rows = [(n, [c.strip() for c in next(csv.reader(io.StringIO(line), delimiter=delimiter))]) for n, line in lines]
    header = rows[0][1]
    if any(not h for h in header) or len(set(header)) != len(header):
        raise InputDataError(f"design {path}: the header row {header} must name every column once")
    columns = {h: [] for h in header}
    for n, cells in rows[1:]:
        if len(cells) != len(header):
            raise InputDataError(f"design {path}: line {n} has {len(cells)} values, the header has {len(header)}")
        for h, cell in zip(header, cells):
            if cell.lower() in _MISSING:
                raise InputDataError(f"design {path}: line {n}, column {h!r}: missing value {cell!r}; "
                                     "every subject needs every regressor")
            try:
                columns[h].append(float(cell))
            except ValueError:
                raise InputDataError(
                    f"design {path}: column {h!r} is not numeric (line {n}: {cell!r}); regressors must be numbers: "
                    "code a categorical variable as 0/1 indicator columns (one per level, or one fewer with "
                    "the intercept)"
                ) from None
    return design_from_columns({h: np.array(v) for h, v in columns.items()}, intercept=intercept,
                               source=f"design {path}")


def parse_contrast(expression: str, columns) -> np.ndarray:
    """The contrast vector of an expression such as ``"group - control"`` or ``"0.5*a + 0.5*b - c"``.

    Parameters
    ----------
    expression : str
        Terms ``[number *] name`` or ``name [/ number]`` (products of
        numbers allowed) joined by ``+`` and ``-``; a name may appear more
        than once (its coefficients add up).
    columns : sequence of str
        The design's column names.

    Returns
    -------
    ndarray, shape (len(columns),)

    Raises
    ------
    InputDataError
        An unknown name, a term without a name (a constant) or with two
        names (a product), a misplaced operator, or an all-zero contrast.
    """
    columns = [str(c) for c in columns]
    if not isinstance(expression, str) or not expression.strip():
        raise InputDataError("the contrast is empty; give an expression over the design's columns, e.g. 'group'")
    tokens = []
    for m in _TOKEN.finditer(expression):
        if m.group("bad"):
            raise InputDataError(f"contrast {expression!r}: unexpected character {m.group('bad')!r}; "
                                 "use names, numbers, + - * /")
        kind = next(k for k in ("num", "name", "op") if m.group(k))
        tokens.append((kind, m.group(kind)))
    where = {name: i for i, name in enumerate(columns)}
    c = np.zeros(len(columns))
    pos = 0

    def fail(why):
        raise InputDataError(f"contrast {expression!r}: {why}")

    while pos < len(tokens):
        sign = 1.0
        while pos < len(tokens) and tokens[pos] in (("op", "+"), ("op", "-")):
            sign = -sign if tokens[pos][1] == "-" else sign
            pos += 1
        coef, name, expect_factor, op = sign, None, True, "*"
        while pos < len(tokens):
            kind, value = tokens[pos]
            if expect_factor:
                if kind == "num":
                    number = float(value)
                    if op == "/":
                        if number == 0:
                            fail("division by zero")
                        coef /= number
                    else:
                        coef *= number
                elif kind == "name":
                    if op == "/":
                        fail(f"cannot divide by the column {value!r}")
                    if name is not None:
                        fail(f"{name!r} and {value!r} in one term: products of columns are not contrasts "
                             "(add their product as a column of the design)")
                    if value not in where:
                        fail(f"unknown name {value!r}; the design's columns are " + ", ".join(columns))
                    name = value
                else:
                    fail(f"expected a name or a number, got {value!r}")
                expect_factor = False
                pos += 1
            elif kind == "op" and value in "*/":
                op, expect_factor = value, True
                pos += 1
            elif kind == "op":  # + or -: the next term
                break
            else:
                fail(f"missing operator before {value!r}")
        if expect_factor:
            fail("ends with an operator" if pos >= len(tokens) else f"misplaced {tokens[pos][1]!r}")
        if name is None:
            fail("a term without a column name (a constant) is not a contrast")
        c[where[name]] += coef
    if not np.any(c):
        raise InputDataError(f"contrast {expression!r}: all coefficients are zero")
    bad = [n for n in columns if not _NAME.match(n)]
    if bad and logger.isEnabledFor(logging.DEBUG):
        logger.debug("columns that a contrast cannot name (not identifiers): %s", ", ".join(bad))
    return c
