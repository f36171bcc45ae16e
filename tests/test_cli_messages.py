"""Exit codes and messages for bad input (issue 24, items 13-15).

Bad input is exit 2 with one line ``hksmooth: error: ...`` that names the
file or the flag and what works, never exit 1 (an internal error), never a
raw numpy or nibabel warning, never a doubled prefix; a ``--json`` file is
strict JSON.  Each case was an exit 1, a warning or a misleading message
before.
"""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

import hksmooth as hk
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import list_files, run_cli, write_nifti

SEED = 20261222


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("hksmooth: error: ") and not lines[0].startswith("hksmooth: error: hksmooth"), err
    assert "Warning" not in err and "Traceback" not in err
    return lines[0]


def _fails(argv, capsys, directory):
    before = list_files(directory)
    code, _, err = run_cli(argv, capsys)
    assert code == 2, (code, err)
    assert list_files(directory) == before  # nothing written
    return _one_line(err)


@pytest.fixture
def image(tmp_path):
    m = np.zeros((10, 9, 6), bool)
    m[1:9, 1:8, 1:5] = True
    data = np.where(m, np.random.default_rng(SEED).normal(size=m.shape), 0.0).astype(np.float32)
    return write_nifti(tmp_path / "img.nii.gz", data), m


@pytest.fixture
def sphere(tmp_path, icosphere):
    from hksmooth.io import save_surface

    v, f = icosphere(10.0, 2)
    return save_surface(tmp_path / "sph.surf.gii", v, f), len(v)


# ------------------------------------------------------------------ item 13
@pytest.mark.parametrize("flag", ["--to-fwhm", "--fwhm"])
def test_out_of_range_fwhm_names_the_flag_and_the_range(image, tmp_path, capsys, flag):
    """--to-fwhm 1e300 was exit 1 (OverflowError); --fwhm 1e200 printed RuntimeWarnings and then
    "got np.float64(inf)", 1e-200 "got np.float64(0.0)"."""
    path, _ = image
    for value in ("1e300", "1e-200"):
        line = _fails([path, flag, value], capsys, tmp_path)
        assert f"argument {flag}: must lie between 1e-150 and 1e+150" in line and value in line
        assert "np.float64" not in line
    # the library says the same in its words
    with pytest.raises(hk.HKSmoothError, match=r"fwhm 1e\+200 is out of range: give an FWHM between"):
        hk.smooth_image(nib.load(str(path)), fwhm=1e200)
    with pytest.raises(hk.HKSmoothError, match=r"to_fwhm 1e\+300 is out of range"):
        hk.smooth_image(nib.load(str(path)), to_fwhm=1e300)


def _cifti(path, n_rows=3, series=False):
    from nibabel import cifti2

    m = np.zeros((6, 6, 6), bool)
    m[1:5, 1:5, 1:5] = True
    axis = cifti2.BrainModelAxis.from_mask(m, name="THALAMUS_LEFT", affine=np.eye(4))
    rows = cifti2.SeriesAxis(0, 1, n_rows) if series else cifti2.ScalarAxis([f"m{i}" for i in range(n_rows)])
    data = np.random.default_rng(SEED).normal(size=(n_rows, len(axis))).astype(np.float32)
    img = cifti2.Cifti2Image(data, cifti2.Cifti2Header.from_axes((rows, axis)))
    img.nifti_header.set_intent("ConnDenseSeries" if series else "ConnDenseScalar")
    img.to_filename(str(path))
    return path


def test_truncated_cifti_is_exit_2(tmp_path, capsys):
    """A cut .dscalar.nii was exit 1 (an OSError from nibabel when the data were read)."""
    whole = _cifti(tmp_path / "whole.dscalar.nii").read_bytes()
    cut = tmp_path / "cut.dscalar.nii"
    cut.write_bytes(whole[:-200])
    line = _fails(["cifti", cut, "--fwhm", 2, "-o", tmp_path / "o.dscalar.nii"], capsys, tmp_path)
    assert f"cifti {cut}: its data cannot be read" in line and "corrupt or truncated" in line


