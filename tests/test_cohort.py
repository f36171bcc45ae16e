"""Cohort smoothing on Dask (``hksmooth batch``, ``hk.smooth_cohort``) and permutations over workers.

Every cluster here is on 127.0.0.1, has at most 2 workers, and is torn down
in a ``finally``: a module-scoped ``LocalCluster``, the local cluster that
``hksmooth batch`` starts itself, and one ``dask scheduler`` / ``dask worker``
pair started as subprocesses on free ports.  Masks are tiny (a few hundred
voxels), so each test takes seconds.

References: the batch outputs are compared with single ``hksmooth`` runs (the
same code path, to 1e-6) and with ``scipy.linalg.expm`` of the domain's
operators (independent of the Chebyshev and eigen solvers), so a batch that
skipped smoothing or used a wrong sigma fails.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import distributed
import nibabel as nib
import numpy as np
import pytest
import scipy.linalg as la

import hksmooth as hk
from hksmooth.cohort import COLUMNS, MANIFEST_NAME, read_manifest
from hksmooth.io import load_vertex_data, save_surface, save_vertex_data
from clihelpers import default_affine, run_cli, write_nifti


FWHM = 4.0
AFFINE = default_affine(spacing=(1.5, 1.0, 2.0))
# --fwhm 4 on this grid: the effective FWHM, calibrated per axis (tests/test_fwhm_convention.py checks it)
_BANDWIDTH = hk.Domain.from_mask(np.ones((2, 2, 2), bool), affine=AFFINE).bandwidth(fwhm=FWHM)
SIGMA, CONDUCTIVITY = _BANDWIDTH.sigma, _BANDWIDTH.conductivity
TAG = "fwhm4"
SEED = 20261215


def _mask() -> np.ndarray:
    """An L-shaped 3D block of 172 voxels (anisotropic spacing, one reentrant corner)."""
    m = np.zeros((11, 9, 6), dtype=bool)
    m[1:10, 1:8, 1:5] = True
    m[5:10, 4:8, 1:5] = False
    return m


@pytest.fixture(scope="module")
def cluster():
    """A 2-worker LocalCluster on 127.0.0.1 (processes, one thread each), closed after the module."""
    c = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                 dashboard_address=":0")
    try:
        client = distributed.Client(c)
        try:
            yield client
        finally:
            client.close()
    finally:
        c.close()


@pytest.fixture
def cohort(tmp_path):
    """A mask and 6 noisy subjects on its grid (NaN outside the mask in one, zeros in the others)."""
    rng = np.random.default_rng(SEED)
    m = _mask()
    mask = write_nifti(tmp_path / "mask.nii.gz", m.astype(np.uint8), AFFINE)
    subjects = []
    for i in range(6):
        data = np.zeros(m.shape, dtype=np.float32)
        x = np.arange(m.shape[0])[:, None, None]
        data[m] = (np.sin(x / 2.0) + rng.normal(0.0, 1.0, m.shape))[m]
        if i == 3:
            data[~m] = np.nan
        subjects.append(write_nifti(tmp_path / f"sub-{i:02d}.nii.gz", data, AFFINE))
    return tmp_path, mask, subjects


def _reference(data: np.ndarray, m: np.ndarray, sigma: float) -> np.ndarray:
    """``expm(-sigma A^-1 C) f`` inside the mask, by scipy (dense), on the voxel domain's operators
    (with the conductivity of the calibrated ``--fwhm``)."""
    dom = hk.Domain.from_mask(m, affine=AFFINE, conductivity=CONDUCTIVITY)
    ops = dom.operators("neumann")
    C = ops.stiffness.toarray()
    a = ops.mass.diagonal()
    f = dom.from_volume(data)
    return dom.to_mask_values(la.expm(-sigma * C / a[:, None]) @ f)


def _single_run(src: Path, mask: Path, out: Path, capsys, *extra):
    code, _, err = run_cli([src, "--mask", mask, "--fwhm", FWHM, "-o", out, *extra], capsys)
    assert code == 0, err
    return np.asanyarray(nib.load(str(out)).dataobj)


def _batch_outputs(out_dir: Path, subjects):
    return [out_dir / f"{s.name[: -len('.nii.gz')]}_hksmooth-{TAG}.nii.gz" for s in subjects]


# --------------------------------------------------------------- batch runs
def test_batch_equals_single_runs_and_expm(cohort, capsys):
    """Default local cluster (started and stopped by the command): outputs = hksmooth runs = expm."""
    d, mask, subjects = cohort
    code, out, err = run_cli(["batch", *subjects, "--mask", mask, "--fwhm", FWHM, "-o", d / "out", "--workers", 2],
                             capsys)
    assert code == 0, err
    assert "6 inputs: 6 done" in out
    m = _mask()
    for src, res in zip(subjects, _batch_outputs(d / "out", subjects)):
        img = nib.load(str(res))
        got = np.asanyarray(img.dataobj)
        assert got.dtype == np.float32 and np.allclose(img.affine, AFFINE)
        single = _single_run(src, mask, d / f"single_{src.name}", capsys)
        np.testing.assert_allclose(got, single, rtol=0, atol=1e-6, equal_nan=True)
        data = np.asanyarray(nib.load(str(src)).dataobj).astype(float)
        ref = _reference(data, m, SIGMA)
        # Chebyshev bound 1e-6 relative (mass norm) plus float32 storage (~1e-7 x |value|)
        np.testing.assert_allclose(got[m], ref, rtol=0, atol=2e-6 * np.abs(data[m]).max())
        # the smoothing is real: sigma 25% off is far outside that tolerance, as is no smoothing
        assert np.abs(_reference(data, m, 1.25 * SIGMA) - ref).max() > 100 * 2e-6 * np.abs(data[m]).max()
        assert np.abs(data[m] - ref).max() > 0.3
        # outside the mask: the input unchanged (zeros, or NaN for sub-03)
        np.testing.assert_array_equal(got[~m], data[~m].astype(np.float32))


def test_manifest_rows(cohort, cluster):
    d, mask, subjects = cohort
    summary = hk.smooth_cohort([str(d / "sub-*.nii.gz")], d / "out", fwhm=FWHM, mask=mask, client=cluster)
    assert summary.ok and len(summary) == 6 and summary.count("done") == 6
    assert summary.manifest == d / "out" / MANIFEST_NAME
    header = (d / "out" / MANIFEST_NAME).read_text().splitlines()[0].split("\t")
    assert tuple(header) == COLUMNS
    assert header[:10] == ["input", "output", "sigma", "bc", "mass", "method", "error_bound", "seconds", "status",
                           "message"]
    rows = read_manifest(summary.manifest)
    auto, _ = hk.smoothing.choose_method(hk.Domain.from_mask(_mask(), affine=AFFINE, conductivity=CONDUCTIVITY), SIGMA)
    assert [r.input for r in rows] == [str(s) for s in subjects]  # glob matches in sorted order
    for row, src, res in zip(rows, subjects, _batch_outputs(d / "out", subjects)):
        assert row.output == str(res) and res.exists()
        assert row.status == "done" and row.message == ""
        assert row.sigma == pytest.approx(SIGMA, rel=1e-9)
        assert (row.bc, row.mass, row.method) == ("neumann", "lumped", auto)
        assert 0 <= row.error_bound <= 1e-6
        assert 0 < row.seconds < 60
        assert row.input_sha256 == hashlib.sha256(src.read_bytes()).hexdigest()
        assert "sigma=" in row.options and "bc=neumann" in row.options
    assert rows == list(summary.records)
    frame = summary.to_frame()  # pandas is installed with the test extra (nilearn needs it)
    assert list(frame.columns) == list(COLUMNS) and (frame["status"] == "done").all()


@pytest.mark.parametrize("method", ["spectral", "exact"])
def test_each_method_equals_single_runs(cohort, cluster, capsys, method):
    d, mask, subjects = cohort
    summary = hk.smooth_cohort(subjects[:3], d / "out", fwhm=FWHM, mask=mask, method=method, client=cluster)
    assert summary.ok
    assert {r.method for r in summary} == {method}
    for src, res in zip(subjects[:3], _batch_outputs(d / "out", subjects[:3])):
        single = _single_run(src, mask, d / f"single_{src.name}", capsys, "--method", method)
        np.testing.assert_allclose(np.asanyarray(nib.load(str(res)).dataobj), single, rtol=0, atol=1e-6,
                                   equal_nan=True)


def test_bad_subjects_fail_alone(cohort, capsys):
    d, mask, subjects = cohort
    m = _mask()
    corrupt = d / "sub-90.nii.gz"
    corrupt.write_bytes(subjects[0].read_bytes()[:400])  # truncated gzip
    shape = write_nifti(d / "sub-91.nii.gz", np.zeros((11, 9, 7), np.float32), AFFINE)
    affine = write_nifti(d / "sub-92.nii.gz", np.ones(m.shape, np.float32), default_affine(spacing=(1, 1, 1)))
    nan = np.ones(m.shape, np.float32)
    nan[tuple(np.argwhere(m)[7])] = np.nan
    nan_in = write_nifti(d / "sub-93.nii.gz", nan, AFFINE)
    missing = d / "sub-94.nii.gz"
    bad = [corrupt, shape, affine, nan_in, missing]
    report = d / "batch.html"
    code, out, err = run_cli(["batch", *subjects, *bad, "--mask", mask, "--fwhm", FWHM, "-o", d / "out",
                              "--workers", 2, "--report", report], capsys)
    assert code == 2
    # the batch report (issue 13): one row per input, the failures first, a thumbnail per smoothed subject
    from hksmooth.qc import read_provenance

    page = report.read_text(encoding="utf-8")
    assert str(report) in out.split()
    names = [s.name for s in [*subjects, *bad]]
    first = {name: page.index(f">{name}<") for name in names}
    assert max(first[b.name] for b in bad) < min(first[s.name] for s in subjects)
    assert page.count("data:image/png;base64,") >= len(subjects)
    assert read_provenance(page)["command"].startswith("hksmooth batch")
    lines = [ln for ln in err.splitlines() if ln.startswith("hksmooth batch:") and "failed;" in ln]
    assert len(lines) == 1 and lines[0].startswith("hksmooth batch: 5 of 11 inputs failed; first: image ")
    rows = {Path(r.input).name: r for r in read_manifest(d / "out" / MANIFEST_NAME)}
    assert all(rows[s.name].status == "done" and Path(rows[s.name].output).exists() for s in subjects)
    expect = {
        corrupt.name: "corrupt or truncated",
        shape.name: "does not match the mask",
        affine.name: "different affines",
        nan_in.name: "NaN or Inf",
        missing.name: "no such file",
    }
    for name, words in expect.items():
        row = rows[name]
        assert row.status == "failed" and words in row.message and name in row.message, row
        assert not Path(row.output).exists()
    # nothing half-written anywhere
    assert not [p for p in (d / "out").iterdir() if p.name.startswith(".")]


def test_resume_redoes_nothing_then_only_what_changed(cohort, cluster):
    d, mask, subjects = cohort
    out_dir = d / "out"
    first = hk.smooth_cohort(subjects, out_dir, fwhm=FWHM, mask=mask, client=cluster)
    assert first.count("done") == 6
    outputs = _batch_outputs(out_dir, subjects)
    stamps = [p.stat().st_mtime_ns for p in outputs]
    with pytest.raises(hk.HKSmoothError, match="manifest of an earlier batch"):
        hk.smooth_cohort(subjects, out_dir, fwhm=FWHM, mask=mask, client=cluster)
    again = hk.smooth_cohort(subjects, out_dir, fwhm=FWHM, mask=mask, client=cluster, resume=True)
    assert again.count("skipped") == 6 and again.ok
    assert [p.stat().st_mtime_ns for p in outputs] == stamps  # nothing rewritten
    assert [r.seconds for r in again] == [r.seconds for r in first]  # the earlier rows, kept
    # one input changes: only it is redone
    data = np.asanyarray(nib.load(str(subjects[2])).dataobj) * 2
    write_nifti(subjects[2], data, AFFINE)
    third = hk.smooth_cohort(subjects, out_dir, fwhm=FWHM, mask=mask, client=cluster, resume=True)
    assert [r.status for r in third] == ["skipped", "skipped", "done", "skipped", "skipped", "skipped"]
    assert [p.stat().st_mtime_ns for i, p in enumerate(outputs) if i != 2] == stamps[:2] + stamps[3:]
    # other options (same output names): everything is redone
    fourth = hk.smooth_cohort(subjects, out_dir, fwhm=FWHM, mask=mask, client=cluster, resume=True, bc="dirichlet")
    assert fourth.count("done") == 6 and {r.bc for r in fourth} == {"dirichlet"}


def test_interrupted_batch_leaves_pending_rows_and_resume_finishes(cohort, cluster, monkeypatch):
    """Ctrl-C after the first finished subject: tasks cancelled, manifest written, resume does the rest."""
    d, mask, subjects = cohort
    calls = []

    def interrupt(progress):
        calls.append(progress)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        hk.smooth_cohort(subjects, d / "out", fwhm=FWHM, mask=mask, client=cluster, progress=interrupt)
    rows = read_manifest(d / "out" / MANIFEST_NAME)
    assert len(rows) == 6 and len(calls) == 1
    statuses = [r.status for r in rows]
    assert statuses.count("done") >= 1 and set(statuses) <= {"done", "pending"}
    assert all(Path(r.output).exists() for r in rows if r.status == "done")
    resumed = hk.smooth_cohort(subjects, d / "out", fwhm=FWHM, mask=mask, client=cluster, resume=True)
    assert resumed.ok and resumed.count("skipped") == statuses.count("done")


def _die_mid_write(marker: str):
    """Installed on the workers: the first NIfTI write anywhere kills its worker half-way."""
    import hksmooth.io.nifti as nifti

    original = nifti.atomic_write

    def dying(path, write, *, suffix="", force=False):
        if os.path.exists(marker):
            return original(path, write, suffix=suffix, force=force)

        def half(tmp):
            open(marker, "w").close()
            write(tmp)
            with open(tmp, "r+b") as fh:
                fh.truncate(os.path.getsize(tmp) // 2)
            os._exit(1)  # the worker dies with a half-written temporary file

        return original(path, half, suffix=suffix, force=force)

    nifti.atomic_write = dying


@contextlib.contextmanager
def _one_worker_client():
    c = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                 dashboard_address=":0")
    try:
        with distributed.Client(c) as client:
            yield client
    finally:
        c.close()


@pytest.mark.parametrize("workers", [2, 1])
def test_worker_killed_mid_write_is_retried_and_no_partial_output(cohort, cluster, workers):
    """Two workers: Dask runs the task again; one worker: the shared object died with it and is sent again."""
    d, mask, subjects = cohort
    marker = d / "died"
    with contextlib.ExitStack() as stack:
        client = cluster if workers == 2 else stack.enter_context(_one_worker_client())
        client.run(_die_mid_write, str(marker))
        summary = hk.smooth_cohort(subjects, d / "out", fwhm=FWHM, mask=mask, client=client)
        client.wait_for_workers(workers, timeout=30)
    assert marker.exists()  # a worker did die
    assert summary.ok and summary.count("done") == 6, [r.message for r in summary]
    m = _mask()
    for src, res in zip(subjects, _batch_outputs(d / "out", subjects)):
        data = np.asanyarray(nib.load(str(src)).dataobj).astype(float)
        got = np.asanyarray(nib.load(str(res)).dataobj)  # complete files: nibabel reads them
        np.testing.assert_allclose(got[m], _reference(data, m, SIGMA), atol=2e-6 * np.abs(data[m]).max())
    assert not [p for p in (d / "out").iterdir() if p.name.startswith(".")]  # the dead worker's temporary is gone


def test_masks_grouped_by_content_and_surface_eigenbasis_solved_once(tmp_path, cluster, monkeypatch, icosphere):
    import hksmooth.smoothing as smoothing

    solves = []
    real = smoothing.compute_eigenbasis
    monkeypatch.setattr(smoothing, "compute_eigenbasis", lambda *a, **k: solves.append(1) or real(*a, **k))
    v, f = icosphere(10.0, 3)
    mesh = save_surface(tmp_path / "lh.sphere.surf.gii", v, f)
    rng = np.random.default_rng(SEED)
    files = [save_vertex_data(tmp_path / f"s{i}.func.gii", rng.normal(size=len(v)), names=["thickness"])
             for i in range(4)]
    summary = hk.smooth_cohort(files, tmp_path / "out", sigma=4.0, surface=mesh, method="spectral", client=cluster)
    assert summary.ok and {r.method for r in summary} == {"spectral"}
    assert len(solves) == 1  # one eigenbasis for the 4 subjects (the workers only receive it)
    dom = hk.Domain.from_mesh(v, f)
    basis = real(dom, None, sigma=4.0, tol=1e-6)
    for src, row in zip(files, summary):
        assert Path(row.output).name == f"{src.name[: -len('.func.gii')]}_hksmooth-sigma4.func.gii"
        got = load_vertex_data(row.output).values
        ref = hk.heat_kernel_smooth(load_vertex_data(src).values, basis, 4.0)
        np.testing.assert_allclose(got.ravel(), ref.ravel(), rtol=0, atol=1e-6)
    # two masks with equal content and one other: two domains, two groups
    m = _mask()
    m2 = m.copy()
    m2[1, 1, 1] = False
    masks = [write_nifti(tmp_path / n, a.astype(np.uint8), AFFINE) for n, a in (("a.nii", m), ("b.nii", m),
                                                                                   ("c.nii", m2))]
    subjects = [write_nifti(tmp_path / f"v{i}.nii.gz", rng.normal(size=m.shape).astype(np.float32), AFFINE)
                for i in range(3)]
    import hksmooth.cohort.batch as batch

    built = []

    class Counting(hk.ImageSmoother):
        def __init__(self, *a, **k):
            built.append(1)
            super().__init__(*a, **k)

    monkeypatch.setattr(batch, "ImageSmoother", Counting)
    res = hk.smooth_cohort(subjects, tmp_path / "vol", sigma=SIGMA, mask=masks, client=cluster)
    assert res.ok and len(built) == 2
    assert len({r.options for r in res}) == 2 and res[0].options == res[1].options


# ------------------------------------------------------------ errors first
def test_usage_errors_write_nothing(cohort, capsys):
    d, mask, subjects = cohort
    code, _, err = run_cli(["batch", d / "nothing-*.nii.gz", "--mask", mask, "--fwhm", 4, "-o", d / "o1"], capsys)
    assert code == 2 and "matches no file" in err and not (d / "o1").exists()
    code, _, err = run_cli(["batch", subjects[0], "--data", subjects[1], "--fwhm", 4, "-o", d / "o2"], capsys)
    assert code == 2 and "--surface" in err
    code, _, err = run_cli(["batch", subjects[0], "--mask", mask, "--fwhm", 4, "-o", d / "o3", "--scheduler",
                            "tcp://127.0.0.1:1", "--workers", "2"], capsys)
    assert code == 2 and "--workers" in err
    empty = write_nifti(d / "empty.nii.gz", np.zeros(_mask().shape, np.uint8), AFFINE)
    code, _, err = run_cli(["batch", *subjects, "--mask", empty, "--fwhm", 4, "-o", d / "o4"], capsys)
    assert code == 2 and "empty" in err and not (d / "o4").exists()
    (d / "o5").mkdir()
    clash = _batch_outputs(d / "o5", subjects[:1])[0]
    clash.write_bytes(b"not mine")
    code, _, err = run_cli(["batch", *subjects, "--mask", mask, "--fwhm", 4, "-o", d / "o5"], capsys)
    assert code == 2 and "already exists" in err and clash.read_bytes() == b"not mine"
    assert sorted(p.name for p in (d / "o5").iterdir()) == [clash.name]


def test_input_list_file(cohort, cluster, capsys):
    d, mask, subjects = cohort
    listing = d / "subjects.txt"
    listing.write_text("# cohort\n" + "\n".join(f"{s.name}\t{mask.name}" for s in subjects[:3]) + "\n\n")
    inputs, masks = hk.cohort.read_input_list(listing)
    assert inputs == subjects[:3] and masks == [mask] * 3
    summary = hk.smooth_cohort(inputs, d / "out", fwhm=FWHM, mask=masks, client=cluster)
    assert summary.count("done") == 3, [(r.status, r.message) for r in summary]
    # the same list on the command line, on the fixture's cluster by its address
    code, out, err = run_cli(["batch", "--list", listing, "--fwhm", FWHM, "-o", d / "cli", "--scheduler",
                              cluster.scheduler.address], capsys)
    assert code == 0, err
    for row, res in zip(summary, _batch_outputs(d / "cli", subjects[:3])):
        np.testing.assert_array_equal(np.asanyarray(nib.load(str(res)).dataobj),
                                      np.asanyarray(nib.load(row.output).dataobj))


# ---------------------------------------------------- a cluster by address
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask_command():
    exe = Path(sys.executable).with_name("dask")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "dask"]


@contextlib.contextmanager
def _scheduler_and_worker(tmp_path):
    """``dask scheduler`` and one ``dask worker`` on 127.0.0.1, free ports, stopped on exit."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    logs = [open(tmp_path / "scheduler.log", "w"), open(tmp_path / "worker.log", "w")]
    procs = []
    try:
        procs.append(subprocess.Popen(
            _dask_command() + ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=logs[0], stderr=subprocess.STDOUT, env=env))
        procs.append(subprocess.Popen(
            _dask_command() + ["worker", address, "--host", "127.0.0.1", "--nworkers", "1", "--nthreads", "1",
                               "--no-dashboard", "--local-directory", str(tmp_path / "dask-worker")],
            stdout=logs[1], stderr=subprocess.STDOUT, env=env))
        deadline = time.monotonic() + 60
        while True:
            try:
                with distributed.Client(address, timeout=5) as c:
                    c.wait_for_workers(1, timeout=max(1.0, deadline - time.monotonic()))
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise RuntimeError("dask scheduler/worker did not start: "
                                       + (tmp_path / "scheduler.log").read_text()[-2000:]
                                       + (tmp_path / "worker.log").read_text()[-2000:])
                time.sleep(0.2)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        for fh in logs:
            fh.close()


