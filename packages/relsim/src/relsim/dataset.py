"""relsim datasets: MCAP files of protobuf messages, one per scene, in a :class:`DatasetFormat`.

relsim's own format (:data:`PAIR_FORMAT`) holds ``relsim.v1.PairScene`` messages; other packages define
formats of their own (relprecond's task scenes) and use the same writer, reader and checks, so every
dataset of the workspace has the same layout, crash safety and damage handling.

Layout: one topic (``/relsim/scenes`` for pairs); a scene's log time is its index in seconds (so viewers
show scenes on a timeline and the chunk index gives random access); zstd chunks of 128 KiB; a metadata
record (``relsim`` for pairs) with the schema version, the full config, package versions and the
source revision. The writer closes and fsyncs a chunk after every batch, so a crash loses at most the
batch in flight.

The reader opens complete files through the MCAP summary (random access by scene index). A file
without a valid summary (a crash, a truncation, a damaged chunk) is read with the stream reader up to
the damage, with a :class:`DatasetRecoveredWarning`; ``relsim check`` says what is damaged.
"""

from __future__ import annotations

import bisect
import json
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from relsim.physics import Effect
from relsim.scenes import PairScene
from relsim.schema import SCENE_MESSAGE, SCHEMA_VERSION, PairSceneMessage, decode_scene, encode_scene

CHUNK_SIZE = 128 * 1024
_NS = 1_000_000_000  # log time of scene i: i seconds


class DatasetRecoveredWarning(UserWarning):
    """A damaged or unfinished dataset was read up to the damage."""


class DatasetDamagedError(ValueError):
    """A requested scene lies in a damaged part of the file."""


class DatasetFormatError(ValueError):
    """The file is not a relsim dataset of this schema version (foreign, or written by another version)."""


@dataclass(frozen=True)
class SceneRecord:
    """A scene and its effects, ``effects[i]`` for ``scene.actions[i]``."""

    scene: PairScene
    effects: list[Effect]


@dataclass(frozen=True)
class DatasetFormat:
    """What a kind of dataset holds and how its messages are made and read.

    Attributes:
        name: what to call such files in messages ("relsim pair dataset").
        topic: the MCAP topic of the scene messages.
        metadata_name: name of the metadata record (with "schema_version", "config", ...).
        schema_version: the version this code writes and reads.
        message_class: the protobuf message class (its descriptor is embedded in every file).
        encode: record -> (scene index, message bytes).
        decode: message bytes -> record; raises ``ValueError`` on a damaged message.
        writer: the command that writes such files (for messages: "relsim record").
    """

    name: str
    topic: str
    metadata_name: str
    schema_version: int
    message_class: type
    encode: Callable[[Any], tuple[int, bytes]]
    decode: Callable[[bytes], Any]
    writer: str

    @property
    def message_name(self) -> str:
        """Full name of the protobuf message (the MCAP schema name)."""
        return self.message_class.DESCRIPTOR.full_name


def _encode_pair(record: SceneRecord) -> tuple[int, bytes]:
    return record.scene.index, encode_scene(record.scene, record.effects)


def _decode_pair(data: bytes) -> SceneRecord:
    return SceneRecord(*decode_scene(data))


#: relsim's pair scenes (``relsim record``).
PAIR_FORMAT = DatasetFormat(
    name="relsim pair dataset",
    topic="/relsim/scenes",
    metadata_name="relsim",
    schema_version=SCHEMA_VERSION,
    message_class=PairSceneMessage,
    encode=_encode_pair,
    decode=_decode_pair,
    writer="relsim record",
)
assert PAIR_FORMAT.message_name == SCENE_MESSAGE
#: The pair format's topic and metadata record name.
TOPIC, METADATA = PAIR_FORMAT.topic, PAIR_FORMAT.metadata_name

_FORMATS: dict[str, DatasetFormat] = {PAIR_FORMAT.metadata_name: PAIR_FORMAT}


