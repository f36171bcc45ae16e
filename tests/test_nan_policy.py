"""The NaN policy of image smoothing: ``nan='error'`` (default) or ``nan='exclude'``.

``exclude`` removes the voxels that are NaN or Inf in any volume from the
domain: they become holes with the boundary condition on their faces.  The
reference is the same smoothing with an explicit mask that leaves them out;
the wrong approach (zero-filling the holes) must differ.  Tolerances as in
``test_labels.py``: twice ``tol ||f||_2`` for two exact runs plus float32
rounding of the stored values.
"""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest

from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import list_files, run_cli, write_nifti
from hksmooth import smooth_image
from hksmooth.errors import InputDataError

SEED = 20261216
AFFINE = np.diag([1.0, 1.5, 2.0, 1.0])
F32 = 2.0**-24
TOL = 1e-8


def _mask():
    m = np.zeros((16, 14, 8), bool)
    m[1:15, 1:13, 1:7] = True
    return m


def _holes(shape):
    """NaN at a few voxels inside the mask, one +Inf, one -Inf; a 2x2x2 hole in the middle."""
    holes = np.zeros(shape, bool)
    holes[7:9, 6:8, 3:5] = True
    holes[3, 4, 2] = holes[12, 10, 5] = holes[5, 11, 1] = True
    return holes


def _bound(f, runs=2):
    f = np.asarray(f, dtype=float)
    return runs * TOL * np.sqrt(np.sum(f**2)) + 4 * F32 * np.abs(f).max()


def _with_holes(data, holes):
    out = np.array(data, dtype=np.float32)
    out[holes] = np.nan
    idx = np.argwhere(holes)
    out[tuple(idx[0])] = np.inf
    out[tuple(idx[-1])] = -np.inf
    return out


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_exclude_equals_an_explicit_mask_without_the_holes(bc):
    m = _mask()
    holes = _holes(m.shape)
    rng = np.random.default_rng(SEED)
    clean = (2.0 + rng.standard_normal(m.shape)).astype(np.float32)
    data = _with_holes(clean, holes)
    opts = dict(sigma=2.0, bc=bc, method="exact", tol=TOL)
    got = smooth_image(nib.Nifti1Image(data, AFFINE), mask=m, nan="exclude", **opts)
    ref = smooth_image(nib.Nifti1Image(data, AFFINE), mask=m & ~holes, **opts)
    out, expect = np.asanyarray(got.dataobj), np.asanyarray(ref.dataobj)
    inside = m & ~holes
    np.testing.assert_allclose(out[inside], expect[inside], rtol=0, atol=_bound(clean[inside]))
    # the holes keep the input (NaN stays NaN, +-Inf stays), outside the mask too
    np.testing.assert_array_equal(out[holes], data[holes])
    np.testing.assert_array_equal(out[~m], data[~m])
    rep = got.hksmooth_report
    assert rep.n_nonfinite_excluded == int(holes.sum())
    assert rep.n_voxels == int(inside.sum())
    assert f"nan-excluded={int(holes.sum())}".encode() in got.header["descrip"].tobytes()


def test_exclude_conserves_the_integral_over_the_remaining_voxels():
    m = _mask()
    holes = _holes(m.shape)
    rng = np.random.default_rng(SEED + 1)
    clean = (5.0 + 2.0 * rng.standard_normal(m.shape)).astype(np.float32)
    data = _with_holes(clean, holes)
    out = np.asanyarray(smooth_image(nib.Nifti1Image(data, AFFINE), mask=m, nan="exclude", sigma=4.0,
                                     method="exact", tol=TOL).dataobj).astype(float)
    inside = m & ~holes
    before, after = clean[inside].astype(float).sum(), out[inside].sum()
    n = inside.sum()
    bound = np.sqrt(n) * _bound(clean[inside], runs=1) + n * F32 * np.abs(out[inside]).max()
    assert abs(after - before) <= bound
    assert out[inside].std() < 0.5 * clean[inside].std()


def test_no_zero_is_pulled_in_next_to_a_hole():
    """A constant image with holes stays that constant (Neumann): the holes are boundaries.
    Zero-filling the holes, the wrong approach, pulls the values near them down."""
    m = _mask()
    holes = _holes(m.shape)
    c = 5.0
    data = _with_holes(np.full(m.shape, c), holes)
    opts = dict(sigma=2.0, method="exact", tol=TOL)
    out = np.asanyarray(smooth_image(nib.Nifti1Image(data, AFFINE), mask=m, nan="exclude", **opts).dataobj)
    inside = m & ~holes
    np.testing.assert_allclose(out[inside], c, rtol=0, atol=_bound(np.full(int(inside.sum()), c), runs=1))
    zero_filled = np.where(np.isfinite(data), data, 0.0)
    wrong = np.asanyarray(smooth_image(nib.Nifti1Image(zero_filled, AFFINE), mask=m, **opts).dataobj)
    # next to the central hole the zero-filled result has lost a good fraction of c
    assert wrong[6, 6, 3] < c - 0.5 and wrong[inside].min() < c - 0.5
    assert np.abs(wrong - out)[inside].max() > 0.5


