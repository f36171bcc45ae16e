"""``hksmooth bids``: an fMRIPrep-like derivatives tree in, BIDS derivatives out (issue 23).

The tree is small and generated: three subjects with a 4D bold in MNI space
and its brain mask (sub-02 on a mask of its own, the others on one), a
second task for sub-01, a T1w, hemi-L/R GIfTI data on the subject's own
midthickness surface (``space-fsnative``) and hemi-L data on fsaverage5
(nilearn's surfaces).  Every run uses the module's 2-worker cluster by its
address.  References: the same files smoothed one by one by
:func:`hksmooth.smooth_image` / :func:`hksmooth.smooth_surface` (a batch that
paired a file with the wrong mask or mesh, or used another sigma, fails),
the input's own bytes outside the mask, the integral inside it, and pybids
reading the outputs (an independent BIDS parser).
"""

from __future__ import annotations

import json
from pathlib import Path

import distributed
import nibabel as nib
import numpy as np
import pytest

import hksmooth as hk
from hksmooth.bids import BIDSName, smoothed_desc
from hksmooth.choices import DEFAULT_LAPLACIAN
from hksmooth.cohort import MANIFEST_NAME, read_manifest
from hksmooth.io import load_surface, load_vertex_data, save_surface, save_vertex_data
from clihelpers import default_affine, run_cli, write_nifti
from conftest import _icosphere

SEED = 20261222
FWHM = 6.0
AFFINE = default_affine(spacing=(2.0, 2.0, 2.0))
SPACE = "space-MNI152NLin2009cAsym_res-2"
SHAPE = (10, 9, 7)


def _mask(kind: int) -> np.ndarray:
    m = np.zeros(SHAPE, dtype=bool)
    m[1:9, 1:8, 1:6] = True
    if kind == 1:  # an L: one reentrant corner
        m[5:9, 4:8, 1:6] = False
    return m


def _write_json(path: Path, fields: dict):
    path.write_text(json.dumps(fields))


@pytest.fixture(scope="module")
def cluster():
    """A 2-worker LocalCluster on 127.0.0.1, used by address (``--scheduler``), closed after the module."""
    c = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                 dashboard_address=":0")
    try:
        yield c.scheduler_address
    finally:
        c.close()


@pytest.fixture(scope="module")
def fmriprep(tmp_path_factory):
    """The derivatives tree (read-only for the tests: each writes its own OUTPUT_DIR)."""
    root = tmp_path_factory.mktemp("fmriprep")
    rng = np.random.default_rng(SEED)
    _write_json(root / "dataset_description.json", {
        "Name": "fMRIPrep - fMRI PREProcessing workflow", "BIDSVersion": "1.8.0", "DatasetType": "derivative",
        "GeneratedBy": [{"Name": "fMRIPrep", "Version": "23.2.0"}]})
    fs_v, fs_f = hk.bids._template_mesh("fsaverage5", "L")
    for s, sub in enumerate(("01", "02", "03")):
        func, anat = root / f"sub-{sub}" / "func", root / f"sub-{sub}" / "anat"
        func.mkdir(parents=True)
        anat.mkdir(parents=True)
        m = _mask(1 if sub == "02" else 0)  # sub-02 on its own mask: a batch that mixed them up fails
        tasks = ("rest", "nback") if sub == "01" else ("rest",)
        for task in tasks:
            stem = f"sub-{sub}_task-{task}_{SPACE}"
            data = rng.normal(100.0, 5.0, SHAPE + (2,)).astype(np.float32)  # nonzero outside the mask too
            write_nifti(func / f"{stem}_desc-preproc_bold.nii.gz", data, AFFINE)
            write_nifti(func / f"{stem}_desc-brain_mask.nii.gz", m.astype(np.uint8), AFFINE)
            _write_json(func / f"{stem}_desc-preproc_bold.json", {"RepetitionTime": 2.0, "TaskName": task})
        write_nifti(anat / f"sub-{sub}_{SPACE}_desc-preproc_T1w.nii.gz",
                    rng.normal(50.0, 1.0, SHAPE).astype(np.float32), AFFINE)
        write_nifti(anat / f"sub-{sub}_{SPACE}_desc-brain_mask.nii.gz", m.astype(np.uint8), AFFINE)
        for hemi, nsub in (("L", 2), ("R", 1)):  # two sizes: data paired with the other hemisphere fail
            v, f = _icosphere(radius=60.0, nsub=nsub, center=(s, 0.0, 0.0))
            save_surface(anat / f"sub-{sub}_hemi-{hemi}_midthickness.surf.gii", v, f)
            values = rng.normal(0.0, 1.0, (len(v), 2))
            save_vertex_data(func / f"sub-{sub}_task-rest_hemi-{hemi}_space-fsnative_bold.func.gii", values)
        save_vertex_data(func / f"sub-{sub}_task-rest_hemi-L_space-fsaverage5_bold.func.gii",
                         rng.normal(0.0, 1.0, (len(fs_v), 2)))
    return root


