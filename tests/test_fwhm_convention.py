"""``--fwhm F`` is the effective FWHM: the lattice calibration of the diffusion time (issue 22).

References, independent of the calibration code:

* the actual operator: the heat kernel at ``2 sigma`` of a unit impulse in a
  box (``heat_kernel_smooth``, exact method) gives the lag-1 correlation of
  smoothed white noise, ``K_{2 sigma}(e_a) / K_{2 sigma}(0)`` (semigroup);
* the closed form of the separable lattice, ``I_1(4 t) / I_0(4 t)``, against the
  Fourier integrals of the general path;
* white noise smoothed by ``smooth_image`` and measured by AFNI's classic
  formula ``rho = 1 - Var(r_p - r_q) / (2 Var r)`` written here in numpy (not
  hksmooth's pooled estimator), and ``nilearn.image.smooth_img``;
* the continuum law ``sigma = F^2 / (16 ln 2)`` as the spacing shrinks (rate
  by a fitted slope).
"""

from __future__ import annotations

import json
import math
import re

import nibabel as nib
import numpy as np
import pytest
from scipy import special

import hksmooth
from hksmooth.bandwidth import domain_bandwidth
from hksmooth.errors import InputDataError
from hksmooth.fem import lattice
from hksmooth.fem.stencil import voxel_stencil
from hksmooth.io import load_nifti
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import run_cli
from fwhmhelpers import classic_fwhm

SEED = 20260722
LN2 = math.log(2.0)


def nifti(data, spacing):
    return nib.Nifti1Image(np.asarray(data, np.float32), np.diag(list(spacing) + [1.0]))


