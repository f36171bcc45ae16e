"""The report of a volume smoothing run (:func:`hksmooth.smooth_image`, ``hksmooth IMAGE --report``)."""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

import numpy as np

from ..errors import InputDataError
from ..heat import sigma_to_fwhm
from . import figures, style
from .html import Report, Section, check_report_path, escape, figure_html, make_provenance, table_html
from .measures import impulse_response, noise_field_count, noise_smoothness, probe_point

__all__ = ["volume_report", "report", "image_units", "method_rows", "timing_rows", "smoothness_section",
           "display_planes", "crop_box", "run_facts", "run_lead", "figure_section"]

logger = logging.getLogger(__name__)


def image_units(img) -> str:
    """The spatial unit of a NIfTI header (``'mm'``, ``'um'``, ``'m'``), or ``'units'`` when not set."""
    try:
        unit = img.header.get_xyzt_units()[0]
    except Exception:  # not a NIfTI header
        return "units"
    return {"mm": "mm", "micron": "um", "meter": "m"}.get(unit, "units")


def _spacing(affine, ndim) -> np.ndarray:
    return np.linalg.norm(np.asarray(affine, dtype=float)[:3, :ndim], axis=0)


def display_planes(mask, centre):
    """Per axis, the plane through ``centre``, or the fullest plane where that one holds little of the domain.

    Returns ``(index per axis, moved per axis)``: a plane moves when the one
    through ``centre`` holds under half the domain voxels of the fullest plane
    (a sparse domain, such as a vessel tree, whose centroid is outside it).
    """
    mask = np.asarray(mask, dtype=bool)
    index, moved = [], []
    for axis in range(mask.ndim):
        counts = mask.sum(axis=tuple(a for a in range(mask.ndim) if a != axis))
        c = int(centre[axis])
        if counts[c] >= 0.5 * counts.max():
            index.append(c)
            moved.append(False)
        else:
            best = np.flatnonzero(counts == counts.max())
            index.append(int(best[np.argmin(np.abs(best - c))]))
            moved.append(True)
    return np.array(index), moved


def crop_box(mask, margin, *, around=None):
    """Slices of the domain's bounding box grown by ``margin`` voxels (or a box of half-width ``margin`` around a voxel)."""
    mask = np.asarray(mask, dtype=bool)
    if around is None:
        idx = np.argwhere(mask)
        lo, hi = idx.min(axis=0) - margin, idx.max(axis=0) + margin + 1
    else:
        lo, hi = np.asarray(around) - margin, np.asarray(around) + margin + 1
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, mask.shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


def _axes_text(values, digits: int = 4) -> str:
    values = [float(v) for v in values]
    if max(values) - min(values) <= 1e-9 * max(values):
        return f"{values[0]:.{digits}g}"
    return " / ".join(f"{v:.{digits}g}" for v in values)


def method_rows(info, *, sigma: float, units: str, extra=()):
    """Rows (quantity, value) that describe how a run smoothed (a SmoothingReport or SmoothingInfo).

    A run with a :class:`~hksmooth.bandwidth.Bandwidth` (``info.bandwidth``) also shows the FWHM asked
    for and its convention, the sigma per axis and the effective FWHM in the flat interior.
    """
    error = float(np.max(getattr(info, "error_estimate", np.nan)))
    bw = getattr(info, "bandwidth", None)
    rows = [
        ("method", info.method),
        ("why", getattr(info, "reason", "") or "requested"),
        (f"sigma (diffusion time, {style.power(units, 2)})", float(sigma)),
    ]
    if bw is not None and bw.fwhm is not None:
        rows.append((f"FWHM asked for ({units}), convention", f"{_axes_text(bw.fwhm)}, {bw.convention}"))
    if bw is not None and len(bw.sigma_xyz) > 1:
        rows.append((f"sigma per axis ({style.power(units, 2)})", _axes_text(bw.sigma_xyz)))
    rows.append((f"FWHM = 4 sqrt(sigma ln 2) ({units})", float(sigma_to_fwhm(sigma))))
    if bw is not None and bw.fwhm_effective is not None:
        rows.append((f"effective FWHM per axis in the flat interior ({units})", _axes_text(bw.fwhm_effective)))
    rows += [
        ("boundary condition", info.bc),
        ("mass", info.mass),
        ("operators", _operator_text(info)),
        ("error bound (relative, mass norm)", f"{error:.2e}"),
    ]
    tol = getattr(info, "tol", None)
    if tol is not None:
        rows.append(("tolerance asked (--tol)", f"{tol:.1e}"))
        if error > tol:
            rows.append(("truncation", f"accepted by name (--allow-truncation): the error bound {error:.2e} "
                                       f"exceeds the tolerance {tol:.1e}"))
    if info.method == "spectral":
        rows.append(("eigenmodes", int(info.n_eigs)))
    else:
        rows.append(("Chebyshev degree", int(info.degree)))
    rows.extend(extra)
    return rows


