"""Crash-safe writing of datasets in batches, for every :class:`relsim.dataset.DatasetFormat`.

A dataset of N scenes is made batch by batch: the batches are fixed by the caller (scene index ranges),
each is computed by a worker (simulation, sensing, ...) and written in index order, and the file is
synced to disk after every batch, so ``kill -9`` loses at most the batches in flight. ``resume`` reads
the intact scenes of the interrupted file (and of interrupted resumes), keeps every complete batch,
computes the others exactly as an uninterrupted run would, writes a new file beside the old one and
only then replaces it: no step of a resume can lose what the earlier runs made.

On the CPU several worker processes compute batches in parallel (warp runs its CPU kernels on one
thread each); on CUDA one process drives the GPU. ``relsim record`` and ``relprecond make-task`` are
both this loop with their own batch function.
"""

from __future__ import annotations

import concurrent.futures
import heapq
import json
import multiprocessing
import os
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from relsim.dataset import DatasetFormat, DatasetReader, DatasetRecoveredWarning, DatasetWriter

#: What a batch function returns: the encoded scenes [(index, bytes)] and counters to add up.
BatchOutput = tuple[list[tuple[int, bytes]], dict[str, int]]
#: The metadata fields that make a dataset what it is: a resume must find them equal.
IDENTITY_FIELDS = ("config", "scenes_from_sha256")


@dataclass(frozen=True)
class WriteResult:
    """What a run of :func:`write_batches` did.

    Attributes:
        path: the dataset.
        scenes: scenes in the dataset.
        computed: scenes computed by this run (the others were kept from an interrupted run).
        counters: the batch function's counters summed over this run's batches.
        seconds: wall time of this run.
    """

    path: Path
    scenes: int
    computed: int
    counters: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def leftovers(path: Path) -> list[Path]:
    """Interrupted resumes of ``path`` (``path.resume1``, ...)."""
    return sorted(path.parent.glob(path.name + ".resume*"))


def check_output(path: Path, *, resume: bool, force: bool) -> None:
    """Raise ``ValueError`` with a message for the user when ``path`` cannot be written as asked."""
    if path.is_dir():
        raise ValueError(f"{path} is a directory")
    if not path.parent.is_dir():
        raise ValueError(f"folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK):
        raise ValueError(f"folder {path.parent} is not writable")
    if path.exists() and not (resume or force):
        raise ValueError(f"{path} exists; pass --resume to continue it or --force to overwrite it")
    if leftovers(path) and not (resume or force):
        raise ValueError(
            f"{leftovers(path)[0]} holds an interrupted resume of {path}; pass --resume to continue or --force to start over"
        )


def _recover(path: Path, format: DatasetFormat, metadata: dict[str, str]) -> dict[int, bytes]:
    """Intact scenes of ``path`` and of earlier interrupted resumes, after checking their identity fields."""
    kept: dict[int, bytes] = {}
    for source in [p for p in [path, *leftovers(path)] if p.is_file() and p.stat().st_size > 0]:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DatasetRecoveredWarning)
                reader = DatasetReader(source, format=format)
        except ValueError as error:
            if source == path:
                raise ValueError(f"--resume: {error}") from None
            continue  # an unreadable leftover adds nothing
        with reader:
            differing = [name for name in IDENTITY_FIELDS if reader.metadata.get(name, "") != metadata.get(name, "")]
            if differing:
                theirs = json.loads(reader.metadata.get("config", "{}") or "{}")
                ours = json.loads(metadata.get("config", "{}") or "{}")
                keys = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
                what = ", ".join(keys) if "config" in differing else "scene specs"
                raise ValueError(
                    f"--resume: {source} was made with different settings ({what or 'config'}); "
                    "rerun the original command with --resume, or pass --force to start over"
                )
            for index, data in reader.iter_raw():
                kept.setdefault(index, data)
    return kept