def impulse_correlation(dom, sigma):
    """``K_{2 sigma}(e_a) / K_{2 sigma}(0)`` per axis of the domain's own operator, at the box's centre."""
    shape = dom.grid.shape
    centre = tuple(n // 2 for n in shape)
    delta = np.zeros(shape)
    delta[centre] = 1.0
    k = hksmooth.heat_kernel_smooth(dom.from_volume(delta), dom, 2.0 * sigma, method="exact", tol=1e-12)
    vol = np.zeros(shape)
    vol[dom.grid.mask] = k
    out = []
    for a in range(len(shape)):
        nb = list(centre)
        nb[a] += 1
        out.append(vol[tuple(nb)] / vol[centre])
    return np.array(out), vol


# ------------------------------------------------------------ the lattice kernel
@pytest.mark.parametrize("spacing", [(2.0, 2.0, 3.0), (1.0, 1.5)])
def test_fourier_integrals_equal_the_bessel_closed_form(spacing, monkeypatch):
    """The general (non-separable) path on a face stencil reproduces ``I_1(4t) / I_0(4t)``, from t = 0.002 to 2500."""
    conn = 6 if len(spacing) == 3 else 4
    st = voxel_stencil(spacing, conn)
    h = np.asarray(spacing)
    for sigma in (0.01, 0.3, 2.0, 9.0, 60.0, 1e4):
        t = 2.0 * sigma / h**2  # T = 2 sigma, face weight 1 / h^2: z = 2 T w = 4 sigma / h^2
        closed = 1.0 - special.ive(1, 2 * t) / special.ive(0, 2 * t)
        np.testing.assert_allclose(lattice.noise_correlation(st, sigma), closed, rtol=1e-9)
        monkeypatch.setattr(lattice, "_separable", lambda stencil: False)
        np.testing.assert_allclose(lattice.noise_correlation(st, sigma), closed, rtol=1e-9)
        monkeypatch.undo()


@pytest.mark.parametrize("connectivity", [6, 18, 26])
def test_lattice_correlation_is_the_operators_own(connectivity):
    """The calibration's model is the code's operator: the impulse response at ``2 sigma`` in a box
    (Neumann, far from the faces) has the predicted neighbour correlation along every axis, and it is
    the Gaussian's ``exp(-2 ln 2 h^2 / F^2)`` for the calibrated bandwidth (2 x 2 x 3 mm, FWHM 6)."""
    spacing = (2.0, 2.0, 3.0)
    box = hksmooth.Domain.from_mask(np.ones((31, 31, 25), bool), spacing=spacing, connectivity=connectivity)
    dom, bw = domain_bandwidth(box, fwhm=6.0)
    assert bw.conductivity is not None and bw.convention == "effective"
    rho, kernel = impulse_correlation(dom, bw.sigma)
    np.testing.assert_allclose(rho, np.exp(-2 * LN2 * np.array(spacing) ** 2 / 36.0), rtol=1e-8)
    np.testing.assert_allclose(bw.fwhm_effective, 6.0, rtol=1e-10)
    assert kernel.min() >= -1e-12 * kernel.max()  # positive weights, diagonal mass: a non-negative kernel
    # the continuum law on the same grid smooths less than asked: the lattice kernel is more peaked
    dom_c, bw_c = domain_bandwidth(box, fwhm=6.0, convention="continuum")
    rho_c, _ = impulse_correlation(dom_c, bw_c.sigma)
    fwhm_c = np.array(spacing) * np.sqrt(-2 * LN2 / np.log(rho_c))
    np.testing.assert_allclose(fwhm_c, bw_c.fwhm_effective, rtol=1e-8)
    assert np.all(fwhm_c < 0.93 * 6.0)


def test_calibration_converges_to_the_continuum_law():
    """``sigma_cal / sigma_cont - 1`` falls like ``(h / F)^2`` (fitted slope 2) for every stencil, and it
    is below 1e-4 at 200 voxels per FWHM."""
    f = 6.0
    spacings = np.array([1.5, 0.75, 0.375, 0.1875])
    cont = hksmooth.fwhm_to_sigma(f)
    for conn in (6, 18, 26, 4, 8):
        excess = np.array([hksmooth.fwhm_to_sigma(f, spacing=h, connectivity=conn) / cont - 1 for h in spacings])
        assert np.all(excess > 0)
        slope = np.polyfit(np.log(spacings), np.log(excess), 1)[0]
        assert slope == pytest.approx(2.0, abs=0.1), conn
        assert hksmooth.fwhm_to_sigma(f, spacing=0.03, connectivity=conn) / cont - 1 < 1e-4


def test_per_axis_calibration_on_anisotropic_voxels():
    """2 x 2 x 3 mm: FWHM 6 on every axis needs more diffusion along the 3 mm axis (a conductivity);
    the per-axis times are independent 1D problems for 6 neighbours (the 2 mm axes equal the isotropic
    2 mm calibration) and a joint root for 18 and 26; every weight stays positive."""
    iso = hksmooth.fwhm_to_sigma(6.0, spacing=2.0)
    for conn in (6, 18, 26):
        s = hksmooth.fwhm_to_sigma(6.0, spacing=(2.0, 2.0, 3.0), connectivity=conn)
        assert s[2] > 1.1 * s[0] and s[0] == pytest.approx(s[1], rel=1e-12)
        if conn == 6:
            assert s[0] == pytest.approx(iso, rel=1e-12)
        k = s / np.exp(np.mean(np.log(s)))
        st = voxel_stencil((2.0, 2.0, 3.0), conn, conductivity=k)
        assert np.all(st.weights > 0)
        np.testing.assert_allclose(lattice.lattice_fwhm(st, float(np.exp(np.mean(np.log(s)))), (2, 2, 3)), 6.0,
                                   rtol=1e-9)
    # a FWHM per axis (fwhm_xyz) is calibrated per axis too, and sigma_to_fwhm inverts the isotropic case
    s = hksmooth.fwhm_to_sigma((4.0, 6.0, 9.0), spacing=(2.0, 2.0, 3.0))
    assert s[0] == pytest.approx(hksmooth.fwhm_to_sigma(4.0, spacing=2.0), rel=1e-12)
    assert hksmooth.sigma_to_fwhm(iso, spacing=2.0) == pytest.approx(6.0, rel=1e-12)
    np.testing.assert_allclose(hksmooth.sigma_to_fwhm(iso, spacing=(2.0, 2.0, 3.0))[:2], 6.0, rtol=1e-12)
    with pytest.raises(InputDataError, match="one per axis"):
        hksmooth.fwhm_to_sigma((4.0, 6.0), spacing=(2.0, 2.0, 3.0))
    with pytest.raises(InputDataError, match="fwhm_convention"):
        hksmooth.fwhm_to_sigma(6.0, spacing=2.0, convention="nominal")
    # without a grid, and with the continuum convention: the continuum law
    assert hksmooth.fwhm_to_sigma(6.0) == pytest.approx(36 / (16 * LN2), rel=1e-15)
    assert hksmooth.fwhm_to_sigma(6.0, spacing=2.0, convention="continuum") == hksmooth.fwhm_to_sigma(6.0)


# ------------------------------------------------------------ smoothed white noise
@pytest.fixture(scope="module")
def noise_box():
    """Six white-noise volumes in a 44^3 box; the interior leaves 10 voxels to every face."""
    shape = (44, 44, 44)
    rng = np.random.default_rng(SEED)
    noise = rng.standard_normal(shape + (6,)).astype(np.float32)
    inner = np.zeros(shape, bool)
    inner[10:-10, 10:-10, 10:-10] = True
    return noise, inner


@pytest.mark.parametrize("spacing,fwhm", [((2.0, 2.0, 2.0), 4.0), ((2.0, 2.0, 2.0), 6.0), ((2.0, 2.0, 2.0), 8.0),
                                          ((2.0, 2.0, 3.0), 6.0)])
def test_smoothed_white_noise_has_the_requested_fwhm(noise_box, spacing, fwhm):
    """The issue's criterion: within 3 % of the request (mean over axes) and 5 % on every axis, by hksmooth's
    estimator and by the classic formula in numpy (which agree within 5 %); the continuum convention misses.

    Six volumes in the 24^3 interior (about 1,700 resels at 8 mm): the sampling error of a per-axis
    estimate was under 1.5 % over five seeds."""
    noise, inner = noise_box
    img = nifti(noise, spacing)
    out = hksmooth.smooth_image(img, mask=np.ones(noise.shape[:3], bool), fwhm=fwhm, method="exact")
    est = hksmooth.estimate_fwhm(out, mask=inner).fwhm
    assert abs(est.mean() / fwhm - 1) < 0.03 and np.all(np.abs(est / fwhm - 1) < 0.05), est
    classic = classic_fwhm(np.asarray(out.dataobj, float), spacing, inner)
    np.testing.assert_allclose(est, classic, rtol=0.05)
    np.testing.assert_allclose(classic, fwhm, rtol=0.05)
    rep = out.hksmooth_report
    assert rep.bandwidth.fwhm == (fwhm,) * 3 and rep.bandwidth.convention == "effective"
    old = hksmooth.smooth_image(img, mask=np.ones(noise.shape[:3], bool), fwhm=fwhm, method="exact",
                                fwhm_convention="continuum")
    assert np.asarray(old.dataobj).std() > 1.05 * np.asarray(out.dataobj).std()  # smoothed less
    if fwhm <= 6.0:
        est_old = hksmooth.estimate_fwhm(old, mask=inner).fwhm
        assert est_old.max() < 0.95 * fwhm  # the mapping before the calibration: 9-20 % short


def test_interior_kernel_is_close_to_nilearn():
    """Relative L2 of the interior kernel against ``nilearn.image.smooth_img`` (a sampled Gaussian) on
    2 mm voxels: <= 0.12 at FWHM 6 and <= 0.065 at 8 (measured 0.099 and 0.050); the continuum mapping
    was 0.17 and 0.08."""
    nilearn_image = pytest.importorskip("nilearn.image")
    n = 33
    delta = np.zeros((n, n, n))
    delta[n // 2, n // 2, n // 2] = 1.0
    img = nifti(delta, (2.0, 2.0, 2.0))
    full = np.ones(delta.shape, bool)
    for fwhm, bound, old_bound in ((6.0, 0.12, 0.15), (8.0, 0.065, 0.075)):
        ref = np.asarray(nilearn_image.smooth_img(img, fwhm).dataobj, float)
        ours = np.asarray(hksmooth.smooth_image(img, mask=full, fwhm=fwhm, method="exact", tol=1e-10).dataobj, float)
        cont = np.asarray(hksmooth.smooth_image(img, mask=full, fwhm=fwhm, method="exact", tol=1e-10,
                                                fwhm_convention="continuum").dataobj, float)
        assert ours.min() >= -1e-7 * ours.max()
        assert np.linalg.norm(ours - ref) <= bound * np.linalg.norm(ref)
        assert np.linalg.norm(cont - ref) > old_bound * np.linalg.norm(ref)


# ------------------------------------------------------------ records and the command line
def test_outputs_record_the_request_the_convention_and_the_sigma_per_axis():
    rng = np.random.default_rng(SEED)
    data = rng.standard_normal((12, 11, 10)).astype(np.float32) + 3.0
    out = hksmooth.smooth_image(nifti(data, (2.0, 2.0, 2.0)), fwhm=6.0, method="exact")
    # descrip: the request and its convention always, the sigma to as many digits as 80 bytes leave, the run's
    # bc / method / mass whole
    descrip = out.header["descrip"].tobytes().decode().rstrip("\x00")
    assert re.search(r" fwhm=6 (effective|eff) (sigma=3\.84\d* )?bc=neumann method=exact mass=lumped", descrip), descrip
    assert "sigma=3.84" in descrip  # on isotropic voxels one sigma fits
    assert len(descrip) <= 79
    assert "fwhm=6 effective sigma=3.844" in out.hksmooth_report.bandwidth.describe()
    prov = out.hksmooth_report.provenance()
    assert prov["fwhm_requested"] == [6.0] * 3 and prov["fwhm_convention"] == "effective"
    np.testing.assert_allclose(prov["sigma_xyz"], hksmooth.fwhm_to_sigma(6.0, spacing=2.0), rtol=1e-12)
    json.dumps(prov)  # plain values
    aniso = hksmooth.smooth_image(nifti(data, (2.0, 2.0, 3.0)), fwhm=6.0, method="exact")
    prov = aniso.hksmooth_report.provenance()
    np.testing.assert_allclose(prov["sigma_xyz"], hksmooth.fwhm_to_sigma(6.0, spacing=(2, 2, 3)), rtol=1e-12)
    assert aniso.hksmooth_domain.conductivity is not None
    assert "fwhm=6 " in aniso.header["descrip"].tobytes().decode()
    cont = hksmooth.smooth_image(nifti(data, (2.0, 2.0, 3.0)), fwhm=6.0, method="exact", fwhm_convention="continuum")
    assert cont.hksmooth_domain.conductivity is None
    assert cont.hksmooth_report.sigma == pytest.approx(hksmooth.fwhm_to_sigma(6.0), rel=1e-14)
    assert re.search(r" fwhm=6 (continuum|cont) (sigma=3\.2\d* )?bc=", cont.header["descrip"].tobytes().decode())
    sig = hksmooth.smooth_image(nifti(data, (2.0, 2.0, 2.0)), sigma=3.0, method="exact").hksmooth_report
    assert sig.bandwidth.fwhm is None and sig.provenance()["fwhm_effective"][0] < hksmooth.sigma_to_fwhm(3.0)
    with pytest.raises(InputDataError, match="fwhm_convention"):
        hksmooth.smooth_image(nifti(data, (2.0, 2.0, 2.0)), fwhm=6.0, fwhm_convention="Continuum")


def test_cli_fwhm_convention(tmp_path, capsys):
    rng = np.random.default_rng(SEED)
    path = tmp_path / "img.nii.gz"
    nifti(rng.standard_normal((12, 11, 10)) + 3.0, (2.0, 2.0, 2.0)).to_filename(str(path))
    code, out, err = run_cli([path, "--fwhm", 6, "-o", "eff.nii.gz"], capsys)
    assert code == 0, err
    img = load_nifti("eff.nii.gz")[0]
    assert re.search(rb"^hksmooth \S+ fwhm=6 (effective|eff) ", img.header["descrip"].tobytes())
    code, out, err = run_cli([path, "--fwhm", 6, "--fwhm-convention", "continuum", "-o", "c.nii.gz"], capsys)
    assert code == 0, err
    code, out, err = run_cli([path, "--sigma", hksmooth.fwhm_to_sigma(6.0), "-o", "s.nii.gz"], capsys)
    assert code == 0, err
    a, b = (np.asarray(load_nifti(p)[0].dataobj) for p in ("c.nii.gz", "s.nii.gz"))
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    code, _, err = run_cli([path, "--fwhm", 6, "--fwhm-convention", "nominal"], capsys)
    assert code == 2 and "--fwhm-convention" in err


def test_meshes_record_the_continuum_law():
    """A surface has no lattice calibration: ``fwhm`` maps by the continuum law, and the record says so."""
    from conftest import _rectangle_mesh

    v, f = _rectangle_mesh(20.0, 20.0, 20, 20)
    d = hksmooth.Domain.from_mesh(v, f)
    x = np.random.default_rng(SEED).standard_normal(d.n_points)
    out, info = hksmooth.smooth_surface(x, d, fwhm=6.0, return_info=True, method="exact")
    bw = info.bandwidth
    assert bw.convention == "continuum" and bw.fwhm == (6.0,) and bw.fwhm_effective is None
    assert bw.sigma == pytest.approx(hksmooth.fwhm_to_sigma(6.0), rel=1e-15)
    np.testing.assert_allclose(out, hksmooth.smooth_surface(x, d, hksmooth.fwhm_to_sigma(6.0), method="exact"))
    with pytest.raises(InputDataError, match="voxel domain"):
        d.bandwidth(fwhm=(6.0, 8.0))
