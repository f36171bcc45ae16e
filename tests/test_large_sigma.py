"""As sigma -> inf: the per-component mean (Neumann) or 0 (Dirichlet), for every domain and method.

Chung and Wang, Theorem 4.3.  The discrete statement is exact: under
Neumann conditions the constants of every piece are in the kernel of ``C``,
so ``K_sigma * f`` tends to the mass-weighted mean of ``f`` over each piece;
under Dirichlet conditions every eigenvalue is positive and the result tends
to 0.  The failure this guards against: a computed zero eigenvalue of 7e-19
not recognised as zero, so that ``exp(-sigma lambda_0)`` killed the constant
mode at sigma 1e20 (a zero image out, exit 0).
"""

import numpy as np
import pytest
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)

import hksmooth as hk
from hksmooth.fem.tetfem import box_tets

SIGMAS = (1e3, 1e8, 1e20, 1e300)
#: a successful run at a huge sigma warns about nothing (no numpy overflow noise)
pytestmark = pytest.mark.filterwarnings("error::RuntimeWarning")
#: the mean is exact up to the eigenvectors' accuracy (residuals ~1e-12) and the
#: decay exp(-sigma lambda_1) (below 1e-30 at sigma 1e3 on these domains)
MEAN_RTOL = 1e-8


def two_balls(n=10):
    x = np.arange(2 * n + 3)[:, None, None]
    y = np.arange(n)[None, :, None]
    z = np.arange(n)[None, None, :]
    c = (n - 1) / 2
    r2 = (y - c) ** 2 + (z - c) ** 2
    return ((x - c) ** 2 + r2 <= (n / 2) ** 2) | ((x - c - n - 3) ** 2 + r2 <= (n / 2) ** 2)


def two_spheres(icosphere):
    v1, f1 = icosphere(1.0, 2)
    v2, f2 = icosphere(0.5, 2, center=(3.0, 0.0, 0.0))
    return np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])


@pytest.fixture(scope="module")
def domains(icosphere, rectangle_mesh):
    v, t = box_tets((3, 3, 2))
    W = np.zeros((7, 7))
    for i, j, w in [(0, 1, 1.0), (1, 2, 2.0), (3, 4, 0.5), (4, 5, 1.0), (5, 3, 3.0)]:
        W[i, j] = W[j, i] = w  # two pieces and an isolated node
    return {
        "voxel, two balls": hk.Domain.from_mask(two_balls()),
        "voxel, tiny spacing": hk.Domain.from_mask(two_balls(6), spacing=1e-30),
        "surface, two spheres": hk.Domain.from_mesh(*two_spheres(icosphere)),
        "surface, open plane": hk.Domain.from_mesh(*rectangle_mesh(1.0, 1.5, 8, 9)),
        "tet box": hk.Domain.from_tets(v, t),
        "graph": hk.Domain.from_graph(W),
    }


def piece_means(dom, f, mass):
    labels = dom.component_labels
    w = mass @ np.ones(dom.n_points)  # row sums: the lumped weights of either mass
    means = np.bincount(labels, weights=w * f) / np.bincount(labels, weights=w)
    return means[labels]


@pytest.mark.parametrize("name", ["voxel, two balls", "voxel, tiny spacing", "surface, two spheres",
                                  "surface, open plane", "tet box", "graph"])
@pytest.mark.parametrize("method", ["spectral", "exact", "auto"])
def test_neumann_tends_to_the_mean_of_each_piece(domains, name, method):
    dom = domains[name]
    f = np.random.default_rng(0).standard_normal(dom.n_points) + 3.0
    expected = piece_means(dom, f, dom.mass())
    for sigma in SIGMAS:
        out, info = hk.heat_kernel_smooth(f, dom, sigma, method=method, tol=1e-11, return_info=True)
        assert np.all(np.isfinite(out))
        np.testing.assert_allclose(out, expected, rtol=MEAN_RTOL, err_msg=f"{name} {method} sigma={sigma:g}")


@pytest.mark.parametrize("name", ["voxel, two balls", "surface, open plane", "tet box"])
@pytest.mark.parametrize("method", ["spectral", "exact"])
def test_dirichlet_tends_to_zero(domains, name, method):
    dom = domains[name]
    f = np.random.default_rng(1).standard_normal(dom.n_points) + 3.0
    for sigma in SIGMAS:
        out = hk.heat_kernel_smooth(f, dom, sigma, method=method, bc="dirichlet", tol=1e-11)
        # at most the method's tolerance of the input (the exact limit is 0)
        assert np.all(np.isfinite(out)) and np.abs(out).max() <= 1e-9 * np.abs(f).max(), (name, sigma)


def test_tiny_spacing_at_unit_sigma(domains):
    """Spacing 1e-30 makes sigma = 1 astronomically large: still the mean, not 0."""
    dom = domains["voxel, tiny spacing"]
    f = np.random.default_rng(2).standard_normal(dom.n_points)
    expected = piece_means(dom, f, dom.mass())
    for method in ("spectral", "exact"):
        np.testing.assert_allclose(hk.heat_kernel_smooth(f, dom, 1.0, method=method, tol=1e-11), expected,
                                   rtol=MEAN_RTOL)


def test_single_zero_mode_basis_keeps_the_mean(domains):
    """With only the zero mode kept, its eigenvalue is 0 exactly (the old clamp compared it with itself)."""
    dom = domains["voxel, two balls"]
    basis = hk.compute_eigenbasis(dom, None, sigma=1e20)
    assert basis.n_eigs >= dom.n_components
    assert np.all(basis.eigenvalues[: dom.n_components] == 0.0)


def test_cli_huge_sigma_keeps_the_mean(tmp_path, capsys):
    nib = pytest.importorskip("nibabel")
    from hksmooth_cli.main import main

    mask = two_balls(8)
    data = np.where(mask, np.random.default_rng(3).random(mask.shape) + 1.0, 0.0).astype(np.float32)
    path = tmp_path / "ball.nii.gz"
    nib.save(nib.Nifti1Image(data, np.eye(4)), str(path))
    out = tmp_path / "out.nii.gz"
    assert main([str(path), "--sigma", "1e20", "-o", str(out)]) == 0
    res = np.asanyarray(nib.load(str(out)).dataobj)
    dom = hk.Domain.from_mask(mask)
    expected = piece_means(dom, data[mask].astype(float), dom.mass())
    np.testing.assert_allclose(res[mask], expected, rtol=1e-6)
    assert "RuntimeWarning" not in capsys.readouterr().err
