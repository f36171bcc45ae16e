"""The figures of the reports (and of the example gallery), as PNG bytes.

matplotlib is imported when a figure is drawn, never on ``import hksmooth``;
figures are :class:`matplotlib.figure.Figure` objects drawn with the Agg
canvas (no pyplot state, no display).  Every plot has a title that says what
it shows, labelled axes with units and a colour bar or legend, in the style
of :mod:`hksmooth.qc.style`.
"""

from __future__ import annotations

import io

import numpy as np

from ..errors import HKSmoothError
from . import style

__all__ = [
    "new_figure",
    "suptitle",
    "colormap",
    "png_bytes",
    "image_slices",
    "slice_grid",
    "kernel_slices",
    "GridOrientation",
    "histogram",
    "smoothness_bars",
    "label_projections",
    "panel_grid",
    "thumbnail",
    "symmetric_limits",
    "value_limits",
]


def _matplotlib():
    try:
        import matplotlib
    except ImportError:  # pragma: no cover - a declared dependency
        raise HKSmoothError(
            "the report needs matplotlib; install it with `pip install matplotlib`"
        ) from None
    return matplotlib


def new_figure(width: float, height: float, **kwargs):
    """A matplotlib Figure (inches) with the report style, on the Agg canvas, laid out by constrained layout."""
    _matplotlib()
    from matplotlib.figure import Figure

    with _rc():
        return Figure(figsize=(width, height), layout="constrained", **kwargs)


def suptitle(fig, text: str):
    """A figure title wrapped to the figure's width (never cut off)."""
    import textwrap

    width = max(30, int(fig.get_figwidth() * 72 / (0.6 * style.RC["figure.titlesize"])))
    fig.suptitle("\n".join(textwrap.wrap(text, width)))


def _rc():
    return _matplotlib().rc_context(style.RC)


def png_bytes(fig) -> bytes:
    """The figure as PNG bytes (and the figure released)."""
    buf = io.BytesIO()
    with _rc():
        fig.savefig(buf, format="png", dpi=style.DPI)
    return buf.getvalue()


def value_limits(*arrays, percentiles=(1.0, 99.0)):
    """A shared colour range for arrays of the same quantity (percentiles of their finite values)."""
    vals = np.concatenate([np.asarray(a, dtype=float).ravel() for a in arrays])
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(vals, percentiles)
    if not hi > lo:
        lo, hi = float(vals.min()), float(vals.max())
    if not hi > lo:
        lo, hi = lo - 0.5, hi + 0.5
    return float(lo), float(hi)


def symmetric_limits(*arrays, percentile=99.5):
    """``(-m, m)`` for a signed quantity (``m`` a high percentile of its magnitude)."""
    vals = np.concatenate([np.abs(np.asarray(a, dtype=float)).ravel() for a in arrays])
    vals = vals[np.isfinite(vals)]
    m = float(np.percentile(vals, percentile)) if vals.size else 0.0
    if not m > 0:
        m = float(vals.max()) if vals.size and vals.max() > 0 else 1.0
    return -m, m


def colormap(name):
    """A matplotlib colour map by name, with the style's grey for NaN (outside the domain)."""
    return _matplotlib().colormaps[name].with_extremes(bad=style.OUTSIDE_COLOUR)


# ------------------------------------------------------------ image slices
def image_slices(volume, centre):
    """The planes through ``centre`` of a 2D or 3D array: list of ``(name, axis, plane)``.

    ``plane`` is 2D with the remaining axes in order (rows = the lower axis).
    """
    volume = np.asarray(volume)
    if volume.ndim == 2:
        return [("plane", None, volume)]
    names = "ijk"
    out = []
    for axis in range(3):
        index = [slice(None)] * 3
        index[axis] = int(centre[axis])
        out.append((f"{names[axis]} = {int(centre[axis])}", axis, volume[tuple(index)]))
    return out


def _plane_axes(axis, ndim):
    names = "ijk"
    if ndim == 2:
        return "i", "j", (0, 1)
    rest = [a for a in range(3) if a != axis]
    return names[rest[0]], names[rest[1]], tuple(rest)


#: where a voxel axis points in RAS world coordinates: the letter it increases toward, and the opposite
_TOWARD, _FROM = ("R", "A", "S"), ("L", "P", "I")
#: the plane whose normal is world axis x, y, z
_PLANE_NAMES = ("sagittal", "coronal", "axial")


