"""Surface ROIs (``--roi``, ``roi=``) and the NaN policy (``--nan exclude``) of ``hksmooth surface``.

References: the ROI output is compared with a brute-force smoothing on a mesh
built by hand from the ROI's faces (``Domain.from_mesh`` of the kept faces,
renumbered here, and a dense ``scipy.linalg.expm`` of ``-sigma M^-1 C``, the
Dirichlet boundary eliminated by hand), so neither ``submesh`` nor the
Chebyshev / Lanczos solvers are part of the reference.  The exact method runs
with ``--tol 1e-9``; its error bound is relative in the mass norm, so 1e-7 of
the data's scale bounds the pointwise difference with room to spare.
"""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest
import scipy.linalg as la

import hksmooth
from hksmooth.errors import InputDataError
from hksmooth.io import load_surface, load_vertex_data, save_surface, save_vertex_data
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import list_files as _files
from clihelpers import run_cli as _run

SEED = 20261215
SIGMA = 0.02  # unit sphere: a kernel width of about 0.3 radians, well inside the ROI


@pytest.fixture
def sphere(tmp_path, icosphere):
    """Unit icosphere (642 vertices) as GIfTI, a smooth-plus-noise signal, and a cap ROI (z < 0.5)."""
    v, f = icosphere(1.0, 3)
    rng = np.random.default_rng(SEED)
    signal = 1.0 + np.sin(3 * v[:, 0]) + 0.3 * rng.standard_normal(len(v))
    mesh = save_surface(tmp_path / "sphere.surf.gii", v, f)
    data = tmp_path / "signal.npy"
    np.save(data, signal)
    return mesh, data, v, f, signal, v[:, 2] < 0.5


def hand_built_reference(v, f, values, roi, sigma, bc="neumann"):
    """Dense heat-kernel smoothing on the mesh of the faces with all three vertices in ``roi``.

    Returns ``(full, index)``: ``full`` equals ``values`` except on the kept
    vertices ``index``, where it is ``expm(-sigma M^-1 C) values`` (Dirichlet:
    on the free vertices, zero on the boundary).
    """
    kept = f[roi[f].all(axis=1)]
    index = np.unique(kept)
    renumber = -np.ones(len(v), dtype=int)
    renumber[index] = np.arange(index.size)
    dom = hksmooth.Domain.from_mesh(v[index], renumber[kept])
    ops = dom.operators("neumann")
    C, M = ops.stiffness.toarray(), ops.mass.toarray()  # consistent P1 mass: the default of a mesh
    u = values[index].astype(float)
    if bc == "neumann":
        out = la.expm(-sigma * la.solve(M, C)) @ u
    else:
        free = np.flatnonzero(~dom.boundary)
        out = np.zeros_like(u)
        out[free] = la.expm(-sigma * la.solve(M[np.ix_(free, free)], C[np.ix_(free, free)])) @ u[free]
    full = values.astype(float).copy()
    full[index] = out
    return full, index, dom


# ------------------------------------------------------------- the reference
@pytest.mark.parametrize("bc", ["neumann", "dirichlet"])
def test_roi_equals_smoothing_on_a_hand_built_mesh_of_the_roi(sphere, tmp_path, capsys, bc):
    mesh, data, v, f, signal, cap = sphere
    roi = tmp_path / "roi.npy"
    np.save(roi, cap)
    out = tmp_path / "out.npy"
    code, _, err = _run(["surface", mesh, "--data", data, "--roi", roi, "--sigma", SIGMA, "--bc", bc,
                         "--method", "exact", "--tol", "1e-9", "-o", out], capsys)
    assert code == 0, err
    got = np.load(out)
    ref, index, dom = hand_built_reference(v, f, signal, cap, SIGMA, bc)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-7 * np.abs(signal).max())
    outside = np.setdiff1d(np.arange(len(v)), index)
    assert outside.size > 100 and np.array_equal(got[outside], signal[outside])  # bit for bit
    assert np.max(np.abs(got[index] - signal[index])) > 0.1  # and the inside was smoothed
    if bc == "neumann":  # the insulated border conserves the mass-weighted integral over the ROI
        M = dom.operators().mass
        assert np.sum(M @ got[index]) == pytest.approx(np.sum(M @ signal[index]), rel=1e-9)
    else:  # the zero is on the ROI's border
        assert np.all(got[index[dom.boundary]] == 0)


