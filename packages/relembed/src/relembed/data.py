"""relsim datasets (one or many MCAP shards) as training data for the relation encoder.

The scenes are decoded once into compact arrays (shapes, poses, per-action inputs and targets, about
1 kB a scene); the pair grids are built per batch on the training device with relvox's batched
voxelizer, which is far cheaper than storing grids. The split into train and validation is by scene
and fixed by the seed.

POSITION RATIO. The paper defines dp_r = observed / desired with "desired = 1 for normal actions" and
the centre distance in voxels for adaptive ones, and calls two scenes similar when |dp_r| differs by
< 0.2 for all actions and different when > 0.21. Read literally, the fixed-action ratio is a raw
displacement, and with its 5-20 cm magnitudes no threshold of 0.2 separates anything (in voxels no two
scenes are ever similar; in metres none are ever different). The thresholds only make sense for a
dimensionless ratio, so here desired = the commanded magnitude: dp_r is the fraction of the commanded
motion achieved (1 free, 0 blocked), for fixed and adaptive actions alike. Voxel displacement targets
are relsim's (the 1 cm pair grid's voxels).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from relembed.losses import EffectTargets
from relsim.dataset import DatasetReader
from relsim.schema import decode_scene
from relvox import Grid, SceneObject
from relvox.batch import pair_grids_batch

#: Unit of the action displacement fed to the effect head [m]: 10 cm, so that inputs are of order one.
ACTION_SCALE = 0.1
#: Stream id of the split's generator under the run's seed (the batch order uses (seed, epoch)).
_SPLIT_STREAM = 1


@dataclass
class SceneTable:
    """Decoded scenes: objects, and (N, A, ...) arrays of actions and effect targets."""

    anchors: list[SceneObject]
    referrants: list[SceneObject]
    actions: np.ndarray  # (N, A, 5) displacement [m] and one-hot fixed/adaptive
    kinds: np.ndarray  # (N, A) 0 fixed, 1 adaptive
    magnitudes: np.ndarray  # (N, A) [m]
    position_ratio: np.ndarray  # (N, A, 3)
    rotation: np.ndarray  # (N, A, 3) [rad]
    voxel_displacement: np.ndarray  # (N, A, 3)
    contact_mean: np.ndarray  # (N, A, 3) [m]
    contact: np.ndarray  # (N, A) bool
    sources: list[tuple[str, int]]  # (shard, scene index) per row

    def __len__(self) -> int:
        return len(self.anchors)

    def subset(self, rows: np.ndarray) -> SceneTable:
        pick = [int(r) for r in rows]
        return SceneTable(
            [self.anchors[r] for r in pick],
            [self.referrants[r] for r in pick],
            self.actions[rows],
            self.kinds[rows],
            self.magnitudes[rows],
            self.position_ratio[rows],
            self.rotation[rows],
            self.voxel_displacement[rows],
            self.contact_mean[rows],
            self.contact[rows],
            [self.sources[r] for r in pick],
        )


def data_fingerprint(paths: Sequence[Path]) -> str:
    """A digest of the shards (name, size, scene count, record config) that a checkpoint remembers."""
    digest = hashlib.sha256()
    for path in paths:
        with DatasetReader(path) as reader:
            digest.update(
                json.dumps([Path(path).name, Path(path).stat().st_size, len(reader), reader.config], sort_keys=True).encode()
            )
    return digest.hexdigest()[:16]


def load_scenes(paths: Sequence[Path], *, progress: bool = False) -> SceneTable:
    """Decode every scene of the shards; all scenes must have the same number of actions."""
    if not paths:
        raise ValueError("no data: pass at least one relsim dataset")
    rows: dict[str, list] = {
        k: []
        for k in (
            "anchors",
            "referrants",
            "actions",
            "kinds",
            "magnitudes",
            "ratio",
            "rotation",
            "voxels",
            "mean",
            "contact",
            "sources",
        )
    }
    readers = [DatasetReader(Path(p)) for p in paths]
    total = sum(len(r) for r in readers)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="scene", desc="decoding scenes")
    counts = set()
    try:
        for path, reader in zip(paths, readers, strict=True):
            for index, data in reader.iter_raw():
                scene, effects = decode_scene(data)
                counts.add(len(effects))
                if len(counts) > 1:
                    raise ValueError(
                        f"{path}: scenes have different action counts {sorted(counts)}; use datasets of one action set"
                    )
                kinds = np.array([0 if a.kind == "fixed" else 1 for a in scene.actions])
                # dp_r = observed / desired, desired = the commanded magnitude (the centre distance for
                # adaptive actions); see POSITION RATIO in the module docstring.
                desired = np.array([a.magnitude for a in scene.actions])[:, None]
                observed = np.array([e.delta_position for e in effects])
                rows["anchors"].append(scene.anchor)
                rows["referrants"].append(scene.referrant)
                rows["actions"].append(
                    np.array([np.concatenate([a.displacement / ACTION_SCALE, a.one_hot]) for a in scene.actions])
                )
                rows["kinds"].append(kinds)
                rows["magnitudes"].append(np.array([a.magnitude for a in scene.actions]))
                rows["ratio"].append(observed / desired)
                rows["rotation"].append(np.array([e.delta_rotation for e in effects]))
                rows["voxels"].append(np.array([e.voxel_displacement for e in effects], dtype=np.float64))
                rows["mean"].append(np.array([e.contact_mean for e in effects]))
                rows["contact"].append(np.array([e.contact for e in effects]))
                rows["sources"].append((str(path), index))
                if bar is not None:
                    bar.update()
    finally:
        for reader in readers:
            reader.close()
        if bar is not None:
            bar.close()
    if not rows["anchors"]:
        raise ValueError("the datasets hold no scenes")
    f32 = np.float32
    return SceneTable(
        rows["anchors"],
        rows["referrants"],
        np.array(rows["actions"], f32),
        np.array(rows["kinds"]),
        np.array(rows["magnitudes"], f32),
        np.array(rows["ratio"], f32),
        np.array(rows["rotation"], f32),
        np.array(rows["voxels"], f32),
        np.array(rows["mean"], f32),
        np.array(rows["contact"]),
        rows["sources"],
    )


def split_rows(count: int, *, validation_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train rows, validation rows): a fixed random split by scene (at least one scene in each when possible)."""
    if not 0.0 <= validation_fraction < 1.0:
        raise ValueError(f"validation_fraction must be in [0, 1), got {validation_fraction}")
    order = np.random.default_rng(np.random.SeedSequence([seed, _SPLIT_STREAM])).permutation(count)
    held = round(validation_fraction * count)
    if validation_fraction > 0 and count >= 2:
        held = min(max(held, 1), count - 1)
    return np.sort(order[held:]), np.sort(order[:held])


