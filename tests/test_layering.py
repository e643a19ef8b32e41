"""The import graph of the package: no cycles between its modules, and the layers apart."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.test_package import PARTS, ROOT

pytestmark = pytest.mark.timeout(60)


def module_files() -> dict[str, Path]:
    """Every module of the package by its installed name (a package by its ``__init__.py``)."""
    modules = {}
    for folder, target in PARTS.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = Path(target, path.relative_to(ROOT / folder)).with_suffix("").parts
            modules[".".join(parts[:-1] if path.name == "__init__.py" else parts)] = path
    return modules


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules it imports at module level; a package's imports of its own
    modules (its re-exports) left out, since they are no cycle."""
    files = module_files()
    graph = {name: imports_at_module_level(path, set(files)) for name, path in files.items()}
    for name, path in files.items():
        if path.name == "__init__.py":
            graph[name] = {target for target in graph[name] if not target.startswith(f"{name}.")}
    return graph


def imports_at_module_level(path: Path, known: set[str]) -> set[str]:
    """The package's modules that ``path`` imports outside functions (``TYPE_CHECKING`` blocks
    count: a cycle a type checker sees is still one), resolved to modules in ``known``."""
    found: set[str] = set()
    tree = ast.parse(path.read_text())
    statements = list(tree.body)
    while statements:
        node = statements.pop()
        if isinstance(node, ast.If | ast.Try):
            statements.extend(node.body + node.orelse + getattr(node, "finalbody", []))
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:  # a submodule by name, else a name of the module
                submodule = f"{node.module}.{alias.name}"
                found.update({submodule} if submodule in known else {node.module} & known)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name in known)
    return found


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle through each strongly connected part of ``graph`` larger than a module."""
    found, done, stack = [], set(), []

    def visit(name: str) -> None:
        if name in stack:
            found.append([*stack[stack.index(name) :], name])
            return
        if name in done:
            return
        stack.append(name)
        for target in sorted(graph[name]):
            visit(target)
        stack.pop()
        done.add(name)

    for name in sorted(graph):
        visit(name)
    return found


def test_the_modules_import_one_another_without_a_cycle() -> None:
    """``pytest tests/test_layering.py`` is the command that shows it: every module-level import
    between hybrid's modules, ``TYPE_CHECKING`` ones included, forms no cycle."""
    graph = import_graph()
    assert sum(len(targets) for targets in graph.values()) > 100  # the graph is really read
    assert cycles(graph) == []


def test_the_protocols_and_the_models_import_no_application() -> None:
    """``hybrid.core`` (the Protocols) imports no concrete part; ``hybrid.models`` (torch only)
    imports nothing of the agent, the planners, training or eval."""
    graph = import_graph()
    assert graph["hybrid.core"] <= {"hybrid.errors"}
    for name, targets in graph.items():
        if name.startswith("hybrid.models"):
            outside = {target for target in targets if not target.startswith("hybrid.models")}
            assert outside <= {"hybrid.errors", "hybrid.core"}, name
