"""Many evaluation cells at once: cached results read back, the others run, in parallel on CPUs.

A cell is one ``relprecond eval`` (:class:`relprecond.config.EvalConfig`) whose result is kept as JSON at
its path. A cached result made for the same task files, seeds and settings is kept. The others run one
after another, or on the CPU in spawned processes of one torch thread each: the models are tiny, so
processes scale where threads hardly do. Cells on a GPU run in this process meanwhile. The relation
caches they read are computed first, in this process, so that no two processes write one.
"""

from __future__ import annotations

import concurrent.futures
import json
import multiprocessing
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from relprecond.config import EvalConfig
from relprecond.evaluate import TrainedModels, evaluate_plugin, read_task_file, resolve_encoder, training_settings, write_result
from relprecond.inputs import ENCODER_INPUTS, Encoder, cached_relations, file_digest
from relprecond.plugins import PluginRegistry, load_registry
from relprecond.splits import SPLITS, Split

#: The value of a key that cells cached before it existed were made with.
_KEY_DEFAULTS = {"test_part": "test"}
#: The inputs of the slowest cells by far (the 3-D CNNs read the scene grid, Real2Sim simulates the scene).
_SLOW_INPUTS = frozenset({"grid", "scene"})


@dataclass(frozen=True)
class CellJob:
    """One cell: its result's path, its config, the SHA-256 of the task file it is tested on and, with a
    test task, of the one it is trained on."""

    path: Path
    config: EvalConfig
    digest: str
    train_digest: str | None = None


#: Called once per cell as it ends: (job, its result or None, the error's text or None).
Done = Callable[[CellJob, dict[str, Any] | None, str | None], None]


def _cell_key(config: EvalConfig) -> dict[str, Any]:
    """What a cached cell must have been made with to be kept."""
    keys = ("folds", "scale", "readout", "relations", "test_part")
    return {"seeds": list(config.seeds), **{key: getattr(config, key) for key in keys}}


