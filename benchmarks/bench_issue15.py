"""Issue 15 targets: eigenbases at cortical and whole-brain scale, components, the smoothing pipeline.

Prints one JSON object with a row per target of issue 15, each with its figure,
the baseline run in the same process (LaPy + its cholespy factorisation, the
ARPACK reference, ``scipy.ndimage``), the ratio, the target, whether it holds,
the peak memory (``tracemalloc`` peak of Python/NumPy allocations during the
row, and the process's resident high-water mark so far), and the load average
when the row started.  The eigen-solve rows are timed with tracemalloc off and
run a second time, traced, for their memory.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_issue15.py [--rows a,b,...] [--out FILE]

Each row records the thread settings it ran under (``threads``).  OpenBLAS on
one thread; MKL (PARDISO, where installed) on its default, one thread per
core: hksmooth shares them between the eigen-solver and the inertia count it
runs beside it (one each on 2 cores).  ``MKL_NUM_THREADS=1`` gives the
one-thread figures (2 mm MNI152, 100 modes: about 45-49 s instead of 37-39 s).

Rows: surface_163k, surface_10k, mni2_100_modes, components_1mm, smooth_image_ellipsoid,
smooth_image_ellipsoid_float32 (not by default: the opt-in float32 arithmetic), cli_1mm, auto_2mm.  The 163k row takes minutes (LaPy alone about 70 s, twice: timed, then traced).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

import hksmooth as hk

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _load():
    return os.getloadavg()[0]


def _rss_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def _measure(fn):
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    t0 = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] - base
    return dt, peak / 1e9, out


def _timed_untraced(fn):
    """``(seconds, result)`` of ``fn`` with tracemalloc off: tracing every allocation slows Python-level
    code, so the eigen-solve rows are timed without it and their memory comes from a second, traced run
    (MNI 2 mm, 100 modes: 49.0 s untraced, 49.9 s traced, in one process)."""
    tracemalloc.stop()
    try:
        t0 = time.perf_counter()
        out = fn()
        return time.perf_counter() - t0, out
    finally:
        tracemalloc.start()


def _threads():
    """The thread settings the row ran under: the environment's, and MKL's own where it is loaded."""
    from hksmooth._cpu import usable_cpus
    from hksmooth.solvers.factor import mkl_max_threads

    env = {key: os.environ.get(key) for key in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")}
    return {**env, "mkl_max_threads": mkl_max_threads(), "cpus": usable_cpus()}


def _row(name, target, figure, baseline=None, ratio=None, holds=None, **extra):
    row = {"row": name, "target": target, "seconds": round(figure, 3)}
    if baseline is not None:
        row["baseline_seconds"] = round(baseline, 3)
    if ratio is not None:
        row["ratio"] = round(ratio, 3)
    row["holds"] = holds
    row.update(extra)
    row["rss_high_water_gb"] = round(_rss_gb(), 3)
    row["threads"] = _threads()
    print(json.dumps(row), file=sys.stderr, flush=True)
    return row


def _surface(levels):
    from bench_surface import _subdivide, surface_10k

    name, v, f = surface_10k()
    if levels:
        v, f = _subdivide(v, f, levels)
    return name, v, f


def _hk_basis(v, f, k, solve_peak):
    dom = hk.Domain.from_mesh(v, f)
    # the eigen-solve's own peak (the memory target), apart from the domain's arrays
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    basis = hk.compute_eigenbasis(dom, k, dense=False)
    solve_peak.append((tracemalloc.get_traced_memory()[1] - base) / 1e9)
    return dom, basis


def row_surface(levels, k, target_ratio, label, memory_target=True):
    load = _load()
    _, v, f = _surface(levels)
    from lapy import Solver, TriaMesh

    # both sides from the arrays: hksmooth's domain (validation, cotan stiffness, P1 masses) and
    # eigen-solve against LaPy's assembly and eigs with its cholespy factorisation (use_cholmod)
    def lapy():
        return Solver(TriaMesh(v, f), use_cholmod=True).eigs(k=k)

    solve_peak = []
    t, (dom, basis) = _timed_untraced(lambda: _hk_basis(v, f, k, []))
    _, peak_total, _ = _measure(lambda: _hk_basis(v, f, k, solve_peak))  # the memory, traced
    peak = solve_peak[0]
    load_lapy = _load()
    t_lap, (lam, _) = _timed_untraced(lapy)
    _, peak_lap, _ = _measure(lapy)
    lam = np.sort(lam)
    eig_bytes = dom.n_points * k * 8 / 1e9
    diff = float(np.max(np.abs(lam[:k] - basis.eigenvalues[:k])) / basis.eigenvalues[k - 1])
    ratio = t / t_lap
    target = f"<= {target_ratio} x LaPy + cholespy (assembly + eigs)" + ("; memory <= 2 x eigenfunctions"
                                                                        if memory_target else "")
    holds = ratio <= target_ratio and (peak <= 2 * eig_bytes or not memory_target)
    return _row(label, target, t, baseline=t_lap, ratio=ratio, holds=bool(holds),
                n_points=dom.n_points, n_eigs=k, modes_returned=basis.n_eigs, inertia=basis.inertia,
                tracemalloc_peak_gb=round(peak, 3), tracemalloc_peak_with_domain_gb=round(peak_total, 3),
                lapy_tracemalloc_peak_gb=round(peak_lap, 3),
                eigenfunction_array_gb=round(eig_bytes, 3), memory_ratio=round(peak / eig_bytes, 2),
                max_eigenvalue_difference_rel=diff, max_residual=float(basis.residuals.max()), load=load,
                load_at_lapy=load_lapy,
                timing_note="hksmooth: Domain.from_mesh + compute_eigenbasis; LaPy: Solver(TriaMesh, use_cholmod=True) "
                            "+ eigs; both timed with tracemalloc off, their memory from a second, traced run; "
                            "memory_ratio: the eigen-solve's tracemalloc peak / the n x k float64 array")


def _mni(resolution):
    from nilearn import datasets

    img = datasets.load_mni152_brain_mask(resolution=resolution)
    return np.asanyarray(img.dataobj) > 0, img.affine


def row_mni2_modes():
    load = _load()
    mask, affine = _mni(2)
    dom = hk.Domain.from_mask(mask, affine=affine)
    t, basis = _timed_untraced(lambda: hk.compute_eigenbasis(dom, 100, bc="neumann"))
    t_traced, peak, _ = _measure(lambda: hk.compute_eigenbasis(dom, 100, bc="neumann"))  # the memory
    return _row("mni2_100_neumann_modes", "<= 40 s", t, holds=bool(t <= 40), n_points=dom.n_points,
                seconds_traced=round(t_traced, 3),
                modes_returned=basis.n_eigs, inertia=basis.inertia, max_residual=float(basis.residuals.max()),
                tracemalloc_peak_gb=round(peak, 3), load=load,
                baseline_note="ARPACK + cholespy took about 180 s (issue 15); cholespy's factorisation alone 151 s here")


def _mask_file(resolution, tmp):
    import nibabel as nib

    mask, affine = _mni(resolution)
    path = Path(tmp) / f"mni{resolution}_mask.nii.gz"
    nib.save(nib.Nifti1Image(mask.astype(np.uint8), affine), str(path))
    return path, mask


#: runs the CLI and writes its own peak memory after exec (Linux VmHWM, kB) to the file argv[1]; the
#: children's ru_maxrss also counts the benchmark's own pages, mapped in the child between fork and exec
_CLI_WRAPPER = """
import atexit, resource, runpy, sys
out = sys.argv.pop(1)
def _peak():
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        kb = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0])
    except (OSError, IndexError, ValueError):
        pass
    open(out, "w").write(str(kb))