class GridOrientation:
    """How an image's voxel axes lie in its world (the affine, RAS+ as NIfTI defines it).

    For each voxel axis: the anatomical direction it increases toward (as
    :func:`nibabel.aff2axcodes`: ``'L'``, ``'A'``, ``'S'``, ...) and, when the
    axis runs along one world axis (no rotation mixing it with another, as
    in most scanner images), the world coordinate of every voxel, so that a
    figure's axes read world coordinates; an oblique axis reads distance
    from the grid's corner voxel.  Without an affine: distance from the
    corner and no direction.
    """

    def __init__(self, affine, ndim: int, spacing):
        self.ndim = int(ndim)
        self.spacing = [float(h) for h in spacing]
        self.world_axis, self.toward, self.aligned = [], [], []
        self.start, self.step = [], []
        A = None if affine is None else np.asarray(affine, dtype=float)
        for a in range(self.ndim):
            if A is None:
                self.world_axis.append(None)
                self.toward.append("")
                self.aligned.append(False)
            else:
                col = A[:3, a]
                w = int(np.argmax(np.abs(col)))
                others = np.delete(np.abs(col), w)
                self.world_axis.append(w)
                self.toward.append(_TOWARD[w] if col[w] > 0 else _FROM[w])
                self.aligned.append(bool(np.all(others <= 1e-6 * abs(col[w]))))
            if self.aligned[a]:  # voxel index i is at world coordinate A[w, 3] + A[w, a] i
                self.start.append(float(A[self.world_axis[a], 3]))
                self.step.append(float(A[self.world_axis[a], a]))
            else:  # the centre of voxel i is at (i + 1/2) h from the grid's corner
                self.start.append(0.5 * self.spacing[a])
                self.step.append(self.spacing[a])
        self.affine = A

    def coordinate(self, axis: int, index):
        """The figure coordinate of voxel ``index`` (its centre) along voxel ``axis``."""
        return self.start[axis] + self.step[axis] * np.asarray(index, dtype=float)

    def label(self, axis: int, units: str) -> str:
        """Axis label: the voxel axis, the anatomical direction it runs in, and what the numbers are."""
        name = "ijk"[axis]
        if self.world_axis[axis] is None:
            return f"along {name} ({units} from the corner voxel)"
        w = self.world_axis[axis]
        toward = self.toward[axis]
        start = _FROM[w] if toward == _TOWARD[w] else _TOWARD[w]
        if self.aligned[axis]:
            return f"{name}: {start} to {toward}, world {'xyz'[w]} ({units})"
        return f"{name}: about {start} to {toward} (oblique), {units} from the corner voxel"

    def plane(self, axis, index) -> str:
        """The name of the plane of constant voxel ``axis`` at ``index``: anatomy and world position."""
        if axis is None or self.world_axis[axis] is None:
            return "" if axis is None else f"{'ijk'[axis]} = {int(index)}"
        w = self.world_axis[axis]
        if self.aligned[axis]:
            return (f"{_PLANE_NAMES[w]} {'ijk'[axis]} = {int(index)}, "
                    f"{'xyz'[w]} = {float(self.coordinate(axis, index)):.4g}")
        return f"about {_PLANE_NAMES[w]} {'ijk'[axis]} = {int(index)}"

    def codes(self) -> str:
        """``'i to L, j to A, k to S'``: where each voxel axis increases."""
        if self.affine is None:
            return ""
        return ", ".join(f"{'ijk'[a]} to {self.toward[a]}" + ("" if self.aligned[a] else " (oblique)")
                         for a in range(self.ndim))

    def world_point(self, index) -> tuple:
        """The world coordinates of a voxel (its centre)."""
        ijk = np.zeros(3)
        ijk[: self.ndim] = np.asarray(index, dtype=float)[: self.ndim]
        return tuple(float(v) for v in self.affine[:3, :3] @ ijk + self.affine[:3, 3])


