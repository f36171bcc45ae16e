"""The quality-control reports: every section present, the provenance of the run, one self-contained page.

Reports are made as a user makes them (the command line in process, or
``hk.report``) on the shipped samples and small synthetic inputs; what they
state is checked against an independent computation where there is one
(``scipy.ndimage.label`` for the pieces, file hashes for the provenance,
the conservation of heat under Neumann conditions).  The page is opened in a
browser by ``test_report_browser.py``.
"""

from __future__ import annotations

import datetime
import hashlib
import shlex
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from scipy import ndimage

import hksmooth
import hksmooth as hk
from hksmooth.errors import InputDataError
from hksmooth.io import OutputFileError, save_surface, save_vertex_data
from hksmooth.qc import BatchRecord, batch_report, check_report_path, read_provenance, volume_thumbnail
from hksmooth.qc.render import RenderError, check_rendered
from clihelpers import default_affine, list_files, run_cli, write_nifti
from reportparse import ReportPage, assert_self_contained

DATA = Path(__file__).resolve().parents[1] / "examples" / "data"
VESSELS, VESSELS_MASK = DATA / "vessels.nii.gz", DATA / "vessels_mask.nii.gz"
VOLUME_SECTIONS = ["slices", "kernel", "histogram", "smoothness", "method", "provenance"]


def _sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _check_provenance(text, argv, files):
    prov = read_provenance(text)
    assert prov["hksmooth_version"] == hksmooth.__version__
    assert prov["command"] == shlex.join(["hksmooth", *map(str, argv)])
    assert {f["role"]: (f["path"], f["sha256"]) for f in prov["inputs"]} == {
        role: (str(path), _sha256(path)) for role, path in files.items()
    }
    created = datetime.datetime.fromisoformat(prov["created"])
    assert abs((datetime.datetime.now(datetime.timezone.utc) - created).total_seconds()) < 600
    return prov


@pytest.fixture(scope="module")
def vessel_run(tmp_path_factory):
    """``hksmooth vessels.nii.gz --sigma 4 --mask vessels_mask.nii.gz --report`` (the issue's command)."""
    from hksmooth_cli.main import main

    d = tmp_path_factory.mktemp("vessels")
    out, report = d / "v.nii.gz", d / "vessels.html"
    argv = [str(VESSELS), "--sigma", "4", "--mask", str(VESSELS_MASK), "-o", str(out), "--report", str(report)]
    code = main(argv)
    assert code == 0
    return argv, out, report


def test_volume_report_has_every_section_and_the_provenance_of_the_run(vessel_run):
    argv, out, report = vessel_run
    text = report.read_text(encoding="utf-8")
    page = ReportPage(text)
    assert page.sections == VOLUME_SECTIONS
    assert_self_contained(text, page)
    images = page.decoded_images()
    assert len(images) == 4  # slices, kernel, histogram, smoothness
    for img in images:  # every figure has content: not one colour, mostly not blank
        assert img.shape[0] > 300 and img.shape[1] > 600
        assert np.unique(img.reshape(-1, 3), axis=0).shape[0] > 50
    _check_provenance(text, argv, {"image": VESSELS, "mask": VESSELS_MASK})
    # the method table says what the run did (the same numbers as the NIfTI's run report)
    result = hk.smooth_image(nib.load(str(VESSELS)), sigma=4.0, mask=nib.load(str(VESSELS_MASK)))
    rep = result.hksmooth_report
    method = dict(page.table("method-table")[1:])
    assert method["method"] == rep.method == "exact"
    assert method["why"] == rep.reason and "estimated exact" in rep.reason  # auto chose by estimated cost
    assert int(method["Chebyshev degree"]) == rep.degree
    assert method["boundary condition"] == "neumann" and method["mass"] == "lumped"
    assert float(method["error bound (relative, mass norm)"]) == pytest.approx(rep.error_estimate, rel=0.01)
    assert int(method["connected pieces"]) == 7 and int(method["mask voxels"]) == 5712
    assert float(method["FWHM = 4 sqrt(sigma ln 2) (mm)"]) == pytest.approx(hk.sigma_to_fwhm(4.0), rel=1e-3)
    # on this 1 mm grid the kernel's effective FWHM (what the estimate should find in the flat interior) is less
    effective = rep.bandwidth.fwhm_effective
    assert float(method["effective FWHM per axis in the flat interior (mm)"]) == pytest.approx(effective[0], rel=1e-3)
    assert effective[0] < 0.99 * hk.sigma_to_fwhm(4.0)  # 6.55 against 6.66
    stages = [row[0] for row in page.table("timings-table")[1:]]
    # the run's stages in pipeline order (the exact method's operator, when built, before the
    # smoothing), then the report's own
    run = [s for s in stages if not s.startswith("report:")]
    assert run[0] == "domain and operators" and run[-1] == "smoothing"
    assert set(run) <= {"domain and operators", "heat operator of the exact method", "smoothing"}
    assert stages[: len(run)] == run
    # the smoothness table compares the estimate with the request, per image axis
    header, *rows = page.table("smoothness-table")
    assert header[1:4] == ["FWHM along i (mm)", "FWHM along j (mm)", "FWHM along k (mm)"]
    assert rows[-1][0] == "expected on this grid (flat interior)"
    assert float(rows[-1][1]) == pytest.approx(effective[0], rel=1e-3)
    # stdout lists the outputs: the image, then the report
    assert out.exists()


