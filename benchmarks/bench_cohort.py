"""Benchmark: a cohort of subjects smoothed on Dask (``hk.smooth_cohort``) against a sequential loop.

Prints one JSON object.  Both cases use synthetic subjects written to a
temporary directory first (not timed):

* **volume**: ``--subjects`` (100) float32 images on nilearn's 2 mm MNI152
  brain mask (235k voxels), FWHM 6 mm (the exact method).  Baseline: one
  process looping ``load_nifti`` / ``smooth_image`` / ``save_nifti`` over the
  subjects, which is what a shell loop of ``hksmooth`` does minus the
  interpreter start.  Cohort: ``smooth_cohort`` on a LocalCluster of
  ``--workers`` (2) workers, one thread each, started before the clock (its
  start-up is reported separately).  Target: throughput ratio >= 1.7 on 2
  workers.
* **surface**: the same number of per-vertex files on the fsaverage5 left
  white surface (10,242 vertices), FWHM 40 mm, spectral method with
  ``tol=1e-3`` (about 300 modes).  Baseline: a loop of
  ``heat_kernel_smooth(values, domain, ...)``, which solves the eigenbasis
  for every subject (as one ``hksmooth surface`` run per subject does); it is
  timed on ``--surface-baseline`` (3) subjects and scaled to the cohort.
  Cohort: one eigenbasis, sent to the workers once.  The eigen-solves are
  counted in the client and in every worker (target: 1 in all, 0 on the
  workers).

On a shared machine the wall-clock ratio depends on what else runs; the CPU
seconds per subject (sequential process, and all workers together) and the
ratio they imply for free cores (``throughput_ratio_if_cores_free``) do not,
and the 1-minute load average is printed beside them.

Also: the scheduler's overhead per task (``--overhead-tasks`` empty tasks
through ``client.map``; and, from the volume batch, the wall time times the
workers minus the time spent inside the tasks, per task), and the peak
resident memory of each worker (``VmHWM``, workers started fresh for
this benchmark) next to the size of one subject and of the shared object.

Usage::

    python benchmarks/bench_cohort.py                 # 100 subjects (a few minutes on 2 cores)
    python benchmarks/bench_cohort.py --subjects 20   # quicker

Set ``OPENBLAS_NUM_THREADS=1`` (done here if unset): one BLAS thread per
process, so that 2 workers use 2 cores.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import pickle  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hksmooth as hk  # noqa: E402
import hksmooth.smoothing as smoothing  # noqa: E402
from hksmooth.cohort import cohort_client  # noqa: E402
from hksmooth.io import load_nifti, load_surface, load_vertex_data, save_nifti, save_vertex_data  # noqa: E402

TARGETS = {"volume_throughput_ratio": 1.7, "surface_eigen_solves": 1}
SEED = 20261215


def _noop(i):
    return i


def _peak_rss_mb():
    """Peak resident memory of this process (``VmHWM``: its own, not inherited across exec), MB."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:  # pragma: no cover - not Linux
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cpu_seconds():
    """User plus system CPU seconds of this process so far."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _install_solve_counter():
    """On a worker: count calls of the eigen-solver made there."""
    import hksmooth.smoothing as sm

    if not hasattr(sm, "_bench_solves"):
        real = sm.compute_eigenbasis
        sm._bench_solves = [0]

        def counted(*a, **k):
            sm._bench_solves[0] += 1
            return real(*a, **k)

        sm.compute_eigenbasis = counted
    return 0


def _solve_count():
    import hksmooth.smoothing as sm

    return sm._bench_solves[0] if hasattr(sm, "_bench_solves") else 0


def brain_mask():
    from nilearn import datasets

    img = datasets.load_mni152_brain_mask(resolution=2)
    m = np.asarray(img.dataobj) > 0
    import nibabel as nib

    out = nib.Nifti1Image(m.astype(np.uint8), img.affine)
    return out, m


def write_volume_subjects(d: Path, n: int):
    import nibabel as nib

    mask_img, m = brain_mask()
    mask_path = d / "mask.nii.gz"
    mask_img.to_filename(str(mask_path))
    rng = np.random.default_rng(SEED)
    xyz = np.argwhere(m)
    paths = []
    for i in range(n):
        data = np.zeros(m.shape, dtype=np.float32)
        data[m] = (np.sin(xyz[:, 0] / 6.0 + i) + rng.normal(0.0, 1.0, len(xyz))).astype(np.float32)
        p = d / f"sub-{i:03d}.nii.gz"
        nib.Nifti1Image(data, mask_img.affine).to_filename(str(p))
        paths.append(p)
    return mask_path, paths, int(m.sum()), m.shape


def write_surface_subjects(d: Path, n: int):
    from nilearn import datasets

    fs = datasets.fetch_surf_fsaverage("fsaverage5")
    mesh = Path(fs["white_left"])
    v, f = load_surface(mesh)
    rng = np.random.default_rng(SEED)
    paths = []
    for i in range(n):
        values = np.sin(v[:, 1] / 20.0 + i) + rng.normal(0.0, 1.0, len(v))
        paths.append(save_vertex_data(d / f"s{i:03d}.thickness.func.gii", values, names=["thickness"]))
    return mesh, paths, v, f


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--surface-baseline", type=int, default=3, help="subjects timed in the surface baseline loop")
    ap.add_argument("--overhead-tasks", type=int, default=1000)
    ap.add_argument("--skip-surface", action="store_true")
    args = ap.parse_args(argv)
    import distributed
    import nibabel as nib

    res = {"subjects": args.subjects, "workers": args.workers, "cpus": len(os.sched_getaffinity(0)),
           "hksmooth": hk.__version__, "dask": distributed.__version__, "targets": TARGETS}
    fwhm = 6.0
    with tempfile.TemporaryDirectory(prefix="hksmooth-bench-cohort-") as tmp:
        tmp = Path(tmp)
        (tmp / "vol").mkdir()
        mask_path, subjects, n_vox, shape = write_volume_subjects(tmp / "vol", args.subjects)
        res["volume"] = {"mask_voxels": n_vox, "shape": list(shape), "fwhm": fwhm,
                         "subject_file_mb": round(subjects[0].stat().st_size / 1e6, 2)}
        # ---- sequential baseline: one process, smooth_image per subject
        mask_img, _ = load_nifti(mask_path, what="mask")
        (tmp / "seq").mkdir()
        res["volume"]["load_average_1min_before_sequential"] = round(os.getloadavg()[0], 2)
        t0, c0 = time.perf_counter(), time.process_time()
        for p in subjects:
            img, _ = load_nifti(p)
            out = hk.smooth_image(img, fwhm=fwhm, mask=mask_img)
            save_nifti(out, tmp / "seq" / p.name)
        seq = time.perf_counter() - t0
        res["volume"]["sequential_s"] = round(seq, 3)
        res["volume"]["sequential_cpu_s"] = round(time.process_time() - c0, 3)
        res["volume"]["method"] = out.hksmooth_report.method

        t0 = time.perf_counter()
        # the local cluster that smooth_cohort (hksmooth batch) starts by default, held open here so
        # that its start is timed apart and its workers can be asked for their memory
        with cohort_client(n_workers=args.workers) as client:
            res["cluster_start_s"] = round(time.perf_counter() - t0, 3)
            client.run(_install_solve_counter)
            base_rss = client.run(_peak_rss_mb)
            # ---- scheduler overhead: empty tasks
            t0 = time.perf_counter()
            client.gather(client.map(_noop, range(args.overhead_tasks), pure=False))
            res["scheduler_overhead_per_empty_task_ms"] = round(1e3 * (time.perf_counter() - t0)
                                                                / args.overhead_tasks, 3)
            # ---- the cohort
            load_before = os.getloadavg()[0]
            cpu0 = sum(client.run(_cpu_seconds).values())
            t0 = time.perf_counter()
            summary = hk.smooth_cohort(subjects, tmp / "batch", fwhm=fwhm, mask=mask_path, client=client)
            wall = time.perf_counter() - t0
            cpu_workers = sum(client.run(_cpu_seconds).values()) - cpu0
            assert summary.ok, summary.failed[:1]
            inside = sum(r.seconds for r in summary)
            worst = 0.0
            for p in subjects[:5]:  # the same numbers as the sequential loop
                a = np.asanyarray(load_nifti(tmp / "seq" / p.name)[0].dataobj)
                b = np.asanyarray(load_nifti(summary[subjects.index(p)].output)[0].dataobj)
                worst = max(worst, float(np.nanmax(np.abs(a - b))))
            smoother = hk.ImageSmoother(mask_img, fwhm=fwhm)
            res["volume"].update({
                "cohort_s": round(wall, 3),
                "throughput_ratio": round(seq / wall, 3),
                "subjects_per_s_sequential": round(args.subjects / seq, 3),
                "subjects_per_s_cohort": round(args.subjects / wall, 3),
                "seconds_in_tasks": round(inside, 3),
                "overhead_per_task_ms": round(1e3 * (wall * args.workers - inside) / args.subjects, 2),
                # load-independent: CPU seconds per subject, and the ratio that n free cores would give
                "cpu_s_per_subject_sequential": round(res["volume"]["sequential_cpu_s"] / args.subjects, 4),
                "cpu_s_per_subject_cohort_workers": round(cpu_workers / args.subjects, 4),
                "throughput_ratio_if_cores_free": round(args.workers * res["volume"]["sequential_cpu_s"]
                                                        / max(cpu_workers, 1e-9), 3),
                "load_average_1min_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
                "max_abs_diff_to_sequential": worst,
                "shared_object_mb": round(len(pickle.dumps(smoother)) / 1e6, 2),
                "worker_peak_rss_mb": {w.rsplit(":", 1)[-1]: round(v, 1) for w, v in client.run(_peak_rss_mb).items()},
                "worker_rss_before_mb": {w.rsplit(":", 1)[-1]: round(v, 1) for w, v in base_rss.items()},
            })

            if not args.skip_surface:
                (tmp / "surf").mkdir()
                mesh, files, v, f = write_surface_subjects(tmp / "surf", args.subjects)
                sfwhm, tol = 40.0, 1e-3
                sigma = float(hk.fwhm_to_sigma(sfwhm))
                dom = hk.Domain.from_mesh(v, f)
                k = min(args.surface_baseline, args.subjects)
                (tmp / "sseq").mkdir()
                t0 = time.perf_counter()
                for p in files[:k]:
                    vals = load_vertex_data(p, n_vertices=len(v)).values
                    out = hk.heat_kernel_smooth(vals, hk.Domain.from_mesh(v, f), sigma, method="spectral", tol=tol)
                    save_vertex_data(tmp / "sseq" / p.name, out, names=["thickness"])
                per = (time.perf_counter() - t0) / k
                client_solves = []
                real = smoothing.compute_eigenbasis
                smoothing.compute_eigenbasis = lambda *a, **kw: client_solves.append(1) or real(*a, **kw)
                try:
                    t0 = time.perf_counter()
                    s2 = hk.smooth_cohort(files, tmp / "sbatch", sigma=sigma, surface=mesh, method="spectral", tol=tol,
                                          client=client)
                    swall = time.perf_counter() - t0
                finally:
                    smoothing.compute_eigenbasis = real
                assert s2.ok, s2.failed[:1]
                got = load_vertex_data(s2[0].output).values.ravel()
                ref = load_vertex_data(tmp / "sseq" / files[0].name).values.ravel()
                res["surface"] = {
                    "vertices": int(len(v)), "fwhm": sfwhm, "sigma": round(sigma, 4), "tol": tol,
                    "n_eigs": int(nib.load(s2[0].output).meta["n_eigs"]),
                    "error_bound": s2[0].error_bound,
                    "sequential_per_subject_s": round(per, 3),
                    "sequential_s_scaled": round(per * args.subjects, 2),
                    "sequential_subjects_timed": k,
                    "cohort_s": round(swall, 3),
                    "throughput_ratio": round(per * args.subjects / swall, 2),
                    "eigen_solves_client": len(client_solves),
                    "eigen_solves_workers": sum(client.run(_solve_count).values()),
                    "max_abs_diff_to_sequential": float(np.max(np.abs(got - ref))),
                    "worker_peak_rss_mb": {w.rsplit(":", 1)[-1]: round(x, 1)
                                           for w, x in client.run(_peak_rss_mb).items()},
                }
    res["client_peak_rss_mb"] = round(_peak_rss_mb(), 1)
    res["meets"] = {
        "volume_throughput_ratio": res["volume"]["throughput_ratio"] >= TARGETS["volume_throughput_ratio"],
    }
    if "surface" in res:
        res["meets"]["surface_eigen_solves"] = (res["surface"]["eigen_solves_client"]
                                                + res["surface"]["eigen_solves_workers"]) == 1
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
