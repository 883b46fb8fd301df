"""Checking a dataset whole: every record read and every scene decoded, as ``relsim check`` reports it.

:func:`check_dataset` reports damage, gaps, out-of-range and repeated scenes and an unfinished file, for
one file or a sharded dataset; decoding may run in worker processes, with the same report.
"""

from __future__ import annotations

import collections
import concurrent.futures
import itertools
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from relsim.datasets.format import (
    PAIR_FORMAT,
    DatasetFormat,
    DatasetFormatError,
    DatasetRecoveredWarning,
    ForeignDatasetError,
)
from relsim.datasets.manifest import dataset_size
from relsim.datasets.reader import DamagedPart
from relsim.datasets.shards import open_dataset
from relsim.workers import host_pool


@dataclass
class CheckReport:
    """What ``relsim check`` found.

    Attributes:
        ok: the file is complete and undamaged and holds every scene its config names, and no other.
        problems: human-readable findings, empty when ok.
        scenes: intact scenes read.
        expected: scenes the config asks for (None if unknown).
        intact_bytes: end of the intact records from the start of the file (the file size when undamaged).
        file_bytes: file size.
        damaged: the damaged parts (see :class:`DamagedPart`).
        foreign: why the file is not a dataset of the format at all (another format, not MCAP), else None.
    """

    ok: bool
    problems: list[str] = field(default_factory=list)
    scenes: int = 0
    expected: int | None = None
    intact_bytes: int = 0
    file_bytes: int = 0
    damaged: list[DamagedPart] = field(default_factory=list)
    foreign: str | None = None


#: Scenes per piece of work when :func:`check_dataset` decodes in worker processes.
CHECK_CHUNK = 512


def _decode_problems(decode: Callable[[bytes], Any], records: list[tuple[int, bytes]]) -> list[tuple[int, str | None]]:
    """Each record's index and why ``decode`` (a format's) refuses it (None: it does not)."""
    problems: list[tuple[int, str | None]] = []
    for index, data in records:
        try:
            decode(data)
            problems.append((index, None))
        except ValueError as error:
            problems.append((index, f"scene {index}: {error}"))
    return problems


def _decoded(format: DatasetFormat, records: Iterator[tuple[int, bytes]], workers: int) -> Iterator[tuple[int, str | None]]:
    """:func:`_decode_problems` of every record, in order; with several workers in a process pool (a few
    pieces of work ahead, so that memory stays flat)."""
    chunks = iter(lambda: list(itertools.islice(records, CHECK_CHUNK)), [])
    if workers <= 1:
        for chunk in chunks:
            yield from _decode_problems(format.decode, chunk)
        return
    with host_pool(workers) as pool:
        running: collections.deque[concurrent.futures.Future] = collections.deque()
        for chunk in chunks:
            # The format's decode function travels by name (its message class is built at run time).
            running.append(pool.submit(_decode_problems, format.decode, chunk))
            if len(running) >= 2 * workers:
                yield from running.popleft().result()
        while running:
            yield from running.popleft().result()


def check_dataset(path: Path, *, format: DatasetFormat = PAIR_FORMAT, workers: int = 1) -> CheckReport:
    """Read every record of the dataset ``path`` (a file, a manifest or a folder) as its reader does (CRCs
    and digests checked), decode every scene (in ``workers`` processes; the same report with any number),
    and report damage, gaps, out-of-range and repeated scenes, and an unfinished file."""
    path = Path(path)
    report = CheckReport(ok=False, file_bytes=dataset_size(path))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DatasetRecoveredWarning)
            reader = open_dataset(path, format=format)
    except ForeignDatasetError as error:  # not damage: a file of another kind
        report.problems.append(str(error))
        report.foreign = str(error)
        return report
    except ValueError as error:
        report.problems.append(str(error))
        return report
    indices = []
    with reader:
        report.intact_bytes, report.damaged = reader.intact_bytes, reader.damaged
        report.problems += [part.describe() for part in reader.damaged]
        workers = max(1, min(workers, -(-len(reader) // CHECK_CHUNK)))  # a pool only where there is work for it
        for index, problem in _decoded(format, reader.iter_raw(), workers):
            if problem is None:
                indices.append(index)
            else:
                report.problems.append(problem)
        try:
            _ = reader.config  # the writers' configs are JSON objects: one that is not is damage
        except DatasetFormatError as error:
            report.problems.append(str(error))
        if reader.duplicates:
            report.problems.append(f"{len(reader.duplicates)} scene indices appear more than once: {_shown(reader.duplicates)}")
        report.expected = reader.expected
        expected = reader.expected_indices
    report.scenes = len(indices)
    if expected is not None:
        outside = [index for index in indices if index not in expected]
        if outside:
            span = f"{expected.start}..{expected.stop - 1}"
            report.problems.append(f"{len(outside)} scene indices are outside the config's {span}: {_shown(outside)}")
        missing = sorted(set(expected) - set(indices))
        if missing:
            report.problems.append(f"{len(missing)} of {report.expected} scenes are missing: {_shown(missing)}")
    report.ok = not report.problems
    return report


def _shown(indices: Sequence[int], count: int = 10) -> str:
    return ", ".join(map(str, indices[:count])) + (" ..." if len(indices) > count else "")
