"""Designs and contrasts by name, the GLM against nilearn's permuted_ols, and the glm / ttest --paired / --tfce CLI."""

from __future__ import annotations

import nibabel as nib
import numpy as np
import pytest
from scipy import stats

import hksmooth
from hksmooth import design_from_columns, glm_contrast, load_design, parse_contrast, permutation_test
from hksmooth.errors import InputDataError
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import list_files as _files
from clihelpers import run_cli as _run
from clihelpers import write_nifti

SEED = 20261216


# ------------------------------------------------------------------ contrasts and designs
def test_contrast_expressions():
    cols = ["intercept", "age", "group", "control", "a_2"]
    np.testing.assert_array_equal(parse_contrast("group - control", cols), [0, 0, 1, -1, 0])
    np.testing.assert_array_equal(parse_contrast("age", cols), [0, 1, 0, 0, 0])
    np.testing.assert_allclose(parse_contrast("0.5*group + 0.5*control - a_2", cols), [0, 0, 0.5, 0.5, -1])
    np.testing.assert_allclose(parse_contrast(" -2e-1 * age / 2 + age + 3 * 2 * a_2", cols), [0, 0.9, 0, 0, 6])
    np.testing.assert_allclose(parse_contrast("- -group", cols), [0, 0, 1, 0, 0])


@pytest.mark.parametrize(
    "expr, message",
    [
        ("sex", "unknown name 'sex'; the design's columns are intercept, age, group"),
        ("age*group", "products of columns"),
        ("3", "without a column name"),
        ("age +", "ends with an operator"),
        ("age group", "missing operator"),
        ("age / group", "cannot divide"),
        ("age / 0", "division by zero"),
        ("age - age", "all coefficients are zero"),
        ("__import__('os')", "unexpected character"),
        ("", "empty"),
    ],
)
def test_bad_contrasts_are_refused(expr, message):
    with pytest.raises(InputDataError, match=message.replace("(", r"\(").replace("*", r"\*")):
        parse_contrast(expr, ["intercept", "age", "group"])


def test_design_tables(tmp_path):
    (tmp_path / "d.tsv").write_text("age\tgroup\tcontrol\n30\t1\t0\n41.5\t0\t1\n# a comment\n\n25\t1\t0\n")
    d = load_design(tmp_path / "d.tsv")
    # group + control is constant: no intercept is added
    assert d.columns == ("age", "group", "control") and not d.intercept_added
    np.testing.assert_array_equal(d.matrix, [[30, 1, 0], [41.5, 0, 1], [25, 1, 0]])
    (tmp_path / "e.tsv").write_text("age\tgroup\n30\t1\n41\t0\n25\t1\n")
    e = load_design(tmp_path / "e.tsv")
    assert e.columns == ("intercept", "age", "group") and e.intercept_added
    np.testing.assert_array_equal(e.matrix[:, 0], 1.0)
    assert load_design(tmp_path / "e.tsv", intercept=False).columns == ("age", "group")
    np.testing.assert_array_equal(e.contrast("group"), [0, 0, 1])
    (tmp_path / "c.csv").write_text("age,ones\n1,1\n2,1\n")
    assert load_design(tmp_path / "c.csv").columns == ("age", "ones")  # a constant column is an intercept
    for text, message in [
        ("age\tsex\n30\tF\n41\tM\n", "column 'sex' is not numeric .*indicator columns"),
        ("age\tsex\n30\t1\n41\tn/a\n", "line 3, column 'sex': missing value"),
        ("age\tsex\n30\t1\t2\n41\t0\n", "line 2 has 3 values, the header has 2"),
        ("age\tage\n30\t1\n", "name every column once"),
        ("age\n", "header row and one row per subject"),
    ]:
        (tmp_path / "bad.tsv").write_text(text)
        with pytest.raises(InputDataError, match="bad.tsv: .*" + message):
            load_design(tmp_path / "bad.tsv")
    with pytest.raises(InputDataError, match="not numeric"):
        design_from_columns({"sex": np.array(["F", "M"])})


