"""The stages of :func:`hksmooth.smooth_image` and :class:`hksmooth.ImageSmoother`, each on its own.

``smooth_image`` is a composition of named stages (check the options, read
the domain's voxels, build the domain, plan, solve, write); each is tested
here against an independent reference, and what differs by kind of domain is
asked of the domain (``Domain.returns_point_values``), never of a name.
"""

import nibabel as nib
import numpy as np
import pytest

import hksmooth as hk
from hksmooth.errors import InputDataError


def _image(shape=(9, 8, 7), seed=0, dtype=np.float64, affine=None):
    rng = np.random.default_rng(seed)
    data = rng.standard_normal(shape).astype(dtype)
    return nib.Nifti1Image(data, np.diag([2.0, 2.0, 2.5, 1.0]) if affine is None else affine)


def _ball(shape=(9, 8, 7), radius=3.2):
    idx = np.indices(shape).astype(float)
    centre = (np.array(shape, dtype=float) - 1) / 2
    return ((idx - centre[:, None, None, None]) ** 2).sum(axis=0) <= radius**2


# ------------------------------------------------------------------ item 21: per-point values by the domain
def test_the_domain_says_whether_an_image_run_returns_its_point_values(monkeypatch):
    """The tet mesh's vertices are not the image's voxels, so a tet run hands back the vertex values; no
    kind name decides it: a voxel domain that says so returns its point values too."""
    assert hk.TetDomain.returns_point_values is True
    assert hk.VoxelDomain.returns_point_values is False
    assert hk.Domain.returns_point_values is False
    img, m = _image(), _ball()
    out = hk.smooth_image(img, sigma=1.5, mask=m, method="exact")
    assert not hasattr(out, "hksmooth_vertex_values")
    monkeypatch.setattr(hk.VoxelDomain, "returns_point_values", True)
    out2 = hk.smooth_image(img, sigma=1.5, mask=m, method="exact")
    vals = out2.hksmooth_vertex_values
    assert vals.shape == (int(m.sum()), 1)
    # the point values are what the output holds inside the domain (float64 in, float64 out: exactly)
    np.testing.assert_array_equal(out2.hksmooth_domain.to_mask_values(vals)[:, 0], out2.get_fdata()[m])
    np.testing.assert_array_equal(out2.get_fdata(), out.get_fdata())


# ------------------------------------------------------------------ check
from hksmooth import image as image_module  # noqa: E402  (the stages are the module's own functions)
from hksmooth.smoothing import SmoothingInfo  # noqa: E402

_OK = dict(sigma=1.0, fwhm=None, fwhm_xyz=None, to_fwhm=None, method="auto", n_eigs=None, domain="voxel",
           labels=None, laplacian=None, bc="neumann", tol=1e-6, lumped=None, fwhm_convention="effective",
           nan="error", output_dtype=None)


def test_check_request_returns_the_to_fwhm_target_and_none_otherwise():
    assert image_module._check_request(**_OK) is None
    assert image_module._check_request(**dict(_OK, sigma=None, to_fwhm=6)) == 6.0
    assert isinstance(image_module._check_request(**dict(_OK, sigma=None, to_fwhm=6)), float)


@pytest.mark.parametrize("change, words", [
    (dict(sigma=None, to_fwhm=6, method="spectral"), "exact method"),
    (dict(sigma=None, to_fwhm=6, n_eigs=10), "exact method"),
    (dict(sigma=None, to_fwhm=6, domain="tet"), "needs domain='voxel'"),
    (dict(sigma=None, to_fwhm=6, labels=np.ones((2, 2, 2), int)), "does not take labels"),
    (dict(sigma=None, to_fwhm=1e200), "to_fwhm"),
    (dict(sigma=None, to_fwhm=-1.0), "positive"),
    (dict(sigma=None, fwhm_xyz=(2, 2, 2), domain="tet"), "fwhm_xyz"),
    (dict(labels=np.ones((2, 2, 2), int), domain="tet"), "labels need the voxel domain"),
    (dict(laplacian="fem"), "needs domain='tet'"),
    (dict(domain="mesh"), "domain must be 'voxel' or 'tet'"),
    (dict(method="exact", n_eigs=5), "spectral method only"),
    (dict(sigma=0.0), "sigma"),
    (dict(sigma=1.0, fwhm=2.0), "give one bandwidth"),
    (dict(bc="robin"), "bc"),
    (dict(tol=2.0), "tol"),
    (dict(nan="zero"), "nan"),
    (dict(output_dtype="int8"), "output_dtype"),
    (dict(fwhm_convention="gaussian"), "fwhm_convention"),
])
def test_check_request_refuses_each_bad_option(change, words):
    with pytest.raises(InputDataError) as exc:
        image_module._check_request(**dict(_OK, **change))
    assert words in str(exc.value)


