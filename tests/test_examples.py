"""The shipped samples are what the generator makes, and every gallery script draws its figures.

Examples run as scripts in a subprocess (as a user runs them), writing into a
temporary directory, the pyvista ones off screen (with ``--quick`` where a
script has it).  A failed render is an error (the scripts exit nonzero), each
PNG must have content (not one colour, not mostly background), and VTK must
not complain about a missing X server.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _run(script, *args, cwd=ROOT, env_extra=None):
    env = dict(os.environ, MPLBACKEND="Agg", **(env_extra or {}))
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *map(str, args)],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, proc.stderr


def test_shipped_samples_are_reproduced_by_the_generator(tmp_path):
    _run("make_sample_data.py", "--out", tmp_path)
    names = ["lshape.nii.gz", "lshape_mask.nii.gz", "vessels.nii.gz", "vessels_mask.nii.gz"]
    for name in names:
        shipped = nib.load(str(EXAMPLES / "data" / name))
        fresh = nib.load(str(tmp_path / name))
        np.testing.assert_array_equal(np.asanyarray(fresh.dataobj), np.asanyarray(shipped.dataobj))
        np.testing.assert_array_equal(fresh.affine, shipped.affine)
        assert (EXAMPLES / "data" / name).stat().st_size < 1024**2
    # a second run finds identical files and leaves them alone; a file that
    # differs is refused (exit 2, naming --force) and kept, --force replaces it
    before = {name: (tmp_path / name).read_bytes() for name in names}
    assert "unchanged" in _run("make_sample_data.py", "--out", tmp_path)[0]
    assert {name: (tmp_path / name).read_bytes() for name in names} == before
    (tmp_path / "lshape.nii.gz").write_bytes(b"stale")
    proc = subprocess.run([sys.executable, str(EXAMPLES / "make_sample_data.py"), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "--force" in proc.stderr and "lshape.nii.gz" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert (tmp_path / "lshape.nii.gz").read_bytes() == b"stale"
    _run("make_sample_data.py", "--out", tmp_path, "--force")
    assert (tmp_path / "lshape.nii.gz").read_bytes() == before["lshape.nii.gz"]


def test_documented_regeneration_call_succeeds_and_keeps_the_samples(tmp_path):
    """Issue 12 item 16: ``python examples/make_sample_data.py``, as the README documents it,
    exits 0 on the shipped samples (it used to exit 1, "refusing to overwrite") and changes nothing."""
    names = ["lshape.nii.gz", "lshape_mask.nii.gz", "vessels.nii.gz", "vessels_mask.nii.gz"]
    before = {name: ((EXAMPLES / "data" / name).read_bytes(), (EXAMPLES / "data" / name).stat().st_mtime_ns)
              for name in names}
    stdout, _ = _run("make_sample_data.py", cwd=tmp_path)
    assert stdout.count("unchanged") == len(names)
    after = {name: ((EXAMPLES / "data" / name).read_bytes(), (EXAMPLES / "data" / name).stat().st_mtime_ns)
             for name in names}
    assert after == before


def _figure_has_content(path):
    from PIL import Image

    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB"))
    assert rgb.shape[0] > 250 and rgb.shape[1] > 500, rgb.shape
    assert np.unique(rgb[::2, ::2].reshape(-1, 3), axis=0).shape[0] > 300, f"{path.name}: too few colours"
    assert np.mean(np.all(rgb > 245, axis=2)) < 0.95, f"{path.name}: (nearly) blank"


GALLERY = [
    ("plot_brain_mask.py", ("brain_mask.png",), ()),
    ("plot_vessel_components.py", ("vessel_components.png",), ()),
    ("plot_lshape.py", ("lshape_eigenfunctions.png", "lshape_heat_kernel.png"), ("--tol", "1e-2")),
    ("plot_eigenfunctions.py", ("brain_eigenfunctions.png",), ()),
    ("plot_surface_smoothing.py", ("surface_smoothing.png",), ("--quick",)),
    ("plot_hks.py", ("hks_curves.png", "hks_distance.png", "hks_poses_mds.png"), ("--quick",)),
    ("plot_geodesic.py", ("geodesic.png",), ()),
    ("plot_vessel_tet.py", ("vessel_tet.png",), ()),
]


@pytest.mark.parametrize("script, pngs, extra", GALLERY, ids=[g[0] for g in GALLERY])
def test_gallery_scripts_write_their_figures(script, pngs, extra, tmp_path):
    env_extra = {"HKSMOOTH_CACHE_DIR": str(tmp_path / "cache")}
    stdout, stderr = _run(script, "--out-dir", tmp_path, *extra, env_extra=env_extra)
    assert "bad X server" not in stderr and "X server" not in stdout
    for png in pngs:
        _figure_has_content(tmp_path / png)
    if script == "plot_brain_mask.py":
        # the heat kernel keeps the signal in the mask; the box blur does not
        lines = {line.split(":")[0].strip(): line for line in stdout.splitlines() if "lost from the mask" in line}
        assert "0.00%" in lines["heat kernel"].split("lost from the mask")[1].split(",")[0]
        assert "0.00%" not in lines["gaussian_filter"].split("lost from the mask")[1].split(",")[0]
    if script == "plot_hks.py":
        # the same point in four poses lands in one place of the MDS map (the HKS is isometry-invariant)
        line = next(line for line in stdout.splitlines() if line.startswith("MDS:"))
        spread, size = (float(w.rstrip(",")) for w in (line.split()[-4], line.split()[-1]))
        assert spread < 0.25 * size


def test_a_failed_render_fails_the_script(tmp_path):
    """With rendering broken, a pyvista script exits nonzero instead of writing a PNG without its figure."""
    (tmp_path / "sitecustomize.py").write_text(
        "import hksmooth.qc.render as r\n"
        "def broken(*a, **k):\n"
        "    raise r.RenderError('off-screen rendering is not possible here (test)')\n"
        "r.offscreen_plotter = broken\n"
    )
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / "plot_geodesic.py"), "--out-dir", str(tmp_path)],
        env=dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(tmp_path)), capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode != 0 and "RenderError" in proc.stderr
    assert not (tmp_path / "geodesic.png").exists()


def _number_after(stdout, prefix):
    """The first number after ``prefix`` on the first line that contains it."""
    line = next(line for line in stdout.splitlines() if prefix in line)
    return float(line.split(prefix, 1)[1].split()[0].rstrip(";,:()"))


@pytest.mark.parametrize(
    "script, png, args",
    [
        ("plot_graph_embedding.py", "graph_embedding.png", ()),
        ("plot_varadhan.py", "varadhan.png", ("--nsub", "3", "--n-eigs", "225")),
        ("plot_local_heat_kernel.py", "local_heat_kernel.png", ("--nsub", "4")),
        ("plot_shape_retrieval.py", "shape_retrieval.png", ("--n-per-class", "4", "--n-eigs", "60", "--k", "3")),
    ],
)
def test_heat_kernel_method_examples_write_their_figures(script, png, args, tmp_path):
    out = tmp_path / png
    stdout, _ = _run(script, "--out", out, *args)
    assert out.exists() and out.stat().st_size > 20_000
    if script == "plot_graph_embedding.py":
        assert _number_after(stdout, "adjusted Rand index") >= 0.9              # SNR 10.1
    elif script == "plot_varadhan.py":
        assert _number_after(stdout, "best t = ") > 0 and "truncation sets in" in stdout
        best = float(stdout.split("best t = ")[1].split("(")[1].split(")")[0])
        assert best < 0.03                                                       # rms relative error
    elif script == "plot_local_heat_kernel.py":
        lines = [line for line in stdout.splitlines() if line.startswith("t = ")]
        small = float(lines[0].split("on the patch")[1].split()[0])
        large = float(lines[-1].split("on the patch")[1].split()[0])
        assert small < 1e-8 and large > 0.5                                      # equal, then apart
    else:
        assert _number_after(stdout, "accuracy (L1):") >= 0.9                   # chance 1/9
        assert _number_after(stdout, "mean average precision:") >= 0.9


def test_shape_dataset_writer_feeds_the_retrieval_command(tmp_path):
    folder = tmp_path / "shapes"
    _run("make_shape_dataset.py", "--out", folder, "--n-per-class", "3", "--subdivisions", "2",
         "--classes", "club", "torus", "jack")
    names = sorted(p.name for p in folder.iterdir())
    assert names == sorted([f"{c}_{i:02d}.ply" for c in ("club", "torus", "jack") for i in (1, 2, 3)] + ["labels.csv"])
    proc = subprocess.run([sys.executable, str(EXAMPLES / "make_shape_dataset.py"), "--out", str(folder)],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "--force" in proc.stderr               # refuses to overwrite
    from hksmooth_cli.main import main

    code = main(["retrieval", str(folder), "--labels", str(folder / "labels.csv"), "-o", str(tmp_path / "pr.csv"),
                 "--k", "3", "--n-eigs", "30", "--no-png"])
    assert code == 0 and (tmp_path / "pr.csv").exists()


def test_group_analysis_example_finds_the_simulated_effect(tmp_path):
    """Issue 24 item 22: ``examples/group_analysis.py`` was run by no test.  It simulates 12 + 12 subjects
    (an effect of 1.2 SD in a ball of radius 9 mm in group A), runs ``hksmooth ttest`` in a child process
    and prints the corrected result; with 99 permutations (fixed seeds) it must find the effect: the peak
    within the ball, FWER-significant voxels, none of them outside the ball."""
    import re

    out = tmp_path / "study"
    stdout, _ = _run("group_analysis.py", "--out", out, "--n-perm", 99)
    for key in ("t", "p", "pfwer", "pfdr"):
        assert (out / "results" / f"group_{key}.nii.gz").exists()
    peak = re.search(r"peak t ([\d.]+) at \(([-\d.]+), ([-\d.]+), ([-\d.]+)\) mm", stdout)
    assert peak, stdout
    t_peak = float(peak.group(1))
    where = np.array([float(peak.group(k)) for k in (2, 3, 4)])
    assert t_peak > 5 and np.linalg.norm(where - np.array([-18.0, 12.0, 6.0])) <= 9.0, stdout
    fwer = re.search(r"FWER: (\d+) significant voxels, (\d+) of the (\d+) effect voxels .*?, (\d+) outside", stdout)
    assert fwer, stdout
    n_sig, n_in, n_effect, n_out = map(int, fwer.groups())
    assert n_sig > 0 and n_in == n_sig and n_out == 0 and n_effect > 100
    # the maps agree with what it printed
    t_map = np.asanyarray(nib.load(str(out / "results" / "group_t.nii.gz")).dataobj)
    assert np.nanmax(np.abs(t_map)) == pytest.approx(t_peak, abs=0.01)
