"""Every code block of README.md runs as copied (issue 23).

Each fenced block runs as a user runs it from the repository's root: bash
blocks in ``bash -euo pipefail``, Python blocks as a script file (so that
the ``if __name__ == "__main__":`` guard of the cohort recipe is exercised:
the Dask workers import the script), in a fresh folder that holds the
repository's ``examples/`` (a link), with this interpreter's ``hksmooth`` on
``PATH``.  The two marked commands are the install-and-run commands: the
test command is what ``.ci/run`` runs, and of the main command the
``hksmooth`` call runs here (the venv creation and ``pip install .`` are the
install this suite already runs in).  A block of any other language, or a
README without blocks, fails the test: nothing is skipped silently.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```\n", re.M | re.S)
MARKED = re.compile(r"<!-- (main-command|test-command) -->\n```\w*\n(.*?)```\n<!-- /\1 -->", re.S)


def _blocks():
    text = README.read_text(encoding="utf-8")
    marked = {m.group(1): m.group(2) for m in MARKED.finditer(text)}
    blocks = [(m.group(1), m.group(2)) for m in FENCE.finditer(text)]
    return marked, [(lang, code) for lang, code in blocks if code not in marked.values()]


def _run(args, cwd, timeout=600):
    env = dict(os.environ, MPLBACKEND="Agg", PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def workdir(tmp_path):
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    return tmp_path


def test_the_readme_has_its_two_commands_and_only_bash_and_python_blocks():
    marked, blocks = _blocks()
    assert set(marked) == {"main-command", "test-command"}
    assert "-m pytest" in marked["test-command"]
    assert len(blocks) >= 4
    assert {lang for lang, _ in blocks} <= {"bash", "python"}, [lang for lang, _ in blocks]


def test_the_main_commands_hksmooth_call_runs(workdir):
    marked, _ = _blocks()
    call = marked["main-command"].strip().split("&&")[-1].strip()
    assert call.startswith(".venv/bin/hksmooth "), call
    done = _run(["bash", "-euo", "pipefail", "-c", call.replace(".venv/bin/", "", 1)], workdir)
    assert done.returncode == 0, done.stderr
    assert (workdir / "lshape_hksmooth-sigma0.1.nii.gz").is_file()


def test_every_readme_block_runs_as_copied(workdir):
    _, blocks = _blocks()
    for i, (lang, code) in enumerate(blocks):
        if lang == "bash":
            done = _run(["bash", "-euo", "pipefail", "-c", code], workdir)
        else:
            script = workdir / f"readme_block_{i}.py"
            script.write_text(code, encoding="utf-8")
            done = _run([sys.executable, script.name], workdir)
        assert done.returncode == 0, f"README block {i} ({lang}):\n{code}\n{done.stderr[-3000:]}"
    # what the recipes say they write
    out = nib.load(str(workdir / "vessels_hksmooth-fwhm3.nii.gz"))
    same = nib.load(str(workdir / "vessels_fwhm3.nii.gz"))  # the Python recipe: the same smoothing
    np.testing.assert_allclose(np.asanyarray(same.dataobj), np.asanyarray(out.dataobj), atol=1e-5)
    assert "<html" in (workdir / "vessels_fwhm3.html").read_text(encoding="utf-8")[:500].lower()
    from hksmooth.cohort import read_manifest

    assert [r.status for r in read_manifest(workdir / "smoothed" / "manifest.tsv")] == ["done"]