def _bids(root, out, cluster, capsys, *extra):
    return run_cli(["bids", root, out, "participant", "--scheduler", cluster, *extra], capsys)


def _files(d: Path):
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())


def _data(path):
    return np.asanyarray(nib.load(str(path)).dataobj)


# --------------------------------------------------------------- names
def test_names_parse_and_the_desc_rule():
    n = BIDSName.parse("sub-01_task-rest_space-MNI152NLin2009cAsym_res-2_desc-preproc_bold.nii.gz")
    assert n.get("sub") == "01" and n.suffix == "bold" and n.extension == ".nii.gz"
    out = n.replace("desc", smoothed_desc("preproc", fwhm=6))
    assert out.filename == "sub-01_task-rest_space-MNI152NLin2009cAsym_res-2_desc-preprocHKS6mm_bold.nii.gz"
    raw = BIDSName.parse("sub-01_ses-1_task-rest_run-2_bold.nii.gz").replace("desc", smoothed_desc(None, fwhm=4.5))
    assert raw.filename == "sub-01_ses-1_task-rest_run-2_desc-HKS4p5mm_bold.nii.gz"  # desc placed last, in order
    hemi = BIDSName.parse("sub-01_task-rest_hemi-L_space-fsaverage5_bold.func.gii")
    assert hemi.extension == ".func.gii" and hemi.get("hemi") == "L"
    assert smoothed_desc("preproc", sigma=3.2) == "preprocHKSsigma3p2"
    assert BIDSName.parse("lh.white") is None and BIDSName.parse("sub-01_task-rest.nii.gz") is None  # no suffix
    assert BIDSName.parse("sub-01_sub-02_bold.nii.gz") is None  # an entity twice


# --------------------------------------------------------------- the run
@pytest.fixture(scope="module")
def smoothed(fmriprep, cluster, tmp_path_factory):
    """``hksmooth bids fmriprep OUT participant --participant-label 01 sub-02 --fwhm 6``."""
    out = tmp_path_factory.mktemp("deriv") / "hksmooth"
    import contextlib
    import io

    from hksmooth_cli.main import main

    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()) as text, contextlib.redirect_stderr(err):
        code = main(["bids", str(fmriprep), str(out), "participant", "--participant-label", "01", "sub-02",
                     "--fwhm", str(FWHM), "--scheduler", cluster])
    assert code == 0, err.getvalue()
    assert "hksmooth bids: 9 inputs: 9 done" in text.getvalue()
    return out


def test_outputs_for_the_selected_subjects_only_with_their_own_desc(fmriprep, smoothed):
    files = _files(smoothed)
    assert not [f for f in files if "sub-03" in f]
    expected = []
    for sub in ("01", "02"):
        tasks = ("rest", "nback") if sub == "01" else ("rest",)
        expected += [f"sub-{sub}/func/sub-{sub}_task-{t}_{SPACE}_desc-preprocHKS6mm_bold{e}"
                     for t in tasks for e in (".nii.gz", ".json")]
        expected += [f"sub-{sub}/func/sub-{sub}_task-rest_hemi-{h}_space-{s}_desc-HKS6mm_bold{e}"
                     for h, s in (("L", "fsnative"), ("R", "fsnative"), ("L", "fsaverage5")) for e in (".func.gii", ".json")]
    assert files == sorted(expected + ["dataset_description.json", MANIFEST_NAME])
    desc = json.loads((smoothed / "dataset_description.json").read_text())
    assert desc["DatasetType"] == "derivative" and desc["BIDSVersion"] == "1.8.0"
    assert desc["GeneratedBy"][0]["Name"] == "hksmooth" and desc["GeneratedBy"][0]["Version"] == hk.__version__
    assert "--participant-label 01 sub-02 --fwhm 6" in desc["GeneratedBy"][0]["Description"]
    assert desc["SourceDatasets"] == [{"URL": fmriprep.resolve().as_uri()}]
    assert desc["DatasetLinks"]["input"] == fmriprep.resolve().as_uri()


