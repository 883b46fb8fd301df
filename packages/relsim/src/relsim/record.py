"""``relsim record``: simulate scenes in batches (one world per scene) and write them crash-safely.

Batches are fixed by (scenes, worlds): batch b holds scenes [b W, (b + 1) W). The writing, syncing and
resuming are :mod:`relsim.batches`', the worker processes :mod:`relsim.workers`'; this module says what
a batch is: sampled (or explicit) pair scenes, simulated by :class:`relsim.physics.PairSimulator` and
encoded. Under ``torchrun`` each rank records a contiguous run of those same batches into its own
shard and rank 0 writes the manifest once all are complete (:mod:`relsim.datasets.manifest`): the
dataset equals the one-process recording scene for scene, and ``--resume`` continues each shard.
"""

from __future__ import annotations

import collections
import concurrent.futures
import hashlib
import json
import pickle
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from relsim.batches import BatchOutput, add_phase_seconds, phase_seconds, run_batches, write_batches
from relsim.config import RecordConfig
from relsim.datasets.format import PAIR_FORMAT, SHARD_FIELD
from relsim.datasets.manifest import (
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
from relsim.distributed import Launch, cores_per_rank, sum_over_ranks, torchrun_launch
from relsim.pair_world import BatchLayout, RawAction, SceneArrays, scene_arrays
from relsim.physics import BatchRun, Effect, PairSimulator, consecutive_parts, split_worlds
from relsim.provenance import package_versions, source_revision
from relsim.scenes import PairScene, sample_scene
from relsim.schema import SCHEMA_VERSION, encode_scene
from relsim.workers import host_pool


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
        phases: seconds spent per phase by this rank, summed over its processes (see :data:`PHASES`).
    """

    path: Path
    scenes: int
    simulated: int
    actions: int
    contact_fraction: float
    seconds: float
    phases: dict[str, float] = field(default_factory=dict)


#: The phases of a recording whose times :func:`record` adds up ("wait": the stepping process waiting for
#: the workers of the pipeline; "read": the device-to-host copies, a part of "step"; "split": the stepping
#: process cutting a simulated batch into the workers' parts; "write": writing and syncing the file).
PHASES = ("sample", "build", "step", "read", "split", "encode", "write", "wait")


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


def _init_worker(config_dict: dict[str, Any], device: str, reuse: bool) -> None:
    global _SIMULATOR
    config = RecordConfig.from_dict(config_dict)
    _SIMULATOR = PairSimulator(config.physics, device=device, reuse=reuse)


def _batch_scenes(config: RecordConfig, indices: range, explicit: Sequence[PairScene] | None) -> list[PairScene]:
    if explicit is not None:
        return [explicit[i] for i in indices]
    return [sample_scene(i, seed=config.seed, scene=config.scene, actions=config.actions) for i in indices]


def _simulate_batch(config_dict: dict[str, Any], explicit: Sequence[PairScene] | None, indices: range) -> BatchOutput:
    """Encoded scenes of one batch, and the counters "actions" and "touched" (actions with contact)."""
    config = RecordConfig.from_dict(config_dict)
    assert _SIMULATOR is not None
    start = time.perf_counter()
    scenes = _batch_scenes(config, indices, explicit)
    sampled = time.perf_counter()
    run = _SIMULATOR.run(scenes)
    simulated = time.perf_counter()
    output = _encoded(scenes, run.effects(trajectories=config.trajectories))
    add_phase_seconds(output[1], "sample", sampled - start)
    for phase in ("build", "step", "read"):
        add_phase_seconds(output[1], phase, _SIMULATOR.last_seconds[phase])
    add_phase_seconds(output[1], "encode", time.perf_counter() - simulated)
    return output


def _sample_part(config_dict: dict[str, Any], indices: range) -> tuple[SceneArrays, bytes, float]:
    """A host worker's share of a batch: the sampled scenes ``indices`` as the stepping process needs them
    (:class:`SceneArrays`) and pickled for the worker that will encode them (the stepping process only
    passes the bytes on: unpickling thousands of scenes there would hold its GIL for seconds per batch),
    and the seconds it took."""
    start = time.perf_counter()
    config = RecordConfig.from_dict(config_dict)
    scenes = _batch_scenes(config, indices, None)
    arrays = scene_arrays(scenes, config.physics)
    return arrays, pickle.dumps(scenes, protocol=pickle.HIGHEST_PROTOCOL), time.perf_counter() - start


def _encode_part(
    config_dict: dict[str, Any],
    scenes: bytes | Sequence[PairScene],
    layout: BatchLayout,
    actions: tuple[RawAction, ...],
) -> BatchOutput:
    """The effects of a simulated part of a batch, encoded, and its counters (a host worker's share).
    ``scenes``: the part's scenes, or the bytes :func:`_sample_part` made of them in this recording."""
    start = time.perf_counter()
    config = RecordConfig.from_dict(config_dict)
    # The bytes come from this recording's own sampling worker (as everything the pool hands over), never from a user.
    scenes = pickle.loads(scenes) if isinstance(scenes, bytes) else scenes
    run = BatchRun(tuple(scenes), config.physics, layout, actions)
    output = _encoded(run.scenes, run.effects(trajectories=config.trajectories))
    add_phase_seconds(output[1], "encode", time.perf_counter() - start)
    return output


def _encoded(scenes: Sequence[PairScene], results: list[list[Effect]]) -> BatchOutput:
    counters = {
        "actions": sum(len(effects) for effects in results),
        "touched": sum(e.contact for effects in results for e in effects),
    }
    return [(s.index, encode_scene(s, effects)) for s, effects in zip(scenes, results, strict=True)], counters


def _merged(parts: list[BatchOutput]) -> BatchOutput:
    """One batch's output from its parts' (in order)."""
    counters: dict[str, int] = {}
    for _, part_counters in parts:
        for key, value in part_counters.items():
            counters[key] = counters.get(key, 0) + value
    return [item for encoded, _ in parts for item in encoded], counters


def _pipelined_batches(
    config_dict: dict[str, Any],
    explicit: Sequence[PairScene] | None,
    todo: list[range],
    *,
    device: str,
    workers: int,
    reuse: bool = True,
) -> Iterator[BatchOutput]:
    """Every batch of ``todo`` with this process only stepping (the GPU path): ``workers`` host processes
    sample the scenes of the coming batches and compute and encode the effects of the simulated ones,
    each batch cut into the same ``workers`` parts for both, while this process steps the next batch. At
    most two batches are sampled ahead and two simulated batches are being encoded (double buffering), so
    memory stays flat. Scenes reach this process only as :class:`SceneArrays`: it holds the GIL for
    little but launching and copying (the pool's threads pickle and unpickle beside it)."""
    config = RecordConfig.from_dict(config_dict)
    simulator = PairSimulator(config.physics, device=device, reuse=reuse)
    # Each batch ahead: its parts (ranges of its worlds) and what sampling them gives, part by part.
    ahead: collections.deque[tuple[list[range], list[Any]]] = collections.deque()
    encoding: collections.deque[tuple[list[concurrent.futures.Future], dict[str, int]]] = collections.deque()
    queue = collections.deque(todo)
    pool = host_pool(workers)

    def sample_ahead() -> None:
        while queue and len(ahead) < 2:
            batch = queue.popleft()
            ranges = consecutive_parts(len(batch), workers)
            if explicit is None:
                ahead.append((ranges, [pool.submit(_sample_part, config_dict, batch[r.start : r.stop]) for r in ranges]))
            else:  # the scenes are here already
                scenes = [[explicit[i] for i in batch[r.start : r.stop]] for r in ranges]
                ahead.append((ranges, [(scene_arrays(part, config.physics), part, 0.0) for part in scenes]))

    def encoded_parts() -> int:
        return sum(not f.done() for parts, _ in encoding for f in parts)

    # The pool's threads (pickling work out, unpickling results) share this process's GIL with the loop
    # that launches the steps: hand it over every 0.5 ms rather than every 5 ms, so that the launches wait
    # less for it.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(min(switch, 0.0005))
    try:
        sample_ahead()
        while ahead or encoding:
            while encoding and (all(f.done() for f in encoding[0][0]) or not ahead or encoded_parts() >= 2 * workers):
                start = time.perf_counter()
                parts, batch_counters = encoding.popleft()
                outputs = [f.result() for f in parts]
                add_phase_seconds(batch_counters, "wait", time.perf_counter() - start)
                yield _merged([([], batch_counters), *outputs])
            if ahead:
                ranges, parts = ahead.popleft()
                sample_ahead()
                batch_counters = {}
                start = time.perf_counter()
                sampled = [part if isinstance(part, tuple) else part.result() for part in parts]
                add_phase_seconds(batch_counters, "wait", time.perf_counter() - start)
                for _, _, seconds in sampled:
                    add_phase_seconds(batch_counters, "sample", seconds)
                arrays = SceneArrays.concatenate([part_arrays for part_arrays, _, _ in sampled])
                scenes = None
                if arrays.kinds is None or not reuse:  # a model is built for these scenes: they are needed here
                    scenes = [s for _, part, _ in sampled for s in (pickle.loads(part) if isinstance(part, bytes) else part)]
                layout, actions = simulator.step(arrays, scenes=scenes)
                for phase in ("build", "step", "read"):
                    add_phase_seconds(batch_counters, phase, simulator.last_seconds[phase])
                start = time.perf_counter()
                pieces = split_worlds(layout, actions, ranges)
                parts = [
                    pool.submit(_encode_part, config_dict, part_scenes, *piece)
                    for (_, part_scenes, _), piece in zip(sampled, pieces, strict=True)
                ]
                add_phase_seconds(batch_counters, "split", time.perf_counter() - start)
                encoding.append((parts, batch_counters))
    finally:
        sys.setswitchinterval(switch)
        # On an error or an interrupt nothing queued is worth waiting for (the batches written are kept).
        pool.shutdown(wait=not (ahead or encoding), cancel_futures=True)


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
    pipeline: bool | None = None,
    reuse_models: bool = True,
) -> RecordResult:
    """Record ``config.scenes`` scenes (or the given explicit ``scenes``) to ``path``.

    Args:
        device: "cpu" or "cuda:N".
        workers: worker processes (default: one per core, at most one per batch; under torchrun the
            host's cores shared by its ranks). On CPU each simulates whole batches; on CUDA (the pipeline)
            they sample scenes and compute and encode effects while this process steps (default: one per
            core but one).
        resume: continue an interrupted recording of the same settings.
        force: overwrite an existing file.
        scenes: explicit scenes (from ``--scenes-from``); then ``config.scenes`` must equal their number.
        scenes_from: digest of the spec file the explicit scenes came from.
        progress: called as ``progress(scenes_done, scenes_total, actions_per_second)`` (of this rank's shard).
        launch: this process's place in a torchrun job (default: read from the environment); with
            several ranks, this rank writes its shard of ``path`` and rank 0 the manifest.
        pipeline: step in this process and leave sampling and encoding to the workers (default: on
            CUDA only); the bytes written are the same either way.
        reuse_models: build one model per batch size and rewrite it for every batch of primitives
            (:mod:`relsim.pair_world`); off: a new model per batch. The same bytes either way.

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
    cores = cores_per_rank(launch)
    if launch is not None:
        _check_manifest(manifest_path(path), resume=resume, force=force, ranks=launch.ranks)
        batches = split_batches(batches, launch.ranks)[launch.rank]
        target = shard_path(path, launch.rank, launch.ranks)
        metadata[SHARD_FIELD] = shard_field(launch.rank, launch.ranks, batches)

    def compute(todo: list[range]) -> Iterator[BatchOutput]:
        if pipeline if pipeline is not None else device != "cpu":
            count = workers or max(1, cores - 1)  # this process steps
            return _pipelined_batches(config_dict, scenes, todo, device=device, workers=count, reuse=reuse_models)
        count = max(1, min(workers or cores, len(todo) or 1))
        return run_batches(
            _simulate_batch,
            todo,
            arguments=(config_dict, scenes),
            initializer=_init_worker,
            initargs=(config_dict, device, reuse_models),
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
    phases = phase_seconds(result.counters, PHASES)
    return RecordResult(final, scenes_total, computed, actions, touched / max(actions, 1), result.seconds, phases)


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
