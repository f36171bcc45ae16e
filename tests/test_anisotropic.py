"""Anisotropic smoothing: a diagonal conductivity in the voxel stencil (``fwhm_xyz=``, ``--fwhm-xyz``).

``du/dt = div(D grad u)``, ``D = diag(k)``: in flat space a Gaussian of
per-axis variance ``2 k_a sigma``.  References: the exact lattice kernel
(products of modified Bessel functions, mirrored at the box faces), the
second moments of any consistent stencil, ``scipy.ndimage.gaussian_filter``
with per-axis sigma (tolerance from the stencil's second-order error), a
dense matrix exponential, and ``--fwhm 6``.
"""

from __future__ import annotations

import math

import nibabel as nib
import numpy as np
import pytest
import scipy.linalg as sla
from scipy import ndimage, special

import hksmooth
from hksmooth.errors import DomainError, InputDataError
from hksmooth.bandwidth import resolve_fwhm_xyz
from hksmooth.io import load_nifti
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import run_cli

SEED = 20261215


def nifti(data, spacing):
    return nib.Nifti1Image(np.asarray(data, np.float32), np.diag(list(spacing) + [1.0]))


def test_resolve_fwhm_xyz_parametrisation():
    sigma, k = resolve_fwhm_xyz((6.0, 6.0, 8.0), 3)
    per_axis = hksmooth.fwhm_to_sigma(np.array([6.0, 6.0, 8.0]))
    np.testing.assert_allclose(np.array(k) * sigma, per_axis, rtol=1e-14)
    assert math.prod(k) == pytest.approx(1.0, rel=1e-14)
    assert hksmooth.sigma_to_fwhm(sigma) == pytest.approx((6 * 6 * 8) ** (1 / 3), rel=1e-14)
    s6, k6 = resolve_fwhm_xyz((6.0, 6.0, 6.0), 3)
    assert s6 == pytest.approx(hksmooth.fwhm_to_sigma(6.0), rel=1e-14)
    np.testing.assert_allclose(k6, 1.0, rtol=1e-14)
    with pytest.raises(InputDataError, match="3D"):
        resolve_fwhm_xyz((6.0, 8.0), 3)
    with pytest.raises(InputDataError, match="positive"):
        resolve_fwhm_xyz((6.0, -1.0, 8.0), 3)