def _show_plane(ax, plane, mask_plane, spacing, axes_pair, *, cmap, vmin, vmax, outside_nan=True,
                outline=True, marker=None, offset=None, gamma=None, orientation=None):
    """imshow of a plane (first axis horizontal) in physical units, the domain outline on top.

    ``offset`` is the voxel index of the plane's first pixel (for a cropped
    plane).  The axes read world coordinates along voxel axes that run along
    one world axis (``orientation``, a :class:`GridOrientation`), else the
    distance from the grid's corner voxel.  The image is drawn in voxel
    order; an axis that runs toward smaller world coordinates reads downward.
    """
    from matplotlib.colors import Normalize, PowerNorm

    data = np.asarray(plane, dtype=float)
    if outside_nan:
        data = np.where(mask_plane, data, np.nan)
    grid = orientation if orientation is not None else GridOrientation(None, max(axes_pair) + 1, spacing)
    a0, a1 = axes_pair
    o0, o1 = (0, 0) if offset is None else (offset[a0], offset[a1])

    def edges(axis, first, n):  # pixel edges: half a voxel beyond the first and last centres
        return float(grid.coordinate(axis, first - 0.5)), float(grid.coordinate(axis, first + n - 0.5))

    extent = (*edges(a0, o0, data.shape[0]), *edges(a1, o1, data.shape[1]))
    norm = PowerNorm(gamma, vmin=vmin, vmax=vmax) if gamma else Normalize(vmin, vmax)
    im = ax.imshow(data.T, origin="lower", cmap=colormap(cmap), norm=norm, extent=extent,
                   interpolation="nearest", aspect="equal")
    if outline and mask_plane.any() and not mask_plane.all():
        x = grid.coordinate(a0, o0 + np.arange(mask_plane.shape[0]))
        y = grid.coordinate(a1, o1 + np.arange(mask_plane.shape[1]))
        ax.contour(x, y, mask_plane.T.astype(float), levels=[0.5], colors=style.outline_colour(cmap), linewidths=1.0)
    if marker is not None:
        ax.plot(grid.coordinate(a0, o0 + marker[0]), grid.coordinate(a1, o1 + marker[1]), "+", color="cyan",
                ms=14, mew=2)
    return im


def slice_grid(rows, mask, centre, spacing, *, units: str, title: str, offset=None, affine=None):
    """Rows of planes through ``centre`` (three for 3D, one for 2D), each row with its colour bar.

    With the image's ``affine`` the planes are named (sagittal, coronal,
    axial, with their world coordinate) and the axes say which way they run
    (``L`` to ``R`` ...) and read world coordinates (:class:`GridOrientation`).

    Parameters
    ----------
    rows : list of (label, volume, cmap, (vmin, vmax), colourbar_label)
        Rows sharing a ``colourbar_label`` share one colour bar (and must
        share their range).
    mask : ndarray of bool
        The domain on the grid (drawn as an outline; outside is grey).
    centre : sequence of int
        Voxel index the planes go through.
    spacing : sequence of float
        Voxel sizes (``units``).
    offset : sequence of int, optional
        Voxel index of the arrays' first voxel in the full grid (cropped arrays).
    """
    mask = np.asarray(mask, dtype=bool)
    n_cols = 1 if mask.ndim == 2 else 3
    fig = new_figure(4.2 * n_cols + 1.6, 3.3 * len(rows) + 0.6)
    axes = np.array(fig.subplots(len(rows), n_cols, squeeze=False))
    mask_planes = image_slices(mask, centre)
    grid = GridOrientation(affine, mask.ndim, spacing)
    groups = {}
    for r, (label, vol, cmap, (vmin, vmax), cb_label) in enumerate(rows):
        for c, (name, axis, plane) in enumerate(image_slices(vol, centre)):
            ax = axes[r, c]
            _, _, pair = _plane_axes(axis, mask.ndim)
            im = _show_plane(ax, plane, mask_planes[c][2], spacing, pair, cmap=cmap, vmin=vmin, vmax=vmax,
                             offset=offset, orientation=grid)
            ax.set_title(_panel_title(label, name, axis, offset, grid))
            ax.set_xlabel(grid.label(pair[0], units))
            ax.set_ylabel(grid.label(pair[1], units))
        groups.setdefault(cb_label, []).append((r, im))
    for cb_label, members in groups.items():
        rows_idx = [r for r, _ in members]
        fig.colorbar(members[0][1], ax=list(axes[rows_idx, :].ravel()), label=cb_label, shrink=0.9)
    suptitle(fig, title)
    return fig


def _plane_name(name, axis, offset):
    """``'i = 47'`` in full-grid indices for a plane of a cropped array."""
    if offset is None or axis is None:
        return name
    letter, index = name.split(" = ")
    return f"{letter} = {int(index) + int(offset[axis])}"


def _panel_title(label, name, axis, offset, grid):
    """``'input, axial k = 12, z = 24.5'``: the plane in full-grid indices, named by the affine when there is one."""
    if axis is None:
        return label
    index = int(name.split(" = ")[1]) + (0 if offset is None else int(offset[axis]))
    if grid.affine is None:
        return f"{label}, slice {_plane_name(name, axis, offset)}"
    return f"{label}, {grid.plane(axis, index)}"