def test_roi_spectral_equals_exact(sphere, tmp_path, capsys):
    """The ROI path is the same for both methods (spectral with a full basis of the sub-surface)."""
    mesh, data, v, f, signal, cap = sphere
    roi = tmp_path / "roi.npy"
    np.save(roi, cap)
    results = []
    for method in ("spectral", "exact"):
        out = tmp_path / f"{method}.npy"
        code, _, err = _run(["surface", mesh, "--data", data, "--roi", roi, "--sigma", SIGMA, "--method", method,
                             "--tol", "1e-9", "-o", out], capsys)
        assert code == 0, err
        results.append(np.load(out))
    np.testing.assert_allclose(results[0], results[1], rtol=0, atol=1e-6)


def test_values_outside_the_roi_never_enter(sphere):
    """Changing the data outside the ROI (the medial wall) leaves the smoothed ROI unchanged."""
    _, _, v, f, signal, cap = sphere
    dom = hksmooth.Domain.from_mesh(v, f)
    a = hksmooth.smooth_surface(signal, dom, SIGMA, roi=cap)
    wall = signal.copy()
    wall[~cap] = 1e3
    b = hksmooth.smooth_surface(wall, dom, SIGMA, roi=cap)
    np.testing.assert_array_equal(a[cap], b[cap])
    # without the ROI the wall's values do flow in
    c = hksmooth.smooth_surface(wall, dom, SIGMA)
    assert np.max(np.abs(c[cap] - a[cap])) > 1.0


# ------------------------------------------------------------- ROI formats
def _write_freesurfer_label(path, index, v):
    lines = ["#!ascii label, from hksmooth tests", str(len(index))]
    lines += [f"{i} {v[i, 0]:.3f} {v[i, 1]:.3f} {v[i, 2]:.3f} 0.000000" for i in index]
    path.write_text("\n".join(lines) + "\n")
    return path


def _write_gifti(path, array, intent):
    img = nib.gifti.GiftiImage()
    if intent == "NIFTI_INTENT_LABEL":
        table = nib.gifti.GiftiLabelTable()
        for key, name in ((0, "???"), (1, "cortex"), (2, "insula")):
            lab = nib.gifti.GiftiLabel(key=key)
            lab.label = name
            table.labels.append(lab)
        img.labeltable = table
    img.add_gifti_data_array(nib.gifti.GiftiDataArray(array, intent=intent))
    nib.save(img, str(path))
    return path


def test_every_roi_format_gives_the_same_result(sphere, tmp_path, capsys):
    mesh, data, v, f, signal, cap = sphere
    index = np.flatnonzero(cap)
    labels = np.where(cap, np.where(v[:, 0] > 0, 1, 2), 0).astype(np.int32)  # two nonzero keys
    rois = {
        "lh.cortex.label": _write_freesurfer_label(tmp_path / "lh.cortex.label", index, v),
        "label.gii": _write_gifti(tmp_path / "roi.label.gii", labels, "NIFTI_INTENT_LABEL"),
        "shape.gii": _write_gifti(tmp_path / "roi.shape.gii", cap.astype(np.float32) * 2.5, "NIFTI_INTENT_SHAPE"),
        "bool.npy": tmp_path / "bool.npy",
        "01.npy": tmp_path / "01.npy",
        "index.npy": tmp_path / "index.npy",
    }
    np.save(rois["bool.npy"], cap)
    np.save(rois["01.npy"], cap.astype(np.uint8))
    np.save(rois["index.npy"], index[::-1].astype(np.int32))  # any order
    dom = hksmooth.Domain.from_mesh(v, f)
    ref = hksmooth.smooth_surface(signal, dom, SIGMA, roi=cap)
    for name, roi in rois.items():
        out = tmp_path / f"out_{name.replace('.', '_')}.npy"
        code, _, err = _run(["surface", mesh, "--data", data, "--roi", roi, "--sigma", SIGMA, "-o", out], capsys)
        assert code == 0, (name, err)
        np.testing.assert_allclose(np.load(out), ref, rtol=0, atol=1e-9, err_msg=name)


