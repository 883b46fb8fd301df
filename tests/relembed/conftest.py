"""Small relsim datasets shared by the relembed tests (simulated once a run, for every xdist worker)."""

import pytest

from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
from relsim.record import record


def _record_near(path, *, scenes, seed, release):
    """``scenes`` pair scenes of 18 fixed actions (and a release if ``release``), the paper's near placement
    (contact-rich; no flat objects or turned anchors: the learning thresholds were measured there), short
    episodes."""
    config = RecordConfig(
        scenes=scenes,
        seed=seed,
        worlds=scenes,
        scene=SceneConfig(placement="near", thin_fraction=0.0, turned_fraction=0.0),
        actions=ActionConfig(adaptive=False, release=release),
        physics=PhysicsConfig(move_time=0.3, hold_time=0.2),
    )
    record(path, config, workers=1)
    return path


@pytest.fixture(scope="session")
def pairs(built_once):
    """240 scenes, 18 fixed actions each, near placement (contact-rich), short episodes."""
    build = lambda folder: _record_near(folder / "pairs.mcap", scenes=240, seed=5, release=False)  # noqa: E731
    return built_once("relembed-pairs", build) / "pairs.mcap"


@pytest.fixture(scope="session")
def few_pairs(built_once):
    """60 scenes as :func:`pairs` with a release each: for the tests of a run's mechanics (resume, checkpoints,
    the command line), which need two batches an epoch, not a dataset to learn from."""
    build = lambda folder: _record_near(folder / "pairs.mcap", scenes=60, seed=6, release=True)  # noqa: E731
    return built_once("relembed-few-pairs", build) / "pairs.mcap"
