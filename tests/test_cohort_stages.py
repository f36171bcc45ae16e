"""The stages of :func:`hksmooth.smooth_cohort`, each on its own (no cluster is started here).

``smooth_cohort`` is a composition of named stages: check the options, plan
the outputs and the protected files, build one shared object per distinct
mask (or the surface), plan the manifest's rows, prepare the directories,
then run the tasks.  The run itself is tested end to end in test_cohort.py.
"""

import json
import math
import os

import nibabel as nib
import numpy as np
import pytest

from hksmooth.cohort import batch
from hksmooth.cohort.manifest import CohortRecord
from hksmooth.errors import HKSmoothError, InputDataError
from hksmooth.heat import fwhm_to_sigma
from hksmooth.io import OutputFileError

_OK = dict(sigma=None, fwhm=6.0, fwhm_convention="effective", bc="neumann", tol=1e-6, lumped=None, method="auto",
           dtype=np.float64, n_eigs=None, mask=None, surface=None, output_dtype=None, laplacian="robust")


def _options(**change):
    return batch._check_cohort_options(**dict(_OK, **change))


# ------------------------------------------------------------------ check
def test_check_cohort_options_resolves_the_bandwidth_and_the_manifest_fields():
    o = _options()
    assert o.sigma == pytest.approx(float(fwhm_to_sigma(6.0)), rel=1e-15)  # the continuum law: 6^2 / (16 ln 2)
    assert o.sigma == pytest.approx(36.0 / (16.0 * math.log(2.0)), rel=1e-14)
    assert o.tag == "fwhm6" and o.image_bandwidth == {"fwhm": 6.0, "fwhm_convention": "effective"}
    assert o.common == {"sigma": o.sigma, "bc": "neumann", "method": "auto", "tol": 1e-6, "n_eigs": None,
                        "mass": "default"}
    assert o.dtype == np.dtype(np.float64)
    o = _options(sigma=2.5, fwhm=None, lumped=False, bc="dirichlet", method="spectral", n_eigs=40)
    assert o.sigma == 2.5 and o.tag == "sigma2.5" and o.image_bandwidth == {"sigma": 2.5}
    assert o.common["mass"] == "consistent" and o.common["bc"] == "dirichlet" and o.common["n_eigs"] == 40
    assert _options(lumped=True).common["mass"] == "lumped"


@pytest.mark.parametrize("change, words", [
    (dict(sigma=1.0), "not both"),
    (dict(fwhm=None), "sigma"),
    (dict(fwhm_convention="gaussian"), "fwhm_convention"),
    (dict(bc="robin"), "bc"),
    (dict(tol=0.0), "tol"),
    (dict(method="fast"), "method"),
    (dict(dtype=np.int32), "dtype"),
    (dict(method="exact", n_eigs=4), "spectral method only"),
    (dict(surface="s.gii", mask="m.nii.gz"), "not both"),
    (dict(surface="s.gii", output_dtype="float32"), "output_dtype"),
    (dict(laplacian="belkin"), "laplacian must be"),
])
def test_check_cohort_options_refuses_each_bad_option(change, words):
    with pytest.raises(InputDataError) as exc:
        _options(**change)
    assert words in str(exc.value)


# ------------------------------------------------------------------ outputs and protected files
def test_plan_outputs_names_keep_the_layout_and_sidecars_go_with_them(tmp_path):
    a, b = tmp_path / "in" / "a" / "x.nii.gz", tmp_path / "in" / "b" / "y.nii"
    out_dir, outputs, sidecar_of = batch._plan_outputs([a, b], str(tmp_path / "out"), None, None, tag="fwhm6",
                                                       surface=False, domain="voxel")
    assert out_dir == tmp_path / "out"
    assert outputs == [tmp_path / "out" / "a" / "x_hksmooth-fwhm6.nii.gz",
                       tmp_path / "out" / "b" / "y_hksmooth-fwhm6.nii"]
    assert sidecar_of == [("", ""), ("", "")]
    _, outputs, _ = batch._plan_outputs([a], tmp_path / "out", None, None, tag="fwhm6", surface=False,
                                        domain="tet")
    assert outputs[0].name == "x_hksmooth-fwhm6-tet.nii.gz"
    given = [tmp_path / "o1.nii.gz", tmp_path / "o2.nii.gz"]
    _, outputs, sidecar_of = batch._plan_outputs([a, b], tmp_path, given, [None, ("s.json", {"k": 1})],
                                                 tag="t", surface=False, domain="voxel")
    assert outputs == given and sidecar_of == [("", ""), ("s.json", json.dumps({"k": 1}))]
    with pytest.raises(InputDataError, match="sidecars: 1 given for 2 inputs"):
        batch._plan_outputs([a, b], tmp_path, None, [None], tag="t", surface=False, domain="voxel")
    with pytest.raises(InputDataError, match="would both be written"):
        batch._plan_outputs([a, tmp_path / "in" / "a" / "x.nii.gz"], tmp_path / "o", None, None, tag="t",
                            surface=False, domain="voxel")
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputFileError, match="is a file"):
        batch._plan_outputs([a], tmp_path / "file", None, None, tag="t", surface=False, domain="voxel")


