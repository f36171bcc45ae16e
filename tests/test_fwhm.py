"""Smoothness estimation (``estimate_fwhm``, ``hksmooth fwhm``) and smoothing to a target (``to_fwhm``).

References are independent of the estimator: white noise smoothed by
``scipy.ndimage.gaussian_filter`` with a known FWHM per axis, and the exact
correlation of lattice-heat-kernel noise (modified Bessel functions).
"""

from __future__ import annotations

import json
import math

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage, special

import hksmooth
from hksmooth.errors import InputDataError
from hksmooth.io import load_nifti, save_surface, save_vertex_data
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import run_cli
from conftest import _rectangle_mesh

SEED = 20261215
FWHM_PER_SD = 2.0 * math.sqrt(2.0 * math.log(2.0))


def gaussian_noise(shape, fwhm_mm, spacing, seed=SEED, volumes=None):
    """White noise smoothed by ``gaussian_filter`` (periodic, so stationary) to ``fwhm_mm`` per axis."""
    rng = np.random.default_rng(seed)
    sd_vox = np.asarray(fwhm_mm, float) / FWHM_PER_SD / np.asarray(spacing, float)
    if volumes is None:
        return ndimage.gaussian_filter(rng.standard_normal(shape), sd_vox, mode="wrap")
    return np.stack([ndimage.gaussian_filter(rng.standard_normal(shape), sd_vox, mode="wrap")
                     for _ in range(volumes)], axis=-1)


def nifti(data, spacing):
    return nib.Nifti1Image(np.asarray(data, np.float32), np.diag(list(spacing) + [1.0]))


def box_mask(shape, margin):
    m = np.zeros(shape, bool)
    m[tuple(slice(margin, n - margin) for n in shape)] = True
    return m


# ------------------------------------------------------------- estimation
def test_estimate_recovers_a_known_anisotropic_fwhm_per_axis():
    """3D, one volume, anisotropic voxels (2, 2, 3) mm and a different FWHM on every axis.

    The sampling error of the pooled estimate on this box (about 2500
    resels) was 1-5 % over six seeds, so 10 % (the task's bound) holds with
    margin, while swapping two axes (6 vs 8 mm: 33 %) or ignoring the voxel
    size (a factor 2-3) fails.
    """
    spacing, fwhm = (2.0, 2.0, 3.0), np.array([6.0, 8.0, 9.0])
    shape = (40, 40, 32)
    img = nifti(gaussian_noise(shape, fwhm, spacing), spacing)
    mask = box_mask(shape, 4)
    sm = hksmooth.estimate_fwhm(img, mask=mask)
    np.testing.assert_allclose(sm.fwhm, fwhm, rtol=0.10)
    assert sm.fwhm_mean == pytest.approx(float(np.exp(np.mean(np.log(sm.fwhm)))))
    assert sm.n_points == int(mask.sum())
    assert math.isnan(sm.nominal_fwhm)
    # the estimate does not depend on the data's scale or offset (the mask's mean is removed)
    again = hksmooth.estimate_fwhm(nifti(1e3 * np.asanyarray(img.dataobj) + 50.0, spacing), mask=mask)
    np.testing.assert_allclose(again.fwhm, sm.fwhm, rtol=1e-4)


