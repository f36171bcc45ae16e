"""The output keeps the input's precision (issue 24, items 6 and 7).

A float64 input is written as float64, so that outside the domain the output
is the input bit for bit (values near 1e-300 included); integers are written
as float32 only where every value is exactly a float32, else float64;
``--dtype`` chooses.  ``--precision float32`` never writes NaN for values
near the float32 limit: it smooths them in float64 and says so.  The
references are a dense ``scipy.linalg.expm`` of the domain's operators.
"""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest
import scipy.linalg as la

import hksmooth as hk
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import run_cli, write_nifti

SEED = 20261224
AFFINE = np.diag([1.5, 1.0, 2.0, 1.0])


def _mask():
    m = np.zeros((9, 8, 6), bool)
    m[1:8, 1:7, 1:5] = True
    m[4:8, 4:7, 1:5] = False  # an L: the smoothing is not a box's
    return m


def _expm_inside(data, m, sigma):
    """``expm(-sigma A^-1 C) f`` inside the mask in float64, on the voxel domain's operators."""
    dom = hk.Domain.from_mask(m, affine=AFFINE)
    ops = dom.operators("neumann")
    a = ops.mass.diagonal()
    return dom.to_mask_values(la.expm(-sigma * ops.stiffness.toarray() / a[:, None]) @ dom.from_volume(data))


def _load(path):
    img = nib.load(str(path))
    return img, np.asanyarray(img.dataobj)


def test_float64_input_is_written_as_float64_and_outside_bit_for_bit(tmp_path, capsys):
    m = _mask()
    rng = np.random.default_rng(SEED)
    data = rng.normal(size=m.shape)
    data[~m] = rng.normal(size=(~m).sum()) * 1e-300  # float32 makes these 0
    data[0, 0, 0], data[0, 0, 1] = np.nan, -0.0
    src = write_nifti(tmp_path / "f64.nii.gz", data, AFFINE)
    mask = write_nifti(tmp_path / "m.nii.gz", m.astype(np.uint8), AFFINE)
    code, _, err = run_cli([src, "--mask", mask, "--sigma", 0.7, "--method", "exact", "--tol", 1e-10, "-o",
                            tmp_path / "o.nii.gz"], capsys)
    assert code == 0, err
    img, out = _load(tmp_path / "o.nii.gz")
    assert out.dtype == np.float64 and img.get_data_dtype() == np.float64
    np.testing.assert_array_equal(out[~m].view(np.uint64), data[~m].view(np.uint64))  # NaN, -0.0, 1e-300 kept
    ref = _expm_inside(data, m, 0.7)
    # float32 storage alone would be ~6e-8 relative off: the output is float64 to the solver's tolerance
    np.testing.assert_allclose(out[m], ref, rtol=0, atol=1e-9 * np.abs(ref).max())
    assert np.abs(out[m].astype(np.float32) - ref).max() > 1e-9 * np.abs(ref).max()
    # --dtype float32 asks for float32 (the values outside then rounded: the user's choice)
    code, _, err = run_cli([src, "--mask", mask, "--sigma", 0.7, "--dtype", "float32", "-o", tmp_path / "o32.nii.gz"],
                           capsys)
    assert code == 0, err
    assert _load(tmp_path / "o32.nii.gz")[1].dtype == np.float32


@pytest.mark.parametrize("dtype, outside, expected", [
    (np.int32, 1_073_743_655, np.float64),  # not a float32: 1.0737436e9
    (np.int32, 2**30, np.float32),           # a power of two is
    (np.int16, -32768, np.float32),
    (np.uint8, 255, np.float32),
    (np.int64, 2**53 + 1, np.float64),       # not even a float64: the nearest float64 is the best there is
])
def test_integer_input_is_float32_only_where_every_value_is_exactly_one(tmp_path, dtype, outside, expected):
    m = _mask()
    data = np.zeros(m.shape, dtype)
    data[~m] = outside
    data[m] = np.arange(m.sum()) % 7
    out = hk.smooth_image(nib.Nifti1Image(data, AFFINE, dtype=dtype), sigma=0.5, mask=m)
    got = np.asanyarray(out.dataobj)
    assert got.dtype == expected
    if expected == np.float32 or data.dtype.itemsize <= 4:
        assert np.all(got[~m] == data[~m])  # exact: the input outside the domain
    else:
        assert np.all(got[~m] == np.float64(outside))
    assert hk.image.output_dtype_for(data) == expected


