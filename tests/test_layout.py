"""The house rules of the package layout (docs/layout.md), read from the source with ``ast``:

* every import between subpackages of ``circumnav_jax`` runs downward in the layer order
  below, lazy imports inside functions included (a lazy import is still a dependency);
* no import circle between modules;
* ``agent/`` (what flies) imports neither ``sim/`` nor ``experiment/``;
* ``circumnav_onboard`` (the flight package) imports nothing of ``circumnav_jax``;
* no module over 500 lines outside ``reference/``.

Each check fails with the offending file and import, so a wrong arrow is named where it is.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "circumnav_jax"
ONBOARD = ROOT / "onboard" / "circumnav_onboard"

# Layer of each subpackage: a module may import its own subpackage and any lower layer.
LAYERS = {
    "numerics": 0,
    "estimation": 1, "control": 1, "datasets": 1, "reference": 1,
    "agent": 2,
    "sim": 3,
    "experiment": 4,
    "studies": 5,
    "bench": 6, "sitl": 6,
    "faults": 7,
    "cli": 8,
}
MAX_LINES = 500


def _modules(base: Path, top: str):
    for path in sorted(base.rglob("*.py")):
        rel = path.relative_to(base).with_suffix("")
        parts = [top, *rel.parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        yield ".".join(parts), path


def _imports(name: str, path: Path):
    """Absolute names of every module imported anywhere in the file (relative imports resolved)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield mod, node.lineno
            for a in node.names:  # `from pkg import module`
                yield f"{mod}.{a.name}", node.lineno


def _package_graph():
    mods = dict(_modules(PKG, "circumnav_jax"))
    graph = {}
    for name, path in mods.items():
        deps = set()
        for mod, line in _imports(name, path):
            if mod in mods and mod != name:
                deps.add((mod, line))
        graph[name] = deps
    return mods, graph


def _sub(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else None


def test_every_subpackage_has_a_layer():
    subs = {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert subs == set(LAYERS), f"subpackages without a layer, or layers without a subpackage: {subs ^ set(LAYERS)}"


def test_imports_run_only_downward():
    mods, graph = _package_graph()
    wrong = []
    for name, deps in graph.items():
        a = _sub(name)
        if a is None:
            continue
        for dep, line in deps:
            b = _sub(dep)
            if b is None or b == a:
                continue  # the package's own __init__ (version) or a sibling module
            if LAYERS[b] >= LAYERS[a]:
                wrong.append(f"{mods[name].relative_to(ROOT)}:{line} imports {dep} ({a} layer {LAYERS[a]} -> "
                             f"{b} layer {LAYERS[b]})")
    assert not wrong, "imports running sideways or up:\n" + "\n".join(wrong)


def test_what_flies_imports_no_simulator():
    _, graph = _package_graph()
    wrong = [f"{n} imports {d}" for n, deps in graph.items() if _sub(n) == "agent"
             for d, _ in deps if _sub(d) in ("sim", "experiment", "studies")]
    assert not wrong, wrong


def test_no_import_circle_between_modules():
    _, graph = _package_graph()
    edges = {n: {d for d, _ in deps if d != "circumnav_jax"} for n, deps in graph.items()}
    state, stack = {}, []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for d in sorted(edges.get(n, ())):
            if d.startswith(n + "."):  # a package importing its own submodule is not a circle
                continue
            if state.get(d) == 1:
                cyc = stack[stack.index(d):] + [d]
                pytest.fail("import circle: " + " -> ".join(cyc))
            if d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(edges):
        if n not in state:
            visit(n)


def test_flight_package_imports_nothing_of_the_library():
    wrong = [f"{p.relative_to(ROOT)}:{line} imports {m}" for name, p in _modules(ONBOARD, "circumnav_onboard")
             for m, line in _imports(name, p) if m.split(".")[0] == "circumnav_jax"]
    assert not wrong, wrong


@pytest.mark.parametrize("base,top", [(PKG, "circumnav_jax"), (ONBOARD, "circumnav_onboard")])
def test_no_module_over_500_lines_outside_reference(base, top):
    long = [f"{p.relative_to(ROOT)}: {n} lines" for name, p in _modules(base, top)
            if _sub(name) != "reference" and (n := len(p.read_text().splitlines())) > MAX_LINES]
    assert not long, "modules over 500 lines:\n" + "\n".join(long)