def test_huge_glm_contrast_is_refused_without_numpy_warnings(tmp_path, capsys):
    """'1e300*group - 1e300*age' was exit 1 ("SVD did not converge") after 12 lines of numpy warnings."""
    m = np.zeros((6, 6, 5), np.uint8)
    m[1:5, 1:5, 1:4] = 1
    write_nifti(tmp_path / "mask.nii.gz", m)
    rng = np.random.default_rng(SEED)
    subjects = [write_nifti(tmp_path / f"s{i}.nii.gz", rng.normal(size=m.shape).astype(np.float32))
                for i in range(6)]
    (tmp_path / "design.tsv").write_text("group\tage\n" + "".join(f"{i % 2}\t{20 + 3 * i}\n" for i in range(6)))
    (tmp_path / "res").mkdir()
    for contrast in ("1e300*group - 1e300*age", "1e-300*group"):
        line = _fails(["glm", "--subjects", *subjects, "--design", tmp_path / "design.tsv", "--contrast", contrast,
                       "--mask", tmp_path / "mask.nii.gz", "--sigma", 1, "--n-perm", 20, "-o", tmp_path / "res" / "g"],
                      capsys, tmp_path / "res")
        assert "contrast coefficients reach" in line and "divide the contrast by a constant" in line
    # the same contrast, scaled: accepted, and the t statistic does not depend on the scale
    design = hk.load_design(tmp_path / "design.tsv")
    data = rng.normal(size=(6, 30))
    t1 = hk.analysis.inference.glm_contrast(data, design.matrix, design.contrast("group - age")).t
    t2 = hk.analysis.inference.glm_contrast(data, design.matrix, 1e90 * design.contrast("group - age")).t
    np.testing.assert_allclose(t2, t1, rtol=1e-10)


# ------------------------------------------------------------------ item 14
def test_fwhm_of_constant_surface_data_is_refused_in_one_line(sphere, tmp_path, capsys):
    """It printed nan with exit 0, a raw RuntimeWarning and "hksmooth: hksmooth fwhm: ...", and its --json
    file held a bare NaN (not JSON)."""
    mesh, n = sphere
    np.save(tmp_path / "const.npy", np.full(n, 3.0))
    for extra in ([], ["--json", tmp_path / "f.json"]):
        line = _fails(["fwhm", mesh, "--data", tmp_path / "const.npy", *extra], capsys, tmp_path)
        assert "the data are constant" in line and "const.npy" in line
    # noisy data: a finite estimate, and the --json file is strict JSON
    np.save(tmp_path / "noise.npy", np.random.default_rng(SEED).normal(size=n))
    code, out, err = run_cli(["fwhm", mesh, "--data", tmp_path / "noise.npy", "--json", tmp_path / "f.json"], capsys)
    assert code == 0, err

    def no_constants(name):
        raise AssertionError(f"{name} is not JSON")

    result = json.loads((tmp_path / "f.json").read_text(), parse_constant=no_constants)
    assert np.isfinite(result["fwhm_mean"]) and result["fwhm_mean"] > 0


def test_constant_image_fwhm_is_refused_too(tmp_path, capsys):
    m = np.zeros((8, 8, 6), bool)
    m[1:7, 1:7, 1:5] = True
    path = write_nifti(tmp_path / "c.nii.gz", np.where(m, 3.0, 0.0))
    assert "the data are constant" in _fails(["fwhm", path], capsys, tmp_path)


