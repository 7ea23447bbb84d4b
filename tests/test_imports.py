"""Imports point one way (docs/architecture.md): dynamics, worlds <- obs, metrics, swarm <- env,
runner, policies <- wrappers, learning <- baselines <- examples, cli.

The imports are read from the source with ``ast`` (nothing is imported), from the folders themselves
(``wrappers/`` is ``maicbf_env.wrappers`` and ``baselines/`` is ``maicbf_env.baselines`` through the
symlinks ``maicbf_env/wrappers`` and ``maicbf_env/baselines``).  Module-level imports must point to the same layer or a lower one and must
not form a cycle; an import inside a function (a factory resolving a name on first use, the CLI
loading a trainer) may reach up, which is how the registry and the optional torch parts stay lazy.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# where each package's source lives in a checkout (maicbf_env/wrappers and maicbf_env/baselines are
# symlinks to the top-level folders: each file is read once, from its folder)
SOURCES = {
    "maicbf_env": ROOT / "maicbf_env",
    "maicbf_env.wrappers": ROOT / "wrappers",
    "maicbf_env.baselines": ROOT / "baselines",
}

# the layers, lowest first; a module is in the layer of its longest listed prefix
LAYERS = [
    # 0: the model of the world; small leaf helpers
    [
        "maicbf_env.dynamics",
        "maicbf_env.worlds",
        "maicbf_env.wall_index",
        "maicbf_env.floor_plans",
        "maicbf_env.box_geometry",
        "maicbf_env._kernels",
        "maicbf_env.utils",
        "maicbf_env.io",
        "maicbf_env.argtypes",
        "maicbf_env.config_cli",
        "maicbf_env._kernels_jit",
        "maicbf_env._kernels_agents",
        "maicbf_env._kernels_walls",
        "maicbf_env._kernels_routes",
    ],
    # 1: observations, metrics, the batched core, pictures
    [
        "maicbf_env.obs",
        "maicbf_env.metrics",
        "maicbf_env.swarm",
        "maicbf_env.swarm_config",
        "maicbf_env.step_rules",
        "maicbf_env.neighbours",
        "maicbf_env.scene_worlds",
        "maicbf_env.scenes",
        "maicbf_env.render",
    ],
    # 2: the PettingZoo / vector edges, the episode loop, the policy protocol and the reference k(x)
    [
        "maicbf_env.env",
        "maicbf_env.vector_env",
        "maicbf_env.sb3_vec",
        "maicbf_env.torchrl_env",
        "maicbf_env.runner",
        "maicbf_env.policies",
        "maicbf_env.controllers",
        "maicbf_env.scenarios",
    ],
    # 3: the safety filter; the learning machinery
    ["maicbf_env.wrappers", "maicbf_env.learning"],
    # 4: the baselines (one file per method)
    ["maicbf_env.baselines"],
    # 5: the top: the package's front door, the comparison, the command line
    ["maicbf_env.compare", "maicbf_env.soak", "maicbf_env.soak_checker", "maicbf_env.cli", "maicbf_env.__main__"],
]
ROOT_PACKAGE_LAYER = 2  # `import maicbf_env` runs maicbf_env/__init__.py: dynamics, env, swarm


def layer_of(module: str) -> int | None:
    best, layer = "", None
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > len(best):
                best, layer = name, i
    if layer is None and module == "maicbf_env":
        return ROOT_PACKAGE_LAYER
    return layer


def package_modules() -> dict[str, Path]:
    """Installed module name -> source file, for every .py of the three installed folders."""
    out = {}
    for pkg, folder in SOURCES.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            sub = pkg + "".join("." + p for p in parts)
            if pkg == "maicbf_env" and (rel.parts[0] in ("wrappers", "baselines")):
                continue
            out[sub] = path
    return out


def imports_of(module: str, path: Path) -> list[tuple[str, bool, int]]:
    """(imported module, at import time?, line) for every import of the file, relative ones resolved;
    an import inside a function runs when the function is called, every other one at import time."""
    tree = ast.parse(path.read_text(), filename=str(path))
    base = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    in_function = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            in_function.update(id(sub) for sub in ast.walk(node) if sub is not node)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = node.module or ""
            if node.level:
                prefix = ".".join(base[: len(base) - node.level + 1])
                target = prefix + ("." + target if target else "")
            names = [f"{target}.{a.name}" for a in node.names]  # a submodule, or else a name of `target`
        else:
            continue
        out.extend((name, id(node) not in in_function, node.lineno) for name in names)
    return out


def project_edges():
    """(from module, to module, module level?, line) between the project's own modules."""
    mods = package_modules()
    edges = []
    for mod, path in mods.items():
        for target, module_level, line in imports_of(mod, path):
            # the longest known module the import names (`from maicbf_env.compare import Grid`: compare)
            cands = [m for m in mods if target == m or target.startswith(m + ".")]
            if not cands:
                continue
            to = max(cands, key=len)
            if to != mod:
                edges.append((mod, to, module_level, line))
    return mods, edges


