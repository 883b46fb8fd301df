"""Every module a package imports is installed by what its pyproject declares (directly, or through the
distributions it declares): a missing declaration works in a developer's environment, where the test
tools brought it along (pytest brings pluggy), and fails on a user's fresh install."""

import ast
import importlib.metadata as metadata
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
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
        for node in ast.walk(ast.parse(path.read_text())):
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