def test_float32_and_the_stack_keep_float32(tmp_path, capsys):
    m = _mask()
    data = np.where(m, np.random.default_rng(SEED).normal(size=m.shape), 3.25).astype(np.float32)
    src = write_nifti(tmp_path / "f32.nii.gz", data, AFFINE)
    mask = write_nifti(tmp_path / "m.nii.gz", m.astype(np.uint8), AFFINE)
    code, _, err = run_cli([src, "--mask", mask, "--sigma", 0.5, 1.0, "--stack", "-o", tmp_path / "st.nii.gz"],
                           capsys)
    assert code == 0, err
    assert _load(tmp_path / "st.nii.gz")[1].dtype == np.float32
    data64 = data.astype(np.float64) + 1e-12
    src64 = write_nifti(tmp_path / "f64.nii.gz", data64, AFFINE)
    code, _, err = run_cli([src64, "--mask", mask, "--sigma", 0.5, 1.0, "--stack", "-o", tmp_path / "st64.nii.gz"],
                           capsys)
    assert code == 0, err
    _, stack = _load(tmp_path / "st64.nii.gz")
    assert stack.dtype == np.float64
    np.testing.assert_array_equal(stack[..., 0][~m], data64[~m])


def test_precision_float32_near_the_float32_limit_is_smoothed_in_float64(tmp_path, capsys):
    """Item 7: values near 1e38 overflowed the float32 recurrence, and the output was all NaN with exit 0."""
    m = _mask()
    rng = np.random.default_rng(SEED)
    data = np.where(m, 1e38 * (1.0 + 0.2 * rng.normal(size=m.shape)), 0.0).astype(np.float32)
    src = write_nifti(tmp_path / "big.nii.gz", data, AFFINE)
    code, _, err = run_cli([src, "--sigma", 1.0, "--method", "exact", "--precision", "float32", "--tol", 1e-4,
                            "-o", tmp_path / "o.nii.gz"], capsys)
    assert code == 0, err
    assert "float32 arithmetic" in err and "smoothed in float64 instead" in err
    _, out = _load(tmp_path / "o.nii.gz")
    assert np.isfinite(out).all()
    ref = _expm_inside(data.astype(np.float64), m, 1.0)
    # the bound is 1e-4 relative in the mass norm; the smoothing itself moves values by far more
    np.testing.assert_allclose(out[m], ref, rtol=0, atol=1e-3 * np.abs(ref).max())
    assert np.abs(data[m] - ref).max() > 0.1 * np.abs(ref).max()
    # values that do not fit float32 at all (a float64 input): smoothed in float64 as well, with the same warning
    big = np.where(m, 1e300 * 1e-261 * 3e8, 0.0)  # 3e47
    src = write_nifti(tmp_path / "bigger.nii.gz", big, AFFINE)
    code, _, err = run_cli([src, "--sigma", 1.0, "--method", "exact", "--precision", "float32", "-o",
                            tmp_path / "o2.nii.gz"], capsys)
    assert code == 0 and "do not fit in float32" in err, err
    np.testing.assert_allclose(_load(tmp_path / "o2.nii.gz")[1][m], 3e47, rtol=2e-6)  # a constant stays (to --tol)


def test_float32_below_the_limit_still_runs_in_float32(tmp_path):
    """The float64 fallback is for overflow only: ordinary data keep the faster float32 recurrence."""
    m = _mask()
    dom = hk.Domain.from_mask(m, affine=AFFINE)
    x = np.random.default_rng(SEED).normal(size=dom.n_points)
    smoother = hk.solvers.exact.ExactHeatSmoother(dom, dtype=np.float32)
    out, info = smoother.apply(x, 1.0, tol=1e-4)
    assert out.dtype == np.float32 and info.dtype == "float32"
    out, info = smoother.apply(x * 1e38, 1.0, tol=1e-4)
    assert out.dtype == np.float64 and info.dtype == "float64" and np.isfinite(out).all()
