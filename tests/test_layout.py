"""The package's layout keeps its promises (docs/ARCHITECTURE.md): no import cycle, even through imports
inside functions; few imports inside functions; no module too long to hold in one's head.

The layers themselves are checked by import-linter (``[tool.importlinter]`` in pyproject.toml, run by
``make test``); this test checks what that contract does not: cycles inside a layer and the counts.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "transfusionodom"
MAX_LINES = 400
MAX_LOCAL_IMPORTS = 40


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _targets(mods: dict[str, Path], name: str, node: ast.AST) -> list[str]:
    """Package modules an import statement of module ``name`` loads."""
    if isinstance(node, ast.Import):
        wanted = [a.name for a in node.names]
    else:
        if node.level:
            base = name.split(".") if mods[name].name == "__init__.py" else name.split(".")[:-1]
            base = base[: len(base) - node.level + 1]
            mod = ".".join(base + ([node.module] if node.module else []))
        else:
            mod = node.module or ""
        wanted = [f"{mod}.{a.name}" for a in node.names] + [mod]
    out = []
    for w in wanted:
        while w and w not in mods:
            w = w.rpartition(".")[0]
        if w and w.startswith("transfusionodom") and w != name:
            out.append(w)
    return out


def _graph():
    mods = _modules()
    edges: dict[str, set[str]] = {m: set() for m in mods}
    local = []
    for name, path in mods.items():
        tree = ast.parse(path.read_text(), str(path))
        inside = {id(s) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                  for s in ast.walk(f) if isinstance(s, (ast.Import, ast.ImportFrom))}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                targets = _targets(mods, name, node)
                edges[name].update(targets)
                if targets and id(node) in inside:
                    local.append(f"{name}:{node.lineno}")
    return mods, edges, local


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in edges:
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter[0]; counter[0] += 1; stack.append(root); on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]; counter[0] += 1; stack.append(w); on.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop(); on.discard(w); comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def test_cycle_finder_finds_a_planted_cycle():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(edges) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_counting_imports_inside_functions():
    _, edges, _ = _graph()
    assert _cycles(edges) == []


def test_few_imports_of_the_package_inside_functions():
    _, _, local = _graph()
    assert len(local) <= MAX_LOCAL_IMPORTS, f"{len(local)} function-level imports: {local}"


@pytest.mark.parametrize("name", sorted(_modules()))
def test_no_module_over_400_lines(name):
    n = len(_modules()[name].read_text().splitlines())
    assert n <= MAX_LINES, f"{name} has {n} lines"
