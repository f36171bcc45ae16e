"""The command-line and I/O contract of issue 12 (items 6-10, 13, 15, 16, 18).

Outputs appear whole or not at all and are never replaced without --force,
even by a second process racing for the same name; SIGINT and SIGTERM clean
up; bad input gives exit 2 and exactly one line ``hksmooth: error: ...`` that
names the right file.  Races and signals use real child processes: each child
waits for the other (or for the parent) at a rendezvous file, so the tests are
deterministic and take a second or two, not a timing lottery.
"""

from __future__ import annotations

import builtins
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from hksmooth.errors import MaskError
from hksmooth.io import OutputFileError, atomic_write, save_nifti, write_all_or_none
from clihelpers import in_tmp_cwd  # noqa: F401 (autouse: outputs stay in tmp_path)
from clihelpers import list_files as _files
from clihelpers import run_cli as _run
from clihelpers import volume  # noqa: F401 (fixture)
from clihelpers import write_nifti as _write

ROOT = Path(__file__).resolve().parents[1]
RNG_SEED = 20261230

#: a child process: ``hksmooth`` whose NIfTI writer waits at a rendezvous
#: after writing its temporary file (argv: ready-file, wait-for-file, CLI args...)
_SLOW_WRITER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    import nibabel as nib

    ready, wait_for = Path(sys.argv[1]), Path(sys.argv[2])
    real = nib.Nifti1Image.to_filename

    def rendezvous(self, filename, **kwargs):
        real(self, filename, **kwargs)  # the temporary file is complete
        ready.touch()
        deadline = time.monotonic() + 30
        while not wait_for.exists() and time.monotonic() < deadline:
            time.sleep(0.01)

    nib.Nifti1Image.to_filename = rendezvous
    from hksmooth_cli.main import main
    sys.exit(main(sys.argv[3:]))
    """
)


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("hksmooth: error: "), err
    return lines[0]


def _fails(argv, capsys, directory):
    before = _files(directory)
    code, _, err = _run(argv, capsys)
    assert code == 2, (code, err)
    assert _files(directory) == before  # nothing written, no temporary left
    return _one_error_line(err)


def _slow_writer(tmp_path, ready, wait_for, *cli_args):
    """A child ``hksmooth *cli_args`` whose NIfTI writer touches ``ready`` once its temporary
    file is complete, then waits until ``wait_for`` exists (30 s at most)."""
    script = tmp_path / "slow_writer.py"
    if not script.exists():
        script.write_text(_SLOW_WRITER)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    return subprocess.Popen(
        [sys.executable, str(script), str(ready), str(wait_for), *map(str, cli_args)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )


def _hidden(directory):
    return [name for name in _files(directory) if name.startswith(".")]


# ------------------------------------------------- item 6: no-replace writes
def test_two_processes_racing_for_one_output_exactly_one_wins(volume, tmp_path):
    """Both runs pass the early exists-check (each has written its temporary file before either
    moves it into place); the move must refuse an existing name atomically: one exits 0, the
    other 2, and the file is the winner's (it used to be: both exit 0, the last one silently wins)."""
    path, _, _ = volume
    sync = tmp_path / "sync"
    sync.mkdir()
    outdir = tmp_path / "out"
    outdir.mkdir()
    target = outdir / "smoothed.nii.gz"
    procs = {
        sigma: _slow_writer(tmp_path, sync / f"ready{k}", sync / f"ready{1 - k}", path, "--sigma", sigma, "-o", target)
        for k, sigma in enumerate(("0.5", "2"))
    }
    results = {sigma: (p.wait(timeout=120), *p.communicate()) for sigma, p in procs.items()}
    codes = sorted(code for code, _, _ in results.values())
    assert codes == [0, 2], results
    winner = next(s for s, (code, _, _) in results.items() if code == 0)
    loser_err = next(err for code, _, err in results.values() if code == 2)
    assert "already exists" in _one_error_line(loser_err) and "--force" in loser_err
    assert f"sigma={winner}".encode() in nib.load(str(target)).header["descrip"].tobytes()
    import json  # the sidecar is the winner's too: the image and its sidecar are written all or none

    assert json.loads((outdir / "smoothed.json").read_text())["sigma"] == float(winner)
    assert _files(outdir) == ["smoothed.json", "smoothed.nii.gz"]  # the loser's temporary files are gone