def test_volume_report_numbers_are_the_library_s(tmp_path):
    """The boundary kernel's integral is the smoothed constant at its point (the kernel is symmetric):
    1 under Neumann conditions, less under Dirichlet; the box Gaussian leaks out of the thin tubes."""
    img, mask = nib.load(str(VESSELS)), nib.load(str(VESSELS_MASK))
    for bc in ("neumann", "dirichlet"):
        out = hk.smooth_image(img, sigma=4.0, mask=mask, bc=bc)
        rpt = hksmooth.qc.volume_report(out, img, n_noise_fields=4)
        heat, probe = rpt.extra["heat_integral"], rpt.extra["probe"]
        dom = out.hksmooth_domain
        assert dom.boundary[probe]
        ones = hk.heat_kernel_smooth(np.ones(dom.n_points), dom, 4.0, bc=bc, method="exact")
        assert heat == pytest.approx(ones[probe], abs=1e-5)  # both within the exact method's 1e-6 bound
        if bc == "neumann":
            assert heat == pytest.approx(1.0, abs=1e-5)
        else:
            assert heat < 0.5  # a boundary voxel of a thin tube loses most of its heat
        # a tube of radius 2-3 voxels and a Gaussian of SD 2.8 voxels: most of it is outside
        assert 0.5 < rpt.extra["gauss_outside"] < 1.0
        if bc == "neumann":  # in a thin tube the kernel is confined across it: the estimate exceeds the request
            assert rpt.extra["smoothness"].fwhm_mean > hk.sigma_to_fwhm(4.0)


def test_cli_report_refused_before_any_work(vessel_run, tmp_path, capsys):
    _, _, existing = vessel_run
    out = tmp_path / "o.nii.gz"
    base = [VESSELS, "--sigma", "4", "--mask", VESSELS_MASK, "-o", out]
    code, _, err = run_cli(base + ["--report", existing], capsys)  # exists, no --force
    assert code == 2 and "already exists" in err and "--force" in err
    code, _, err = run_cli(base + ["--report", tmp_path / "r.txt"], capsys)
    assert code == 2 and ".html" in err
    code, _, err = run_cli(base + ["--report", tmp_path / "no" / "r.html"], capsys)
    assert code == 2 and "does not exist" in err
    assert list_files(tmp_path) == []  # nothing written, the smoothing never ran
    code, stdout, err = run_cli(base + ["--report", tmp_path / "r.html"], capsys)
    assert code == 0, err
    assert stdout.split() == [str(out), str(tmp_path / "r.html")]
    first = (tmp_path / "r.html").read_text()
    code, _, err = run_cli(base + ["--report", tmp_path / "r.html", "--force"], capsys)
    assert code == 0, err
    assert read_provenance((tmp_path / "r.html").read_text())["created"] >= read_provenance(first)["created"]


