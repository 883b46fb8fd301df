"""Shared data of the reliability suite: a small pair dataset of synthetic scenes (no physics), written
batch by batch as ``relsim record`` writes, and the means to write it again or resume it."""

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from relsim import ActionConfig, RecordConfig, SceneConfig, sample_scene
from relsim.batches import write_batches
from relsim.datasets.format import PAIR_FORMAT, DatasetRecoveredWarning
from relsim.datasets.reader import DatasetReader
from relsim.physics import Effect
from relsim.record import record_metadata
from relsim.schema import encode_scene

#: 12 scenes in batches of 3: four synced chunks, small enough to damage every part of it.
CONFIG = RecordConfig(scenes=12, seed=4, worlds=3, actions=ActionConfig(adaptive=False))


def synthetic_effect(rng: np.random.Generator) -> Effect:
    contacts = int(rng.integers(0, 3))
    return Effect(
        delta_position_world=rng.normal(size=3),
        delta_position=rng.normal(size=3),
        delta_rotation=rng.normal(size=3) * 0.01,
        voxel_displacement=rng.integers(-20, 20, 3).astype(np.int32),
        contact=contacts > 0,
        contact_points=rng.normal(size=(contacts, 3)),
        contact_normals=rng.normal(size=(contacts, 3)),
        contact_mean=rng.normal(size=3),
        contact_covariance=np.eye(3) * rng.random(),
        contact_samples=contacts * 2,
        peak_penetration=float(rng.random() * 1e-3),
        trajectory=np.zeros((0, 7)),
    )


@dataclass(frozen=True)
class Reference:
    """The dataset: its encoded scenes, metadata and batches, and its bytes as written."""

    encoded: dict[int, bytes]
    metadata: dict[str, str]
    batches: list[range]
    data: bytes

    def compute(self, todo):
        for batch in todo:
            yield [(i, self.encoded[i]) for i in batch], {"actions": 18 * len(batch)}

    def write(self, path: Path, **options):
        """``write_batches`` of this dataset to ``path`` (options: resume, force)."""
        return write_batches(
            path, format=PAIR_FORMAT, metadata=self.metadata, batches=self.batches, compute=self.compute, **options
        )


@pytest.fixture(scope="session")
def reference(tmp_path_factory) -> Reference:
    rng = np.random.default_rng(0)
    encoded = {}
    for index in range(CONFIG.scenes):
        scene = sample_scene(index, seed=CONFIG.seed, scene=SceneConfig(), actions=CONFIG.actions)
        encoded[index] = encode_scene(scene, [synthetic_effect(rng) for _ in scene.actions])
    metadata = record_metadata(CONFIG, scenes_from=None, device="cpu")
    path = tmp_path_factory.mktemp("reference") / "pairs.mcap"
    partial = Reference(encoded, metadata, CONFIG.batches(), b"")
    partial.write(path)
    return Reference(encoded, metadata, CONFIG.batches(), path.read_bytes())


def read_quietly(path: Path) -> DatasetReader:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetRecoveredWarning)
        return DatasetReader(path)


@pytest.fixture
def quiet_reader():
    """A DatasetReader constructor that does not turn the damage warning into an error."""
    return read_quietly