def test_smooth_image_checks_every_option_before_reading_the_data():
    class Unreadable:
        def __array__(self, *a, **k):
            raise AssertionError("the data were read before the options were checked")

    img = _image()
    img._dataobj = Unreadable()  # smooth_image reads img.dataobj only after the check stage
    for bad in (dict(laplacian="fem"), dict(bc="robin"), dict(domain="tet", labels=np.ones((9, 8, 7), int))):
        with pytest.raises(InputDataError):
            hk.smooth_image(img, sigma=1.0, **bad)


# ------------------------------------------------------------------ read: the voxels of the domain
def test_domain_voxels_default_labels_mask_and_excluded_nans():
    rng = np.random.default_rng(3)
    data4 = rng.standard_normal((6, 5, 4, 3))
    data4[0] = 0.0                       # zero in every volume: outside the default domain
    data4[1, 0, 0, 2] = np.nan           # non-finite in one volume: outside too
    m, n, source = image_module._domain_voxels(data4, np.eye(4))
    expected = np.isfinite(data4).all(axis=-1) & (data4 != 0).any(axis=-1)
    np.testing.assert_array_equal(m, expected)
    assert n == 0 and "finite nonzero" in source

    labels = np.zeros((6, 5, 4), int)
    labels[2:5, 1:4, 1:3] = 3
    labels[1, 0, 0] = 1                  # a labelled NaN voxel: refused, then excluded
    with pytest.raises(InputDataError, match="NaN or Inf"):
        image_module._domain_voxels(data4, np.eye(4), labels=labels)
    m, n, source = image_module._domain_voxels(data4, np.eye(4), labels=labels, nan="exclude")
    np.testing.assert_array_equal(m, (labels != 0) & np.isfinite(data4).all(axis=-1))
    assert n == 1 and source == "the labelled voxels"

    mask = np.zeros((6, 5, 4), bool)
    mask[3:, :, :] = True
    m, n, source = image_module._domain_voxels(data4, np.eye(4), mask=mask, labels=labels)
    np.testing.assert_array_equal(m, mask & (labels != 0))
    assert n == 0 and source == "the labelled voxels of the mask"
    with pytest.raises(InputDataError, match="no voxel of the mask has a nonzero label"):
        image_module._domain_voxels(data4, np.eye(4), mask=mask & (labels == 0), labels=labels)
    # a probability map with a threshold
    m, _, _ = image_module._domain_voxels(data4, np.eye(4), mask=np.linspace(0, 1, 120).reshape(6, 5, 4),
                                          mask_threshold=0.5)
    assert m.sum() == 60


def test_mask_on_grid_takes_the_mask_image_affine_and_cuts_to_the_labels():
    m = _ball()
    affine = np.diag([2.0, 2.0, 2.5, 1.0])
    mimg = nib.Nifti1Image(m.astype(np.uint8), affine)
    got_affine, got, lab = image_module._mask_on_grid(mimg)
    np.testing.assert_array_equal(got_affine, affine)
    np.testing.assert_array_equal(got, m)
    assert lab is None
    with pytest.raises(InputDataError, match="affine differs"):
        image_module._mask_on_grid(mimg, np.eye(4))
    got_affine, _, _ = image_module._mask_on_grid(m)  # an array: the identity
    np.testing.assert_array_equal(got_affine, np.eye(4))
    labels = np.zeros(m.shape, int)
    labels[:4] = 2
    _, got, lab = image_module._mask_on_grid(m, affine, labels=labels)
    np.testing.assert_array_equal(got, m & (labels != 0))
    np.testing.assert_array_equal(lab, labels)


