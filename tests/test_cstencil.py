"""The compiled voxel-stencil step (``hksmooth_native.cstencil``) against the NumPy step.

The C step fuses the passes of :meth:`VoxelStencilHeatOperator.step` and
``step_sweep`` runs several steps per sweep over the memory; both must compute the
same Chebyshev vectors as the NumPy step, to rounding (the only difference is
the association of a few additions per voxel).  The NumPy step itself is
checked against dense ``expm`` in ``test_one_heat_equation.py``.

Without a C compiler the package falls back to the NumPy step and these tests
skip, except on CI (``CI=true``), where a missing build is a failure.
"""

from __future__ import annotations

import numpy as np
import pytest
from nativehelpers import require_compiled
from scipy import ndimage

import hksmooth as hk
from hksmooth.solvers import operators
from hksmooth.solvers.chebyshev import chebyshev_apply, coefficient_tails
from hksmooth.solvers.exact import heat_apply
from hksmooth.solvers.operators import VoxelStencilHeatOperator, cstencil

require_compiled(cstencil, "cstencil", "step")


def _mask(shape, seed):
    rng = np.random.default_rng(seed)
    return ndimage.binary_opening(rng.random(shape) < 0.8)


def _operators(dom, bc, dtype):
    """The compiled and the NumPy operator of one domain."""
    extra = None
    if bc == "neumann" and dom._reflects:  # noqa: SLF001 - same construction as heat_operator
        extra = dom._reflected / dom.voxel_volume  # noqa: SLF001
    ops = [VoxelStencilHeatOperator(dom.grid.mask, dom.stencil, bc, dtype, extra=extra, use_compiled=flag)
           for flag in (True, False)]
    assert ops[0].implementation == "compiled" and ops[1].implementation == "numpy"
    return ops


CASES = [((23, 26, 21), c) for c in (6, 18, 26)] + [((37, 41), c) for c in (4, 8)]


@pytest.mark.parametrize("shape,connectivity", CASES)
@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_compiled_chebyshev_equals_numpy(shape, connectivity, bc, dtype):
    """A whole Chebyshev run (degree 30, two sigmas) agrees to rounding: relative
    1e-12 in float64, 1e-5 in float32 (the bound of 30 steps of rounding)."""
    spacing = (1.0, 1.3, 0.9)[: len(shape)]
    dom = hk.Domain.from_mask(_mask(shape, 3), spacing=spacing, connectivity=connectivity)
    fast, ref = _operators(dom, bc, dtype)
    f = np.random.default_rng(4).standard_normal((dom.n_points, 1)).astype(dtype)
    coefs, _ = coefficient_tails(np.array([0.7, 2.0]), ref.lambda_max, 31)
    outs = []
    for op in (fast, ref):
        out = np.zeros((dom.n_points, 1, 2), dtype=dtype)
        chebyshev_apply(op, f, coefs, out, [0, 1])
        outs.append(out.astype(np.float64))
    tol = 1e-12 if dtype == np.float64 else 1e-5
    scale = np.abs(outs[1]).max()
    assert scale > 0.1  # the signal survived: the comparison is not of zeros
    assert np.abs(outs[0] - outs[1]).max() <= tol * scale
    # and the smoothing did something: far from the input
    assert np.abs(outs[1][:, 0, 1] - f[:, 0]).max() > 0.5


