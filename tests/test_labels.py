"""Per-label smoothing: one voxel domain cut into labels (``labels=``), one solve.

References are independent runs: every label smoothed alone on its own mask
(``smooth_image(mask=labels == k)``), the per-label stiffness of
``Domain.from_mask(labels == k)``, and conservation of each label's integral.

Tolerances.  The exact method's bound is ``||u - expm(-sigma A^-1 C) f||_A <=
tol ||f||_A`` with the voxel mass ``A = V I``, so at any voxel
``|u - u_ref| <= tol ||f||_A / sqrt(V) = tol ||f||_2`` per run; two runs
differ by at most twice that, plus the float32 rounding of the stored images
(``2^-24`` relative to the largest value).  The spectral method's truncation
weight ``exp(-sigma lambda_k) <= tol`` is a relative mass-norm bound too, so
the same expression applies.
"""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest

import hksmooth
from hksmooth import Domain, ImageSmoother, smooth_image
from hksmooth.errors import HKSmoothError, InputDataError
from hksmooth.fem.stencil import assemble_voxel_stiffness, label_cut_edges
from hksmooth.solvers.exact import ExactHeatSmoother

SEED = 20261215
AFFINE = np.diag([1.5, 1.0, 2.0, 1.0])
AFFINE[:3, 3] = (-4.0, 2.0, 1.0)
F32 = 2.0**-24


def _labels3d():
    """Three labels in a 14 x 12 x 9 grid: 1 and 2 share a wide face, 3 is a bar touching both
    (its voxels cut into 1 and 2), and label 7 is two pieces (one label need not be connected)."""
    lab = np.zeros((14, 12, 9), np.int16)
    lab[1:7, 1:11, 1:8] = 1
    lab[7:13, 1:11, 1:8] = 2
    lab[4:10, 4:7, 3:6] = 3
    lab[1:3, 1:3, 1:3] = 7
    lab[11:13, 9:11, 5:8] = 7
    return lab


def _data(shape, seed=SEED):
    rng = np.random.default_rng(seed)
    x = np.indices(shape).astype(float)
    trend = 3.0 + np.sin(0.7 * x[0]) + 0.2 * x[1] - 0.1 * x[2]
    return (trend + rng.standard_normal(shape)).astype(np.float32)


def _bound(f, tol, runs=2):
    f = np.asarray(f, dtype=float)
    return runs * tol * np.sqrt(np.sum(f**2)) + 4 * F32 * np.abs(f).max()


def _img(data, affine=AFFINE):
    return nib.Nifti1Image(np.asarray(data, dtype=np.float32), affine)


# ------------------------------------------------------------------ the domain
@pytest.mark.parametrize("connectivity", [6, 18, 26])
def test_labelled_operators_are_the_blocks_of_each_label_alone(connectivity):
    lab = _labels3d()
    dom = Domain.from_mask(lab > 0, labels=lab, connectivity=connectivity, affine=AFFINE)
    point_labels = dom.labels
    assert dom.n_labels == 4
    # label 7 is two pieces: 5 connected pieces in all, whatever the connectivity
    assert dom.n_components == 5
    for bc in ("neumann", "dirichlet"):
        C = dom.operators(bc).stiffness.tocsr()
        for k in (1, 2, 3, 7):
            alone = Domain.from_mask(lab == k, connectivity=connectivity, affine=AFFINE)
            rows = np.flatnonzero(point_labels == k)
            rest = np.flatnonzero(point_labels != k)
            block = C[rows][:, rows].toarray()
            np.testing.assert_allclose(block, alone.operators(bc).stiffness.toarray(), rtol=0, atol=1e-12)
            assert C[rows][:, rest].nnz == 0 or np.abs(C[rows][:, rest]).max() == 0
            np.testing.assert_array_equal(dom.boundary[rows], alone.boundary)
    # the cut is real: without labels the same mask joins the labels
    plain = Domain.from_mask(lab > 0, connectivity=connectivity, affine=AFFINE)
    assert plain.n_components == 1
    # the cut edges are exactly what the labels remove from the union's stiffness
    cut = label_cut_edges(dom.grid.labels, dom.stencil, cell_volume=dom.voxel_volume)
    union_in, _ = assemble_voxel_stiffness(lab > 0, dom.stencil, cell_volume=dom.voxel_volume)
    labelled_in, _ = assemble_voxel_stiffness(lab > 0, dom.stencil, cell_volume=dom.voxel_volume, labels=lab)
    assert abs(union_in - labelled_in - cut).max() < 1e-12 and cut.nnz > 0


