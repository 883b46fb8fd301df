"""A small relsim dataset shared by the relembed tests (simulated once per test session and worker)."""

import pytest

from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
from relsim.record import record


@pytest.fixture(scope="session")
def pairs(tmp_path_factory):
    """240 scenes, 18 fixed actions each, near placement (contact-rich), short episodes."""
    path = tmp_path_factory.mktemp("relembed") / "pairs.mcap"
    config = RecordConfig(
        scenes=240,
        seed=5,
        worlds=240,
        scene=SceneConfig(placement="near"),
        actions=ActionConfig(adaptive=False),
        physics=PhysicsConfig(move_time=0.3, hold_time=0.2),
    )
    record(path, config, workers=1)
    return path


@pytest.fixture(scope="session")
def few_pairs(tmp_path_factory):
    """60 scenes as :func:`pairs`: for the tests of a run's mechanics (resume, checkpoints, the command line),
    which need two batches an epoch, not a dataset to learn from."""
    path = tmp_path_factory.mktemp("relembed-few") / "pairs.mcap"
    config = RecordConfig(
        scenes=60,
        seed=6,
        worlds=60,
        scene=SceneConfig(placement="near"),
        actions=ActionConfig(adaptive=False),
        physics=PhysicsConfig(move_time=0.3, hold_time=0.2),
    )
    record(path, config, workers=1)
    return path