def test_a_nan_in_one_volume_of_a_series_excludes_the_voxel_from_all_volumes():
    m = _mask()
    rng = np.random.default_rng(SEED + 2)
    series = (1.0 + rng.standard_normal(m.shape + (3,))).astype(np.float32)
    series[4, 5, 3, 1] = np.nan  # NaN in the middle volume only
    series[10, 2, 4, 2] = np.inf
    bad = np.zeros(m.shape, bool)
    bad[4, 5, 3] = bad[10, 2, 4] = True
    opts = dict(sigma=1.0, method="exact", tol=TOL)
    got = smooth_image(nib.Nifti1Image(series, AFFINE), mask=m, nan="exclude", **opts)
    ref = smooth_image(nib.Nifti1Image(series, AFFINE), mask=m & ~bad, **opts)
    out, expect = np.asanyarray(got.dataobj), np.asanyarray(ref.dataobj)
    assert got.hksmooth_report.n_nonfinite_excluded == 2
    inside = m & ~bad
    for t in range(3):
        np.testing.assert_allclose(out[..., t][inside], expect[..., t][inside], rtol=0,
                                   atol=_bound(series[..., t][inside]))
    np.testing.assert_array_equal(out[bad], series[bad])  # NaN where it was NaN, the input elsewhere
    assert np.isnan(out[4, 5, 3, 1]) and np.isfinite(out[4, 5, 3, 0])


def test_error_is_the_default_and_names_the_option():
    m = _mask()
    holes = _holes(m.shape)
    data = _with_holes(np.ones(m.shape), holes)
    img = nib.Nifti1Image(data, AFFINE)
    for kwargs in ({}, {"nan": "error"}):
        with pytest.raises(InputDataError, match=r"nan='exclude'") as info:
            smooth_image(img, mask=m, sigma=1.0, **kwargs)
        assert f"{int(holes.sum())} voxels" in str(info.value)
    with pytest.raises(InputDataError, match="nan must be one of 'error', 'exclude'"):
        smooth_image(img, mask=m, sigma=1.0, nan="ignore")
    with pytest.raises(InputDataError, match="nothing is left"):
        smooth_image(nib.Nifti1Image(np.full(m.shape, np.nan, np.float32), AFFINE), mask=m, sigma=1.0,
                     nan="exclude")


def test_exclude_with_labels():
    lab = np.zeros((16, 14, 8), np.int16)
    lab[1:8, 1:13, 1:7] = 1
    lab[8:15, 1:13, 1:7] = 2
    holes = np.zeros(lab.shape, bool)
    holes[7, 5:8, 3] = True  # at the cut, in label 1
    holes[11, 6, 4] = True
    rng = np.random.default_rng(SEED + 3)
    clean = (3.0 + rng.standard_normal(lab.shape)).astype(np.float32)
    data = _with_holes(clean, holes)
    opts = dict(sigma=2.0, method="exact", tol=TOL)
    got = smooth_image(nib.Nifti1Image(data, AFFINE), labels=lab, nan="exclude", **opts)
    out = np.asanyarray(got.dataobj)
    assert got.hksmooth_report.n_nonfinite_excluded == int(holes.sum())
    for k in (1, 2):
        sel = (lab == k) & ~holes
        alone = np.asanyarray(smooth_image(nib.Nifti1Image(data, AFFINE), mask=sel, **opts).dataobj)
        np.testing.assert_allclose(out[sel], alone[sel], rtol=0, atol=_bound(clean[sel]))
    with pytest.raises(InputDataError, match="labelled voxels"):
        smooth_image(nib.Nifti1Image(data, AFFINE), labels=lab, **opts)


# ------------------------------------------------------------------ command line
def test_cli_nan_exclude_and_error(tmp_path, capsys):
    m = _mask()
    holes = _holes(m.shape)
    rng = np.random.default_rng(SEED + 4)
    clean = (2.0 + rng.standard_normal(m.shape)).astype(np.float32)
    image = write_nifti(tmp_path / "img.nii.gz", _with_holes(clean, holes), AFFINE)
    mask = write_nifti(tmp_path / "mask.nii.gz", m.astype(np.uint8), AFFINE)
    before = list_files(tmp_path)
    code, out, err = run_cli([image, "--sigma", "1", "--mask", mask], capsys)
    assert code == 2 and "--nan exclude" in err and out == ""
    assert list_files(tmp_path) == before
    code, out, err = run_cli([image, "--sigma", "1", "--mask", mask, "--nan", "exclude", "--method", "exact",
                              "--tol", "1e-8"], capsys)
    assert code == 0, err
    result = nib.load(out.strip())
    ref = smooth_image(nib.Nifti1Image(_with_holes(clean, holes), AFFINE), mask=m & ~holes, sigma=1.0,
                       method="exact", tol=TOL)
    inside = m & ~holes
    np.testing.assert_allclose(np.asanyarray(result.dataobj)[inside], np.asanyarray(ref.dataobj)[inside],
                               rtol=0, atol=_bound(clean[inside]))
    assert np.isnan(np.asanyarray(result.dataobj)[7, 6, 3])
    assert f"nan-excluded={int(holes.sum())}".encode() in result.header["descrip"].tobytes()
