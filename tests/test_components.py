"""Connected components from the zero Neumann eigenvalue and the large-sigma limit (Theorem 4.3)."""

from __future__ import annotations

import time
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
from scipy import ndimage

import hksmooth
from hksmooth.analysis import components as comp
from hksmooth import find_components, mask_components
from hksmooth.analysis.components import ComponentMismatchError, canonical_labels
from hksmooth.errors import InputDataError

DATA = Path(__file__).resolve().parents[1] / "examples" / "data"
STRUCTURE = {6: 1, 18: 2, 26: 3}


def _ndimage_labels(mask, connectivity):
    rank = STRUCTURE.get(connectivity, {4: 1, 8: 2}.get(connectivity))
    lab, n = ndimage.label(mask, structure=ndimage.generate_binary_structure(mask.ndim, rank))
    return lab, n


@pytest.fixture(scope="module")
def vessels():
    img = nib.load(str(DATA / "vessels_mask.nii.gz"))
    return np.asanyarray(img.dataobj).astype(bool), img.affine


@pytest.mark.parametrize("connectivity", [6, 18, 26])
def test_vessel_sample_has_seven_pieces_by_every_method(vessels, connectivity):
    mask, affine = vessels
    res = mask_components(mask, connectivity=connectivity, affine=affine)
    assert res.n_components == res.n_zero_eigenvalues == res.n_smoothed_groups == res.n_reference == 7
    assert res.reference == "scipy.ndimage.label"
    lab, n = _ndimage_labels(mask, connectivity)
    assert n == 7
    np.testing.assert_array_equal(res.label_volume(), lab)  # same numbering (raster order)
    np.testing.assert_array_equal(res.sizes, np.bincount(lab[mask])[0:][1:])
    assert res.decay < 1e-12 and res.sigma >= 1e4
    assert np.all(res.eigenvalues[:7] == 0) and res.first_nonzero_eigenvalue > 1e-3
    assert res.connectivity == connectivity
    assert "7 connected component(s)" in res.summary()


def _two_cubes(touch: str) -> np.ndarray:
    m = np.zeros((8, 8, 8), bool)
    m[1:4, 1:4, 1:4] = True
    if touch == "corner":
        m[4:7, 4:7, 4:7] = True  # shares one vertex
    else:
        m[4:7, 4:7, 1:4] = True  # shares one edge
    return m


@pytest.mark.parametrize(
    "touch, expected", [("corner", {6: 2, 18: 2, 26: 1}), ("edge", {6: 2, 18: 1, 26: 1})]
)
def test_diagonal_contact_depends_on_connectivity(touch, expected):
    m = _two_cubes(touch)
    for conn, n_expected in expected.items():
        res = mask_components(m, connectivity=conn)
        lab, n = _ndimage_labels(m, conn)
        assert res.n_components == n == n_expected
        assert res.n_zero_eigenvalues == res.n_smoothed_groups == n_expected
        np.testing.assert_array_equal(res.label_volume(), lab)


def test_diagonal_contact_in_2d():
    m = np.zeros((6, 6), bool)
    m[0:3, 0:3] = True
    m[3:6, 3:6] = True
    assert mask_components(m, connectivity=4).n_components == 2
    assert mask_components(m, connectivity=8).n_components == 1


def test_large_sigma_limit_is_the_piece_mean(vessels):
    """Theorem 4.3: K_sigma * f -> mean of f over each piece."""
    mask, affine = vessels
    d = hksmooth.Domain.from_mask(mask, affine=affine)
    basis = hksmooth.compute_eigenbasis(d, 12, low_modes=True)
    f = d.points[:, 0] + np.random.default_rng(0).standard_normal(d.n_points)
    smoothed = hksmooth.heat_kernel_smooth(f, basis, 1e4)
    labels = d.component_labels
    means = np.bincount(labels, weights=f) / np.bincount(labels)
    np.testing.assert_allclose(smoothed, means[labels], rtol=0, atol=1e-9)


def test_tens_of_thousands_of_voxels():
    """A 29k-voxel mask with 9 pieces of very different sizes, in a few seconds."""
    m = np.zeros((48, 48, 40), bool)
    zz, yy, xx = np.meshgrid(np.arange(48), np.arange(48), np.arange(40), indexing="ij")
    m |= ((zz - 20) ** 2 + (yy - 20) ** 2 + (xx - 20) ** 2) <= 17**2  # ball, ~20.6k voxels
    m[39:43, 2:46, 2:38] = True  # slab, ~6.3k
    m[45:47, 2:30, 2:38] = True  # plate, ~2k
    for i in range(6):  # small cubes, 3 voxels apart
        m[45:47, 33:35, 2 + 5 * i : 4 + 5 * i] = True
    assert m.sum() > 20000
    t0 = time.perf_counter()
    res = mask_components(m, connectivity=26)
    elapsed = time.perf_counter() - t0
    lab, n = _ndimage_labels(m, 26)
    assert res.n_components == n == 9
    np.testing.assert_array_equal(res.label_volume(), lab)
    assert elapsed < 30