def test_volumes_equal_single_runs_keep_the_outside_and_the_integral(fmriprep, smoothed):
    for sub, task in (("01", "rest"), ("01", "nback"), ("02", "rest")):
        stem = f"sub-{sub}/func/sub-{sub}_task-{task}_{SPACE}"
        src, mask = fmriprep / f"{stem}_desc-preproc_bold.nii.gz", fmriprep / f"{stem}_desc-brain_mask.nii.gz"
        out = smoothed / f"{stem}_desc-preprocHKS6mm_bold.nii.gz"
        single = hk.smooth_image(nib.load(str(src)), fwhm=FWHM, mask=nib.load(str(mask)))
        a, b, m = _data(src), _data(out), _data(mask).astype(bool)
        np.testing.assert_allclose(b, np.asanyarray(single.dataobj), rtol=0, atol=1e-6 * np.abs(a).max())
        assert a.dtype == b.dtype == np.float32
        assert np.array_equal(a[~m].view(np.uint32), b[~m].view(np.uint32))  # bit-identical outside the mask
        assert not np.allclose(a[m], b[m], atol=1e-3)  # and smoothed inside
        for t in range(a.shape[3]):  # Neumann: the integral inside the mask is kept (voxel volume 8 mm^3)
            np.testing.assert_allclose(b[..., t][m].sum(dtype=np.float64), a[..., t][m].sum(dtype=np.float64),
                                       rtol=1e-6)
        side = json.loads(out.with_name(out.name.replace(".nii.gz", ".json")).read_text())
        report = single.hksmooth_report
        assert side["RepetitionTime"] == 2.0 and side["TaskName"] == task  # the input sidecar's fields
        assert side["Sources"] == [f"bids:input:{stem}_desc-preproc_bold.nii.gz",
                                   f"bids:input:{stem}_desc-brain_mask.nii.gz"]
        assert side["FWHM"] == FWHM and side["Sigma"] == pytest.approx(report.sigma, rel=1e-12)
        assert side["Method"] == report.method and side["BoundaryCondition"] == "neumann"
        assert side["Mass"] == report.mass and 0 <= side["ErrorBound"] <= 1e-6
        # the operator pair and whether it is monotone, read off the matrices: a voxel graph's is
        assert side["Operator"] == report.operator == "voxel6+lumped" and side["Monotone"] is True
        assert side["HKSmoothVersion"] == hk.__version__


def test_surface_data_on_their_own_mesh_and_on_fsaverage5(fmriprep, smoothed):
    fs_v, fs_f = hk.bids._template_mesh("fsaverage5", "L")
    for sub in ("01", "02"):
        for hemi, space in (("L", "fsnative"), ("R", "fsnative"), ("L", "fsaverage5")):
            name = f"sub-{sub}_task-rest_hemi-{hemi}_space-{space}"
            src = fmriprep / f"sub-{sub}/func/{name}_bold.func.gii"
            out = smoothed / f"sub-{sub}/func/{name}_desc-HKS6mm_bold.func.gii"  # fMRIPrep's GIfTI have no desc
            mesh = fmriprep / f"sub-{sub}/anat/sub-{sub}_hemi-{hemi}_midthickness.surf.gii"
            v, f = (fs_v, fs_f) if space == "fsaverage5" else load_surface(mesh)
            values = load_vertex_data(src, n_vertices=len(v)).values
            ref = hk.smooth_surface(values, hk.Domain.from_mesh(v, f), hk.fwhm_to_sigma(FWHM))
            got = load_vertex_data(out, n_vertices=len(v)).values
            np.testing.assert_allclose(got, ref, atol=1e-5 * np.abs(ref).max())
            side = json.loads(out.with_name(f"{name}_desc-HKS6mm_bold.json").read_text())
            sources = [f"bids:input:sub-{sub}/func/{name}_bold.func.gii"]
            if space == "fsnative":
                sources.append(f"bids:input:sub-{sub}/anat/sub-{sub}_hemi-{hemi}_midthickness.surf.gii")
            else:
                assert "fsaverage5 midthickness" in side["SurfaceMesh"]
            assert side["Sources"] == sources and side["FWHM"] == FWHM and side["Laplacian"] == DEFAULT_LAPLACIAN
            # the default surface pair (intrinsic Delaunay, lumped) is monotone
            assert side["Operator"] == "robust+lumped" and side["Monotone"] is True


def test_pybids_finds_every_output_with_its_entities(smoothed):
    import bids  # pybids: a test dependency, the independent reader
    layout = bids.BIDSLayout(str(smoothed), validate=False, is_derivative=True)
    found = layout.get(suffix="bold", extension=[".nii.gz", ".func.gii"])
    assert len(found) == 9
    assert sorted({f.get_entities()["desc"] for f in found}) == ["HKS6mm", "preprocHKS6mm"]
    assert sorted(layout.get_subjects()) == ["01", "02"]
    vols = layout.get(subject="01", task="nback", desc="preprocHKS6mm", extension=".nii.gz")
    assert len(vols) == 1
    ents = vols[0].get_entities()
    assert ents["space"] == "MNI152NLin2009cAsym" and ents["res"] == "2" and ents["datatype"] == "func"
    meta = layout.get_metadata(vols[0].path)
    assert meta["FWHM"] == FWHM and meta["RepetitionTime"] == 2.0
    assert {f.get_entities()["hemi"] for f in layout.get(extension=".func.gii")} == {"L", "R"}