def kernel_slices(heat, gauss, mask, probe, spacing, *, units: str, title: str, heat_label: str,
                  gauss_label: str, density_label: str, offset=None, affine=None):
    """The heat kernel (inside the domain) and the box Gaussian (everywhere) through the probe voxel.

    Both on one square-root colour scale (the tails show), the probe marked;
    planes and axes named from ``affine`` as in :func:`slice_grid`.
    """
    mask = np.asarray(mask, dtype=bool)
    n_cols = 1 if mask.ndim == 2 else 3
    fig = new_figure(4.2 * n_cols + 1.6, 6.9)
    axes = np.array(fig.subplots(2, n_cols, squeeze=False))
    planes_m = image_slices(mask, probe)
    grid = GridOrientation(affine, mask.ndim, spacing)
    vmax = float(max(np.nanmax(heat), np.nanmax(gauss)))
    for r, (label, vol, inside_only) in enumerate(((heat_label, heat, True), (gauss_label, gauss, False))):
        for c, (name, axis, plane) in enumerate(image_slices(vol, probe)):
            ax = axes[r, c]
            _, _, pair = _plane_axes(axis, mask.ndim)
            mark = tuple(probe[a] for a in pair)
            im = _show_plane(ax, plane, planes_m[c][2], spacing, pair, cmap=style.MAGNITUDE_CMAP, vmin=0.0,
                             vmax=vmax, outside_nan=inside_only, marker=mark, offset=offset, gamma=0.5,
                             orientation=grid)
            ax.set_title(_panel_title(label, name, axis, offset, grid))
            ax.set_xlabel(grid.label(pair[0], units))
            ax.set_ylabel(grid.label(pair[1], units))
    fig.colorbar(im, ax=list(axes.ravel()), label=density_label + " (square-root scale)", shrink=0.9)
    suptitle(fig, title)
    return fig


