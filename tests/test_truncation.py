"""A truncated spectral basis: refused above ``tol`` unless accepted by name; no false bound for huge sigma.

Issue 24 item 9 (``--method spectral --n-eigs 200`` wrote a result with
error bound 0.644 behind a warning only) and item 15's huge-sigma case
(``--sigma 1e300 --method spectral`` recorded a bound of 1 for the exact
mean).  The references are dense generalised eigenproblems (``scipy.linalg.eigh``).
"""

from __future__ import annotations

import logging

import nibabel as nib
import numpy as np
import pytest
import scipy.linalg as la

import hksmooth
from hksmooth.errors import InputDataError, TruncationError
from hksmooth.smoothing import HeatSmoother, heat_kernel_smooth

SEED = 20261222


@pytest.fixture(scope="module")
def plate():
    """An L-shaped 2D voxel domain (anisotropic spacing) and its dense eigenpairs."""
    m = np.ones((16, 14), bool)
    m[9:, 8:] = False
    dom = hksmooth.Domain.from_mask(m, spacing=(0.5, 0.7))
    ops = dom.operators("neumann")
    C, A = (M.toarray() for M in ops.reduced)
    lam, V = la.eigh(C, A)
    return dom, np.maximum(lam, 0.0), V, A


def _values(dom):
    return np.random.default_rng(SEED).standard_normal(dom.n_points)


def test_too_few_modes_are_refused_with_the_dense_bound(plate):
    dom, lam, V, A = plate
    sigma, k, tol = 0.5, 20, 1e-6
    bound = np.exp(-sigma * lam[k - 1])  # lambda_k of the dense reference (no cluster at 20: checked below)
    assert lam[k] - lam[k - 1] > 1e-6 and bound > 1e-3
    f = _values(dom)
    with pytest.raises(TruncationError, match="allow_truncation") as exc:
        heat_kernel_smooth(f, dom, sigma, method="spectral", n_eigs=k, tol=tol)
    assert isinstance(exc.value, InputDataError)
    assert exc.value.bound == pytest.approx(bound, rel=1e-8) and exc.value.tol == tol
    assert "--allow-truncation" in str(exc.value)
    with pytest.raises(TruncationError):
        HeatSmoother(dom, sigma, method="spectral", n_eigs=k, tol=tol)
    # auto with n_eigs means spectral: refused the same
    with pytest.raises(TruncationError):
        heat_kernel_smooth(f, dom, sigma, n_eigs=k, tol=tol)


def test_truncation_accepted_by_name_is_the_truncated_expansion(plate, caplog):
    dom, lam, V, A = plate
    sigma, k = 0.5, 20
    f = _values(dom)
    with caplog.at_level(logging.WARNING, logger="hksmooth"):
        out, info = heat_kernel_smooth(f, dom, sigma, method="spectral", n_eigs=k, allow_truncation=True,
                                       return_info=True)
    assert "allow_truncation" in caplog.text
    ref = V[:, :k] @ (np.exp(-sigma * lam[:k]) * (V[:, :k].T @ (A @ f)))
    np.testing.assert_allclose(out, ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(info.error_estimate, [np.exp(-sigma * lam[k - 1])], rtol=1e-8)
    hs = HeatSmoother(dom, sigma, method="spectral", n_eigs=k, allow_truncation=True)
    np.testing.assert_allclose(hs.smooth(f)[0], ref, rtol=1e-8, atol=1e-10)


def test_enough_modes_and_explicit_bases_are_not_refused(plate):
    dom, lam, V, A = plate
    f = _values(dom)
    # 120 modes at sigma 2: bound below tol (dense reference), nothing to accept
    k = 120
    assert np.exp(-2.0 * lam[k - 1]) < 1e-6
    _, info = heat_kernel_smooth(f, dom, 2.0, method="spectral", n_eigs=k, tol=1e-6, return_info=True)
    assert info.error_estimate[0] < 1e-6
    # a truncated Eigenbasis given by the caller is the caller's choice (the papers' weighted Fourier series)
    basis = hksmooth.compute_eigenbasis(dom, 20)
    _, info = heat_kernel_smooth(f, basis, 0.5, return_info=True)
    assert info.error_estimate[0] == pytest.approx(np.exp(-0.5 * lam[19]), rel=1e-8)


def test_smooth_image_refuses_then_records_the_accepted_bound():
    rng = np.random.default_rng(SEED + 1)
    m = np.zeros((12, 10, 6), bool)
    m[1:11, 1:9, 1:5] = True
    img = nib.Nifti1Image(np.where(m, rng.standard_normal(m.shape), 0.0), np.diag([2.0, 2.0, 2.5, 1.0]))
    with pytest.raises(TruncationError):
        hksmooth.smooth_image(img, mask=m, fwhm=4.0, method="spectral", n_eigs=40)
    out = hksmooth.smooth_image(img, mask=m, fwhm=4.0, method="spectral", n_eigs=40, allow_truncation=True)
    rep = out.hksmooth_report
    assert rep.truncated and rep.error_estimate > 1e-3
    assert f"bound={rep.error_estimate:.2g}" in rep.describe()
    assert f"bound={rep.error_estimate:.2g}".encode() in out.header["descrip"].tobytes()
    # within tol: no bound in descrip
    full = hksmooth.smooth_image(img, mask=m, fwhm=4.0, method="spectral")
    assert not full.hksmooth_report.truncated and b"bound=" not in full.header["descrip"].tobytes()


@pytest.mark.parametrize("n", [12, 14])
def test_huge_sigma_spectral_is_the_exact_mean_with_bound_zero(n, caplog):
    """Item 15: sigma 1e300 on a cube of n^3 voxels (sparse solver).  The computed zero
    eigenvalue of the old code was ~1e-17, so ``sigma lambda_0`` passed the cut-off: the
    basis kept the constant alone and reported a bound exp(0) = 1 with a warning."""
    dom = hksmooth.Domain.from_mask(np.ones((n, n, n), bool))
    f = np.random.default_rng(SEED + n).standard_normal(dom.n_points)
    with caplog.at_level(logging.WARNING, logger="hksmooth"):
        out, info = heat_kernel_smooth(f, dom, 1e300, method="spectral", return_info=True)
    assert "truncat" not in caplog.text
    assert info.n_eigs >= 2 and np.all(info.error_estimate == 0.0)
    masses = dom.point_masses
    np.testing.assert_allclose(out, np.full_like(f, masses @ f / masses.sum()), rtol=0, atol=1e-12)