# --------------------------------------------------------------- reruns
def test_rerun_refuses_resume_skips_and_redoes_what_is_missing(fmriprep, cluster, tmp_path, capsys):
    out = tmp_path / "d"
    args = ["--participant-label", "02", "--fwhm", str(FWHM), "--space", "MNI152NLin2009cAsym"]
    code, text, err = _bids(fmriprep, out, cluster, capsys, *args)
    assert code == 0, err
    before = {f: (out / f).read_bytes() for f in _files(out) if f != MANIFEST_NAME}
    code, _, err = _bids(fmriprep, out, cluster, capsys, *args)
    assert code == 2 and "--resume" in err and len(err.strip().splitlines()) == 1
    assert {f: (out / f).read_bytes() for f in _files(out) if f != MANIFEST_NAME} == before
    code, text, err = _bids(fmriprep, out, cluster, capsys, *args, "--resume")
    assert code == 0 and "1 skipped" in text, err
    vol = next(out.rglob("*_bold.nii.gz"))
    side = vol.with_name(vol.name.replace(".nii.gz", ".json"))
    vol.unlink()
    side.unlink()
    code, text, err = _bids(fmriprep, out, cluster, capsys, *args, "--resume")
    assert code == 0 and "1 done" in text, err
    assert {f: (out / f).read_bytes() for f in _files(out) if f != MANIFEST_NAME} == before
    assert [r.status for r in read_manifest(out / MANIFEST_NAME)] == ["done"]


def test_task_and_space_select(fmriprep, cluster, tmp_path, capsys):
    code, _, err = _bids(fmriprep, tmp_path / "d", cluster, capsys, "--task", "nback", "--sigma", "2")
    assert code == 0, err
    assert [f for f in _files(tmp_path / "d") if f.endswith(".nii.gz")] == [
        f"sub-01/func/sub-01_task-nback_{SPACE}_desc-preprocHKSsigma2_bold.nii.gz"]
    code, _, err = _bids(fmriprep, tmp_path / "t1", cluster, capsys, "--participant-label", "03", "--suffix", "T1w",
                         "--fwhm", "4")
    assert code == 0, err
    assert [f for f in _files(tmp_path / "t1") if f.endswith(".nii.gz")] == [
        f"sub-03/anat/sub-03_{SPACE}_desc-preprocHKS4mm_T1w.nii.gz"]


# --------------------------------------------------------------- bad datasets
def test_bad_datasets_exit_2_and_write_nothing(fmriprep, cluster, tmp_path, capsys):
    out = tmp_path / "out"

    def refused(root, *extra, says):
        code, _, err = _bids(root, out, cluster, capsys, "--fwhm", "6", *extra)
        assert code == 2, err
        assert len(err.strip().splitlines()) == 1 and says in err, err
        assert not out.exists()

    refused(fmriprep, "--participant-label", "04", says="no subject sub-04")
    refused(fmriprep, "--space", "MNI305", says="no file of sub-01, sub-02, sub-03 matches")
    refused(fmriprep / "sub-01", says="has no dataset_description.json")
    refused(tmp_path / "missing", says="no such directory")
    # a bold without its mask: a copy of sub-03's rest run without the mask
    broken = tmp_path / "broken"
    (broken / "sub-03" / "func").mkdir(parents=True)
    (broken / "dataset_description.json").write_text((fmriprep / "dataset_description.json").read_text())
    name = f"sub-03_task-rest_{SPACE}_desc-preproc_bold.nii.gz"
    (broken / "sub-03" / "func" / name).write_bytes((fmriprep / "sub-03" / "func" / name).read_bytes())
    refused(broken, says="has no brain mask with the same entities")
    # a hemisphere's data without its surface
    (broken / "sub-03" / "func" / name).unlink()
    gii = "sub-03_task-rest_hemi-L_space-fsnative_bold.func.gii"
    (broken / "sub-03" / "func" / gii).write_bytes((fmriprep / "sub-03" / "func" / gii).read_bytes())
    refused(broken, says="no midthickness surface for hemi-L")
    code, _, err = run_cli(["bids", fmriprep, out, "group", "--fwhm", "6"], capsys)
    assert code == 2 and "participant" in err and not out.exists()