def test_hk_report_from_python(tmp_path):
    img, mask = nib.load(str(VESSELS)), nib.load(str(VESSELS_MASK))
    out = hk.smooth_image(img, sigma=2.0, mask=mask)
    path = hk.report(tmp_path / "run.html", out, img, mask=mask, command="python analysis.py --subject 7")
    text = path.read_text(encoding="utf-8")
    assert ReportPage(text).sections == VOLUME_SECTIONS
    prov = read_provenance(text)
    assert prov["command"] == "python analysis.py --subject 7"
    assert [(f["role"], f["sha256"]) for f in prov["inputs"]] == [
        ("image", _sha256(VESSELS)), ("mask", _sha256(VESSELS_MASK))]
    with pytest.raises(OutputFileError, match="already exists"):
        hk.report(tmp_path / "run.html", out, img, mask=mask)
    with pytest.raises(InputDataError, match="smooth_image"):
        hk.report(tmp_path / "other.html", img, img)
    with pytest.raises(OutputFileError, match=".html"):
        check_report_path(tmp_path / "run.pdf")


def test_report_of_a_2d_image_and_a_4d_series(tmp_path, capsys):
    """One plane for 2D; a series also gets the smoothness of the output's own residuals."""
    code, stdout, err = run_cli([DATA / "lshape.nii.gz", "--sigma", "0.01", "-o", tmp_path / "l.nii.gz",
                                 "--report", tmp_path / "l.html"], capsys)
    assert code == 0, err
    page = ReportPage((tmp_path / "l.html").read_text())
    assert page.sections == VOLUME_SECTIONS
    header = page.table("smoothness-table")[0]
    assert header[1:3] == ["FWHM along i (mm)", "FWHM along j (mm)"]  # two axes, the header's unit
    rng = np.random.default_rng(3)
    mask = np.zeros((14, 12, 10), bool)
    mask[2:12, 2:10, 2:8] = True
    data = np.where(mask[..., None], rng.standard_normal(mask.shape + (4,)), 0.0)
    write_nifti(tmp_path / "s.nii.gz", data.astype(np.float32), default_affine())
    write_nifti(tmp_path / "m.nii.gz", mask.astype(np.uint8), default_affine())
    code, _, err = run_cli([tmp_path / "s.nii.gz", "--mask", tmp_path / "m.nii.gz", "--fwhm", "3",
                            "--report", tmp_path / "s.html"], capsys)
    assert code == 0, err
    rows = ReportPage((tmp_path / "s.html").read_text()).table("smoothness-table")
    assert rows[0][1] == "FWHM along i (units)"  # no spatial unit in this header
    assert [r[0] for r in rows[1:]] == ["smoothed white noise (16 fields)", "residuals of the output (4 volumes)",
                                        "requested (effective FWHM)"]


def test_components_report_counts_match_scipy(tmp_path, capsys):
    argv = ["components", VESSELS_MASK, "--connectivity", "26", "--report", tmp_path / "c.html"]
    code, stdout, err = run_cli(argv, capsys)
    assert code == 0, err
    assert stdout.strip().splitlines()[-1] == f"report: {tmp_path / 'c.html'}"
    text = (tmp_path / "c.html").read_text()
    page = ReportPage(text)
    assert page.sections == ["labels", "counts", "provenance"]
    assert_self_contained(text, page)
    assert len(page.decoded_images()) == 1
    mask = np.asanyarray(nib.load(str(VESSELS_MASK)).dataobj) > 0
    labels, n = ndimage.label(mask, structure=np.ones((3, 3, 3)))
    rows = page.table("pieces-table")[1:]
    assert len(rows) == n == 7
    # pieces are numbered in raster order of their first voxel, as ndimage.label does
    assert [int(r[2]) for r in rows] == list(np.bincount(labels.ravel())[1:])
    assert [int(r[1]) for r in page.table("counts-table")[1:]] == [7, 7, 7]
    _check_provenance(text, argv, {"mask": VESSELS_MASK})
    code, _, err = run_cli(argv, capsys)  # exists: refused
    assert code == 2 and "already exists" in err


