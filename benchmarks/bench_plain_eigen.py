"""Issue 25, item 4: 100 Neumann modes of the 2 mm MNI152 brain mask with the plain install's factorisation.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_plain_eigen.py [--repeats 2] [--factorizations auto,...]
        [--baseline factor|full|none] [--out FILE]

Prints one JSON object.  Each run of
``compute_eigenbasis(Domain.from_mask(mask, affine=affine), 100, bc='neumann')``
is a row: the backend ``factorization`` resolved to, wall and CPU seconds, the
solver's own timings (factorisation, eigen-solve, the wait for the inertia
count, the block solves and orthogonalisation, as logged), the modes, the
inertia count and the largest residual, the process's peak resident memory
during the run (``VmHWM``, reset before it through ``/proc/self/clear_refs``),
the load average before and after, and the threads (the environment's,
rslab's, MKL's where loaded).  The target: at most 60 s on a plain
``pip install .`` (no PARDISO) on the project's 2-core machine.

The baseline, in the same process: ``--baseline factor`` (default) times the
previous plain-install path's cholespy factorisation of the same ``C + s A``
(151 s of its 464 s on a quiet machine); ``--baseline full`` runs that whole
path (``factorization='cholespy'``, the inertia count by SuperLU: about 8
minutes); ``none`` skips it.  ``--factorizations auto,pardiso`` adds PARDISO
runs where it is installed (``pip install ".[bench]"``).  The machine is
shared: repeat, and read the times against the baseline and the load.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

import hksmooth as hk

from bench_issue15 import _mni  # the MNI152 brain mask nilearn ships (this folder is on the path)


def _reset_peak():
    """Reset the process's resident high-water mark (Linux: 5 to /proc/self/clear_refs); False where it can't."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:  # pragma: no cover - not Linux
        return False


def _peak_gb():
    try:
        text = Path("/proc/self/status").read_text()
        return int(text.split("VmHWM:")[1].split()[0]) / 1e6
    except (OSError, IndexError, ValueError):  # pragma: no cover - not Linux
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def _threads(backend=None):
    from hksmooth._cpu import usable_cpus
    from hksmooth.solvers.factor import mkl_max_threads, rslab_threads

    env = {key: os.environ.get(key) for key in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")}
    out = {**env, "cpus": usable_cpus(), "mkl_max_threads": mkl_max_threads()}
    if backend == "rslab":
        # the solver's factor and its solves take every usable CPU; the inertia count beside it all but one
        out["rslab_factor_threads"] = rslab_threads()
        out["rslab_count_threads"] = max(1, usable_cpus() - 1)
    return out


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.messages = []

    def emit(self, record):
        self.messages.append(record.getMessage())


def _run(dom, factorization, label):
    from hksmooth.solvers.factor import resolve_backend

    records = _Records()
    log = logging.getLogger("hksmooth.solvers")
    log.addHandler(records)
    log.setLevel(logging.INFO)
    load = os.getloadavg()
    reset = _reset_peak()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        basis = hk.compute_eigenbasis(dom, 100, bc="neumann", factorization=factorization)
    finally:
        log.removeHandler(records)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    used = resolve_backend(factorization, dom.dim)
    keep = [m for m in records.messages if m.startswith(("factorised", "block Krylov-Schur", "eigenbasis:",
                                                          "counting", "computing"))]
    row = {"run": label, "factorization": factorization, "backend": used, "seconds": round(wall, 2),
           "cpu_seconds": round(cpu, 2), "target": "<= 60 s (plain install)", "holds": bool(wall <= 60.0),
           "modes": basis.n_eigs, "inertia": basis.inertia, "max_residual": float(basis.residuals.max()),
           "lambda_100": float(basis.eigenvalues[-1]),
           "peak_rss_gb": round(_peak_gb(), 3) if reset else None, "load_before": [round(x, 2) for x in load],
           "load_after": [round(x, 2) for x in os.getloadavg()], "threads": _threads(used), "log": keep}
    print(json.dumps(row), flush=True)
    return row, basis


def _baseline_factor(dom):
    """The previous plain-install path's factorisation: cholespy on the same C + s A (same shift), timed."""
    from hksmooth.solvers import eigen
    from hksmooth.solvers.factor import factorize

    C, A = dom.operators("neumann").reduced
    k_solve = 100 + max(4, 100 // 10)
    shift = eigen._shift(dom, k_solve, dom.stiffness_scale, False)
    M = (C + shift * A).tocsr()
    load = os.getloadavg()
    reset = _reset_peak()
    t0, c0 = time.perf_counter(), time.process_time()
    solve, used = factorize(M, "cholespy", dim=3)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    row = {"run": "baseline: cholespy factorisation of C + s A (the previous plain-install path's)",
           "backend": used, "seconds": round(wall, 2), "cpu_seconds": round(cpu, 2), "shift": shift,
           "peak_rss_gb": round(_peak_gb(), 3) if reset else None, "load_before": [round(x, 2) for x in load],
           "load_after": [round(x, 2) for x in os.getloadavg()], "threads": _threads()}
    print(json.dumps(row), flush=True)
    return row


def _baseline_full(dom, monkey_backends):
    """The whole previous plain-install path: cholespy's factor, the count by SuperLU."""
    from hksmooth.solvers import factor

    saved = factor.INERTIA_BACKENDS
    factor.INERTIA_BACKENDS = monkey_backends
    try:
        row, _ = _run(dom, "cholespy", "baseline: the previous plain-install path (cholespy, SuperLU's count)")
    finally:
        factor.INERTIA_BACKENDS = saved
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--factorizations", default="auto", help="comma-separated (auto, rslab, pardiso, ...)")
    ap.add_argument("--baseline", choices=("factor", "full", "none"), default="factor")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args()
    from hksmooth.solvers.factor import backend_installed

    mask, affine = _mni(2)
    dom = hk.Domain.from_mask(mask, affine=affine)
    result = {"n_points": dom.n_points, "cpu_count": os.cpu_count(), "hksmooth": hk.__version__,
              "pardiso_installed": backend_installed("pardiso"), "rows": []}
    names = args.factorizations.split(",")
    reference = None
    for rep in range(args.repeats):
        for name in names:
            row, basis = _run(dom, name, f"{name} #{rep + 1}")
            if reference is None:
                reference = basis.eigenvalues
            m = min(reference.size, basis.n_eigs)
            row["max_eigenvalue_difference_rel"] = float(np.max(np.abs(basis.eigenvalues[:m] - reference[:m]))
                                                         / reference[m - 1])
            result["rows"].append(row)
        if rep == 0 and args.baseline != "none":  # between the repeats: the load of both sides alike
            result["rows"].append(_baseline_factor(dom) if args.baseline == "factor"
                                  else _baseline_full(dom, ("superlu",)))
    base = next((r for r in result["rows"] if r["run"].startswith("baseline")), None)
    if base is not None:
        for row in result["rows"]:
            if row is not base:
                row["ratio_to_baseline"] = round(row["seconds"] / base["seconds"], 3)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
