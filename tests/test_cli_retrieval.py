"""``hksmooth retrieval``: meshes and a labels file in, PR curves (CSV and PNG) out."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)

import hksmooth as hk
from hksmooth.io import load_surface, save_surface

from clihelpers import list_files, run_cli

CLASSES = ("club", "tripod", "torus")


@pytest.fixture(scope="module")
def shape_folder(tmp_path_factory):
    """Nine small meshes (3 classes x 3, subdivisions 2) as PLY files with a labels.csv."""
    folder = tmp_path_factory.mktemp("shapes")
    shapes = hk.datasets.deformed_shapes(3, classes=CLASSES, subdivisions=2, seed=1)
    lines = ["mesh,label"]
    for i, ((v, f), y) in enumerate(zip(shapes.meshes, shapes.labels)):
        save_surface(folder / f"shape{i:02d}.ply", v, f)
        lines.append(f"shape{i:02d}.ply,{shapes.class_names[y]}")
    (folder / "labels.csv").write_text("\n".join(lines) + "\n")
    return folder


def _read_csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_writes_the_curves_of_the_library(shape_folder, tmp_path, capsys):
    out = tmp_path / "pr.csv"
    code, stdout, err = run_cli(["retrieval", shape_folder, "--labels", shape_folder / "labels.csv", "-o", out,
                                 "--k", "3", "--n-eigs", "40"], capsys)
    assert code == 0, err
    assert (tmp_path / "pr.png").stat().st_size > 10_000
    rows = _read_csv(out)
    # the same numbers from the library, step by step
    paths = sorted(shape_folder.glob("*.ply"))
    bases = [hk.compute_eigenbasis(hk.Domain.from_mesh(*load_surface(q)), 40) for q in paths]
    bags, _ = hk.shape_bags(bases, hk.shape_google_times(), n_words=32, seed=0)
    labels = np.array([CLASSES[i // 3] for i in range(9)])
    curves = hk.retrieval_precision_recall(bags, labels)
    overall = [r for r in rows if r["class"] == "all"]
    assert [int(r["rank"]) for r in overall] == list(range(1, 9))
    np.testing.assert_allclose([float(r["precision"]) for r in overall], curves.precision, rtol=1e-9)
    np.testing.assert_allclose([float(r["recall"]) for r in overall], curves.recall, rtol=1e-9)
    for c, name in enumerate(curves.classes):
        mine = [r for r in rows if r["class"] == name]
        np.testing.assert_allclose([float(r["precision"]) for r in mine], curves.class_precision[c], rtol=1e-9)
        assert float(mine[0]["average_precision"]) == pytest.approx(curves.class_average_precision[c], rel=1e-9)
    accuracy = np.mean(hk.knn_classify(bags, labels, k=3) == labels)
    assert f"mean average precision {curves.mean_average_precision:.4f}" in stdout
    assert f"3-NN accuracy {accuracy:.4f}" in stdout
    # an existing output is kept without --force
    before = out.read_bytes()
    code, _, err = run_cli(["retrieval", shape_folder, "--labels", shape_folder / "labels.csv", "-o", out, "--k", "3"],
                           capsys)
    assert code == 2 and "--force" in err and out.read_bytes() == before


def test_a_list_of_meshes_labels_by_stem_and_no_png(shape_folder, tmp_path, capsys):
    labels = tmp_path / "labels.tsv"
    labels.write_text("# stems, tab-separated\n" + "".join(f"shape{i:02d}\t{CLASSES[i // 3]}\n" for i in range(9)))
    meshes = [shape_folder / f"shape{i:02d}.ply" for i in range(9)]
    out = tmp_path / "curves.csv"
    code, stdout, err = run_cli(["retrieval", *meshes, "--labels", labels, "-o", out, "--k", "3", "--n-eigs", "30",
                                 "--no-png", "--metric", "l2"], capsys)
    assert code == 0, err
    assert list_files(tmp_path) == ["curves.csv", "labels.tsv"]
    assert len(_read_csv(out)) == 4 * 8


@pytest.mark.parametrize(
    "change, message",
    [
        ({"labels": "missing"}, "no label for mesh shape08.ply"),
        ({"labels": "bad"}, "is not 'name,label'"),
        ({"-o": "pr.txt"}, "must end in .csv"),
        ({"--png": "pr.jpg"}, "must end in .png"),
        ({"--k": "11"}, "needs at least 12 meshes"),
        ({"meshes": "empty"}, "holds no mesh"),
        ({"--laplacian": "fem"}, "invalid choice"),
    ],
)
def test_bad_usage_writes_nothing(shape_folder, tmp_path, capsys, change, message):
    labels = shape_folder / "labels.csv"
    if change.get("labels") == "missing":
        labels = tmp_path / "labels.csv"
        labels.write_text("".join(f"shape{i:02d}.ply,{CLASSES[i // 3]}\n" for i in range(8)))
    elif change.get("labels") == "bad":
        labels = tmp_path / "labels.csv"
        labels.write_text("shape00.ply,club,extra\n")
    meshes = shape_folder
    if change.get("meshes") == "empty":
        meshes = tmp_path / "nothing"
        meshes.mkdir()
    argv = ["retrieval", meshes, "--labels", labels, "-o", tmp_path / change.get("-o", "pr.csv"),
            "--k", change.get("--k", "3")]
    for flag in ("--png", "--laplacian"):
        if flag in change:
            argv += [flag, change[flag]]
    before = set(list_files(tmp_path))
    code, _, err = run_cli(argv, capsys)
    assert code == 2, err
    assert message in err
    assert set(list_files(tmp_path)) == before


def test_the_seed_preset_and_overrides(shape_folder, tmp_path, capsys):
    """``--preset seed``: the library's shape_bags(preset='seed'); an option given with it wins; a reference
    area with --no-area-scaling is refused."""
    paths = sorted(shape_folder.glob("*.ply"))
    bases = [hk.compute_eigenbasis(hk.Domain.from_mesh(*load_surface(q)), 40) for q in paths]
    labels = np.array([CLASSES[i // 3] for i in range(9)])
    base = ["retrieval", shape_folder, "--labels", shape_folder / "labels.csv", "--k", "3", "--n-eigs", "40",
            "--no-png", "--preset", "seed", "-v"]
    for extra, options in (([], {}), (["--n-words", "4"], {"n_words": 4})):
        out = tmp_path / f"pr{len(extra)}.csv"
        code, stdout, err = run_cli(base + extra + ["-o", out], capsys)
        assert code == 0, err
        bags, words = hk.shape_bags(bases, preset="seed", seed=0, **options)
        assert words.shape[0] == options.get("n_words", 10)
        curves = hk.retrieval_precision_recall(bags, labels)
        assert f"mean average precision {curves.mean_average_precision:.4f}" in stdout
        n_words = options.get("n_words", 10)
        assert (f"bags of features (preset seed): 9 shapes, {n_words} words, 6 times, reference area None, "
                "area-integral bags, 10 k-means start(s)") in err
    code, _, err = run_cli(base + ["--reference-area", "500", "--no-area-scaling", "-o", tmp_path / "x.csv"], capsys)
    assert code == 2 and "contradict" in err
