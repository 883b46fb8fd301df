"""``relsim record``: simulate scenes in batches (one world per scene) and write them crash-safely.

Batches are fixed by (scenes, worlds): batch b holds scenes [b W, (b + 1) W). The writing, syncing,
resuming and the worker processes are :mod:`relsim.batches`'; this module says what a batch is: sampled
(or explicit) pair scenes, simulated by :class:`relsim.physics.PairSimulator` and encoded.

Under ``torchrun`` with several processes each rank records a contiguous run of those same batches on
its own device into its own shard, and rank 0 writes the manifest once all are complete (see
:mod:`relsim.shards`): the dataset equals the one-process recording scene for scene, and ``--resume``
continues each shard.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from relsim.batches import BatchOutput, run_batches, write_batches
from relsim.config import RecordConfig
from relsim.dataset import PAIR_FORMAT, SHARD_FIELD
from relsim.distributed import Launch, sum_over_ranks, torchrun_launch
from relsim.physics import PairSimulator
from relsim.provenance import package_versions, source_revision
from relsim.scenes import PairScene, sample_scene
from relsim.schema import SCHEMA_VERSION, encode_scene
from relsim.shards import (
    Manifest,
    ShardEntry,
    batches_span,
    manifest_path,
    read_manifest,
    shard_field,
    shard_path,
    split_batches,
    write_manifest,
)


@dataclass(frozen=True)
class RecordResult:
    """What a recording did.

    Attributes:
        path: the dataset (a sharded recording's manifest).
        scenes: scenes in the dataset.
        simulated: scenes simulated by this run (the others were kept from an interrupted run).
        actions: actions simulated by this run (all ranks').
        contact_fraction: share of this run's actions in which the objects touched.
        seconds: wall time of this run.
    """

    path: Path
    scenes: int
    simulated: int
    actions: int
    contact_fraction: float
    seconds: float


def record_metadata(config: RecordConfig, *, scenes_from: str | None, device: str) -> dict[str, str]:
    """The ``relsim`` metadata record (no wall-clock time, so equal runs write equal files)."""
    return {
        "config": json.dumps(config.to_dict(), sort_keys=True),
        "scenes_from_sha256": scenes_from or "",
        "device": device,
        "packages": json.dumps(package_versions(), sort_keys=True),
        "source_revision": source_revision(),
        "writer": "relsim record",
        "schema": f"relsim.v{SCHEMA_VERSION}.PairScene",
    }


def specs_digest(path: Path) -> str:
    """SHA-256 of a scene-spec file, stored so that a resume uses the same specs."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# --- the worker side ---------------------------------------------------------------------------------

_SIMULATOR: PairSimulator | None = None


def _init_worker(config_dict: dict[str, Any], device: str) -> None:
    global _SIMULATOR
    config = RecordConfig.from_dict(config_dict)
    _SIMULATOR = PairSimulator(config.physics, device=device)


def _batch_scenes(config: RecordConfig, indices: range, explicit: Sequence[PairScene] | None) -> list[PairScene]:
    if explicit is not None:
        return [explicit[i] for i in indices]
    return [sample_scene(i, seed=config.seed, scene=config.scene, actions=config.actions) for i in indices]


def _simulate_batch(config_dict: dict[str, Any], explicit: Sequence[PairScene] | None, indices: range) -> BatchOutput:
    """Encoded scenes of one batch, and the counters "actions" and "touched" (actions with contact)."""
    config = RecordConfig.from_dict(config_dict)
    assert _SIMULATOR is not None
    scenes = _batch_scenes(config, indices, explicit)
    results = _SIMULATOR.simulate(scenes, trajectories=config.trajectories)
    counters = {
        "actions": sum(len(effects) for effects in results),
        "touched": sum(e.contact for effects in results for e in effects),
    }
    return [(s.index, encode_scene(s, effects)) for s, effects in zip(scenes, results, strict=True)], counters


def record(
    path: Path,
    config: RecordConfig,
    *,
    device: str = "cpu",
    workers: int | None = None,
    resume: bool = False,
    force: bool = False,
    scenes: Sequence[PairScene] | None = None,
    scenes_from: str | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    launch: Launch | None = None,
) -> RecordResult:
    """Record ``config.scenes`` scenes (or the given explicit ``scenes``) to ``path``.

    Args:
        device: "cpu" or "cuda:N".
        workers: CPU worker processes (default: one per core, at most one per batch; under torchrun the
            host's cores shared by its ranks); CUDA uses one.
        resume: continue an interrupted recording of the same settings.
        force: overwrite an existing file.
        scenes: explicit scenes (from ``--scenes-from``); then ``config.scenes`` must equal their number.
        scenes_from: digest of the spec file the explicit scenes came from.
        progress: called as ``progress(scenes_done, scenes_total, actions_per_second)`` (of this rank's shard).
        launch: this process's place in a torchrun job (default: read from the environment); with
            several ranks, this rank writes its shard of ``path`` and rank 0 the manifest.

    Raises:
        ValueError: with a message for the user (bad path, existing file, mismatched resume, ...).
    """
    if scenes is not None and len(scenes) != config.scenes:
        raise ValueError(f"config.scenes is {config.scenes} but {len(scenes)} explicit scenes were given")
    config_dict = config.to_dict()
    launch = launch if launch is not None else torchrun_launch()
    batches = config.batches()
    target = Path(path)
    metadata = record_metadata(config, scenes_from=scenes_from, device=device)
    cores = max(1, (os.cpu_count() or 1) // (launch.local_ranks if launch is not None else 1))
    if launch is not None:
        _check_manifest(manifest_path(path), resume=resume, force=force, ranks=launch.ranks)
        batches = split_batches(batches, launch.ranks)[launch.rank]
        target = shard_path(path, launch.rank, launch.ranks)
        metadata[SHARD_FIELD] = shard_field(launch.rank, launch.ranks, batches)

    def compute(todo: list[range]) -> Iterator[BatchOutput]:
        count = max(1, min(workers or cores, len(todo) or 1)) if device == "cpu" else 1
        return run_batches(
            _simulate_batch,
            todo,
            arguments=(config_dict, scenes),
            initializer=_init_worker,
            initargs=(config_dict, device),
            workers=count,
        )

    def report(done: int, total: int, counters: dict[str, int], seconds: float) -> None:
        if progress is not None:
            progress(done, total, counters.get("actions", 0) / max(seconds, 1e-9))

    result = write_batches(
        target,
        format=PAIR_FORMAT,
        metadata=metadata,
        batches=batches,
        compute=compute,
        resume=resume,
        force=force,
        progress=report,
    )
    counts = [result.scenes, result.computed, result.counters.get("actions", 0), result.counters.get("touched", 0)]
    final = Path(path)
    if launch is not None:
        counts = sum_over_ranks(counts)  # also waits for every shard to be complete
        final = manifest_path(path)
        if launch.is_main:
            write_manifest(final, _manifest(config, path, launch.ranks))
        sum_over_ranks([0])  # no rank returns before the manifest is there
    scenes_total, computed, actions, touched = counts
    return RecordResult(final, scenes_total, computed, actions, touched / max(actions, 1), result.seconds)


def _manifest(config: RecordConfig, path: Path, ranks: int) -> Manifest:
    """The manifest of a sharded recording (each rank's batches, as :func:`record` splits them)."""
    shards = []
    for rank, batches in enumerate(split_batches(config.batches(), ranks)):
        span = batches_span(batches)
        shards.append(ShardEntry(shard_path(path, rank, ranks).name, span.start, span.stop))
    return Manifest(PAIR_FORMAT.name, config.scenes, tuple(shards))


def _check_manifest(manifest: Path, *, resume: bool, force: bool, ranks: int) -> None:
    """Refuse to write over the manifest of an earlier recording unless asked to (as for the shards), and
    to resume one that was cut into another number of shards."""
    if not manifest.exists() or force:
        return
    if not resume:
        raise ValueError(f"{manifest} exists; pass --resume to continue that recording or --force to overwrite it")
    before = len(read_manifest(manifest).shards)
    if before != ranks:
        raise ValueError(
            f"--resume: {manifest} was recorded by {before} processes, this run has {ranks}; resume with "
            f"--nproc-per-node {before} (or as many processes in all), or pass --force to start over"
        )