atexit.register(_peak)
sys.argv[0] = "hksmooth"
runpy.run_module("hksmooth_cli", run_name="__main__")
"""


def _run_cli(args):
    with tempfile.TemporaryDirectory() as tmp:
        peak_file = Path(tmp) / "peak_kb"
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", _CLI_WRAPPER, str(peak_file), *args], capture_output=True,
                              text=True)
        dt = time.perf_counter() - t0
        peak_kb = int(peak_file.read_text()) if peak_file.exists() else -1
    return dt, peak_kb / 1e6, proc


def row_components(tmp):
    from scipy import ndimage

    load = _load()
    path, mask = _mask_file(1, tmp)
    t_lab, _, (_, n_label) = _measure(lambda: ndimage.label(mask))
    dt, rss, proc = _run_cli(["components", str(path)])
    ok = proc.returncode == 0 and f"scipy.ndimage.label: {n_label}" in proc.stdout
    return _row("components_1mm_cli", "<= 15 s wall and <= 3 GB, zero-mode count cross-checked", dt,
                baseline=t_lab, ratio=dt / t_lab, holds=bool(ok and dt <= 15 and rss <= 3),
                child_peak_memory_gb=round(rss, 3), n_label=int(n_label), output=proc.stdout.strip().splitlines(),
                load=load)


def row_smooth_image(name="smooth_image_ellipsoid_1.86M", **options):
    import nibabel as nib
    from scipy.ndimage import gaussian_filter

    load = _load()
    shape = (197, 233, 189)
    z, y, x = np.ogrid[: shape[0], : shape[1], : shape[2]]
    c = [(s - 1) / 2 for s in shape]
    mask = ((z - c[0]) / 70) ** 2 + ((y - c[1]) / 88) ** 2 + ((x - c[2]) / 72) ** 2 < 1
    rng = np.random.default_rng(0)
    data = np.where(mask, rng.standard_normal(shape) + 5.0, 0.0).astype(np.float32)
    img = nib.Nifti1Image(data, np.eye(4))
    sd = 6.0 / (2 * np.sqrt(2 * np.log(2)))
    times, gtimes = [], []
    for _ in range(5):
        t, peak, out = _measure(lambda: hk.smooth_image(img, fwhm=6.0, **options))
        tg, peak_g, _ = _measure(lambda: gaussian_filter(data, sd))
        times.append(t)
        gtimes.append(tg)
    t, tg = min(times), min(gtimes)
    rep = out.hksmooth_report
    from hksmooth.solvers.operators import cstencil

    return _row(name, "<= 1.5 x scipy.ndimage.gaussian_filter", t, baseline=tg,
                ratio=t / tg, holds=bool(t / tg <= 1.5), n_voxels=int(mask.sum()), method=rep.method,
                options={k: str(v) for k, v in options.items()}, degree=rep.degree,
                step="compiled" if cstencil is not None else "numpy",
                timings={k: round(v, 3) for k, v in rep.timings.items()}, tracemalloc_peak_gb=round(peak, 3),
                gaussian_tracemalloc_peak_gb=round(peak_g, 3), all_times=[round(x, 3) for x in times], load=load)


def row_cli_1mm(tmp):
    import nibabel as nib
    from nilearn import datasets

    load = _load()
    path, _ = _mask_file(1, tmp)
    t1 = Path(tmp) / "mni1_t1.nii.gz"
    nib.save(datasets.load_mni152_template(resolution=1), str(t1))
    out = Path(tmp) / "out.nii.gz"
    dt, rss, proc = _run_cli([str(t1), "--fwhm", "6", "--mask", str(path), "-o", str(out), "--force"])
    return _row("cli_1mm_fwhm6_fresh_process", "<= 3 s wall", dt, holds=bool(proc.returncode == 0 and dt <= 3),
                child_peak_memory_gb=round(rss, 3), returncode=proc.returncode, stderr=proc.stderr.strip()[-300:],
                load=load)


#: more runs of each method of an auto row where a run takes under a second (the best is reported)
_FAST_REPEATS = 3


def row_auto(tmp):
    import nibabel as nib
    from nilearn import datasets

    mask, affine = _mni(2)
    tmpl = datasets.load_mni152_template(resolution=2)
    img = nib.Nifti1Image(np.asanyarray(tmpl.dataobj).astype(np.float32), affine)
    rows = []
    for fwhm in (6.0, 20.0, 80.0, 1e9):
        load = _load()
        res = {}
        for method in ("auto", "exact", "spectral"):
            try:
                t, peak, out = _measure(lambda: hk.smooth_image(img, fwhm=fwhm, mask=mask, method=method))
                res[method] = (t, peak, out.hksmooth_report.method)
            except Exception as exc:  # spectral infeasible (too many modes): say so
                res[method] = (float("inf"), 0.0, f"refused: {type(exc).__name__}: {str(exc)[:120]}")
        # runs under a second (FWHM 6 and 20: about 0.05 s) vary by tens of percent from run to run on a
        # shared machine, and the first of a row pays for what the others find warm: their times are the
        # best of the traced run and _FAST_REPEATS more, untraced, the methods taking turns
        fast = [m for m, v in res.items() if v[0] < 1.0]
        for _ in range(_FAST_REPEATS):
            for method in fast:
                t, _ = _timed_untraced(lambda: hk.smooth_image(img, fwhm=fwhm, mask=mask, method=method))
                res[method] = (min(res[method][0], t),) + res[method][1:]
        best = min(res["exact"][0], res["spectral"][0])
        ratio = res["auto"][0] / best
        rows.append(_row(f"auto_2mm_fwhm{fwhm:g}", "auto <= 1.5 x the faster method", res["auto"][0], baseline=best,
                         ratio=ratio, holds=bool(ratio <= 1.5), auto_ran=res["auto"][2],
                         exact_s=round(res["exact"][0], 3), spectral_s=(round(res["spectral"][0], 3)
                                                                        if np.isfinite(res["spectral"][0]) else None),
                         spectral_note=res["spectral"][2],
                         tracemalloc_peak_gb={m: round(v[1], 3) for m, v in res.items()}, load=load))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="surface_10k,surface_163k,mni2_100_modes,components_1mm,smooth_image_ellipsoid,"
                                      "cli_1mm,auto_2mm")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    wanted = args.rows.split(",")
    from hksmooth.solvers.factor import pardiso_available

    tracemalloc.start()
    pardiso = pardiso_available()  # loads MKL where installed: its thread count is then known
    result = {
        "cpu_count": os.cpu_count(),
        "threads": _threads(),
        "pardiso": pardiso,
        "hksmooth": hk.__version__,
        "rows": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for name in wanted:
            if name == "surface_10k":
                result["rows"].append(row_surface(0, 200, 0.5, "surface_fsaverage5_10k_200_modes",
                                                  memory_target=False))
            elif name == "surface_163k":
                result["rows"].append(row_surface(2, 200, 0.33, "surface_163k_200_modes"))
            elif name == "mni2_100_modes":
                result["rows"].append(row_mni2_modes())
            elif name == "components_1mm":
                result["rows"].append(row_components(tmp))
            elif name == "smooth_image_ellipsoid":
                result["rows"].append(row_smooth_image())
            elif name == "smooth_image_ellipsoid_float32":  # opt-in: float32 arithmetic, tol 1e-4
                result["rows"].append(row_smooth_image("smooth_image_ellipsoid_1.86M_float32", dtype=np.float32,
                                                       tol=1e-4))
            elif name == "cli_1mm":
                result["rows"].append(row_cli_1mm(tmp))
            elif name == "auto_2mm":
                result["rows"].extend(row_auto(tmp))
            else:
                raise SystemExit(f"unknown row {name!r}")
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
