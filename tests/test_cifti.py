"""``hksmooth cifti`` and ``hksmooth.smooth_cifti`` on a small synthetic CIFTI-2 file.

The file (built with nibabel's cifti2 axes): CORTEX_LEFT and CORTEX_RIGHT on
a radius-20 mm icosphere (642 vertices) with a cap of vertices left out of
the file (a "medial wall"), and two voxel structures (THALAMUS_LEFT and
THALAMUS_RIGHT, 2 mm voxels) that share a face.  References: each part is
smoothed alone by the existing functions, the surfaces by ``submesh`` +
``heat_kernel_smooth`` and the volume structures by ``smooth_image`` on the
whole grid with the structure as its mask.  The exact method runs with
``tol=1e-9``; the output is float32, so parts agree to float32 rounding of
values of order 3 (``2e-6``).
"""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest
from nibabel import cifti2

import hksmooth
from hksmooth.io import save_surface
from hksmooth.io.cifti import load_cifti
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import list_files as _files
from clihelpers import run_cli as _run

SEED = 20261215
FWHM = 4.0
SIGMA = hksmooth.fwhm_to_sigma(FWHM)
ATOL = 2e-6
GRID = (10, 8, 7)
AFFINE = np.array([[2.0, 0, 0, -10.0], [0, 2.0, 0, 4.0], [0, 0, 2.0, -6.0], [0, 0, 0, 1.0]])


def _structure_masks():
    left = np.zeros(GRID, dtype=bool)
    left[1:5, 1:6, 1:5] = True
    right = np.zeros(GRID, dtype=bool)
    right[5:9, 2:7, 1:6] = True  # shares the face x = 4 | 5 with the left one
    return {"CIFTI_STRUCTURE_THALAMUS_LEFT": left, "CIFTI_STRUCTURE_THALAMUS_RIGHT": right}


@pytest.fixture
def cifti(tmp_path, icosphere):
    v, f = icosphere(20.0, 3)
    present = {"CortexLeft": v[:, 0] < 14.0, "CortexRight": v[:, 1] > -15.0}  # caps left out: medial walls
    axis = None
    for name, mask in present.items():
        bm = cifti2.BrainModelAxis.from_mask(mask, name=name)
        axis = bm if axis is None else axis + bm
    for name, mask in _structure_masks().items():
        axis = axis + cifti2.BrainModelAxis.from_mask(mask, name=name, affine=AFFINE)
    rng = np.random.default_rng(SEED)
    n = len(axis)
    coords = np.zeros((n, 3))
    for name, slc, sub in axis.iter_structures():
        coords[slc] = v[sub.vertex] if sub.surface_mask.all() else sub.voxel * 2.0
    data = np.stack([1.0 + np.sin(coords[:, 0] / 5.0) + 0.3 * rng.standard_normal(n),
                     2.0 + 0.5 * rng.standard_normal(n)])
    img = cifti2.Cifti2Image(data.astype(np.float32), cifti2.Cifti2Header.from_axes((cifti2.ScalarAxis(["a", "b"]), axis)))
    img.nifti_header.set_intent("ConnDenseScalar")
    path = tmp_path / "sub.dscalar.nii"
    img.to_filename(str(path))
    lh = save_surface(tmp_path / "L.sphere.surf.gii", v, f)
    rh = save_surface(tmp_path / "R.sphere.surf.gii", v, f)
    return path, lh, rh, v, f


def _parts(img):
    """name -> (slice, sub-axis) of a CIFTI image's brain models."""
    return {name: (slc, sub) for name, slc, sub in img.header.get_axis(1).iter_structures()}