# ------------------------------------------------------------------ item 15
def test_roi_of_zeros_and_ones_of_the_wrong_length_says_so(sphere, tmp_path, capsys):
    """It was read as vertex indices (0 and 1) and reported as "no face has all three vertices"."""
    mesh, n = sphere
    np.save(tmp_path / "data.npy", np.random.default_rng(SEED).normal(size=n))
    np.save(tmp_path / "roi.npy", (np.arange(n + 5) % 2).astype(np.int64))
    line = _fails(["surface", mesh, "--data", tmp_path / "data.npy", "--roi", tmp_path / "roi.npy", "--sigma", 1,
                   "-o", tmp_path / "o.npy"], capsys, tmp_path)
    assert f"it has {n + 5} entries and the surface has {n} vertices" in line
    # distinct indices, and a 0/1 mask of the right length, are still what they were
    idx = hk.surface.roi_vertex_mask(np.array([0, 1, 5]), n)
    assert idx.sum() == 3 and idx[[0, 1, 5]].all()
    mask = hk.surface.roi_vertex_mask((np.arange(n) % 2).astype(np.int64), n)
    assert mask.sum() == n // 2


def test_empty_inputs_say_what_is_empty(sphere, tmp_path, capsys):
    """A dtseries of 0 time points said "values have no columns"; an empty FreeSurfer label printed a
    nibabel UserWarning before its error."""
    series = _cifti(tmp_path / "e.dtseries.nii", n_rows=0, series=True)
    line = _fails(["cifti", series, "--fwhm", 2, "-o", tmp_path / "o.dtseries.nii"], capsys, tmp_path)
    assert "holds no time points" in line
    mesh, n = sphere
    np.save(tmp_path / "data.npy", np.random.default_rng(SEED).normal(size=n))
    (tmp_path / "empty.label").write_text("#!ascii label\n0\n")
    line = _fails(["surface", mesh, "--data", tmp_path / "data.npy", "--roi", tmp_path / "empty.label", "--sigma", 1,
                   "-o", tmp_path / "o.npy"], capsys, tmp_path)
    assert "the label file lists no vertex" in line


def test_report_in_an_unwritable_directory_names_report(image, tmp_path, capsys, monkeypatch):
    """A report in a directory that cannot be written was told to "choose another -o" (the probe file that
    check_output_path creates is refused here, as a read-only directory refuses it)."""
    import errno
    import tempfile

    path, _ = image
    (tmp_path / "ro").mkdir()
    real = tempfile.mkstemp

    def refuse(*args, **kwargs):
        if kwargs.get("dir") == tmp_path / "ro":
            raise PermissionError(errno.EACCES, "Permission denied")
        return real(*args, **kwargs)

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    line = _fails([path, "--sigma", 1, "-o", tmp_path / "o.nii.gz", "--report", tmp_path / "ro" / "r.html"], capsys,
                  tmp_path)
    assert "is not writable (Permission denied); choose another --report" in line


def test_report_path_messages_name_report(image, tmp_path, capsys):
    """An existing report file was told to "use -o"."""
    path, _ = image
    (tmp_path / "r.html").write_text("mine")
    line = _fails([path, "--sigma", 1, "-o", tmp_path / "o.nii.gz", "--report", tmp_path / "r.html"], capsys, tmp_path)
    assert "already exists; use --force to overwrite it or --report to choose another name" in line
    assert " -o " not in line


def test_components_mask_threshold(tmp_path, capsys):
    """components said "threshold it first" but had no --mask-threshold."""
    prob = np.zeros((9, 9, 9), np.float32)
    prob[1:4, 1:4, 1:4] = 0.7
    prob[5:8, 5:8, 5:8] = 0.9
    prob[0, 8, 0] = 0.2  # below the threshold: not a third piece
    path = write_nifti(tmp_path / "prob.nii.gz", prob, np.eye(4))
    line = _fails(["components", path], capsys, tmp_path)
    assert "not binary" in line and "--mask-threshold T" in line
    code, out, err = run_cli(["components", path, "--mask-threshold", 0.5, "-o", tmp_path / "lab.nii.gz"], capsys)
    assert code == 0, err
    assert "2 connected component(s)" in out
    labels = np.asanyarray(nib.load(str(tmp_path / "lab.nii.gz")).dataobj)
    assert sorted(np.unique(labels[prob > 0.5])) == [1, 2] and labels[0, 8, 0] == 0
    line = _fails(["components", path, "--mask-threshold", 0.95], capsys, tmp_path)
    assert "no voxel is above the threshold 0.95" in line and "--mask-threshold" in line
