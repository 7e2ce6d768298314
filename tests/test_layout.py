"""The package's import graph: no circle between modules, and arrows that run one way
between sub-packages (drivers -> fusion -> experts -> shared leaves).

Every import statement counts, including those inside functions: a lazy import
still makes a circle that a newcomer must untangle.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "ivadjax"

# Rank of each top-level part of the package: an import may only point to a part of
# strictly lower rank (or stay inside its own part). Parts not listed fail the test,
# so that a new sub-package is placed here on purpose.
LAYERS = {
    "__init__": -1,  # the top-level package: its version only, it imports nothing
    "_types": 0,
    "_checks": 1, "_confidence": 1, "_mesh": 1, "_profile": 1, "_trainer": 1.5,
    "deploy": 1,  # numpy only: it must run where jax is not installed
    "gmm": 2, "knn": 2, "models": 2, "sim": 2, "io": 2,
    "calib": 3, "parallel": 3,
    "eval": 4, "moe": 4,
    "export": 5,
    "pipeline": 6,
    "_demo": 7, "_config": 8, "sweep": 8.5, "cli": 9,
}


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, pathlib.Path]:
    return {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _imports(name: str, path: pathlib.Path, known: set[str]) -> set[str]:
    """ivadjax modules imported by one module (submodules resolved where they exist)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    pkg = name if is_pkg else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("ivadjax"))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("ivadjax"):
                continue
            subs = {f"{mod}.{a.name}" for a in node.names} & known
            out.update(subs or {mod})
            if subs and len(subs) < len(node.names):
                out.add(mod)  # some names come from the package itself
    return {m for m in out if m in known and m != name}


@pytest.fixture(scope="module")
def graph():
    mods = _modules()
    known = set(mods)
    return {name: _imports(name, path, known) for name, path in mods.items()}


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_no_import_circle_between_modules(graph):
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycle = stack[stack.index(n):] + [n]
                pytest.fail("import circle: " + " -> ".join(cycle))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_every_part_has_a_layer(graph):
    parts = {_part(m) for m in graph}
    assert parts - set(LAYERS) == set(), "add new sub-packages to LAYERS in this test"


def test_arrows_run_one_way(graph):
    wrong = sorted(
        f"{m} -> {n}" for m, deps in graph.items() for n in deps
        if _part(m) != _part(n) and not LAYERS[_part(m)] > LAYERS[_part(n)]
    )
    assert wrong == [], "imports against the layering: " + "; ".join(wrong)


def test_leaves_import_nothing_above_them(graph):
    assert graph["ivadjax"] == set()
    assert graph["ivadjax._types"] == set()
    assert graph["ivadjax._checks"] <= {"ivadjax._types"}
