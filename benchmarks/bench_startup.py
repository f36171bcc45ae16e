"""Start-up times (issue 23): ``import hksmooth`` and ``hksmooth --help`` against the baseline.

Each command runs in a fresh interpreter, interleaved with the others, and the
best of ``--repeat`` (default 5) wall-clock runs is kept; the baseline is
``python -c "import numpy, scipy.sparse, nibabel"`` in the same run.  Targets:
``import hksmooth`` within 1.3x of the baseline, ``hksmooth --help`` and
``hksmooth surface --help`` within 1.0x.  Also timed, for information: the
imports of a smoothing call (``from hksmooth import smooth_image``) and of the
whole public API (every name of ``hksmooth.__all__``).  Prints JSON.

Run: python benchmarks/bench_startup.py [--repeat 5]
"""

import argparse
import json
import os
import subprocess
import sys
import time

PY = sys.executable
CLI = [PY, "-c", "import sys; from hksmooth_cli.main import main; sys.exit(main())"]
COMMANDS = {
    "baseline: import numpy, scipy.sparse, nibabel": [PY, "-c", "import numpy, scipy.sparse, nibabel"],
    "import hksmooth": [PY, "-c", "import hksmooth"],
    "hksmooth --help": CLI + ["--help"],
    "hksmooth surface --help": CLI + ["surface", "--help"],
    "hksmooth bids --help": CLI + ["bids", "--help"],
    "from hksmooth import smooth_image": [PY, "-c", "from hksmooth import smooth_image"],
    "every name of hksmooth.__all__": [PY, "-c", "import hksmooth; [getattr(hksmooth, n) for n in hksmooth.__all__]"],
}
TARGETS = {"import hksmooth": 1.3, "hksmooth --help": 1.0, "hksmooth surface --help": 1.0}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    times, failed = {name: [] for name in COMMANDS}, set()
    for _ in range(args.repeat):
        for name, cmd in COMMANDS.items():  # interleaved: a load spike hits every command alike
            t = time.perf_counter()
            done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
            times[name].append(time.perf_counter() - t)
            if done.returncode:  # e.g. a subcommand an older version lacks: reported, not timed
                failed.add(name)
    base = min(times["baseline: import numpy, scipy.sparse, nibabel"])
    rows = []
    for name, ts in times.items():
        if name in failed:
            rows.append({"command": name, "failed": True})
            continue
        row = {"command": name, "best_s": round(min(ts), 4), "median_s": round(sorted(ts)[len(ts) // 2], 4),
               "ratio_to_baseline": round(min(ts) / base, 3)}
        if name in TARGETS:
            row["target_ratio"] = TARGETS[name]
            row["met"] = row["ratio_to_baseline"] <= TARGETS[name]
        rows.append(row)
    print(json.dumps({"repeat": args.repeat, "python": sys.version.split()[0], "cpus": os.cpu_count(),
                      "load_average": [round(x, 2) for x in os.getloadavg()], "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
