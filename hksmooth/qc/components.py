"""The report of a connected-components run (``hksmooth components MASK --report``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputDataError
from . import figures, style
from .html import Report, Section, escape, figure_html, make_provenance, raw, table_html
from .volume import image_units

__all__ = ["components_report"]


def _swatch(rgba) -> str:
    r, g, b = (int(round(255 * c)) for c in rgba[:3])
    css = f"display:inline-block;width:1.2em;height:1em;background:rgb({r},{g},{b});border:1px solid #555"
    return f'<span style="{css}"></span>'


def components_report(analysis, mask_img, *, provenance=None, title: str | None = None) -> Report:
    """The quality-control report of :func:`hksmooth.find_components` on a mask image.

    Parameters
    ----------
    analysis : ComponentAnalysis
        With its domain (as :func:`hksmooth.find_components` returns it).
    mask_img : nibabel image
        The mask the domain was built from (for the affine and units).
    provenance : Provenance, optional

    Returns
    -------
    Report
        Sections ``labels`` (the pieces coloured, seen along each axis, with
        their voxel counts) and ``counts`` (the three ways of counting).
    """
    if getattr(analysis, "domain", None) is None:
        raise InputDataError("the component analysis has no domain; use hksmooth.find_components(domain)")
    if provenance is None:
        provenance = make_provenance(inputs=[("mask", mask_img.get_filename())])
    labels = analysis.label_volume()
    k = int(analysis.n_components)
    units = image_units(mask_img)
    spacing = np.linalg.norm(np.asarray(mask_img.affine, dtype=float)[:3, : labels.ndim], axis=0)
    voxels = np.bincount(labels.ravel(), minlength=k + 1)[1:]
    voxel_volume = float(np.prod(spacing))
    name = Path(mask_img.get_filename()).name if mask_img.get_filename() else "the mask"
    legend = [f"{i + 1}: {int(voxels[i])}" for i in range(k)]
    fig = figures.label_projections(
        labels, spacing, units=units, legend=legend,
        title=f"{name}: {k} connected piece(s), coloured by label (first piece met along each axis)",
    )
    colours = style.label_colours(k)
    caption = (
        "Each view shows, for every ray along one image axis, the first piece it meets, so every piece is "
        "visible whatever the slice; the legend gives each label's voxel count."
    )
    rows = [(raw(_swatch(colours[i])), i + 1, int(voxels[i]), float(voxels[i] * voxel_volume))
            for i in range(k)]
    body = figure_html(figures.png_bytes(fig), alt="label projections", caption=caption)
    body += table_html(("colour", "piece", "voxels", f"volume ({style.power(units, 3)})"), rows, table_id="pieces-table")
    sections = [Section("labels", "Connected pieces", body)]

    counts = [
        ("multiplicity of the zero Neumann eigenvalue", int(analysis.n_zero_eigenvalues)),
        (f"constant groups after smoothing at sigma = {analysis.sigma:.4g} {style.power(units, 2)} "
         f"({analysis.smoothing_method}; exp(-sigma lambda_1) = {analysis.decay:.1e})", int(analysis.n_smoothed_groups)),
        (f"graph search ({analysis.reference})", int(analysis.n_reference)),
    ]
    body = table_html(("way of counting", "pieces"), counts, table_id="counts-table")
    body += (f'<p class="note">All three agree (a disagreement is an error). First non-zero Neumann eigenvalue '
             f'lambda_1 = {analysis.first_nonzero_eigenvalue:.6g} 1/{escape(style.power(units, 2))}'
             + (f"; connectivity {analysis.connectivity}" if analysis.connectivity else "") + ".</p>")
    body += table_html(("stage", "seconds"), [(kk, float(v)) for kk, v in analysis.timings.items()],
                       caption="Stage timings", table_id="timings-table")
    sections.append(Section("counts", "Three ways of counting", body))
    facts = (
        ("mask", name),
        ("pieces", f"{k}" + (f" (connectivity {analysis.connectivity})" if analysis.connectivity else "")),
        ("voxels", f"{int(voxels.sum())} in total; largest piece {int(voxels.max())}, smallest {int(voxels.min())}"),
        ("agreement", "zero eigenvalues, large-sigma smoothing and graph search agree"),
    )
    return Report(
        title=title or f"hksmooth components report: {name}",
        lead=f"The connected pieces of {name}, counted from the heat kernel and checked by a graph search.",
        facts=facts,
        sections=tuple(sections),
        provenance=provenance,
        kind="components",
    )
