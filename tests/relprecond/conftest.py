"""Shared fixtures of the relprecond tests: the small trained encoder and a small unstacking task."""

import pytest

from relprecond.make import TaskDatasetConfig, make_task
from relprecond.tasks import GenerationConfig, Pool
from relprecond.tasks.showcase import relations_decide_specs, write_specs


@pytest.fixture(scope="session")
def encoder(small_encoder):
    """The small trained encoder of ``tests/conftest.py`` (its checkpoint)."""
    return small_encoder / "run" / "checkpoint.pt"


@pytest.fixture(scope="session")
def unstack_file(built_once):
    """48 scenes of two or three blocks where the relation decides the label: a tower loses its base or
    its top, a block beside another goes; sizes and offsets vary. Parts: 32 train (count 3), 16 test (3)."""

    def build(folder):
        specs = write_specs(folder / "specs.jsonl", relations_decide_specs(48, train=32))
        config = TaskDatasetConfig("unstack", (Pool(3, "standard", "test", 1),), GenerationConfig(), batch_size=48)
        make_task(folder / "unstack.mcap", config, workers=1, specs=specs)

    return built_once("relprecond-unstack", build) / "unstack.mcap"
