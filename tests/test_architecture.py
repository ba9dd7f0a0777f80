"""The layers of ARCHITECTURE.md, read from the code's own imports (``ast``, nothing imported).

``rover_fdir_env`` < ``classifiers`` < ``training``: a module imports only from its own layer
or below, no two modules import each other (directly or round a longer circle), and no module
imports a ``_private`` name of another.  Imports under ``if TYPE_CHECKING:`` count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("rover_fdir_env", "classifiers", "training")


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the three packages."""
    modules = {}
    for package in LAYERS:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, str]]:
    """(module imported, name imported from it) for each project import in ``path``."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [(alias.name, "") for alias in node.names if alias.name in modules]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                if submodule in modules:
                    found.append((submodule, ""))
                elif base in modules:
                    found.append((base, alias.name))
    return [(target, imported) for target, imported in found if target != name]


MODULES = module_files()
GRAPH = {name: imports_of(name, path, MODULES) for name, path in MODULES.items()}


def layer(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def test_the_graph_sees_the_packages():
    # a parser that found nothing would pass every check below
    assert len(MODULES) > 40
    assert ("rover_fdir_env.model", "batch_inputs") in GRAPH["rover_fdir_env.integrators"]
    assert any(target.startswith("classifiers") for target, _ in GRAPH["training.benchmark"])


@pytest.mark.parametrize("package", LAYERS)
def test_no_import_runs_upward(package):
    upward = [
        f"{name} -> {target}"
        for name, edges in GRAPH.items()
        if name.split(".")[0] == package
        for target, _ in edges
        if layer(target) > layer(name)
    ]
    assert upward == []


def test_no_module_imports_a_private_name_of_another():
    private = [
        f"{name} imports {target}.{imported}"
        for name, edges in GRAPH.items()
        for target, imported in edges
        if imported.startswith("_") and not imported.startswith("__")
    ]
    assert private == []


def test_no_import_cycle():
    """Depth-first search for a back edge; the cycle it finds is named."""
    state: dict[str, str] = {}
    path: list[str] = []

    def visit(module: str) -> list[str] | None:
        state[module] = "open"
        path.append(module)
        for target, _ in GRAPH[module]:
            if state.get(target) == "open":
                return path[path.index(target) :] + [target]
            if target not in state and (cycle := visit(target)):
                return cycle
        state[module] = "done"
        path.pop()
        return None

    for module in GRAPH:
        if module not in state and (cycle := visit(module)):
            pytest.fail(" -> ".join(cycle))
