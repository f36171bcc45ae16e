"""Fast start (issue 23): what ``import hksmooth``, a smoothing call's imports and ``--help`` load.

Each case runs in a fresh interpreter (``sys.modules`` of this test process
is full of everything), and reads back which of the heavy modules it holds.
Start-up times: ``benchmarks/bench_startup.py``.
"""

import json
import subprocess
import sys

import pytest

#: loaded only on use: cohorts (Dask), reports (matplotlib), meshing and rendering (pyvista/VTK), tets,
#: the analysis modules, the datasets, and the packages no smoothing call needs
ON_USE = (
    "dask", "distributed", "matplotlib", "pyvista", "vtk", "vtkmodules", "pytetwild", "skimage", "sklearn",
    "pandas", "nilearn", "hksmooth.cohort", "hksmooth.qc", "hksmooth.datasets", "hksmooth.meshing",
    "hksmooth.analysis.inference", "hksmooth.analysis.tfce", "hksmooth.analysis.retrieval",
    "hksmooth.analysis.signature", "hksmooth.analysis.embedding", "hksmooth.analysis.geodesic",
    "hksmooth.analysis.regression", "hksmooth.analysis.components", "hksmooth.analysis.design",
)
#: the numerical packages: none of them for --help
NUMERICAL = ("numpy", "scipy", "nibabel", "cholespy", "robust_laplacian", "hksmooth.domains", "hksmooth.io")

SUBCOMMANDS = ("components", "surface", "hks", "ttest", "glm", "retrieval", "batch", "bids", "fwhm", "cifti")


def _loaded(code: str, watch) -> list:
    """The modules of ``watch`` in ``sys.modules`` after running ``code`` in a new interpreter."""
    probe = code + f"\nimport json, sys\nprint(json.dumps([m for m in {list(watch)!r} if m in sys.modules]))\n"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_hksmooth_loads_nothing_heavy():
    assert _loaded("import hksmooth; hksmooth.__version__", ON_USE + NUMERICAL) == []


def test_a_smoothing_call_loads_numpy_and_scipy_sparse_only():
    code = "from hksmooth import Domain, compute_eigenbasis, heat_kernel_smooth, smooth_image, smooth_surface"
    loaded = _loaded(code, ON_USE + ("numpy", "scipy.sparse", "hksmooth.smoothing"))
    assert loaded == ["numpy", "scipy.sparse", "hksmooth.smoothing"]  # what it needs, nothing of ON_USE


@pytest.mark.parametrize("argv", [["--help"], ["--version"]] + [[name, "--help"] for name in SUBCOMMANDS])
def test_help_imports_no_numerical_package(argv):
    code = (
        "import contextlib, io\nfrom hksmooth_cli.main import main\n"
        f"with contextlib.redirect_stdout(io.StringIO()) as text:\n    code = main({argv!r})\n"
        "assert code == 0 and 'hksmooth' in text.getvalue(), (code, text.getvalue())"
    )
    assert _loaded(code, ON_USE + NUMERICAL) == []


def test_every_public_name_resolves_and_is_listed():
    """The lazy table names every entry of __all__ once, each from a module that defines it."""
    import hksmooth

    assert len(set(hksmooth.__all__)) == len(hksmooth.__all__)
    missing = [name for name in hksmooth.__all__ if not hasattr(hksmooth, name)]
    assert missing == []
    assert set(hksmooth.__all__) <= set(dir(hksmooth))
    assert hksmooth.datasets.__name__ == "hksmooth.datasets"  # submodules as attributes, as before
    with pytest.raises(AttributeError, match="no attribute 'smooth_imgae'"):
        hksmooth.smooth_imgae


def test_a_name_loads_its_module_on_use():
    assert _loaded("import hksmooth; hksmooth.smooth_cohort", ("hksmooth.cohort", "hksmooth.qc")) == ["hksmooth.cohort"]
    assert _loaded("import hksmooth; hksmooth.report", ("hksmooth.cohort", "hksmooth.qc", "matplotlib")) == [
        "hksmooth.qc"]
