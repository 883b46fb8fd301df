"""Shared fixtures of the relprecond tests: a small trained encoder and a small unstacking task."""

import dataclasses
import json

import numpy as np
import pytest

from relembed.train import PRESETS, train
from relprecond.make import TaskDatasetConfig, make_task
from relprecond.tasks import GenerationConfig, Pool
from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
from relsim.record import record


@pytest.fixture(scope="session")
def encoder(tmp_path_factory):
    """A small encoder (the authors' small model at 40^3) trained briefly on 400 contact-rich pair scenes
    (measured: the sparse GNN on it separates the unstacking scenes below perfectly; with 200 scenes of
    fixed actions only and 5 epochs it did not)."""
    folder = tmp_path_factory.mktemp("encoder")
    pairs = folder / "pairs.mcap"
    config = RecordConfig(
        scenes=400,
        seed=11,
        worlds=400,
        scene=SceneConfig(placement="near"),
        actions=ActionConfig(),
        physics=PhysicsConfig(move_time=0.3, hold_time=0.2),
    )
    record(pairs, config, workers=1)
    settings = dataclasses.replace(PRESETS["cpu-small"], grid=40, batch_size=24, epochs=6, validation_fraction=0.1)
    train([pairs], folder / "run", settings, progress=False)
    return folder / "run" / "checkpoint.pt"


def _block(size, position):
    return {"shape": {"kind": "cuboid", "size": list(size)}, "position": list(position)}


@pytest.fixture(scope="session")
def unstack_file(tmp_path_factory):
    """48 scenes of two or three blocks where the relation decides the label: a tower loses its base or
    its top, a block beside another goes; sizes and offsets vary. Parts: 32 train (count 3), 16 test (4)."""
    rng = np.random.default_rng(0)
    lines = []
    for number in range(48):
        h, length = rng.uniform(0.03, 0.045), rng.uniform(0.07, 0.1)
        base = _block((length, 0.05, h), (0.0, 0.0, h / 2))
        top = _block((rng.uniform(0.05, 0.08), 0.05, h), (rng.uniform(-0.015, 0.015), 0.0, 1.5 * h))
        beside = _block((0.05, 0.05, h), (rng.uniform(0.15, 0.25), rng.uniform(-0.1, 0.1), h / 2))
        kind = number % 3
        remove = 0 if kind == 0 else 1 if kind == 1 else 2  # base (falls), top (stays), beside (stays)
        part = "train" if number < 32 else "test"
        lines.append(json.dumps({"objects": [base, top, beside], "remove": remove, "part": part}))
    specs = tmp_path_factory.mktemp("unstack") / "specs.jsonl"
    specs.write_text("\n".join(lines) + "\n")
    path = specs.with_name("unstack.mcap")
    config = TaskDatasetConfig("unstack", (Pool(3, "standard", "test", 1),), GenerationConfig(), batch_size=48)
    make_task(path, config, workers=1, specs=specs)
    return path