def test_protected_files_are_the_inputs_the_mask_files_the_mesh_and_the_others(tmp_path):
    inputs = [tmp_path / "x.nii.gz", tmp_path / "y.nii.gz"]
    masks = [tmp_path / "m1.nii.gz", np.ones((2, 2, 2), bool)]  # an array is no file
    p = batch._protected_files(inputs, mask=masks, surface=tmp_path / "lh.gii",
                               protect=[("report", tmp_path / "r.html")])
    assert p.role_of(tmp_path / "sub" / ".." / "y.nii.gz") == ("input", str(inputs[1]))
    assert p.role_of(tmp_path / "m1.nii.gz")[0] == "mask"
    assert p.role_of(tmp_path / "lh.gii")[0] == "surface"
    assert p.role_of(tmp_path / "r.html")[0] == "report"
    assert p.role_of(tmp_path / "other.nii.gz") is None
    assert batch._protected_files(inputs, mask=tmp_path / "m.nii.gz").role_of(tmp_path / "m.nii.gz")[0] == "mask"
    assert batch._protected_files(inputs, surface=(np.zeros((3, 3)), np.zeros((1, 3), int))).role_of(
        tmp_path / "lh.gii") is None


# ------------------------------------------------------------------ build: one shared object per distinct mask
def _box(shape=(7, 6, 5)):
    m = np.zeros(shape, bool)
    m[1:-1, 1:-1, 1:-1] = True
    return m


def _volume_works(masks, **change):
    kw = dict(method="exact", n_eigs=None, connectivity=6, domain="voxel", edge_length=None, mask_threshold=None,
              fwhm_convention="effective", output_dtype=None, basis_cache=False, cache_dir=None,
              allow_truncation=False, parameters={"fwhm": 6.0}, command="cmd")
    kw.update(change)
    return batch._volume_works(masks, _options(sigma=1.0, fwhm=None, method=kw["method"]), **kw)


def test_volume_works_builds_one_smoother_per_distinct_mask_by_content(monkeypatch, tmp_path):
    built = []
    real = batch.ImageSmoother

    def counting(*a, **k):
        built.append(k.get("source"))
        return real(*a, **k)

    monkeypatch.setattr(batch, "ImageSmoother", counting)
    keyed = []
    real_key = batch._mask_key
    monkeypatch.setattr(batch, "_mask_key", lambda m, t: keyed.append(m) or real_key(m, t))
    m1, m2 = _box(), _box()
    m2[2, 2, 2] = False
    path = tmp_path / "m.nii.gz"
    nib.save(nib.Nifti1Image(m1.astype(np.uint8), np.eye(4)), str(path))
    masks = [m1, m1.copy(), m2, None, str(path), None, f"{tmp_path}/./m.nii.gz"]  # the file named twice
    groups, works, options, failed = _volume_works(masks)
    # equal arrays share one group; the mask file has the array's content but its own affine-keyed image
    assert groups[0] == groups[1] != groups[2] and groups[3] == groups[5] == "own" and groups[4] == groups[6]
    assert failed == {} and set(works) == set(groups)
    assert len(built) == len(set(groups) - {"own"})  # each distinct mask built once
    assert len(keyed) == 4  # each array object once, and the file once (named twice)
    assert works["own"].smoother is None and works["own"].options["sigma"] == 1.0
    assert works[groups[4]].mask_inputs[0][:2] == ("mask", str(path))
    assert works[groups[0]].mask_inputs == ()
    text = options[groups[0]]
    assert f"mask={groups[0][:16]}" in text and "sigma=1 " in text and "method=exact" in text
    assert "fwhm_convention" not in text and "output_dtype" not in text
    assert options["own"].endswith("tol=1e-06") and "mask=own" in options["own"]
    _, _, options, _ = _volume_works([m1], output_dtype="float64")
    assert "output_dtype=float64" in next(iter(options.values()))


def test_volume_works_a_bad_mask_fails_its_inputs_and_all_bad_raises():
    empty = np.zeros((5, 5, 5), bool)
    groups, works, options, failed = _volume_works([_box(), empty, empty])
    assert groups[1] == groups[2] and groups[1] in failed and groups[1] not in works
    assert "empty" in failed[groups[1]]
    with pytest.raises(InputDataError, match="empty"):
        _volume_works([empty])