@pytest.mark.parametrize("block", [8, 13, 32])
@pytest.mark.parametrize("shape,connectivity", [((23, 26, 21), 26), ((19, 22, 17), 6), ((37, 41), 8)])
@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_compiled_scalar_rows_equal_numpy(block, shape, connectivity, bc, monkeypatch):
    """Issue 24: the compiled step has vector rows for blocks of 16 voxels (the default layout) and scalar
    rows for every other block size (and for compilers without GCC's vector extensions); only the 16-voxel
    rows were ever run.  Blocks of 8, 13 and 32 run the scalar rows, in single steps and in sweeps of
    several steps, against the NumPy step of the default layout: a whole Chebyshev run to rounding
    (relative 1e-12 in float64, 1e-5 in float32)."""
    spacing = (1.0, 1.3, 0.9)[: len(shape)]
    dom = hk.Domain.from_mask(_mask(shape, 5), spacing=spacing, connectivity=connectivity)
    extra = dom._reflected / dom.voxel_volume if bc == "neumann" and dom._reflects else None  # noqa: SLF001
    for dtype, tol in ((np.float64, 1e-12), (np.float32, 1e-5)):
        fast = VoxelStencilHeatOperator(dom.grid.mask, dom.stencil, bc, dtype, extra=extra, block=block)
        ref = VoxelStencilHeatOperator(dom.grid.mask, dom.stencil, bc, dtype, extra=extra, use_compiled=False)
        assert fast.implementation == "compiled" and fast.B == block and ref.B == 16
        assert fast.lambda_max == pytest.approx(ref.lambda_max, rel=1e-12)
        f = np.random.default_rng(6).standard_normal((dom.n_points, 1)).astype(dtype)
        coefs, _ = coefficient_tails(np.array([0.7, 2.0]), ref.lambda_max, 31)
        out = np.zeros((dom.n_points, 1, 2), dtype=dtype)
        chebyshev_apply(ref, f, coefs, out, [0, 1])
        expected = out.astype(np.float64)
        scale = np.abs(expected).max()
        assert scale > 0.1 and np.abs(expected[:, 0, 1] - f[:, 0]).max() > 0.5  # not zeros, not the input
        sweeps = fast.sweep_steps
        assert sweeps >= 2 or fast._extra is not None  # noqa: SLF001 - a correction runs in single steps
        for run in ("sweeps", "steps"):
            if run == "steps":
                monkeypatch.setattr(VoxelStencilHeatOperator, "sweep_steps", property(lambda self: 0))
            out = np.zeros((dom.n_points, 1, 2), dtype=dtype)
            chebyshev_apply(fast, f, coefs, out, [0, 1])
            assert np.abs(out.astype(np.float64) - expected).max() <= tol * scale, (dtype, run)
        monkeypatch.undo()


@pytest.mark.parametrize("connectivity", [6, 26])
def test_pair_equals_two_steps(connectivity):
    """``step_sweep`` with two steps gives exactly the vectors and sums of two ``step`` calls (same
    arithmetic per row, another order of rows)."""
    dom = hk.Domain.from_mask(_mask((19, 24, 37), 5), connectivity=connectivity)
    op = VoxelStencilHeatOperator(dom.grid.mask, dom.stencil, "dirichlet", np.float64)
    assert op.sweep_steps >= 2 and op.lag >= 1
    rng = np.random.default_rng(6)
    P, C = op.new_state(1), op.new_state(1)
    B = op.B
    P[B:-B] = rng.standard_normal(op.E) * np.repeat(op.layout.inside, 1)
    C[B:-B] = rng.standard_normal(op.E) * op.layout.inside
    acc1, acc2 = op.new_state(1), op.new_state(1)
    P1, C1 = P.copy(), C.copy()
    op.step(C1, P1, 1, [acc1], [0.3], k=2, out=P1)
    op.step(P1, C1, 1, [acc1], [-0.2], k=3, out=C1)
    op.step_sweep(P, C, 1, [acc2], [[0.3], [-0.2]])
    np.testing.assert_array_equal(P, P1)
    np.testing.assert_array_equal(C, C1)
    np.testing.assert_array_equal(acc2, acc1)