def test_atomic_write_refuses_a_file_created_after_the_early_check(tmp_path):
    """The library function itself: without force an existing name is never replaced,
    whenever it appeared; with force it is."""
    out = tmp_path / "a.txt"

    def write(tmp):
        out.write_text("someone else")  # appears while this writer is busy
        Path(tmp).write_text("mine")

    with pytest.raises(OutputFileError, match="already exists"):
        atomic_write(out, write)
    assert out.read_text() == "someone else" and _files(tmp_path) == ["a.txt"]
    atomic_write(out, lambda tmp: Path(tmp).write_text("mine"), force=True)
    assert out.read_text() == "mine" and _files(tmp_path) == ["a.txt"]


# --------------------------------------------- item 7: all outputs or none
def test_write_all_or_none_failure_and_conflict_leave_nothing(tmp_path):
    img = nib.Nifti1Image(np.ones((2, 2, 2), np.float32), np.eye(4))
    old = tmp_path / "old.nii.gz"
    save_nifti(img, old)
    old_bytes = old.read_bytes()
    # a failure after the first output: neither appears, no temporary remains
    with pytest.raises(RuntimeError, match="boom"):
        with write_all_or_none():
            save_nifti(img, tmp_path / "x1.nii.gz")
            raise RuntimeError("boom")
    assert _files(tmp_path) == ["old.nii.gz"]
    # an output created meanwhile by someone else: the ones already moved are taken back,
    # the replaced one (force) is restored, the stranger's file is kept
    with pytest.raises(OutputFileError, match="already exists"):
        with write_all_or_none():
            save_nifti(img, tmp_path / "x1.nii.gz")
            save_nifti(nib.Nifti1Image(np.zeros((2, 2, 2), np.float32), np.eye(4)), old, force=True)
            save_nifti(img, tmp_path / "x2.nii.gz")
            (tmp_path / "x2.nii.gz").write_bytes(b"stranger")
    assert _files(tmp_path) == ["old.nii.gz", "x2.nii.gz"]
    assert old.read_bytes() == old_bytes and (tmp_path / "x2.nii.gz").read_bytes() == b"stranger"
    # and the normal case: all appear at the end of the block, not before
    with write_all_or_none():
        save_nifti(img, tmp_path / "y1.nii.gz")
        assert not (tmp_path / "y1.nii.gz").exists()
        save_nifti(img, tmp_path / "y2.nii.gz")
    assert {"y1.nii.gz", "y2.nii.gz"} <= set(_files(tmp_path)) and not _hidden(tmp_path)


@pytest.fixture
def small_study(tmp_path):
    rng = np.random.default_rng(RNG_SEED)
    shape = (8, 7, 4)
    mask = np.zeros(shape, np.uint8)
    mask[1:7, 1:6, 1:3] = 1
    paths = {"A": [], "B": []}
    for g in ("A", "B"):
        for i in range(3):
            d = np.where(mask > 0, rng.standard_normal(shape) + (2.0 if g == "A" else 0.0), 0.0)
            paths[g].append(_write(tmp_path / f"{g.lower()}{i}.nii.gz", d.astype(np.float32)))
    _write(tmp_path / "mask.nii.gz", mask)
    (tmp_path / "res").mkdir()
    return ["ttest", "--a", *paths["A"], "--b", *paths["B"], "--mask", tmp_path / "mask.nii.gz",
            "--sigma", "1", "--n-perm", "50", "-o", tmp_path / "res" / "group"]