# ------------------------------------------------------------------ build the domain
def test_build_domain_voxel_graph_and_the_input_errors():
    m = _ball()
    affine = np.diag([2.0, 2.0, 2.5, 1.0])
    dom = image_module._build_domain(m, affine, "voxel", connectivity=18)
    assert isinstance(dom, hk.VoxelDomain)
    assert dom.n_points == int(m.sum()) and dom.connectivity == 18
    np.testing.assert_array_equal(dom.grid_mask, m)
    with pytest.raises(InputDataError, match="needs a 3D image"):
        image_module._build_domain(m[:, :, 3], np.eye(4), "tet")
    with pytest.raises(InputDataError):  # the domain's own problem (DomainError) is the input's
        image_module._build_domain(m, affine, "voxel", connectivity=5)


# ------------------------------------------------------------------ plan
def test_plan_builds_one_smoother_for_the_smallest_sigma_with_the_method_chosen_for_all():
    from hksmooth.smoothing import choose_method

    dom = hk.Domain.from_mask(_ball(), affine=np.diag([2.0, 2.0, 2.5, 1.0]))
    opts = dict(method="auto", bc="neumann", lumped=None, tol=1e-6, n_eigs=None, dtype=np.float64,
                memory_budget=None, basis_cache=False, cache_dir=None, allow_truncation=False)
    sigmas = (8.0, 0.5, 3.0)
    smoother, reason = image_module._plan(dom, sigmas, **opts)
    method, why = choose_method(dom, sigmas, tol=1e-6, method="auto", bc="neumann", lumped=True)
    assert smoother.sigma == 0.5 and smoother.method == method and reason == why
    smoother, reason = image_module._plan(dom, (2.0,), **dict(opts, method="exact"))
    assert smoother.sigma == 2.0 and smoother.method == "exact" and reason == smoother.reason


# ------------------------------------------------------------------ solve
def _dense_heat(dom, sigma, values):
    import scipy.linalg as la

    ops = dom.operators("neumann")
    a = ops.mass.diagonal()
    return la.expm(-sigma * ops.stiffness.toarray() / a[:, None]) @ values