@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
@pytest.mark.parametrize("connectivity", [6, 26])
def test_stencil_with_cut_correction_equals_the_labelled_csr_operator(bc, connectivity):
    """The exact method's matrix-free stencil runs on the union of the labels plus a sparse
    correction for the cuts; it must smooth like the CSR product with the labelled matrix."""
    lab = _labels3d()
    dom = Domain.from_mask(lab > 0, labels=lab, connectivity=connectivity, affine=AFFINE)
    f = dom.from_volume(_data(lab.shape)).astype(float)
    tol = 1e-10
    runs = {}
    for kind in ("stencil", "csr"):
        smoother = ExactHeatSmoother(dom, bc=bc, operator=kind)
        out, info = smoother.apply(f, [0.5, 3.0], tol=tol)
        assert info.operator == ("voxel-stencil" if kind == "stencil" else "csr")
        runs[kind] = out
    bound = 2 * tol * np.sqrt(np.sum(f**2))
    np.testing.assert_allclose(runs["stencil"], runs["csr"], rtol=0, atol=bound)
    # the default for one signal is the stencil
    assert ExactHeatSmoother(dom, bc=bc).apply(f, 1.0)[1].operator == "voxel-stencil"


def test_labels_validation():
    lab = _labels3d()
    mask = lab > 0
    with pytest.raises(HKSmoothError, match="integer"):
        Domain.from_mask(mask, labels=lab + 0.5)
    with pytest.raises(HKSmoothError, match="integer"):
        Domain.from_mask(mask, labels=np.where(lab > 0, np.nan, 0.0))
    with pytest.raises(HKSmoothError, match="shape"):
        Domain.from_mask(mask, labels=lab[:-1])
    with pytest.raises(HKSmoothError, match="integers"):
        Domain.from_mask(mask, labels=mask)  # a boolean volume is a mask, not labels
    with pytest.raises(HKSmoothError, match="empty"):
        Domain.from_mask(mask, labels=np.zeros_like(lab))
    # whole numbers stored as floats (a label NIfTI in float32) are labels
    dom = Domain.from_mask(mask, labels=lab.astype(np.float32))
    assert dom.n_labels == 4


def test_smooth_image_label_validation():
    lab = _labels3d()
    img = _img(_data(lab.shape))
    with pytest.raises(InputDataError, match="integer"):
        smooth_image(img, sigma=1.0, labels=lab * 0.3)
    with pytest.raises(InputDataError, match="shape"):
        smooth_image(img, sigma=1.0, labels=lab[:, :, :-1])
    other = AFFINE.copy()
    other[0, 3] += 1.0
    with pytest.raises(InputDataError, match="affine"):
        smooth_image(img, sigma=1.0, labels=nib.Nifti1Image(lab, other))
    with pytest.raises(InputDataError, match="voxel domain"):
        smooth_image(img, sigma=1.0, labels=lab, domain="tet")
    with pytest.raises(InputDataError, match="nonzero label"):
        smooth_image(img, sigma=1.0, labels=lab, mask=np.pad(np.ones((1, 1, 1)), ((13, 0), (11, 0), (8, 0))))


# ------------------------------------------------------------------ (a) one solve = each label alone
@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
@pytest.mark.parametrize("method,sigma,connectivity", [("exact", 2.0, 6), ("exact", 2.0, 26), ("spectral", 6.0, 6),
                                                       ("spectral", 6.0, 26)])
def test_one_solve_equals_each_label_smoothed_alone(method, sigma, connectivity, bc):
    lab = _labels3d()
    data = _data(lab.shape)
    img = _img(data)
    tol = 1e-8 if method == "exact" else 1e-6
    opts = dict(sigma=sigma, bc=bc, method=method, tol=tol, connectivity=connectivity)
    joint = smooth_image(img, labels=nib.Nifti1Image(lab, AFFINE), **opts)
    rep = joint.hksmooth_report
    assert rep.method == method and rep.n_labels == 4 and rep.n_components == 5
    assert b"labels=4" in joint.header["descrip"].tobytes()
    out = np.asanyarray(joint.dataobj)
    for k in (1, 2, 3, 7):
        alone = np.asanyarray(smooth_image(img, mask=lab == k, **opts).dataobj)
        sel = lab == k
        np.testing.assert_allclose(out[sel], alone[sel], rtol=0, atol=_bound(data[sel], tol))
    np.testing.assert_array_equal(out[lab == 0], data[lab == 0])  # outside: the input
    # the labels matter: smoothing the union as one domain is far from this
    union = np.asanyarray(smooth_image(img, mask=lab > 0, **opts).dataobj)
    assert np.abs(union - out)[lab > 0].max() > 100 * _bound(data[lab > 0], tol)


