"""``relprecond make-task``: generate a task dataset, crash-safely, in batches of scenes.

The pools of a dataset are laid out in order (pool 0's scenes first); scene i belongs to the pool that
holds position i and depends only on (seed, i) (see :mod:`relprecond.tasks.common`). Batches of
``batch_size`` scenes are computed by worker processes (candidates simulated together, then sensed) and
written by relsim's crash-safe batch writer (:func:`relsim.batches.write_batches`): ``kill -9`` loses at
most the batches in flight and ``--resume`` completes the file, byte for byte as an uninterrupted run.
Explicit scenes (``--scenes-from``) are judged by the same ground truth and sensed the same way.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import os
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relprecond.schema import SCHEMA_VERSION, TASK_FORMAT, encode_task_scene
from relprecond.tasks import TASKS, task_generator
from relprecond.tasks.common import (
    Candidate,
    GenerationConfig,
    Pool,
    SensingConfig,
    TaskGenerator,
    accept_candidates,
    sense,
    target_labels,
)
from relprecond.tasks.specs import candidate_from_spec
from relsim.batches import BatchOutput, WriteResult, add_phase_seconds, run_batches, write_batches
from relsim.config import MultiBodyPhysics
from relsim.multibody import MultiBodySimulator
from relsim.provenance import WORKSPACE_PACKAGES, package_versions, source_revision
from relsim.scenes import read_spec_lines
from relsim.workers import host_pool

#: The generation's fields that set how many candidates are simulated together: speed, never a scene.
#: They are not part of a file's identity, so the workers get them beside it.
SCHEDULE = ("per_round", "round_candidates")


@dataclass(frozen=True)
class TaskDatasetConfig:
    """One ``make-task`` run.

    Attributes:
        task: "sweep", "cut" or "unstack".
        pools: the scene pools, in the file's order.
        generation: seeds, acceptance, settle check, physics and sensor.
        batch_size: scenes per batch (a worker's unit of work; it does not change the scenes).
    """

    task: str
    pools: tuple[Pool, ...]
    generation: GenerationConfig = field(default_factory=GenerationConfig)
    batch_size: int = 16

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; known tasks: {', '.join(TASKS)}")
        object.__setattr__(self, "pools", tuple(self.pools))
        if not self.pools:
            raise ValueError("a task dataset needs at least one pool of scenes")
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ValueError(f"batch_size must be an integer >= 1, got {self.batch_size!r}")

    @property
    def scenes(self) -> int:
        return sum(pool.scenes for pool in self.pools)

    def pool_of(self, index: int) -> tuple[int, Pool, int]:
        """(pool number, pool, position in the pool) of scene ``index``."""
        for number, pool in enumerate(self.pools):
            if index < pool.scenes:
                return number, pool, index
            index -= pool.scenes
        raise IndexError(f"scene index beyond the {self.scenes} scenes of the pools")

    def target_label(self, index: int) -> bool:
        """The label scene ``index`` is drawn to have (see :func:`relprecond.tasks.common.target_labels`)."""
        number, pool, position = self.pool_of(index)
        return bool(target_labels(self.generation.seed, number, pool.scenes, self.generation.positive_fraction)[position])

    def batches(self) -> list[range]:
        return [range(start, min(start + self.batch_size, self.scenes)) for start in range(0, self.scenes, self.batch_size)]

    def identity(self) -> dict[str, Any]:
        """What makes the dataset what it is (stored in the metadata; ``batch_size`` and the generation's
        :data:`SCHEDULE` fields, which change no scene, are not part of it)."""
        generation = dataclasses.asdict(self.generation)
        for name in SCHEDULE:
            del generation[name]
        return {
            "task": self.task,
            "scenes": self.scenes,
            "pools": [dataclasses.asdict(pool) for pool in self.pools],
            "generation": generation,
            "schema_version": SCHEMA_VERSION,
        }

    @classmethod
    def from_identity(cls, data: dict[str, Any], *, batch_size: int = 16) -> TaskDatasetConfig:
        """Inverse of :meth:`identity` (the config a dataset was made with)."""
        try:
            generation = dict(data["generation"])
            generation.pop("per_round", None)  # files made before 2026-12-25 hold it; it changes no scene
            physics: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in generation.pop("physics").items()}
            sensing = generation.pop("sensing")
            return cls(
                task=data["task"],
                pools=tuple(Pool(**pool) for pool in data["pools"]),
                generation=GenerationConfig(physics=MultiBodyPhysics(**physics), sensing=SensingConfig(**sensing), **generation),
                batch_size=batch_size,
            )
        except (KeyError, TypeError, AttributeError) as error:
            raise ValueError(f"not a relprecond task config: {error}") from None


def task_metadata(config: TaskDatasetConfig, *, scenes_from: str | None) -> dict[str, str]:
    """The dataset's metadata record (no wall-clock time: equal runs write equal files)."""
    return {
        "config": json.dumps(config.identity(), sort_keys=True),
        "task": config.task,
        "scenes_from_sha256": scenes_from or "",
        "packages": json.dumps(package_versions(("relprecond", *WORKSPACE_PACKAGES)), sort_keys=True),
        "source_revision": source_revision(),
        "writer": "relprecond make-task",
        "schema": TASK_FORMAT.message_name,
    }


#: The phases of ``make-task`` whose seconds the batches add up (summed over the worker processes):
#: "draw" drawing candidates and judging them outside the physics, "build" the physics model (solver and
#: graph capture included), "step" stepping it, the sensor's "render", "noise" and "fuse", "encode" the
#: scene grids and the records, "write" writing and syncing the file.
PHASES = ("draw", "build", "step", "render", "noise", "fuse", "encode", "write")


# --- the worker side ---------------------------------------------------------------------------------

#: This process's task generators (by task) and simulators (by physics and device), made on first use:
#: a pool's processes serve every file a :class:`TaskPool` makes.
_WORKER: dict[Any, Any] = {}


def _worker_parts(config: TaskDatasetConfig) -> tuple[TaskGenerator, MultiBodySimulator]:
    """This process's generator of ``config``'s task and its simulator of the physics on the device."""
    generation = config.generation
    made = ("generator", config.task)
    if made not in _WORKER:
        _WORKER[made] = task_generator(config.task)
    key = ("simulator", generation.physics, generation.sensing.device)
    if key not in _WORKER:
        _WORKER[key] = MultiBodySimulator(generation.physics, device=generation.sensing.device)
    return _WORKER[made], _WORKER[key]


def _make_batch(
    identity: dict[str, Any],
    schedule: dict[str, int | None],
    explicit: Sequence[tuple[Candidate, Pool]] | None,
    lines: Sequence[int],
    indices: range,
) -> BatchOutput:
    """The encoded scenes of one batch and the counters of its candidate loop (``schedule``: the
    generation's :data:`SCHEDULE` fields)."""
    config = TaskDatasetConfig.from_identity(identity)
    generator, simulator = _worker_parts(config)
    generation = dataclasses.replace(
        config.generation, per_round=schedule["per_round"], round_candidates=schedule["round_candidates"]
    )
    start = time.perf_counter()
    physics_before = dict(simulator.total_seconds)  # the simulator's totals before this batch
    if explicit is None:
        pools = [config.pool_of(i)[1] for i in indices]
        targets = [config.target_label(i) for i in indices]
        accepted, stats = accept_candidates(generator, list(indices), pools, targets, generation, simulator)
        counters = stats.as_counters()
    else:
        chosen = [explicit[i] for i in indices]
        verdicts = generator.judge([c for c, _ in chosen], simulator, generation.settle_time)
        for index, verdict in zip(indices, verdicts, strict=True):
            if verdict.settle_displacement > generation.settle_threshold:
                raise ValueError(
                    f"line {lines[index]}: the objects do not rest: one moves {verdict.settle_displacement * 1e3:.1f} mm in "
                    f"{generation.settle_time} s on its own (at most {generation.settle_threshold * 1e3:.1f} mm)"
                )
        accepted = {i: (c, v) for i, (c, _), v in zip(indices, chosen, verdicts, strict=True)}
        pools = [pool for _, pool in chosen]
        counters = {"candidates": len(chosen), "unsettled": 0, "label_misses": 0}
    judged = time.perf_counter()
    spent = {phase: simulator.total_seconds[phase] - physics_before[phase] for phase in ("build", "step")}
    spent["draw"] = judged - start - sum(spent.values())
    sensor: dict[str, float] = {}
    encoded = []
    for index, pool in zip(indices, pools, strict=True):
        candidate, verdict = accepted[index]
        encoded.append(encode_task_scene(sense(generator, index, pool, candidate, verdict, generation, seconds=sensor)))
        counters["positive"] = counters.get("positive", 0) + int(verdict.label)
    spent.update(sensor, encode=time.perf_counter() - judged - sum(sensor.values()))
    for phase, seconds in spent.items():
        add_phase_seconds(counters, phase, seconds)
    return encoded, counters


#: make-task's processes on CUDA unless told (at most half the host's cores): they share the card, each
#: with its own context, and while one builds, renders or fuses on the host another steps
#: (docs/design/tasks.md has the measurement).
CUDA_WORKERS = 8


def default_workers(device: str) -> int:
    """make-task's processes on ``device`` unless told: one per core on the CPU, on CUDA
    :data:`CUDA_WORKERS` but at most half the cores."""
    cores = os.cpu_count() or 1
    return cores if device == "cpu" else max(1, min(CUDA_WORKERS, cores // 2))


class TaskPool:
    """Worker processes that several :func:`make_task` runs share (:func:`task_pool`): started on first
    use, once for every file, not once a file; none for one worker, which computes in this process."""

    def __init__(self, workers: int, stack: contextlib.ExitStack) -> None:
        self.workers = workers
        self.closed = False
        self._stack = stack
        self._executor: concurrent.futures.Executor | None = None

    def executor(self) -> concurrent.futures.Executor | None:
        """The processes, started now if not yet (None for one worker). Call it from a thread that
        outlives the pool (the main thread): the processes are tied to the thread that starts them."""
        if self.closed:
            raise ValueError("this task pool has been shut down (use it inside its task_pool block)")
        if self.workers > 1 and self._executor is None:
            self._executor = self._stack.enter_context(host_pool(self.workers))
        return self._executor


@contextlib.contextmanager
def task_pool(device: str, workers: int | None = None) -> Iterator[TaskPool]:
    """A :class:`TaskPool` of ``workers`` processes for making task files on ``device`` (default
    :func:`default_workers`), shut down on leaving the block."""
    with contextlib.ExitStack() as stack:
        pool = TaskPool(max(1, workers or default_workers(device)), stack)
        try:
            yield pool
        finally:
            pool.closed = True


def make_task(
    path: Path,
    config: TaskDatasetConfig,
    *,
    workers: int | None = None,
    pool: TaskPool | None = None,
    resume: bool = False,
    force: bool = False,
    specs: Path | None = None,
    progress: Callable[[int, int, dict[str, int]], None] | None = None,
) -> WriteResult:
    """Generate the task dataset ``path`` (or label the explicit scenes of the JSON-lines file ``specs``).

    ``workers`` processes compute the batches (default: one per core on the CPU; on CUDA
    :data:`CUDA_WORKERS`, at most half the cores), or those of ``pool``, which several files share. The
    result's counters hold each of :data:`PHASES` in microseconds (``"{phase}_us"``).

    Raises:
        ValueError: with a message for the user (bad specs, an existing file, a mismatched resume, ...).
    """
    explicit = None
    digest = None
    lines: list[int] = []
    if specs is not None:
        spec_lines = read_spec_lines(specs)
        lines = [line for line, _ in spec_lines]
        explicit = [candidate_from_spec(config.task, spec, line) for line, spec in spec_lines]
        digest = hashlib.sha256(Path(specs).read_bytes()).hexdigest()
        pools = [pool for _, pool in explicit]
        config = dataclasses.replace(config, pools=tuple(pools))
    identity = config.identity()
    metadata = task_metadata(config, scenes_from=digest)
    batches = config.batches()
    if pool is not None and workers is not None:
        raise ValueError("give make_task workers or a pool, not both")
    offered = pool.workers if pool is not None else workers or default_workers(config.generation.sensing.device)
    count = max(1, min(offered, len(batches)))

    def compute(todo: list[range]) -> Iterator[BatchOutput]:
        return run_batches(
            _make_batch,
            todo,
            arguments=(identity, {name: getattr(config.generation, name) for name in SCHEDULE}, explicit, lines),
            workers=min(count, max(1, len(todo))),
            pool=pool.executor() if pool is not None and todo else None,
        )

    def report(done: int, total: int, counters: dict[str, int], _seconds: float) -> None:
        if progress is not None:
            progress(done, total, counters)

    return write_batches(
        Path(path),
        format=TASK_FORMAT,
        metadata=_as_resumed(Path(path), metadata) if resume else metadata,
        batches=batches,
        compute=compute,
        resume=resume,
        force=force,
        progress=report,
    )


def _as_resumed(path: Path, metadata: dict[str, str]) -> dict[str, str]:
    """``metadata`` with the config of the file (or interrupted rewrite) that a resume of ``path``
    continues, where the two differ only in ``generation.per_round``: files made before 2026-12-25 hold
    it in their identity, and it changes no scene."""
    from relsim.batches import leftovers
    from relsim.datasets.format import DatasetRecoveredWarning
    from relsim.datasets.reader import DatasetReader

    ours = json.loads(metadata["config"])
    for source in [path, *leftovers(path)]:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DatasetRecoveredWarning)
                with DatasetReader(source, format=TASK_FORMAT) as reader:
                    text = reader.metadata.get("config", "")
            theirs = json.loads(text)
            theirs["generation"].pop("per_round")
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue  # unreadable, or no per_round: the resume itself says what is wrong
        if theirs == ours:
            return {**metadata, "config": text}
    return metadata


def class_balance(labels: Sequence[bool]) -> str:
    """Counts of both classes, e.g. "12 positive / 13 negative (48 %)"."""
    positive = int(np.sum(labels))
    share = 100 * positive / max(len(labels), 1)
    return f"{positive} positive / {len(labels) - positive} negative ({share:.0f} %)" if labels else "no scenes"
