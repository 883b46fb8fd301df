"""What the precondition models read of a scene, computed from a task file once and on demand.

Per scene, any of :data:`INPUTS` over the N objects the sensor saw: ``relations`` (N, N, D) embeddings (cached
beside the task file), ``coverage`` (N, N), ``discrete`` (N, N, 26), ``centroids`` (N, 3) [m], ``boxes`` (N, 9)
[m], ``distances`` (N, N) [m], ``grid`` (C, L, W, H) and ``scene``; every scene also carries ``node_labels``
(N, L), the objects' one-hot task labels. docs/design/preconditions.md defines each.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from relprecond.schema import TaskScene
from relsim.files import replace_when_complete
from relvox import (
    centroid_box_features,
    discrete_relation,
    occupied_indices,
    pair_grid,
    pair_grids_from_masks,
    scene_channels,
)

if TYPE_CHECKING:
    import torch

INPUTS = ("relations", "coverage", "discrete", "centroids", "boxes", "distances", "grid", "scene")
#: The inputs computed by the relation encoder: a model consuming any of them needs one.
ENCODER_INPUTS = frozenset({"relations", "coverage"})


@dataclass
class SceneInputs:
    """A model's view of one scene (the fields it did not ask for are None).

    Attributes:
        index: the scene's index in its task file.
        label: the ground-truth precondition (for training and metrics; models must not read it).
        visible: (N,) indices into the scene's objects of the objects the sensor saw.
        node_labels: (N, L) float32 one-hot task labels.
    """

    index: int
    label: bool
    visible: np.ndarray
    node_labels: np.ndarray
    relations: np.ndarray | None = None
    coverage: np.ndarray | None = None
    discrete: np.ndarray | None = None
    centroids: np.ndarray | None = None
    boxes: np.ndarray | None = None
    distances: np.ndarray | None = None
    grid: np.ndarray | None = None
    scene: TaskScene | None = None

    @property
    def objects(self) -> int:
        return len(self.visible)


@dataclass(frozen=True)
class Encoder:
    """A frozen relation encoder: a relembed run loaded from ``path`` (digest: its bytes' SHA-256)."""

    path: Path
    digest: str
    run: Any

    @classmethod
    def load(cls, path: Path, *, device: str = "cpu") -> Encoder:
        from relembed.checkpoint import load_checkpoint

        path = Path(path)
        run = load_checkpoint(path, device=device)
        return cls(path, file_digest(path), run)

    @property
    def embedding_size(self) -> int:
        return int(self.run.encoder.head[-1].out_features)


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes (hex)."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def mask_distances(masks: Sequence[np.ndarray], voxel_size: float) -> np.ndarray:
    """(N, N) smallest distance between the occupied voxel centres of every two masks [m]."""
    from sklearn.neighbors import KDTree

    points = [occupied_indices(m).astype(np.float64) * voxel_size for m in masks]
    trees = [KDTree(p) for p in points]
    count = len(masks)
    distances = np.zeros((count, count))
    for i in range(count):
        for j in range(i + 1, count):
            smaller, larger = (i, j) if len(points[i]) <= len(points[j]) else (j, i)
            distances[i, j] = distances[j, i] = float(trees[larger].query(points[smaller], k=1)[0].min())
    return distances


def _pool(grid: np.ndarray, factor: int) -> np.ndarray:
    """Max-pool the last three axes of (C, L, W, H) by ``factor`` (padding with zeros)."""
    if factor == 1:
        return grid
    channels, *shape = grid.shape
    padded = [(0, 0)] + [(0, (-n) % factor) for n in shape]
    grid = np.pad(grid, padded)
    length, width, height = (n // factor for n in grid.shape[1:])
    return grid.reshape(channels, length, factor, width, factor, height, factor).max(axis=(2, 4, 6))


@dataclass(frozen=True)
class SensedScene:
    """What the inputs of one scene are computed from: the objects as the sensor saw them.

    Attributes:
        index: the scene's index (in its task file, or the caller's).
        masks: (N, L, W, H) bool sensed masks of the objects, in the workspace ``grid``.
        labels: (N,) the objects' task labels (None for unlabelled objects).
        grid: the workspace grid of the masks.
        label: the ground-truth precondition, where known (False otherwise; models never read it).
        task_scene: the task file's scene, where the scene comes from one (its stored scene grid, its exact
            objects for the "exact" relations, the "scene" input); None for the caller's own masks.
    """

    index: int
    masks: np.ndarray
    labels: tuple[str | None, ...]
    grid: Any
    label: bool = False
    task_scene: TaskScene | None = None

    @classmethod
    def of(cls, scene: TaskScene | SensedScene) -> SensedScene:
        if isinstance(scene, SensedScene):
            return scene
        return cls(scene.index, scene.masks, tuple(o.label for o in scene.objects), scene.grid, scene.label, scene)


def scene_grid_input(scene: TaskScene | SensedScene, label_names: Sequence[str], pool: int) -> np.ndarray:
    """(1 + labels, L / pool, W / pool, H / pool) float32: occupancy and the task's label channels (the
    task file's stored scene grid, or one made from the masks as ``make-task`` makes it)."""
    sensed = SensedScene.of(scene)
    if sensed.task_scene is not None:
        stored = sensed.task_scene
        channels = [stored.channels.index(name) for name in ["occupancy", *label_names]]
        grid = stored.scene_grid[channels]
    else:
        grid = scene_channels(sensed.masks, labels=sensed.labels, label_names=label_names)
    return _pool(grid.astype(np.float32), pool)


#: Where the pair grids of the relations come from: the sensed masks (what a robot has), or the exact
#: objects (an oracle: it separates the sensor's errors from the representation's).
RELATION_SOURCES = ("sensed", "exact")


def relation_cache_path(task_file: Path, encoder: Encoder, source: str = "sensed") -> Path:
    suffix = "" if source == "sensed" else f"-{source}"
    return Path(f"{task_file}.relations-{encoder.digest[:16]}{suffix}.npz")


def _exact_pair_grid(anchor: Any, referrant: Any, config: Any) -> tuple[np.ndarray, float]:
    """The pair grid of two exact objects on the encoder's layout (an anchor thinner than a voxel is
    supersampled, so that it shows as the sensor would show it: not at all, or as a line of voxels)."""
    options = {"grid": config.voxel_grid, "samples": config.voxel_samples, "fill_threshold": config.voxel_fill}
    try:
        return pair_grid(anchor, referrant, return_coverage=True, **options)
    except ValueError:
        return pair_grid(anchor, referrant, return_coverage=True, **{**options, "samples": 4, "fill_threshold": 1 / 64})


def _exact_pair_grids(
    objects: Sequence[Any], visible: np.ndarray, pairs: Sequence[tuple[int, int]], config: Any, *, device: str
) -> tuple[Any, np.ndarray]:
    """((P, 3, l, w, h) bool tensor, (P,) coverage) of the exact objects' ``pairs`` (indices into
    ``visible``): all at once by relvox's batched voxelizer on ``device`` (bit for bit
    :func:`_exact_pair_grid`), or pair by pair where an anchor is too thin for the grid's samples."""
    import torch

    from relvox.batch import pair_grids_batch

    chosen = [(objects[visible[a]], objects[visible[b]]) for a, b in pairs]
    options = {"grid": config.voxel_grid, "samples": config.voxel_samples, "fill_threshold": config.voxel_fill}
    try:
        return pair_grids_batch(chosen, device=device, return_coverage=True, **options)
    except ValueError:  # an object that occupies no voxel: supersampled pair by pair, as the sensor shows it
        made = [_exact_pair_grid(anchor, referrant, config) for anchor, referrant in chosen]
        return torch.as_tensor(np.stack([g for g, _ in made])), np.array([c for _, c in made])


def embed_pairs(encoder: Encoder, grids: Any, *, device: str = "cpu", batch_size: int = 64) -> torch.Tensor:
    """(P, D) float32 embeddings, on ``device``, of (P, 3, l, w, h) pair grids (a tensor, on any device); on
    a GPU in bf16 where the encoder's config trained it so."""
    import torch

    from relembed.models import embed

    on_device = not str(device).startswith("cpu")
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=on_device and bool(encoder.run.config.bf16)):
        return embed(encoder.run.encoder, grids, batch_size=batch_size, device=device).float()


#: Batches of embeddings that :func:`compute_relations` keeps on the device before reading them back at
#: once (8 MiB at 256 pairs a batch and 256 floats a pair).
_STORED_EVERY = 32


def compute_relations(
    scenes: Sequence[TaskScene | SensedScene],
    encoder: Encoder,
    *,
    device: str = "cpu",
    batch_size: int = 64,
    progress: bool = False,
    source: str = "sensed",
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{scene index: ((N, N, D) relations, (N, N) coverage)} of the visible objects of every scene, from
    the pair grids of their sensed masks or (``source`` "exact", task files' scenes only) of the exact objects."""
    if source not in RELATION_SOURCES:
        raise ValueError(f"relations must be one of {', '.join(RELATION_SOURCES)}, got {source!r}")
    import torch

    config = encoder.run.config
    layout = config.voxel_grid
    options = {"grid": layout, "samples": config.voxel_samples, "fill_threshold": config.voxel_fill}
    on_device = not str(device).startswith("cpu")
    sensed = [SensedScene.of(scene) for scene in scenes]
    visible_of = {scene.index: visible_objects(scene) for scene in sensed}
    relations = {i: np.zeros((len(v), len(v), encoder.embedding_size), dtype=np.float32) for i, v in visible_of.items()}
    coverage = {i: np.ones((len(v), len(v)), dtype=np.float32) for i, v in visible_of.items()}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sum(len(v) * (len(v) - 1) for v in visible_of.values()), unit="pair", desc="relation embeddings")
    # Grids wait here until a batch is full: batches of ``batch_size`` pairs across scenes, in order. The
    # embeddings stay on the device for _STORED_EVERY batches: reading each batch back would make the host
    # wait for the device instead of planning the next scenes' grids while it works.
    pending: list[torch.Tensor] = []
    jobs: list[tuple[int, int, int]] = []  # (scene, a, b) of every pair in order
    embedded: list[torch.Tensor] = []
    stored = 0  # the jobs whose embeddings are in ``relations``

    def store() -> None:
        nonlocal stored
        vectors = torch.cat(embedded).cpu().numpy()
        embedded.clear()
        for (index, a, b), vector in zip(jobs[stored : stored + len(vectors)], vectors, strict=True):
            relations[index][a, b] = vector
        stored += len(vectors)
        if bar is not None:
            bar.update(len(vectors))

    def embed_batches(final: bool) -> None:
        waiting = torch.cat(pending) if len(pending) > 1 else pending[0]
        pending.clear()
        while len(waiting) >= batch_size or (final and len(waiting)):
            chunk, waiting = waiting[:batch_size], waiting[batch_size:]
            embedded.append(embed_pairs(encoder, chunk, device=device, batch_size=batch_size))
            if len(embedded) >= _STORED_EVERY:
                store()
        if len(waiting):
            pending.append(waiting)

    for scene in sensed:
        if source == "exact" and scene.task_scene is None:
            raise ValueError(f"scene {scene.index}: exact relations need the exact objects of a task file's scene")
        visible = visible_of[scene.index]
        pairs = [(a, b) for a in range(len(visible)) for b in range(len(visible)) if a != b]
        if not pairs:
            continue
        if source == "exact":
            assert scene.task_scene is not None  # refused above
            grids, covered = _exact_pair_grids(scene.task_scene.objects, visible, pairs, config, device=device)
        elif on_device:  # every pair of the scene at once, on the device (bit for bit the CPU's grids)
            from relvox.mask_batch import mask_pair_grids

            grids, covered = mask_pair_grids(scene.masks[visible], scene.grid, device=device, **options)
        else:  # every pair of the scene at once (bit for bit relvox.pair_grid_from_masks)
            stacked, covered = pair_grids_from_masks(scene.masks[visible], scene.grid, **options)
            grids = torch.as_tensor(stacked)
        for (a, b), value in zip(pairs, covered, strict=True):
            coverage[scene.index][a, b] = value
        pending.append(grids)
        jobs += [(scene.index, a, b) for a, b in pairs]
        if sum(len(g) for g in pending) >= batch_size:
            embed_batches(final=False)
    if pending:
        embed_batches(final=True)
    if embedded:
        store()
    if bar is not None:
        bar.close()
    return {index: (relations[index], coverage[index]) for index in relations}


def cached_relations(
    task_file: Path,
    task_digest: str,
    scenes: Sequence[TaskScene],
    encoder: Encoder,
    *,
    device: str = "cpu",
    progress: bool = False,
    source: str = "sensed",
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """:func:`compute_relations`, read from (or written to) the cache beside the task file."""
    cache = relation_cache_path(task_file, encoder, source)
    wanted = {s.index for s in scenes}
    if cache.is_file():
        try:
            with np.load(cache, allow_pickle=False) as stored:
                if str(stored["task_digest"]) == task_digest and str(stored["encoder_digest"]) == encoder.digest:
                    found = {int(i): (stored[f"r{i}"], stored[f"c{i}"]) for i in stored["indices"]}
                    if wanted <= set(found):
                        return {i: found[i] for i in wanted}
        except (OSError, ValueError, KeyError):
            pass  # a damaged or foreign cache is recomputed
    everything = compute_relations(scenes, encoder, device=device, progress=progress, source=source)
    arrays: dict[str, Any] = {
        "task_digest": task_digest,
        "encoder_digest": encoder.digest,
        "indices": np.array(sorted(everything)),
    }
    for index, (relations, coverage) in everything.items():
        arrays[f"r{index}"], arrays[f"c{index}"] = relations, coverage
    with replace_when_complete(cache) as stream:
        np.savez_compressed(stream, **arrays)
    return everything


def visible_objects(scene: TaskScene | SensedScene) -> np.ndarray:
    """Indices of the objects whose sensed mask is not empty."""
    return np.array([i for i, mask in enumerate(scene.masks) if mask.any()], dtype=np.int64)


def build_inputs(
    scenes: Sequence[TaskScene | SensedScene],
    consumes: Iterable[str],
    label_names: Sequence[str],
    *,
    relations: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
    grid_pool: int = 1,
) -> list[SceneInputs]:
    """The inputs ``consumes`` of every scene (``relations`` from :func:`cached_relations` when needed)."""
    consumes = set(consumes)
    if consumes & ENCODER_INPUTS and relations is None:
        raise ValueError("relations are consumed but no encoder's relations were given")
    result = []
    for scene in map(SensedScene.of, scenes):
        visible = visible_objects(scene)
        labels = [scene.labels[i] for i in visible]
        node_labels = np.array([[float(label == name) for name in label_names] for label in labels], dtype=np.float32)
        inputs = SceneInputs(scene.index, scene.label, visible, node_labels.reshape(len(visible), len(label_names)))
        masks = [scene.masks[i] for i in visible]
        if consumes & ENCODER_INPUTS:
            assert relations is not None  # refused above
            if "relations" in consumes:
                inputs.relations = relations[scene.index][0]
            if "coverage" in consumes:
                inputs.coverage = relations[scene.index][1]
        if "discrete" in consumes:
            discrete = np.zeros((len(visible), len(visible), 26), dtype=np.float32)
            for a in range(len(visible)):
                for b in range(len(visible)):
                    if a != b:
                        discrete[a, b] = discrete_relation(masks[a], masks[b])
            inputs.discrete = discrete
        if consumes & {"centroids", "boxes"}:
            features = np.stack([centroid_box_features(m, scene.grid) for m in masks]) if masks else np.zeros((0, 9), np.float32)
            inputs.centroids, inputs.boxes = features[:, :3], features
        if "distances" in consumes:
            inputs.distances = mask_distances(masks, scene.grid.voxel_size).astype(np.float32)
        if "grid" in consumes:
            inputs.grid = scene_grid_input(scene, label_names, grid_pool)
        if "scene" in consumes:
            if scene.task_scene is None:
                raise ValueError(f"scene {scene.index}: the input 'scene' needs a task file's scene, not masks alone")
            inputs.scene = scene.task_scene
        result.append(inputs)
    return result