def register_format(dataset_format: DatasetFormat) -> None:
    """Make ``dataset_format`` known to :func:`detect_format` (packages call this when imported)."""
    known = _FORMATS.get(dataset_format.metadata_name)
    if known is not None and known is not dataset_format and known.topic != dataset_format.topic:
        raise ValueError(f"a dataset format with metadata record {dataset_format.metadata_name!r} is registered already")
    _FORMATS[dataset_format.metadata_name] = dataset_format


def detect_format(path: Path) -> DatasetFormat:
    """The registered format of the MCAP file ``path``, from its metadata records (read in a stream, so
    unfinished files work too); raises :class:`DatasetFormatError` for MCAP files of no known format."""
    path = Path(path)
    names = []
    try:
        with open(path, "rb") as stream:
            if stream.read(8) != b"\x89MCAP0\r\n":
                raise DatasetFormatError(f"{path} is not an MCAP file (bad magic)")
            stream.seek(0)
            for record in StreamReader(stream, validate_crcs=True).records:
                if isinstance(record, Metadata):
                    if record.name in _FORMATS:
                        return _FORMATS[record.name]
                    names.append(record.name)
                elif isinstance(record, (Message, Chunk)):
                    break  # metadata comes before the first chunk
    except OSError as error:
        raise ValueError(f"cannot read {path}: {error.strerror}") from None
    except McapError:
        pass  # damaged before any known metadata record
    known = ", ".join(f"{f.name} ('{name}')" for name, f in _FORMATS.items())
    raise DatasetFormatError(f"{path} is an MCAP file of no known dataset format (metadata {names}; known: {known})")


class DatasetWriter:
    """Writes scenes in index order to a new MCAP file.

    Args:
        path: the file to create (it must not exist, unless ``overwrite``).
        metadata: string fields of the format's metadata record (schema version added).
        format: the kind of dataset (default: relsim's pair scenes).
    """

    def __init__(
        self, path: Path, *, metadata: dict[str, str], overwrite: bool = False, format: DatasetFormat = PAIR_FORMAT
    ) -> None:
        self.path = Path(path)
        self.format = format
        try:
            self._stream: IO[bytes] = open(self.path, "wb" if overwrite else "xb")
        except FileExistsError:
            raise ValueError(f"{self.path} exists") from None
        except OSError as error:
            raise ValueError(f"cannot write {self.path}: {error.strerror}") from None
        self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="relsim")
        schema = self._writer.register_schema(
            name=format.message_name,
            encoding="protobuf",
            data=build_file_descriptor_set(format.message_class).SerializeToString(),
        )
        version = str(format.schema_version)
        self._channel = self._writer.register_channel(format.topic, "protobuf", schema, {"schema_version": version})
        self._writer.add_metadata(format.metadata_name, {"schema_version": version, **metadata})
        self.count = 0
        self._closed = False
        self.sync()  # from here on the file is a readable (empty) dataset, whatever happens

    def write(self, record: Any) -> None:
        """Write one record of the format (for pairs a :class:`SceneRecord`)."""
        self.write_encoded(*self.format.encode(record))

    def write_encoded(self, index: int, data: bytes) -> None:
        """Write an already encoded scene (from :func:`relsim.schema.encode_scene`)."""
        self._writer.add_message(self._channel, log_time=index * _NS, data=data, publish_time=index * _NS, sequence=index)
        self.count += 1

    def sync(self) -> None:
        """Close the chunk in progress and force it to disk: everything written so far survives a crash."""
        self._writer.flush()
        os.fsync(self._stream.fileno())

    def close(self) -> None:
        """Write the summary and close the file."""
        if not self._closed:
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
            self._stream.close()
            self._closed = True

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _metadata_of(records: Sequence[Metadata], path: Path, format: DatasetFormat) -> dict[str, str]:
    for record in records:
        if record.name == format.metadata_name:
            metadata = dict(record.metadata)
            version = metadata.get("schema_version")
            if version != str(format.schema_version):
                raise DatasetFormatError(
                    f"{path} has {format.name} schema version {version}; this version reads {format.schema_version} "
                    f"(re-make it with `{format.writer}`, or read it with the version that wrote it)"
                )
            return metadata
    others = [record.name for record in records]
    other = next((f for f in _FORMATS.values() if f.metadata_name in others), None)
    hint = f": it is a {other.name}" if other is not None else ""
    raise DatasetFormatError(
        f"{path} is an MCAP file but not a {format.name} (no '{format.metadata_name}' metadata record){hint}"
    )