# ------------------------------------------------------------------ (b) integrals per label (Neumann)
@pytest.mark.parametrize("connectivity", [6, 26])
def test_each_label_integral_is_conserved(connectivity):
    lab = _labels3d()
    data = _data(lab.shape, seed=SEED + 1)
    tol = 1e-8
    out = np.asanyarray(smooth_image(_img(data), sigma=3.0, labels=lab, method="exact", tol=tol,
                                     connectivity=connectivity).dataobj).astype(float)
    for k in (1, 2, 3, 7):
        sel = lab == k
        before, after = float(data[sel].astype(float).sum()), float(out[sel].sum())
        # |sum(u - K f)| <= sqrt(n_k) ||u - K f||_2 plus float32 rounding of every value
        bound = np.sqrt(sel.sum()) * _bound(data[sel], tol, runs=1) + sel.sum() * F32 * np.abs(out[sel]).max()
        assert abs(after - before) <= bound, (k, after - before, bound)
        # and the smoothing did something inside the label
        assert out[sel].std() < 0.8 * data[sel].std()
    # across the union, heat does flow between labels (so per-label conservation is not automatic)
    union = np.asanyarray(smooth_image(_img(data), sigma=3.0, mask=lab > 0, method="exact", tol=tol,
                                       connectivity=connectivity).dataobj).astype(float)
    assert abs(union[lab == 3].sum() - data[lab == 3].sum()) > 1e3 * bound


# ------------------------------------------------------------------ (c) nothing crosses
@pytest.mark.parametrize("method,sigma", [("exact", 2.0), ("spectral", 6.0)])
def test_changing_one_label_leaves_the_others_unchanged(method, sigma):
    lab = _labels3d()
    data = _data(lab.shape)
    changed = data.copy()
    rng = np.random.default_rng(SEED + 2)
    changed[lab == 3] += (50.0 * rng.standard_normal(int((lab == 3).sum()))).astype(np.float32)
    opts = dict(sigma=sigma, method=method, tol=1e-8 if method == "exact" else 1e-6, labels=lab)
    a = np.asanyarray(smooth_image(_img(data), **opts).dataobj)
    b = np.asanyarray(smooth_image(_img(changed), **opts).dataobj)
    others = (lab > 0) & (lab != 3)
    # nothing crosses, up to rounding: the exact method's stencil computes the
    # cut edges' terms and its correction subtracts them again (the CSR product
    # never reads another block); eigenvectors of eigenvalues shared by two
    # labels may mix them, and the projection cancels that to rounding.  A
    # leak would be of the order of the change (> 1, as without the cut below)
    rounding = 1e-12 * np.abs(changed).max() + 2 * F32 * np.abs(a).max()
    np.testing.assert_allclose(a[others], b[others], rtol=0, atol=rounding)
    assert np.abs(a[lab == 3] - b[lab == 3]).max() > 1.0
    # without the cut, label 3's change reaches its neighbours
    opts.pop("labels")
    u = np.asanyarray(smooth_image(_img(data), mask=lab > 0, **opts).dataobj)
    v = np.asanyarray(smooth_image(_img(changed), mask=lab > 0, **opts).dataobj)
    assert np.abs(u - v)[others].max() > 1.0


# ------------------------------------------------------------------ (d) labels touching at edges and corners
@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_labels_touching_only_diagonally_26_connectivity(bc):
    """Two labels that meet only along an edge line and at a corner: 26-neighbours across the cut
    (edge and corner offsets, whose reflected ghost edges must stay inside each label)."""
    lab = np.zeros((10, 10, 8), np.int16)
    lab[1:5, 1:5, 1:7] = 1
    lab[5:9, 5:9, 1:7] = 2  # shares only the edge line x=4|5, y=4|5 with label 1
    lab[5:7, 1:3, 1:3] = 3  # face contact with label 1 at x=4|5
    lab[7:9, 3:5, 3:5] = 4  # corner contact with label 3, edge contact with label 2
    data = _data(lab.shape, seed=SEED + 3)
    img = _img(data)
    opts = dict(sigma=1.5, bc=bc, method="exact", tol=1e-8, connectivity=26)
    plain = Domain.from_mask(lab > 0, connectivity=26)
    assert plain.n_components < 4  # 26-neighbours join the labels without the cut
    joint = smooth_image(img, labels=lab, **opts)
    assert joint.hksmooth_report.n_components == 4
    out = np.asanyarray(joint.dataobj)
    for k in (1, 2, 3, 4):
        sel = lab == k
        alone = np.asanyarray(smooth_image(img, mask=sel, **opts).dataobj)
        np.testing.assert_allclose(out[sel], alone[sel], rtol=0, atol=_bound(data[sel], 1e-8))


