"""Benchmark: exact heat-kernel smoothing of a whole-brain volume.

Prints one JSON object.  Everything runs in one process on the same data:

* a 1 mm brain mask (nilearn's MNI152 brain mask when nilearn is installed,
  otherwise an ellipsoid of about 1.9 million voxels in a 197 x 233 x 189
  box), FWHM 6 mm (``sigma = 36 / (16 ln 2) mm^2``), float32 white noise;
* ``hksmooth.solvers.exact.heat_apply`` (cold: the operator is built in the call)
  and ``ExactHeatSmoother.apply`` (warm), against
  ``scipy.ndimage.gaussian_filter`` on the float32 whole box with
  ``sigma_gauss = sqrt(2 sigma)`` (the flat-space heat kernel), and against
  ``scipy.sparse.linalg.expm_multiply`` on the same operator;
* both operator implementations (matrix-free block stencil, float32 CSR);
* operator assembly time, peak memory;
* a 100-volume 4D series at 2 mm with the multi-column path, per volume,
  relative to one volume smoothed alone (a cold ``heat_apply`` call, as a
  loop over volumes would do it; the warm ratio is reported too).

Usage::

    python benchmarks/bench_volume.py            # full size (about a minute)
    python benchmarks/bench_volume.py --quick    # 2 mm volume, well under a minute

Timings are the minimum over ``--repeat`` runs (the machine may be shared);
ratios are also given from process CPU time, which a busy machine inflates
less than wall time (``expm_multiply`` may use several BLAS threads).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import scipy.ndimage as ndi
import scipy.sparse.linalg as spla

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hksmooth  # noqa: E402
from hksmooth.solvers.exact import ExactHeatSmoother, heat_apply  # noqa: E402

TARGETS = {
    "cli_end_to_end_s": 3.0,
    "ratio_to_gaussian": 1.5,
    "ratio_to_expm_multiply": 0.15,
    "operator_assembly_s": 0.5,
    "peak_rss_gb": 1.5,
    "series_ratio_per_volume": 0.3,
}


def brain_mask(resolution: int):
    """``(mask, spacing, label)``: MNI152 brain mask, or an ellipsoid of the same size."""
    try:
        from nilearn.datasets import load_mni152_brain_mask

        img = load_mni152_brain_mask(resolution=resolution)
        mask = np.asarray(img.get_fdata()) > 0.5
        spacing = tuple(float(z) for z in img.header.get_zooms()[:3])
        return mask, spacing, f"MNI152 brain mask {resolution} mm (nilearn)"
    except Exception:  # nilearn missing or its data unavailable
        shape = tuple(int(math.ceil(n / resolution)) for n in (197, 233, 189))
        axes = np.array([68.0, 85.0, 78.0]) / resolution
        grids = np.ogrid[tuple(slice(0, n) for n in shape)]
        centre = [(n - 1) / 2 for n in shape]
        r2 = sum(((g - c) / a) ** 2 for g, c, a in zip(grids, centre, axes))
        return r2 <= 1.0, (float(resolution),) * 3, f"ellipsoid {resolution} mm"


#: minimum process CPU time of the named measurements (robust when the machine
#: is shared: a process that is descheduled accumulates wall time, not CPU time)
CPU = {}


def best_of(fn, repeat, name=None):
    """Minimum wall time over ``repeat`` calls, and the last result."""
    times, cpus, out = [], [], None
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    if name:
        CPU[name] = min(cpus)
    return min(times), out


def mass_rel(u, v, masses, f):
    d = np.asarray(u, dtype=float) - np.asarray(v, dtype=float)
    return float(np.sqrt(masses @ d**2) / np.sqrt(masses @ np.asarray(f, dtype=float) ** 2))


def cli_end_to_end(mask, spacing, volume, fwhm, *, repeat=3):
    """Seconds of ``hksmooth IMAGE --fwhm F`` in a fresh process, load to write.

    The image is the noisy volume inside the mask (0 outside, so the default
    domain is the mask), float32, gzip-compressed NIfTI; the best of
    ``repeat`` runs, Python start-up and imports included.
    """
    import shutil
    import subprocess
    import tempfile

    import nibabel as nib

    exe = shutil.which("hksmooth") or str(Path(sys.executable).with_name("hksmooth"))
    tmp = Path(tempfile.mkdtemp(prefix="hksmooth-bench-"))
    try:
        data = np.where(mask, 100.0 + 10.0 * volume, 0.0).astype(np.float32)
        img = nib.Nifti1Image(data, np.diag(list(spacing) + [1.0]))
        path = tmp / "brain.nii.gz"
        img.to_filename(str(path))
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            subprocess.run([exe, str(path), "--fwhm", str(fwhm), "--force"], check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
        return min(times)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="2 mm volume instead of 1 mm (finishes in well under a minute)")
    p.add_argument("--repeat", type=int, default=5, help="timing repeats (minimum is reported)")
    p.add_argument("--fwhm", type=float, default=6.0, help="FWHM in mm")
    p.add_argument("--tol", type=float, default=1e-4, help="error bound of the float32 run (mass norm, relative)")
    p.add_argument("--volumes", type=int, default=100, help="volumes of the 4D series")
    args = p.parse_args(argv)

    resolution = 2 if args.quick else 1
    repeat = max(1, args.repeat)
    sigma = hksmooth.fwhm_to_sigma(args.fwhm)
    res = {"command": " ".join(["python", "benchmarks/bench_volume.py"] + (argv if argv is not None else sys.argv[1:]))}

    # ------------------------------------------------------------ the volume
    mask, spacing, label = brain_mask(resolution)
    rng = np.random.default_rng(0)
    volume = rng.standard_normal(mask.shape, dtype=np.float32)
    res.update(mask=label, shape=list(mask.shape), n_voxels=int(mask.sum()), spacing_mm=list(spacing),
               fwhm_mm=args.fwhm, sigma_mm2=sigma, dtype="float32", tol=args.tol)

    t0 = time.perf_counter()
    domain = hksmooth.Domain.from_mask(mask, spacing=spacing)
    res["domain_from_mask_s"] = time.perf_counter() - t0
    f = domain.from_volume(volume)

    def build():
        sm = ExactHeatSmoother(domain, dtype=np.float32)
        sm.lambda_max  # builds the operator
        return sm

    res["operator_assembly_s"], smoother = best_of(build, repeat)

    tracemalloc.start()
    out, info = heat_apply(domain, f, sigma, tol=args.tol, dtype=np.float32)
    res["peak_tracemalloc_exact_gb"] = tracemalloc.get_traced_memory()[1] / 1024**3
    tracemalloc.stop()
    res["hksmooth_exact_s"], (out, info) = best_of(
        lambda: heat_apply(domain, f, sigma, tol=args.tol, dtype=np.float32), repeat, "hksmooth_exact")
    res["hksmooth_exact_apply_s"], _ = best_of(lambda: smoother.apply(f, sigma, tol=args.tol), repeat,
                                             "hksmooth_exact_apply")
    # process peak so far: mask, Domain (its CSR stiffnesses included), data, smoothing
    res["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    res.update(operator=info.operator, degree=info.degree, lambda_max=info.lambda_max,
               error_estimate=float(info.error_estimate[0]))

    sigma_gauss = math.sqrt(2.0 * sigma) / np.asarray(spacing)
    res["gaussian_filter_s"], _ = best_of(lambda: ndi.gaussian_filter(volume, sigma_gauss), repeat,
                                         "gaussian_filter")
    res["ratio_to_gaussian"] = res["hksmooth_exact_s"] / res["gaussian_filter_s"]
    res["ratio_to_gaussian_warm"] = res["hksmooth_exact_apply_s"] / res["gaussian_filter_s"]

    # --------------------------------------------- the two implementations
    csr = ExactHeatSmoother(domain, dtype=np.float32, operator="csr")
    t0 = time.perf_counter()
    csr.lambda_max
    csr_build = time.perf_counter() - t0
    t_csr, _ = best_of(lambda: csr.apply(f, sigma, tol=args.tol), repeat)
    res["implementations"] = {
        "stencil_apply_s": res["hksmooth_exact_apply_s"],
        "stencil_assembly_s": res["operator_assembly_s"],
        "csr_float32_apply_s": t_csr,
        "csr_float32_assembly_s": csr_build,
        "csr_over_stencil": t_csr / res["hksmooth_exact_apply_s"],
    }
    del csr

    # float64 at tol 1e-8 (same precision class as expm_multiply)
    res["float64_tol"] = 1e-8
    res["hksmooth_exact_float64_s"], (out64, info64) = best_of(
        lambda: heat_apply(domain, f, sigma, tol=1e-8, dtype=np.float64), max(1, repeat // 2))
    res["float64_degree"] = info64.degree
    res["float64_error_estimate"] = float(info64.error_estimate[0])

    # ------------------------------------------------------ expm_multiply
    ops = domain.operators("neumann", lumped=True)
    L = ops.stiffness.multiply(1.0 / ops.mass.diagonal()[:, None]).tocsr()
    f64 = f.astype(np.float64)
    res["expm_multiply_s"], ref = best_of(lambda: spla.expm_multiply(-sigma * L, f64), 1, "expm_multiply")
    res["ratio_to_expm_multiply"] = res["hksmooth_exact_s"] / res["expm_multiply_s"]
    res["ratio_float64_to_expm_multiply"] = res["hksmooth_exact_float64_s"] / res["expm_multiply_s"]
    masses = domain.point_masses
    res["float32_vs_expm_rel_error"] = mass_rel(out, ref, masses, f64)
    res["float64_vs_expm_rel_error"] = mass_rel(out64, ref, masses, f64)
    del L, ref, out64, ops
    res["peak_rss_gb_with_csr_and_expm"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    del domain, smoother

    # ------------------------------------------------------ 4D series, 2 mm
    mask2, spacing2, label2 = brain_mask(2)
    dom2 = hksmooth.Domain.from_mask(mask2, spacing=spacing2)
    F = rng.standard_normal((dom2.n_points, args.volumes), dtype=np.float32)
    t_one, _ = best_of(lambda: heat_apply(dom2, F[:, 0], sigma, tol=args.tol, dtype=np.float32), repeat,
                       "series_one_volume")
    sm2 = ExactHeatSmoother(dom2, dtype=np.float32)
    t_one_warm, _ = best_of(lambda: sm2.apply(F[:, 0], sigma, tol=args.tol), repeat)
    t_all, (out_all, info_all) = best_of(
        lambda: heat_apply(dom2, F, sigma, tol=args.tol, dtype=np.float32), max(2, repeat // 2),
        "series_all_volumes")
    res["series_4d"] = {
        "mask": label2,
        "n_voxels": dom2.n_points,
        "n_volumes": args.volumes,
        "operator": info_all.operator,
        "degree": info_all.degree,
        "one_volume_s": t_one,
        "one_volume_warm_s": t_one_warm,
        "all_volumes_s": t_all,
        "per_volume_s": t_all / args.volumes,
        "ratio_per_volume": t_all / args.volumes / t_one,
        "ratio_per_volume_warm": t_all / args.volumes / t_one_warm,
    }
    res["series_ratio_per_volume"] = res["series_4d"]["ratio_per_volume"]
    res["peak_rss_gb_final"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2

    res["cpu_seconds"] = dict(CPU)
    res["ratios_by_cpu_time"] = {
        "ratio_to_gaussian": CPU["hksmooth_exact"] / CPU["gaussian_filter"],
        "ratio_to_gaussian_warm": CPU["hksmooth_exact_apply"] / CPU["gaussian_filter"],
        "ratio_to_expm_multiply": CPU["hksmooth_exact"] / CPU["expm_multiply"],
        "series_ratio_per_volume": CPU["series_all_volumes"] / args.volumes / CPU["series_one_volume"],
    }
    res["cpu_count"] = os.cpu_count()
    res["load_average_1min"] = os.getloadavg()[0]
    res["cli_end_to_end_s"] = cli_end_to_end(mask, spacing, volume, args.fwhm, repeat=min(repeat, 3))
    res["targets"] = TARGETS
    res["targets_met"] = {k: bool(res[k] <= v) for k, v in TARGETS.items()}
    res["targets_met_by_cpu_time"] = {
        k: bool(res["ratios_by_cpu_time"][k] <= v) for k, v in TARGETS.items() if k in res["ratios_by_cpu_time"]
    }
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
