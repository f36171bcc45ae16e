"""Extreme and bad inputs through the Python API: hksmooth errors, never raw exceptions or non-finite output.

Issue 12, items 11 and 12: coordinates near 1e90 were reported as "zero
area", near 1e160 they overflowed, near 1e200 gave "cannot convert float
NaN"; finite values of 1e307 came back non-finite; a non-numeric
``mask_threshold`` raised a raw ValueError; a wrong number of values was
noticed only after an 18 s eigen-solve.
"""

import numpy as np
import pytest

import hksmooth as hk
import hksmooth.solvers.eigen as eigen
from hksmooth.errors import DomainError, HKSmoothError, InputDataError
from hksmooth.fem.tetfem import box_tets


@pytest.mark.parametrize("scale", [1e90, 1e160, 1e200, 1e-80])
def test_meshes_at_extreme_scales_are_refused_clearly(icosphere, scale):
    v, f = icosphere(1.0, 1)
    with pytest.raises(DomainError, match="rescale the mesh"):
        hk.Domain.from_mesh(v * scale, f)
    bv, bt = box_tets((2, 2, 2))
    with pytest.raises(DomainError, match="rescale the mesh"):
        hk.Domain.from_tets(bv * scale, bt)


@pytest.mark.parametrize("scale", [1e-30, 1e30])
def test_meshes_at_large_but_safe_scales_still_work(icosphere, scale):
    """Within the range the operators are exact up to scaling: eigenvalues scale like length^-2."""
    v, f = icosphere(1.0, 2)
    ref = hk.compute_eigenbasis(hk.Domain.from_mesh(v, f), 5).eigenvalues
    lam = hk.compute_eigenbasis(hk.Domain.from_mesh(v * scale, f), 5).eigenvalues
    np.testing.assert_allclose(lam * scale**2, ref, rtol=1e-8, atol=1e-12 * ref.max())


def test_values_near_the_float_limit_are_refused():
    dom = hk.Domain.from_mask(np.ones((6, 6), bool))
    f = np.full(dom.n_points, 1e307)
    for method in ("spectral", "exact"):
        with pytest.raises(InputDataError, match="rescale them"):
            hk.heat_kernel_smooth(f, dom, 0.5, method=method)
    # large but safe values are smoothed (linearity): the result scales
    g = np.random.default_rng(0).standard_normal(dom.n_points)
    out = hk.heat_kernel_smooth(g * 1e290, dom, 0.5, method="exact", tol=1e-10)
    np.testing.assert_allclose(out / 1e290, hk.heat_kernel_smooth(g, dom, 0.5, method="exact", tol=1e-10),
                               rtol=1e-9, atol=1e-12)


def test_a_non_numeric_mask_threshold_is_an_hksmooth_error():
    import nibabel as nib

    img = nib.Nifti1Image(np.ones((4, 4, 4), np.float32), np.eye(4))
    with pytest.raises(InputDataError, match="mask threshold"):
        hk.smooth_image(img, sigma=1.0, mask=np.ones((4, 4, 4)), mask_threshold="abc")


def test_values_are_checked_before_the_eigen_solve(monkeypatch):
    dom = hk.Domain.from_mask(np.ones((8, 8), bool))

    def no_solve(*a, **k):
        raise AssertionError("the eigen-solver ran before the values were checked")

    monkeypatch.setattr(eigen, "_solve_dense", no_solve)
    monkeypatch.setattr(eigen, "_solve_sparse", no_solve)
    for bad in (np.ones(dom.n_points - 1), np.full(dom.n_points, np.nan), np.ones((dom.n_points, 0))):
        with pytest.raises(InputDataError):
            hk.heat_kernel_smooth(bad, dom, 0.5, method="spectral")


