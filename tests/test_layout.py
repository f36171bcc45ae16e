"""The package's structure: no import circles, no private names across modules, no kind dispatch.

These are the architecture rules of DESIGN.md, checked on the source: a
module graph built from every ``import`` (those inside functions included),
in which importing ``a.b.c`` also imports its packages ``a.b`` and ``a``
(except from inside them).
"""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "hksmooth"


def _modules():
    mods = {}
    for p in PACKAGE.rglob("*.py"):
        parts = p.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        mods[name] = p
    return mods


def _imports(mods):
    """``{module: {imported modules}}`` and the private names imported across modules."""
    graph = {m: set() for m in mods}
    private = []
    for m, p in mods.items():
        is_pkg = p.name == "__init__.py"
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = m.split(".") if is_pkg else m.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith("hksmooth"):
                    continue
                for alias in node.names:
                    full = f"{target}.{alias.name}"
                    dest = full if full in mods else target
                    if dest in mods and dest != m:
                        graph[m].add(dest)
                    if alias.name.startswith("_") and full not in mods and alias.name != "__version__":
                        private.append(f"{m} imports {target}.{alias.name}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name in mods and alias.name != m:
                        graph[m].add(alias.name)
    for m in graph:  # importing a submodule runs its packages' __init__ (outside them)
        for dest in list(graph[m]):
            parts = dest.split(".")
            for i in range(1, len(parts)):
                parent = ".".join(parts[:i])
                if parent in mods and parent != m and not m.startswith(parent + "."):
                    graph[m].add(parent)
    return graph, private


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    graph, _ = _imports(_modules())
    assert _cycles(graph) == []


def test_the_checker_finds_a_circle():
    """The check above can fail: a two-module circle is found."""
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]


def test_no_private_names_across_modules():
    _, private = _imports(_modules())
    assert private == []


def test_no_dispatch_on_the_kind_of_a_domain_outside_the_domain_package():
    pattern = re.compile(r"(\.kind|domain_kind)\s*(==|!=|in\s*\()|kind in \(")
    offenders = []
    for p in PACKAGE.rglob("*.py"):
        if "domains" in p.relative_to(PACKAGE).parts:
            continue
        for i, line in enumerate(p.read_text().splitlines(), 1):
            if pattern.search(line) and "dtype.kind" not in line:
                offenders.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()}")
    assert offenders == []


def test_no_module_shadows_a_well_known_package():
    names = {p.stem for p in PACKAGE.rglob("*.py")}
    assert not names & {"trimesh", "scipy", "numpy", "nibabel", "pyvista", "vtk", "dask", "io_"}


@pytest.mark.parametrize("name", ["from_mask", "from_mesh", "from_tets", "from_mask_tetra", "from_graph"])
def test_public_constructors_and_isinstance(name):
    import hksmooth as hk

    assert callable(getattr(hk.Domain, name))
    for cls in (hk.VoxelDomain, hk.SurfaceDomain, hk.TetDomain, hk.GraphDomain):
        assert issubclass(cls, hk.Domain)