# ------------------------------------------------------------ plots
def histogram(series, *, xlabel: str, ylabel: str, title: str, bins: int = 80):
    """Step histograms of several series on shared bins: ``series`` is a list of (label, values)."""
    fig = new_figure(7.5, 4.2)
    ax = fig.subplots()
    finite = [np.asarray(v, dtype=float)[np.isfinite(v)] for _, v in series]
    lo = min(float(v.min()) for v in finite if v.size)
    hi = max(float(v.max()) for v in finite if v.size)
    if not hi > lo:
        lo, hi = lo - 0.5, hi + 0.5
    edges = np.linspace(lo, hi, bins + 1)
    for (label, _), v in zip(series, finite):
        ax.hist(v, bins=edges, histtype="step", lw=2,
                label=f"{label}: mean {v.mean():.4g}, SD {v.std():.3g}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(loc="upper right")
    ax.grid(alpha=0.3)
    return fig


def smoothness_bars(axis_names, estimates, nominal, *, units: str, title: str, nominal_label=None):
    """Estimated FWHM per axis (one bar group per estimate) against the requested FWHM (a line).

    ``estimates`` is a list of ``(label, fwhm per axis)``.  An infinite (or
    NaN) estimate, that of noise smoothed to a constant by a bandwidth far
    beyond the domain, has no bar: its label says ``inf``.
    """
    fig = new_figure(7.5, 4.2)
    ax = fig.subplots()
    n = len(estimates)
    x = np.arange(len(axis_names))
    width = min(0.8 / max(1, n), 0.35 if len(axis_names) == 1 else 0.8)
    top = nominal
    for k, (label, fwhm) in enumerate(estimates):
        fwhm = np.asarray(fwhm, dtype=float)
        finite = np.isfinite(fwhm)
        bars = ax.bar(x + (k - (n - 1) / 2) * width, np.where(finite, fwhm, 0.0), width, label=label)
        ax.bar_label(bars, labels=[f"{v:.3g}" for v in fwhm], padding=2)
        if finite.any():
            top = max(top, float(fwhm[finite].max()))
    label = nominal_label or f"requested: 4 sqrt(sigma ln 2) = {nominal:.3g} {units}"
    ax.axhline(nominal, color="k", ls="--", lw=1.5, label=label)
    ax.set_xticks(x, axis_names)
    ax.set_ylabel(f"FWHM ({units})")
    ax.set_ylim(0, 1.25 * top)
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    return fig


def label_projections(labels, spacing, *, units: str, title: str, legend):
    """Labels (``1..K``, 0 outside) seen along each axis: the first piece met by each ray.

    ``legend`` is a list of strings, one per label.
    """
    _matplotlib()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    labels = np.asarray(labels)
    k = int(labels.max())
    colours = style.label_colours(k)
    cmap = ListedColormap(colours).with_extremes(bad=style.OUTSIDE_COLOUR)
    planes = []
    if labels.ndim == 2:
        planes.append(("the mask", (0, 1), labels))
    else:
        for axis in range(3):
            hit = labels != 0
            first = np.argmax(hit, axis=axis)
            proj = np.take_along_axis(labels, np.expand_dims(first, axis), axis=axis).squeeze(axis)
            rest = tuple(a for a in range(3) if a != axis)
            planes.append((f"seen along {'ijk'[axis]}", rest, proj))
    fig = new_figure(4.2 * len(planes) + 2.6, 4.6)
    axes = np.atleast_1d(fig.subplots(1, len(planes)))
    for ax, (name, pair, plane) in zip(axes, planes):
        data = np.where(plane > 0, plane - 1, np.nan).astype(float)
        h0, h1 = spacing[pair[0]], spacing[pair[1]]
        ax.imshow(data.T, origin="lower", cmap=cmap, vmin=-0.5, vmax=k - 0.5, interpolation="nearest",
                  extent=(0, data.shape[0] * h0, 0, data.shape[1] * h1))
        ax.set_title(name)
        ax.set_xlabel(f"along {'ijk'[pair[0]]} ({units})")
        ax.set_ylabel(f"along {'ijk'[pair[1]]} ({units})")
    handles = [Patch(color=colours[i], label=legend[i]) for i in range(k)]
    fig.legend(handles=handles, loc="outside right center", title="piece: voxels")
    suptitle(fig, title)
    return fig


def panel_grid(images, titles, *, n_cols: int, title: str, colourbars, panel_width: float = 3.6):
    """Rendered images (RGB arrays, e.g. from pyvista) in a grid, with matplotlib colour bars.

    Parameters
    ----------
    images : list of ndarray (h, w, 3)
    titles : list of str
        One per image (long ones are wrapped; put a line break in yourself
        for mathtext titles).
    n_cols : int
    colourbars : list of (cmap, (vmin, vmax), label, panel indices[, scale])
        One colour bar per entry, beside the panels it belongs to (below them
        for a single row of panels); ``scale`` ``'log'`` for a logarithmic bar.
    panel_width : float
        Inches per panel.
    """
    _matplotlib()
    import textwrap

    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import LogNorm, Normalize

    n_rows = -(-len(images) // n_cols)
    h, w = images[0].shape[:2]
    below = n_rows == 1
    height = panel_width * h / w * n_rows + 1.0 + (0.9 * len(colourbars) if below else 0.0)
    width = panel_width * n_cols + (0.0 if below else 1.4 * len(colourbars))
    fig = new_figure(width, height)
    axes = np.array(fig.subplots(n_rows, n_cols, squeeze=False))
    for ax in axes.ravel():
        ax.set_axis_off()
    chars = max(20, int(panel_width * 72 / (0.55 * style.RC["axes.titlesize"])))
    for k, (img, t) in enumerate(zip(images, titles)):
        ax = axes.ravel()[k]
        ax.imshow(img)
        ax.set_title(t if "$" in t else "\n".join(textwrap.fill(line, chars) for line in t.split("\n")))
    for entry in colourbars:
        cmap, (vmin, vmax), label, panels = entry[:4]
        norm = LogNorm(vmin, vmax) if len(entry) > 4 and entry[4] == "log" else Normalize(vmin, vmax)
        sm = ScalarMappable(norm=norm, cmap=_matplotlib().colormaps[cmap])
        if below:
            fig.colorbar(sm, ax=[axes.ravel()[i] for i in panels], label=label, location="bottom",
                         shrink=0.6, aspect=40)
        else:
            bar_height = panel_width * h / w * n_rows
            cb_label = "\n".join(textwrap.wrap(label, max(16, int(bar_height * 72 / (0.6 * style.RC["axes.labelsize"])))))
            fig.colorbar(sm, ax=[axes.ravel()[i] for i in panels], label=cb_label, shrink=0.85)
    suptitle(fig, title)
    return fig


def thumbnail(plane, mask_plane=None, *, size_px: int = 160, cmap: str = style.VALUE_CMAP):
    """A small PNG of a 2D array (no axes), for the rows of a batch report."""
    plane = np.asarray(plane, dtype=float)
    if mask_plane is not None:
        plane = np.where(mask_plane, plane, np.nan)
    vmin, vmax = value_limits(plane)
    aspect = plane.shape[1] / max(1, plane.shape[0])
    fig = new_figure(size_px / style.DPI, size_px * aspect / style.DPI)
    fig.set_layout_engine("none")
    ax = fig.add_axes((0, 0, 1, 1))
    ax.imshow(plane.T, origin="lower", cmap=colormap(cmap), vmin=vmin, vmax=vmax, aspect="auto")
    ax.set_axis_off()
    return png_bytes(fig)
