"""The package's own module-level imports form no cycle, module by module.

The graph is read from the source files with ``ast`` (nothing is imported): every ``maicbf_env.*``
module, ``wrappers/`` as ``maicbf_env.wrappers.*`` and ``baselines/`` as ``maicbf_env.baselines.*``
(pyproject's package-dir).  Only imports that run when the module is imported count: those at module
level (in its ``if`` / ``try`` blocks too, not under ``if TYPE_CHECKING``); an import inside a function
runs on the call.  ``from pkg import name`` is an edge to ``pkg.name`` when that is a module, else to
``pkg``.  tests/test_imports.py checks the layers; this test checks every module against every other.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {
    "maicbf_env": ROOT / "maicbf_env",
    "maicbf_env.wrappers": ROOT / "wrappers",
    "maicbf_env.baselines": ROOT / "baselines",
}

# Cycles known to exist outside the safety filter and the kernels, each as the sorted set of its
# modules (a strongly connected component of the graph); empty: none.
KNOWN_CYCLES: set[frozenset] = set()


def modules() -> dict[str, Path]:
    out = {}
    for pkg, folder in SOURCES.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            if pkg == "maicbf_env" and rel.parts[0] in ("wrappers", "baselines"):
                continue
            out[".".join([pkg, *(p for p in rel.parts if p != "__init__")])] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def module_level_imports(body: list) -> list:
    """The import statements that run at import time: module level, through if / try / with blocks,
    not inside functions or classes' methods, not under ``if TYPE_CHECKING``."""
    out = []
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.append(node)
        elif isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                out += module_level_imports(node.body)
            out += module_level_imports(node.orelse)
        elif isinstance(node, ast.Try):
            for part in (node.body, node.orelse, node.finalbody, *(h.body for h in node.handlers)):
                out += module_level_imports(part)
        elif isinstance(node, (ast.With, ast.ClassDef)):
            out += module_level_imports(node.body)
    return out


def graph() -> dict[str, set]:
    mods = modules()
    edges: dict[str, set] = {m: set() for m in mods}
    for mod, path in mods.items():
        package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        for node in module_level_imports(ast.parse(path.read_text(), filename=str(path)).body):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                # the longest project module the name lies in (`import maicbf_env.wrappers.safety.rows`)
                cands = [m for m in mods if t == m or t.startswith(m + ".")]
                if cands and max(cands, key=len) != mod:
                    edges[mod].add(max(cands, key=len))
    return edges


def cycles(edges: dict[str, set]) -> list[frozenset]:
    """The strongly connected components with more than one module (Tarjan), i.e. the cycles."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_graph_covers_the_filter_and_the_kernels():
    edges = graph()
    for m in (
        "maicbf_env.wrappers.safety.filter",
        "maicbf_env.wrappers.safety.numba_backend",
        "maicbf_env.wrappers.safety.kernels",
        "maicbf_env._kernels",
        "maicbf_env.baselines.simple_policies",
    ):
        assert m in edges, m
    # the edges the parser must see: a relative import of a module, of a name, and an absolute one
    assert "maicbf_env.wrappers.safety.kernels" in edges["maicbf_env.wrappers.safety.numba_backend"]
    assert "maicbf_env.wrappers.safety.rows" in edges["maicbf_env.wrappers.safety.numba_backend"]
    assert "maicbf_env._kernels" in edges["maicbf_env.wrappers.safety.kernels"]


def test_module_level_imports_form_no_cycle():
    found = set(cycles(graph()))
    new = found - KNOWN_CYCLES
    assert not new, "import cycles: " + "; ".join(" <-> ".join(sorted(c)) for c in sorted(new, key=sorted))
    gone = KNOWN_CYCLES - found
    assert not gone, f"cycles fixed: remove them from KNOWN_CYCLES: {gone}"


def test_the_cycle_finder_finds_a_cycle():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(edges) == [frozenset("abc")]
    assert cycles({"a": {"b"}, "b": set()}) == []
