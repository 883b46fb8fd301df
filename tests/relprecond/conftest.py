"""Shared fixtures of the relprecond tests: a small trained encoder and a small unstacking task."""

import dataclasses

import pytest

from relembed.config import PRESETS
from relembed.train import train
from relprecond.make import TaskDatasetConfig, make_task
from relprecond.tasks import GenerationConfig, Pool
from relprecond.tasks.showcase import relations_decide_specs, write_specs
from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
from relsim.record import record


@pytest.fixture(scope="session")
def encoder(built_once):
    """A small encoder (the authors' small model at 40^3) trained for 4 epochs on 400 contact-rich pair scenes
    (the smallest training whose relations decide the unstacking scenes below: CONTRIBUTING.md)."""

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

    return built_once("relprecond-encoder", build) / "run" / "checkpoint.pt"


@pytest.fixture(scope="session")
def unstack_file(built_once):
    """48 scenes of two or three blocks where the relation decides the label: a tower loses its base or
    its top, a block beside another goes; sizes and offsets vary. Parts: 32 train (count 3), 16 test (3)."""

    def build(folder):
        specs = write_specs(folder / "specs.jsonl", relations_decide_specs(48, train=32))
        config = TaskDatasetConfig("unstack", (Pool(3, "standard", "test", 1),), GenerationConfig(), batch_size=48)
        make_task(folder / "unstack.mcap", config, workers=1, specs=specs)

    return built_once("relprecond-unstack", build) / "unstack.mcap"
