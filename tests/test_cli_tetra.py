"""In-process tests of ``hksmooth IMAGE --domain tet`` (``main([...])`` returns the exit code)."""

from __future__ import annotations

import sys

import nibabel as nib
import numpy as np
import pytest
import scipy.linalg as la

import hksmooth

from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import default_affine as _affine
from clihelpers import list_files as _files
from clihelpers import run_cli as _run
from clihelpers import write_nifti as _write

RNG_SEED = 20261213


def _two_blocks(shape=(13, 10, 7)):
    m = np.zeros(shape, bool)
    m[1:6, 1:8, 1:6] = True
    m[8:12, 2:9, 1:6] = True
    return m


@pytest.fixture(autouse=True)
def default_cache(tmp_path_factory, monkeypatch):
    """Point the default mesh cache at a temporary directory (never ~/.cache)."""
    d = tmp_path_factory.mktemp("default-cache")
    monkeypatch.setenv("HKSMOOTH_CACHE_DIR", str(d))
    return d


@pytest.fixture
def volume(tmp_path):
    rng = np.random.default_rng(RNG_SEED)
    m = _two_blocks()
    x = np.arange(m.shape[0])[:, None, None] * np.ones(m.shape)
    data = np.where(m, 5.0 + 0.2 * x + rng.standard_normal(m.shape), 0.0).astype(np.float32)
    mask = _write(tmp_path / "mask.nii.gz", m.astype(np.uint8))
    return _write(tmp_path / "vol.nii.gz", data), mask, data, m


def test_tet_domain_writes_nifti_and_mesh(volume, tmp_path, capsys, default_cache):
    import pyvista as pv

    path, mask, data, m = volume
    cache = tmp_path / "cache"
    out = tmp_path / "smooth.nii.gz"
    code, stdout, err = _run(
        [path, "--sigma", "2", "--mask", mask, "--domain", "tet", "--cache-dir", cache,
         "--save-mesh", tmp_path / "mesh.vtu", "-o", out, "-v"],
        capsys,
    )
    assert code == 0, err
    assert stdout.strip() == str(out)
    assert "tet mesh:" in err and "dihedral" in err
    img = nib.load(str(out))
    assert img.get_data_dtype() == np.float32 and img.shape == data.shape
    np.testing.assert_allclose(img.affine, _affine())
    assert int(img.header["qform_code"]) == 1 and int(img.header["sform_code"]) == 2
    assert b"domain=tet" in img.header["descrip"].tobytes()
    res = np.asanyarray(img.dataobj)
    np.testing.assert_array_equal(res[~m], 0.0)  # outside passes through
    assert np.all(np.isfinite(res[m]))
    # the same kind of result as the voxel domain: close to it, far smoother than the data
    code, _, err = _run([path, "--sigma", "2", "--mask", mask, "-o", tmp_path / "vox.nii.gz"], capsys)
    assert code == 0, err
    vox = np.asanyarray(nib.load(str(tmp_path / "vox.nii.gz")).dataobj)
    assert np.linalg.norm(res[m] - vox[m]) / np.linalg.norm(vox[m] - vox[m].mean()) < 0.3
    for piece in (np.s_[1:6, 1:8, 1:6], np.s_[8:12, 2:9, 1:6]):
        assert res[piece].std() < 0.8 * data[piece].std()
        assert res[piece].mean() == pytest.approx(data[piece].mean(), rel=0.03)
    # the mesh, with the smoothed values as point data and provenance as field data
    mesh = pv.read(str(tmp_path / "mesh.vtu"))
    assert mesh.n_cells > 0 and set(np.unique(mesh.celltypes)) == {pv.CellType.TETRA}
    smoothed = np.asarray(mesh.point_data["smoothed"])
    assert smoothed.shape == (mesh.n_points,) and np.all(np.isfinite(smoothed))
    assert str(mesh.field_data["sigma"][0]) == "2"
    assert str(mesh.field_data["mass"][0]) == "lumped"
    assert str(mesh.field_data["operator"][0]) == "monotone+lumped" and str(mesh.field_data["monotone"][0]) == "True"
    # the smoothed vertex values are expm(-sigma A^-1 C) of the interpolated data on this
    # very mesh (dense reference, the default monotone pair): a wrong sigma (x 1.25) or no smoothing fails
    dom = hksmooth.Domain.from_tets(np.asarray(mesh.points), np.asarray(mesh.cells_dict[pv.CellType.TETRA]))
    affine = nib.load(str(path)).affine
    cached = hksmooth.Domain.from_mask_tetra(m, affine=affine, cache_dir=cache)
    np.testing.assert_allclose(cached.points, dom.points)
    f = cached.from_volume(np.where(m, data, 0.0).astype(float))
    C, A = dom.operators(lumped=False).reduced
    L = la.solve(A.toarray(), C.toarray())
    M = A.toarray()

    def rel(u, ref):
        d = u - ref
        return np.sqrt(d @ M @ d) / np.sqrt(f @ M @ f)

    assert rel(smoothed, la.expm(-2.0 * L) @ f) < 1e-6  # float32 output of a 1e-6 method
    assert rel(smoothed, la.expm(-2.5 * L) @ f) > 1e-3
    assert rel(smoothed, f) > 1e-2
    # the mesh went to the explicit cache directory, not the default one
    assert len(list((cache / "tetra").glob("*.npz"))) == 1
    assert not any(default_cache.iterdir())
    assert not (tmp_path / "__tracked_surface.stl").exists()
    # a second run reads the cache
    code, _, err = _run(
        [path, "--sigma", "2", "--mask", mask, "--domain", "tet", "--cache-dir", cache, "-o", out, "--force", "-v"],
        capsys,
    )
    assert code == 0, err
    assert "read from cache" in err


