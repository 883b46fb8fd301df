"""Reading one dataset file: random and batched access to its scenes, every record checked once.

Opening reads the file once through :mod:`relsim.datasets.scan`; the scenes it returns are bit for bit
what was written, and every damaged or missing part is listed in :attr:`DatasetReader.damaged`
(see docs/design/datasets.md). :func:`relsim.datasets.shards.open_dataset` also opens sharded datasets.
"""

from __future__ import annotations

import bisect
import json
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import IO, Any

from mcap.records import Channel, Message, Metadata, Schema

from relsim.datasets.format import (
    DIGEST_FIELD,
    PAIR_FORMAT,
    SCENE_TIME_NS,
    DatasetDamagedError,
    DatasetFormat,
    DatasetFormatError,
    DatasetRecoveredWarning,
    ForeignDatasetError,
    metadata_digest,
    registered_formats,
    shard_range,
)
from relsim.datasets.manifest import dataset_files, is_sharded
from relsim.datasets.scan import (
    MAGIC,
    BadRecord,
    ScanLayout,
    ScanUnit,
    chunk_records,
    merged_ranges,
    message_record,
    read_layout,
)


def _sealed_copy(record: Metadata) -> bool | None:
    """Whether a metadata record's digest matches (None: it has no digest, as files before digests)."""
    digest = record.metadata.get(DIGEST_FIELD)
    return None if digest is None else digest == metadata_digest(record.name, record.metadata)


def holds_nothing(path: Path, format: DatasetFormat = PAIR_FORMAT) -> bool:
    """Whether ``path`` is an MCAP file of ``format`` (or the start of one) cut off before its metadata
    and its first scene, as a writer killed in its first milliseconds leaves it: nothing there to keep."""
    try:
        with open(path, "rb") as file:
            head = file.read(len(MAGIC))
            if len(head) < len(MAGIC):
                return MAGIC.startswith(head)
            layout = read_layout(file, Path(path), [])
    except (OSError, ValueError):
        return False
    channels = layout.of_kind(Channel).values()
    return not layout.metadata and not layout.units and all(c.topic == format.topic for c in channels)


def detect_format(path: Path) -> DatasetFormat:
    """The registered format of the MCAP file ``path``, from its metadata records (read in a stream, so
    unfinished files work too); raises :class:`DatasetFormatError` for MCAP files of no known format."""
    path = Path(path)
    if is_sharded(path):
        return detect_format(dataset_files(path)[0])
    formats = registered_formats()
    try:
        with open(path, "rb") as file:
            layout = read_layout(file, path, list(formats), metadata_only=True)
    except OSError as error:
        raise ValueError(f"cannot read {path}: {error.strerror}") from None
    for _, _, record in layout.metadata:
        if record.name in formats and _sealed_copy(record) is not False:
            return formats[record.name]
    names = [record.name for _, _, record in layout.metadata]
    known = ", ".join(f"{f.name} ('{name}')" for name, f in formats.items())
    raise DatasetFormatError(f"{path} is an MCAP file of no known dataset format (metadata {names}; known: {known})")


def _check_schema(schema: Schema | None, path: Path, format: DatasetFormat, version: int) -> None:
    expected = format.message_name_of(version)
    if schema is None or schema.name != expected or schema.encoding != "protobuf":
        name = None if schema is None else schema.name
        raise DatasetFormatError(f"{path}: topic {format.topic} has schema {name!r}, expected {expected!r}")


@dataclass(frozen=True)
class DamagedPart:
    """A part of a dataset file that could not be read, or is missing.

    Attributes:
        offset, end: the damaged bytes ``[offset, end)`` (``offset == end`` for a file that just stops).
        scenes: the scene indices lost there (between the intact scenes around it; at the end of the file,
            up to the config's scene count); empty where no scene was lost (a damaged metadata copy or
            summary, bytes after the end).
        reason: what is wrong, for people.
    """

    offset: int
    end: int
    scenes: range
    reason: str
    file: str = ""  # the shard it is in, for a sharded dataset

    @property
    def where(self) -> str:
        where = f"bytes {self.offset:,}..{self.end:,}" if self.end > self.offset else f"at byte {self.offset:,}"
        return f"{self.file}, {where}" if self.file else where

    def describe(self) -> str:
        lost = f"; scenes {self.scenes.start}..{self.scenes.stop - 1} lost" if self.scenes else "; no scene lost"
        return f"{self.where}: {self.reason}{lost}"


