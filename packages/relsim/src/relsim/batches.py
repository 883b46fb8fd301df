"""Crash-safe writing of datasets in batches, for every :class:`relsim.dataset.DatasetFormat`, and the
workspace's rule for every other output file: write beside, replace when complete.

A dataset of N scenes is made batch by batch: the batches are fixed by the caller (scene index ranges),
each is computed by a worker (simulation, sensing, ...) and written in index order, and the file is
synced to disk after every batch, so ``kill -9`` loses at most the batches in flight. ``resume`` reads
the intact scenes of the interrupted file (and of interrupted resumes), keeps every complete batch,
computes the others exactly as an uninterrupted run would, writes a new file beside the old one and
only then replaces it: no step of a resume can lose what the earlier runs made. ``force`` does the same
without keeping anything: the old file stays until the new one is complete. A lock file
(``<dataset>.lock``) keeps two runs from writing one dataset.

On the CPU several worker processes compute batches in parallel (warp runs its CPU kernels on one
thread each); on CUDA one process drives the GPU. Workers exit when their parent dies, however it
dies. ``relsim record`` and ``relprecond make-task`` are both this loop with their own batch function.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import heapq
import json
import multiprocessing
import os
import queue
import signal
import sys
import tempfile
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from relsim.dataset import (
    SHARD_FIELD,
    DatasetFormat,
    DatasetReader,
    DatasetRecoveredWarning,
    DatasetWriteError,
    DatasetWriter,
    holds_nothing,
)

#: What a batch function returns: the encoded scenes [(index, bytes)] and counters to add up.
BatchOutput = tuple[list[tuple[int, bytes]], dict[str, int]]
#: The metadata fields that make a dataset what it is: a resume must find them equal.
IDENTITY_FIELDS = ("config", "scenes_from_sha256", SHARD_FIELD)
#: How often a worker checks that its parent is alive where no parent-death signal exists [s].
PARENT_POLL_SECONDS = 1.0


# --- output files ----------------------------------------------------------------------------------------


def _probe(folder: Path, path: Path, flag: str) -> None:
    """Raise unless a file can be created in ``folder`` (a real try: permissions, read-only mounts, root)."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        raise ValueError(f"{flag}cannot write {path}: folder {folder} is not writable ({error.strerror})") from None


def check_writable(path: Path, *, flag: str = "") -> None:
    """Raise ``ValueError`` (prefixed with ``flag``, e.g. "--out") unless the file ``path`` can be created
    or replaced; for checking outputs before computing anything."""
    path, flag = Path(path), f"{flag}: " if flag else ""
    if path.is_dir():
        raise ValueError(f"{flag}{path} is a directory")
    if not path.parent.is_dir():
        raise ValueError(f"{flag}cannot write {path}: folder {path.parent} does not exist")
    _probe(path.parent, path, flag)


def check_writable_folder(path: Path, *, flag: str = "") -> None:
    """Raise ``ValueError`` unless ``path`` is a writable folder or can be made one (for run folders)."""
    path, flag = Path(path), f"{flag}: " if flag else ""
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag}{path} is a file, not a folder")
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir():
        raise ValueError(f"{flag}cannot make the folder {path}: {existing} is a file")
    _probe(existing, path, flag)


def replace_file(temporary: Path, path: Path) -> None:
    """Rename the complete (synced) file ``temporary`` over ``path`` and sync the folder, so that after a
    crash ``path`` is either the old file or the new one."""
    os.replace(temporary, path)
    with suppress(OSError, AttributeError):  # folders cannot be opened for syncing on some systems
        folder = os.open(Path(path).parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)


@contextmanager
def replace_when_complete(path: Path) -> Iterator[IO[bytes]]:
    """A binary stream to a new file beside ``path`` that replaces ``path`` (synced, atomically) when the
    block completes. On any error the new file is removed and ``path`` stays as it was; a failed write
    (disk full, read-only) raises ``ValueError`` saying so."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        stream = open(temporary, "wb")
    except OSError as error:
        raise ValueError(f"cannot write {path}: {error.strerror}") from None
    try:
        with stream:
            yield stream
            stream.flush()
            os.fsync(stream.fileno())
        replace_file(temporary, path)
    except OSError as error:
        temporary.unlink(missing_ok=True)
        raise ValueError(f"cannot write {path}: {error.strerror or error}; {path} is unchanged") from None
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


# --- datasets --------------------------------------------------------------------------------------------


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


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Hold ``<path>.lock`` (an exclusive flock, released by the system however the run ends) while
    ``path`` is written; a second run is refused. Without flock (Windows) there is no lock."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on Linux or macOS
        yield
        return
    lock = path.with_name(path.name + ".lock")
    while True:
        try:
            descriptor = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise ValueError(f"cannot create the lock file {lock}: {error.strerror}") from None
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(descriptor, 32).decode(errors="replace").strip()
            os.close(descriptor)
            raise ValueError(
                f"another run (process {holder or '?'}) is writing {path}: it holds {lock}; wait for it to finish"
            ) from None
        try:
            current = os.stat(lock).st_ino == os.fstat(descriptor).st_ino
        except FileNotFoundError:
            current = False
        if current:
            break
        os.close(descriptor)  # its holder removed the file after we opened it: lock the one there now
    try:
        with suppress(OSError):
            os.ftruncate(descriptor, 0)
            os.write(descriptor, f"{os.getpid()}\n".encode())
        yield
    finally:
        with suppress(OSError):
            os.unlink(lock)
        os.close(descriptor)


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
    with _locked(path):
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
                    counters["write_us"] = counters.get("write_us", 0) + round((time.perf_counter() - written) * 1e6)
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


# --- worker processes ------------------------------------------------------------------------------------


def _exit_with_parent(parent: int) -> None:
    """Make this worker process exit when ``parent`` dies, even by ``kill -9`` (which runs no cleanup):
    Linux's parent-death signal, and on every system a thread that polls the parent's pid."""
    if sys.platform.startswith("linux"):
        with suppress(OSError, AttributeError):
            pr_set_pdeathsig = 1
            ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent:  # it died before the signal was set up
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_SECONDS)
        os._exit(1)

    threading.Thread(target=watch, name="relsim-parent-watch", daemon=True).start()


def _start_worker(parent: int, initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    """The initializer of every worker process: first tie it to its parent, then the caller's setup."""
    _exit_with_parent(parent)
    if initializer is not None:
        initializer(*initargs)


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

    With several workers the batches run in a :func:`host_pool`, with a bounded look-ahead that keeps
    memory flat.
    """
    if workers == 1:
        if initializer is not None:
            initializer(*initargs)
        for batch in todo:
            yield function(*arguments, batch)
        return
    with host_pool(workers, initializer=initializer, initargs=initargs) as pool:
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


def host_pool(
    workers: int, *, initializer: Callable[..., None] | None = None, initargs: tuple[Any, ...] = ()
) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes (warp and threads do not survive fork), each set up once by
    ``initializer(*initargs)`` and tied to this process: they exit when it dies, however it dies (on
    Linux the signal follows the thread that starts the pool, so start it from one that outlives it)."""
    context = multiprocessing.get_context("spawn")
    setup = (os.getpid(), initializer, initargs)
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker, initargs=setup)