def _smooth_parts_alone(img, v, f, bad=None, fwhm=None):
    """Reference: each structure smoothed alone by the existing surface and volume functions
    (``bad``: grayordinates left out of their structure's domain, kept as they are; ``fwhm``: the
    bandwidth as ``--fwhm`` gives it, calibrated to the voxel grid in the volume, SIGMA on the surfaces)."""
    data = np.asarray(img.get_fdata())
    ref = data.copy()
    bad = np.zeros(data.shape[1], dtype=bool) if bad is None else bad
    dom = hksmooth.Domain.from_mesh(v, f)
    for name, (slc, sub) in _parts(img).items():
        keep = ~bad[slc]
        if sub.surface_mask.all():
            mask = np.zeros(len(v), dtype=bool)
            mask[sub.vertex[keep]] = True
            patch, index = dom.submesh(mask)
            assert index.size == mask.sum()  # every vertex of the file is on a kept face here
            sm = hksmooth.heat_kernel_smooth(data[:, slc][:, np.searchsorted(sub.vertex, index)].T, patch, SIGMA,
                                             method="exact", tol=1e-9)
            ref[:, slc.start + np.flatnonzero(keep)] = sm[np.searchsorted(index, sub.vertex[keep])].T
        else:
            vol = np.zeros(GRID + (2,), dtype=np.float32)
            vol[tuple(sub.voxel[keep].T)] = data[:, slc][:, keep].T
            mask = np.zeros(GRID, dtype=np.uint8)
            mask[tuple(sub.voxel[keep].T)] = 1
            band = {"sigma": SIGMA} if fwhm is None else {"fwhm": fwhm}
            out = hksmooth.smooth_image(nib.Nifti1Image(vol, AFFINE), mask=nib.Nifti1Image(mask, AFFINE),
                                        method="exact", tol=1e-9, **band)
            ref[:, slc.start + np.flatnonzero(keep)] = np.asarray(out.dataobj)[tuple(sub.voxel[keep].T)].T
    return ref


# ------------------------------------------------------------------ CLI
def test_cli_round_trip_and_each_part_equals_smoothing_it_alone(cifti, tmp_path, capsys):
    path, lh, rh, v, f = cifti
    out = tmp_path / "out.dscalar.nii"
    code, stdout, err = _run(["cifti", path, "--fwhm", FWHM, "--left", lh, "--right", rh, "--method", "exact",
                              "--tol", "1e-9", "-o", out], capsys)
    assert code == 0, err
    assert stdout.strip() == str(out)
    src, res = nib.load(str(path)), nib.load(str(out))
    assert isinstance(res, cifti2.Cifti2Image) and res.get_data_dtype() == np.float32
    assert res.header.get_axis(0) == src.header.get_axis(0)
    assert res.header.get_axis(1) == src.header.get_axis(1)
    assert res.nifti_header.get_intent()[0] == "ConnDenseScalar"
    got = np.asarray(res.get_fdata())
    np.testing.assert_allclose(got, _smooth_parts_alone(src, v, f, fwhm=FWHM), rtol=0, atol=ATOL)
    assert np.max(np.abs(got - src.get_fdata())) > 0.1  # it was smoothed


def test_dtseries_default_output_name_and_series_axis_kept(cifti, tmp_path, capsys):
    path, lh, rh, v, f = cifti
    src = nib.load(str(path))
    series = cifti2.SeriesAxis(start=0.0, step=0.72, size=2, unit="SECOND")
    ts = cifti2.Cifti2Image(np.asarray(src.dataobj), cifti2.Cifti2Header.from_axes((series, src.header.get_axis(1))))
    ts.nifti_header.set_intent("ConnDenseSeries")
    ts_path = tmp_path / "data" / "run1.dtseries.nii"
    ts_path.parent.mkdir()
    ts.to_filename(str(ts_path))
    code, stdout, err = _run(["cifti", ts_path, "--sigma", SIGMA, "--left", lh, "--right", rh], capsys)
    assert code == 0, err
    expected = tmp_path / f"run1_hksmooth-sigma{SIGMA:g}.dtseries.nii"  # in the current directory
    assert stdout.strip() == expected.name and expected.exists()
    res = nib.load(str(expected))
    assert res.header.get_axis(0) == series and res.nifti_header.get_intent()[0] == "ConnDenseSeries"
    # the maps are smoothed one by one: the same numbers as the dscalar file
    ref = hksmooth.smooth_cifti(src, {"left": (v, f), "right": (v, f)}, SIGMA)
    np.testing.assert_allclose(res.get_fdata(), ref.get_fdata(), rtol=0, atol=ATOL)