@dataclass
class Batch:
    """One batch on the training device."""

    grids: torch.Tensor  # (B, 3, L, W, H) float
    actions: torch.Tensor  # (B, A, 5)
    targets: EffectTargets


def make_batch(
    table: SceneTable,
    rows: np.ndarray,
    grid: Grid,
    *,
    device: str,
    channels_last: bool = False,
    samples: int = 1,
    fill_threshold: float = 0.5,
) -> Batch:
    """Pair grids (voxelized on ``device``, float32 coordinates on GPUs) and targets of the scenes ``rows``."""
    pairs = [(table.anchors[r], table.referrants[r]) for r in rows]
    dtype = torch.float32 if device != "cpu" else None
    grids = pair_grids_batch(pairs, grid=grid, device=device, dtype=dtype, samples=samples, fill_threshold=fill_threshold).float()
    if channels_last:
        grids = grids.contiguous(memory_format=torch.channels_last_3d)

    def tensor(array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array[rows], device=device)

    targets = EffectTargets(
        position_ratio=tensor(table.position_ratio),
        rotation=tensor(table.rotation),
        voxel_displacement=tensor(table.voxel_displacement),
        contact_mean=tensor(table.contact_mean),
        contact=tensor(table.contact),
        kinds=tensor(table.kinds),
        magnitudes=tensor(table.magnitudes),
    )
    return Batch(grids, tensor(table.actions), targets)