def expected_fwhm(info, sigma: float):
    """``(FWHM, words)``: the smoothness a run should give in the flat interior, and what it is.

    The effective FWHM of the run's grid (:attr:`Bandwidth.fwhm_effective`: the request itself under the
    effective convention) where the domain has a grid, else the continuum law ``4 sqrt(sigma ln 2)``.
    """
    bw = getattr(info, "bandwidth", None)
    if bw is not None and bw.fwhm_effective is not None:
        if bw.fwhm is not None and bw.convention == "effective":
            return np.asarray(bw.fwhm, dtype=float), "requested (effective FWHM)"
        return np.asarray(bw.fwhm_effective, dtype=float), "expected on this grid (flat interior)"
    if bw is not None and bw.fwhm is not None:
        return np.asarray(bw.fwhm[:1], dtype=float), f"requested ({bw.convention} law)"
    return np.array([float(sigma_to_fwhm(sigma))]), "requested: 4 sqrt(sigma ln 2)"


def run_facts(info, *, sigma: float, units: str, error_bound: float):
    """The key facts every smoothing report shows first: bandwidth, method and why, boundary and mass."""
    bw = getattr(info, "bandwidth", None)
    if bw is not None and bw.fwhm is not None:
        band = (f"FWHM {_axes_text(bw.fwhm, 3)} {units} ({bw.convention}), sigma = "
                f"{_axes_text(bw.sigma_xyz)} {style.power(units, 2)}")
    else:
        fwhm, _ = expected_fwhm(info, sigma)
        band = f"sigma = {sigma:.4g} {style.power(units, 2)}, FWHM = {_axes_text(fwhm, 3)} {units}"
    return (
        ("bandwidth", band),
        ("method", f"{info.method} ({getattr(info, 'reason', '') or 'requested'}), error bound {error_bound:.1e}"),
        ("boundary, mass", f"{info.bc}, {info.mass}"),
        ("operators", _operator_text(info)),
    )


def _operator_text(info) -> str:
    """The operator pair and whether it keeps the maximum principle (a SmoothingReport or SmoothingInfo)."""
    monotone = getattr(info, "monotone", None)
    what = {True: "monotone: positivity and the maximum principle hold",
            False: "not monotone: positivity and the maximum principle do not hold",
            None: "monotonicity not known"}[monotone]
    return f"{getattr(info, 'operator', '') or info.mass + ' mass'} ({what})"


def run_lead(what: str, where: str, info, *, sigma: float, units: str) -> str:
    """The sentence under a smoothing report's title."""
    fwhm, _ = expected_fwhm(info, sigma)
    return (f"Heat-kernel smoothing of {what} {where} at sigma = {sigma:.4g} {style.power(units, 2)} "
            f"(FWHM {_axes_text(fwhm, 3)} {units}), {info.bc} boundary condition, {info.method} method.")