def test_estimate_of_a_series_pools_volumes_and_detrends():
    """4D: each voxel's mean (or line) over time is removed and 6 volumes are pooled.

    A voxel-wise linear drift with a smooth spatial pattern (FWHM 40 mm, far
    smoother than the noise) is invisible after ``detrend='linear'`` but
    inflates the ``'mean'`` estimate, which keeps it.
    """
    spacing, fwhm = (2.0, 2.0, 3.0), np.array([6.0, 8.0, 9.0])
    shape = (28, 28, 20)
    noise = gaussian_noise(shape, fwhm, spacing, volumes=6)
    mask = box_mask(shape, 3)
    sm = hksmooth.estimate_fwhm(nifti(noise + 100.0, spacing), mask=mask)
    np.testing.assert_allclose(sm.fwhm, fwhm, rtol=0.10)
    drift = gaussian_noise(shape, (40.0, 40.0, 40.0), spacing, seed=SEED + 1)
    drift *= 3.0 * noise.std() / drift.std()
    trended = noise + drift[..., None] * np.linspace(-1.0, 1.0, 6)
    lin = hksmooth.estimate_fwhm(nifti(trended, spacing), mask=mask, detrend="linear")
    np.testing.assert_allclose(lin.fwhm, fwhm, rtol=0.10)
    mean = hksmooth.estimate_fwhm(nifti(trended, spacing), mask=mask, detrend="mean")
    assert np.all(mean.fwhm > 1.3 * fwhm)
    with pytest.raises(InputDataError, match="at least 3"):
        hksmooth.estimate_fwhm(nifti(noise[..., :2], spacing), mask=mask, detrend="linear")


def test_estimate_on_heat_kernel_noise_is_close_to_the_nominal_fwhm():
    """Exactly heat-kernel smoothed white noise in a 40^3 box (Neumann), interior 24^3, 8 fields.

    The lattice kernel's exact neighbour correlation is
    ``rho = I_1(4 sigma) / I_0(4 sigma)`` (unit voxels), so the estimator's
    expected value is ``sqrt(4 ln 2 / (-2 ln rho))`` = 5.64 here: 2.2 %
    below the continuum's ``4 sqrt(sigma ln 2)`` = 5.77 (the O(h^2 / sigma)
    discretisation bias).  The sampling error of the pooled estimate (about
    600 resels) is near 3 %: 7.5 % of the lattice value, 10 % of the nominal.
    """
    n, sigma = 40, 3.0
    d = hksmooth.Domain.from_mask(np.ones((n, n, n), bool))
    ij = np.argwhere(d.grid.mask)
    interior = np.all((ij >= 8) & (ij < n - 8), axis=1)
    noise = np.random.default_rng(SEED).standard_normal((d.n_points, 8))
    fields = hksmooth.heat_kernel_smooth(noise, d, sigma, method="exact")
    sm = hksmooth.estimate_smoothness(d, fields, where=interior)
    rho = special.ive(1, 4 * sigma) / special.ive(0, 4 * sigma)
    lattice = math.sqrt(4 * math.log(2) / (-2 * math.log(rho)))
    np.testing.assert_allclose(sm.fwhm, lattice, rtol=0.075)
    np.testing.assert_allclose(sm.fwhm, hksmooth.sigma_to_fwhm(sigma), rtol=0.10)
    assert sm.n_points == int(interior.sum())


def test_smoothness_residuals():
    rng = np.random.default_rng(SEED)
    v = rng.standard_normal((50, 5)) + np.arange(5) * 2.0 + 7.0
    r = hksmooth.smoothness_residuals(v)
    np.testing.assert_allclose(r.mean(axis=1), 0.0, atol=1e-12)
    lin = hksmooth.smoothness_residuals(v, detrend="linear")
    t = np.arange(5) - 2.0
    np.testing.assert_allclose(lin @ t, 0.0, atol=1e-10)  # orthogonal to the trend in every row
    one = hksmooth.smoothness_residuals(v[:, 0], point_masses=np.arange(1.0, 51.0))
    assert one.shape == (50, 1) and float(np.arange(1.0, 51.0) @ one[:, 0]) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(InputDataError, match="detrend"):
        hksmooth.smoothness_residuals(v, detrend="quadratic")
    with pytest.raises(InputDataError, match="NaN"):
        hksmooth.smoothness_residuals(np.full((4, 3), np.nan))