# ------------------------------------------------------------------ the reusable form
def test_image_smoother_with_labels_and_a_mask():
    lab = _labels3d()
    data = _data(lab.shape)
    mask = np.zeros(lab.shape, bool)
    mask[:, :8] = True  # the domain: labelled voxels inside the mask
    smoother = ImageSmoother(mask, affine=AFFINE, labels=lab, sigma=2.0, method="exact", tol=1e-8)
    assert smoother.n_labels == 4
    np.testing.assert_array_equal(smoother.mask, mask & (lab > 0))
    a = np.asanyarray(smoother.smooth(_img(data)).dataobj)
    b = np.asanyarray(smooth_image(_img(data), mask=mask, labels=lab, sigma=2.0, method="exact", tol=1e-8).dataobj)
    np.testing.assert_array_equal(a, b)
    for k in (1, 2, 3, 7):
        sel = mask & (lab == k)
        alone = np.asanyarray(smooth_image(_img(data), mask=sel, sigma=2.0, method="exact", tol=1e-8).dataobj)
        np.testing.assert_allclose(a[sel], alone[sel], rtol=0, atol=_bound(data[sel], 1e-8))
    np.testing.assert_array_equal(a[~smoother.mask], data[~smoother.mask])


def test_exported():
    assert hksmooth.smooth_image is smooth_image


# ------------------------------------------------------------------ command line
def test_cli_labels(tmp_path, capsys, monkeypatch):
    from clihelpers import list_files, run_cli, write_nifti

    monkeypatch.chdir(tmp_path)
    lab = _labels3d()
    data = _data(lab.shape)
    image = write_nifti(tmp_path / "img.nii.gz", data, AFFINE)
    labels = write_nifti(tmp_path / "aparc.nii.gz", lab, AFFINE)
    code, out, err = run_cli([image, "--fwhm", "3", "--labels", labels, "--method", "exact", "--tol", "1e-8"], capsys)
    assert code == 0, err
    result = nib.load(out.strip())
    assert b"labels=4" in result.header["descrip"].tobytes()
    ref = smooth_image(_img(data), fwhm=3.0, labels=lab, method="exact", tol=1e-8)
    np.testing.assert_array_equal(np.asanyarray(result.dataobj), np.asanyarray(ref.dataobj))
    before = list_files(tmp_path)
    bad = write_nifti(tmp_path / "prob.nii.gz", (lab * 0.3).astype(np.float32), AFFINE)
    code, out, err = run_cli([image, "--fwhm", "3", "--labels", bad, "-o", "x.nii.gz"], capsys)
    assert code == 2 and "prob.nii.gz" in err and "integer" in err
    small = write_nifti(tmp_path / "small.nii.gz", lab[:-1], AFFINE)
    code, out, err = run_cli([image, "--fwhm", "3", "--labels", small, "-o", "x.nii.gz"], capsys)
    assert code == 2 and "small.nii.gz" in err and "shape" in err
    assert list_files(tmp_path) == sorted(before + ["prob.nii.gz", "small.nii.gz"])


def test_labels_with_anisotropic_fwhm_xyz():
    """The cuts hold for the diffusion-tensor stencil of fwhm_xyz too: each label alone is the reference."""
    lab = _labels3d()
    data = _data(lab.shape, seed=SEED + 5)
    opts = dict(fwhm_xyz=(3.0, 2.0, 5.0), method="exact", tol=1e-8, connectivity=26)
    joint = smooth_image(_img(data), labels=lab, **opts)
    assert joint.hksmooth_report.n_labels == 4
    out = np.asanyarray(joint.dataobj)
    for k in (1, 2, 3, 7):
        sel = lab == k
        alone = np.asanyarray(smooth_image(_img(data), mask=sel, **opts).dataobj)
        np.testing.assert_allclose(out[sel], alone[sel], rtol=0, atol=_bound(data[sel], 1e-8))
    with pytest.raises(InputDataError, match="labels"):
        smooth_image(_img(data), to_fwhm=8.0, labels=lab)