def test_surface_and_graph_domains(icosphere):
    v1, f1 = icosphere(1.0, 2)
    v2, f2 = icosphere(0.5, 1, center=(3.0, 0.0, 0.0))
    v = np.vstack([v1, v2])
    f = np.vstack([f1, f2 + len(v1)])
    res = find_components(hksmooth.Domain.from_mesh(v, f))
    assert res.n_components == 2 and res.reference == "scipy.sparse.csgraph"
    np.testing.assert_array_equal(res.sizes, [len(v1), len(v2)])
    # a path graph of 3 nodes plus 2 isolated nodes
    W = np.zeros((5, 5))
    W[0, 1] = W[1, 0] = W[1, 2] = W[2, 1] = 1.0
    g = find_components(hksmooth.Domain.from_graph(W))
    assert g.n_components == 3
    np.testing.assert_array_equal(g.labels, [0, 0, 0, 1, 2])


def test_disagreement_is_an_error(monkeypatch, vessels):
    mask, affine = vessels
    d = hksmooth.Domain.from_mask(mask, affine=affine)
    real = comp.compute_eigenbasis

    def one_zero_mode_lost(domain, k, **kw):
        b = real(domain, k, **kw)
        keep = np.arange(1, b.n_eigs)
        return hksmooth.Eigenbasis(
            eigenvalues=b.eigenvalues[keep],
            eigenfunctions=b.eigenfunctions[:, keep],
            mass=b.mass,
            bc=b.bc,
            residuals=b.residuals[keep],
            lumped=b.lumped,
            domain=b.domain,
        )

    monkeypatch.setattr(comp, "compute_eigenbasis", one_zero_mode_lost)
    with pytest.raises(ComponentMismatchError, match="zero eigenvalues 6.*scipy.ndimage.label 7"):
        find_components(d)
    monkeypatch.undo()

    real_ref = comp.reference_labels

    def merged(domain):  # a graph search that (wrongly) joins pieces 0 and 1
        lab, name = real_ref(domain)
        lab = lab.copy()
        lab[lab == 1] = 0
        return canonical_labels(lab), name

    monkeypatch.setattr(comp, "reference_labels", merged)
    with pytest.raises(ComponentMismatchError, match="disagree"):
        find_components(d)


def test_sigma_too_small_is_refused(vessels):
    mask, affine = vessels
    with pytest.raises(InputDataError, match="too small for the large-bandwidth limit"):
        mask_components(mask, affine=affine, sigma=10.0)
    res = mask_components(mask, affine=affine, sigma=2e4)
    assert res.sigma == 2e4 and res.n_components == 7


def test_exact_smoothing_path(vessels):
    mask, affine = vessels
    res = find_components(hksmooth.Domain.from_mask(mask, affine=affine), method="exact")
    assert res.n_components == 7 and res.smoothing_method == "exact"


def test_canonical_labels():
    np.testing.assert_array_equal(canonical_labels([5, 5, 2, 9, 2]), [0, 0, 1, 2, 1])


# ------------------------------------- weakly linked graphs (issue 24: the zero thresholds)
@pytest.mark.parametrize("m, c", [(3, 5e-8), (5, 5e-8), (3, 1e-8), (10, 2e-8), (50, 5e-8)])
@pytest.mark.parametrize("zero_modes", ["shift-invert", "coarse"])
def test_weakly_linked_paths_are_one_piece_or_refused(m, c, zero_modes):
    """Two paths of m unit edges joined by one edge of weight c (1e-8 to 5e-8) times the stiffness scale:
    one connected piece whose lambda_1 (about 2 c scale / m, here from a dense eigvalsh) is far below every
    other eigenvalue.  Above NONZERO_RTOL times the scale it must be counted as one piece; between
    ZERO_RTOL and NONZERO_RTOL it cannot be told from 0 and must be refused with ConvergenceError, never
    counted as two.  Mutants that multiplied a zero threshold by 100 (the components' zero_tol, the coarse
    count's, eigen.ZERO_RTOL) counted two zero eigenvalues and raised a mismatch (or the coarse kernel's
    residual check) instead."""
    from hksmooth.errors import ConvergenceError

    n = 2 * m
    W = np.zeros((n, n))
    idx = np.arange(m - 1)
    for off in (0, m):
        W[off + idx, off + idx + 1] = W[off + idx + 1, off + idx] = 1.0
    scale0 = float(np.mean(W.sum(axis=1)))  # the stiffness scale before the weak edge (the mean degree)
    W[m - 1, m] = W[m, m - 1] = c * scale0
    dom = hksmooth.Domain.from_graph(W, points=np.column_stack([np.arange(n, dtype=float), np.zeros(n)]))
    scale = dom.stiffness_scale
    lam1 = float(np.linalg.eigvalsh(dom.stiffness().toarray())[1]) / scale
    # the documented thresholds (ZERO_RTOL 1e-10, NONZERO_RTOL 1e-8), written out: a test that read the
    # constants would move with a mutated one
    assert 2e-10 < lam1 and not 0.8e-8 < lam1 < 1.25e-8  # well inside one of the two regimes
    if lam1 > 1e-8:
        res = find_components(dom, zero_modes=zero_modes)
        assert res.n_components == 1 and res.n_zero_eigenvalues == 1
        np.testing.assert_array_equal(res.labels, 0)
    else:
        with pytest.raises(ConvergenceError, match="too close to 0"):
            find_components(dom, zero_modes=zero_modes)