@pytest.mark.parametrize("connectivity", [6, 18, 26])
def test_heat_kernel_second_moments_are_2_k_sigma(connectivity):
    """The discrete heat kernel of a delta has per-axis variance ``2 k_a sigma`` and no cross moments.

    This is exact on the infinite lattice for a stencil that satisfies the
    consistency condition ``sum_o w_o o_a o_b h_a h_b = 2 k_a delta_ab``; in
    a 41^3 box the kernel (sd <= 5.2 voxels) leaks nothing measurable to
    the faces, and the Chebyshev error is 1e-10.  Scaling each weight of the
    isotropic stencil by ``sum_a k_a o_a^2 / |o|^2`` (a tempting guess,
    exact for 6 neighbours) breaks it for 18 and 26: an edge offset along
    axes ``a, b`` then carries ``(k_a + k_b) / 2`` into the second moment of
    axis ``a``.
    """
    n, spacing, k, sigma = 41, (1.0, 1.5, 2.0), (0.6, 1.0, 1.8), 3.0
    d = hksmooth.Domain.from_mask(np.ones((n,) * 3, bool), spacing=spacing, connectivity=connectivity,
                                  conductivity=k)
    assert np.all(d.stencil.weights > 0)  # maximum principle
    centre = (n // 2,) * 3
    delta = np.zeros((n,) * 3)
    delta[centre] = 1.0 / d.voxel_volume
    u = hksmooth.heat_kernel_smooth(delta[d.grid.mask], d, sigma, method="exact", tol=1e-10)
    w = u * d.voxel_volume
    x = d.points - d.points[np.ravel_multi_index(centre, (n,) * 3)]
    assert w.sum() == pytest.approx(1.0, abs=1e-8)
    np.testing.assert_allclose((w[:, None] * x**2).sum(axis=0), 2 * np.array(k) * sigma, rtol=1e-6)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        assert abs(float(w @ (x[:, a] * x[:, b]))) < 1e-8


def lattice_heat(volume, s_per_axis):
    """The 6-neighbour lattice heat kernel, axis by axis (``exp(-2 s) I_n(2 s)``), mirrored at the faces.

    Mirroring (``mode='reflect'``, half-sample symmetric) makes the infinite-
    lattice solution satisfy the Neumann ghost condition of the voxel graph,
    so this is the box's Neumann heat kernel exactly (kernel cut at 20
    voxels, where it is below 1e-25).
    """
    out = np.asarray(volume, float)
    r = np.arange(-20, 21)
    for axis, s in enumerate(s_per_axis):
        out = ndimage.convolve1d(out, special.ive(r, 2 * s), axis=axis, mode="reflect")
    return out


def test_fwhm_xyz_is_the_exact_lattice_kernel_of_d_grad():
    """6-connectivity, anisotropic voxels and FWHM: ``smooth_image(fwhm_xyz=...)`` equals the Bessel
    product of per-axis lattice time ``s_a = sigma_a / h_a^2`` to the Chebyshev tolerance and float32."""
    spacing, fwhm = (1.5, 1.5, 2.0), (4.0, 7.0, 6.0)
    shape = (32, 30, 28)
    data = np.random.default_rng(SEED).standard_normal(shape)
    out = hksmooth.smooth_image(nifti(data, spacing), mask=np.ones(shape, bool), fwhm_xyz=fwhm, method="exact",
                                tol=1e-7, fwhm_convention="continuum")
    s = hksmooth.fwhm_to_sigma(np.array(fwhm)) / np.array(spacing) ** 2
    ref = lattice_heat(data.astype(np.float32), s)
    got = np.asarray(out.dataobj, float)
    assert np.linalg.norm(got - ref) <= 1e-6 * np.linalg.norm(ref)
    # the axes are not interchangeable: the same FWHMs in another order are far off
    wrong = lattice_heat(data.astype(np.float32), s[[1, 0, 2]])
    assert np.linalg.norm(got - wrong) > 0.1 * np.linalg.norm(ref)
    rep = out.hksmooth_report
    assert rep.fwhm_xyz == fwhm and "fwhm_xyz=4x7x6 continuum" in out.header["descrip"].tobytes().decode()
    assert rep.sigma == pytest.approx(resolve_fwhm_xyz(fwhm, 3)[0])
    # the effective convention (the default): the same Bessel product at the calibrated per-axis times
    eff = hksmooth.smooth_image(nifti(data, spacing), mask=np.ones(shape, bool), fwhm_xyz=fwhm, method="exact",
                                tol=1e-7)
    s_eff = hksmooth.fwhm_to_sigma(fwhm, spacing=spacing) / np.array(spacing) ** 2
    assert np.all(s_eff > 1.05 * s)  # the lattice kernel needs more diffusion than the continuum law
    got = np.asarray(eff.dataobj, float)
    ref = lattice_heat(data.astype(np.float32), s_eff)
    assert np.linalg.norm(got - ref) <= 1e-6 * np.linalg.norm(ref)


def test_fwhm_xyz_matches_gaussian_filter_to_the_stencils_second_order_error():
    """White noise in a 40 x 36 x 32 box, FWHM (6, 9, 12) mm on (1.5, 1.5, 2) mm voxels, interior only.

    With mirrored faces both smoothers are diagonal in the box's cosine
    basis (frequencies ``omega = pi j / N`` per axis): the stencil's factor
    along an axis is ``K_a = exp(-s (2 - 2 cos omega)) = exp(-s omega^2)
    exp(s omega^4 / 12 + O(omega^6))`` with ``s = sigma_a / h_a^2``, the
    Gaussian's ``G_a = exp(-s omega^2)``: the stencil's error is second order,
    ``G sum_a s_a omega_a^4 / 12`` to leading order.  For white noise the
    expected relative error ``||K f - G f|| / ||G f||`` is
    ``sqrt(sum |K - G|^2 / sum |G|^2)`` over the frequencies: 5.1 % here
    (4.4 % from the leading term alone).  Over five seeds the measured error
    was 0.98-1.2 times that (the sampling error of a few hundred resels), so
    the tolerance is 1.5 times; the FWHMs of two axes swapped are about 5
    times further off than that.
    """
    spacing, fwhm, shape = (1.5, 1.5, 2.0), (6.0, 9.0, 12.0), (40, 36, 32)
    data = np.random.default_rng(SEED).standard_normal(shape)
    out = hksmooth.smooth_image(nifti(data, spacing), mask=np.ones(shape, bool), fwhm_xyz=fwhm, method="exact",
                                fwhm_convention="continuum")
    sd_vox = np.array(fwhm) / (2 * math.sqrt(2 * math.log(2))) / np.array(spacing)
    f32 = data.astype(np.float32).astype(float)
    ref = ndimage.gaussian_filter(f32, sd_vox, mode="reflect", truncate=6.0)
    s = sd_vox**2 / 2  # sigma_a / h_a^2: the Gaussian has variance 2 s voxels^2
    w = np.meshgrid(*[np.pi * np.arange(n) / n for n in shape], indexing="ij")
    G = np.exp(-sum(s_a * w_a**2 for s_a, w_a in zip(s, w)))
    K = np.exp(-sum(s_a * (2 - 2 * np.cos(w_a)) for s_a, w_a in zip(s, w)))
    leading = G * sum(s_a * w_a**4 / 12 for s_a, w_a in zip(s, w))
    predicted = math.sqrt(float(np.sum((K - G) ** 2) / np.sum(G**2)))
    assert math.sqrt(float(np.sum(leading**2) / np.sum(G**2))) == pytest.approx(predicted, rel=0.15)
    inner = (slice(8, -8),) * 3
    got = np.asarray(out.dataobj, float)
    tol = 1.5 * predicted
    assert np.linalg.norm((got - ref)[inner]) <= tol * np.linalg.norm(ref[inner])
    wrong = ndimage.gaussian_filter(f32, sd_vox[[2, 1, 0]], mode="reflect", truncate=6.0)
    assert np.linalg.norm((got - wrong)[inner]) > 4 * tol * np.linalg.norm(ref[inner])


def test_conductivity_in_every_operator_on_an_irregular_mask():
    """18-connectivity (reflected Neumann ghost edges) and Dirichlet on an irregular 3D mask.

    The exact method (matrix-free stencil) equals the dense ``expm(-sigma
    A^-1 C)``, the stiffness is symmetric PSD with zero row sums (Neumann),
    the mass is the voxel volume whatever the conductivity, and the spectral
    upper bound covers the largest eigenvalue.
    """
    rng = np.random.default_rng(SEED)
    m = ndimage.binary_opening(rng.random((9, 8, 7)) < 0.7)
    spacing, k = (1.0, 1.25, 1.5), (2.0, 0.5, 1.0)
    d = hksmooth.Domain.from_mask(m, spacing=spacing, connectivity=18, conductivity=k)
    iso = hksmooth.Domain.from_mask(m, spacing=spacing, connectivity=18)
    f = rng.standard_normal(d.n_points)
    for bc in ("neumann", "dirichlet"):
        ops = d.operators(bc)
        C = ops.stiffness.toarray()
        a = ops.mass.diagonal()
        np.testing.assert_allclose(a, iso.operators(bc).mass.diagonal())
        assert np.abs(C - C.T).max() < 1e-12
        lam = sla.eigvalsh(C, np.diag(a))
        assert lam.min() > -1e-10 and lam.max() <= d.spectral_upper_bound(bc)
        if bc == "neumann":
            assert np.abs(C.sum(axis=1)).max() < 1e-10
        dense = sla.expm(-0.7 * C / a[:, None]) @ f
        got = hksmooth.heat_kernel_smooth(f, d, 0.7, method="exact", bc=bc, tol=1e-10)
        np.testing.assert_allclose(got, dense, atol=1e-8 * np.abs(f).max())
        assert np.abs(ops.stiffness - iso.operators(bc).stiffness).max() > 0.1  # the conductivity is there
    with pytest.raises(DomainError, match="conductivity"):
        hksmooth.Domain.from_mask(m, conductivity=(1.0, 0.0, 1.0))
    with pytest.raises(DomainError, match="conductivity"):
        hksmooth.Domain.from_mask(m, conductivity=(1.0, 1.0))


def test_cli_isotropic_fwhm_xyz_equals_fwhm_and_bad_input(tmp_path, capsys):
    spacing, shape = (2.0, 2.0, 3.0), (14, 12, 10)
    data = np.random.default_rng(SEED).standard_normal(shape) + 5.0
    path = tmp_path / "img.nii.gz"
    nifti(data, spacing).to_filename(str(path))
    code, out, err = run_cli([path, "--fwhm-xyz", 6, 6, 6], capsys)
    assert code == 0 and out.strip() == "img_hksmooth-fwhm6x6x6.nii.gz", err
    code, out2, err = run_cli([path, "--fwhm", 6], capsys)
    assert code == 0, err
    a = np.asarray(load_nifti(out.strip())[0].dataobj)
    b = np.asarray(load_nifti(out2.strip())[0].dataobj)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * np.abs(b).max())
    code, out3, err = run_cli([path, "--fwhm-xyz", 4, 6, 9, "-o", "aniso.nii.gz"], capsys)
    assert code == 0 and np.abs(np.asarray(load_nifti("aniso.nii.gz")[0].dataobj) - b).max() > 1e-2
    code, _, err = run_cli([path, "--fwhm-xyz", 6, 6], capsys)
    assert code == 2 and "one FWHM per image axis" in err
    code, _, err = run_cli([path, "--fwhm-xyz", 6, 6, 6, "--fwhm", 6], capsys)
    assert code == 2 and "not allowed with" in err
    code, _, err = run_cli([path, "--fwhm-xyz", 6, 6, 6, "--domain", "tet", "-o", "t.nii.gz"], capsys)
    assert code == 2 and "--domain voxel" in err