def test_a_surface_without_a_mesh_is_an_error_or_left_unsmoothed(cifti, tmp_path, capsys):
    path, lh, rh, v, f = cifti
    before = _files(tmp_path)
    code, _, err = _run(["cifti", path, "--fwhm", FWHM, "--left", lh], capsys)
    assert code == 2 and "no mesh for the surface structure CIFTI_STRUCTURE_CORTEX_RIGHT" in err and "--right" in err
    assert _files(tmp_path) == before
    out = tmp_path / "o.dscalar.nii"
    code, _, err = _run(["cifti", path, "--fwhm", FWHM, "--left", lh, "--unsmoothed", "CORTEX_RIGHT", "-o", out],
                        capsys)
    assert code == 0, err
    src, res = nib.load(str(path)), nib.load(str(out))
    slc, _ = _parts(src)["CIFTI_STRUCTURE_CORTEX_RIGHT"]
    np.testing.assert_array_equal(res.get_fdata()[:, slc], src.get_fdata()[:, slc])
    left, _ = _parts(src)["CIFTI_STRUCTURE_CORTEX_LEFT"]
    assert np.max(np.abs(res.get_fdata()[:, left] - src.get_fdata()[:, left])) > 0.1


def test_bad_inputs_are_refused_before_any_work(cifti, tmp_path, capsys, icosphere):
    path, lh, rh, v, f = cifti
    small = save_surface(tmp_path / "small.surf.gii", *icosphere(20.0, 2))
    code, _, err = _run(["cifti", path, "--fwhm", FWHM, "--left", small, "--right", rh], capsys)
    assert code == 2 and "the mesh has 162 vertices, the CIFTI file's surface has 642" in err
    assert f"--left {small}" in err
    # a label file
    labels = cifti2.LabelAxis(["parc"], [{0: ("???", (0, 0, 0, 0)), 1: ("A", (1, 0, 0, 1))}])
    src = nib.load(str(path))
    dl = cifti2.Cifti2Image(np.zeros((1, src.shape[1]), np.float32),
                            cifti2.Cifti2Header.from_axes((labels, src.header.get_axis(1))))
    dl_path = tmp_path / "parc.dlabel.nii"
    dl.to_filename(str(dl_path))
    code, _, err = _run(["cifti", dl_path, "--fwhm", FWHM, "--left", lh, "--right", rh, "-o", "x.dscalar.nii"],
                        capsys)
    assert code == 2 and "labels cannot be smoothed" in err
    # an existing output, a wrong suffix, a NIfTI that is not CIFTI
    (tmp_path / "exists.dscalar.nii").write_bytes(b"x")
    code, _, err = _run(["cifti", path, "--fwhm", FWHM, "--left", lh, "--right", rh, "-o", "exists.dscalar.nii"],
                        capsys)
    assert code == 2 and "already exists" in err
    code, _, err = _run(["cifti", path, "--fwhm", FWHM, "--left", lh, "--right", rh, "-o", "out.nii"], capsys)
    assert code == 2 and ".dscalar.nii or .dtseries.nii" in err
    nii = tmp_path / "plain.nii"
    nib.Nifti1Image(np.zeros((3, 3, 3), np.float32), np.eye(4)).to_filename(str(nii))
    code, _, err = _run(["cifti", nii, "--fwhm", FWHM, "-o", "y.dscalar.nii"], capsys)
    assert code == 2 and "not CIFTI-2" in err
    assert not (tmp_path / "x.dscalar.nii").exists() and not (tmp_path / "y.dscalar.nii").exists()


# ------------------------------------------------------------------ library
def test_nothing_crosses_between_structures(cifti):
    path, lh, rh, v, f = cifti
    src = load_cifti(path)
    meshes = {"left": (v, f), "right": (v, f)}
    base = hksmooth.smooth_cifti(src, meshes, SIGMA).get_fdata()
    parts = _parts(src)
    for changed in ("CIFTI_STRUCTURE_THALAMUS_RIGHT", "CIFTI_STRUCTURE_CORTEX_RIGHT"):
        data = np.asarray(src.get_fdata()).copy()
        slc, _ = parts[changed]
        data[:, slc] += 50.0  # a large step at the shared face of the thalami
        other = cifti2.Cifti2Image(data.astype(np.float32), header=src.header, nifti_header=src.nifti_header)
        res = hksmooth.smooth_cifti(other, meshes, SIGMA).get_fdata()
        for name, (s, _) in parts.items():
            if name == changed:
                assert np.allclose(res[:, s] - base[:, s], 50.0, atol=1e-4)  # a constant stays a constant
            else:
                np.testing.assert_array_equal(res[:, s], base[:, s], err_msg=f"{changed} -> {name}")


