"""Crash-safe writing of datasets in batches, for every :class:`relsim.datasets.format.DatasetFormat`.

The caller fixes the batches (scene index ranges); each is computed by a worker (simulation, sensing,
...) and written in index order, the file synced after every batch, so ``kill -9`` loses at most the
batches in flight. ``resume`` keeps every complete batch of an interrupted run and ``force`` starts over;
both write a new file beside the old one and replace it only when complete, and a lock file keeps two
runs from writing one dataset (docs/design/datasets.md). ``relsim record`` and ``relprecond make-task``
are both this loop with their own batch function.
"""

from __future__ import annotations

import concurrent.futures
import heapq
import json
import queue
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from relsim.datasets.format import (
    IDENTITY_FIELDS,
    SHARD_FIELD,
    DatasetFormat,
    DatasetRecoveredWarning,
    DatasetWriteError,
)
from relsim.datasets.reader import DatasetReader, holds_nothing
from relsim.datasets.writer import DatasetWriter
from relsim.files import check_writable, replace_file, write_lock
from relsim.workers import host_pool

#: What a batch function returns: the encoded scenes [(index, bytes)] and counters to add up.
BatchOutput = tuple[list[tuple[int, bytes]], dict[str, int]]


def add_phase_seconds(counters: dict[str, int], phase: str, seconds: float) -> None:
    """Add ``seconds`` of ``phase`` to a batch's integer counters, as the counter ``"{phase}_us"`` [us]."""
    counters[f"{phase}_us"] = counters.get(f"{phase}_us", 0) + round(seconds * 1e6)


def phase_seconds(counters: dict[str, int], phases: Sequence[str]) -> dict[str, float]:
    """{phase: seconds} of the ``"{phase}_us"`` counters that :func:`add_phase_seconds` added up."""
    return {phase: counters.get(f"{phase}_us", 0) / 1e6 for phase in phases}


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
    """Interrupted resumes or forced rewrites of ``path`` (``path.resume1``, ...)."""
    return sorted(path.parent.glob(path.name + ".resume*"))


def check_output(path: Path, *, resume: bool, force: bool) -> None:
    """Raise ``ValueError`` with a message for the user when ``path`` cannot be written as asked."""
    check_writable(path)
    if path.exists() and not (resume or force):
        raise ValueError(f"{path} exists; pass --resume to continue it or --force to overwrite it")
    if leftovers(path) and not (resume or force):
        raise ValueError(
            f"{leftovers(path)[0]} holds an interrupted resume of {path}; pass --resume to continue or --force to start over"
        )


def _differences(theirs: Any, ours: Any, prefix: str = "") -> list[str]:
    """The settings (dotted paths) in which two JSON values differ, with both values."""
    if isinstance(theirs, dict) and isinstance(ours, dict):
        keys = sorted(set(theirs) | set(ours))
        return [line for key in keys for line in _differences(theirs.get(key), ours.get(key), f"{prefix}{key}.")]
    if theirs == ours:
        return []
    return [f"{prefix[:-1] or 'config'} is {json.dumps(theirs)} in the file, {json.dumps(ours)} now"]


def _identity_mismatch(source: Path, theirs: dict[str, str], ours: dict[str, str]) -> str | None:
    """Why the dataset ``source`` (metadata ``theirs``) is not the one ``ours`` describes, or None."""
    differing = [name for name in IDENTITY_FIELDS if theirs.get(name, "") != ours.get(name, "")]
    if not differing:
        return None
    reasons = []
    if "config" in differing:
        try:
            reasons = _differences(json.loads(theirs.get("config") or "{}"), json.loads(ours.get("config") or "{}"))
        except json.JSONDecodeError:
            reasons = ["config"]
    other = {
        "scenes_from_sha256": "the scene specs (another file, or the file changed)",
        SHARD_FIELD: "the shard's scenes (another number of torchrun processes, or not a shard)",
    }
    reasons += [other[name] for name in differing if name != "config"]
    shown = "; ".join(reasons[:4]) + ("; ..." if len(reasons) > 4 else "")
    return (
        f"--resume: {source} was made with different settings ({shown}); "
        "rerun the original command with --resume, or pass --force to start over"
    )