@pytest.fixture
def sphere_files(tmp_path, icosphere):
    v, f = icosphere(10.0, 3)
    rng = np.random.default_rng(5)
    signal = np.sin(v[:, 0] / 3.0) + 0.5 * rng.standard_normal(len(v))
    mesh = save_surface(tmp_path / "lh.sphere.surf.gii", v, f)
    data = save_vertex_data(tmp_path / "signal.npy", signal)
    return mesh, data


def test_surface_report_renders_every_view(sphere_files, tmp_path, capsys):
    mesh, data = sphere_files
    argv = ["surface", mesh, "--data", data, "--sigma", "2", "-o", tmp_path / "o.npy", "--report", tmp_path / "s.html"]
    code, stdout, err = run_cli(argv, capsys)
    assert code == 0, err
    assert "bad X server" not in err
    text = (tmp_path / "s.html").read_text()
    page = ReportPage(text)
    assert page.sections == ["views", "kernel", "histogram", "smoothness", "method", "provenance"]
    assert_self_contained(text, page)
    views, kernel = page.decoded_images()[:2]
    for img in (views, kernel):
        assert np.unique(img.reshape(-1, 3), axis=0).shape[0] > 200  # rendered shading, not flat colour
    # an lh. name gives lateral and medial views
    alts = [img["alt"] for img in page.images]
    assert "input, lateral" in alts[0] and "input, medial" in alts[0] and "close-up" in alts[1]
    _check_provenance(text, argv, {"mesh": mesh, "data": data})
    method = dict(page.table("method-table")[1:])
    assert method["boundary condition"] == "neumann"
    # coordinates: the smoothed surface drawn, coloured by the distance moved
    argv = ["surface", mesh, "--data", "coords", "--sigma", "1", "-o", tmp_path / "c.vtk", "--report",
            tmp_path / "c.html"]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    text = (tmp_path / "c.html").read_text()
    assert "smoothed surface, lateral" in text and "how far each vertex moved" in text


def test_surface_report_kernel_of_an_open_surface(rectangle_mesh):
    """The kernel shown is the column K e_p of the smoother: under Neumann conditions it integrates to 1; under Dirichlet conditions, which eliminate the boundary vertices, it is that of
    an unknown next to them and integrates to the smoothed constant there (the kernel is symmetric)."""
    v, f = rectangle_mesh(10.0, 8.0, 14, 12)
    dom = hk.Domain.from_mesh(v, f)
    values = np.random.default_rng(2).standard_normal(dom.n_points)
    out, info = hk.heat_kernel_smooth(values, dom, 1.0, return_info=True)
    rpt = hksmooth.qc.surface_report(dom, values, out, info, sigma=1.0, n_noise_fields=4)
    assert info.operator == "robust+lumped" and info.monotone and dom.boundary[rpt.extra["probe"]]
    assert rpt.extra["heat_integral"] == pytest.approx(1.0, abs=1e-5)
    out, info = hk.heat_kernel_smooth(values, dom, 1.0, bc="dirichlet", lumped=True, return_info=True)
    rpt = hksmooth.qc.surface_report(dom, values, out, info, sigma=1.0, n_noise_fields=4)
    p = rpt.extra["probe"]
    assert not dom.boundary[p] and dom.boundary[dom.faces[np.any(dom.faces == p, axis=1)]].any()
    ones = hk.heat_kernel_smooth(np.ones(dom.n_points), dom, 1.0, bc="dirichlet", lumped=True, method="exact")
    assert rpt.extra["heat_integral"] == pytest.approx(ones[p], abs=1e-5)
    assert 0.2 < rpt.extra["heat_integral"] < 1.0
    assert "next to the boundary" in rpt.section("kernel").body


