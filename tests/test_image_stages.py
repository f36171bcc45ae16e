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