@pytest.mark.parametrize("sigma", [1e-300, 5e-324])
def test_a_vanishing_sigma_is_not_an_overflow(sigma):
    """Weyl's law at sigma 1e-300 overflowed (OverflowError); now the estimate is all the points."""
    dom = hk.Domain.from_mask(np.ones((10, 10), bool))
    assert hk.estimate_n_modes(dom, sigma) == dom.n_points
    f = np.random.default_rng(1).standard_normal(dom.n_points)
    out = hk.heat_kernel_smooth(f, dom, sigma)  # auto: the exact method, a degree-0 polynomial
    np.testing.assert_allclose(out, f, rtol=1e-12)
    with pytest.raises(HKSmoothError):  # all modes do not fit a tiny budget: a clear refusal
        hk.compute_eigenbasis(dom, None, sigma=sigma, memory_budget=1000)


def test_a_spectral_request_for_most_of_the_spectrum_is_refused_before_solving(icosphere, monkeypatch):
    """Issue 15: sigma 4 mm^2 on a cortex asked for more modes than vertices and ran for 15 minutes
    at 4 GB with no word.  Now: refused at once, naming the exact method."""
    dom = hk.Domain.from_mesh(*icosphere(1.0, 4))  # 2562 vertices, above the dense size

    def no_solve(*a, **k):
        raise AssertionError("the eigen-solver ran")

    monkeypatch.setattr(eigen, "_solve_dense", no_solve)
    monkeypatch.setattr(eigen, "_solve_sparse", no_solve)
    f = np.ones(dom.n_points)
    with pytest.raises(InputDataError, match=r"modes .*method='exact'"):
        hk.heat_kernel_smooth(f, dom, 1e-4, method="spectral")
    monkeypatch.undo()
    out, info = hk.heat_kernel_smooth(f, dom, 1e-4, tol=1e-10, return_info=True)  # auto: exact
    assert info.method == "exact"
    np.testing.assert_allclose(out, 1.0, rtol=1e-9)


def test_the_cost_estimate_is_said_before_the_solve(icosphere, caplog):
    import logging

    dom = hk.Domain.from_mesh(*icosphere(1.0, 4))
    with caplog.at_level(logging.INFO, logger="hksmooth"):
        hk.compute_eigenbasis(dom, 20, dense=False)
    first = next(r for r in caplog.records if "computing 20 eigenpairs" in r.getMessage())
    assert " s and " in first.getMessage() and "GB" in first.getMessage()
    seconds, nbytes = eigen.estimate_eigen_cost(163842, 200, dense=False, dim=2)
    # measured 21-22 s (block solver, cholespy, 2-core AMD EPYC): the estimate within 3x of that
    assert 7 < seconds < 65 and nbytes == 163842 * 200 * 8


def test_the_3d_cost_estimate_follows_the_backend_auto_resolves_to(monkeypatch):
    """2 mm MNI152 mask, 100 Neumann modes (110 computed): the estimate is of the backend ``'auto'`` takes on
    this install.  Without PARDISO that is rslab (a dependency), not cholespy's minimum degree (the model
    before rslab estimated 240 s for a plain install; measured 464 s with cholespy, 44-49 s with rslab
    at a load of 1-3 on the shared 2-core machine); without rslab either, cholespy's."""
    from hksmooth.solvers import factor

    n, k = 235375, 110
    installed = factor.backend_installed
    estimate = {name: eigen.estimate_eigen_cost(n, k, dense=False, dim=3, factorization=name)[0]
                for name in ("rslab", "pardiso", "cholespy")}
    # the measured times within 2x: PARDISO 37.8 s (quiet), rslab 44-49 s (load 1-3), cholespy 464 s
    assert 19 < estimate["pardiso"] < 76 and 24 < estimate["rslab"] < 88 and 232 < estimate["cholespy"] < 928
    monkeypatch.setattr(factor, "backend_installed", lambda name: name != "pardiso" and installed(name))
    assert eigen.estimate_eigen_cost(n, k, dense=False, dim=3)[0] == estimate["rslab"]
    monkeypatch.setattr(factor, "backend_installed", lambda name: name not in ("pardiso", "rslab"))
    assert eigen.estimate_eigen_cost(n, k, dense=False, dim=3)[0] == estimate["cholespy"]
    # a surface's estimate does not change with the 3D backends
    assert eigen.estimate_eigen_cost(163842, 200, dense=False, dim=2)[0] == pytest.approx(
        eigen.estimate_eigen_cost(163842, 200, dense=False, dim=2, factorization="cholespy")[0])
