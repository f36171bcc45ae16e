"""Output names and metadata (issue 24, item 16): one provenance dictionary behind every record.

Every NIfTI output has a BIDS-style sidecar ``OUT.json`` with the full
provenance: every field of the :class:`~hksmooth.smoothing.SmoothingInfo`
(read generically, so a field added there appears without touching the
writers), the image's side (voxels, domain, labels, ``to_fwhm``), the run's
command, inputs and their SHA-256.  ``descrip`` is a short summary whose
every word is whole and agrees with the sidecar; GIfTI metadata come from the
same dictionary; a tet run is named after its domain.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

import hksmooth as hk
from hksmooth.provenance import PROVENANCE_RENAMES
from hksmooth.smoothing import SmoothingInfo
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import run_cli, write_nifti

SEED = 20261223
#: what a provenance leaves out of a SmoothingInfo: how long it took (an output's provenance is the same
#: however loaded the machine was)
NOT_PROVENANCE = {"elapsed"}


def _missing(record, info) -> list:
    """The fields of ``info`` (under their provenance names) that ``record`` lacks; None fields are not written."""
    return [PROVENANCE_RENAMES.get(f.name, f.name) for f in dataclasses.fields(info)
            if f.name not in NOT_PROVENANCE and getattr(info, f.name) is not None
            and PROVENANCE_RENAMES.get(f.name, f.name) not in record]


@pytest.fixture
def image(tmp_path):
    m = np.zeros((12, 10, 7), bool)
    m[1:11, 1:9, 1:6] = True
    rng = np.random.default_rng(SEED)
    data = np.where(m, rng.normal(size=m.shape) + 2.0, 0.0).astype(np.float32)
    return write_nifti(tmp_path / "img.nii.gz", data), write_nifti(tmp_path / "mask.nii.gz", m.astype(np.uint8)), m


def _descrip(path) -> str:
    return nib.load(str(path)).header["descrip"].tobytes().rstrip(b"\0").decode("ascii")


def _sidecar(path) -> dict:
    def no_constants(name):
        raise AssertionError(f"{name} is not JSON")

    return json.loads(Path(path).with_name(Path(path).name.replace(".nii.gz", ".json")).read_text(),
                      parse_constant=no_constants)


def _agrees(descrip: str, record: dict):
    """Every ``key=value`` word of descrip is whole and says what the sidecar says."""
    words = descrip.split()
    assert words[:2] == ["hksmooth", hk.__version__]
    names = {"est": "fwhm_estimate", "steps": "to_fwhm_steps", "mono": "monotone", "fwhm": "fwhm_requested",
             "bound": "error_bound"}
    for word in words[2:]:
        key, _, value = word.partition("=")
        if not value:  # the FWHM's convention, after fwhm=
            assert record["fwhm_convention"].startswith(word), (word, descrip)
            continue
        want = record[names.get(key, key)]
        if key == "sigma" and record.get("sigma_xyz") and "/" in value:
            want = record["sigma_xyz"]
        if isinstance(want, list):
            got = [float(v) for v in value.split("/")]
            np.testing.assert_allclose(got if len(got) == len(want) else got * len(want), want, rtol=1e-3)
        elif isinstance(want, bool):
            assert value == str(int(want)), (word, want)
        elif isinstance(want, float):
            assert float(value) == pytest.approx(want, rel=1e-3), (word, want)
        else:
            assert value == str(want), (word, want)


def test_sidecar_has_every_field_of_the_smoothing_info_and_the_inputs(image, tmp_path, capsys):
    src, mask, m = image
    code, out, err = run_cli([src, "--mask", mask, "--fwhm", 3, "-o", tmp_path / "o.nii.gz"], capsys)
    assert code == 0, err
    assert out.split() == [str(tmp_path / "o.nii.gz")]
    record = _sidecar(tmp_path / "o.nii.gz")
    # every field of the SmoothingInfo of the same smoothing, including any added later (read generically)
    info = hk.smooth_image(nib.load(str(src)), mask=nib.load(str(mask)), fwhm=3).hksmooth_report.info
    assert isinstance(info, SmoothingInfo) and _missing(record, info) == []
    assert {"operator", "monotone", "error_bound", "chebyshev_degree", "reason"} <= set(record)
    assert record["fwhm_requested"] == [3.0] * 3 and record["fwhm_convention"] == "effective"  # issue 22's
    np.testing.assert_allclose(record["sigma_xyz"], hk.fwhm_to_sigma(3.0, spacing=(1.5, 1.0, 2.0)), rtol=1e-12)
    assert record["mass"] == "lumped"
    assert record["n_voxels"] == int(m.sum()) and record["domain"] == "voxel"
    assert record["Sources"] == [str(src), str(mask)]
    digests = {f["role"]: f["sha256"] for f in record["inputs"]}
    assert digests == {"image": hashlib.sha256(src.read_bytes()).hexdigest(),
                       "mask": hashlib.sha256(mask.read_bytes()).hexdigest()}
    assert record["command"].startswith("hksmooth ") and "--fwhm 3" in record["command"]
    assert 0 <= record["error_bound"] <= 1e-6
    _agrees(_descrip(tmp_path / "o.nii.gz"), record)


def test_to_fwhm_and_stack_descrip_are_whole_words_and_the_sidecar_has_the_rest(image, tmp_path, capsys):
    """With --to-fwhm the descrip ended in "method=exac" and lost the mass; --stack had no mass=."""
    src, mask, _ = image
    code, _, err = run_cli([src, "--mask", mask, "--to-fwhm", 4, "-o", tmp_path / "t.nii.gz"], capsys)
    assert code == 0, err
    text, record = _descrip(tmp_path / "t.nii.gz"), _sidecar(tmp_path / "t.nii.gz")
    assert len(text) <= 79 and "method=exact" in text and "mass=lumped" in text
    _agrees(text, record)
    assert record["to_fwhm"] == 4.0 and record["to_fwhm_steps"] >= 1 and record["bc"] == "neumann"
    info = hk.smooth_image(nib.load(str(src)), mask=nib.load(str(mask)), to_fwhm=4).hksmooth_report.info
    assert _missing(record, info) == []
    code, out, err = run_cli([src, "--mask", mask, "--sigma", 1, 2, "--stack", "-o", tmp_path / "s.nii.gz"], capsys)
    assert code == 0, err
    assert out.split() == [str(tmp_path / "s.nii.gz"), str(tmp_path / "s.json")]
    stack = _sidecar(tmp_path / "s.nii.gz")
    assert stack["sigma"] == [1.0, 2.0] and len(stack["error_bound"]) == 2 and stack["mass"] == "lumped"
    assert "mass=lumped" in _descrip(tmp_path / "s.nii.gz")


def test_a_field_added_to_smoothing_info_appears_in_every_record(image, tmp_path, capsys, monkeypatch, icosphere):
    """The writers never list the fields: a SmoothingInfo with one more (as the lead's ``operator``) shows
    it in the NIfTI sidecar and in the GIfTI metadata without any other change."""
    import hksmooth.smoothing as smoothing
    from hksmooth.io import save_surface

    @dataclasses.dataclass(frozen=True)
    class Wider(SmoothingInfo):
        added_later: str = "it is here"

    for name in ("_spectral_info", "_exact_info"):
        real = getattr(smoothing, name)
        monkeypatch.setattr(smoothing, name, lambda *a, _real=real: Wider(**dataclasses.asdict(_real(*a))))
    src, mask, _ = image
    code, _, err = run_cli([src, "--mask", mask, "--sigma", 1, "-o", tmp_path / "o.nii.gz"], capsys)
    assert code == 0, err
    assert _sidecar(tmp_path / "o.nii.gz")["added_later"] == "it is here"
    v, f = icosphere(10.0, 2)
    mesh = save_surface(tmp_path / "s.surf.gii", v, f)
    np.save(tmp_path / "d.npy", np.random.default_rng(SEED).normal(size=len(v)))
    code, _, err = run_cli(["surface", mesh, "--data", tmp_path / "d.npy", "--sigma", 1, "-o",
                            tmp_path / "d.func.gii"], capsys)
    assert code == 0, err
    meta = dict(nib.load(str(tmp_path / "d.func.gii")).darrays[0].meta)
    assert meta["added_later"] == "it is here"
    assert {"method", "sigma", "error_bound", "bc", "lumped", "operator", "monotone", "reason", "mass"} <= set(meta)


def test_tet_outputs_are_named_after_their_domain(image, tmp_path, capsys, monkeypatch):
    """--domain tet wrote the voxel run's default name, so one of the two runs was refused."""
    monkeypatch.setenv("HKSMOOTH_CACHE_DIR", str(tmp_path / "cache"))
    src, mask, _ = image
    code, out, err = run_cli([src, "--mask", mask, "--sigma", 1], capsys)
    assert code == 0 and out.split() == ["img_hksmooth-sigma1.nii.gz"], err
    code, out, err = run_cli([src, "--mask", mask, "--sigma", 1, "--domain", "tet"], capsys)
    assert code == 0 and out.split() == ["img_hksmooth-sigma1-tet.nii.gz"], err
    record = _sidecar(tmp_path / "img_hksmooth-sigma1-tet.nii.gz")
    assert record["domain"] == "tet" and record["operator"] and record["n_points"] > 0
    assert "domain=tet" in _descrip(tmp_path / "img_hksmooth-sigma1-tet.nii.gz")


def test_batch_outputs_have_sidecars_with_the_input_and_mask_hashes(image, tmp_path):
    import distributed

    src, mask, _ = image
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as c, \
            distributed.Client(c) as client:
        summary = hk.smooth_cohort([src], tmp_path / "out", sigma=1.0, mask=mask, client=client)
    assert summary.ok
    record = _sidecar(summary[0].output)
    assert record["Sources"] == [str(src), str(mask)]
    assert {f["role"]: f["sha256"] for f in record["inputs"]} == {
        "image": summary[0].input_sha256, "mask": hashlib.sha256(mask.read_bytes()).hexdigest()}
    info = hk.smooth_image(nib.load(str(src)), mask=nib.load(str(mask)), sigma=1.0).hksmooth_report.info
    assert _missing(record, info) == []
    # a resumed batch redoes an output whose sidecar went missing
    Path(summary[0].output).with_name("img_hksmooth-sigma1.json").unlink()
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as c, \
            distributed.Client(c) as client:
        again = hk.smooth_cohort([src], tmp_path / "out", sigma=1.0, mask=mask, client=client, resume=True)
    assert again[0].status == "done" and again[0].message == "redone: the output's JSON sidecar was missing"


def test_readme_shows_what_load_vertex_data_returns():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "values, names = load_vertex_data(" in readme
    from hksmooth.io import VertexData

    values, names = VertexData(np.zeros(3), ("a",))  # the documented unpacking works
    assert names == ("a",)