def _recover(path: Path, format: DatasetFormat, metadata: dict[str, str]) -> dict[int, bytes]:
    """Intact scenes of ``path`` and of earlier interrupted resumes, after checking their identity fields.

    Only scenes of intact (CRC-checked) chunks are kept: the reader skips damaged ones, so their scenes
    are computed again. A leftover of these settings beside a ``path`` of other settings is an interrupted
    ``--force`` run: it is continued, and ``path`` is replaced when the new file is complete (as ``--force``
    would have done)."""
    found: list[tuple[Path, dict[int, bytes], str | None]] = []
    for source in [p for p in [path, *leftovers(path)] if p.is_file() and p.stat().st_size > 0]:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DatasetRecoveredWarning)
                reader = DatasetReader(source, format=format)
        except ValueError as error:
            if source == path and not holds_nothing(source, format):
                raise ValueError(f"--resume: {error}") from None
            continue  # an unreadable leftover, or a file cut off before its metadata, adds nothing
        with reader:
            if reader.schema_version != format.schema_version:
                raise ValueError(
                    f"--resume: {source} was written with schema version {reader.schema_version}, and this version writes "
                    f"{format.schema_version}; finish it with the version that wrote it, or pass --force to start over"
                )
            mismatch = _identity_mismatch(source, reader.metadata, metadata)
            found.append((source, {} if mismatch else dict(reader.iter_raw()), mismatch))
    forced = any(source != path and mismatch is None for source, _, mismatch in found)
    for source, _, mismatch in found:
        if mismatch is None or (source == path and forced):
            continue
        if source == path:
            raise ValueError(mismatch)
        raise ValueError(
            mismatch.replace(
                f"--resume: {source} was made", f"--resume: {source} (an interrupted --force or resume of {path}) was made"
            ).replace(
                "rerun the original command with --resume", f"rerun that command with --resume to finish it, delete {source}"
            )
        )
    kept: dict[int, bytes] = {}
    for _, scenes, _ in found:
        for index, data in scenes.items():
            kept.setdefault(index, data)
    return kept


