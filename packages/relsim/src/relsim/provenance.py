"""Where a file came from: the installed versions of the packages that made it and the source revision.

Datasets and results store these instead of a wall-clock time, so that the same command writes the
same bytes and a file still says what made it.
"""

from __future__ import annotations

import importlib.metadata
import subprocess
from collections.abc import Iterable
from pathlib import Path

#: The distributions every workspace file reports.
WORKSPACE_PACKAGES = ("relvox", "relsim", "newton", "warp-lang", "numpy", "mcap")


def package_versions(names: Iterable[str] = WORKSPACE_PACKAGES) -> dict[str, str]:
    """{distribution: installed version, or "not installed"}."""
    versions = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def source_revision() -> str:
    """The git commit the workspace's source is at, or "unknown" outside a git checkout."""
    try:
        result = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=10, check=True
        )
        return result.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
