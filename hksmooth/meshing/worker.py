"""Run pytetwild on a list of surfaces in a separate process.

:mod:`hksmooth.meshing.tetrahedralize` starts this file as a script (not as a module of the
package, so that only numpy and pytetwild are imported) with a private job
directory as its argument and as its working directory::

    python worker.py JOBDIR

``JOBDIR/jobs.npz`` holds ``n`` and, for each job ``k``, the surface ``v{k}``
``(p, 3)`` float64 and ``f{k}`` ``(q, 3)`` int32, the absolute edge length
``edge{k}`` and pytetwild's relative envelope ``eps{k}``;
``JOBDIR/options.json`` holds ``start`` (first job to run), per-job envelope
overrides ``eps`` and pytetwild's ``optimize``, ``stop_energy`` and
``num_threads``.  Each finished job is written to ``result{k}.npz`` (arrays
``V`` and ``T``) by write-then-rename, so that the parent process knows which
jobs finished if fTetWild aborts the process (it can: ``double free or
corruption`` on some thin inputs).  A Python exception in job ``k`` is written
to ``error{k}.txt`` and the worker exits with status 3.
"""

import json
import os
import sys
import traceback

import numpy as np


def main(jobdir: str) -> int:
    os.chdir(jobdir)  # fTetWild writes its scratch "__tracked_surface.stl" here
    with open("options.json") as fh:
        opts = json.load(fh)
    import pytetwild

    eps_override = {int(k): float(v) for k, v in opts.get("eps", {}).items()}
    with np.load("jobs.npz") as z:
        n = int(z["n"])
        for k in range(int(opts.get("start", 0)), n):
            try:
                V, T = pytetwild.tetrahedralize(
                    np.ascontiguousarray(z[f"v{k}"], dtype=np.float64),
                    np.ascontiguousarray(z[f"f{k}"], dtype=np.int32),
                    edge_length_abs=float(z[f"edge{k}"]),
                    epsilon=eps_override.get(k, float(z[f"eps{k}"])),
                    optimize=bool(opts["optimize"]),
                    stop_energy=float(opts["stop_energy"]),
                    num_threads=int(opts["num_threads"]),
                    quiet=True,
                )
            except Exception as exc:
                with open(f"error{k}.txt", "w") as fh:
                    fh.write(f"{type(exc).__name__}: {exc}\n")
                    traceback.print_exc(file=sys.stderr)
                return 3
            with open(f".result{k}.npz", "wb") as fh:
                np.savez(fh, V=np.asarray(V, dtype=np.float64), T=np.asarray(T, dtype=np.int64))
            os.replace(f".result{k}.npz", f"result{k}.npz")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