def _target(path: Path) -> Path:
    """Where to write: ``path`` itself when nothing is there, else a new file beside it."""
    if not path.exists() and not leftovers(path):
        return path
    number = 1
    while (target := path.with_name(f"{path.name}.resume{number}")).exists():
        number += 1
    return target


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
        resume: continue an interrupted run of the same identity (damaged scenes are computed again);
            force: overwrite an existing file (it stays until the new one is complete).
        progress: called as ``progress(scenes_done, scenes_total, counters, seconds)`` after each batch.

    Raises:
        ValueError: with a message for the user (bad path, existing file, mismatched resume, another run
            writing the same file, a full disk, ...).
    """
    path = Path(path)
    start = time.perf_counter()
    check_writable(path)
    with write_lock(path):
        check_output(path, resume=resume, force=force)
        kept = _recover(path, format, metadata) if resume else {}
        todo = [b for b in batches if not all(i in kept for i in b)]
        target = _target(path)
        try:
            writer = DatasetWriter(target, metadata=metadata, format=format)
        except DatasetWriteError as error:
            raise _write_failed(error, target, path) from None
        try:
            counters, computed = _write_all(writer, batches, todo, kept, compute, progress, start)
            writer.close()
        except DatasetWriteError as error:
            raise _write_failed(error, target, path) from None
        except BaseException:
            with suppress(DatasetWriteError):
                writer.close()  # a valid file of the batches done so far; --resume continues it
            if writer.count == 0:  # nothing written: no file is left to block the rerun (``path`` is as it was)
                target.unlink(missing_ok=True)
            raise
        if target != path:
            replace_file(target, path)
            for leftover in leftovers(path):
                leftover.unlink(missing_ok=True)
    return WriteResult(path, sum(len(b) for b in batches), computed, counters, time.perf_counter() - start)


def _write_failed(error: DatasetWriteError, target: Path, path: Path) -> ValueError:
    """The message for a write that failed (a full disk): a new dataset keeps its synced batches for
    --resume; a file written beside an existing one is removed (the disk is full) and ``path`` is unchanged."""
    if target == path:
        return ValueError(f"{error}; the batches written before are kept: free some space and rerun with --resume")
    target.unlink(missing_ok=True)
    return ValueError(f"{error}; {path} is unchanged: free some space and rerun the command")


def _write_all(
    writer: DatasetWriter,
    batches: Sequence[range],
    todo: list[range],
    kept: dict[int, bytes],
    compute: Callable[[list[range]], Iterator[BatchOutput]],
    progress: Callable[[int, int, dict[str, int], float], None] | None,
    start: float,
) -> tuple[dict[str, int], int]:
    """Write every batch in order (kept or computed), syncing after each; (counters, scenes computed). The
    counter "write_us" is the time spent writing and syncing [us].

    The writing runs on a thread of its own, at most two batches behind (one being written, one waiting):
    ``compute`` (on the GPU path, the process that steps) goes on with the next batch meanwhile instead of
    waiting for the encoding, compression and fsync of this one. The batches still reach the file one by
    one and in order, each synced before the next, and the file is closed only after the writer thread
    has ended, so what an interruption leaves is the same: whole batches. A write error stops the run."""
    total = sum(len(b) for b in batches)
    counters: dict[str, int] = {}
    counting = threading.Lock()  # counters are added to by this thread and the writer's
    computed = 0
    results = compute(todo)
    pending: list[tuple[int, list[tuple[int, bytes]]]] = []
    todo_starts = {b.start for b in todo}
    handoff: queue.Queue[list[tuple[int, bytes]] | None] = queue.Queue(maxsize=1)
    failures: list[BaseException] = []

    def write_in_order() -> None:
        done = 0
        try:
            while (encoded := handoff.get()) is not None:
                written = time.perf_counter()
                for index, data in encoded:
                    writer.write_encoded(index, data)
                writer.sync()
                done += len(encoded)
                with counting:
                    add_phase_seconds(counters, "write", time.perf_counter() - written)
                    shown = dict(counters)
                if progress is not None:
                    progress(done, total, shown, time.perf_counter() - start)
        except BaseException as error:  # raised again on the calling thread; nothing more is written
            failures.append(error)

    thread = threading.Thread(target=write_in_order, name="relsim-writer", daemon=True)
    thread.start()
    try:
        for batch in batches:
            if batch.start in todo_starts:
                while not pending or pending[0][0] != batch.start:
                    encoded, batch_counters = next(results)
                    if failures:  # the writer failed while this batch was computed: stop here
                        raise failures[0]
                    heapq.heappush(pending, (encoded[0][0], encoded))
                    with counting:
                        for key, value in batch_counters.items():
                            counters[key] = counters.get(key, 0) + value
                _, encoded = heapq.heappop(pending)
                computed += len(encoded)
            else:
                encoded = [(i, kept[i]) for i in batch]
            _hand_over(handoff, encoded, failures)
        _end_writer(handoff, thread)
        if failures:
            raise failures[0]
    finally:
        try:
            if thread.is_alive():  # an error or an interrupt here: the writer ends the batches it was given
                _end_writer(handoff, thread)
        finally:
            # Close the batch generator now, on success or error, not when it is collected: its pool stops
            # and what it set for the run (the pipeline's GIL switch interval) is restored before we return.
            close = getattr(results, "close", None)
            if close is not None:
                close()
    return counters, computed


def _hand_over(handoff: queue.Queue, encoded: list[tuple[int, bytes]], failures: list[BaseException]) -> None:
    """Give the writer thread its next batch, waiting while it writes the one before; its error is raised here."""
    while True:
        if failures:
            raise failures[0]
        try:
            handoff.put(encoded, timeout=0.05)
            return
        except queue.Full:
            continue


def _end_writer(handoff: queue.Queue, thread: threading.Thread) -> None:
    """Tell the writer thread to end after the batches it was given (unless it has failed), and wait for it.

    Further interrupts are held back meanwhile (the first is raised after): a second Ctrl-C must not let
    the file be closed under a batch being written, and the writer is at most two batches from done."""
    told = False
    interrupt: KeyboardInterrupt | None = None
    while thread.is_alive():
        try:
            if told:
                thread.join(timeout=0.1)
            else:
                handoff.put(None, timeout=0.05)
                told = True
        except queue.Full:
            continue
        except KeyboardInterrupt as error:
            interrupt = interrupt or error
    if interrupt is not None:
        raise interrupt


def run_batches(
    function: Callable[..., BatchOutput],
    todo: list[range],
    *,
    arguments: tuple[Any, ...] = (),
    initializer: Callable[..., None] | None = None,
    initargs: tuple[Any, ...] = (),
    workers: int = 1,
    pool: concurrent.futures.Executor | None = None,
) -> Iterator[BatchOutput]:
    """``function(*arguments, batch)`` of every batch, in completion order (in order with one worker).

    With several workers the batches run in a :func:`host_pool`, with a bounded look-ahead that keeps
    memory flat; ``pool``: run them in this pool instead (one that several runs share, set up by its
    owner: ``initializer`` is not used then), at most ``2 x workers`` at a time.
    """
    if pool is not None:
        if initializer is not None:
            raise ValueError("a shared pool is set up by its owner: give run_batches a pool or an initializer")
        yield from _in_pool(pool, function, todo, arguments, window=2 * workers)
        return
    if workers == 1:
        if initializer is not None:
            initializer(*initargs)
        for batch in todo:
            yield function(*arguments, batch)
        return
    with host_pool(workers, initializer=initializer, initargs=initargs) as own:
        yield from _in_pool(own, function, todo, arguments, window=2 * workers)


def _in_pool(
    pool: concurrent.futures.Executor,
    function: Callable[..., BatchOutput],
    todo: list[range],
    arguments: tuple[Any, ...],
    *,
    window: int,
) -> Iterator[BatchOutput]:
    """The batches submitted to ``pool``, at most ``window`` at a time, yielded as they finish."""
    queue = iter(todo)
    running = set()
    try:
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
    finally:
        for future in running:  # stopped early (an error, an interrupt): a shared pool drops what is queued
            future.cancel()