@pytest.mark.parametrize("chunk", [1, 2, 32])
def test_solve_fills_every_bandwidth_chunk_by_chunk_as_the_dense_heat_kernel(monkeypatch, chunk):
    m = _ball(radius=2.4)
    affine = np.diag([2.0, 2.0, 2.5, 1.0])
    sm = hk.ImageSmoother(m, affine=affine, sigma=[0.8, 2.0], method="exact", tol=1e-10)
    rng = np.random.default_rng(5)
    data4 = rng.standard_normal(m.shape + (5,))
    values = sm.domain.from_volume(data4).reshape(sm.domain.n_points, -1)
    outs = [data4.copy() for _ in sm.sigmas]
    points = [np.empty(values.shape) for _ in sm.sigmas]
    calls = []
    monkeypatch.setattr(image_module, "_volume_chunk", lambda *a: chunk)
    infos = sm._solve(values, outs, points, progress=lambda done, total: calls.append((done, total)))
    assert len(infos) == -(-5 // chunk)
    assert calls == [(min(5, s + chunk), 5) for s in range(0, 5, chunk)]
    for k, sigma in enumerate(sm.sigmas):
        ref = _dense_heat(sm.domain, sigma, values)
        np.testing.assert_allclose(points[k], ref, rtol=0, atol=1e-8)
        np.testing.assert_allclose(outs[k][m], sm.domain.to_mask_values(ref), rtol=0, atol=1e-8)
        np.testing.assert_array_equal(outs[k][~m], data4[~m])  # outside the mask: untouched


def test_volume_chunk():
    assert image_module._volume_chunk("exact", 10**6, 100, 3) == 32
    assert image_module._volume_chunk("exact", 10, 5, 1) == 5
    assert image_module._volume_chunk("spectral", 2**20, 1000, 4) == 2**27 // 2**22
    assert image_module._volume_chunk("spectral", 2**30, 10, 1) == 1  # never 0
    assert image_module._volume_chunk("spectral", 10, 7, 1) == 7


def _info(method, err, degree=None, elapsed=1.0, correction=0.0, n_eigs=None):
    return SmoothingInfo(method=method, sigma=np.array([1.0, 2.0]), error_estimate=np.array(err), bc="neumann",
                         degree=degree, elapsed=elapsed, bound_correction=correction, n_eigs=n_eigs, reason="r")


def test_merge_chunks_keeps_the_worst_bound_of_each_bandwidth_and_says_mixed_methods():
    infos = [_info("exact", [1e-9, 3e-9], 12, 0.5, 1e-12), _info("exact-lowmodes", [4e-9, 1e-9], 0, 0.25, 5e-12)]
    merged = image_module._merge_chunks(infos, spectral=False)
    np.testing.assert_array_equal(merged.error_estimate, [4e-9, 3e-9])
    assert merged.method == "exact-mixed" and merged.degree == 12
    assert merged.elapsed == 0.75 and merged.bound_correction == 5e-12 and merged.reason == "r"
    same = image_module._merge_chunks([_info("spectral", [0.0, 0.0], n_eigs=9)] * 2, spectral=True)
    assert same.method == "spectral" and same.degree is None and same.n_eigs == 9


def test_to_fwhm_reached_stops_inside_the_band_and_refuses_outside_it():
    reached, R, N = image_module._to_fwhm_reached, image_module.TO_FWHM_RTOL, image_module.TO_FWHM_MAX_STEPS
    assert not reached(10.0, [4.0, (1 - 0.6 * R) * 10], 1.0)       # below the inner half: another step
    assert reached(10.0, [4.0, (1 - 0.4 * R) * 10], 1.0)           # inside it
    assert reached(10.0, [4.0, (1 + 0.9 * R) * 10], 1.0)           # above, within RTOL
    with pytest.raises(hk.ConvergenceError, match="jumped past"):
        reached(10.0, [4.0, (1 + 1.1 * R) * 10], 1.0)
    last = [4.0] + [(1 - 0.8 * R) * 10] * N                         # the last step, within RTOL: accepted
    assert reached(10.0, last, 1.0)
    with pytest.raises(hk.ConvergenceError, match="reached only"):
        reached(10.0, [4.0] + [(1 - 1.2 * R) * 10] * N, 1.0)
    assert not reached(10.0, [4.0] + [(1 - 0.8 * R) * 10] * (N - 1), 1.0)


# ------------------------------------------------------------------ write
def test_result_image_keeps_the_header_and_carries_report_domain_and_point_values():
    img = _image()
    img.set_qform(img.affine, code=2)
    img.set_sform(img.affine, code=4)
    sm = hk.ImageSmoother(_ball(), affine=img.affine, sigma=1.0, method="exact")
    out = sm.smooth(img)
    report = out.hksmooth_report
    data = np.asanyarray(out.dataobj)
    res = image_module._result_image(img, data, report, None)
    assert res.hksmooth_report is report and res.hksmooth_domain is sm.domain
    assert not hasattr(res, "hksmooth_vertex_values")
    assert res.get_data_dtype() == data.dtype
    assert int(res.header["qform_code"]) == 2 and int(res.header["sform_code"]) == 4
    np.testing.assert_array_equal(res.affine, img.affine)
    assert res.header["descrip"].tobytes().rstrip(b"\0").decode() == report.describe()
    pts = np.arange(sm.domain.n_points, dtype=float)[:, None]
    assert image_module._result_image(img, data, report, pts).hksmooth_vertex_values is pts


def test_report_takes_what_the_domain_and_the_plan_fix():
    m = _ball()
    sm = hk.ImageSmoother(m, affine=np.diag([2.0, 2.0, 2.5, 1.0]), sigma=1.0, method="exact", tol=1e-7)
    info = _info("exact", [1e-9], 7)
    rep = sm._report(info, sigma=1.0, method="exact", n_volumes=2, n_eigs=None, degree=7, error_estimate=1e-9,
                     timings={}, reason="because")
    dom = sm.domain
    assert rep.n_voxels == int(m.sum()) and rep.n_points == dom.n_points and rep.domain == "voxel"
    assert rep.operator == dom.operator_name(sm.lumped) == "voxel6+lumped"
    assert rep.monotone is dom.is_monotone("neumann", lumped=True) is True
    assert rep.tol == 1e-7 and rep.bc == "neumann" and rep.lumped is True
    assert rep.smoothed_domain is dom and rep.info is info and rep.reason == "because"