def test_cluster_by_address_batch_and_ttest(cohort, capsys):
    d, mask, subjects = cohort
    with _scheduler_and_worker(d) as address:
        code, out, err = run_cli(["batch", *subjects, "--mask", mask, "--fwhm", FWHM, "-o", d / "out",
                                  "--scheduler", address], capsys)
        assert code == 0, err
        for src, res in zip(subjects, _batch_outputs(d / "out", subjects)):
            single = _single_run(src, mask, d / f"single_{src.name}", capsys)
            np.testing.assert_allclose(np.asanyarray(nib.load(str(res)).dataobj), single, atol=1e-6,
                                       equal_nan=True)
        args = ["ttest", "--a", *subjects[:3], "--b", *subjects[3:], "--mask", mask, "--fwhm", FWHM, "--n-perm",
                "300", "--seed", "7"]
        (d / "dist").mkdir()
        code, _, err = run_cli(args + ["-o", d / "dist" / "g", "--scheduler", address], capsys)
        assert code == 0, err
    (d / "one").mkdir()
    code, _, err = run_cli(args + ["-o", d / "one" / "g"], capsys)
    assert code == 0, err
    for key in ("t", "p", "pfwer", "pfdr"):
        a = np.asanyarray(nib.load(str(d / "dist" / f"g_{key}.nii.gz")).dataobj)
        b = np.asanyarray(nib.load(str(d / "one" / f"g_{key}.nii.gz")).dataobj)
        np.testing.assert_array_equal(a, b)


