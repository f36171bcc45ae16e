"""The report of a CIFTI-2 smoothing (``hksmooth cifti ... --report``).

One page for the whole file: a table of the structures (how each was
smoothed), the cortical surfaces rendered with the input, output and
difference of one map (the medial wall, absent from the file, grey), the
volume structures on three planes of their grid (named by the affine), a
histogram per kind of structure, and the provenance.
"""

from __future__ import annotations

import logging

import numpy as np

from ..errors import InputDataError
from . import figures, render, style
from .html import Report, Section, escape, figure_html, make_provenance, table_html
from .surface import difference_figure
from .volume import crop_box, display_planes

__all__ = ["cifti_report"]

logger = logging.getLogger(__name__)


def _short(name: str) -> str:
    return name.replace("CIFTI_STRUCTURE_", "")


def cifti_report(original, smoothed, structures, *, meshes=None, sigma: float, column: int = 0, provenance=None,
                 title: str | None = None) -> Report:
    """The quality-control report of :func:`hksmooth.smooth_cifti`.

    Parameters
    ----------
    original, smoothed : nibabel.cifti2.Cifti2Image
        Input and output (maps x grayordinates, the same brain models).
    structures : sequence of StructureSmoothing
        From ``smooth_cifti(..., return_info=True)``.
    meshes : dict, optional
        Structure name -> ``(vertices, faces)`` of the surfaces to render
        (those not given are listed, not drawn).
    sigma : float
        Bandwidth (mm^2).
    column : int
        The map (row of the file) shown.
    provenance : Provenance, optional

    Returns
    -------
    Report
        Sections ``structures``, ``surfaces`` (when a mesh is given),
        ``volume`` (when the file has volume structures), ``histogram``.
    """
    models = original.header.get_axis(1)
    data_in = np.asarray(original.get_fdata(dtype=np.float64))
    data_out = np.asarray(smoothed.get_fdata(dtype=np.float64))
    if data_in.shape != data_out.shape:
        raise InputDataError(f"input {data_in.shape} and output {data_out.shape} of the report differ in shape")
    if not 0 <= column < data_in.shape[0]:
        raise InputDataError(f"column {column} is not a map of the file (it has {data_in.shape[0]})")
    if provenance is None:
        provenance = make_provenance()
    a, b = data_in[column], data_out[column]
    meshes = meshes or {}
    by_name = {s.name: s for s in structures}
    sections = []

    rows = []
    for s in structures:
        info = s.info
        rows.append((_short(s.name), s.model, s.n_grayordinates, s.n_smoothed,
                     info.method if info else "unsmoothed", info.mass if info else "",
                     info.bc if info else "", f"{float(np.max(info.error_estimate)):.2e}" if info else ""))
    body = table_html(("structure", "model", "grayordinates", "smoothed", "method", "mass", "bc", "error bound"),
                      rows, table_id="structures-table")
    sections.append(Section("structures", "Structures", body + (
        '<p class="note">Each structure is smoothed on its own domain: the cortices on their meshes restricted to '
        "the vertices the file has (the medial wall is outside, its border a boundary), the volume structures "
        "in their voxels; nothing crosses between structures.</p>")))

    lim = figures.value_limits(a, b)
    dlim = figures.symmetric_limits(b - a)
    surface_parts = []
    for name, slc, sub in models.iter_structures():
        if not sub.surface_mask.all() or name not in meshes:
            continue
        v, f = meshes[name]
        v = np.asarray(v, dtype=float)
        full_in, full_out = np.full(len(v), np.nan), np.full(len(v), np.nan)
        full_in[sub.vertex], full_out[sub.vertex] = a[slc], b[slc]
        hemisphere = "left" if "LEFT" in name else ("right" if "RIGHT" in name else None)
        views = render.surface_views(v, hemisphere)
        png, alt = difference_figure(v, np.asarray(f), full_in, full_out, views,
                                     title=f"{_short(name)}: map {column}, input, output and difference",
                                     lim=lim, dlim=dlim)
        surface_parts.append(figure_html(png, alt=alt, caption=(
            f"{escape(_short(name))}: {by_name[name].n_smoothed} of {len(v)} vertices smoothed; grey: vertices "
            "the file does not have (the medial wall). Input and output share one colour scale.")))
    if surface_parts:
        sections.append(Section("surfaces", "Cortical surfaces", "".join(surface_parts)))

    volume = [(name, slc, sub) for name, slc, sub in models.iter_structures() if not sub.surface_mask.all()]
    if volume:
        shape = tuple(int(n) for n in models.volume_shape)
        mask = np.zeros(shape, dtype=bool)
        vin, vout = np.full(shape, np.nan), np.full(shape, np.nan)
        for name, slc, sub in volume:
            ijk = tuple(np.asarray(sub.voxel).T)
            mask[ijk] = True
            vin[ijk], vout[ijk] = a[slc], b[slc]
        spacing = np.sqrt((np.asarray(models.affine, float)[:3, :3] ** 2).sum(axis=0))
        centroid = np.clip(np.round(np.argwhere(mask).mean(axis=0)).astype(int), 0, np.array(shape) - 1)
        planes, _ = display_planes(mask, centroid)
        box = crop_box(mask, 2)
        offset = np.array([s.start for s in box])
        fig = figures.slice_grid(
            [("input", vin[box], style.VALUE_CMAP, lim, "value (data units)"),
             ("output", vout[box], style.VALUE_CMAP, lim, "value (data units)"),
             ("output - input", (vout - vin)[box], style.SIGNED_CMAP, dlim, "difference (data units)")],
            mask[box], planes - offset, spacing, units="mm", offset=offset, affine=models.affine,
            title=f"volume structures: map {column}, input, output and difference",
        )
        names = ", ".join(_short(n) for n, _, _ in volume)
        sections.append(Section("volume", "Volume structures", figure_html(
            figures.png_bytes(fig), alt="slices of the volume structures",
            caption=f"{escape(names)} on three planes of the file's volume grid (grey: outside every structure)."
                    " The outline is the union of the structures; each was smoothed in its own voxels.")))

    series = []
    for model in ("surface", "volume"):
        cols = np.concatenate([np.arange(slc.start, slc.stop if slc.stop is not None else len(models))
                               for name, slc, sub in models.iter_structures()
                               if (sub.surface_mask.all()) == (model == "surface")] or [np.zeros(0, int)])
        if cols.size:
            series += [(f"{model} input", a[cols]), (f"{model} output", b[cols])]
    fig = figures.histogram(series, xlabel="value (data units)", ylabel="grayordinates",
                            title=f"map {column}: input and output by kind of structure")
    sections.append(Section("histogram", "Histogram", figure_html(
        figures.png_bytes(fig), alt="histogram", caption="Smoothing narrows each distribution.")))

    smoothed_infos = [s.info for s in structures if s.info is not None]
    worst = max((float(np.max(i.error_estimate)) for i in smoothed_infos), default=0.0)
    methods = sorted({i.method for i in smoothed_infos})
    facts = (
        ("file", f"{data_in.shape[0]} map(s) x {data_in.shape[1]} grayordinates, {len(structures)} structures"),
        ("bandwidth", f"sigma = {sigma:.4g} mm^2"),
        ("method", f"{', '.join(methods) or 'none'}; largest error bound {worst:.1e}"),
    )
    return Report(
        title=title or "hksmooth CIFTI report",
        lead=(f"Heat-kernel smoothing of a dense CIFTI-2 file at sigma = {sigma:.4g} mm^2, each structure on its "
              "own domain."),
        facts=facts,
        sections=tuple(sections),
        provenance=provenance,
        kind="cifti",
    )
