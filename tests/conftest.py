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


@pytest.fixture(scope="session")
def small_encoder(built_once):
    """A folder of ``pairs.mcap`` (400 contact-rich pair scenes) and ``run/checkpoint.pt``: the authors' small
    model at 40^3 trained on them for 4 epochs, 10 % held out (measured: the sparse GNN on it scores wt-F1
    0.97 on relprecond's relations-decide unstacking scenes, the majority 0.56; 6 epochs gave 1.0, 4 epochs
    at 36^3 0.82, 200 scenes at 36^3 0.75). Built once a run for relembed's and relprecond's tests."""
    import dataclasses

    from relembed.config import PRESETS
    from relembed.train import train
    from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
    from relsim.record import record

    def build(folder):
        config = RecordConfig(
            scenes=400,
            seed=11,
            worlds=400,
            # The paper's near sampling, pushes only, exact grids: what the numbers above were measured on.
            scene=SceneConfig(placement="near", thin_fraction=0.0, turned_fraction=0.0),
            actions=ActionConfig(release=False),
            physics=PhysicsConfig(move_time=0.3, hold_time=0.2),
        )
        record(folder / "pairs.mcap", config, workers=1)
        settings = dataclasses.replace(
            PRESETS["cpu-small"], grid=40, batch_size=24, epochs=4, validation_fraction=0.1, augment="none"
        )
        train([folder / "pairs.mcap"], folder / "run", settings, progress=False)

    return built_once("small-encoder", build)