def write_batches(
    path: Path,
    *,
    format: DatasetFormat,
    metadata: dict[str, str],
    batches: Sequence[range],
    compute: Callable[[list[range]], Iterator[BatchOutput]],
    resume: bool = False,
    force: bool = False,
    progress: Callable[[int, int, dict[str, int], float], None] | None = None,
) -> WriteResult:
    """Make the dataset ``path`` of the scenes in ``batches``.

    Args:
        format: the kind of dataset; metadata: its metadata record (the identity fields included).
        batches: scene index ranges, in order, covering the dataset; a resume must use the same ones.
        compute: given the batches to compute, yields their outputs in any order (each output's scenes
            in index order).
        resume: continue an interrupted run of the same identity; force: overwrite an existing file.
        progress: called as ``progress(scenes_done, scenes_total, counters, seconds)`` after each batch.

    Raises:
        ValueError: with a message for the user (bad path, existing file, mismatched resume, ...).
    """
    path = Path(path)
    start = time.perf_counter()
    check_output(path, resume=resume, force=force)
    total = sum(len(b) for b in batches)
    kept: dict[int, bytes] = {}
    if force:
        for leftover in [path, *leftovers(path)]:
            leftover.unlink(missing_ok=True)
    elif resume:
        kept = _recover(path, format, metadata)
    todo = [b for b in batches if not all(i in kept for i in b)]
    target = path
    if path.exists() or leftovers(path):
        number = 1
        while (target := path.with_name(f"{path.name}.resume{number}")).exists():
            number += 1
    writer = DatasetWriter(target, metadata=metadata, format=format)
    counters: dict[str, int] = {}
    computed = done = 0
    try:
        results = compute(todo)
        pending: list[tuple[int, list[tuple[int, bytes]]]] = []
        todo_starts = {b.start for b in todo}
        for batch in batches:
            if batch.start in todo_starts:
                while not pending or pending[0][0] != batch.start:
                    encoded, batch_counters = next(results)
                    heapq.heappush(pending, (encoded[0][0], encoded))
                    for key, value in batch_counters.items():
                        counters[key] = counters.get(key, 0) + value
                _, encoded = heapq.heappop(pending)
                computed += len(encoded)
            else:
                encoded = [(i, kept[i]) for i in batch]
            for index, data in encoded:
                writer.write_encoded(index, data)
            writer.sync()
            done += len(batch)
            if progress is not None:
                progress(done, total, counters, time.perf_counter() - start)
    except BaseException:
        writer.close()  # a valid file of the batches done so far; --resume continues it
        raise
    writer.close()
    if target != path:
        os.replace(target, path)
        for leftover in leftovers(path):
            leftover.unlink(missing_ok=True)
    return WriteResult(path, total, computed, counters, time.perf_counter() - start)


def run_batches(
    function: Callable[..., BatchOutput],
    todo: list[range],
    *,
    arguments: tuple[Any, ...] = (),
    initializer: Callable[..., None] | None = None,
    initargs: tuple[Any, ...] = (),
    workers: int = 1,
) -> Iterator[BatchOutput]:
    """``function(*arguments, batch)`` of every batch, in completion order (in order with one worker).

    With several workers the batches run in spawned processes (warp and threads do not survive fork),
    each set up once by ``initializer(*initargs)``, with a bounded look-ahead that keeps memory flat.
    """
    if workers == 1:
        if initializer is not None:
            initializer(*initargs)
        for batch in todo:
            yield function(*arguments, batch)
        return
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=initializer, initargs=initargs) as pool:
        window = 2 * workers
        queue = iter(todo)
        running = set()
        for batch in queue:
            running.add(pool.submit(function, *arguments, batch))
            if len(running) >= window:
                break
        while running:
            finished, running = concurrent.futures.wait(running, return_when=concurrent.futures.FIRST_COMPLETED)
            for future in finished:
                yield future.result()
                following = next(queue, None)
                if following is not None:
                    running.add(pool.submit(function, *arguments, following))