def figure_section(key: str, title: str, fig, *, alt: str, caption: str) -> Section:
    """A report section holding one figure (a matplotlib Figure or PNG bytes) and its caption."""
    png = fig if isinstance(fig, (bytes, bytearray)) else figures.png_bytes(fig)
    return Section(key, title, figure_html(png, alt=alt, caption=caption))


def timing_rows(timings: dict):
    labels = {
        "assembly": "domain and operators",
        "assembly_exact": "heat operator of the exact method",
        "eigenbasis": "eigen-solve",
        "smoothing": "smoothing",
    }
    return [(labels.get(k, k), float(v)) for k, v in timings.items()]


def smoothness_section(estimates, sigma: float, *, units: str, axis_names, note: str, info=None) -> Section:
    """The effective-smoothness section: estimated FWHM per axis against the expected one (:func:`expected_fwhm`)."""
    expected, words = expected_fwhm(info, sigma)
    per_axis = np.broadcast_to(expected, (len(axis_names),)) if expected.size in (1, len(axis_names)) else \
        np.full(len(axis_names), float(np.exp(np.mean(np.log(expected)))))
    nominal = float(np.exp(np.mean(np.log(per_axis))))
    fig = figures.smoothness_bars(
        axis_names, [(label, sm.fwhm) for label, sm in estimates], nominal, units=units,
        title=f"Effective smoothness: FWHM estimated per axis vs {words.split(' (')[0]} ({nominal:.3g} {units})",
        nominal_label=f"{words} = {nominal:.3g} {units}",
    )
    if len(axis_names) == 1:
        header = ["estimate", f"FWHM ({units})", "mean / expected", "resels"]
    else:
        header = ["estimate"] + [f"FWHM along {a} ({units})" for a in axis_names] + ["mean / expected", "resels"]
    rows = [
        [label] + [float(v) for v in sm.fwhm] + [float(sm.fwhm_mean / nominal), float(sm.resels)]
        for label, sm in estimates
    ]
    rows.append([words] + [float(v) for v in per_axis] + [1.0, ""])
    if not all(np.isfinite(sm.fwhm).all() for _, sm in estimates):
        note += (" An infinite FWHM: the smoothed noise is constant to rounding on the neighbour pairs of that axis, "
                 "as with a bandwidth far beyond the domain, where the result is the mean of each piece.")
    body = figure_html(figures.png_bytes(fig), alt="bar chart of the estimated FWHM per axis",
                       caption=note) + table_html(header, rows, table_id="smoothness-table")
    return Section("smoothness", "Effective smoothness", body)


#: largest kernel radius (voxels) whose weights are summed for the box Gaussian's normalisation; past it the
#: sum is the integral (relative error below 1e-11 there)
_GAUSS_SUM_RADIUS = 2**20


def box_gaussian(shape, point, sd_voxels, *, truncate: float = 5.0) -> np.ndarray:
    """A unit impulse at ``point`` smoothed by a Gaussian on the whole image box, zero outside the box.

    What ``scipy.ndimage.gaussian_filter(delta, sd_voxels, mode='constant',
    truncate=truncate)`` gives for the impulse ``delta`` (one at ``point``,
    zero elsewhere), computed as the outer product of one weight vector per
    axis: the sampled Gaussian ``exp(-d^2 / (2 s^2))`` within
    ``int(truncate s + 0.5)`` voxels, divided by its sum.  Only the weights
    on the box are formed, so any SD works: ``gaussian_filter`` allocates
    the whole kernel (``truncate s`` voxels each way), which no memory holds
    for a huge sigma, where the weights tend to ``1 / (s sqrt(2 pi))``.

    Parameters
    ----------
    shape : tuple of int
        The image grid.
    point : sequence of int
        The impulse's voxel.
    sd_voxels : sequence of float
        The Gaussian's SD along each axis, in voxels (positive).
    truncate : float
        Radius of the kernel in SDs (``gaussian_filter``'s).
    """
    out = np.ones(())
    for n, p, s in zip(shape, point, sd_voxels):
        s = float(s)
        radius = float(math.floor(truncate * s + 0.5))  # gaussian_filter's int(truncate * s + 0.5), as a float
        d = np.arange(n, dtype=float) - int(p)
        with np.errstate(under="ignore"):
            w = np.where(np.abs(d) <= radius, np.exp(-0.5 * (d / s) ** 2), 0.0)
            if radius <= _GAUSS_SUM_RADIUS:
                x = np.arange(1, int(radius) + 1, dtype=float)
                total = 1.0 + 2.0 * float(np.exp(-0.5 * (x / s) ** 2).sum())
            else:  # the sum of the samples is the integral to O(exp(-2 pi^2 s^2)); the cut's tail removed
                total = s * math.sqrt(2.0 * math.pi) * math.erf((radius + 0.5) / (s * math.sqrt(2.0)))
            out = np.multiply.outer(out, w / total)
    return out


