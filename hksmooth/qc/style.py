"""One look for every figure hksmooth draws: the reports and the example gallery.

Colour maps (perceptually uniform, readable in grey and by colour-blind readers):

* :data:`VALUE_CMAP` for data and smoothed data (one shared range for an
  input and its output);
* :data:`SIGNED_CMAP` for signed quantities centred on 0 (differences,
  eigenfunctions), always with a symmetric range;
* :data:`MAGNITUDE_CMAP` for non-negative quantities that fall off from a
  source or grow from 0 (heat kernels, distances, displacements, HKS);
* :data:`LABEL_CMAP` for labels (connected pieces), one colour per label.

:data:`RC` holds the matplotlib settings (font sizes readable at the
report's width); use it as ``with matplotlib.pyplot.rc_context(RC): ...``.
"""

from __future__ import annotations

__all__ = [
    "VALUE_CMAP",
    "SIGNED_CMAP",
    "MAGNITUDE_CMAP",
    "LABEL_CMAP",
    "OUTSIDE_COLOUR",
    "OUTLINE_COLOUR",
    "RC",
    "DPI",
    "label_colours",
    "outline_colour",
    "power",
]

VALUE_CMAP = "viridis"
SIGNED_CMAP = "RdBu_r"
MAGNITUDE_CMAP = "inferno"
LABEL_CMAP = "tab10"
#: what is outside the domain (NaN in an image panel)
OUTSIDE_COLOUR = "0.88"
#: the domain's outline on image panels (on a signed map, whose 0 is white: dark grey; on a magnitude map: cyan)
OUTLINE_COLOUR = "white"
_OUTLINES = {SIGNED_CMAP: "0.2", MAGNITUDE_CMAP: "cyan"}
#: resolution of the PNG files (pixels per inch of figure size)
DPI = 100

RC = {
    "font.size": 11,
    "axes.titlesize": 12,
    "axes.labelsize": 11,
    "xtick.labelsize": 10,
    "ytick.labelsize": 10,
    "legend.fontsize": 10,
    "figure.titlesize": 13,
    "figure.dpi": DPI,
    "savefig.dpi": DPI,
    "image.interpolation": "nearest",
    "axes.titlepad": 6.0,
}


def label_colours(n: int):
    """``n`` RGBA colours for labels ``0 .. n-1`` from :data:`LABEL_CMAP` (cycled beyond 10)."""
    import matplotlib

    cmap = matplotlib.colormaps[LABEL_CMAP]
    return [cmap(i % cmap.N) for i in range(n)]


def outline_colour(cmap: str) -> str:
    """The colour of the domain's outline drawn over an image in ``cmap``."""
    return _OUTLINES.get(cmap, OUTLINE_COLOUR)


def power(unit: str, exponent: int) -> str:
    """``'mm²'``, ``'mm³'``: a unit to a small power, for titles and labels."""
    sup = {1: "", 2: "\u00b2", 3: "\u00b3", -1: "\u207b\u00b9", -2: "\u207b\u00b2"}
    return f"{unit}{sup[exponent]}"