def test_default_cache_and_no_cache(volume, tmp_path, capsys, default_cache):
    path, mask, _, _ = volume
    code, _, err = _run([path, "--sigma", "1", "--mask", mask, "--domain", "tet", "-o", tmp_path / "a.nii"], capsys)
    assert code == 0, err
    assert len(list((default_cache / "tetra").glob("*.npz"))) == 1  # $HKSMOOTH_CACHE_DIR
    for f in (default_cache / "tetra").iterdir():
        f.unlink()
    code, _, err = _run(
        [path, "--sigma", "1", "--mask", mask, "--domain", "tet", "--no-cache", "-o", tmp_path / "b.nii"], capsys
    )
    assert code == 0, err
    assert not any((default_cache / "tetra").iterdir())
    assert nib.load(str(tmp_path / "b.nii")).shape == nib.load(str(path)).shape


def test_tet_options_need_the_tet_domain(volume, tmp_path, capsys):
    path, mask, _, _ = volume
    before = _files(tmp_path)
    for extra in (["--edge-length", "2"], ["--save-mesh", tmp_path / "m.vtu"], ["--no-cache"],
                  ["--cache-dir", tmp_path / "c"]):
        code, _, err = _run([path, "--sigma", "1", *extra], capsys)
        assert code == 2 and "needs --domain tet" in err
    assert _files(tmp_path) == before


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--save-mesh", "mesh.stl"], "cannot write a tetrahedral mesh"),
        (["--edge-length", "-1"], "positive"),
        (["--domain", "tetra"], "invalid choice"),
    ],
)
def test_bad_tet_arguments(volume, tmp_path, capsys, extra, message):
    path, mask, _, _ = volume
    before = _files(tmp_path)
    extra = [str(tmp_path / e) if e.endswith(".stl") else e for e in extra]
    code, _, err = _run([path, "--sigma", "1", "--mask", mask, "--domain", "tet", *extra], capsys)
    assert code == 2 and message in err, err
    assert _files(tmp_path) == before


def test_existing_mesh_output_is_refused_before_any_work(volume, tmp_path, capsys):
    path, mask, _, _ = volume
    (tmp_path / "mesh.vtu").write_text("keep me")
    before = _files(tmp_path)
    code, _, err = _run(
        [path, "--sigma", "1", "--mask", mask, "--domain", "tet", "--save-mesh", tmp_path / "mesh.vtu"], capsys
    )
    assert code == 2 and "already exists" in err
    assert _files(tmp_path) == before and (tmp_path / "mesh.vtu").read_text() == "keep me"


