"""A tiny relsim dataset with trajectories and a one-epoch relembed run, shared by the relviz tests."""

import dataclasses

import pytest

from relembed.train import PRESETS, train
from relsim import PhysicsConfig, RecordConfig, SceneConfig
from relsim.record import record
from relviz.cli import main

#: 6 scenes x 36 actions (18 fixed, 18 adaptive), 0.2 s episodes, a trajectory sample every 20 ms (10 per action).
PAIRS = RecordConfig(
    scenes=6,
    seed=3,
    worlds=6,
    scene=SceneConfig(placement="near"),
    physics=PhysicsConfig(move_time=0.1, hold_time=0.1, sample_period=0.02),
    trajectories=True,
)
TINY = dataclasses.replace(PRESETS["cpu-small"], grid=40, batch_size=4, epochs=1, validation_fraction=0.34)


@pytest.fixture(scope="session")
def pairs(tmp_path_factory):
    path = tmp_path_factory.mktemp("relviz") / "pairs.mcap"
    record(path, PAIRS, workers=1)
    return path


@pytest.fixture(scope="session")
def run_folder(pairs, tmp_path_factory):
    """A relembed run of one epoch on ``pairs`` (checkpoint.pt and log.jsonl)."""
    folder = tmp_path_factory.mktemp("relviz-run") / "run"
    train([pairs], folder, TINY, progress=False)
    return folder


@pytest.fixture
def relviz(capsys):
    """Run the relviz CLI in-process: returns (exit code, stdout, stderr)."""

    def run(*argv):
        code = main([str(a) for a in argv])
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run