def test_the_mass_weighted_integral_of_each_structure_is_conserved(cifti):
    path, lh, rh, v, f = cifti
    src = load_cifti(path)
    res, infos = hksmooth.smooth_cifti(src, {"left": (v, f), "right": (v, f)}, SIGMA, method="exact", tol=1e-9,
                                       return_info=True)
    assert [s.model for s in infos] == ["surface", "surface", "volume", "volume"]
    data, out = np.asarray(src.get_fdata()), np.asarray(res.get_fdata())
    dom = hksmooth.Domain.from_mesh(v, f)
    for name, (slc, sub) in _parts(src).items():
        if sub.surface_mask.all():
            patch, index = dom.submesh(sub.vertex)
            M = patch.operators().mass  # sub.vertex is ascending, as index is
            before, after = (M @ data[:, slc].T).sum(axis=0), (M @ out[:, slc].T).sum(axis=0)
        else:  # uniform voxels: the integral is the voxel volume times the sum
            before, after = data[:, slc].sum(axis=1), out[:, slc].sum(axis=1)
        np.testing.assert_allclose(after, before, rtol=1e-6, err_msg=name)
        assert np.std(out[:, slc], axis=1).max() < np.std(data[:, slc], axis=1).max()


def test_library_errors(cifti):
    path, lh, rh, v, f = cifti
    src = load_cifti(path)
    with pytest.raises(hksmooth.InputDataError, match="is a volume structure"):
        hksmooth.smooth_cifti(src, {"left": (v, f), "right": (v, f), "THALAMUS_LEFT": (v, f)}, SIGMA)
    with pytest.raises(hksmooth.InputDataError, match="not a structure of this CIFTI file"):
        hksmooth.smooth_cifti(src, {"left": (v, f), "right": (v, f)}, SIGMA, unsmoothed=["CEREBELLUM_LEFT"])
    data = np.asarray(src.get_fdata()).copy()
    data[1, -3] = np.nan
    bad = cifti2.Cifti2Image(data.astype(np.float32), header=src.header, nifti_header=src.nifti_header)
    with pytest.raises(hksmooth.InputDataError, match="THALAMUS_RIGHT: NaN or Inf"):
        hksmooth.smooth_cifti(bad, {"left": (v, f), "right": (v, f)}, SIGMA)


def test_nan_exclude_leaves_nonfinite_grayordinates_out_of_their_structure(cifti, tmp_path, capsys):
    """--nan exclude: NaN/Inf grayordinates (two far-apart vertices of each cortex, two voxels
    of one thalamus) are holes of their structure's domain and stay as they are; every other
    grayordinate equals each part smoothed alone without them.  The default refuses them and
    names the option."""
    path, lh, rh, v, f = cifti
    src = nib.load(str(path))
    data = np.asarray(src.get_fdata(), dtype=np.float32)
    bad = np.zeros(data.shape[1], dtype=bool)
    for name, (slc, sub) in _parts(src).items():
        if sub.surface_mask.all():
            x = v[sub.vertex, 0]
            bad[slc.start + np.argmin(x)] = bad[slc.start + np.argmax(x)] = True
        elif name.endswith("THALAMUS_LEFT"):
            bad[slc.start + 3] = bad[slc.start + 17] = True
    data[0, bad] = np.nan
    data[1, np.flatnonzero(bad)[0]] = np.inf  # non-finite in one map is enough
    holes = cifti2.Cifti2Image(data, src.header)
    holes.nifti_header.set_intent("ConnDenseScalar")
    hpath = tmp_path / "holes.dscalar.nii"
    holes.to_filename(str(hpath))
    code, _, err = _run(["cifti", hpath, "--fwhm", FWHM, "--left", lh, "--right", rh, "-o", tmp_path / "x.dscalar.nii"],
                        capsys)
    assert code == 2 and "--nan exclude" in err
    out = tmp_path / "out.dscalar.nii"
    code, _, err = _run(["cifti", hpath, "--fwhm", FWHM, "--left", lh, "--right", rh, "--nan", "exclude",
                         "--method", "exact", "--tol", "1e-9", "-o", out], capsys)
    assert code == 0, err
    got = np.asarray(nib.load(str(out)).get_fdata())
    np.testing.assert_array_equal(got[:, bad], data[:, bad])  # NaN stays NaN, Inf stays Inf
    ref = _smooth_parts_alone(nib.load(str(hpath)), v, f, bad=bad, fwhm=FWHM)
    np.testing.assert_allclose(got[:, ~bad], ref[:, ~bad], rtol=0, atol=ATOL)
    assert np.isfinite(got[:, ~bad]).all()
    # the holes matter: smoothing with the non-finite values as zeros gives other numbers next to them
    zeros = np.where(np.isfinite(data), data, 0).astype(np.float32)
    filled = hksmooth.smooth_cifti(cifti2.Cifti2Image(zeros, src.header), {"left": (v, f), "right": (v, f)}, SIGMA,
                                   method="exact", tol=1e-9)
    assert np.max(np.abs(np.asarray(filled.get_fdata())[:, ~bad] - got[:, ~bad])) > 0.05