def test_pytetwild_crash_writes_nothing(volume, tmp_path, capsys, monkeypatch, default_cache):
    from hksmooth.meshing import tetrahedralize as tetra

    # fTetWild aborting its (child) process, every time
    monkeypatch.setattr(tetra, "_worker_command", lambda d: [sys.executable, "-c", "import os; os.abort()"])
    path, mask, _, _ = volume
    before = _files(tmp_path)
    code, _, err = _run(
        [path, "--sigma", "1", "--mask", mask, "--domain", "tet", "--save-mesh", tmp_path / "mesh.vtu"], capsys
    )
    assert code == 2, err
    assert str(path) in err and "pytetwild crashed" in err and "SIGABRT" in err
    assert _files(tmp_path) == before
    assert not any(default_cache.iterdir())


def test_pytetwild_error_writes_nothing(volume, tmp_path, capsys, monkeypatch, default_cache):
    from hksmooth.meshing import tetrahedralize as tetra

    # an exception inside the worker (here: pytetwild cannot be imported there)
    monkeypatch.setattr(
        tetra, "_worker_command", lambda d: [sys.executable, "-c", BROKEN_WORKER, str(tetra.WORKER), str(d)]
    )
    path, mask, _, _ = volume
    before = _files(tmp_path)
    code, _, err = _run([path, "--sigma", "1", "--mask", mask, "--domain", "tet"], capsys)
    assert code == 2, err
    assert "pytetwild failed" in err and "simulated failure" in err
    assert _files(tmp_path) == before
    assert not any(default_cache.iterdir())


BROKEN_WORKER = """
import runpy, sys, types
fake = types.ModuleType("pytetwild")
def tetrahedralize(*args, **kwargs):
    raise RuntimeError("simulated failure")
fake.tetrahedralize = tetrahedralize
sys.modules["pytetwild"] = fake
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_bad_domains_for_tets(tmp_path, capsys):
    # empty mask
    data = np.ones((6, 6, 6), np.float32)
    img = _write(tmp_path / "img.nii.gz", data)
    empty = _write(tmp_path / "empty.nii.gz", np.zeros((6, 6, 6), np.uint8))
    code, _, err = _run([img, "--sigma", "1", "--mask", empty, "--domain", "tet"], capsys)
    assert code == 2 and "empty" in err
    # a mask too thin to mesh: a chain of voxels touching at their corners
    chain = np.zeros((12, 12, 12), np.float32)
    for i in range(1, 11):
        chain[i, i, i] = 1.0
    thin_img = _write(tmp_path / "thin.nii.gz", chain)
    code, _, err = _run([thin_img, "--sigma", "1", "--domain", "tet", "--no-cache"], capsys)
    assert code == 2 and "too thin" in err and str(thin_img) in err
    # a 2D image
    flat = _write(tmp_path / "flat.nii.gz", np.ones((8, 8), np.float32))
    code, _, err = _run([flat, "--sigma", "1", "--domain", "tet"], capsys)
    assert code == 2 and "3D" in err
    assert _files(tmp_path) == ["empty.nii.gz", "flat.nii.gz", "img.nii.gz", "thin.nii.gz"]


def test_interrupted_forced_rerun_keeps_the_previous_image_and_mesh(volume, tmp_path, capsys, monkeypatch):
    """Issue 12 item 7: --save-mesh writes two outputs, both or neither.  A forced rerun
    interrupted while writing the NIfTI must leave the previous pair as it was (it used to
    leave the new mesh beside the old image)."""

    path, mask, _, _ = volume
    out, mesh = tmp_path / "smooth.nii.gz", tmp_path / "mesh.vtu"
    argv = [path, "--mask", mask, "--domain", "tet", "--save-mesh", mesh, "-o", out]
    code, _, err = _run(argv + ["--sigma", "2"], capsys)
    assert code == 0, err
    before = {p.name: p.read_bytes() for p in (out, mesh)}

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    import hksmooth.io  # the CLI imports its writers from there when it runs

    monkeypatch.setattr(hksmooth.io, "save_nifti", interrupted)
    code, _, err = _run(argv + ["--sigma", "4", "--force"], capsys)
    assert code == 130 and "no output written" in err
    assert {p.name: p.read_bytes() for p in (out, mesh)} == before
    assert not [name for name in _files(tmp_path) if name.startswith(".")]