def test_permutation_test_over_workers_is_identical(cluster):
    rng = np.random.default_rng(SEED)
    N, n = 14, 700
    data = rng.normal(size=(N, n))
    data[:7, :50] += 1.0
    design = np.column_stack([np.ones(N), np.r_[np.ones(7), np.zeros(7)], rng.normal(size=N)])  # a nuisance too
    one = hk.permutation_test(data, design, [0, 1, 0], n_perm=999, seed=3)
    many = hk.permutation_test(data, design, [0, 1, 0], n_perm=999, seed=3, client=cluster)
    for name in ("t", "p_uncorrected", "p_fwer", "p_fdr", "max_null"):
        np.testing.assert_array_equal(getattr(many, name), getattr(one, name))
    assert many.threshold == one.threshold
    assert one.max_null.size == 999 and len(set(np.round(one.max_null, 12))) > 900  # real permutations
    other = hk.permutation_test(data, design, [0, 1, 0], n_perm=999, seed=4, client=cluster)
    assert not np.array_equal(other.max_null, one.max_null)
    a, b = data[:7], data[7:]
    np.testing.assert_array_equal(hk.two_sample_test(a, b, n_perm=200, seed=1, client=cluster).p_fwer,
                                  hk.two_sample_test(a, b, n_perm=200, seed=1).p_fwer)


