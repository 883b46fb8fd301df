"""``relsim record``: simulate scenes in batches (one world per scene) and write them crash-safely.

Batches are fixed by (scenes, worlds): batch b holds scenes [b W, (b + 1) W). Every batch is written in
index order and synced to disk as it completes, so ``kill -9`` loses at most the batches in flight.
``resume`` reads the intact scenes of the interrupted file (and of interrupted resumes), keeps every
complete batch, simulates the others exactly as an uninterrupted run would, writes a new file beside the
old one and only then replaces it: no step of a resume can lose what the earlier runs recorded.

On the CPU several worker processes (warp runs its CPU kernels on one thread) simulate batches in
parallel; on CUDA one process drives the GPU.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import heapq
import importlib.metadata
import json
import multiprocessing
import os
import subprocess
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from relsim.config import RecordConfig
from relsim.dataset import DatasetReader, DatasetRecoveredWarning, DatasetWriter
from relsim.physics import PairSimulator
from relsim.scenes import PairScene, sample_scene
from relsim.schema import SCHEMA_VERSION, encode_scene


@dataclass(frozen=True)
class RecordResult:
    """What a recording did.

    Attributes:
        path: the dataset.
        scenes: scenes in the dataset.
        simulated: scenes simulated by this run (the others were kept from an interrupted run).
        actions: actions simulated by this run.
        contact_fraction: share of this run's actions in which the objects touched.
        seconds: wall time of this run.
    """

    path: Path
    scenes: int
    simulated: int
    actions: int
    contact_fraction: float
    seconds: float


def _versions() -> dict[str, str]:
    versions = {}
    for name in ("relsim", "relvox", "newton", "warp-lang", "numpy", "mcap"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _source_revision() -> str:
    try:
        result = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=10, check=True
        )
        return result.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def record_metadata(config: RecordConfig, *, scenes_from: str | None, device: str) -> dict[str, str]:
    """The ``relsim`` metadata record (no wall-clock time, so equal runs write equal files)."""
    return {
        "config": json.dumps(config.to_dict(), sort_keys=True),
        "scenes_from_sha256": scenes_from or "",
        "device": device,
        "packages": json.dumps(_versions(), sort_keys=True),
        "source_revision": _source_revision(),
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


def _simulate_batch(
    config_dict: dict[str, Any],
    indices: range,
    explicit: Sequence[PairScene] | None,
    on_action: Callable[[int, int], None] | None = None,
) -> tuple[list[tuple[int, bytes]], int, int]:
    """Encoded scenes of one batch, and (actions, actions with contact)."""
    config = RecordConfig.from_dict(config_dict)
    assert _SIMULATOR is not None
    scenes = _batch_scenes(config, indices, explicit)
    results = _SIMULATOR.simulate(scenes, trajectories=config.trajectories, on_action=on_action)
    actions = sum(len(effects) for effects in results)
    touched = sum(e.contact for effects in results for e in effects)
    return [(s.index, encode_scene(s, effects)) for s, effects in zip(scenes, results, strict=True)], actions, touched


# --- the writer side ---------------------------------------------------------------------------------


def _leftovers(path: Path) -> list[Path]:
    return sorted(path.parent.glob(path.name + ".resume*"))


def _recover(path: Path, config: RecordConfig, metadata: dict[str, str]) -> dict[int, bytes]:
    """Intact scenes of ``path`` and of earlier interrupted resumes, after checking they match ``config``."""
    import warnings

    kept: dict[int, bytes] = {}
    for source in [p for p in [path, *_leftovers(path)] if p.is_file() and p.stat().st_size > 0]:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DatasetRecoveredWarning)
                reader = DatasetReader(source)
        except ValueError as error:
            if source == path:
                raise ValueError(f"--resume: {error}") from None
            continue  # an unreadable leftover adds nothing
        with reader:
            theirs = json.loads(reader.metadata.get("config", "{}"))
            if (
                theirs != json.loads(metadata["config"])
                or reader.metadata.get("scenes_from_sha256", "") != metadata["scenes_from_sha256"]
            ):
                differing = sorted(k for k in set(theirs) | set(config.to_dict()) if theirs.get(k) != config.to_dict().get(k))
                raise ValueError(
                    f"--resume: {source} was recorded with different settings ({', '.join(differing) or 'scene specs'}); "
                    "rerun the original command with --resume, or pass --force to start over"
                )
            for index, data in reader.iter_raw():
                kept.setdefault(index, data)
    return kept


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
) -> RecordResult:
    """Record ``config.scenes`` scenes (or the given explicit ``scenes``) to ``path``.

    Args:
        device: "cpu" or "cuda:N".
        workers: CPU worker processes (default: one per core, at most one per batch); CUDA uses one.
        resume: continue an interrupted recording of the same settings.
        force: overwrite an existing file.
        scenes: explicit scenes (from ``--scenes-from``); then ``config.scenes`` must equal their number.
        scenes_from: digest of the spec file the explicit scenes came from.
        progress: called as ``progress(scenes_done, scenes_total, actions_per_second)``.

    Raises:
        ValueError: with a message for the user (bad path, existing file, mismatched resume, ...).
    """
    path = Path(path)
    start = time.perf_counter()
    if scenes is not None and len(scenes) != config.scenes:
        raise ValueError(f"config.scenes is {config.scenes} but {len(scenes)} explicit scenes were given")
    if path.is_dir():
        raise ValueError(f"{path} is a directory")
    if not path.parent.is_dir():
        raise ValueError(f"folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise ValueError(f"folder {path.parent} is not writable")
    if path.exists() and not (resume or force):
        raise ValueError(f"{path} exists; pass --resume to continue it or --force to overwrite it")
    if _leftovers(path) and not (resume or force):
        raise ValueError(
            f"{_leftovers(path)[0]} holds an interrupted resume of {path}; pass --resume to continue or --force to start over"
        )
    metadata = record_metadata(config, scenes_from=scenes_from, device=device)
    config_dict = config.to_dict()
    kept: dict[int, bytes] = {}
    if force:
        for leftover in [path, *_leftovers(path)]:
            leftover.unlink(missing_ok=True)
    elif resume:
        kept = _recover(path, config, metadata)
    batches = config.batches()
    todo = [b for b in batches if not all(i in kept for i in b)]
    target = path
    if path.exists() or _leftovers(path):
        number = 1
        while (target := path.with_name(f"{path.name}.resume{number}")).exists():
            number += 1
    if device == "cpu":
        workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    else:
        workers = 1
    writer = DatasetWriter(target, metadata=metadata)
    simulated = actions = touched = 0
    done = 0
    try:
        results = _run_batches(config_dict, todo, scenes, device, workers)
        pending: list[tuple[int, list[tuple[int, bytes]]]] = []
        todo_starts = {b.start for b in todo}
        for batch in batches:
            if batch.start in todo_starts:
                while not pending or pending[0][0] != batch.start:
                    encoded, batch_actions, batch_touched = next(results)
                    heapq.heappush(pending, (encoded[0][0], encoded))
                    actions += batch_actions
                    touched += batch_touched
                _, encoded = heapq.heappop(pending)
                simulated += len(encoded)
            else:
                encoded = [(i, kept[i]) for i in batch]
            for index, data in encoded:
                writer.write_encoded(index, data)
            writer.sync()
            done += len(batch)
            if progress is not None:
                progress(done, config.scenes, actions / max(time.perf_counter() - start, 1e-9))
    except BaseException:
        writer.close()  # a valid file of the batches done so far; --resume continues it
        raise
    writer.close()
    if target != path:
        os.replace(target, path)
        for leftover in _leftovers(path):
            leftover.unlink(missing_ok=True)
    return RecordResult(path, config.scenes, simulated, actions, touched / max(actions, 1), time.perf_counter() - start)


def _run_batches(
    config_dict: dict[str, Any], todo: list[range], scenes: Sequence[PairScene] | None, device: str, workers: int
) -> Iterator[tuple[list[tuple[int, bytes]], int, int]]:
    """Results of the batches, in completion order (in order when one worker runs)."""
    if workers == 1:
        _init_worker(config_dict, device)
        for batch in todo:
            yield _simulate_batch(config_dict, batch, scenes)
        return
    context = multiprocessing.get_context("spawn")  # warp and threads do not survive fork
    with concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=context, initializer=_init_worker, initargs=(config_dict, device)
    ) as pool:
        window = 2 * workers  # bounded look-ahead keeps memory flat on long runs
        queue = iter(todo)
        running = set()
        for batch in queue:
            running.add(pool.submit(_simulate_batch, config_dict, batch, scenes))
            if len(running) >= window:
                break
        while running:
            finished, running = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
            for future in finished:
                yield future.result()
                following = next(queue, None)
                if following is not None:
                    running.add(pool.submit(_simulate_batch, config_dict, following, scenes))