@pytest.mark.parametrize("q", [3, 4, 5])
@pytest.mark.parametrize("connectivity", [6, 18])
@pytest.mark.parametrize("rows", [1, 7, 64, 5000])
def test_sweep_of_q_steps_equals_q_steps(q, connectivity, rows, monkeypatch):
    """``step_sweep`` with ``q`` fronts gives exactly the vectors and sums of ``q`` ``step``
    calls (the newest vector in ``P`` for odd ``q``), whether a front does fewer block rows
    per visit than the fronts' lag (about 60 rows here), about as many, or all of them."""
    monkeypatch.setattr(operators, "SWEEP_ROWS", rows)
    dom = hk.Domain.from_mask(_mask((21, 19, 40), 11), connectivity=connectivity)
    op = VoxelStencilHeatOperator(dom.grid.mask, dom.stencil, "dirichlet", np.float64)
    assert op.B == 16 and 20 < op.lag < 100 and op.R > 10 * op.lag  # the vector row; several visits
    rng = np.random.default_rng(12)
    P, C = op.new_state(1), op.new_state(1)
    B = op.B
    P[B:-B] = rng.standard_normal(op.E) * op.layout.inside
    C[B:-B] = rng.standard_normal(op.E) * op.layout.inside
    coefs = [(float(c), float(-c / 2)) for c in rng.standard_normal(q)]
    refs = (P.copy(), C.copy())
    acc_ref = [op.new_state(1), op.new_state(1)]
    prev, cur = refs
    for i in range(q):
        op.step(cur, prev, 1, acc_ref, coefs[i], k=2 + i, out=prev)
        prev, cur = cur, prev
    accs = [op.new_state(1), op.new_state(1)]
    op.step_sweep(P, C, 1, accs, coefs)
    newest, older = (P, C) if q % 2 else (C, P)
    np.testing.assert_array_equal(newest, cur)
    np.testing.assert_array_equal(older, prev)
    for a, b in zip(accs, acc_ref):
        np.testing.assert_array_equal(a, b)


def test_the_driver_with_three_steps_per_sweep(monkeypatch):
    """A whole Chebyshev run with three steps per sweep (odd: the driver swaps its
    vectors) equals the NumPy step's to rounding."""
    monkeypatch.setattr(operators, "SWEEP_CACHE_BYTES", 1 << 40)
    dom = hk.Domain.from_mask(_mask((23, 26, 21), 13))
    fast, ref = _operators(dom, "neumann", np.float64)
    assert fast.sweep_steps == 4 and ref.sweep_steps == 0
    monkeypatch.setattr(operators, "SWEEP_CACHE_BYTES", 3 * fast.lag * fast.B * 8 * 5)
    assert fast.sweep_steps == 3
    f = np.random.default_rng(14).standard_normal((dom.n_points, 1))
    coefs, _ = coefficient_tails(np.array([1.5]), ref.lambda_max, 24)  # degree 23: 1 + 7 sweeps of 3 + 1
    outs = []
    for op in (fast, ref):
        out = np.zeros((dom.n_points, 1, 1))
        chebyshev_apply(op, f, coefs, out, [0])
        outs.append(out)
    assert np.abs(outs[0] - outs[1]).max() <= 1e-12 * np.abs(outs[1]).max()


def test_pair_refuses_a_short_lag():
    """The C code checks that the lag covers every neighbour row (a wrong lag would
    read vectors already overwritten)."""
    dom = hk.Domain.from_mask(_mask((15, 16, 17), 7))
    op = VoxelStencilHeatOperator(dom.grid.mask, dom.stencil, "neumann", np.float64)
    P, C, acc = op.new_state(1), op.new_state(1), op.new_state(1)
    with pytest.raises(ValueError, match="lag"):
        cstencil.sweep(P, C, (acc,), ((0.1,), (0.2,)), op.compiled, True, op.dd, op.mw, op.B, op.R,
                       op.lag - 1, False)


def test_smooth_image_uses_the_compiled_step():
    """The default path of an image smoothing runs the compiled step, and its result
    is the CSR operator's (another implementation of the same matrix) to the bound."""
    import nibabel as nib

    mask = _mask((30, 28, 26), 8)
    data = np.where(mask, np.random.default_rng(9).standard_normal(mask.shape), 0).astype(np.float32)
    img = nib.Nifti1Image(data, np.eye(4))
    out = hk.smooth_image(img, fwhm=4.0, method="exact")
    dom = out.hksmooth_domain
    assert dom.heat_operator("neumann").implementation == "compiled"
    ref, _ = heat_apply(dom, dom.from_volume(data).astype(float), out.hksmooth_report.sigma, operator="csr")
    got = dom.from_volume(np.asarray(out.dataobj))
    f = dom.from_volume(data).astype(float)
    # the exact method's bound (tol 1e-6 of the input, mass norm; unit voxels), the
    # reference's (1e-8) and the float32 rounding of the output
    err = np.linalg.norm(got - ref)
    assert err <= 1e-6 * np.linalg.norm(f) + 1e-8 * np.linalg.norm(f) + 1.2e-7 * np.linalg.norm(ref)
    assert np.linalg.norm(ref - f) > 0.5 * np.linalg.norm(f)  # it smoothed