def _check_schema(schema: Schema | None, path: Path, format: DatasetFormat) -> None:
    if schema is None or schema.name != format.message_name or schema.encoding != "protobuf":
        name = None if schema is None else schema.name
        raise DatasetFormatError(f"{path}: topic {format.topic} has schema {name!r}, expected {format.message_name!r}")


class DatasetReader:
    """Random and batched access to the scenes of a dataset (default: a relsim pair dataset).

    ``len(reader)`` scenes; ``reader[i]`` is the i-th scene in index order (for a complete dataset that
    is scene index i); ``reader.indices`` lists the scene indices present. Records are what the format
    decodes (for pairs: :class:`SceneRecord`).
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
        if self._file.read(8) != b"\x89MCAP0\r\n":
            self._file.close()
            raise ValueError(f"{self.path} is not an MCAP file (bad magic)")
        self._file.seek(0)
        self.recovered = False
        self._cache: dict[int, bytes] = {}
        self._cached_chunk: tuple[Any, dict[int, bytes]] | None = None
        try:
            self._open_indexed()
        except DatasetFormatError:
            self._file.close()
            raise
        except Exception as error:  # any damage (truncation, bad CRC, no summary): read the intact prefix
            try:
                self._open_recovering(error)
            except DatasetFormatError:
                self._file.close()
                raise

    def _open_indexed(self) -> None:
        reader = make_reader(self._file)
        summary = reader.get_summary()
        if summary is None:
            raise McapError("no summary section")
        self.metadata = _metadata_of(list(reader.iter_metadata()), self.path, self.format)
        topic = self.format.topic
        channel = next((c for c in summary.channels.values() if c.topic == topic), None)
        if channel is None:
            raise DatasetFormatError(f"{self.path}: not a {self.format.name} (no {topic} topic)")
        _check_schema(summary.schemas.get(channel.schema_id), self.path, self.format)
        self._reader = reader
        # Scenes are written in index order, so chunks cover disjoint, increasing index ranges.
        self._chunks = sorted(summary.chunk_indexes, key=lambda c: c.message_start_time)
        self._chunk_starts = [c.message_start_time // _NS for c in self._chunks]
        count = summary.statistics.channel_message_counts.get(channel.id, 0) if summary.statistics else 0
        times = [(c.message_start_time, c.message_end_time) for c in self._chunks]
        if count and times and times[0][0] == 0 and max(t[1] for t in times) == (count - 1) * _NS:
            self.indices = list(range(count))  # the normal case: scenes 0..N-1 in order
        else:
            self.indices = sorted(index for chunk in self._chunks for index in self._chunk_scenes(chunk))

    def _open_recovering(self, cause: Exception) -> None:
        self._file.seek(0)
        metadata, schema, channel_schema = [], {}, {}
        error: Exception | None = None
        try:
            for record in StreamReader(self._file, validate_crcs=True).records:
                if isinstance(record, Metadata):
                    metadata.append(record)
                elif isinstance(record, Schema):
                    schema[record.id] = record
                elif isinstance(record, Channel):
                    channel_schema[record.id] = record
                elif isinstance(record, Message):
                    channel = channel_schema.get(record.channel_id)
                    if channel is not None and channel.topic == self.format.topic:
                        self._cache[record.log_time // _NS] = record.data
        except Exception as exc:  # any damage ends the intact prefix
            error = exc
        self.metadata = _metadata_of(metadata, self.path, self.format)
        for channel in channel_schema.values():
            if channel.topic == self.format.topic:
                _check_schema(schema.get(channel.schema_id), self.path, self.format)
        self.indices = sorted(self._cache)
        self.recovered = True
        reason = error or cause
        warnings.warn(
            f"{self.path} is incomplete or damaged ({type(reason).__name__}: {reason}); read the {len(self.indices)} intact "
            f"scenes before the damage. `relsim check` tells more; `{self.format.writer} --resume` completes it.",
            DatasetRecoveredWarning,
            stacklevel=3,
        )

    @property
    def config(self) -> dict[str, Any]:
        """The config the dataset was made with."""
        return json.loads(self.metadata["config"])

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, position: int) -> Any:
        if not -len(self) <= position < len(self):
            raise IndexError(f"scene position {position} out of range for {len(self)} scenes")
        return self.scene(self.indices[position])

    def _chunk_scenes(self, chunk: Any) -> dict[int, bytes]:
        """Scenes of one chunk; raises DatasetDamagedError if the chunk cannot be read."""
        if self._cached_chunk is not None and self._cached_chunk[0] is chunk:
            return self._cached_chunk[1]
        try:
            scenes = {
                message.log_time // _NS: message.data
                for _, _, message in self._reader.iter_messages(
                    topics=[self.format.topic], starting_at=chunk.message_start_time, ending_before=chunk.message_end_time + 1
                )
            }
        except Exception as error:
            first, last = chunk.message_start_time // _NS, chunk.message_end_time // _NS
            raise DatasetDamagedError(
                f"{self.path}: the chunk at byte {chunk.chunk_start_offset} (scenes {first}..{last}) is damaged "
                f"({type(error).__name__}: {error}); `relsim check` lists every damaged part"
            ) from None
        self._cached_chunk = (chunk, scenes)
        return scenes

    def raw(self, index: int) -> bytes:
        """The encoded message of scene ``index``."""
        if self.recovered:
            try:
                return self._cache[index]
            except KeyError:
                raise KeyError(f"scene {index} is not in {self.path}") from None
        position = bisect.bisect_right(self._chunk_starts, index) - 1
        if position >= 0:
            data = self._chunk_scenes(self._chunks[position]).get(index)
            if data is not None:
                return data
        raise KeyError(f"scene {index} is not in {self.path}")

    def scene(self, index: int) -> Any:
        """The record of the scene with dataset index ``index``."""
        return self.format.decode(self.raw(index))

    def iter_raw(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, bytes]]:
        """(index, encoded message) of positions ``start..stop`` in order, one pass over the file."""
        chosen = self.indices[start:stop]
        if not chosen:
            return
        if self.recovered:
            for index in chosen:
                yield index, self._cache[index]
            return
        wanted = set(chosen)
        for chunk in self._chunks:
            if chunk.message_end_time < chosen[0] * _NS or chunk.message_start_time > chosen[-1] * _NS:
                continue
            try:
                scenes = self._chunk_scenes(chunk)
            except DatasetDamagedError as error:
                warnings.warn(f"{error}; skipping its scenes", DatasetRecoveredWarning, stacklevel=2)
                continue
            for index in sorted(scenes):
                if index in wanted:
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
        """(topic, log time [ns], raw bytes) of every message, optionally of the given topics only."""
        if self.recovered:
            for index in self.indices:
                if topics is None or self.format.topic in topics:
                    yield self.format.topic, index * _NS, self._cache[index]
            return
        for _, channel, message in self._reader.iter_messages(topics=list(topics) if topics is not None else None):
            yield channel.topic, message.log_time, message.data

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> DatasetReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class CheckReport:
    """What ``relsim check`` found.

    Attributes:
        ok: the file is complete and undamaged and holds every scene its config names.
        problems: human-readable findings, empty when ok.
        scenes: intact scenes read.
        expected: scenes the config asks for (None if unknown).
        intact_bytes: offset of the end of the last intact record.
        file_bytes: file size.
    """

    ok: bool
    problems: list[str] = field(default_factory=list)
    scenes: int = 0
    expected: int | None = None
    intact_bytes: int = 0
    file_bytes: int = 0


def check_dataset(path: Path, *, format: DatasetFormat = PAIR_FORMAT) -> CheckReport:
    """Read every record of ``path`` with CRC checks and report damage, gaps and an unfinished file.

    A file with a summary is checked chunk by chunk (a damaged chunk does not hide the ones after it);
    one without (an unfinished recording) is read up to the first damage."""
    report = _check_indexed(Path(path), format)
    return report if report is not None else _check_stream(Path(path), format)


def _check_indexed(path: Path, format: DatasetFormat) -> CheckReport | None:
    """The chunk-by-chunk check, or None when the file has no usable summary."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetRecoveredWarning)
        try:
            reader = DatasetReader(path, format=format)
        except ValueError:
            return None
    with reader:
        if reader.recovered:
            return None
        report = CheckReport(ok=False, file_bytes=path.stat().st_size, intact_bytes=path.stat().st_size)
        indices = []
        for chunk in reader._chunks:
            try:
                scenes = reader._chunk_scenes(chunk)
            except DatasetDamagedError as error:
                report.problems.append(str(error).split(": ", 1)[1])
                continue
            for index, data in scenes.items():
                try:
                    format.decode(data)
                    indices.append(index)
                except ValueError as error:
                    report.problems.append(f"scene {index}: {error}")
        report.expected = int(reader.config["scenes"])
    _finish_report(report, indices)
    return report


