"""The report of smoothing on a triangle surface (``hksmooth surface ... --report``).

The surface is rendered off screen with pyvista (:mod:`hksmooth.qc.render`)
from two opposite views (lateral and medial for a hemisphere), the colour
bars are matplotlib's.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from ..errors import InputDataError
from ..heat import sigma_to_fwhm
from . import figures, render, style
from .html import Report, Section, escape, make_provenance, table_html
from .measures import impulse_response, noise_field_count, noise_smoothness, probe_point
from .volume import figure_section, method_rows, run_facts, run_lead, smoothness_section

__all__ = ["surface_report", "views_figure"]

logger = logging.getLogger(__name__)


def views_figure(vertices, faces, panels, views, *, title, colourbars, focus=None):
    """Render each ``(label, points, scalars, cmap, clim, marker)`` from every view into one figure.

    With ``focus`` ``(point, radius)``, a close-up of the first view is added to each row.
    """
    images, titles = [], []
    for label, pts, scalars, cmap, clim, marker in panels:
        pts = pts if pts is not None else vertices
        imgs = render.render_surface(pts, faces, scalars, cmap=cmap, clim=clim, views=views, marker=marker)
        names = [v[0] for v in views]
        if focus is not None:
            imgs += render.render_surface(pts, faces, scalars, cmap=cmap, clim=clim, views=views[:1],
                                          marker=marker, focus=focus)
            names.append(f"{views[0][0]}, close-up")
        for vname, img in zip(names, imgs):
            images.append(img)
            titles.append(f"{label}, {vname}")
    n_cols = len(views) + (focus is not None)
    fig = figures.panel_grid(images, titles, n_cols=n_cols, title=title, colourbars=colourbars)
    return figures.png_bytes(fig), "rendered views: " + "; ".join(titles)


def difference_figure(vertices, faces, before, after, views, *, title, lim, dlim):
    """Input, output and output - input from every view: the first two on the colour scale ``lim``, the
    difference on ``dlim`` (:func:`views_figure`)."""
    return views_figure(
        vertices, faces,
        [("input", None, before, style.VALUE_CMAP, lim, None),
         ("output", None, after, style.VALUE_CMAP, lim, None),
         ("output - input", None, after - before, style.SIGNED_CMAP, dlim, None)],
        views, title=title,
        colourbars=[(style.VALUE_CMAP, lim, "value (data units)", [0, 1, 2, 3]),
                    (style.SIGNED_CMAP, dlim, "difference (data units)", [4, 5])],
    )


def surface_report(domain, values, smoothed, info, *, sigma: float, data_name: str = "data", mesh_name: str = "",
                   column: int = 0, coordinates: bool = False, hemisphere=None, units: str = "mm",
                   provenance=None, n_noise_fields=None, seed: int = 0,
                   title: str | None = None, roi: bool = False) -> Report:
    """The quality-control report of per-vertex smoothing on a triangle surface.

    Parameters
    ----------
    domain : SurfaceDomain
        The surface (``Domain.from_mesh``).
    values, smoothed : ndarray, shape (n,) or (n, m)
        Input and output at the vertices.
    info : SmoothingInfo
        From :func:`hksmooth.heat_kernel_smooth` with ``return_info=True``.
    sigma : float
        Bandwidth (``units`` squared).
    data_name, mesh_name : str
        Names for titles.
    column : int
        The column of ``values`` shown (``m > 1``).
    coordinates : bool
        ``values`` are the vertex coordinates (``--data coords``): the input
        and the smoothed surface are drawn, coloured by the distance moved.
    hemisphere : {'left', 'right', None}
        Views lateral and medial for a hemisphere, else along the thinnest axis.
    units : str
        Length unit of the mesh coordinates.
    provenance : Provenance, optional
    roi : bool
        ``domain`` is a region of interest of a larger surface (``--roi``,
        ``--nan exclude``): its border is the region's, not the surface's, so
        the heat kernel shown is that of the vertex deepest inside the region
        (farthest from its border), not of a border vertex.

    Returns
    -------
    Report
        Sections ``views``, ``kernel``, ``histogram``, ``smoothness`` and ``method``.
    """
    t0 = time.perf_counter()
    vin = np.asarray(values, dtype=float)
    vout = np.asarray(smoothed, dtype=float)
    if vin.shape != vout.shape or vin.shape[0] != domain.n_points:
        raise InputDataError(f"values {vin.shape} and smoothed {vout.shape} must both have {domain.n_points} rows")
    if provenance is None:
        provenance = make_provenance()
    vin2 = vin.reshape(domain.n_points, -1)
    vout2 = vout.reshape(domain.n_points, -1)
    faces = domain.faces
    verts = np.asarray(domain.points, dtype=float)
    views = render.surface_views(verts, hemisphere)
    fwhm = float(sigma_to_fwhm(sigma))
    label = mesh_name or "the surface"
    sections = []

    # ---------------------------------------------------------- views
    if coordinates:
        moved = np.linalg.norm(vout2[:, :3] - vin2[:, :3], axis=1)
        mlim = (0.0, float(np.percentile(moved, 99.5)) or 1.0)
        png, alt = views_figure(
            verts, faces,
            [("input surface", vin2[:, :3], None, None, None, None),
             ("smoothed surface", vout2[:, :3], moved, style.MAGNITUDE_CMAP, mlim, None)],
            views, title=f"{label}: the surface and its smoothed coordinates (sigma = {sigma:.4g} {style.power(units, 2)})",
            colourbars=[(style.MAGNITUDE_CMAP, mlim, f"distance moved ({units})", [2, 3])],
        )
        caption = ("The vertex coordinates smoothed: noise and fine detail go first; with Neumann conditions the "
                   "area-weighted centroid stays put. The smoothed surface is coloured by how far each vertex moved.")
        hist_series = [("distance moved", moved)]
        hist_x = f"distance moved ({units})"
    else:
        a, b = vin2[:, column], vout2[:, column]
        lim = figures.value_limits(a, b)
        dlim = figures.symmetric_limits(b - a)
        png, alt = difference_figure(verts, faces, a, b, views, title=f"{label}: {data_name}, input, output and "
                                     "difference", lim=lim, dlim=dlim)
        caption = ("Input and output share one colour scale (1st to 99th percentile); the difference has its own, "
                   "symmetric about 0. The difference should look like noise, with no pattern that follows the "
                   "surface's folds or its boundary.")
        hist_series = [("input", a), ("output", b)]
        hist_x = "value (data units)"
    sections.append(figure_section("views", "Input, output and difference", png, alt=alt, caption=caption))

    # ---------------------------------------------------------- kernel
    t1 = time.perf_counter()
    p = probe_point(domain, bc=info.bc, toward=views[0][1], interior=roi)
    kernel, kinfo = impulse_response(domain, p, sigma, bc=info.bc, lumped=info.lumped, tol=1e-6)
    d2 = np.sum((verts - verts[p]) ** 2, axis=1)
    euclid = np.exp(-d2 / (4.0 * sigma))
    euclid /= float(euclid @ domain.point_masses)
    from ..analysis.geodesic import geodesic_distance

    geo = geodesic_distance(domain, p)
    far = ~(geo <= 2.0 * fwhm)
    heat_far = float(kernel[far] @ domain.point_masses[far])
    euclid_far = float(euclid[far] @ domain.point_masses[far])
    heat_integral = float(np.sum(domain.mass(kinfo.lumped) @ kernel))  # the mass the smoothing used
    peak = float(max(kernel.max(), euclid.max()))
    klim = (0.0, peak)

    def shown(k):  # below 1 % of the peak: grey, so that the kernel's support shows
        return np.where(k >= 0.01 * peak, k, np.nan)

    # the close-up's disc: 2.5 FWHM, or the whole surface for a kernel wider than it (a camera 1e150 away
    # draws nothing)
    extent = float(np.ptp(verts, axis=0).max())
    close = min(2.5 * fwhm, extent)
    png, alt = views_figure(
        verts, faces,
        [("heat kernel (hksmooth)", None, shown(kernel), style.MAGNITUDE_CMAP, klim, verts[p]),
         ("Euclidean Gaussian", None, shown(euclid), style.MAGNITUDE_CMAP, klim, verts[p])],
        views, focus=(verts[p], close),
        title=(f"Heat kernel of vertex {p} at sigma = {sigma:.4g} {style.power(units, 2)}: {100 * heat_far:.2f}% "
               f"beyond 2 FWHM along the surface; Euclidean Gaussian {100 * euclid_far:.2f}%"),
        colourbars=[(style.MAGNITUDE_CMAP, klim, f"kernel density (1/{style.power(units, 2)})", [0, 1, 2, 3, 4, 5])],
    )
    if not domain.has_boundary:
        where = "no boundary: the point facing the first view, near the centroid's line of sight"
    elif roi and not domain.boundary[p]:
        where = "inside the region of interest, the vertex farthest from its border"
    elif domain.boundary[p]:
        where = "on the boundary, nearest the centroid"
    else:
        where = "next to the boundary (Dirichlet: u = 0 on it), nearest the centroid"
    caption = (
        f"K_sigma(p, .) for vertex p (cyan sphere, {escape(where)}), computed by smoothing a unit impulse at p "
        f"(exact method, {escape(kinfo.mass)} mass, bc {escape(kinfo.bc)}); its integral over the surface is "
        f"{heat_integral:.4f}. It spreads along the surface: {100 * heat_far:.2f}% of it lies farther than 2 FWHM "
        f"({2 * fwhm:.3g} {escape(units)}) along the surface (heat-method geodesic distance). A Gaussian of the same "
        f"sigma in Euclidean distance (what smoothing in the volume does) puts {100 * euclid_far:.2f}% there: "
        f"weight that jumps across folds and gaps. Grey: below 1% of the peak; the close-up shows "
        + ("a disc of radius 2.5 FWHM around p." if close < extent else
           "the whole surface around p (2.5 FWHM is wider than the surface).")
    )
    sections.append(figure_section("kernel", "Heat kernel of one vertex", png, alt=alt, caption=caption))
    t_kernel = time.perf_counter() - t1

    # ---------------------------------------------------------- histogram
    which = f", column {column}" if vin2.shape[1] > 1 and not coordinates else ""
    fig = figures.histogram(hist_series, xlabel=hist_x, ylabel="vertices", title=f"{data_name} at the vertices{which}")
    sections.append(figure_section("histogram", "Histogram", fig, alt="histogram",
                                   caption="Smoothing narrows the distribution."))

    # ---------------------------------------------------------- smoothness
    t1 = time.perf_counter()
    n_fields = n_noise_fields or noise_field_count(domain, sigma)
    sm = noise_smoothness(domain, sigma, bc=info.bc, lumped=info.lumped, tol=1e-6, n_fields=n_fields, seed=seed)
    t_smooth = time.perf_counter() - t1
    note = ("White noise smoothed as the data were (exact method, same bc and mass), measured by "
            "hksmooth.effective_smoothness from the correlation of the mesh's neighbouring vertices "
            "(FWHM = sqrt(4 ln 2 / lambda), lambda = -2 ln(rho) / d^2, pooled over all edges). On a mesh the "
            "FWHM maps to sigma by the continuum law 4 sqrt(sigma ln 2), with no calibration to the mesh: on a "
            "coarse mesh (2 edges per FWHM) the measured value can differ from the request by 20 % (lower with "
            "the lumped mass, higher with the consistent one; see the README).")
    sections.append(smoothness_section([(f"smoothed white noise ({n_fields} fields)", sm)], sigma,
                                       units=units, axis_names=["all edges"], note=note))

    # ---------------------------------------------------------- method
    extra = [
        ("surface", f"{domain.n_points} vertices, {len(faces)} triangles, {int(domain.boundary.sum())} boundary "
                    f"vertices, {domain.n_components} connected piece(s)"),
        (f"area ({style.power(units, 2)})", float(domain.measure)),
    ]
    rows = method_rows(info, sigma=sigma, units=units, extra=extra)
    timings = [("smoothing (with any eigen-solve)", float(info.elapsed)),
               ("report: heat kernel and geodesics", t_kernel), ("report: smoothness estimate", t_smooth)]
    body = (table_html(("quantity", "value"), rows, table_id="method-table")
            + table_html(("stage", "seconds"), timings, table_id="timings-table", caption="Stage timings"))
    sections.append(Section("method", "Method", body))

    facts = (
        ("surface", f"{label}: {domain.n_points} vertices, {domain.n_components} piece(s)"),
        ("data", data_name),
        *run_facts(info, sigma=sigma, units=units, error_bound=float(np.max(info.error_estimate))),
        ("effective FWHM", f"{sm.fwhm_mean:.3g} {units} (requested {fwhm:.3g})"),
    )
    logger.info("surface report built in %.2f s", time.perf_counter() - t0)
    return Report(
        title=title or f"hksmooth surface report: {label}",
        lead=run_lead(data_name, f"on {label}", info, sigma=sigma, units=units),
        facts=facts,
        sections=tuple(sections),
        provenance=provenance,
        kind="surface",
        extra={"heat_far": heat_far, "euclid_far": euclid_far, "probe": p, "smoothness": sm,
               "heat_integral": heat_integral},
    )