def test_cli_report_and_sidecar(cifti, tmp_path, capsys):
    """Issue 24 item 20: ``hksmooth cifti`` had no --report.  Now the page has the structures (one row each,
    as smoothed), both cortices rendered, the volume structures on three planes, a histogram and the
    provenance of the file and the meshes; the output's sidecar has the provenance of every structure."""
    import dataclasses
    import hashlib
    import json

    from hksmooth.qc import read_provenance
    from hksmooth.smoothing import SmoothingInfo
    from reportparse import ReportPage, assert_self_contained

    path, lh, rh, _, _ = cifti
    out, report = tmp_path / "out.dscalar.nii", tmp_path / "c.html"
    # one cortex drawn (each takes seconds to render), the other left unsmoothed
    argv = ["cifti", path, "--fwhm", FWHM, "--left", lh, "--unsmoothed", "CORTEX_RIGHT", "-o", out,
            "--report", report]
    code, stdout, err = _run(argv, capsys)
    assert code == 0, err
    assert stdout.split() == [str(out), str(report)]
    text = report.read_text(encoding="utf-8")
    page = ReportPage(text)
    assert page.sections == ["structures", "surfaces", "volume", "histogram", "provenance"]
    assert_self_contained(text, page)
    rows = page.table("structures-table")[1:]
    assert [r[0] for r in rows] == ["CORTEX_LEFT", "CORTEX_RIGHT", "THALAMUS_LEFT", "THALAMUS_RIGHT"]
    assert [r[1] for r in rows] == ["surface", "surface", "volume", "volume"]
    assert [r[4] for r in rows][1] == "unsmoothed" and all(r[4] != "unsmoothed" for k, r in enumerate(rows) if k != 1)
    img = nib.load(str(path))
    assert [int(r[2]) for r in rows] == [len(sub.vertex) if sub.surface_mask.all() else len(sub.voxel)
                                        for _, _, sub in img.header.get_axis(1).iter_structures()]
    images = page.decoded_images()
    assert len(images) == 3  # the left cortex, the volume, the histogram
    for image in images[:2]:
        assert np.unique(image.reshape(-1, 3), axis=0).shape[0] > 200  # rendered, not flat
    digests = {f["role"]: f["sha256"] for f in read_provenance(text)["inputs"]}
    assert digests == {"cifti": hashlib.sha256(path.read_bytes()).hexdigest(),
                       "mesh CORTEX_LEFT": hashlib.sha256(lh.read_bytes()).hexdigest()}
    from hksmooth.io import load_surface

    _, infos = hksmooth.smooth_cifti(img, {"left": load_surface(lh)}, SIGMA, unsmoothed=["CORTEX_RIGHT"],
                                     return_info=True)
    record = json.loads((tmp_path / "out.json").read_text())
    assert record["Sources"] == [str(path), str(lh)] and record["sigma"] == pytest.approx(SIGMA)
    from hksmooth.provenance import PROVENANCE_RENAMES

    # every field of the structure's SmoothingInfo (under its provenance name; None fields and timings are not
    # written), nothing of one for the structure left unsmoothed
    names = [PROVENANCE_RENAMES.get(f.name, f.name) for f in dataclasses.fields(SmoothingInfo) if f.name != "elapsed"]
    for k, (s, info) in enumerate(zip(record["structures"], [i.info for i in infos])):
        assert s["smoothed"] == (k != 1)
        if info is None:
            assert not set(names) & set(s)
        else:
            written = [PROVENANCE_RENAMES.get(f.name, f.name) for f in dataclasses.fields(info)
                       if f.name != "elapsed" and getattr(info, f.name) is not None]
            assert [n for n in written if n not in s] == [] and {"method", "operator", "error_bound"} <= set(s)
    assert [s["name"] for s in record["structures"]] == ["CIFTI_STRUCTURE_" + r[0] for r in rows]