def test_a_failed_render_is_an_error():
    with pytest.raises(RenderError, match="blank"):
        check_rendered(np.full((40, 50, 3), 255, np.uint8))
    with pytest.raises(RenderError, match="no image"):
        check_rendered(np.zeros((0, 0)))


def test_batch_report_lists_failures_first(tmp_path):
    img = nib.load(str(VESSELS))
    thumb = volume_thumbnail(img, np.asanyarray(nib.load(str(VESSELS_MASK)).dataobj) > 0)
    records = [
        BatchRecord("sub-01", "ok", {"effective FWHM (mm)": 6.9, "seconds": 1.25}, thumb, link="sub-01.html"),
        BatchRecord("sub-02", "failed", message="mask is empty: no voxel is inside the domain"),
        BatchRecord("sub-03", "ok", {"effective FWHM (mm)": 7.1, "error bound": "4.8e-07"}, thumb),
        BatchRecord("sub-04", "error", message="internal error: MemoryError"),
    ]
    rpt = batch_report(records, title="study X")
    path = rpt.write(tmp_path / "batch.html")
    text = path.read_text()
    page = ReportPage(text)
    assert page.sections == ["subjects", "provenance"]
    assert_self_contained(text, page)
    header, *rows = page.table("subjects-table")
    assert header == ["subject", "status", "thumbnail", "effective FWHM (mm)", "seconds", "error bound", "message"]
    assert [r[0] for r in rows] == ["sub-02", "sub-04", "sub-01", "sub-03"]
    assert [r[1] for r in rows] == ["failed", "error", "ok", "ok"]
    assert rows[0][-1] == "mask is empty: no voxel is inside the domain"
    assert rows[2][3:6] == ["6.9", "1.25", ""] and rows[3][5] == "4.8e-07"
    assert "sub-01.html" in page.hrefs
    thumbs = page.decoded_images()
    assert len(thumbs) == 2 and all(t.shape[1] == 160 for t in thumbs)
    for t in thumbs:  # the vessels show: many colours, a good part not the grey outside
        assert np.unique(t.reshape(-1, 3), axis=0).shape[0] > 30
        assert np.mean(np.any(np.abs(t.astype(int) - 224) > 8, axis=2)) > 0.03  # a sparse tree: ~5 %
    facts = dict(rpt.facts)
    assert facts["subjects"] == "4" and facts["succeeded"] == "2" and ">2</span>" in facts["failed"].html
    with pytest.raises(InputDataError, match="at least one"):
        batch_report([])
    with pytest.raises(InputDataError, match="BatchRecord"):
        batch_report([{"subject": "x"}])


def test_surface_report_kernel_inside_an_roi_has_content(tmp_path, capsys, icosphere, monkeypatch):
    """Issue 24 item 17: with --roi nonzero (a medial wall of zeros) the kernel's vertex was picked on the
    ROI's border, which the first view cannot see: its panels were blank.  Now it is the vertex deepest
    inside the ROI, and every panel of the kernel shows the kernel's colours, not only the grey surface."""
    import hksmooth.qc.render as render

    v, f = icosphere(10.0, 3)
    rng = np.random.default_rng(7)
    thickness = np.where(v[:, 0] > 6.0, 0.0, 2.5 + 0.3 * rng.standard_normal(len(v)))  # the medial wall: zeros
    mesh = save_surface(tmp_path / "lh.sphere.surf.gii", v, f)
    data = save_vertex_data(tmp_path / "thick.npy", thickness)
    rendered = []
    real = render.render_surface

    def recording(vertices, faces, scalars=None, **kwargs):
        images = real(vertices, faces, scalars, **kwargs)
        rendered.append((kwargs.get("marker") is not None, scalars, images))
        return images

    monkeypatch.setattr(render, "render_surface", recording)
    argv = ["surface", mesh, "--data", data, "--roi", "nonzero", "--fwhm", "3", "-o", tmp_path / "o.npy",
            "--report", tmp_path / "r.html"]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    text = (tmp_path / "r.html").read_text()
    assert "inside the region of interest, the vertex farthest from its border" in text
    kernel_panels = [images for marked, _, images in rendered if marked][:2]  # the heat kernel: views, close-up
    assert len(kernel_panels) == 2
    for images in kernel_panels:
        for img in images:
            rgb = np.asarray(img, dtype=int)[..., :3]
            coloured = (rgb.max(axis=-1) - rgb.min(axis=-1)) > 60  # the kernel's colours, not grey or white
            assert coloured.mean() > 0.005, coloured.mean()