def cached_result(job: CellJob, *, registry: PluginRegistry | None = None) -> dict[str, Any] | None:
    """The result at ``job.path`` when it was made for the same task files, seeds and settings (a damaged
    file is no result); with ``registry``, also by the same settings of the plugin's model
    (:meth:`relprecond.plugins.RegisteredModel.settings_digest`; results made before they were recorded are
    not kept)."""
    if not job.path.is_file():
        return None
    try:
        cached = json.loads(job.path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    trained_on = cached.get("train_file", cached.get("task_file", {})).get("sha256")
    if cached.get("task_file", {}).get("sha256") != job.digest:
        return None
    if job.train_digest is not None and trained_on != job.train_digest:
        return None
    saved = cached.get("config", {})
    same = all(saved.get(key, _KEY_DEFAULTS.get(key)) == value for key, value in _cell_key(job.config).items())
    model = registry.models.get(job.config.plugin) if registry is not None else None
    if same and model is not None and (digest := model.settings_digest()) is not None:
        plugin = cached.get("plugin")
        same = isinstance(plugin, dict) and plugin.get("settings_sha256") == digest
    return cached if same else None


def run_cell(
    job: CellJob, *, registry: PluginRegistry | None = None, progress: bool = False, trained: TrainedModels | None = None
) -> dict[str, Any]:
    """The cached result of ``job``, else a new one, written to its path (``trained``: the last training,
    :class:`relprecond.evaluate.TrainedModels`)."""
    registry = registry if registry is not None else load_registry()
    cached = cached_result(job, registry=registry)
    if cached is not None:
        return cached
    result = evaluate_plugin(job.config, registry=registry, progress=progress, trained=trained)
    job.path.parent.mkdir(parents=True, exist_ok=True)
    write_result(result, job.path)
    return result


def prepare_relations(
    jobs: Sequence[CellJob], registry: PluginRegistry, *, device: str | None = None, progress: bool = False
) -> None:
    """Compute the relation caches that ``jobs`` read: per task file (and test task), encoder and source, on
    ``device`` (None: each cell's own). What cannot be computed is left to the cell, which then fails with
    the reason."""
    wanted: dict[tuple[Path, Path | None, str, str], None] = {}
    for job in jobs:
        config = job.config
        model = registry.models.get(config.plugin)
        if model is None or not model.consumes & ENCODER_INPUTS:
            continue
        for path in (config.task_file, *([config.test_task] if config.test_task is not None else [])):
            wanted[(Path(path), config.encoder, device or config.device, config.relations)] = None
    encoders: dict[tuple[Path, str], Encoder] = {}
    for path, encoder_path, on, source in wanted:
        try:
            _, scenes = read_task_file(path)
            resolved = resolve_encoder(encoder_path)
            if (resolved, on) not in encoders:
                encoders[(resolved, on)] = Encoder.load(resolved, device=on)
            encoder = encoders[(resolved, on)]
            cached_relations(path, file_digest(path), scenes, encoder, device=on, progress=progress, source=source)
        except (OSError, ValueError):
            continue  # the cell says why


def work_units(jobs: Sequence[CellJob], registry: PluginRegistry) -> list[list[CellJob]]:
    """``jobs`` in the units the cell processes take, the slowest first (started last, a slow cell runs on
    while the other processes idle). A unit runs one after another in one process: the cells of a model that
    reads the scene itself (Real2Sim, which simulates it) on one task file, so that the scenes that process
    simulated serve every split that shares them (the module's cache); the cells of any other model that
    train alike (the same plugin, task file, settings and training pools, tested on other pools or files),
    so that they train once (:class:`relprecond.evaluate.TrainedModels`). Slow units are those of models
    that read the scene grid or the scene, the longest first; ties keep the order of ``jobs``."""

    def consumes(job: CellJob) -> frozenset[str]:
        return _consumes(registry, job.config.plugin)

    units: list[list[CellJob]] = []
    shared: dict[tuple[Any, ...], list[CellJob]] = {}
    for job in jobs:
        config = job.config
        if "scene" in consumes(job):
            key: tuple[Any, ...] = ("scene", config.plugin, config.task_file, config.test_task)
        else:
            key = ("training", _training_pools(config.split), training_settings(config))
        if key not in shared:
            shared[key] = []
            units.append(shared[key])
        shared[key].append(job)
    return sorted(units, key=lambda unit: (not consumes(unit[0]) & _SLOW_INPUTS, -len(unit)))


def _training_pools(split: str | Split) -> tuple[Any, ...] | str:
    """The (count, family) pools ``split`` trains on, for a name the pools of the paper's split of that name
    (the name itself where none or several tasks have one)."""
    if isinstance(split, str):
        named = [splits[split] for splits in SPLITS.values() if split in splits]
        if len(named) != 1:
            return split
        split = named[0]
    return tuple(tuple(pool) for pool in split.train)


def _consumes(registry: PluginRegistry, plugin: str) -> frozenset[str]:
    """The inputs of the registered model ``plugin`` (none for an unknown one: its cell fails alone)."""
    model = registry.models.get(plugin)
    return frozenset(model.consumes) if model is not None else frozenset()


def cell_device(registry: PluginRegistry, plugin: str, device: str, *, host: bool) -> str:
    """Where a cell of ``plugin`` runs in a run on ``device``: on the CPU when ``host`` and the model reads
    neither the scene grid nor the scene (relations and hand features: small models, so that the card's
    time goes to the CNNs; docs/design/preconditions.md), else on ``device``."""
    return "cpu" if host and not _consumes(registry, plugin) & _SLOW_INPUTS else device


def _outcome(
    job: CellJob, *, registry: PluginRegistry | None = None, progress: bool = False, trained: TrainedModels | None = None
) -> tuple[dict[str, Any] | None, str | None]:
    """(:func:`run_cell`'s result, None), or (None, the error's text): one failing cell must not lose the others."""
    try:
        return run_cell(job, registry=registry, progress=progress, trained=trained), None
    except Exception as error:
        return None, _error_text(error)


def _run_unit(jobs: Sequence[CellJob], threads: int) -> list[tuple[dict[str, Any] | None, str | None]]:
    """Each job's :func:`_outcome`, one after another in this process, which keeps the last training."""
    import torch

    torch.set_num_threads(threads)
    trained = TrainedModels()
    return [_outcome(job, trained=trained) for job in jobs]


def _written_or(job: CellJob, error: str, registry: PluginRegistry) -> tuple[dict[str, Any] | None, str | None]:
    """(the result ``job`` wrote, None) if it wrote one before its process failed, else (None, ``error``)."""
    written = cached_result(job, registry=registry)
    return (written, None) if written is not None else (None, error)


def _error_text(error: BaseException) -> str:
    return f"{type(error).__name__}: {error}"


def run_cells(
    jobs: Sequence[CellJob],
    *,
    processes: int | None = 1,
    registry: PluginRegistry | None = None,
    relations_device: str | None = None,
    progress: bool = False,
    done: Done | None = None,
) -> None:
    """Run every job (cached ones are read back), each ending in ``done``; a failing cell does not stop the
    others. With ``processes`` > 1 (None: one per core) the uncached CPU cells run in that many spawned
    processes, each with one torch thread, while the cells on a GPU run here, one after another. The
    relation caches are computed first, on ``relations_device`` (None: each cell's device). ``progress``: a
    bar over the cells."""
    registry = registry if registry is not None else load_registry()
    processes = processes if processes is not None else os.cpu_count() or 1
    report: Done = done if done is not None else (lambda job, result, error: None)
    pending = []
    for job in jobs:
        cached = cached_result(job, registry=registry)
        if cached is not None:
            report(job, cached, None)
        else:
            pending.append(job)
    if not pending:
        return
    prepare_relations(pending, registry, device=relations_device, progress=progress)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(pending), unit="cell", desc="cells", leave=False)

    def ended(job: CellJob, result: dict[str, Any] | None, error: str | None) -> None:
        report(job, result, error)
        if bar is not None:
            bar.update()

    on_cpu = [job for job in pending if job.config.device == "cpu"] if processes > 1 else []
    if len(on_cpu) < 2:
        on_cpu = []
    # The cells run here in their units' order, so that those that train alike follow one another.
    here = [job for unit in work_units([job for job in pending if job not in on_cpu], registry) for job in unit]
    trained = TrainedModels()
    if not on_cpu:
        for job in here:
            ended(job, *_outcome(job, registry=registry, progress=progress, trained=trained))
    else:
        # Spawned, not forked: this process may hold a CUDA context (the encoder), which a fork cannot use.
        spawn = multiprocessing.get_context("spawn")
        units = work_units(on_cpu, registry)
        # One core drives the GPU's cells, if any.
        size = max(1, min(processes - 1 if here else processes, len(units)))
        with concurrent.futures.ProcessPoolExecutor(size, mp_context=spawn) as pool:
            running = {pool.submit(_run_unit, unit, 1): unit for unit in units}

            def collect(futures: Sequence[concurrent.futures.Future]) -> None:
                for future in futures:
                    unit = running.pop(future)
                    try:
                        outcomes = future.result()
                    except Exception as error:  # the process itself failed: every cell of its unit it had not ended
                        outcomes = [_written_or(job, _error_text(error), registry) for job in unit]
                    for job, (result, error_text) in zip(unit, outcomes, strict=True):
                        ended(job, result, error_text)

            # The cells on a GPU run here while the processes run the CPU's.
            for job in here:
                ended(job, *_outcome(job, registry=registry, progress=progress, trained=trained))
                collect([future for future in running if future.done()])
            trained.clear()  # not kept on a card while the processes end
            for future in concurrent.futures.as_completed(list(running)):
                collect([future])
    if bar is not None:
        bar.close()