def test_without_mask_each_subject_is_its_own_domain(cohort, cluster, capsys):
    """No mask: each image inside its finite nonzero voxels, as ``hksmooth IMAGE`` does."""
    d, _, subjects = cohort
    summary = hk.smooth_cohort(subjects[2:4], d / "out", fwhm=FWHM, client=cluster)
    assert summary.ok and "mask=own" in summary[0].options
    for src, row in zip(subjects[2:4], summary):
        code, _, err = run_cli([src, "--fwhm", FWHM, "-o", d / f"single_{src.name}"], capsys)
        assert code == 0, err
        np.testing.assert_allclose(np.asanyarray(nib.load(row.output).dataobj),
                                   np.asanyarray(nib.load(str(d / f"single_{src.name}")).dataobj), atol=1e-6,
                                   equal_nan=True)


def test_progress_lines_with_verbose(cohort, capsys):
    d, mask, subjects = cohort
    code, _, err = run_cli(["batch", *subjects[:3], "--mask", mask, "--fwhm", FWHM, "-o", d / "out",
                            "--workers", 1, "-v"], capsys)
    assert code == 0, err
    assert "local Dask cluster" in err
    last = [ln for ln in err.splitlines() if ln.startswith("hksmooth batch: 3/3 done")]
    assert last == ["hksmooth batch: 3/3 done, 0 failed, 0 remaining"]