def test_ttest_interrupted_after_its_first_map_leaves_no_map(small_study, tmp_path, capsys, monkeypatch):
    """Ctrl-C after group_t is written: none of the four maps may appear, the message
    "no output written" must be true, and a rerun must not be refused."""
    import hksmooth.io as ttest  # the maps of ttest (and glm) are written by its save_nifti, imported on use

    real = ttest.save_nifti
    calls = []

    def interrupted_after_one(*args, **kwargs):
        if calls:
            raise KeyboardInterrupt
        calls.append(real(*args, **kwargs))
        return calls[-1]

    monkeypatch.setattr(ttest, "save_nifti", interrupted_after_one)
    code, _, err = _run(small_study, capsys)
    assert code == 130 and calls
    assert "interrupted; no output written" in err and len(err.strip().splitlines()) == 1
    assert _files(tmp_path / "res") == []  # no map, no hidden temporary
    monkeypatch.setattr(ttest, "save_nifti", real)
    code, _, err = _run(small_study, capsys)
    assert code == 0, err
    assert _files(tmp_path / "res") == ["group_p.nii.gz", "group_pfdr.nii.gz", "group_pfwer.nii.gz", "group_t.nii.gz"]


# ------------------------------------------------------ item 8: SIGTERM
@pytest.mark.parametrize("signum, code, word", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")])
def test_signal_during_the_write_removes_the_temporary_file(volume, tmp_path, signum, code, word):
    """The child has written its hidden temporary output and waits; the signal must
    remove it (SIGTERM used to kill the process and leave ``.out.nii.gz.XXXX.tmp.nii.gz``)."""
    path, _, _ = volume
    outdir = tmp_path / "out"
    outdir.mkdir()
    ready = tmp_path / "ready"
    proc = _slow_writer(tmp_path, ready, tmp_path / "never", path, "--sigma", "1", "-o", outdir / "o.nii.gz")
    try:
        for _ in range(3000):
            if ready.exists() or proc.poll() is not None:
                break
            time.sleep(0.01)
        assert ready.exists(), proc.communicate(timeout=10)
        assert _hidden(outdir)  # the temporary file is there now
        proc.send_signal(signum)
        rc = proc.wait(timeout=60)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == code, err
    assert f"{word}; no output written" in _one_error_line(err)
    assert _files(outdir) == []


# ---------------------------------- item 9: bad input is exit 2, not exit 1
@pytest.mark.parametrize("which", ["image", "mask"])
def test_unreadable_input_is_exit_2(volume, tmp_path, capsys, monkeypatch, which):
    """A file the user may not read.  Tests run as root, which ignores chmod 000, so
    ``open`` is made to raise PermissionError for that one file (as it does for a
    normal user on an unreadable file); it used to escape as an internal error (exit 1)."""
    path, _, m = volume
    mask = _write(tmp_path / "mask.nii.gz", m.astype(np.uint8))
    locked = path if which == "image" else mask
    real_open = builtins.open

    def guarded_open(file, *args, **kwargs):
        if isinstance(file, (str, os.PathLike)) and os.path.abspath(file) == str(locked):
            raise PermissionError(13, "Permission denied", str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", guarded_open)
    line = _fails([path, "--sigma", "1", "--mask", mask], capsys, tmp_path)
    assert f"{which} {locked}" in line and "Permission denied" in line


def test_output_name_too_long_is_exit_2(volume, tmp_path, capsys):
    path, _, _ = volume
    line = _fails([path, "--sigma", "1", "-o", tmp_path / ("x" * 300 + ".nii.gz")], capsys, tmp_path)
    assert "too long" in line and "shorter name" in line


def test_longest_legal_output_name_is_written(volume, tmp_path, capsys):
    """A 255-byte name is legal: the hidden temporary name beside it must not exceed the limit."""
    path, _, _ = volume
    name = "y" * (255 - len(".nii.gz")) + ".nii.gz"
    code, _, err = _run([path, "--sigma", "1", "-o", tmp_path / name], capsys)
    assert code == 0, err
    assert (tmp_path / name).exists() and not _hidden(tmp_path)


def test_huge_n_perm_is_refused_before_any_work(tmp_path, capsys):
    """--n-perm 1e11 with 20 + 20 subjects (C(40, 20) = 1.4e11 labellings, so random draws)
    needs 745 GiB for the null distribution: refused with exit 2 before smoothing (it used to
    smooth everything and then die with MemoryError, exit 1)."""
    rng = np.random.default_rng(RNG_SEED)
    shape = (4, 4, 3)
    files = [_write(tmp_path / f"s{i:02d}.nii.gz", rng.standard_normal(shape).astype(np.float32)) for i in range(40)]
    mask = _write(tmp_path / "mask.nii.gz", np.ones(shape, np.uint8))
    argv = ["ttest", "--a", *files[:20], "--b", *files[20:], "--mask", mask, "--sigma", "1",
            "--n-perm", str(10**11), "-o", tmp_path / "g"]
    line = _fails(argv, capsys, tmp_path)
    assert "745 GiB" in line and "permutations" in line and "n_perm" not in line


# --------------------------------------------- item 10: one line per error
def test_truncated_uncompressed_nifti_is_one_line(volume, tmp_path, capsys):
    _, data, _ = volume
    full = _write(tmp_path / "full.nii", data)
    raw = full.read_bytes()
    bad = tmp_path / "trunc.nii"
    bad.write_bytes(raw[: len(raw) // 2])  # nibabel's message spans two lines
    line = _fails([bad, "--sigma", "1", "-o", tmp_path / "o.nii.gz"], capsys, tmp_path)
    assert "trunc.nii" in line and "truncated" in line


@pytest.mark.parametrize(
    "name, content, needle",
    [
        ("bad.vtk", "# vtk DataFile Version 3.0\ngarbage\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n1 2\n", "no points"),
        ("empty.ply", "", "Could not open PLY file"),
    ],
)
def test_bad_vtk_family_mesh_is_one_line(tmp_path, name, content, needle):
    """VTK prints its own multi-line log (colour codes, addresses) and pyvista adds a warning;
    run as a user does, in a child process, stderr must be our one line."""
    mesh = tmp_path / name
    mesh.write_text(content)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "hksmooth_cli", "surface", str(mesh), "--data", "coords", "--sigma", "1",
         "-o", str(tmp_path / "o.vtk")],
        capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path,
    )
    assert proc.returncode == 2, proc.stderr
    line = _one_error_line(proc.stderr)
    assert f"mesh {mesh}" in line and needle in line
    assert not (tmp_path / "o.vtk").exists()


# ------------------------------------------------ item 13: pixdim fix-ups
def _codes0_image(path, data, pixdim):
    img = nib.Nifti1Image(data, np.eye(4))
    img.header["pixdim"][1:4] = pixdim
    img.set_qform(None, code=0)
    img.set_sform(None, code=0)
    img.to_filename(str(path))
    return path


def _run_child_cli(args, cwd):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "hksmooth_cli", *map(str, args)],
                          capture_output=True, text=True, env=env, timeout=120, cwd=cwd)