def _check_smoothed(smoothed, original):
    rep = getattr(smoothed, "hksmooth_report", None)
    domain = getattr(smoothed, "hksmooth_domain", None)
    if rep is None or domain is None:
        raise InputDataError(
            "smoothed must be the image that hksmooth.smooth_image returned (it carries hksmooth_report "
            "and hksmooth_domain)"
        )
    if tuple(original.shape) != tuple(smoothed.shape):
        raise InputDataError(f"original image shape {original.shape} differs from the smoothed {smoothed.shape}")
    return rep, domain


def volume_report(smoothed, original, *, provenance=None, n_noise_fields=None, seed: int = 0,
                  title: str | None = None) -> Report:
    """The quality-control report of a volume smoothing run.

    Parameters
    ----------
    smoothed : nibabel image
        What :func:`hksmooth.smooth_image` returned (with ``hksmooth_report``
        and ``hksmooth_domain``).
    original : nibabel image
        The input it smoothed.
    provenance : Provenance, optional
        Default: :func:`hksmooth.qc.make_provenance` with the input's file.
    n_noise_fields : int, optional
        White-noise fields smoothed for the effective-smoothness estimate
        (default :func:`hksmooth.qc.measures.noise_field_count`: 4 to 16, for
        a sampling error near 1 %).
    seed : int
        Seed of the noise fields.
    title : str, optional

    Returns
    -------
    Report
        Sections ``slices`` (input, output, difference on three planes
        through the domain's centroid), ``kernel`` (the heat kernel of a
        boundary point against the Gaussian of the image box), ``histogram``,
        ``smoothness``, ``method`` and the provenance.
    """
    rep, domain = _check_smoothed(smoothed, original)
    t0 = time.perf_counter()
    if provenance is None:
        provenance = make_provenance(inputs=[("image", original.get_filename())])
    grid = tuple(domain.grid_shape)
    mask = np.asarray(domain.grid_mask, dtype=bool)
    ndim = len(grid)
    vin = np.asarray(np.asanyarray(original.dataobj), dtype=float).reshape(grid + (-1,))
    vout = np.asarray(np.asanyarray(smoothed.dataobj), dtype=float).reshape(grid + (-1,))
    n_vol = vin.shape[-1]
    units = image_units(original)
    spacing = _spacing(original.affine, ndim)
    sigma = float(rep.sigma)
    name = Path(original.get_filename()).name if original.get_filename() else "the image"
    vol_note = f" (volume 0 of {n_vol})" if n_vol > 1 else ""
    inp, out = vin[..., 0], vout[..., 0]
    diff = np.where(mask, out - inp, np.nan)
    centroid = np.clip(np.round(np.argwhere(mask).mean(axis=0)).astype(int), 0, np.array(grid) - 1)
    planes, moved = display_planes(mask, centroid)
    box = crop_box(mask, 3)
    offset = np.array([b.start for b in box])
    sq, vu = style.power(units, 2), style.power(units, ndim)
    sections = []

    # ---------------------------------------------------------- slices
    lim = figures.value_limits(inp[mask], out[mask])
    dlim = figures.symmetric_limits(diff[mask])
    fig = figures.slice_grid(
        [("input", inp[box], style.VALUE_CMAP, lim, "value (image units)"),
         ("output", out[box], style.VALUE_CMAP, lim, "value (image units)"),
         ("output - input", diff[box], style.SIGNED_CMAP, dlim, "difference (image units)")],
        mask[box], planes - offset, spacing, units=units, offset=offset, affine=original.affine,
        title=f"{name}{vol_note}: input, output and difference through the domain",
    )
    orient = figures.GridOrientation(original.affine, ndim, spacing)
    where = ", ".join(f"{a} = {c}" for a, c in zip("ijk", centroid))
    if any(moved):
        which = ", ".join("ijk"[a] for a in range(ndim) if moved[a])
        place = (f"Planes through the domain's centroid (voxel {escape(where)}), except along {which}, where that "
                 f"plane holds little of the domain and the plane with the most domain voxels is shown")
    else:
        place = f"Planes through the domain's centroid (voxel {escape(where)})"
    world = ", ".join(f"{v:.4g}" for v in orient.world_point(centroid))
    axes_text = (f"the affine's world coordinates in {escape(units)} (RAS: x to the right, y anterior, z superior; "
                 f"voxel axes {escape(orient.codes())}; an oblique axis reads {escape(units)} from the grid's corner "
                 f"voxel instead; the centroid is at ({world}))")
    caption = (
        f"{place}; axes in {axes_text}, cropped to the domain. The line is "
        f"the domain's outline (white; dark on the difference) and grey is outside it (the output equals the "
        f"input there). Input and output share one colour scale (1st to 99th percentile inside the domain), the difference has its own, "
        f"symmetric about 0. Inside the outline the output should look like a smoothed input and the "
        f"difference like noise, with no structure along the boundary."
    )
    sections.append(figure_section("slices", "Input, output and difference", fig,
                                   alt="slices of input, output and difference", caption=caption))

    # ---------------------------------------------------------- kernel
    t1 = time.perf_counter()
    p = probe_point(domain, bc=rep.bc)
    kernel, kinfo = impulse_response(domain, p, sigma, bc=rep.bc, lumped=rep.lumped, tol=rep.tol or 1e-6)
    kvol = domain.to_volume(kernel, fill=np.nan)
    inv = np.linalg.inv(np.asarray(original.affine, dtype=float))
    xyz = np.zeros(3)
    xyz[: domain.points.shape[1]] = domain.points[p]
    ijk = np.round(inv[:3, :3] @ xyz + inv[:3, 3]).astype(int)[:ndim]
    ijk = np.clip(ijk, 0, np.array(grid) - 1)
    voxel_volume = float(np.prod(spacing))
    sd_vox = math.sqrt(2.0) * math.sqrt(sigma) / spacing  # sqrt(2 sigma) would overflow for sigma near 1e308
    gauss = box_gaussian(grid, ijk, sd_vox) / voxel_volume
    heat_integral = float(np.sum(domain.mass(kinfo.lumped) @ kernel))  # the mass the smoothing used
    gauss_outside = 1.0 - float(gauss[mask].sum()) * voxel_volume
    t_kernel = time.perf_counter() - t1
    half = np.maximum(np.ceil(np.minimum(3.5 * sd_vox, max(grid))).astype(int), 6)  # at most the whole box
    kbox = crop_box(mask, half, around=ijk)
    koff = np.array([b.start for b in kbox])
    fig = figures.kernel_slices(
        kvol[kbox], gauss[kbox], mask[kbox], ijk - koff, spacing, units=units, offset=koff, affine=original.affine,
        title=(f"Heat kernel of a boundary voxel at sigma = {sigma:.4g} {sq}: {100 * heat_integral:.1f}% of it "
               f"inside the domain; box Gaussian: {100 * gauss_outside:.1f}% outside"),
        heat_label="heat kernel (hksmooth)", gauss_label="Gaussian of the image box",
        density_label=f"kernel density (1/{vu})",
    )
    bc_text = ("Neumann: no flux through the boundary, so all of it stays in the domain"
               if rep.bc == "neumann" else "Dirichlet: u = 0 on the boundary, so heat leaves through it")
    caption = (
        f"K_sigma(p, .) for the boundary point p (cyan cross, voxel {escape(tuple(int(v) for v in ijk))}) "
        f"nearest the domain's centroid, on planes through p within 3.5 kernel SDs of it (cyan line: the "
        f"domain's outline), computed by smoothing a unit impulse at p "
        f"(exact method, {escape(kinfo.mass)} mass, bc {escape(kinfo.bc)}, "
        f"error &le; {float(np.max(kinfo.error_estimate)):.1e}). "
        f"Its integral over the domain is {heat_integral:.4f} ({escape(bc_text)}); it lives only on the domain "
        f"and follows its shape. For comparison, a Gaussian of the same sigma on the whole image box "
        f"(what scipy.ndimage.gaussian_filter gives, per-axis SD sqrt(2 sigma)) puts {100 * gauss_outside:.1f}% of its "
        f"weight outside the mask, where a box blur mixes the outside into the data."
    )
    sections.append(figure_section("kernel", "Heat kernel at the boundary", fig,
                                   alt="heat kernel and box Gaussian slices", caption=caption))

    # ---------------------------------------------------------- histogram
    fig = figures.histogram(
        [("input", inp[mask]), ("output", out[mask])], xlabel="value (image units)", ylabel="voxels",
        title=f"Values inside the domain{vol_note}: input and output",
    )
    caption = ("Smoothing narrows the distribution (noise averages out) and, with Neumann conditions, keeps "
               "its mean (the integral is conserved on a uniform voxel grid).")
    sections.append(figure_section("histogram", "Histogram inside the domain", fig,
                                   alt="histogram of input and output", caption=caption))

    # ---------------------------------------------------------- smoothness
    t1 = time.perf_counter()
    n_fields = n_noise_fields or noise_field_count(domain, sigma)
    estimates = [(f"smoothed white noise ({n_fields} fields)",
                  noise_smoothness(domain, sigma, bc=rep.bc, lumped=rep.lumped, tol=rep.tol or 1e-6,
                                   n_fields=n_fields, seed=seed))]
    if n_vol >= 3:
        from ..analysis.variance import effective_smoothness

        pts = domain.from_volume(vout).reshape(domain.n_points, -1)
        estimates.append((f"residuals of the output ({n_vol} volumes)",
                          effective_smoothness(domain, sigma, residuals=pts - pts.mean(axis=1, keepdims=True))))
    t_smooth = time.perf_counter() - t1
    n_axes = estimates[0][1].fwhm.size
    axis_names = list("ijk"[:n_axes]) if n_axes > 1 else ["all neighbour pairs"]
    note = (
        "The smoothness the run's output noise has: white noise smoothed as the data were (exact method, same "
        "bc and mass), measured by hksmooth.effective_smoothness from the correlation of neighbouring voxels "
        "(FWHM = sqrt(4 ln 2 / lambda), lambda = -2 ln(rho) / d^2), per image axis. In a large domain it matches "
        "the effective FWHM of the grid's kernel (the request, for --fwhm; 4 sqrt(sigma ln 2) only on fine "
        "grids); in a thin one (a vessel) the domain confines the kernel and the "
        "estimate across it exceeds the request. Sampling error about 1/sqrt(resels x fields)."
    )
    if rep.bc == "dirichlet":
        note += (" Under Dirichlet conditions the smoothed noise vanishes at the boundary and neighbours there "
                 "are less correlated, so in a thin domain the estimate can fall below the request.")
    if n_vol >= 3:
        note += " The residuals of the output are its deviations from its own mean over the volumes."
    sections.append(smoothness_section(estimates, sigma, units=units, axis_names=axis_names, note=note, info=rep))

    # ---------------------------------------------------------- method
    extra = [
        ("domain", f"{rep.domain} ({domain.n_points} points)"),
        ("mask voxels", int(rep.n_voxels)),
        ("connected pieces", int(rep.n_components)),
        ("volumes", int(rep.n_volumes)),
    ]
    rows = method_rows(rep, sigma=sigma, units=units, extra=extra)
    timings = timing_rows(rep.timings) + [
        ("report: heat kernel of the boundary point", t_kernel),
        ("report: smoothness estimate", t_smooth),
    ]
    body = (table_html(("quantity", "value"), rows, table_id="method-table")
            + table_html(("stage", "seconds"), timings, table_id="timings-table", caption="Stage timings"))
    sections.append(Section("method", "Method", body))

    sm = estimates[0][1]
    facts = (
        ("input", name),
        *run_facts(rep, sigma=sigma, units=units, error_bound=rep.error_estimate),
        ("domain", f"{rep.n_voxels} voxels in {rep.n_components} connected piece(s), {rep.domain} domain"),
        ("effective FWHM", f"{sm.fwhm_mean:.3g} {units} (geometric mean over axes; "
                           f"{expected_fwhm(rep, sigma)[1]} {_axes_text(expected_fwhm(rep, sigma)[0], 3)})"),
        ("boundary kernel",
         f"{100 * heat_integral:.1f}% inside the domain; box Gaussian {100 * gauss_outside:.1f}% outside"),
    )
    logger.info("volume report built in %.2f s", time.perf_counter() - t0)
    return Report(
        title=title or f"hksmooth report: {name}",
        lead=run_lead(name, "inside its domain", rep, sigma=sigma, units=units),
        facts=facts,
        sections=tuple(sections),
        provenance=provenance,
        kind="volume",
        extra={"heat_integral": heat_integral, "gauss_outside": gauss_outside, "probe": int(p),
               "smoothness": sm},
    )