def test_volume_report_panels_say_their_anatomical_orientation_and_world_coordinates(tmp_path):
    """Issue 24 item 19: the panels were labelled by voxel axis only.  Now each plane is named (sagittal,
    coronal, axial, from the affine) with its world coordinate, each axis says which way it runs (L to R ...)
    and reads world coordinates; the directions agree with nibabel's aff2axcodes (the reference)."""
    from hksmooth.qc import figures

    # voxel axis i runs toward P (world -y), j toward R (+x), k toward S (+z): a permuted, flipped affine
    affine = np.array([[0.0, 1.5, 0.0, -20.0], [-2.0, 0.0, 0.0, 30.0], [0.0, 0.0, 3.0, -9.0], [0, 0, 0, 1.0]])
    assert nib.aff2axcodes(affine) == ("P", "R", "S")
    grid = figures.GridOrientation(affine, 3, (2.0, 1.5, 3.0))
    assert tuple(grid.toward) == nib.aff2axcodes(affine) and all(grid.aligned)
    m = np.zeros((9, 8, 6), bool)
    m[1:8, 1:7, 1:5] = True
    vol = np.where(m, 1.0, np.nan)
    fig = figures.slice_grid([("input", vol, "viridis", (0.0, 1.0), "value")], m, (4, 3, 2), (2.0, 1.5, 3.0),
                             units="mm", title="t", affine=affine)
    axes = [ax for ax in fig.axes if ax.get_title()]
    titles = [ax.get_title() for ax in axes]
    # plane i = 4 is at world y = 30 - 2 * 4 = 22: a coronal plane; j = 3 at x = -15.5: sagittal; k = 2: axial
    assert titles == ["input, coronal i = 4, y = 22", "input, sagittal j = 3, x = -15.5", "input, axial k = 2, z = -3"]
    coronal = axes[0]  # its horizontal axis is j (L to R, world x), its vertical one k (I to S, world z)
    assert coronal.get_xlabel() == "j: L to R, world x (mm)" and coronal.get_ylabel() == "k: I to S, world z (mm)"
    np.testing.assert_allclose(coronal.get_xlim(), (-20.0 - 0.75, -20.0 + 1.5 * 7.5))  # voxel edges in world x
    sagittal = axes[1]  # horizontal i runs toward P: world y falls to the right
    assert sagittal.get_xlabel() == "i: A to P, world y (mm)"
    left, right = sagittal.get_xlim()
    assert left == pytest.approx(30.0 + 1.0) and right == pytest.approx(30.0 - 2.0 * 8.5) and left > right
    # an oblique affine: the directions still agree with nibabel, the axes read distance from the corner voxel
    theta = 0.3
    rot = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    oblique = np.eye(4)
    oblique[:3, :3] = rot @ np.diag([-2.0, 1.5, 3.0])
    g = figures.GridOrientation(oblique, 3, (2.0, 1.5, 3.0))
    assert tuple(g.toward) == nib.aff2axcodes(oblique) and not g.aligned[0] and not g.aligned[1] and g.aligned[2]
    assert "oblique" in g.label(0, "mm") and "from the corner voxel" in g.label(0, "mm")
    # the report says it in its caption
    rng = np.random.default_rng(3)
    data = np.where(m, rng.normal(size=m.shape) + 5.0, 0.0).astype(np.float32)
    img = nib.Nifti1Image(data, affine)
    out = hk.smooth_image(img, sigma=1.0, mask=m)
    rpt = hksmooth.qc.volume_report(out, img, n_noise_fields=4)
    assert "voxel axes i to P, j to R, k to S" in rpt.section("slices").body