def test_zero_voxel_size_without_qform_or_sform_is_refused(volume, tmp_path):
    """nibabel used to replace it by 1 silently (its own unprefixed warning only), so sigma in mm^2
    meant something else along that axis."""
    _, data, _ = volume
    p = _codes0_image(tmp_path / "pix0.nii.gz", data, [0.0, 1.0, 2.0])
    proc = _run_child_cli([p, "--sigma", "1", "-o", tmp_path / "o.nii.gz"], tmp_path)
    assert proc.returncode == 2, proc.stderr
    line = _one_error_line(proc.stderr)
    assert "pix0.nii.gz" in line and "pixdim[1] = 0" in line and "voxel size" in line
    assert not (tmp_path / "o.nii.gz").exists()


def test_negative_voxel_size_is_stated_in_hksmooths_voice(volume, tmp_path):
    _, data, m = volume
    p = _codes0_image(tmp_path / "neg.nii.gz", data, [-2.0, 1.0, 1.0])
    proc = _run_child_cli([p, "--sigma", "1", "-o", tmp_path / "o.nii.gz"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hksmooth: "), proc.stderr
    assert "pixdim[1] = -2" in lines[0] and "using 2" in lines[0]
    assert "should be positive" not in proc.stderr  # nibabel's own words
    # the smoothing used a spacing of 2 along axis 0: the same as a well-formed header says
    ref = _write(tmp_path / "ref.nii.gz", data, np.diag([2.0, 1.0, 1.0, 1.0]))
    proc = _run_child_cli([ref, "--sigma", "1", "-o", tmp_path / "r.nii.gz"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    a = np.asanyarray(nib.load(str(tmp_path / "o.nii.gz")).dataobj)
    b = np.asanyarray(nib.load(str(tmp_path / "r.nii.gz")).dataobj)
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    assert np.abs(a[m] - data[m]).max() > 0.1  # and it did smooth


# --------------------------------------------- item 15: mask messages
def test_non_binary_mask_message_names_the_mask_and_its_flag(volume, tmp_path, capsys):
    path, _, m = volume
    prob = _write(tmp_path / "prob.nii.gz", np.where(m, 0.9, 0.1).astype(np.float32))
    line = _fails([path, "--sigma", "1", "--mask", prob], capsys, tmp_path)
    assert f"mask {prob}:" in line and "not binary" in line and "0.1" in line and "0.9" in line
    assert "--mask-threshold" in line
    assert "mask_threshold" not in line and f"image {path}" not in line


def test_empty_mask_after_threshold_names_the_mask(volume, tmp_path, capsys):
    path, _, m = volume
    prob = _write(tmp_path / "prob.nii.gz", np.where(m, 0.9, 0.1).astype(np.float32))
    line = _fails([path, "--sigma", "1", "--mask", prob, "--mask-threshold", "0.95"], capsys, tmp_path)
    assert f"mask {prob}:" in line and "empty" in line and "0.95" in line and "--mask-threshold" in line
    empty = _write(tmp_path / "empty.nii.gz", np.zeros(m.shape, np.uint8))
    line = _fails([path, "--sigma", "1", "--mask", empty], capsys, tmp_path)
    assert f"mask {empty}:" in line and "empty" in line


def test_mask_on_another_grid_says_the_shapes(volume, tmp_path, capsys):
    """99x117x95 against 197x233x189 used to be reported as an affine mismatch only."""
    path, _, _ = volume
    coarse = _write(tmp_path / "coarse.nii.gz", np.ones((6, 5, 3), np.uint8), np.diag([3.0, 2.0, 4.0, 1.0]))
    line = _fails([path, "--sigma", "1", "--mask", coarse], capsys, tmp_path)
    assert f"mask {coarse}:" in line and "6x5x3" in line and "12x10x6" in line and "affine" in line
    assert "resample" in line


def test_mask_error_keeps_library_words_for_library_callers(volume):
    """The library's message names the keyword argument, not a CLI flag; the parts survive pickling."""
    import pickle

    import hksmooth

    path, data, m = volume
    img = nib.load(str(path))
    with pytest.raises(MaskError) as info:
        hksmooth.smooth_image(img, sigma=1.0, mask=np.where(m, 0.9, 0.1))
    err = info.value
    assert "mask_threshold" in str(err) and "--" not in str(err)
    assert err.parameter == "mask_threshold" and "not binary" in err.problem
    back = pickle.loads(pickle.dumps(err))
    assert (back.problem, back.remedy, back.parameter, str(back)) == (err.problem, err.remedy, err.parameter, str(err))


def test_every_command_reports_errors_in_one_form(volume, tmp_path, capsys):
    """``hksmooth: error: `` for every command and every kind of error (it used to vary:
    ``hksmooth: error:``, ``hksmooth:``, ``hksmooth surface:``, ``hksmooth ttest:``)."""
    path, _, m = volume
    mask = _write(tmp_path / "m.nii.gz", m.astype(np.uint8))
    cases = [
        [path],  # argparse: --sigma missing
        [path, "--sigma", "1", "-o", tmp_path / "o.png"],  # UsageError in main
        [path, "--sigma", "1", "--edge-length", "1"],
        ["surface", tmp_path / "missing.gii", "--data", "coords", "--sigma", "1", "-o", tmp_path / "o.vtk"],
        ["surface", tmp_path / "missing.gii", "--data", "coords", "--sigma", "1", "--bc", "dirichlet"],
        ["ttest", "--a", path, "--b", mask, tmp_path / "x.nii.gz", "--mask", mask, "--sigma", "1", "-o", "g"],
        ["ttest", "--a", path, "--b", tmp_path / "x.nii.gz", "--mask", mask, "--sigma", "1", "-o", "g"],
        ["components", tmp_path / "missing.nii.gz"],
        ["components", mask, "-o", tmp_path / "labels.png"],
        ["hks", tmp_path / "missing.gii", "-o", tmp_path / "h.func.gii"],
    ]
    for argv in cases:
        line = _fails(argv, capsys, tmp_path)
        assert not line[len("hksmooth: error: "):].startswith("hksmooth"), line


# ------------------------------------------------- item 16: output places
def test_default_output_goes_to_the_current_directory(volume, tmp_path, capsys, monkeypatch):
    _, data, _ = volume
    readonly_data = tmp_path / "dataset"
    readonly_data.mkdir()
    image = _write(readonly_data / "sub01.nii.gz", data)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    code, out, err = _run([image, "--fwhm", "3"], capsys)
    assert code == 0, err
    assert out.strip() == "sub01_hksmooth-fwhm3.nii.gz"
    assert _files(work) == ["sub01_hksmooth-fwhm3.json", "sub01_hksmooth-fwhm3.nii.gz"]
    assert _files(readonly_data) == ["sub01.nii.gz"]
    assert "current directory" in _run(["--help"], capsys)[1]


# ---------------------------------------------------- item 18: --help
def test_help_usage_lists_the_subcommands(capsys):
    from hksmooth_cli.main import SUBCOMMAND_MODULES as SUBCOMMANDS

    code, out, _ = _run(["--help"], capsys)
    assert code == 0
    usage = out.split("\n\n", 1)[0]
    assert usage.startswith("usage: hksmooth")
    assert "IMAGE" in usage and "--sigma" in usage
    for name in SUBCOMMANDS:
        assert name in usage, usage
    assert {"components", "hks", "surface", "ttest"} <= set(SUBCOMMANDS)


# ------------------------------------- item 17: the CLI reports exact tests
def test_ttest_reports_the_exact_count_and_the_smallest_p(tmp_path, capsys):
    """4 + 4 subjects with --n-perm 999: all C(8, 4) = 70 splits, smallest FWER p 2/70."""
    rng = np.random.default_rng(RNG_SEED + 1)
    shape = (7, 6, 3)
    mask = np.zeros(shape, np.uint8)
    mask[1:6, 1:5, 1:2] = 1
    files = [_write(tmp_path / f"s{i}.nii.gz", np.where(mask > 0, rng.standard_normal(shape) + 3.0 * (i < 4), 0.0)
                    .astype(np.float32)) for i in range(8)]
    _write(tmp_path / "mask.nii.gz", mask)
    argv = ["ttest", "--a", *files[:4], "--b", *files[4:], "--mask", tmp_path / "mask.nii.gz", "--sigma", "1",
            "--n-perm", "999", "-o", tmp_path / "g"]
    code, out, err = _run(argv, capsys)
    assert code == 0, err
    assert "all 70 ways to split 4 + 4 subjects" in out and "smallest attainable p FWER 0.02857" in out
    assert "(exact, 70 labellings)" in out
    assert "exact=70" in str(nib.load(str(tmp_path / "g_pfwer.nii.gz")).header["descrip"])
    p = np.asanyarray(nib.load(str(tmp_path / "g_pfwer.nii.gz")).dataobj)[mask > 0]
    np.testing.assert_allclose(p * 70, np.round(p * 70), atol=1e-4)  # multiples of 1/70 (float32)
    assert p.min() >= 2 / 70 - 1e-6


def test_ttest_warns_when_no_point_can_be_significant(small_study, capsys):
    code, out, err = _run(small_study, capsys)  # 3 + 3 subjects: 20 splits, p >= 0.1
    assert code == 0, err
    assert "all 20 ways" in out and "smallest attainable p FWER 0.1" in out
    assert "no voxels can be significant at FWER 0.05" in err


def test_main_puts_the_previous_sigterm_handler_back(capsys):
    """main() installs its SIGTERM handler only while it runs (scripts and tests call it in-process)."""
    before = signal.getsignal(signal.SIGTERM)
    code, _, _ = _run(["--version"], capsys)
    assert code == 0 and signal.getsignal(signal.SIGTERM) is before


# ------------------------- issue 24 item 4: both signals, the whole --stack write
#: a child ``hksmooth`` that signals itself at chosen points of its write (argv: first signal, where it
#: comes, second signal, where it comes, CLI args...).  ``mkstemp``: right after the temporary file is
#: created; ``write``: once the temporary NIfTI is written; ``cleanup``: while a temporary file is being
#: removed; ``message``: while the "interrupted" line is being made.
_SELF_SIGNALLING = textwrap.dedent(
    """
    import os, signal, sys, tempfile
    import nibabel as nib
    import hksmooth.io.files as files
    import hksmooth_cli.main as cli

    first, first_at, second, second_at = sys.argv[1:5]
    sent = []

    def send(where):
        if not sent and where == first_at:
            sent.append(first)
            os.kill(os.getpid(), getattr(signal, first))
        elif len(sent) == 1 and where == second_at:
            sent.append(second)
            os.kill(os.getpid(), getattr(signal, second))

    real_mkstemp = tempfile.mkstemp

    def mkstemp(*args, **kwargs):
        made = real_mkstemp(*args, **kwargs)
        if not kwargs.get("prefix", "").startswith(".hksmooth-probe"):
            send("mkstemp")
        return made

    tempfile.mkstemp = mkstemp
    real_write = nib.Nifti1Image.to_filename

    def to_filename(self, filename, **kwargs):
        real_write(self, filename, **kwargs)
        send("write")

    nib.Nifti1Image.to_filename = to_filename
    real_remove = files._remove

    def remove(path):
        send("cleanup")
        real_remove(path)

    files._remove = remove
    real_line = cli.error_line

    def error_line(message):
        send("message")
        return real_line(message)

    cli.error_line = error_line
    code = cli.main(sys.argv[5:])
    print("signals sent:", " ".join(sent))
    sys.exit(code)
    """
)


@pytest.mark.parametrize("first, first_at, second, second_at, code, word", [
    ("SIGINT", "mkstemp", "SIGINT", "never", 130, "interrupted"),
    ("SIGINT", "write", "SIGINT", "cleanup", 130, "interrupted"),
    ("SIGTERM", "write", "SIGTERM", "message", 143, "terminated"),
    ("SIGTERM", "write", "SIGINT", "cleanup", 143, "terminated"),
])
def test_a_second_signal_during_the_stack_write_changes_nothing(volume, tmp_path, first, first_at, second, second_at,
                                                                code, word):
    """A signal right after the temporary file was created left it behind (0 bytes); a second Ctrl-C while
    the first one's cleanup ran left the temporary file, or printed a KeyboardInterrupt traceback and
    killed the process by the signal.  Now: one line, the signal's exit code, and nothing left."""
    path, _, _ = volume
    outdir = tmp_path / "out"
    outdir.mkdir()
    script = tmp_path / "self_signalling.py"
    script.write_text(_SELF_SIGNALLING)
    proc = subprocess.run(
        [sys.executable, str(script), first, first_at, second, second_at, str(path), "--sigma", "1", "2", "--stack",
         "-o", str(outdir / "stack.nii.gz")],
        capture_output=True, text=True, timeout=120, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"),
    )
    sent = [first] if second_at == "never" else [first, second]
    assert proc.stdout.strip() == "signals sent: " + " ".join(sent), (proc.stdout, proc.stderr)
    assert proc.returncode == code, proc.stderr
    assert f"{word}; no output written" in _one_error_line(proc.stderr)
    assert _files(outdir) == []  # no output, no sidecar, no hidden temporary file