# ------------------------------------------------------------------ against nilearn
def _nilearn_permuted_ols():
    from nilearn.mass_univariate import permuted_ols  # a test extra (pyproject [test]): required, never skipped

    return permuted_ols


@pytest.mark.parametrize("coding", ["covariates", "cell means"])
def test_glm_matches_nilearn_permuted_ols(coding):
    """t equals nilearn's to 1e-8; FWER p-values agree within the Monte Carlo error of 2 x 4000 permutations.

    Both are Freedman-Lane (nilearn permutes the tested variable and the
    confounds against the residualised data; by Frisch-Waugh-Lovell that is
    the permutation of the nuisance residuals), with independent random
    permutations, so the difference of the two p-values at a point has
    standard deviation ``sqrt(2 p (1 - p) / 4000)``; the bound is 5 of them
    plus one step ``1 / 4001`` of each.
    """
    permuted_ols = _nilearn_permuted_ols()
    rng = np.random.default_rng(SEED)
    N, n = 24, 60
    age = rng.uniform(20, 70, N)
    group = (np.arange(N) % 2).astype(float)
    Y = rng.standard_normal((N, n)) + 0.05 * age[:, None] * rng.uniform(0, 1, n) + 2.0 * group[:, None] * (
        np.arange(n) < 10)
    if coding == "covariates":
        design = design_from_columns({"age": age, "group": group})
        assert design.intercept_added
        c = design.contrast("group")
        confounds = age[:, None]
    else:  # group and control indicators: the constant is in their span, no intercept added
        design = design_from_columns({"group": group, "control": 1 - group, "age": age})
        assert not design.intercept_added
        c = design.contrast("group - control")
        confounds = age[:, None]
    ours = permutation_test(Y, design.matrix, c, n_perm=4000, seed=3)
    ref = permuted_ols(group[:, None], Y, confounding_vars=confounds, model_intercept=True, n_perm=4000,
                       two_sided_test=True, random_state=7, n_jobs=1, verbose=0)
    t_ref = ref["t"].ravel()
    np.testing.assert_allclose(ours.t, t_ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(ours.t, glm_contrast(Y, design.matrix, c).t, rtol=1e-10)
    p_ref = 10.0 ** -ref["logp_max_t"].ravel()
    p_mid = 0.5 * (ours.p_fwer + p_ref)
    tol = 5 * np.sqrt(2 * p_mid * (1 - p_mid) / 4000) + 2 / 4001
    assert np.all(np.abs(ours.p_fwer - p_ref) <= tol), np.max(np.abs(ours.p_fwer - p_ref) - tol)
    assert np.median(ours.p_fwer[:10]) < 0.05 and ours.df == N - 3


# ------------------------------------------------------------------ command line
def _affine():
    aff = np.diag([2.0, 2.0, 2.5, 1.0])
    aff[:3, 3] = (-20.0, -18.0, 4.0)
    return aff


@pytest.fixture
def cohort(tmp_path):
    """8 subjects on a small 3D mask; subjects with group = 1 have an effect in a block, and age adds a trend."""
    rng = np.random.default_rng(SEED + 1)
    shape = (9, 8, 4)
    mask = np.zeros(shape, np.uint8)
    mask[1:8, 1:7, :] = 1
    block = np.zeros(shape, bool)
    block[2:5, 2:5, :] = True
    group = np.array([1, 0, 1, 0, 1, 0, 1, 0])
    age = np.array([30, 41, 52, 28, 60, 45, 35, 50], float)
    paths = []
    for i in range(8):
        d = rng.standard_normal(shape) + 0.02 * age[i] + 2.5 * group[i] * block
        paths.append(write_nifti(tmp_path / f"s{i}.nii.gz", d.astype(np.float32), _affine()))
    write_nifti(tmp_path / "mask.nii.gz", mask, _affine())
    rows = "".join(f"{a:g}\t{g}\t{1 - g}\n" for a, g in zip(age, group))
    (tmp_path / "design.tsv").write_text("age\tpatient\tcontrol\n" + rows)
    (tmp_path / "out").mkdir()
    return tmp_path, paths, mask.astype(bool), block, age, group


def _glm_args(tmp_path, paths, *extra):
    return ["glm", "--subjects", *paths, "--design", tmp_path / "design.tsv", "--mask", tmp_path / "mask.nii.gz",
            "--sigma", "1", *extra, "-o", tmp_path / "out" / "g"]


def _smoothed(tmp_path, paths, mask, sigma=1.0):
    domain = hksmooth.Domain.from_mask(mask, affine=_affine())
    vals = np.column_stack([domain.from_volume(np.asanyarray(nib.load(str(p)).dataobj)) for p in paths])
    basis = hksmooth.compute_eigenbasis(domain, domain.n_points)
    return domain, hksmooth.heat_kernel_smooth(vals, basis, sigma)


def test_glm_cli_writes_the_maps_of_the_contrast(cohort, capsys):
    tmp_path, paths, mask, block, age, group = cohort
    code, out, err = _run(_glm_args(tmp_path, paths, "--contrast", "patient - control", "--n-perm", "199",
                                    "--tfce"), capsys)
    assert code == 0, err
    assert _files(tmp_path / "out") == ["g_p.nii.gz", "g_pfdr.nii.gz", "g_pfwer.nii.gz", "g_pfwer_tfce.nii.gz",
                                        "g_t.nii.gz", "g_tfce.nii.gz"]
    maps = {k: np.asanyarray(nib.load(str(tmp_path / "out" / f"g_{k}.nii.gz")).dataobj)
            for k in ("t", "pfwer", "tfce", "pfwer_tfce")}
    domain, sm = _smoothed(tmp_path, paths, mask)
    X = np.column_stack([age, group, 1 - group])
    ref = glm_contrast(sm.T, X, [0, 1, -1])
    np.testing.assert_allclose(maps["t"][mask], ref.t, rtol=1e-4, atol=1e-4)
    tf = hksmooth.tfce(ref.t, domain, tail="two-sided")
    np.testing.assert_allclose(maps["tfce"][mask], tf, rtol=1e-4, atol=1e-4 * np.abs(tf).max())
    assert np.all(np.isnan(maps["t"][~mask]))
    assert "columns age, patient, control" in out and "intercept added" not in out
    assert f"df {ref.df}" in out and "TFCE: peak" in out
    assert maps["pfwer_tfce"][block & mask].min() <= 0.05
    # a covariate contrast with the intercept added
    (tmp_path / "design.tsv").write_text("age\tpatient\n" + "".join(f"{a:g}\t{g}\n" for a, g in zip(age, group)))
    code, out, err = _run(_glm_args(tmp_path, paths, "--contrast", "age", "--n-perm", "99", "--force"), capsys)
    assert code == 0, err
    assert "columns intercept, age, patient (intercept added" in out
    t = np.asanyarray(nib.load(str(tmp_path / "out" / "g_t.nii.gz")).dataobj)[mask]
    np.testing.assert_allclose(t, glm_contrast(sm.T, np.column_stack([np.ones(8), age, group]), [0, 1, 0]).t,
                               rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(contrast="patient - sex"), "unknown name 'sex'"),
        (dict(drop=1), "has 8 rows and --subjects 7 files"),
        (dict(design="age\tsex\n" + "30\tF\n" * 8), "column 'sex' is not numeric"),
        (dict(contrast="patient + control + age", design="age\tpatient\tcontrol\n" + "30\t1\t0\n" * 8),
         "not estimable|rank"),
        (dict(extra=["--tfce-E", "1"]), "need --tfce"),
    ],
)
def test_glm_cli_refuses_bad_input_before_writing(cohort, capsys, change, message):
    tmp_path, paths, *_ = cohort
    if "design" in change:
        (tmp_path / "design.tsv").write_text(change["design"])
    paths = paths[: len(paths) - change.get("drop", 0)]
    argv = _glm_args(tmp_path, paths, "--contrast", change.get("contrast", "patient - control"),
                     *change.get("extra", []))
    code, _, err = _run(argv, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert __import__("re").search(message, err), err
    assert _files(tmp_path / "out") == []


def test_ttest_paired_cli(cohort, capsys):
    """--paired: t of the differences (scipy.stats.ttest_rel of the smoothed data), sign flips, TFCE maps."""
    tmp_path, paths, mask, block, *_ = cohort
    a, b = paths[:4], paths[4:]
    argv = ["ttest", "--paired", "--a", *a, "--b", *b, "--mask", tmp_path / "mask.nii.gz", "--sigma", "1",
            "--n-perm", "100", "--tfce", "-o", tmp_path / "out" / "pr"]
    code, out, err = _run(argv, capsys)
    assert code == 0, err
    assert "paired t (A minus B, two-sided): 4 subjects, df 3" in out
    assert "exact permutation test: all 16 sign flips of 4 subjects" in out  # 2^4 <= 101
    _, sm = _smoothed(tmp_path, paths, mask)
    t = np.asanyarray(nib.load(str(tmp_path / "out" / "pr_t.nii.gz")).dataobj)[mask]
    np.testing.assert_allclose(t, stats.ttest_rel(sm[:, :4].T, sm[:, 4:].T, axis=0).statistic, rtol=1e-4, atol=1e-4)
    p = np.asanyarray(nib.load(str(tmp_path / "out" / "pr_pfwer.nii.gz")).dataobj)[mask]
    assert p.min() >= 2 / 16 - 1e-7  # exact: the smallest attainable two-sided p is 2 / 2^4
    assert sorted(_files(tmp_path / "out")) == sorted(f"pr_{k}.nii.gz" for k in ("t", "p", "pfwer", "pfdr", "tfce",
                                                                                  "pfwer_tfce"))
    # unequal counts are refused
    code, _, err = _run(["ttest", "--paired", "--a", *paths[:4], "--b", *paths[4:7], "--mask",
                         tmp_path / "mask.nii.gz", "--sigma", "1", "-o", tmp_path / "out" / "x"], capsys)
    assert code == 2 and "same subjects in --a and --b" in err and "4 and 3" in err


def test_ttest_tfce_on_a_surface_uses_area_and_e_one(tmp_path, capsys, icosphere):
    """--surface --tfce: E = 1 (Workbench), extent = vertex area, on the mesh edges; --tfce-E overrides."""
    import pyvista

    v, f = icosphere(10.0, 2)
    pyvista.PolyData(v, np.column_stack([np.full(len(f), 3), f]).ravel()).save(str(tmp_path / "sphere.vtk"))
    rng = np.random.default_rng(SEED + 2)
    files = {"A": [], "B": []}
    for g in ("A", "B"):
        for i in range(4):
            np.save(tmp_path / f"{g}{i}.npy", rng.standard_normal(len(v)) + (2.0 * (v[:, 2] > 6) if g == "A" else 0))
            files[g].append(tmp_path / f"{g}{i}.npy")
    argv = ["ttest", "--surface", tmp_path / "sphere.vtk", "--a", *files["A"], "--b", *files["B"], "--fwhm", "3",
            "--n-perm", "69", "--tfce", "--suffix", ".npy", "-o", tmp_path / "res"]
    code, out, err = _run(argv, capsys)
    assert code == 0, err
    t, tf = np.load(tmp_path / "res_t.npy"), np.load(tmp_path / "res_tfce.npy")
    domain = hksmooth.Domain.from_mesh(v, f)
    np.testing.assert_allclose(tf, hksmooth.tfce(t, domain, E=1.0, tail="two-sided"), rtol=1e-4,
                               atol=1e-4 * np.abs(tf).max())
    code, out, err = _run(argv + ["--tfce-E", "0.5", "--force"], capsys)
    assert code == 0, err
    tf05 = np.load(tmp_path / "res_tfce.npy")
    np.testing.assert_allclose(tf05, hksmooth.tfce(t, domain, E=0.5, tail="two-sided"), rtol=1e-4,
                               atol=1e-4 * np.abs(tf05).max())
    assert not np.allclose(tf05, tf)
