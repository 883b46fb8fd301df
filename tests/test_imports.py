"""Imports run one way: the modules of the five packages import each other without a cycle; and every
module a package imports is installed by what its pyproject declares (directly, or through the
distributions it declares): a missing declaration works in a developer's environment, where the test
tools brought it along (pytest brings pluggy), and fails on a user's fresh install.

Every ``import`` and ``from ... import`` counts, at the top of a module or inside a function (a lazy
import hides a cycle from Python, not from the design), except under ``if TYPE_CHECKING:``, which runs
only in a type checker (annotations that name a module's types). An edge goes to the module imported:
for ``from a.b import c`` to ``a.b.c`` where that is a module, else to ``a.b``.
"""

import ast
import importlib.metadata as metadata
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted((ROOT / "packages").glob("*/src"))


def runtime_nodes(tree: ast.AST) -> list[ast.AST]:
    """Every node of ``tree`` but those under ``if TYPE_CHECKING:`` (their ``else`` kept)."""
    found, todo = [], [tree]
    while todo:
        node = todo.pop()
        found.append(node)
        if isinstance(node, ast.If) and ast.unparse(node.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING"):
            todo.extend(node.orelse)
        else:
            todo.extend(ast.iter_child_nodes(node))
    return found


def module_names(sources: list[Path]) -> dict[str, Path]:
    """Every module under the ``src`` folders ``sources``, by dotted name (a package by its ``__init__``)."""
    modules = {}
    for source in sources:
        for path in sorted(source.rglob("*.py")):
            parts = path.relative_to(source).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            if parts:
                modules[".".join(parts)] = path
    return modules


def _imported(node: ast.AST, module: str, is_package: bool, known: set[str]) -> list[str]:
    """The known modules an import statement of ``module`` imports."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names if alias.name in known]
    if not isinstance(node, ast.ImportFrom):
        return []
    base = node.module or ""
    if node.level:
        package = module.split(".") if is_package else module.split(".")[:-1]
        package = package[: len(package) - (node.level - 1)]
        base = ".".join([*package, *([base] if base else [])])
    targets = []
    for alias in node.names:
        name = f"{base}.{alias.name}" if base else alias.name
        if name in known:
            targets.append(name)
        elif base in known:
            targets.append(base)
    return targets


def import_graph(sources: list[Path]) -> dict[str, set[str]]:
    """Module -> the modules of ``sources`` it imports (anywhere in its code)."""
    modules = module_names(sources)
    known = set(modules)
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        targets = set()
        for node in runtime_nodes(ast.parse(path.read_text(), filename=str(path))):
            targets.update(_imported(node, module, is_package, known))
        graph[module] = targets - {module}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (``[a, b, ..., a]``) through each group of modules that import each other (Tarjan's
    strongly connected components), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            group = set()
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.add(member)
                if member == node:
                    break
            if len(group) > 1:
                groups.append(group)

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(_cycle_in(graph, group) for group in groups)


def _cycle_in(graph: dict[str, set[str]], group: set[str]) -> list[str]:
    """A cycle within ``group`` (strongly connected), from its first module back to it (breadth first: a shortest one)."""
    start = min(group)
    came_from: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for target in sorted(graph[node] & group):
                if target == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(came_from[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if target not in came_from:
                    came_from[target] = node
                    following.append(target)
        frontier = following
    raise AssertionError(f"no cycle in the group {sorted(group)}")


def _described(cycles: list[list[str]]) -> str:
    return "; ".join(" -> ".join(cycle) for cycle in cycles)


def test_the_packages_import_one_way():
    graph = import_graph(SOURCES)
    assert {"relsim.datasets.reader", "relembed.train", "relprecond.cli", "relviz.cli", "relvox.grid"} <= set(graph)
    assert "relsim.datasets.format" in graph["relsim.datasets.reader"]  # a sanity check of the edges
    cycles = import_cycles(graph)
    assert not cycles, f"import cycles: {_described(cycles)}"


def test_a_cycle_is_found_and_named(tmp_path):
    """A synthetic package: ``a`` imports ``b`` at its top, ``b`` imports ``c`` in a function, ``c`` imports
    ``a`` relatively; ``d`` imports ``a`` only (no cycle through it)."""
    package = tmp_path / "src" / "toy"
    (package / "sub").mkdir(parents=True)
    (package / "__init__.py").write_text('"""A toy package."""\n')
    (package / "a.py").write_text("from toy.sub import b\n")
    (package / "sub" / "__init__.py").write_text("")
    (package / "sub" / "b.py").write_text("def f():\n    import toy.c\n    return toy.c\n")
    (package / "c.py").write_text("from . import a\nimport os\n")
    (package / "d.py").write_text("from toy.a import something\n")
    graph = import_graph([tmp_path / "src"])
    assert graph["toy.a"] == {"toy.sub.b"} and graph["toy.sub.b"] == {"toy.c"} and graph["toy.c"] == {"toy.a"}
    assert graph["toy.d"] == {"toy.a"}
    cycles = import_cycles(graph)
    assert cycles == [["toy.a", "toy.sub.b", "toy.c", "toy.a"]]
    assert _described(cycles) == "toy.a -> toy.sub.b -> toy.c -> toy.a"
    (package / "c.py").write_text("import os\n")  # the cycle broken
    assert import_cycles(import_graph([tmp_path / "src"])) == []
    # Two modules importing each other, one of them lazily: a cycle too.
    (package / "c.py").write_text("def g():\n    from toy.sub.b import f\n")
    assert import_cycles(import_graph([tmp_path / "src"])) == [["toy.c", "toy.sub.b", "toy.c"]]
    # An import for annotations only (under TYPE_CHECKING) runs in no program: no edge; its else branch does.
    (package / "c.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from toy.a import x\nelse:\n    import os\n"
    )
    assert import_graph([tmp_path / "src"])["toy.c"] == set() and import_cycles(import_graph([tmp_path / "src"])) == []
    (package / "c.py").write_text("import typing\nif typing.TYPE_CHECKING:\n    pass\nelse:\n    from toy import a\n")
    assert import_graph([tmp_path / "src"])["toy.c"] == {"toy.a"}


PACKAGES = sorted(p.parent.name for p in (ROOT / "packages").glob("*/pyproject.toml"))
#: Imports that are optional on purpose, by package: imported only where the optional tool is used.
OPTIONAL = {
    "relsim": {"mujoco"},  # the independent physics reference of tests and benchmarks (root dev group)
    "relembed": {"triton"},  # the GPU kernels' language: torch's GPU builds bring it, and it is used only there
}


def _name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;]", requirement.strip(), maxsplit=1)[0].lower().replace("_", "-")


def _declared(package: str) -> set[str]:
    project = tomllib.loads((ROOT / "packages" / package / "pyproject.toml").read_text())["project"]
    requirements = list(project.get("dependencies", []))
    for extra in project.get("optional-dependencies", {}).values():
        requirements += extra
    return {_name(r) for r in requirements}


def _closure(package: str) -> set[str]:
    """Distributions installed with ``package``: its declarations and theirs, through installed metadata."""
    seen: set[str] = set()
    todo = [package]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if name in PACKAGES:
            todo += sorted(_declared(name))
            continue
        try:
            requires = metadata.requires(name) or []
        except metadata.PackageNotFoundError:
            continue
        todo += [_name(r) for r in requires if "extra ==" not in r]
    return seen


def _imports(package: str) -> set[str]:
    modules = set()
    for path in (ROOT / "packages" / package / "src").rglob("*.py"):
        for node in runtime_nodes(ast.parse(path.read_text())):  # type-only imports need no distribution
            if isinstance(node, ast.Import):
                modules |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules.add(node.module.split(".")[0])
    return modules - set(sys.stdlib_module_names) - {"__future__"}


@pytest.mark.parametrize("package", PACKAGES)
def test_every_import_is_installed_by_the_declared_dependencies(package):
    distributions = metadata.packages_distributions()
    installed = _closure(package)
    missing = []
    for module in sorted(_imports(package) - OPTIONAL.get(package, set())):
        if module in PACKAGES:
            owners = {module}
        else:
            owners = {d.lower().replace("_", "-") for d in distributions.get(module, [])}
        if not owners & installed:
            missing.append(f"{module} (from {', '.join(sorted(owners)) or 'no installed distribution'})")
    assert not missing, f"packages/{package}/pyproject.toml does not install: {', '.join(missing)}"
