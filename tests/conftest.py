"""Workspace-wide test settings, and heavy fixtures built once per run for every xdist worker."""

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from filelock import FileLock

# Under pytest-xdist every worker would start torch with one thread per core: with two workers on two
# cores that is twice the threads the machine has, and torch's spinning threads then slow each other
# down many times over. One core's share of threads per worker.
if os.environ.get("PYTEST_XDIST_WORKER"):
    import torch

    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // workers))


@pytest.fixture(scope="session")
def built_once(tmp_path_factory):
    """``built_once(name, build)``: the folder ``name``, made by ``build(folder)`` once per test run and
    shared by every xdist worker (the first to ask builds it under a file lock; the others wait, then reuse it)."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # the run's folder, above the workers'

    def folder_of(name: str, build: Callable[[Path], None]) -> Path:
        folder = root / f"shared-{name}"
        with FileLock(f"{folder}.lock"):
            if not (folder / ".complete").exists():
                shutil.rmtree(folder, ignore_errors=True)
                folder.mkdir()
                build(folder)
                (folder / ".complete").touch()
        return folder

    return folder_of


@pytest.fixture
def flags_follow_config():
    """``check(parser, argv, cls)``: the command line ``argv`` (only what it requires) gives every field of the
    config dataclass ``cls`` its dataclass default, and every flag reads back the words that give it that
    default (:func:`relvox.options.config_flags`), so no command keeps a default of its own."""
    from relvox.options import config_flags, parse_config

    def check(parser, argv, cls):
        defaults = cls()
        assert parse_config(cls, parser.parse_args(argv)) == defaults
        words = config_flags(defaults)
        assert parse_config(cls, parser.parse_args([*argv, *words])) == defaults
        return words

    return check