def test_roi_nonzero_is_nonzero_in_any_column(sphere, tmp_path, capsys):
    """``--roi nonzero`` with two columns: a vertex is outside only when it is zero in both."""
    mesh, _, v, f, signal, cap = sphere
    two = np.column_stack([signal, 2 * signal])
    two[~cap] = 0.0
    half = np.flatnonzero(cap)[::2]
    two[half, 0] = 0.0  # zero in one column only: still inside
    data = tmp_path / "two.npy"
    np.save(data, two)
    out = tmp_path / "out.npy"
    code, _, err = _run(["surface", mesh, "--data", data, "--roi", "nonzero", "--sigma", SIGMA, "-o", out], capsys)
    assert code == 0, err
    dom = hksmooth.Domain.from_mesh(v, f)
    np.testing.assert_allclose(np.load(out), hksmooth.smooth_surface(two, dom, SIGMA, roi=cap), rtol=0, atol=1e-9)
    assert np.array_equal(np.load(out)[~cap], two[~cap])


def test_an_roi_vertex_on_no_kept_face_keeps_its_value_and_is_counted(sphere, tmp_path, capsys):
    mesh, data, v, f, signal, cap = sphere
    lone = int(np.argmax(v[:, 2]))  # the north pole: far inside the excluded cap, none of its neighbours in the ROI
    roi_mask = cap.copy()
    roi_mask[lone] = True
    roi = tmp_path / "roi.npy"
    np.save(roi, roi_mask)
    out = tmp_path / "out.npy"
    code, _, err = _run(["surface", mesh, "--data", data, "--roi", roi, "--sigma", SIGMA, "--method", "exact",
                         "--tol", "1e-9", "-o", out], capsys)
    assert code == 0, err
    assert "1 ROI vertices lie on no triangle" in err
    got = np.load(out)
    assert got[lone] == signal[lone]
    ref, _, _ = hand_built_reference(v, f, signal, cap, SIGMA)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-7 * np.abs(signal).max())


