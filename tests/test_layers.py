"""The import layers: `paths/` is geometry and `solvers/` numerics (neither knows the app, the
GUI or the config), `app/` composes them, and no module imports another that imports it back,
counting imports inside functions and under TYPE_CHECKING (they hide a cycle, not remove it)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("paths", "solvers", "app")
# what each layer may not import (paths reads YAML track files: a file format, not the config)
FORBIDDEN = {"paths": ("app", "solvers", "viser"), "solvers": ("app", "paths", "viser", "yaml")}


# inside solvers/: what each module may import from the package (its layer below), so that the
# problem stays a leaf and the backends stay below the rollouts and the controllers
SOLVER_LAYERS = {
    "solvers.models": set(),
    "solvers.policy": set(),  # the robot's runtime: numpy only
    "solvers.problem": {"solvers.models"},  # data, cost, derivatives: no backend, sim, fast or scan
    "solvers.boxqp": set(),
    "solvers.dare": set(),  # the batched DARE: numpy only, below the backends
    "solvers.results": {"solvers.policy", "solvers.problem"},
}
BELOW_CONTROLLERS = ("solvers.ilqr", "solvers.lqr", "solvers.mpc", "solvers.sim", "solvers.montecarlo")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for file in sorted((ROOT / pkg).rglob("*.py")):
            parts = file.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = file
    return mods


def _imports(name: str, file: Path, mods: dict[str, Path]) -> set[str]:
    """Every module `name` imports anywhere in its source (absolute names)."""
    package = name if file.stem == "__init__" else name.rsplit(".", 1)[0]  # what a relative import starts from
    found: set[str] = set()
    for node in ast.walk(ast.parse(file.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                module = f"{base}.{node.module}" if node.module else None
            else:
                module = node.module
            if module:
                found.add(module)
            for alias in node.names:  # `from . import fast` names a module
                candidate = f"{module or base}.{alias.name}"
                if candidate in mods:
                    found.add(candidate)
    return found


MODULES = _modules()
GRAPH = {name: _imports(name, file, MODULES) for name, file in MODULES.items()}


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_a_layer_imports_nothing_above_it(layer):
    bad = {
        (name, imported)
        for name, imported_set in GRAPH.items()
        if name.split(".")[0] == layer
        for imported in imported_set
        if imported.split(".")[0] in FORBIDDEN[layer]
    }
    assert not bad, f"{layer}/ imports what it must not: {sorted(bad)}"


def test_no_import_cycle_between_modules():
    internal = {name: {m for m in deps if m in MODULES and m != name} for name, deps in GRAPH.items()}
    # a package's __init__ re-exports its modules: an import of the package is not a cycle by itself
    for name in internal:
        internal[name] -= {p for p in PACKAGES if name.startswith(p + ".")}
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    cycles = []

    def visit(name: str, stack: list[str]) -> None:
        state[name] = 1
        for dep in sorted(internal[name]):
            if state.get(dep) == 1:
                cycles.append(stack[stack.index(dep) :] + [dep])
            elif dep not in state:
                visit(dep, stack + [dep])
        state[name] = 2

    for name in sorted(internal):
        if name not in state:
            visit(name, [name])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


@pytest.mark.parametrize("module", sorted(SOLVER_LAYERS))
def test_the_bottom_solver_modules_import_only_their_layer(module):
    internal = {m for m in GRAPH[module] if m.startswith("solvers")}
    assert internal <= SOLVER_LAYERS[module], f"{module} imports {sorted(internal - SOLVER_LAYERS[module])}"


def test_the_backends_import_no_rollout_or_controller_module():
    backends = [name for name in GRAPH if name.startswith("solvers.backends")]
    assert len(backends) >= 4, backends  # the registry, the interface and the backends are seen
    bad = {(name, m) for name in backends for m in GRAPH[name] if m.startswith(BELOW_CONTROLLERS)}
    assert not bad, f"backends import what is above them: {sorted(bad)}"


def _top(name: str) -> str:
    """`solvers.backends.base` -> `solvers.backends`: a package counts as one layer."""
    return ".".join(name.split(".")[:2])


def test_the_solvers_docstring_lists_every_module_after_what_it_imports():
    import solvers

    paragraph = solvers.__doc__.split("Layers", 1)[1].split("\n\n", 1)[0]
    order = [f"solvers.{word}" for word in re.findall(r"`(\w+)`", paragraph) if f"solvers.{word}" in MODULES]
    assert sorted(order) == sorted({_top(name) for name in MODULES if name.startswith("solvers.")}), order
    for i, layer in enumerate(order):
        imported = {_top(m) for name in MODULES if _top(name) == layer for m in GRAPH[name] if m.startswith("solvers.")}
        later = imported - {layer} - set(order[:i])
        assert not later, f"{layer} imports {sorted(later)}, listed after it in solvers/__init__.py"
