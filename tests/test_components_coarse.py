"""Zero modes counted on a coarse Galerkin operator (issue 15: components on millions of voxels)."""

from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage

from hksmooth import Domain
from hksmooth.analysis.components import find_components
from hksmooth.errors import InputDataError
from hksmooth.solvers.coarse import coarse_kernel
from hksmooth.solvers.eigen import ZERO_RTOL

DATA = Path(__file__).resolve().parents[1] / "examples" / "data"


def _vessels():
    img = nib.load(str(DATA / "vessels_mask.nii.gz"))
    return np.asanyarray(img.dataobj) > 0, img.affine


def test_coarse_count_matches_shift_invert_and_ndimage_on_the_vessels():
    mask, affine = _vessels()
    dom = Domain.from_mask(mask, affine=affine)
    coarse = find_components(dom, zero_modes="coarse")
    fine = find_components(dom, zero_modes="shift-invert")
    n_label = ndimage.label(mask)[1]
    assert n_label > 1
    assert coarse.n_zero_eigenvalues == fine.n_zero_eigenvalues == n_label
    assert coarse.n_smoothed_groups == n_label
    np.testing.assert_array_equal(coarse.labels, fine.labels)
    # the coarse first non-zero eigenvalue bounds the fine one from above (Courant-Fischer)
    assert coarse.first_nonzero_eigenvalue >= fine.first_nonzero_eigenvalue * (1 - 1e-12)
    assert coarse.smoothing_method == "kernel projection"


@pytest.mark.parametrize("target", [5, 40, 1000])
def test_coarse_kernel_is_the_piecewise_constants_for_any_grid(target):
    """Cells cutting pieces into several aggregates, or holding several pieces, never change the kernel."""
    rng = np.random.default_rng(3)
    mask = rng.random((18, 16, 12)) < 0.32  # many small pieces, some single voxels
    dom = Domain.from_mask(mask, connectivity=6)
    ops = dom.operators("neumann")
    ck = coarse_kernel(ops.stiffness, ops.mass, dom.points, target=target, zero_tol=ZERO_RTOL * dom.stiffness_scale)
    labels, n_label = ndimage.label(mask)
    assert ck.n_zero == n_label
    # the basis spans the indicators of the pieces: projecting them changes nothing
    ind = np.zeros((dom.n_points, n_label))
    ind[np.arange(dom.n_points), labels[mask] - 1] = 1.0
    proj = ck.basis @ (ck.basis.T @ (ops.mass @ ind))
    assert np.abs(proj - ind).max() < 1e-10
    assert ck.kernel_residual < 1e-12


def test_coarse_count_sees_a_one_voxel_bridge():
    """Two blocks joined by one voxel are one piece (6-connectivity), cut they are two."""
    mask = np.zeros((12, 10, 10), bool)
    mask[1:5, 1:9, 1:9] = True
    mask[7:11, 1:9, 1:9] = True
    dom_two = Domain.from_mask(mask)
    mask[5:7, 4, 4] = True
    dom_one = Domain.from_mask(mask)
    assert find_components(dom_two, zero_modes="coarse").n_components == 2
    assert find_components(dom_one, zero_modes="coarse").n_zero_eigenvalues == 1


def test_coarse_count_refuses_a_sigma():
    mask, affine = _vessels()
    with pytest.raises(InputDataError, match="sigma"):
        find_components(Domain.from_mask(mask, affine=affine), zero_modes="coarse", sigma=1e6)