def test_a_bow_tie_vertex_of_the_roi_is_left_out_and_counted(sphere, tmp_path, capsys):
    """An ROI whose triangles meet only at a vertex p (opposite neighbours of p removed): p keeps its value."""
    mesh, data, v, f, signal, cap = sphere
    dom = hksmooth.Domain.from_mesh(v, f)
    p = int(np.argmin(v[:, 2]))  # south pole, inside the cap ROI
    around = f[(f == p).any(axis=1)]
    assert len(around) in (5, 6)
    # the ring of p in order: walk the fan
    ring = [int(next(x for x in around[0] if x != p))]
    while len(ring) < len(around):
        last = ring[-1]
        nxt = [int(x) for t in around if last in t for x in t if x not in (p, last) and x not in ring]
        ring.append(nxt[0])
    roi_mask = cap.copy()
    roi_mask[[ring[0], ring[len(ring) // 2]]] = False  # two opposite neighbours: two fans remain at p
    with pytest.raises(hksmooth.MeshError, match="non-manifold vertices"):
        dom.submesh(roi_mask)  # what the ROI would give as it is
    roi = tmp_path / "roi.npy"
    np.save(roi, roi_mask)
    out = tmp_path / "out.npy"
    code, _, err = _run(["surface", mesh, "--data", data, "--roi", roi, "--sigma", SIGMA, "--method", "exact",
                         "--tol", "1e-9", "-o", out], capsys)
    assert code == 0, err
    assert "1 ROI vertices are left out where the ROI's triangles meet only at a vertex" in err
    got = np.load(out)
    assert got[p] == signal[p]
    without_p = roi_mask.copy()
    without_p[p] = False
    ref, _, _ = hand_built_reference(v, f, signal, without_p, SIGMA)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-7 * np.abs(signal).max())


# ------------------------------------------------------------- bad ROIs
@pytest.mark.parametrize(
    "make, message",
    [
        (lambda n: np.ones(n - 3, dtype=bool), "the ROI mask has 639 entries, the surface has 642 vertices"),
        (lambda n: np.zeros(n, dtype=bool), "the ROI is empty"),
        (lambda n: np.array([0, 5, n + 7]), "ROI vertex indices must lie in [0, 641]"),
        (lambda n: np.array([0.5, 1.5]), "neither a 0/1 mask of the 642 vertices nor integer vertex indices"),
    ],
)
def test_bad_rois_are_refused_before_any_work(sphere, tmp_path, capsys, make, message):
    mesh, data, v, f, signal, cap = sphere
    roi = tmp_path / "bad.npy"
    np.save(roi, make(len(v)))
    before = _files(tmp_path)
    code, _, err = _run(["surface", mesh, "--data", data, "--roi", roi, "--sigma", SIGMA], capsys)
    assert code == 2 and f"roi {roi}" in err and message in err, err
    assert _files(tmp_path) == before


def test_roi_files_that_are_not_rois_are_refused(sphere, tmp_path, capsys):
    mesh, data, v, f, signal, cap = sphere
    two = nib.gifti.GiftiImage()
    for _ in range(2):
        two.add_gifti_data_array(nib.gifti.GiftiDataArray(cap.astype(np.float32), intent="NIFTI_INTENT_SHAPE"))
    nib.save(two, str(tmp_path / "two.shape.gii"))
    (tmp_path / "roi.txt").write_text("1\n2\n")
    for roi, message in ((mesh, "a surface file (POINTSET / TRIANGLE arrays)"),
                         (tmp_path / "two.shape.gii", "2 data arrays; an ROI file holds one"),
                         (tmp_path / "roi.txt", "unknown ROI format")):
        code, _, err = _run(["surface", mesh, "--data", data, "--roi", roi, "--sigma", SIGMA], capsys)
        assert code == 2 and f"roi {roi}" in err and message in err, err


def test_roi_nonzero_of_all_zero_data_is_an_error(sphere, tmp_path, capsys):
    mesh, _, v, *_ = sphere
    data = tmp_path / "zeros.npy"
    np.save(data, np.zeros(len(v)))
    code, _, err = _run(["surface", mesh, "--data", data, "--roi", "nonzero", "--sigma", SIGMA], capsys)
    assert code == 2 and "every value is zero, the ROI is empty" in err


def test_library_roi_errors(sphere):
    _, _, v, f, signal, cap = sphere
    dom = hksmooth.Domain.from_mesh(v, f)
    with pytest.raises(InputDataError, match="roi must be a vertex mask"):
        hksmooth.smooth_surface(signal, dom, SIGMA, roi="zero")
    with pytest.raises(InputDataError, match="nan must be one of"):
        hksmooth.smooth_surface(signal, dom, SIGMA, nan="ignore")
    with pytest.raises(InputDataError, match="ROI vertex indices must lie in"):
        hksmooth.smooth_surface(signal, dom, SIGMA, roi=[-1, 3])


# ------------------------------------------------------------- NaN
def test_nan_exclude_is_the_roi_of_the_finite_vertices(sphere, tmp_path, capsys):
    mesh, _, v, f, signal, cap = sphere
    nan_data = signal.copy()
    rng = np.random.default_rng(SEED + 1)
    # 25 holes, each at edge distance >= 3 from the others, so that removing them pinches no vertex (a bow tie,
    # tested below)
    far = np.ones(len(v), dtype=bool)
    holes = []
    for i in rng.permutation(len(v)):
        if far[i] and len(holes) < 25:
            holes.append(i)
            start = np.zeros(len(v), dtype=bool)
            start[i] = True
            for ring in _rings(f, start, 2):
                far &= ~ring
            far[i] = False
    holes = np.array(holes)
    assert holes.size == 25
    nan_data[holes[:20]] = np.nan
    nan_data[holes[20:]] = np.inf
    data = save_vertex_data(tmp_path / "holes.func.gii", nan_data, names=["holes"])
    out = tmp_path / "out.npy"
    # default: error, naming the count and the fix; nothing written
    code, _, err = _run(["surface", mesh, "--data", data, "--sigma", SIGMA, "-o", out], capsys)
    assert code == 2 and "25 vertices have NaN or Inf" in err and not out.exists()
    code, _, err = _run(["surface", mesh, "--data", data, "--nan", "exclude", "--sigma", SIGMA, "--method", "exact",
                         "--tol", "1e-9", "-o", out], capsys)
    assert code == 0, err
    assert "25 vertices with NaN or Inf values are left out of the domain" in err
    got = np.load(out)
    finite = np.isfinite(nan_data)
    assert np.array_equal(np.isnan(got), np.isnan(nan_data)) and np.array_equal(np.isinf(got), np.isinf(nan_data))
    stored = load_vertex_data(data, allow_nonfinite=True).values  # the float32 values as written
    ref, index, _ = hand_built_reference(v, f, np.where(finite, stored, 0.0), finite, SIGMA)
    np.testing.assert_allclose(got[finite], ref[finite], rtol=0, atol=1e-7 * np.abs(signal).max())


def test_nan_outside_the_roi_is_allowed_and_inside_is_refused(sphere, tmp_path, capsys):
    mesh, _, v, f, signal, cap = sphere
    walled = np.where(cap, signal, np.nan)  # a NaN medial wall
    data = tmp_path / "walled.npy"
    np.save(data, walled)
    roi = tmp_path / "roi.npy"
    np.save(roi, cap)
    out = tmp_path / "out.npy"
    code, _, err = _run(["surface", mesh, "--data", data, "--roi", roi, "--sigma", SIGMA, "-o", out], capsys)
    assert code == 0, err
    got = np.load(out)
    assert np.isnan(got[~cap]).all() and np.isfinite(got[cap]).all()
    walled[np.flatnonzero(cap)[3]] = np.nan
    np.save(data, walled)
    code, _, err = _run(["surface", mesh, "--data", data, "--roi", roi, "--sigma", SIGMA, "-o", out, "--force"],
                        capsys)
    assert code == 2 and "1 vertices inside the ROI have NaN or Inf" in err and "--nan exclude" in err


# ------------------------------------------------------------- fsaverage5: the acceptance check
def _rings(faces, start, n_rings):
    """Vertex sets at edge distance 1..n_rings from the ``start`` mask."""
    seen = start.copy()
    rings = []
    for _ in range(n_rings):
        near = np.zeros_like(start)
        near[faces[seen[faces].any(axis=1)].ravel()] = True
        rings.append(near & ~seen)
        seen |= near
    return rings


def test_fsaverage5_medial_wall_stays_and_pulls_no_zeros_into_the_cortex(tmp_path, capsys):
    """``hksmooth surface pial_left --data thick_left --roi nonzero --fwhm 10``.

    The 263 zeros of the medial wall keep their values; the cortex next to
    them is not pulled towards 0 (the ROI result is what the brute-force
    ROI-restricted smoothing gives, and higher than the unrestricted one,
    whose zeros diffuse in); the mass-weighted integral over the ROI is kept.
    """
    pytest.importorskip("nilearn")
    from nilearn import datasets

    fs = datasets.fetch_surf_fsaverage("fsaverage5")  # bundled with nilearn: no download
    outs = {}
    for name, extra in (("roi", ["--roi", "nonzero"]), ("plain", [])):
        outs[name] = tmp_path / f"{name}.npy"
        code, _, err = _run(["surface", fs["pial_left"], "--data", fs["thick_left"], *extra, "--fwhm", "10",
                             "-o", outs[name]], capsys)
        assert code == 0, err
        if name == "roi":
            assert "2 ROI vertices lie on no triangle" in err  # two cortex vertices touch the wall only
    v, f = load_surface(fs["pial_left"])
    thick = load_vertex_data(fs["thick_left"]).values
    with_roi, without = np.load(outs["roi"]), np.load(outs["plain"])
    wall = thick == 0
    assert int(wall.sum()) == 263
    assert np.max(np.abs(with_roi[wall] - thick[wall])) == 0.0
    assert np.max(np.abs(without[wall])) > 0.25  # without the ROI the wall is smoothed too (measured 0.56 mm)
    ring1, ring2 = _rings(f, wall, 2)
    # thickness tapers to ~0 at the wall (input mean 0.055 mm on ring 1); the wall's zeros pull the unrestricted
    # result down (measured: ring 1 0.287 mm without the ROI, 0.492 mm with it; ring 2 0.649 vs 0.742)
    assert np.mean(with_roi[ring1]) > np.mean(without[ring1]) + 0.15
    assert np.mean(with_roi[ring2]) > np.mean(without[ring2]) + 0.05
    # conservation over the ROI's sub-surface (Neumann on its border), to the method's error: the exact method's
    # bound is ||e||_M <= tol ||f||_M (tol 1e-6), so |integral of e| <= ||1||_M tol ||f||_M (Cauchy-Schwarz);
    # measured: relative change -8.0e-7 against a bound of 1.03e-6
    dom = hksmooth.Domain.from_mesh(v, f)
    sub, index = dom.submesh(~wall)
    M = sub.operators().mass
    f_in = thick[index]
    bound = 1e-6 * np.sqrt(np.sum(M @ np.ones_like(f_in)) * (f_in @ (M @ f_in)))
    assert abs(np.sum(M @ with_roi[index]) - np.sum(M @ f_in)) <= bound
    # without the ROI the cortex loses part of its integral to the wall
    assert np.sum(M @ without[index]) < (1 - 1e-3) * np.sum(M @ thick[index])