# -------------------------------------------------------------- to_fwhm
def test_to_fwhm_lands_within_5_percent_and_is_one_smoothing_at_the_total_sigma():
    """Noise of FWHM about 4 mm smoothed to 9 mm inside a box mask (anisotropic voxels).

    The output's re-estimated FWHM is within 5 % of the target, the report
    says so, and by the semigroup the stepped result equals one exact
    smoothing at the reported total sigma (to the steps' error bound and
    float32 output).
    """
    spacing, shape = (2.0, 2.0, 2.5), (36, 36, 30)
    data = gaussian_noise(shape, (4.0, 4.0, 4.0), spacing) + 10.0
    img = nifti(data, spacing)
    mask = box_mask(shape, 2)
    target = 9.0
    out = hksmooth.smooth_image(img, mask=mask, to_fwhm=target)
    rep = out.hksmooth_report
    assert 1 <= rep.to_fwhm_steps <= hksmooth.image.TO_FWHM_MAX_STEPS
    assert rep.to_fwhm == target and rep.method == "exact"
    assert abs(rep.fwhm_estimate - target) <= 0.05 * target
    measured = hksmooth.estimate_fwhm(out, mask=mask).fwhm_mean
    assert abs(measured - target) <= 0.05 * target
    assert measured == pytest.approx(rep.fwhm_estimate, rel=1e-4)  # float32 output vs float64 internally
    start = hksmooth.estimate_fwhm(img, mask=mask).fwhm_mean
    assert start < 0.6 * target  # the data really were smoothed a lot
    once = hksmooth.smooth_image(img, mask=mask, sigma=rep.sigma, method="exact", tol=1e-8)
    a, b = np.asarray(out.dataobj)[mask], np.asarray(once.dataobj)[mask]
    assert np.linalg.norm(a - b) <= (rep.error_estimate + 1e-6) * np.linalg.norm(b)
    # outside the mask the data are the input's
    np.testing.assert_array_equal(np.asarray(out.dataobj)[~mask], np.asarray(img.dataobj)[~mask])
    descrip = out.header["descrip"].tobytes().decode()
    assert f"to_fwhm=9 est={rep.fwhm_estimate:.4g} steps={rep.to_fwhm_steps}" in descrip


def test_to_fwhm_refuses_smooth_data_and_bad_combinations():
    spacing, shape = (2.0, 2.0, 2.0), (24, 24, 24)
    img = nifti(gaussian_noise(shape, (8.0, 8.0, 8.0), spacing), spacing)
    mask = box_mask(shape, 2)
    with pytest.raises(InputDataError, match="already smoother"):
        hksmooth.smooth_image(img, mask=mask, to_fwhm=5.0)
    est = hksmooth.estimate_fwhm(img, mask=mask).fwhm_mean
    with pytest.raises(InputDataError, match="within 5%"):
        hksmooth.smooth_image(img, mask=mask, to_fwhm=1.02 * est)
    with pytest.raises(InputDataError, match="one bandwidth"):
        hksmooth.smooth_image(img, mask=mask, to_fwhm=12.0, sigma=1.0)
    with pytest.raises(InputDataError, match="exact"):
        hksmooth.smooth_image(img, mask=mask, to_fwhm=12.0, method="spectral")
    with pytest.raises(InputDataError, match="domain='voxel'"):
        hksmooth.smooth_image(img, mask=mask, to_fwhm=12.0, domain="tet")


def test_to_fwhm_overshoot_and_too_few_steps_are_errors(monkeypatch):
    """A step that jumps more than 5 % past the target, and a target not reached within the step
    limit, raise ConvergenceError (forced here with a damping above 1 and a one-step limit)."""
    import hksmooth.image as image_module
    from hksmooth.errors import ConvergenceError

    spacing, shape = (2.0, 2.0, 2.0), (24, 24, 24)
    img = nifti(gaussian_noise(shape, (4.0, 4.0, 4.0), spacing), spacing)
    mask = box_mask(shape, 2)
    monkeypatch.setattr(image_module, "TO_FWHM_DAMPING", 2.0)
    with pytest.raises(ConvergenceError, match="jumped past the target"):
        hksmooth.smooth_image(img, mask=mask, to_fwhm=8.0)
    monkeypatch.setattr(image_module, "TO_FWHM_DAMPING", 0.3)
    monkeypatch.setattr(image_module, "TO_FWHM_MAX_STEPS", 1)
    with pytest.raises(ConvergenceError, match="reached only"):
        hksmooth.smooth_image(img, mask=mask, to_fwhm=8.0)