def _finish_report(report: CheckReport, indices: list[int]) -> None:
    report.scenes = len(indices)
    duplicates = len(indices) - len(set(indices))
    if duplicates:
        report.problems.append(f"{duplicates} scene indices appear more than once")
    if report.expected is not None:
        missing = sorted(set(range(report.expected)) - set(indices))
        if missing:
            shown = ", ".join(map(str, missing[:10])) + (" ..." if len(missing) > 10 else "")
            report.problems.append(f"{len(missing)} of {report.expected} scenes are missing: {shown}")
    report.ok = not report.problems


def _check_stream(path: Path, format: DatasetFormat) -> CheckReport:
    """Read the records in order up to the first damage."""
    report = CheckReport(ok=False, file_bytes=path.stat().st_size if path.is_file() else 0)
    if not path.is_file():
        report.problems.append(f"{path} does not exist")
        return report
    metadata, indices, decode_errors = [], [], []
    ended = False
    with open(path, "rb") as stream:
        if stream.read(8) != b"\x89MCAP0\r\n":
            report.problems.append("not an MCAP file (bad magic)")
            return report
        stream.seek(0)
        channels: dict[int, Channel] = {}
        reader = StreamReader(stream, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Metadata):
                    metadata.append(record)
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif (
                    isinstance(record, Message)
                    and channels.get(record.channel_id, None)
                    and channels[record.channel_id].topic == format.topic
                ):
                    index = record.log_time // _NS
                    try:
                        format.decode(record.data)
                        indices.append(index)
                    except ValueError as error:
                        decode_errors.append(f"scene {index}: {error}")
                elif isinstance(record, (Chunk, DataEnd)):
                    report.intact_bytes = stream.tell()
                elif isinstance(record, Footer):
                    ended = True
                    report.intact_bytes = stream.tell()
        except Exception as error:
            report.problems.append(
                f"damaged or truncated after byte {report.intact_bytes} of {report.file_bytes}: {type(error).__name__}: {error}"
            )
    if not ended and not report.problems:
        report.problems.append("the file has no summary/footer: the recording did not finish")
    try:
        config = json.loads(_metadata_of(metadata, path, format)["config"])
        report.expected = int(config["scenes"])
    except (ValueError, KeyError) as error:
        report.problems.append(str(error))
    report.problems.extend(decode_errors)
    _finish_report(report, indices)
    return report
