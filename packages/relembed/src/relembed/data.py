"""relsim datasets (one or many MCAP shards) as training data for the relation encoder.

The scenes are decoded once into compact arrays (about 1 kB a scene); the pair grids are built per batch on
the training device by relvox's batched voxelizer. The split into train and validation is by scene, fixed by
the seed. Targets, world-aligned like the pair grid: voxel displacement and contact mean in 1 cm voxels, turn in rad;
the position ratio dp_r (observed / commanded displacement, dimensionless) or the paper's literal reading as
an ablation (docs/design/encoder.md says why). The actions are the pushes; a release action's outcome is
the scene's ``support`` label, apart, for the support triplet loss only.
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import hashlib
import itertools
import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from relembed.augment import AugmentConfig, augment_grids
from relembed.losses import EffectTargets
from relembed.models import ACTION_SCALE, TARGET_VOXEL
from relsim.actions import Action
from relsim.datasets.manifest import dataset_files
from relsim.datasets.reader import DatasetReader
from relsim.datasets.shards import open_dataset
from relsim.distributed import cores_per_rank, torchrun_launch
from relsim.physics import RELEASE_OUTCOMES
from relsim.placement import separation
from relsim.schema import decode_scene
from relvox import Grid, SceneObject
from relvox.batch import pair_grids_batch

#: The readings of the paper's position ratio (see POSITION RATIO above).
POSITION_RATIOS = ("commanded", "literal")
#: Stream id of the split's generator under the run's seed (the batch order uses (seed, epoch)).
_SPLIT_STREAM = 1


@dataclass
class SceneTable:
    """Decoded scenes: objects, and (N, A, ...) arrays of actions and effect targets."""

    anchors: list[SceneObject]
    referrants: list[SceneObject]
    actions: np.ndarray  # (N, A, 5) world-aligned displacement [ACTION_SCALE m] and one-hot fixed/adaptive, of the A pushes
    kinds: np.ndarray  # (N, A) 0 fixed, 1 adaptive
    magnitudes: np.ndarray  # (N, A) commanded magnitudes [m]
    delta_position: np.ndarray  # (N, A, 3) observed change of the referrant centre, world frame [m]
    rotation: np.ndarray  # (N, A, 3) rotation vector of the referrant's turn, world-aligned [rad]
    voxel_displacement: np.ndarray  # (N, A, 3) [voxels of TARGET_VOXEL]
    contact_mean: np.ndarray  # (N, A, 3) from the anchor's centre, world-aligned [voxels of TARGET_VOXEL], zeros without contact
    contact: np.ndarray  # (N, A) bool
    centre_distance: np.ndarray  # (N,) distance between the object centres [m]
    surface_gap: np.ndarray  # (N,) distance between the object surfaces [m]
    support: np.ndarray  # (N,) int release outcome (index into RELEASE_OUTCOMES), -1 for a scene without a release
    sources: list[tuple[str, int]]  # (shard, scene index) per row

    def __len__(self) -> int:
        return len(self.anchors)

    def subset(self, rows: np.ndarray) -> SceneTable:
        pick = [int(r) for r in rows]
        arrays = {
            f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), np.ndarray)
        }
        return SceneTable(
            anchors=[self.anchors[r] for r in pick],
            referrants=[self.referrants[r] for r in pick],
            sources=[self.sources[r] for r in pick],
            **arrays,
        )

    def position_ratio(self, reading: str = "commanded") -> np.ndarray:
        """(N, A, 3) dp_r = observed / desired change (see POSITION RATIO in this module's docstring)."""
        if reading not in POSITION_RATIOS:
            raise ValueError(f"position_ratio must be one of {', '.join(POSITION_RATIOS)}, got {reading!r}")
        desired = self.magnitudes if reading == "commanded" else np.where(self.kinds == 1, self.magnitudes, 1.0)
        return (self.delta_position / desired[..., None]).astype(np.float32)

    @property
    def commanded_voxels(self) -> np.ndarray:
        """(N, A, 3) commanded displacements in voxels of TARGET_VOXEL (what free motion would give)."""
        return self.actions[..., :3] * (ACTION_SCALE / TARGET_VOXEL)


def data_fingerprint(paths: Sequence[Path], *, legacy: bool = False) -> str:
    """A digest of the shards that a checkpoint remembers: SHA-256 of each shard's bytes, in order, so
    that a renamed or moved copy is the same data and any changed byte is other data.

    ``legacy``: the digest checkpoints stored before (shard names, sizes, scene counts and configs), so
    that their runs still resume."""
    digest = hashlib.sha256()
    # A sharded dataset (a manifest or a folder) is the bytes of its shards.
    for path in [file for given in paths for file in (dataset_files(Path(given)) if not legacy else [Path(given)])]:
        if legacy:
            with open_dataset(path) as reader:
                described = [Path(path).name, Path(path).stat().st_size, len(reader), reader.config]
                digest.update(json.dumps(described, sort_keys=True).encode())
            continue
        try:
            with open(path, "rb") as file:
                digest.update(hashlib.file_digest(file, "sha256").digest())
        except OSError as error:
            raise ValueError(f"cannot read {path}: {error.strerror}") from None
    return digest.hexdigest()[:16]


#: Scenes one worker process decodes per task (about 2 s of work on a laptop core).
LOAD_CHUNK = 1024
#: Tasks a dataset must have for a pool: a pool's start-up (each spawned worker imports torch) took about
#: 3 s on 2 cores, as long as decoding some 3,000 scenes there, so smaller datasets decode in-process.
LOAD_POOL_MIN_TASKS = 4
#: The per-scene values :func:`_scene_row` gives, in its order (what SceneTable fields they become).
_ROW_FIELDS = (
    "anchors",
    "referrants",
    "actions",
    "kinds",
    "magnitudes",
    "delta",
    "rotation",
    "voxels",
    "mean",
    "contact",
    "distance",
    "gap",
    "support",
)


def default_load_workers() -> int:
    """Worker processes for :func:`load_scenes`: this host's cores, shared among the ranks of a torchrun launch."""
    return cores_per_rank(torchrun_launch())


def load_scenes(paths: Sequence[Path], *, progress: bool = False, workers: int = 1) -> SceneTable:
    """Decode every scene of the shards; all scenes must have the same number of pushes (a release, where a
    scene has one, is its ``support`` label).

    The records are read (and their CRCs checked) here. Decoding them, the slow part (about 2 ms a scene),
    runs in ``workers`` spawned processes when there are more than one and the dataset has at least
    :data:`LOAD_POOL_MIN_TASKS` tasks of :data:`LOAD_CHUNK` scenes (the commands pass :func:`default_load_workers`; a script that
    does must guard its top level with ``if __name__ == "__main__":``, as spawned processes import it).
    The table is the same with any number of workers."""
    if not paths:
        raise ValueError("no data: pass at least one relsim dataset")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    rows: dict[str, list] = {k: [] for k in (*_ROW_FIELDS, "sources")}
    readers = [open_dataset(Path(p)) for p in paths]
    total = sum(len(r) for r in readers)
    workers = min(workers, total // LOAD_CHUNK) if total >= LOAD_POOL_MIN_TASKS * LOAD_CHUNK else 1
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="scene", desc="decoding scenes")
    counts = set()
    try:
        for path, indices, decoded in _decoded_chunks(paths, readers, workers):
            for index, row in zip(indices, decoded, strict=True):
                counts.add(len(row[2]))
                if len(counts) > 1:
                    raise ValueError(
                        f"{path}: scenes have different push counts {sorted(counts)}; use datasets of one action set"
                    )
                for name, value in zip(_ROW_FIELDS, row, strict=True):
                    rows[name].append(value)
                rows["sources"].append((str(path), index))
            if bar is not None:
                bar.update(len(indices))
    finally:
        for reader in readers:
            reader.close()
        if bar is not None:
            bar.close()
    if not rows["anchors"]:
        raise ValueError("the datasets hold no scenes")
    f32 = np.float32
    return SceneTable(
        anchors=rows["anchors"],
        referrants=rows["referrants"],
        actions=np.array(rows["actions"], f32),
        kinds=np.array(rows["kinds"]),
        magnitudes=np.array(rows["magnitudes"], f32),
        delta_position=np.array(rows["delta"], f32),
        rotation=np.array(rows["rotation"], f32),
        voxel_displacement=np.array(rows["voxels"], f32),
        contact_mean=np.array(rows["mean"], f32),
        contact=np.array(rows["contact"]),
        centre_distance=np.array(rows["distance"], f32),
        surface_gap=np.array(rows["gap"], f32),
        support=np.array(rows["support"], dtype=np.int64),
        sources=rows["sources"],
    )


def _decoded_chunks(
    paths: Sequence[Path], readers: Sequence[DatasetReader], workers: int
) -> Iterator[tuple[Path, list[int], list[tuple]]]:
    """(path, scene indices, their :func:`_scene_row`) for every chunk of every shard, in order; decoded in a
    pool of ``workers`` processes (a few chunks ahead, so that memory stays flat) when ``workers`` > 1."""
    chunks = _chunked(paths, readers)
    if workers <= 1:
        for path, indices, records in chunks:
            yield path, indices, _scene_rows(records)
        return
    from relsim.workers import host_pool

    with host_pool(workers) as pool:
        running: collections.deque[tuple[Path, list[int], concurrent.futures.Future]] = collections.deque()
        for path, indices, records in chunks:
            running.append((path, indices, pool.submit(_scene_rows, records)))
            if len(running) >= 2 * workers:
                path, indices, future = running.popleft()
                yield path, indices, future.result()
        while running:
            path, indices, future = running.popleft()
            yield path, indices, future.result()


def _chunked(paths: Sequence[Path], readers: Sequence[DatasetReader]) -> Iterator[tuple[Path, list[int], list[bytes]]]:
    """Every shard's records in chunks of :data:`LOAD_CHUNK`: (path, scene indices, encoded scenes)."""
    for path, reader in zip(paths, readers, strict=True):
        records = reader.iter_raw()
        while chunk := list(itertools.islice(records, LOAD_CHUNK)):
            yield path, [index for index, _ in chunk], [data for _, data in chunk]


def _scene_rows(records: list[bytes]) -> list[tuple]:
    """:func:`_scene_row` of each encoded scene (the work of one task of the pool)."""
    return [_scene_row(data) for data in records]


def _scene_row(data: bytes) -> tuple:
    """One encoded scene's values for the table, in the order of :data:`_ROW_FIELDS`: the pushes' actions and
    effects, and the release's outcome (-1 without one). Every vector is world-aligned (the pair grid's axes), so
    that action i and its effects mean the same in every scene whatever the anchor's turn: the recorded
    anchor-frame vectors are turned by the anchor's rotation."""
    scene, all_effects = decode_scene(data)
    pushes = [(a, e) for a, e in zip(scene.actions, all_effects, strict=True) if not a.is_release]
    actions, effects = [a for a, _ in pushes], [e for _, e in pushes]
    outcomes = {e.outcome for a, e in zip(scene.actions, all_effects, strict=True) if a.is_release}
    if len(outcomes) > 1 or not outcomes <= set(RELEASE_OUTCOMES):
        raise ValueError(
            f"scene {scene.index}: its releases' outcomes {sorted(outcomes)} are not one of {list(RELEASE_OUTCOMES)}"
        )
    rotation = scene.anchor.pose.rotation
    return (
        scene.anchor,
        scene.referrant,
        np.array([np.concatenate([a.displacement / ACTION_SCALE, a.one_hot]) for a in _world_aligned(actions, rotation)]),
        np.array([0 if a.kind == "fixed" else 1 for a in actions]),
        np.array([a.magnitude for a in actions]),
        np.array([e.delta_position_world for e in effects]),
        _turned(rotation, np.array([e.delta_rotation for e in effects])),
        np.array([e.voxel_displacement for e in effects], dtype=np.float64),
        _turned(rotation, np.array([e.contact_mean for e in effects])) / TARGET_VOXEL,
        np.array([e.contact for e in effects]),
        scene.centre_distance,
        _surface_gap(scene.anchor, scene.referrant),
        RELEASE_OUTCOMES.index(outcomes.pop()) if outcomes else -1,
    )


def _turned(rotation: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """(A, 3) anchor-frame ``vectors`` in world-aligned axes (R_a v); unchanged, bit for bit, for an unturned anchor."""
    return vectors if np.array_equal(rotation, np.eye(3)) else vectors @ rotation.T


def _world_aligned(actions: Sequence[Action], rotation: np.ndarray) -> Sequence[Action]:
    """The actions with world-aligned directions (R_a d)."""
    if np.array_equal(rotation, np.eye(3)):
        return actions
    return [Action(a.kind, rotation @ a.direction, a.magnitude) for a in actions]


def _surface_gap(anchor: SceneObject, referrant: SceneObject) -> float:
    """The exact gap between upright primitives [m], NaN for others (tilted ones from --scenes-from)."""
    try:
        return separation(anchor, referrant)
    except ValueError:
        return float("nan")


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
    position_ratio: str = "commanded",
    sensor_errors: tuple[AugmentConfig, torch.Generator, int] | None = None,
) -> Batch:
    """Pair grids (voxelized on ``device``, float32 coordinates on GPUs) and targets of the scenes ``rows``.

    ``sensor_errors``: (config, generator, index of ``rows[0]`` in its global batch) of
    :func:`relembed.augment.augment_grids`, for training batches; None (default) gives the exact grids."""
    pairs = [(table.anchors[r], table.referrants[r]) for r in rows]
    dtype = torch.float32 if device != "cpu" else None
    grids = pair_grids_batch(pairs, grid=grid, device=device, dtype=dtype, samples=samples, fill_threshold=fill_threshold).float()
    if sensor_errors is not None:
        config, generator, first_scene = sensor_errors
        grids = augment_grids(grids, config=config, generator=generator, first_scene=first_scene)
    if channels_last:
        grids = grids.contiguous(memory_format=torch.channels_last_3d)
    actions = torch.as_tensor(table.actions[rows], device=device)
    return Batch(grids, actions, batch_targets(table, rows, device=device, position_ratio=position_ratio))


def batch_targets(table: SceneTable, rows: np.ndarray, *, device: str, position_ratio: str = "commanded") -> EffectTargets:
    """The effect targets of the scenes ``rows`` on ``device`` (cheap: no voxelization)."""

    def tensor(array: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(array[rows], device=device)

    return EffectTargets(
        position_ratio=tensor(table.position_ratio(position_ratio)),
        rotation=tensor(table.rotation),
        voxel_displacement=tensor(table.voxel_displacement),
        contact_mean=tensor(table.contact_mean),
        contact=tensor(table.contact),
        kinds=tensor(table.kinds),
        magnitudes=tensor(table.magnitudes),
        support=tensor(table.support),
    )