def report(path, smoothed, original, *, mask=None, command=None, force: bool = False,
           n_noise_fields=None, seed: int = 0) -> Path:
    """Write the HTML quality-control report of a :func:`hksmooth.smooth_image` run.

    Parameters
    ----------
    path : str or Path
        ``.html`` file to write (refused if it exists, unless ``force``).
    smoothed : nibabel image
        What :func:`hksmooth.smooth_image` returned.
    original : nibabel image
        Its input.
    mask : str, Path or nibabel image, optional
        The mask file, for the provenance (its SHA-256).
    command : str or sequence of str, optional
        The command line to record (default ``sys.argv``).
    force : bool
    n_noise_fields, seed
        See :func:`volume_report`.

    Returns
    -------
    Path
        The report written: one self-contained HTML page (PNG figures as data
        URIs, no script, nothing fetched).

    Examples
    --------
    >>> out = hk.smooth_image(img, sigma=4.0, mask=mask_img)      # doctest: +SKIP
    >>> hk.report("run.html", out, img, mask=mask_img)            # doctest: +SKIP
    """
    inputs = [original.get_filename()]
    mask_path = mask if isinstance(mask, (str, Path)) else (mask.get_filename() if mask is not None else None)
    inputs.append(mask_path)
    target = check_report_path(path, force=force, inputs=[p for p in inputs if p])
    _check_smoothed(smoothed, original)
    prov = make_provenance(command=command, inputs=[("image", inputs[0]), ("mask", mask_path)])
    rpt = volume_report(smoothed, original, provenance=prov, n_noise_fields=n_noise_fields, seed=seed)
    return rpt.write(target, force=force)