def test_surface_works_shares_one_smoother_of_the_mesh(icosphere):
    vertices, faces = icosphere(nsub=2)
    opts = _options(sigma=0.05, fwhm=None, method="exact")
    groups, works, options, failed = batch._surface_works(
        (vertices, faces), 3, opts, method="exact", n_eigs=None, laplacian="robust", basis_cache=False,
        cache_dir=None, allow_truncation=False, parameters={"fwhm": None})
    key = groups[0]
    assert groups == [key] * 3 and failed == {} and list(works) == [key]
    work = works[key]
    assert work.smoother.sigma == 0.05 and work.mesh == "the given surface" and work.laplacian == "robust"
    assert work.smoother.domain.n_points == len(vertices)
    assert f"surface={key[:16]}" in options[key] and "laplacian=robust" in options[key]
    assert "precision=float64" in options[key]
    # the operator is part of the shared object's key (another laplacian is another smoother, another row)
    other, _, _, _ = batch._surface_works(
        (vertices, faces), 1, opts, method="exact", n_eigs=None, laplacian="cotan", basis_cache=False,
        cache_dir=None, allow_truncation=False, parameters={})
    assert other[0] != key
    with pytest.raises(HKSmoothError, match="^mesh the given surface: faces must have shape"):
        batch._surface_works((vertices, faces[:, :2]), 1, opts, method="exact", n_eigs=None, laplacian="robust",
                             basis_cache=False, cache_dir=None, allow_truncation=False, parameters={})


# ------------------------------------------------------------------ plan the rows
def _rows(tmp_path, earlier, *, force=False, groups=("g", "g", "bad"), options=None):
    paths = [tmp_path / f"s{i}.nii.gz" for i in range(3)]
    outputs = [tmp_path / "out" / f"s{i}_o.nii.gz" for i in range(3)]
    works = {"g": object()}
    options = options or {"g": "opts", "bad": ""}
    return paths, outputs, batch._plan_rows(paths, outputs, list(groups), works, options, {"bad": "mask m: empty"},
                                            earlier, [("", "")] * 3, sigma=1.5, bc="neumann", force=force)


def test_plan_rows_resumes_done_rows_runs_the_others_and_fails_a_bad_group(tmp_path):
    done = CohortRecord(input=str(tmp_path / "s0.nii.gz"), output=str(tmp_path / "out" / "s0_o.nii.gz"), sigma=1.5,
                        bc="neumann", status="done", input_sha256="ab" * 32, options="opts", output_bytes=10,
                        output_sha256="cd" * 32)
    earlier = {os.path.abspath(tmp_path / "s0.nii.gz"): done}
    _, outputs, (records, jobs) = _rows(tmp_path, earlier)
    assert [r.status for r in records] == ["done", "pending", "failed"]
    assert records[2].message == "mask m: empty" and 2 not in jobs
    assert jobs[0].resumed and jobs[0].expected_sha256 == "ab" * 32 and jobs[0].expected_output_bytes == 10
    assert not jobs[1].resumed and records[1].options == "opts" and records[1].sigma == 1.5
    # other options: the earlier row is not resumed, and its output (the earlier manifest's own) is redone
    (tmp_path / "out").mkdir()
    outputs[0].write_bytes(b"x")
    _, _, (records, jobs) = _rows(tmp_path, earlier, options={"g": "other", "bad": ""})
    assert records[0].status == "pending" and not jobs[0].resumed


def test_plan_rows_refuses_outputs_in_the_way_unless_force(tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "s1_o.nii.gz").write_bytes(b"x")
    (tmp_path / "out" / "s0_o.json").write_text("{}")
    with pytest.raises(OutputFileError, match=r"s0_o.json: already exists \(and 1 more\)"):
        _rows(tmp_path, {})
    _, _, (records, jobs) = _rows(tmp_path, {}, force=True)
    assert sorted(jobs) == [0, 1]


def test_prepare_output_directories_creates_them_and_keeps_the_rows_of_other_inputs(tmp_path):
    out_dir = tmp_path / "out"
    outputs = [out_dir / "a" / "b" / "x.nii.gz", out_dir / "c" / "y.nii.gz"]
    other = CohortRecord(input=str(tmp_path / "z.nii.gz"), output="o", sigma=1.0, bc="neumann", status="done")
    mine = CohortRecord(input=str(tmp_path / "x.nii.gz"), output="o", sigma=1.0, bc="neumann", status="done")
    earlier = {os.path.abspath(r.input): r for r in (other, mine)}
    kept = batch._prepare_output_directories(out_dir, outputs, out_dir / "manifest.tsv", earlier,
                                             [tmp_path / "x.nii.gz"])
    assert kept == [other]
    assert (out_dir / "a" / "b").is_dir() and (out_dir / "c").is_dir()