# ------------------------------------------------------------------ CLI
@pytest.fixture
def noisy_image(tmp_path):
    spacing, shape = (2.0, 2.0, 3.0), (30, 30, 20)
    data = gaussian_noise(shape, (6.0, 8.0, 9.0), spacing, volumes=3)
    img = nifti(data, spacing)
    path = tmp_path / "res.nii.gz"
    img.to_filename(str(path))
    mask = box_mask(shape, 3)
    mpath = tmp_path / "mask.nii.gz"
    nib.Nifti1Image(mask.astype(np.uint8), img.affine).to_filename(str(mpath))
    return path, mpath, img, mask


def test_cli_fwhm_prints_and_writes_json(noisy_image, capsys):
    path, mpath, img, mask = noisy_image
    lib = hksmooth.estimate_fwhm(load_nifti(path)[0], mask=mask)
    code, out, err = run_cli(["fwhm", path, "--mask", mpath], capsys)
    assert code == 0, err
    assert f"i {lib.fwhm[0]:.4g}  j {lib.fwhm[1]:.4g}  k {lib.fwhm[2]:.4g}" in out
    assert f"geometric mean (mm): {lib.fwhm_mean:.4g}" in out and f"voxels: {int(mask.sum())}" in out
    code, out, err = run_cli(["fwhm", path, "--mask", mpath, "--json", "s.json"], capsys)
    assert code == 0 and out.strip() == "s.json", err
    res = json.loads(open("s.json").read())
    np.testing.assert_allclose(res["fwhm"], lib.fwhm, rtol=1e-12)
    assert res["n_voxels"] == int(mask.sum()) and res["n_fields"] == 3 and res["axes"] == ["i", "j", "k"]
    before = open("s.json").read()
    code, _, err = run_cli(["fwhm", path, "--mask", mpath, "--detrend", "linear", "--json", "s.json"], capsys)
    assert code == 2 and "already exists" in err and open("s.json").read() == before
    code, _, err = run_cli(["fwhm", path, "--mask", mpath, "--detrend", "linear", "--json", "s.json", "--force"],
                           capsys)
    assert code == 0 and json.loads(open("s.json").read())["detrend"] == "linear"
    code, _, err = run_cli(["fwhm", path, "--json", "s.txt"], capsys)
    assert code == 2 and ".json" in err
    code, _, err = run_cli(["fwhm", path, "--mask", mpath, "--data", "x.npy"], capsys)
    assert code == 2 and "surface" in err


def test_cli_fwhm_warns_below_the_voxel_size(tmp_path, capsys):
    """Raw white noise (2 mm voxels): the estimate (well below 2 mm) comes with a warning that the grid
    does not resolve it, and the JSON says so per axis; white noise smoothed to FWHM 6 mm does not."""
    rng = np.random.default_rng(SEED)
    shape, spacing = (24, 24, 24), (2.0, 2.0, 2.0)
    raw = rng.standard_normal(shape + (2,)).astype(np.float32)
    nifti(raw, spacing).to_filename(str(tmp_path / "raw.nii.gz"))
    nifti(gaussian_noise(shape, (6.0,) * 3, spacing, volumes=2), spacing).to_filename(str(tmp_path / "sm.nii.gz"))
    code, out, err = run_cli(["fwhm", tmp_path / "raw.nii.gz", "--json", "raw.json"], capsys)
    assert code == 0, err
    assert "below the voxel size" in err and "not resolved" in err
    res = json.loads(open("raw.json").read())
    assert res["resolved"] == [False] * 3 and max(res["fwhm"]) < 2.0
    code, out, err = run_cli(["fwhm", tmp_path / "sm.nii.gz", "--json", "sm.json"], capsys)
    assert code == 0 and "below the voxel size" not in err, err
    assert json.loads(open("sm.json").read())["resolved"] == [True] * 3
    sm = hksmooth.estimate_fwhm(nifti(raw, spacing))
    np.testing.assert_allclose(sm.spacing, spacing, rtol=1e-12)
    assert not sm.resolved.any()