def test_ctrl_c_stops_the_cluster_and_leaves_the_manifest(cohort):
    """SIGINT to ``hksmooth batch`` while one input (a FIFO nobody writes) can never be read."""
    import threading

    import psutil

    d, mask, subjects = cohort
    fifo = d / "sub-99.nii.gz"
    os.mkfifo(fifo)
    cmd = [sys.executable, "-m", "hksmooth_cli", "batch", *map(str, subjects), str(fifo), "--mask", str(mask),
           "--fwhm", str(FWHM), "-o", str(d / "out"), "--workers", "2", "-v"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    children = []
    try:
        deadline = time.monotonic() + 60
        while not any(" done, " in ln for ln in lines) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert any(" done, " in ln for ln in lines), "".join(lines)[-3000:]
        children = psutil.Process(proc.pid).children(recursive=True)
        assert children  # the local cluster's workers
        proc.send_signal(2)  # SIGINT, as Ctrl-C
        time.sleep(0.2)
        with contextlib.suppress(OSError):  # let the worker blocked on the FIFO go, so it stops at once
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        assert proc.wait(timeout=60) == 130
        reader.join(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = "".join(lines)
    assert "interrupted; the cluster is stopped" in text and "--resume" in text
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, alive
    rows = {Path(r.input).name: r for r in read_manifest(d / "out" / MANIFEST_NAME)}
    assert rows[fifo.name].status == "pending" and "interrupted" in rows[fifo.name].message
    done = [r for r in rows.values() if r.status == "done"]
    assert done and all(Path(r.output).exists() for r in done)
    assert {r.status for r in rows.values()} <= {"done", "pending"}
    for r in rows.values():  # a task already running when cancelled may finish: its output is whole
        if Path(r.output).exists():
            assert np.asanyarray(nib.load(r.output).dataobj).shape == _mask().shape
    assert not [p for p in (d / "out").iterdir() if p.name.startswith(".")]


# ------------------------------------------------ issue 24, items 1-5: nothing lost
def test_force_never_overwrites_an_input_a_mask_or_the_list(cohort, cluster, capsys):
    """Item 1: an output named like another input (``x`` and ``x_hksmooth-fwhm4`` smoothed into their own
    folder) used to replace that input with --force, which was then smoothed again."""
    d, mask, subjects = cohort
    inside = d / "in"
    inside.mkdir()
    x = inside / "x.nii.gz"
    x.write_bytes(subjects[0].read_bytes())
    x_out = inside / f"x_hksmooth-{TAG}.nii.gz"  # x's default output name, but another subject
    x_out.write_bytes(subjects[1].read_bytes())
    before = {p: p.read_bytes() for p in (x, x_out, mask)}
    address = cluster.scheduler.address
    code, _, err = run_cli(["batch", x, x_out, "--mask", mask, "--fwhm", FWHM, "-o", inside, "--force",
                            "--scheduler", address], capsys)
    assert code == 2 and f"output {x_out} (of input {x}) is also the input {x_out}" in err, err
    assert {p: p.read_bytes() for p in before} == before
    assert not (inside / MANIFEST_NAME).exists()
    # a mask named like an output, in the output directory
    m_out = d / f"sub-00_hksmooth-{TAG}.nii.gz"
    m_out.write_bytes(mask.read_bytes())
    code, _, err = run_cli(["batch", subjects[0], "--mask", m_out, "--fwhm", FWHM, "-o", d, "--force",
                            "--scheduler", address], capsys)
    assert code == 2 and "is also the mask" in err and m_out.read_bytes() == mask.read_bytes(), err
    # --report over the --list file, and a --list file where the manifest goes
    listing = d / "list.html"
    listing.write_text("\n".join(s.name for s in subjects[:2]) + "\n")
    text = listing.read_text()
    code, _, err = run_cli(["batch", "--list", listing, "--mask", mask, "--fwhm", FWHM, "-o", d / "o1",
                            "--report", listing, "--force", "--scheduler", address], capsys)
    assert code == 2 and "is the input file" in err and listing.read_text() == text, err
    (d / "o2").mkdir()
    in_out_dir = d / "o2" / MANIFEST_NAME
    in_out_dir.write_text("\n".join(f"../{s.name}" for s in subjects[:2]) + "\n")
    code, _, err = run_cli(["batch", "--list", in_out_dir, "--mask", mask, "--fwhm", FWHM, "-o", d / "o2",
                            "--force", "--scheduler", address], capsys)
    assert code == 2 and f"the manifest {in_out_dir} is also the input list" in err, err
    assert in_out_dir.read_text().startswith("../sub-00")


def _manifest_rows(summary):
    return read_manifest(summary.manifest)


def test_resume_redoes_an_output_that_no_longer_matches_the_manifest(cohort, cluster):
    """Item 2: an output cut to a third of its size used to be kept as done (``skipped``) by --resume."""
    d, mask, subjects = cohort
    out_dir = d / "out"
    first = hk.smooth_cohort(subjects[:3], out_dir, fwhm=FWHM, mask=mask, client=cluster)
    outputs = _batch_outputs(out_dir, subjects[:3])
    for row, res in zip(_manifest_rows(first), outputs):  # the output's size and hash are recorded
        assert row.output_bytes == res.stat().st_size
        assert row.output_sha256 == hashlib.sha256(res.read_bytes()).hexdigest()
    good = [res.read_bytes() for res in outputs]
    outputs[0].write_bytes(good[0][: len(good[0]) // 3])  # truncated
    flipped = bytearray(good[1])
    flipped[-5] ^= 0xFF  # same size, other content (the gzip trailer)
    outputs[1].write_bytes(bytes(flipped))
    again = hk.smooth_cohort(subjects[:3], out_dir, fwhm=FWHM, mask=mask, client=cluster, resume=True)
    assert [r.status for r in again] == ["done", "done", "skipped"]
    assert again[0].message == f"redone: the output had {len(good[0]) // 3} bytes, the earlier run wrote " \
                               f"{len(good[0])}"
    assert again[1].message == "redone: the output's content changed since the earlier run"
    assert [len(r) for r in (again.redone,)] == [2]
    m = _mask()
    for src, res in zip(subjects[:2], outputs[:2]):
        data = np.asanyarray(nib.load(str(src)).dataobj).astype(float)
        got = np.asanyarray(nib.load(str(res)).dataobj)  # readable again, and the smoothing
        np.testing.assert_allclose(got[m], _reference(data, m, SIGMA), rtol=0, atol=2e-6 * np.abs(data[m]).max())
    # the summary's counts are the manifest's rows
    rows = _manifest_rows(again)
    assert len(rows) == len(again) == again.count("done") + again.count("skipped")
    assert again.describe().startswith("3 inputs: 2 done (2 redone: input or output changed), 1 skipped")
    # a third run finds everything as recorded
    third = hk.smooth_cohort(subjects[:3], out_dir, fwhm=FWHM, mask=mask, client=cluster, resume=True)
    assert [r.status for r in third] == ["skipped"] * 3


def test_resume_retries_a_failed_subject_and_never_skips_it(cohort, cluster):
    """Item 2: a failed row is smoothed again on resume: failed again while the input is bad, done once fixed."""
    d, mask, subjects = cohort
    m = _mask()
    bad = np.ones(m.shape, np.float32)
    bad[tuple(np.argwhere(m)[3])] = np.nan
    sick = write_nifti(d / "sub-50.nii.gz", bad, AFFINE)
    first = hk.smooth_cohort([subjects[0], sick], d / "out", fwhm=FWHM, mask=mask, client=cluster)
    assert [r.status for r in first] == ["done", "failed"] and "NaN" in first[1].message
    again = hk.smooth_cohort([subjects[0], sick], d / "out", fwhm=FWHM, mask=mask, client=cluster, resume=True)
    assert [r.status for r in again] == ["skipped", "failed"] and "NaN" in again[1].message
    assert again[1].seconds != first[1].seconds  # run again, not the earlier row
    bad[~np.isfinite(bad)] = 2.0
    write_nifti(sick, bad, AFFINE)
    fixed = hk.smooth_cohort([subjects[0], sick], d / "out", fwhm=FWHM, mask=mask, client=cluster, resume=True)
    assert [r.status for r in fixed] == ["skipped", "done"]
    np.testing.assert_allclose(np.asanyarray(nib.load(fixed[1].output).dataobj)[m],
                               _reference(bad.astype(float), m, SIGMA), atol=2e-6 * 2)


def test_input_hash_covers_the_whole_file(tmp_path, cluster):
    """Item 2: a byte changed past the first MiB of an (uncompressed) input makes resume redo it."""
    shape = (64, 64, 72)  # 1.18 MB of float32
    m = np.zeros(shape, bool)
    m[2:8, 2:8, 2:8] = True
    mask = write_nifti(tmp_path / "mask.nii", m.astype(np.uint8), AFFINE)
    data = np.random.default_rng(SEED).normal(size=shape).astype(np.float32)
    src = write_nifti(tmp_path / "big.nii", data, AFFINE)
    first = hk.smooth_cohort([src], tmp_path / "out", sigma=1.0, mask=mask, client=cluster)
    assert first.ok
    raw = bytearray(src.read_bytes())
    offset = len(raw) - 4 * 1000  # a voxel in the last 4 kB: past the first MiB, outside the mask
    assert offset > 2**20
    voxel = np.unravel_index((offset - 352) // 4, shape, order="F")
    assert not m[voxel]
    raw[offset: offset + 4] = np.float32(123.5).tobytes()
    src.write_bytes(bytes(raw))
    again = hk.smooth_cohort([src], tmp_path / "out", sigma=1.0, mask=mask, client=cluster, resume=True)
    assert again[0].status == "done" and again[0].message == "redone: the input changed since the earlier run"
    assert np.asanyarray(nib.load(again[0].output).dataobj)[voxel] == np.float32(123.5)


def test_resume_reports_the_rows_of_inputs_not_given_now(cohort, cluster):
    """Item 2: the manifest keeps the rows of an earlier batch's other inputs; the summary says so and
    its counts add up to the manifest's rows."""
    d, mask, subjects = cohort
    hk.smooth_cohort(subjects[:4], d / "out", fwhm=FWHM, mask=mask, client=cluster)
    fewer = hk.smooth_cohort(subjects[:2], d / "out", fwhm=FWHM, mask=mask, client=cluster, resume=True)
    assert [r.status for r in fewer] == ["skipped", "skipped"]
    assert [r.input for r in fewer.earlier] == [str(s) for s in subjects[2:4]]
    rows = read_manifest(fewer.manifest)
    assert len(rows) == len(fewer) + len(fewer.earlier) == 4
    assert "2 inputs: 2 skipped" in fewer.describe()
    assert "2 more rows of an earlier batch for inputs not given now" in fewer.describe()


def test_manifest_round_trips_every_file_name(tmp_path, cluster):
    """Item 3: names with two spaces, a tab, a newline, a quote or bytes that are not UTF-8 used to be
    written as other names, so that --resume refused the outputs as "already exists"."""
    m = _mask()
    mask = write_nifti(tmp_path / "mask.nii.gz", m.astype(np.uint8), AFFINE)
    rng = np.random.default_rng(SEED)
    names = ["two  spaces.nii.gz", "a\ttab.nii.gz", "a\nnewline.nii.gz", 'a "quote" .nii.gz', " lead.nii.gz",
             os.fsdecode(b"latin-\xe9.nii.gz"), "cr\r.nii.gz"]
    subjects = [write_nifti(tmp_path / n, rng.normal(size=m.shape).astype(np.float32), AFFINE) for n in names]
    first = hk.smooth_cohort(subjects, tmp_path / "out", fwhm=FWHM, mask=mask, client=cluster)
    assert first.ok
    rows = read_manifest(first.manifest)
    assert [r.input for r in rows] == [str(s) for s in subjects]
    assert [r.output for r in rows] == [str(p) for p in _batch_outputs(tmp_path / "out", subjects)]
    assert all(Path(r.output).exists() for r in rows)
    again = hk.smooth_cohort(subjects, tmp_path / "out", fwhm=FWHM, mask=mask, client=cluster, resume=True)
    assert [r.status for r in again] == ["skipped"] * len(names)
    import pandas as pd  # another TSV reader gets the same names back

    frame = pd.read_csv(first.manifest, sep="\t", keep_default_na=False, encoding="utf-8",
                        encoding_errors="surrogateescape")
    assert list(frame["input"]) == [str(s) for s in subjects]


def test_input_list_keeps_spaces_at_the_ends_of_names(tmp_path):
    """Item 3: --list took ``"a.nii.gz "`` for ``a.nii.gz`` (another file, or a missing one)."""
    listing = tmp_path / "subjects.txt"
    listing.write_text("two  spaces.nii.gz\ntrailing.nii.gz \n lead.nii.gz\tmask .nii.gz\n# note\n\n")
    inputs, masks = hk.cohort.read_input_list(listing)
    assert [p.name for p in inputs] == ["two  spaces.nii.gz", "trailing.nii.gz ", " lead.nii.gz"]
    assert [m if m is None else m.name for m in masks] == [None, None, "mask .nii.gz"]


def test_sigterm_stops_the_batch_with_exit_143(cohort, cluster, capsys, monkeypatch):
    """Item 4: SIGTERM (a batch system's time limit) used to end ``hksmooth batch`` with 130, Ctrl-C's code."""
    import signal

    import hksmooth_cli.batch as cli_batch

    d, mask, subjects = cohort

    def terminate_on_first(progress):
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(cli_batch, "_progress_printer", lambda *args: terminate_on_first)
    code, _, err = run_cli(["batch", *subjects, "--mask", mask, "--fwhm", FWHM, "-o", d / "out", "--scheduler",
                            cluster.scheduler.address], capsys)
    assert code == 143, err
    assert "hksmooth batch: terminated; the cluster is stopped" in err and "--resume" in err
    rows = read_manifest(d / "out" / MANIFEST_NAME)
    assert {r.status for r in rows} <= {"done", "pending"} and "done" in {r.status for r in rows}


def _readme_cohort_snippet() -> str:
    """The README's Python recipe that runs ``smooth_cohort``, as a user copies it into a script."""
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    blocks = [b for b in re.findall(r"^```python\n(.*?)^```\n", readme, re.M | re.S) if "smooth_cohort(" in b]
    assert len(blocks) == 1, blocks
    return blocks[0]


def test_readme_cohort_recipe_without_its_guard_says_why_and_blocks_nothing(tmp_path):
    """Item 5: the recipe copied into a script without its ``if __name__ == "__main__":`` guard failed with
    "Nanny failed to start" and left a manifest of pending rows that refused the next run.  Now the error says
    what the guard is for, and no manifest is left (tests/test_readme.py runs the guarded recipe as copied)."""
    import textwrap

    snippet = _readme_cohort_snippet()
    assert 'if __name__ == "__main__":' in snippet
    head, body = snippet.split('if __name__ == "__main__":', 1)
    body = body.split("\n", 1)[1]  # the guarded lines, without the guard's own line
    unguarded = head + textwrap.dedent(body)
    unguarded = re.sub(r"n_workers=\d+", "n_workers=1", unguarded)  # one worker process is enough to fail
    (tmp_path / "examples").symlink_to(Path(__file__).resolve().parents[1] / "examples")
    (tmp_path / "script.py").write_text(unguarded)
    done = subprocess.run([sys.executable, "script.py"], cwd=tmp_path, capture_output=True, text=True, timeout=240,
                          env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    assert done.returncode != 0
    assert 'under `if __name__ == "__main__":`' in done.stderr, done.stderr[-3000:]
    assert "imports the main script again" in done.stderr
    assert not list(tmp_path.rglob(MANIFEST_NAME))  # nothing that refuses the next run


def test_a_manifest_of_a_batch_that_did_nothing_blocks_nothing(cohort, cluster):
    """Item 5: a batch killed before any subject finished leaves only pending rows; a new run (no --resume)
    takes the directory instead of refusing it."""
    d, mask, subjects = cohort
    from hksmooth.cohort import CohortRecord, write_manifest

    (d / "out").mkdir()
    write_manifest(d / "out" / MANIFEST_NAME, [CohortRecord(input=str(s), output="", sigma=SIGMA, bc="neumann")
                                               for s in subjects[:2]])
    summary = hk.smooth_cohort(subjects[:2], d / "out", fwhm=FWHM, mask=mask, client=cluster)
    assert summary.count("done") == 2
    # a manifest with a finished row still refuses
    with pytest.raises(hk.HKSmoothError, match="manifest of an earlier batch"):
        hk.smooth_cohort(subjects[:2], d / "out", fwhm=FWHM, mask=mask, client=cluster)


def test_batch_report_provenance_lists_every_input(cohort, cluster, capsys):
    """Item 18: the batch report's provenance said "No input files (data given in memory)" although every
    input was a file; now it lists each with the SHA-256 of the manifest, and the mask."""
    from hksmooth.qc import read_provenance

    d, mask, subjects = cohort
    report = d / "batch.html"
    code, _, err = run_cli(["batch", *subjects[:3], "--mask", mask, "--fwhm", FWHM, "-o", d / "out", "--report",
                            report, "--scheduler", cluster.scheduler.address], capsys)
    assert code == 0, err
    page = report.read_text(encoding="utf-8")
    assert "No input files" not in page
    listed = {(f["role"], f["path"]): f["sha256"] for f in read_provenance(page)["inputs"]}
    expected = {("input", str(s)): hashlib.sha256(s.read_bytes()).hexdigest() for s in subjects[:3]}
    expected[("mask", str(mask))] = hashlib.sha256(mask.read_bytes()).hexdigest()
    assert listed == expected
