"""Sphinx configuration of the hksmooth site: user guide, executed gallery, API reference.

Build: ``python -m sphinx -W -b html docs docs/_build/html`` (warnings are
errors; ``pip install ".[docs]"``).  The gallery runs ``examples/plot_*.py``
with the small arguments of :data:`GALLERY_ARGS` (the sizes the test suite
uses), each writing its PNGs into a folder that :class:`PNGScraper` copies
into the page; the API page lists every name of ``hksmooth.__all__``
(written by :func:`write_api_page` on every build, so it cannot fall behind).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent

import hksmooth  # the installed package (pip install ".[docs]"), as a user builds against it

project = "hksmooth"
author = "hksmooth developers"
copyright = "hksmooth developers, BSD-3-Clause"
release = version = hksmooth.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "numpydoc",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "auto_examples/*.ipynb", "auto_examples/*.py", "auto_examples/*.zip",
                    "auto_examples/*.json", "auto_examples/*.md5", "auto_examples/*.codeobj.json"]
myst_heading_anchors = 3
myst_enable_extensions = ["colon_fence"]
suppress_warnings = ["myst.xref_missing", "config.cache"]  # the gallery configuration holds functions

html_theme = "pydata_sphinx_theme"
html_title = f"hksmooth {release}"
html_theme_options = {
    "show_toc_level": 2,
    "navigation_with_keys": False,
}
html_context = {"default_mode": "light"}
html_static_path = []
html_show_sourcelink = False
html_copy_source = False
# the site must open from the file, offline: no MathJax (formulas are code), nothing from a CDN
html_math_renderer = None

autosummary_generate = True
autodoc_default_options = {"members": False}
autodoc_typehints = "none"
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_validation_checks = set()
numpydoc_xref_param_type = False

#: the arguments each gallery script runs with (small sizes: the site builds in minutes)
GALLERY_ARGS = {
    "plot_lshape.py": ["--tol", "1e-2"],
    "plot_surface_smoothing.py": ["--quick"],
    "plot_hks.py": ["--quick"],
    "plot_varadhan.py": ["--nsub", "3", "--n-eigs", "225"],
    "plot_local_heat_kernel.py": ["--nsub", "4"],
    "plot_shape_retrieval.py": ["--n-per-class", "4", "--n-eigs", "60", "--k", "3"],
}
#: scripts that take one output file (``--out FILE.png``) instead of a folder
GALLERY_OUT_FILE = ("plot_graph_embedding.py", "plot_varadhan.py", "plot_local_heat_kernel.py",
                    "plot_shape_retrieval.py")
#: scripts shown but not run (28 s and 48 s at their smallest on a shared 2-core machine)
GALLERY_NOT_RUN = ("plot_eigenfunctions.py", "plot_vessel_tet.py")
FIGURES = DOCS / "_build" / "gallery_figures"


def _figure_dir(src_file) -> Path:
    return FIGURES / Path(src_file).stem


def gallery_argv(gallery_conf, script_vars):
    """``sys.argv[1:]`` of a gallery script: its PNGs go to a folder of its own, at the small sizes."""
    name = Path(script_vars["src_file"]).name
    out = _figure_dir(script_vars["src_file"])
    shutil.rmtree(out, ignore_errors=True)
    where = ["--out", str(out / f"{out.name}.png")] if name in GALLERY_OUT_FILE else ["--out-dir", str(out)]
    out.mkdir(parents=True, exist_ok=True)
    return [*where, *GALLERY_ARGS.get(name, [])]


class PNGScraper:
    """The PNGs a script wrote into its folder, as the figures of the code block that wrote them."""

    def __init__(self):
        self.seen = set()

    def __repr__(self):  # sphinx-gallery caches by repr
        return "PNGScraper"

    def __call__(self, block, block_vars, gallery_conf):
        from sphinx_gallery.scrapers import figure_rst

        folder = _figure_dir(block_vars["src_file"])
        new = sorted(p for p in folder.glob("*.png") if p not in self.seen) if folder.is_dir() else []
        names = []
        for png, dest in zip(new, block_vars["image_path_iterator"]):
            self.seen.add(png)
            shutil.copyfile(png, dest)
            names.append(dest)
        return figure_rst(names, gallery_conf["src_dir"])


sphinx_gallery_conf = {
    "examples_dirs": str(ROOT / "examples"),
    "gallery_dirs": "auto_examples",
    "filename_pattern": r"/plot_(?!" + "|".join(n[5:-3] for n in GALLERY_NOT_RUN) + r")\w+\.py$",
    "ignore_pattern": r"(make_|sample_|group_analysis)",
    "image_scrapers": (PNGScraper(),),
    "reset_argv": gallery_argv,
    "download_all_examples": False,
    "remove_config_comments": True,
    "within_subsection_order": "FileNameSortKey",
    "abort_on_example_error": True,
    "only_warn_on_example_error": False,
    "plot_gallery": "True",
    "show_memory": False,
    "min_reported_time": 1,
}


def write_api_page():
    """``api.rst``: every name of ``hksmooth.__all__``, by kind, each with its generated page."""
    import inspect

    classes, functions, errors, other = [], [], [], []
    for name in hksmooth.__all__:
        if name.startswith("__"):
            continue
        obj = getattr(hksmooth, name)
        if inspect.isclass(obj) and issubclass(obj, BaseException):
            errors.append(name)
        elif inspect.isclass(obj):
            classes.append(name)
        elif callable(obj):
            functions.append(name)
        else:
            other.append(name)
    lines = [
        "API reference", "=============", "",
        "Every public name of ``hksmooth`` (``hksmooth.__all__``), imported on first use.",
        f"``hksmooth.__version__`` is ``{hksmooth.__version__}``.", "",
        ".. currentmodule:: hksmooth", "",
    ]
    for title, names in (("Functions", functions), ("Classes", classes), ("Errors", errors), ("Other", other)):
        if not names:
            continue
        lines += [title, "-" * len(title), "", ".. autosummary::", "   :toctree: generated", "   :nosignatures:", ""]
        lines += [f"   {n}" for n in sorted(names, key=str.lower)] + [""]
    text = "\n".join(lines)
    path = DOCS / "api.rst"
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


write_api_page()
os.environ.setdefault("MPLBACKEND", "Agg")