def test_cli_fwhm_on_a_surface(tmp_path, capsys):
    """A flat 30 x 30 mesh (edge 0.5) with 16 fields of heat-kernel smoothed white noise (sigma 1).

    The isotropic estimate is within 12 % of ``4 sqrt(sigma ln 2)`` (its
    sampling error over seeds was 3-8 %; mesh edges of two lengths).
    """
    v, f = _rectangle_mesh(30.0, 30.0, 60, 60)
    d = hksmooth.Domain.from_mesh(v, f)
    e = np.random.default_rng(SEED).standard_normal((d.n_points, 16)) / np.sqrt(d.point_masses)[:, None]
    u = hksmooth.heat_kernel_smooth(e, d, 1.0, method="exact")
    mesh = save_surface(tmp_path / "flat.vtk", v, f)
    data = save_vertex_data(tmp_path / "noise.npy", u)
    code, out, err = run_cli(["fwhm", mesh, "--data", data, "--json", "surf.json"], capsys)
    assert code == 0, err
    res = json.loads(open("surf.json").read())
    assert res["kind"] == "surface" and res["n_vertices"] == len(v) and res["n_fields"] == 16
    assert res["fwhm_mean"] == pytest.approx(hksmooth.sigma_to_fwhm(1.0), rel=0.12)
    lib = hksmooth.estimate_smoothness(d, u)
    assert res["fwhm_mean"] == pytest.approx(lib.fwhm_mean, rel=1e-6)
    code, out, err = run_cli(["fwhm", mesh, "--data", data], capsys)
    assert code == 0 and f"isotropic): {lib.fwhm_mean:.4g}" in out


def test_cli_to_fwhm(noisy_image, capsys, monkeypatch):
    path, mpath, img, mask = noisy_image
    start = hksmooth.estimate_fwhm(img, mask=mask).fwhm_mean
    target = round(1.6 * start, 1)
    code, out, err = run_cli([path, "--mask", mpath, "--to-fwhm", target, "-v"], capsys)
    assert code == 0, err
    assert out.strip() == f"res_hksmooth-tofwhm{target:g}.nii.gz"
    assert "to_fwhm step 1" in err and "smoothed to FWHM" in err
    assert "nan" not in err.lower()  # the estimates assume no bandwidth: no "(nominal nan)"
    res = load_nifti(out.strip())[0]
    assert abs(hksmooth.estimate_fwhm(res, mask=mask).fwhm_mean - target) <= 0.05 * target
    code, _, err = run_cli([path, "--mask", mpath, "--to-fwhm", 3.0], capsys)
    assert code == 2 and "already smoother" in err
    code, _, err = run_cli([path, "--mask", mpath, "--to-fwhm", 20, "--sigma", 1], capsys)
    assert code == 2 and "not allowed with" in err
    import hksmooth.image as image_module

    monkeypatch.setattr(image_module, "TO_FWHM_DAMPING", 2.0)  # an overshoot is the data's problem: exit 2
    code, _, err = run_cli([path, "--mask", mpath, "--to-fwhm", 20, "-o", "over.nii.gz"], capsys)
    assert code == 2 and "jumped past the target" in err and not (path.parent / "over.nii.gz").exists()