# ---------------------------------------------------------------- a huge sigma (the result is the mean)
def test_report_of_a_huge_sigma_is_made_and_says_the_result_is_the_mean(tmp_path, capsys):
    """``--sigma 1e300 --report``: the output is each piece's mean, and the report is made without an
    internal error (the box Gaussian asked scipy for ~1e151 weights, the noise-field count overflowed in
    FWHM^3, and the constant smoothed noise gave a NaN FWHM)."""
    import warnings

    from clihelpers import two_blocks

    m = two_blocks()
    rng = np.random.default_rng(20261222)
    data = np.where(m, 5.0 + rng.standard_normal(m.shape), 0.0)
    src = write_nifti(tmp_path / "v.nii.gz", data)
    mask = write_nifti(tmp_path / "m.nii.gz", m.astype(np.uint8))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no NumPy or matplotlib warning on the way either
        code, stdout, err = run_cli([src, "--mask", mask, "--sigma", "1e300", "-o", tmp_path / "o.nii.gz",
                                     "--report", tmp_path / "r.html"], capsys)
    assert code == 0, err
    assert stdout.split() == [str(tmp_path / "o.nii.gz"), str(tmp_path / "r.html")]
    out = np.asanyarray(nib.load(str(tmp_path / "o.nii.gz")).dataobj)
    pieces, n = ndimage.label(m)
    assert n == 2
    for k in (1, 2):  # uniform voxels: the mean is the plain mean of the piece
        np.testing.assert_allclose(out[pieces == k], data[pieces == k].mean(), rtol=1e-12)
    text = (tmp_path / "r.html").read_text(encoding="utf-8")
    page = ReportPage(text)
    assert page.sections == VOLUME_SECTIONS
    assert len(page.decoded_images()) == 4
    facts = text.split("boundary kernel", 1)[1][:200]
    assert "100.0% inside the domain; box Gaussian 100.0% outside" in facts
    header, *rows = page.table("smoothness-table")
    noise = rows[0][1:4]
    assert all(float(v) > 1e6 for v in noise)  # constant to rounding: infinite, or rounding's huge estimate
    assert "An infinite FWHM" in text or all(np.isfinite(float(v)) for v in noise)


@pytest.mark.parametrize("shape, point, sd", [
    ((11, 9, 7), (3, 0, 6), (0.4, 1.7, 2.5)),      # anisotropic, at the box's faces
    ((11, 9, 7), (5, 4, 3), (40.0, 25.0, 60.0)),   # wider than the box: most of the Gaussian is outside
    ((13, 8), (12, 1), (3.0, 0.9)),                 # 2D
])
def test_box_gaussian_is_scipy_s_gaussian_filter_of_the_impulse(shape, point, sd):
    from hksmooth.qc.volume import box_gaussian

    delta = np.zeros(shape)
    delta[point] = 1.0
    ref = ndimage.gaussian_filter(delta, sd, mode="constant", truncate=5.0)
    got = box_gaussian(shape, point, sd)
    assert got.shape == shape
    np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-16 * ref.max())


def test_box_gaussian_of_a_huge_sd_is_flat_and_finite():
    """Past the summed radius the normalisation is the integral of the Gaussian over its 5 SDs: weights
    1 / (s sqrt(2 pi) erf(5 / sqrt 2)) per axis, where gaussian_filter would allocate 10 s + 1 weights (1e151
    for sigma = 1e300)."""
    from hksmooth.qc.volume import box_gaussian

    for s in (3.0e6, 1.0e100):
        got = box_gaussian((6, 5), (2, 2), (s, s))
        np.testing.assert_allclose(got, 1.0 / (s * np.sqrt(2.0 * np.pi) * _erf5()) ** 2, rtol=1e-9)
    got = box_gaussian((6, 5, 4), (2, 2, 1), (1.4e150,) * 3)  # (1e-151)^3 underflows to 0: all outside
    assert np.all(got == 0.0)
    # below the summed radius the sum and the integral agree (the switch is seamless)
    a = box_gaussian((9,), (4,), (2.0**20 / 5.0 - 1.0,))
    np.testing.assert_allclose(a, 1.0 / ((2.0**20 / 5.0 - 1.0) * np.sqrt(2 * np.pi) * _erf5()), rtol=1e-9)