def test_every_package_module_has_a_layer():
    mods, _ = project_edges()
    missing = sorted(m for m in mods if layer_of(m) is None and m != "maicbf_env")
    assert not missing, f"modules without a layer in tests/test_imports.py LAYERS: {missing}"


def test_module_level_imports_point_down():
    mods, edges = project_edges()
    bad = []
    for a, b, module_level, line in edges:
        if not module_level or a == "maicbf_env":  # the root package's __init__ is its front door
            continue
        la, lb = layer_of(a), layer_of(b)
        if la is not None and lb is not None and lb > la:
            bad.append(f"{mods[a].relative_to(ROOT)}:{line}: {a} (layer {la}) imports {b} (layer {lb})")
    assert not bad, "imports that point up:\n" + "\n".join(bad)


def test_no_import_cycles_between_layers_or_subpackages():
    """No cycle of module-level imports that crosses from one top-level part to another
    (learning <-> baselines was one); cycles inside one part's own files are that part's business."""
    mods, edges = project_edges()

    def part(m: str) -> str:
        for p in ("maicbf_env.wrappers", "maicbf_env.baselines", "maicbf_env.learning", "maicbf_env.compare"):
            if m == p or m.startswith(p + "."):
                return p
        return m

    graph: dict[str, set] = {}
    for a, b, module_level, _ in edges:
        if module_level and part(a) != part(b):
            graph.setdefault(part(a), set()).add(part(b))
    # depth-first search for a back edge
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(n, stack):
        state[n] = 1
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                cycle.extend(stack[stack.index(m) :] + [m] if m in stack else [n, m])
                return True
            if state.get(m) is None and visit(m, stack + [m]):
                return True
        state[n] = 2
        return False

    for n in sorted(graph):
        if state.get(n) is None and visit(n, [n]):
            break
    assert not cycle, "import cycle: " + " -> ".join(cycle)


def test_the_reference_controller_is_not_a_baseline():
    """k(x) lives in maicbf_env.controllers; the learning code does not import the baselines at module level."""
    mods, edges = project_edges()
    assert "maicbf_env.controllers" in mods
    up = [
        (a, b, line)
        for a, b, ml, line in edges
        if ml and a.startswith("maicbf_env.learning") and b.startswith("maicbf_env.baselines")
    ]
    assert not up, up
    from maicbf_env.baselines.simple_policies import NominalPolicy as Old
    from maicbf_env.controllers import NominalPolicy

    assert Old is NominalPolicy


@pytest.mark.parametrize(
    "stmt",
    [
        "import maicbf_env",
        "import maicbf_env.controllers, maicbf_env.scenarios",
        "import maicbf_env.compare",
        "import maicbf_env.cli",
    ],
)
def test_importing_the_package_does_not_import_torch(stmt):
    code = f"import sys\n{stmt}\nprint('torch' in sys.modules)\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


PLAIN_IMPORT = """
import importlib.machinery as m, os, sys
# the path-based finder only: no editable-install hook, no installed copy can answer
sys.meta_path[:] = [f for f in sys.meta_path if f in (m.BuiltinImporter, m.FrozenImporter, m.PathFinder)]
assert "maicbf_env" not in sys.modules
import maicbf_env.wrappers, maicbf_env.wrappers.safety, maicbf_env.baselines, maicbf_env.baselines.simple_policies
for mod in (maicbf_env, maicbf_env.wrappers, maicbf_env.wrappers.safety, maicbf_env.baselines):
    print(mod.__name__, mod.__file__, os.path.realpath(mod.__file__))
print("top-level", "wrappers" in sys.modules, "baselines" in sys.modules)
"""


def test_a_plain_checkout_imports_the_subpackages(tmp_path):
    """From a checkout on PYTHONPATH (no install), ``maicbf_env.wrappers`` and ``maicbf_env.baselines``
    are the top-level folders through relative symlinks (a clone keeps them), as editors and type
    checkers see them; nothing is imported as a top-level ``wrappers`` or ``baselines``."""
    for name in ("wrappers", "baselines"):
        link = ROOT / "maicbf_env" / name
        assert link.is_symlink() and Path(link.readlink()) == Path("..") / name, link
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(ROOT)
    out = subprocess.run(
        [sys.executable, "-c", PLAIN_IMPORT], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    rows = {line.split()[0]: line.split()[1:] for line in out.stdout.splitlines()}
    pkg = ROOT / "maicbf_env"
    expect = {
        "maicbf_env": (pkg, pkg),
        "maicbf_env.wrappers": (pkg / "wrappers", ROOT / "wrappers"),
        "maicbf_env.wrappers.safety": (pkg / "wrappers" / "safety", ROOT / "wrappers" / "safety"),
        "maicbf_env.baselines": (pkg / "baselines", ROOT / "baselines"),
    }
    for name, (where, real) in expect.items():
        file, resolved = rows[name]
        assert Path(file) == where / "__init__.py", (name, file)
        assert Path(resolved) == (real / "__init__.py").resolve(), (name, resolved)
    assert rows["top-level"] == ["False", "False"]