class DatasetReader:
    """Random and batched access to the scenes of a dataset (default: a relsim pair dataset).

    ``len(reader)`` scenes; ``reader[i]`` is the i-th scene in index order (for a complete dataset that
    is scene index i); ``reader.indices`` lists the scene indices present. Records are what the format
    decodes (for pairs: :class:`SceneRecord`). Opening reads and checks every record once (see
    docs/design/datasets.md); ``reader.damaged`` lists what could not be read (:class:`DamagedPart`) and
    ``reader.recovered`` says whether there is any, in which case a :class:`DatasetRecoveredWarning`
    was issued; ``reader.duplicates`` lists scene indices found more than once (the first copy is read).
    """

    def __init__(self, path: Path, *, format: DatasetFormat = PAIR_FORMAT) -> None:
        self.path = Path(path)
        self.format = format
        if not self.path.is_file():
            raise ValueError(f"{self.path} does not exist or is not a file")
        try:
            self._file: IO[bytes] = open(self.path, "rb")
        except OSError as error:
            raise ValueError(f"cannot read {self.path}: {error.strerror}") from None
        self._cached: tuple[ScanUnit, dict[int, bytes]] | None = None
        try:
            self._open()
            if self.recovered:
                self._warn()
        except BaseException:  # warnings may be errors too
            self._file.close()
            raise

    def _warn(self) -> None:
        lost = sum(len(part.scenes) for part in self.damaged)
        more = f"; and {len(self.damaged) - 1} more damaged parts" if len(self.damaged) > 1 else ""
        warnings.warn(
            f"{self.path} is incomplete or damaged ({self.damaged[0].reason}{more}); read its {len(self.indices)} intact "
            f"scenes, {lost} scenes lost. `{self.format.checker} {self.path}` tells more; "
            f"`{self.format.writer} --resume` completes it.",
            DatasetRecoveredWarning,
            stacklevel=3,
        )

    def _open(self) -> None:
        try:
            layout = read_layout(self._file, self.path, [self.format.metadata_name])
        except OSError as error:
            raise ValueError(f"cannot read {self.path}: {error.strerror}") from None
        self.metadata = self._choose_metadata(layout)
        channels = {cid: c for cid, c in layout.of_kind(Channel).items() if c.topic == self.format.topic}
        if not channels and any(unit.messages for unit in layout.units):
            raise DatasetFormatError(f"{self.path}: not a {self.format.name} (no {self.format.topic} topic)")
        schemas = layout.of_kind(Schema)
        for channel in channels.values():
            _check_schema(schemas.get(channel.schema_id), self.path, self.format, self.schema_version)
        self._channels = set(channels)
        self._units, self.duplicates = _index_units(layout.units, self._channels)
        self._in_order = all(a.last < b.first for a, b in pairwise(self._units))
        self._starts = [unit.first for unit in self._units]
        self.indices: list[int] = sorted(i for unit in self._units for i in unit.indices)
        self.intact_bytes = min([layout.intact_bytes, *(start for start, _, _ in layout.damage)])  # damaged metadata too
        self.damaged = self._damaged_parts(layout)
        self.recovered = bool(self.damaged)

    def _choose_metadata(self, layout: ScanLayout) -> dict[str, str]:
        """The first copy of the format's metadata record whose digest matches; the other copies that do
        not match become damage. Only files without any sealed copy (written before the digests) are read
        from an unsealed copy: in a sealed file an unsealed copy is one whose digest field got damaged."""
        name = self.format.metadata_name

        def foreign(record: Any) -> bool:  # the digest covers the name: an intact record of another format
            return record.name != name and _sealed_copy(record) is True

        # A record of another name whose digest does not match is a copy whose name got damaged.
        copies = [
            (start, end, r, _sealed_copy(r))
            for start, end, r in layout.metadata
            if r.name == name or (DIGEST_FIELD in r.metadata and not foreign(r))
        ]
        sealed_file = any(sealed is not None for *_, sealed in copies)
        chosen = None
        for start, end, record, sealed in copies:
            usable = sealed is True or (sealed is None and not sealed_file)
            if usable and record.name == name and chosen is None:
                chosen = {k: v for k, v in record.metadata.items() if k != DIGEST_FIELD}
            elif not usable:
                layout.damage.append((start, end, "a copy of the metadata record is damaged: its digest does not match"))
        if chosen is None and copies:
            raise DatasetDamagedError(
                f"{self.path}: every copy of its '{name}' metadata record is damaged, so how the file was made is unknown; "
                f"re-make it with `{self.format.writer}`"
            )
        if chosen is None:
            others = [record.name for _, _, record in layout.metadata]
            other = next((f for f in registered_formats().values() if f.metadata_name in others), None)
            hint = f": it is a {other.name}" if other is not None else ""
            if other is None and others:
                hint = f": its metadata record is {others[0]!r}" + (
                    " (a relprecond task dataset?)" if others[0] == "relprecond" else ""
                )
            raise ForeignDatasetError(
                f"{self.path} is an MCAP file but not a {self.format.name} (no '{name}' metadata record){hint}"
            )
        version = chosen.get("schema_version")
        readable = [self.format.schema_version, *self.format.older_versions]
        if version not in {str(v) for v in readable}:
            shown = ", ".join(str(v) for v in sorted(readable))
            raise DatasetFormatError(
                f"{self.path} has {self.format.name} schema version {version}; this version reads {shown} "
                f"(re-make it with `{self.format.writer}`, or read it with the version that wrote it)"
            )
        return chosen

    @property
    def schema_version(self) -> int:
        """The schema version the file was written with (this code's, or an older one it reads)."""
        return int(self.metadata["schema_version"])

    def _damaged_parts(self, layout: ScanLayout) -> list[DamagedPart]:
        """Each damaged byte range and the scenes lost there: those between the intact scenes around it."""
        by_offset = sorted(self._units, key=lambda unit: unit.offset)
        offsets = [unit.offset for unit in by_offset]
        expected = self.expected_indices
        parts = []
        for start, end, reason in merged_ranges(layout.damage):
            position = bisect.bisect_left(offsets, start)
            before = by_offset[position - 1] if position > 0 else None
            after = next((unit for unit in by_offset[position:] if unit.offset >= end), None)
            low = before.last + 1 if before is not None else (expected.start if expected is not None else 0)
            high = after.first if after is not None else (expected.stop if expected is not None else low)
            parts.append(DamagedPart(start, end, range(low, max(low, high)), reason))
        return parts

    @property
    def config(self) -> dict[str, Any]:
        """The config the dataset was made with."""
        try:
            config = json.loads(self.metadata["config"])
        except KeyError:
            raise DatasetFormatError(f"{self.path}: its metadata record lacks the field 'config'") from None
        except json.JSONDecodeError as error:
            raise DatasetFormatError(f"{self.path}: its metadata field 'config' is not JSON ({error.msg})") from None
        if not isinstance(config, dict):
            raise DatasetFormatError(f"{self.path}: its metadata field 'config' is not a JSON object")
        return config

    @property
    def expected_indices(self) -> range | None:
        """The scene indices this file should hold: the config's ``0..scenes-1``, or a shard's part of
        them (None when the config does not say, or there is no config)."""
        shard = shard_range(self.metadata, self.path)
        if shard is not None:
            return shard
        try:
            scenes = self.config.get("scenes")
        except DatasetFormatError:
            return None
        return range(scenes) if isinstance(scenes, int) and not isinstance(scenes, bool) else None

    @property
    def expected(self) -> int | None:
        """How many scenes this file should hold (see :attr:`expected_indices`)."""
        indices = self.expected_indices
        return None if indices is None else len(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, position: int) -> Any:
        if not -len(self) <= position < len(self):
            raise IndexError(f"scene position {position} out of range for {len(self)} scenes")
        return self.scene(self.indices[position])

    def _unit_of(self, index: int) -> ScanUnit | None:
        if self._in_order:
            position = bisect.bisect_right(self._starts, index) - 1
            candidates = self._units[position : position + 1] if position >= 0 else []
        else:
            candidates = self._units
        return next((unit for unit in candidates if index in unit.indices), None)

    def _unit_scenes(self, unit: ScanUnit) -> dict[int, bytes]:
        """The scenes of one unit, read and checked again (the file may have changed since it was opened)."""
        if self._cached is not None and self._cached[0] is unit:
            return self._cached[1]
        self._file.seek(unit.offset)
        data = self._file.read(unit.end - unit.offset)
        try:
            if len(data) != unit.end - unit.offset:
                raise BadRecord("the file is shorter than when it was opened")
            if unit.checked:
                records = chunk_records(data[9:], unit.offset)
            else:
                records = [message_record(data[9:], unit.offset)]
            found = {
                r.log_time // SCENE_TIME_NS: r.data for r in records if isinstance(r, Message) and r.channel_id in self._channels
            }
            scenes = {index: found[index] for index in unit.indices}
        except (BadRecord, KeyError) as error:
            raise DatasetDamagedError(
                f"{self.path}: the record at byte {unit.offset} cannot be read any more ({error}); the file changed after "
                "it was opened"
            ) from None
        self._cached = (unit, scenes)
        return scenes

    def raw(self, index: int) -> bytes:
        """The encoded message of scene ``index``."""
        unit = self._unit_of(index)
        if unit is not None:
            return self._unit_scenes(unit)[index]
        part = next((p for p in self.damaged if index in p.scenes), None)
        if part is not None:
            raise DatasetDamagedError(
                f"{self.path}: scene {index} was lost in a damaged part, scenes {part.scenes.start}..{part.scenes.stop - 1} "
                f"at {part.where}: {part.reason}; `{self.format.checker} {self.path}` lists every damaged part"
            )
        raise KeyError(f"scene {index} is not in {self.path}")

    def scene(self, index: int) -> Any:
        """The record of the scene with dataset index ``index``."""
        return self.format.decode(self.raw(index))

    def iter_raw(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, bytes]]:
        """(index, encoded message) of positions ``start..stop`` in order, one pass over the file."""
        chosen = self.indices[start:stop]
        if not chosen:
            return
        if not self._in_order:  # scenes out of order in the file: one lookup each
            for index in chosen:
                yield index, self.raw(index)
            return
        low, high = chosen[0], chosen[-1]
        wanted = None if len(chosen) == len(self.indices) else set(chosen)
        for unit in self._units[max(0, bisect.bisect_right(self._starts, low) - 1) :]:
            if unit.first > high:
                break
            if unit.last < low:
                continue
            scenes = self._unit_scenes(unit)
            for index in unit.indices:
                if low <= index <= high and (wanted is None or index in wanted):
                    yield index, scenes[index]

    def __iter__(self) -> Iterator[Any]:
        for _, data in self.iter_raw():
            yield self.format.decode(data)

    def iter_batches(self, batch_size: int, *, start: int = 0, stop: int | None = None) -> Iterator[list[Any]]:
        """Scenes in lists of ``batch_size`` (the last may be shorter), in index order."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        batch: list[Any] = []
        for _, data in self.iter_raw(start, stop):
            batch.append(self.format.decode(data))
            if len(batch) == batch_size:
                yield batch
                batch = []
        if batch:
            yield batch

    def position_of(self, index: int) -> int:
        """Position of scene ``index`` in this file."""
        position = bisect.bisect_left(self.indices, index)
        if position == len(self.indices) or self.indices[position] != index:
            raise KeyError(f"scene {index} is not in {self.path}")
        return position

    def messages(self, topics: Sequence[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time [ns], raw bytes) of the scene messages (the only ones a dataset holds), if
        ``topics`` is None or names the format's topic."""
        if topics is None or self.format.topic in topics:
            for index, data in self.iter_raw():
                yield self.format.topic, index * SCENE_TIME_NS, data

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> DatasetReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _index_units(units: list[ScanUnit], channels: set[int]) -> tuple[list[ScanUnit], list[int]]:
    """The units holding scenes of ``channels``, sorted by first scene, with their scene indices set
    (a range when contiguous); and the indices that appear more than once (only the first copy is kept)."""
    kept: list[ScanUnit] = []
    duplicates: list[int] = []
    seen: set[int] | None = None  # built only once scenes come out of order (never for this writer's files)
    highest = -1
    for unit in units:
        indices = [index for channel, index in unit.messages if channel in channels]
        if not indices:
            continue
        if seen is None and (indices[0] <= highest or any(b <= a for a, b in pairwise(indices))):
            seen = {index for earlier in kept for index in earlier.indices}
        fresh = indices
        if seen is not None:
            fresh = []
            for index in indices:
                (duplicates if index in seen else fresh).append(index)
                seen.add(index)
        if fresh:
            contiguous = fresh == list(range(fresh[0], fresh[0] + len(fresh)))
            unit.indices = range(fresh[0], fresh[-1] + 1) if contiguous else sorted(fresh)
            highest = max(highest, max(fresh))
            kept.append(unit)
    kept.sort(key=lambda unit: unit.first)
    return kept, duplicates