def _erf5():
    import math

    return math.erf(5.0 / math.sqrt(2.0))


def test_noise_field_count_for_any_sigma():
    import math

    from hksmooth.qc.measures import N_NOISE_FIELDS, noise_field_count

    dom = hk.Domain.from_mask(np.ones((20, 20, 20), bool), affine=np.diag([2.0, 2.0, 2.0, 1.0]))
    for sigma in (1e-300, 1e-3, 1.0, 30.0, 1e4, 1e300, 1.7e308):
        count = noise_field_count(dom, sigma)
        fwhm = 4.0 * math.sqrt(sigma * math.log(2.0))
        resels = max(1.0, dom.measure / fwhm**3) if 1e-100 < fwhm < 1e100 else None
        if resels is not None:  # the formula, where it does not overflow
            assert count == min(N_NOISE_FIELDS, max(4, math.ceil(20000 / int(resels))))
        assert 4 <= count <= N_NOISE_FIELDS
    assert noise_field_count(dom, 1e300) == N_NOISE_FIELDS and noise_field_count(dom, 1e-300) == 4


def test_constant_noise_fields_have_an_infinite_fwhm_without_a_warning():
    import warnings

    dom = hk.Domain.from_mask(np.ones((6, 5, 4), bool))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sm = hk.effective_smoothness(dom, None, residuals=np.full((dom.n_points, 3), 2.5))
    assert np.all(np.isinf(sm.fwhm)) and np.all(sm.roughness == 0.0) and np.signbit(sm.roughness).sum() == 0
    assert sm.resels == 0.0


def test_smoothness_bars_show_an_infinite_estimate_by_its_label():
    from hksmooth.qc import figures

    fig = figures.smoothness_bars(["i", "j", "k"], [("noise", [np.inf, 7.0, np.inf])], 3.0, units="mm", title="t")
    ax = fig.axes[0]
    assert ax.get_ylim() == pytest.approx((0.0, 1.25 * 7.0))
    assert [t.get_text() for t in ax.texts] == ["inf", "7", "inf"]
    assert [p.get_height() for p in ax.patches] == [0.0, 7.0, 0.0]
    fig = figures.smoothness_bars(["all neighbour pairs"], [("noise", [np.inf])], 3.0, units="mm", title="t")
    assert fig.axes[0].get_ylim() == pytest.approx((0.0, 1.25 * 3.0))  # the request sets the scale
    assert figures.png_bytes(fig)[:4] == b"\x89PNG"


def test_surface_report_of_a_huge_sigma_shows_the_whole_surface_in_the_close_up(rectangle_mesh):
    """sigma 1e300 on a surface: the output is the area-weighted mean; the kernel's close-up (2.5 FWHM,
    7.5e150 wide) placed its camera so far that nothing was drawn ("the scene was not drawn", exit 2)."""
    import warnings

    v, f = rectangle_mesh(10.0, 8.0, 10, 8)
    dom = hk.Domain.from_mesh(v, f)
    values = np.random.default_rng(4).standard_normal(dom.n_points)
    out, info = hk.heat_kernel_smooth(values, dom, 1e300, return_info=True)
    a = dom.point_masses
    np.testing.assert_allclose(out, (a @ values) / a.sum(), rtol=1e-12, atol=1e-14)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rpt = hksmooth.qc.surface_report(dom, values, out, info, sigma=1e300, n_noise_fields=4)
    assert rpt.extra["heat_integral"] == pytest.approx(1.0, abs=1e-9)
    assert "the close-up shows the whole surface around p" in rpt.section("kernel").body
    rpt = hksmooth.qc.surface_report(dom, values, *hk.heat_kernel_smooth(values, dom, 0.5, return_info=True),
                                     sigma=0.5, n_noise_fields=4)
    assert "a disc of radius 2.5 FWHM around p" in rpt.section("kernel").body
