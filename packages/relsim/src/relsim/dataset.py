"""relsim datasets: MCAP files of protobuf messages, one per scene, in a :class:`DatasetFormat`.

relsim's own format (:data:`PAIR_FORMAT`) holds ``relsim.v1.PairScene`` messages; other packages define
formats of their own (relprecond's task scenes) and use the same writer, reader and checks, so every
dataset of the workspace has the same layout, crash safety and damage handling.

Layout: one topic (``/relsim/scenes`` for pairs); a scene's log time is its index in seconds (so viewers
show scenes on a timeline); the schema and channel records first, outside any chunk (MCAP repeats them
in the first chunk and in the summary); then the metadata record (``relsim`` for pairs: schema version,
full config, package versions, source revision), sealed by a SHA-256 digest of its name and fields
(``metadata_sha256``); then zstd chunks of at most 128 KiB, each with the CRC-32 of its content, with a
second copy of the metadata record behind the first chunk and a third before the summary (apart, so
that no one damaged stretch holds them all). The writer closes and fsyncs a chunk after every batch, so
a crash loses at most the batch in flight.

INTEGRITY. Opening a file reads every record once: each chunk's CRC is checked, and so are the
summary's CRC and each metadata copy's digest. A record that cannot be read is skipped up to the next
one that can (a chunk found by its layout and CRC, a metadata copy by its name and digest, the
footer), so damage hides nothing after it. Every scene the reader returns is bit for bit what was
written; every damaged or missing part is listed in :attr:`DatasetReader.damaged` with the scenes lost
there and the reason, beside a :class:`DatasetRecoveredWarning`; ``len()``, iteration, ``relsim info``
and ``relsim check`` agree. What carries no checksum (the header, message indexes, the schema and
channel copies outside chunks, which yield to the checked copies) is either never used for data or
breaks the layout when damaged, which is then reported. MCAP files of other writers without chunks are
read too, but their messages carry no checksum.
"""

from __future__ import annotations

import bisect
import collections
import concurrent.futures
import hashlib
import io
import itertools
import json
import mmap
import os
import struct
import warnings
import zlib
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import CRCValidationError, get_chunk_data_stream
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from relsim.physics import Effect
from relsim.scenes import PairScene
from relsim.schema import SCENE_MESSAGE, SCHEMA_VERSION, PairSceneMessage, decode_scene, encode_scene

MAGIC = b"\x89MCAP0\r\n"
CHUNK_SIZE = 128 * 1024
_NS = 1_000_000_000  # log time of scene i: i seconds
#: The metadata field that seals a metadata record: SHA-256 of its name and other fields (see :func:`metadata_digest`).
DIGEST_FIELD = "metadata_sha256"
#: Copies of the metadata record in every finished file, so that one damaged copy leaves the file readable:
#: at the start, after the first chunk of scenes and before the summary (apart, so that one damaged
#: stretch of the disk cannot take them all; an unfinished file has the first two).
METADATA_COPIES = 3
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, CRC
_MAX_CHUNK_BYTES = 1 << 30  # a larger uncompressed size is a damaged field, not a chunk this code wrote
#: Metadata field of a shard of a sharded recording (see :mod:`relsim.shards`): JSON
#: ``{"rank": r, "ranks": W, "first": i, "stop": j}``, the shard holding scenes ``i..j-1`` of the dataset.
SHARD_FIELD = "shard"


class DatasetRecoveredWarning(UserWarning):
    """A damaged or unfinished dataset was read around the damage."""


class DatasetDamagedError(ValueError):
    """A requested scene, or the whole file, lies in a damaged part of the file."""


class DatasetFormatError(ValueError):
    """The file is not a relsim dataset of this schema version (foreign, or written by another version)."""


class ForeignDatasetError(DatasetFormatError):
    """The file is an MCAP file of another kind: another dataset format's, or none of ours."""


class DatasetWriteError(ValueError):
    """Writing a dataset failed (disk full, I/O error); what was synced before is on disk."""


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


def metadata_digest(name: str, fields: dict[str, str]) -> str:
    """SHA-256 (hex) of a metadata record's name and fields, the digest field itself left out."""
    sealed = {k: v for k, v in fields.items() if k != DIGEST_FIELD}
    return hashlib.sha256(json.dumps([name, sealed], sort_keys=True).encode()).hexdigest()


# --- reading records ------------------------------------------------------------------------------------


class _Bad(Exception):
    """A record that cannot be read: damaged, cut off, or not a record at all."""


class _StrictStream(ReadDataStream):
    """A record field stream that raises instead of returning fewer bytes than a length field claims."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def _record_at(data: Any, position: int) -> tuple[int, bytes, int]:
    """(opcode, content, end offset) of the record at byte ``position`` of ``data`` (bytes or mmap)."""
    if position + 9 > len(data):
        raise _Bad(f"the file ends inside the record at byte {position}: truncated")
    opcode = data[position]
    (length,) = struct.unpack_from("<Q", data, position + 1)
    end = position + 9 + length
    if end > len(data):
        raise _Bad(f"the record at byte {position} runs past the end of the file: truncated, or its length is damaged")
    return opcode, data[position + 9 : end], end


def _parse(content: bytes, read: Callable[[ReadDataStream], Any], what: str, position: int) -> Any:
    """A record parsed from its content; raises _Bad unless the fields fill the content exactly."""
    stream = _StrictStream(io.BytesIO(content))
    try:
        record = read(stream)
    except (EndOfFile, struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError):
        record = None
    if record is None or stream.count != len(content):
        raise _Bad(f"the {what} record at byte {position} is damaged: its fields do not fit its length")
    return record


def _message(content: bytes, position: int) -> Message:
    return _parse(content, lambda stream: Message.read(stream, len(content)), "message", position)


def _chunk_records(content: bytes, position: int) -> list[Any]:
    """The Schema, Channel and Message records of the chunk at ``position``, after checking its CRC."""
    chunk = _parse(content, Chunk.read, "chunk", position)
    if chunk.compression not in ("", "zstd", "lz4") or chunk.uncompressed_size > _MAX_CHUNK_BYTES:
        raise _Bad(f"the chunk at byte {position} is damaged: compression {chunk.compression!r}, {chunk.uncompressed_size} bytes")
    try:
        stream, length = get_chunk_data_stream(chunk, validate_crc=True)
        data = stream.read(length)
    except CRCValidationError:
        raise _Bad(f"the chunk at byte {position} is damaged: its CRC does not match its content") from None
    except Exception as error:  # zstd / lz4 errors of damaged compressed data
        raise _Bad(f"the chunk at byte {position} is damaged: it does not decompress, {type(error).__name__}") from None
    if len(data) != chunk.uncompressed_size:
        raise _Bad(f"the chunk at byte {position} is damaged: {len(data)} bytes instead of {chunk.uncompressed_size}")
    records, offset = [], 0
    while offset < len(data):
        try:
            opcode, inner, offset = _record_at(data, offset)
        except _Bad:  # its CRC matched, so it was written so: another writer's bug
            raise _Bad(f"the chunk at byte {position} is malformed: its records do not fit its content") from None
        if opcode == Opcode.MESSAGE:
            records.append(_message(inner, position))
        elif opcode == Opcode.CHANNEL:
            records.append(_parse(inner, Channel.read, "channel", position))
        elif opcode == Opcode.SCHEMA:
            records.append(_parse(inner, Schema.read, "schema", position))
    return records


# Trust of the copies of a schema or channel record: a CRC-checked copy in a chunk wins over the summary's
# (checked by the summary CRC), which wins over the unchecked copy at the start of the file.
_UNCHECKED, _SUMMARY, _IN_CHUNK = 0, 1, 2


@dataclass
class _Unit:
    """A chunk (CRC-checked) or a top-level message (unchecked) holding scene messages.

    ``messages``: (channel id, scene index) of each message, in file order; ``indices``: those of the
    dataset's topic, set once the channels are known."""

    offset: int
    end: int
    messages: list[tuple[int, int]]
    checked: bool
    indices: Sequence[int] = ()

    @property
    def first(self) -> int:
        return self.indices[0]

    @property
    def last(self) -> int:
        return self.indices[-1]


@dataclass
class _Layout:
    """What one pass over a file found."""

    size: int
    units: list[_Unit] = field(default_factory=list)
    metadata: list[tuple[int, int, Metadata]] = field(default_factory=list)  # (offset, end, record)
    definitions: dict[tuple[type, int], tuple[int, Any]] = field(default_factory=dict)  # (kind, id) -> (trust, record)
    summary_definitions: list[Any] = field(default_factory=list)
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    damage: list[tuple[int, int, str]] = field(default_factory=list)  # byte ranges [start, end) and why
    intact_bytes: int = 0  # end of the intact records from the start of the file
    complete: bool = False  # a footer followed by the closing magic
    summary_intact: bool = False  # and a summary whose CRC matches

    def define(self, record: Any, trust: int) -> None:
        key = (type(record), record.id)
        if key not in self.definitions or self.definitions[key][0] < trust:
            self.definitions[key] = (trust, record)

    def of_kind(self, kind: type) -> dict[int, Any]:
        return {key[1]: record for key, (_, record) in self.definitions.items() if key[0] is kind}


class _Resync:
    """Finds where the next readable record may start after damage: a chunk (by its compression field),
    a metadata record of a known name, or the footer before the closing magic."""

    def __init__(self, data: Any, names: Sequence[str]) -> None:
        self._data = data
        # (pattern, its offset from the record start, the record's opcode)
        self._patterns = [(b"\x04\x00\x00\x00zstd", 37, Opcode.CHUNK), (b"\x03\x00\x00\x00lz4", 37, Opcode.CHUNK)]
        self._patterns += [(struct.pack("<I", len(n.encode())) + n.encode(), 9, Opcode.METADATA) for n in names]
        self._found = [-1] * len(self._patterns)  # the next match of each pattern (past the end: no more)
        footer = len(data) - len(MAGIC) - _FOOTER_BYTES
        self._footer = footer if footer > 8 and data[len(data) - len(MAGIC) :] == MAGIC else None

    def after(self, position: int) -> int:
        """The first candidate record start > ``position``, or the end of the data."""
        best = len(self._data)
        for number, (pattern, offset, opcode) in enumerate(self._patterns):
            found = self._found[number]
            while found - offset <= position or (found < len(self._data) and self._data[found - offset] != opcode):
                found = self._data.find(pattern, max(found + 1, position + 1 + offset))
                if found < 0:
                    found = len(self._data) + offset  # never again
                    break
            self._found[number] = found
            best = min(best, found - offset)
        if self._footer is not None and self._footer > position:
            best = min(best, self._footer)
        return best


# Records read only to check their layout: a damaged opcode turning a chunk into one of these (a message
# index, say) then fails to parse instead of hiding the chunk.
_CHECKED_ONLY = {
    Opcode.HEADER: Header.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
    Opcode.DATA_END: DataEnd.read,
}


class _Scanner:
    """One pass over the records of an MCAP file (``data``: its bytes or an mmap), skipping damage."""

    def __init__(self, data: Any, names: Sequence[str]) -> None:
        self.data = data
        self.layout = _Layout(size=len(data))
        self._resync = _Resync(data, names)
        self._in_summary = False

    def run(self, *, metadata_only: bool = False) -> _Layout:
        """The layout; with ``metadata_only`` the pass ends at the first chunk (the metadata comes before it)."""
        layout, data = self.layout, self.data
        position, damaged_from, reason, last_end = len(MAGIC), None, "", len(MAGIC)
        while position < len(data):
            try:
                opcode, content, end = _record_at(data, position)
                if metadata_only and opcode == Opcode.CHUNK:
                    break
                end = self._take(opcode, content, position, end)
            except _Bad as bad:
                if damaged_from is None:
                    damaged_from, reason = position, str(bad)
                position = self._resync.after(position)
                continue
            if damaged_from is not None:
                layout.damage.append((damaged_from, position, reason))
                damaged_from = None
            last_end = end
            if opcode == Opcode.FOOTER:
                break
            position = end
        if damaged_from is not None:
            layout.damage.append((damaged_from, len(data), reason))
        if not layout.complete and not metadata_only and not any(end == len(data) for _, end, _ in layout.damage):
            layout.damage.append(
                (last_end, len(data), "the file has no summary or footer: its writer did not finish, killed or still writing")
            )
        if layout.summary_intact:
            for record in layout.summary_definitions:
                layout.define(record, _SUMMARY)
            # The summary lists every chunk: one that could not be read is lost even where nothing else says so.
            read = {unit.offset for unit in layout.units}
            for index in layout.chunk_indexes:
                if index.chunk_start_offset not in read:
                    end = index.chunk_start_offset + index.chunk_length
                    reason = f"the chunk at byte {index.chunk_start_offset}, listed in the summary, cannot be read"
                    layout.damage.append((index.chunk_start_offset, end, reason))
        if any(unit.checked for unit in layout.units):
            # A chunked file (ours) holds its messages in chunks only: a message record outside them carries
            # no checksum and is damage (a flipped opcode turns a channel copy into one), not a scene.
            for unit in [unit for unit in layout.units if not unit.checked]:
                layout.units.remove(unit)
                layout.damage.append((unit.offset, unit.end, "a message record outside any chunk (no checksum) is ignored"))
        layout.intact_bytes = min((start for start, _, _ in layout.damage), default=last_end)
        return layout

    def _take(self, opcode: int, content: bytes, position: int, end: int) -> int:
        """Take in one top-level record; returns where the next one starts."""
        layout = self.layout
        if opcode == Opcode.CHUNK:
            messages = []
            for record in _chunk_records(content, position):
                if isinstance(record, Message):
                    messages.append((record.channel_id, record.log_time // _NS))
                else:
                    layout.define(record, _IN_CHUNK)
            layout.units.append(_Unit(position, end, messages, checked=True))
        elif opcode == Opcode.MESSAGE:
            record = _message(content, position)
            layout.units.append(_Unit(position, end, [(record.channel_id, record.log_time // _NS)], checked=False))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            record = _parse(content, Schema.read if opcode == Opcode.SCHEMA else Channel.read, "schema or channel", position)
            if self._in_summary:
                layout.summary_definitions.append(record)  # trusted once the summary CRC is checked
            else:
                layout.define(record, _UNCHECKED)
        elif opcode == Opcode.METADATA:
            layout.metadata.append((position, end, _parse(content, Metadata.read, "metadata", position)))
        elif opcode == Opcode.CHUNK_INDEX:
            layout.chunk_indexes.append(_parse(content, ChunkIndex.read, "chunk index", position))
        elif opcode == Opcode.FOOTER:
            return self._footer(content, position, end)
        elif opcode in _CHECKED_ONLY:
            _parse(content, _CHECKED_ONLY[opcode], Opcode(opcode).name.lower().replace("_", " "), position)
            self._in_summary = self._in_summary or opcode == Opcode.DATA_END
        else:
            raise _Bad(f"byte {position} does not start an MCAP record: opcode {opcode}")
        return end

    def _footer(self, content: bytes, position: int, end: int) -> int:
        layout, data = self.layout, self.data
        footer = _parse(content, Footer.read, "footer", position)
        if data[end : end + len(MAGIC)] != MAGIC:
            raise _Bad(f"the footer at byte {position} is not followed by the closing magic")
        start = footer.summary_start or position
        if not len(MAGIC) <= start <= position:
            raise _Bad(f"the footer at byte {position} is damaged: summary start {footer.summary_start}")
        # The summary CRC covers the summary and the footer up to the CRC field.
        if footer.summary_crc and zlib.crc32(data[start : position + _FOOTER_BYTES - 4]) != footer.summary_crc:
            layout.damage.append(
                (start, position, "the summary is damaged: its CRC does not match; the scenes were read around it")
            )
        else:
            layout.summary_intact = True
        layout.complete = True
        closing = end + len(MAGIC)
        if closing < layout.size:
            layout.damage.append((closing, layout.size, f"{layout.size - closing:,} bytes follow the end of the MCAP file"))
        return closing


def _read_layout(file: IO[bytes], path: Path, names: Sequence[str], *, metadata_only: bool = False) -> _Layout:
    """The layout of the open MCAP file ``file``; raises ``ValueError`` for other files."""
    size = os.fstat(file.fileno()).st_size
    file.seek(0)
    head = file.read(len(MAGIC) + 9)
    # A damaged magic in front of an MCAP header record (opcode 1, a short length) is damage, not a foreign file.
    damaged_magic = head[: len(MAGIC)] != MAGIC
    header_follows = len(head) == 17 and head[8] == Opcode.HEADER and int.from_bytes(head[9:17], "little") < 1 << 16
    if size < len(MAGIC) or (damaged_magic and not header_follows):
        raise ValueError(f"{path} is not an MCAP file (bad magic)")
    with mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as data:
        layout = _Scanner(data, names).run(metadata_only=metadata_only)
    if damaged_magic:
        layout.damage.insert(0, (0, len(MAGIC), "the magic number at the start of the file is damaged"))
        layout.intact_bytes = 0
    return layout


def _merged(damage: list[tuple[int, int, str]]) -> list[tuple[int, int, str]]:
    """Byte ranges in order, overlapping ones merged (keeping the first reason)."""
    merged: list[tuple[int, int, str]] = []
    for start, end, reason in sorted(damage, key=lambda part: part[0]):  # stable: the first found reason wins
        if merged and start < merged[-1][1]:
            merged[-1] = (merged[-1][0], max(end, merged[-1][1]), merged[-1][2])
        else:
            merged.append((start, end, reason))
    return merged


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
            layout = _read_layout(file, Path(path), [])
    except (OSError, ValueError):
        return False
    channels = layout.of_kind(Channel).values()
    return not layout.metadata and not layout.units and all(c.topic == format.topic for c in channels)


def detect_format(path: Path) -> DatasetFormat:
    """The registered format of the MCAP file ``path``, from its metadata records (read in a stream, so
    unfinished files work too); raises :class:`DatasetFormatError` for MCAP files of no known format."""
    path = Path(path)
    from relsim.shards import dataset_files, is_sharded

    if is_sharded(path):
        return detect_format(dataset_files(path)[0])
    try:
        with open(path, "rb") as file:
            layout = _read_layout(file, path, list(_FORMATS), metadata_only=True)
    except OSError as error:
        raise ValueError(f"cannot read {path}: {error.strerror}") from None
    for _, _, record in layout.metadata:
        if record.name in _FORMATS and _sealed_copy(record) is not False:
            return _FORMATS[record.name]
    names = [record.name for _, _, record in layout.metadata]
    known = ", ".join(f"{f.name} ('{name}')" for name, f in _FORMATS.items())
    raise DatasetFormatError(f"{path} is an MCAP file of no known dataset format (metadata {names}; known: {known})")


class DatasetWriter:
    """Writes scenes in index order to a new MCAP file.

    Args:
        path: the file to create (it must not exist, unless ``overwrite``).
        metadata: string fields of the format's metadata record (schema version and digest added).
        format: the kind of dataset (default: relsim's pair scenes).

    Raises:
        ValueError: the file exists or cannot be created; :class:`DatasetWriteError` (a ``ValueError``)
            when a write fails (disk full): the file then holds what was synced before.
    """

    def __init__(
        self, path: Path, *, metadata: dict[str, str], overwrite: bool = False, format: DatasetFormat = PAIR_FORMAT
    ) -> None:
        self.path = Path(path)
        self.format = format
        self.count = 0
        self._closed = False
        try:
            self._stream: IO[bytes] = open(self.path, "wb" if overwrite else "xb")
        except FileExistsError:
            raise ValueError(f"{self.path} exists") from None
        except OSError as error:
            raise ValueError(f"cannot write {self.path}: {error.strerror}") from None
        with self._guard():
            self._writer = Writer(self._stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library="relsim")
            descriptor = build_file_descriptor_set(format.message_class).SerializeToString()
            schema_id = self._writer.register_schema(name=format.message_name, encoding="protobuf", data=descriptor)
            version = str(format.schema_version)
            channel_metadata = {"schema_version": version}
            self._channel = self._writer.register_channel(format.topic, "protobuf", schema_id, channel_metadata)
            # Copies outside any chunk (MCAP puts them in the first chunk and the summary), here and behind
            # the first chunk: an unfinished file whose start is damaged still says what its messages are.
            builder = RecordBuilder()
            Schema(id=schema_id, name=format.message_name, encoding="protobuf", data=descriptor).write(builder)
            Channel(
                id=self._channel, topic=format.topic, message_encoding="protobuf", metadata=channel_metadata, schema_id=schema_id
            ).write(builder)
            self._stream_records = builder.end()
            self._stream.write(self._stream_records)
            fields = {"schema_version": version, **{k: v for k, v in metadata.items() if k != DIGEST_FIELD}}
            fields[DIGEST_FIELD] = metadata_digest(format.metadata_name, fields)
            self._metadata = fields
            self._metadata_copies = 1
            self._writer.add_metadata(format.metadata_name, fields)
        self.sync()  # from here on the file is a readable (empty) dataset, whatever happens

    @contextmanager
    def _guard(self) -> Iterator[None]:
        """Turn a failed write into a DatasetWriteError; the file keeps what was synced before."""
        if self._closed:
            raise DatasetWriteError(f"{self.path} is closed")
        try:
            yield
        except OSError as error:
            self.abort()
            raise DatasetWriteError(f"cannot write {self.path}: {error.strerror or error}") from None

    def write(self, record: Any) -> None:
        """Write one record of the format (for pairs a :class:`SceneRecord`)."""
        self.write_encoded(*self.format.encode(record))

    def write_encoded(self, index: int, data: bytes) -> None:
        """Write an already encoded scene (from :func:`relsim.schema.encode_scene`)."""
        with self._guard():
            self._writer.add_message(self._channel, log_time=index * _NS, data=data, publish_time=index * _NS, sequence=index)
        self.count += 1

    def sync(self) -> None:
        """Close the chunk in progress and force it to disk: everything written so far survives a crash."""
        with self._guard():
            self._writer.flush()
            if self.count and self._metadata_copies == 1:  # behind the first chunk, away from the first copies
                self._add_metadata_copy()  # first: after damage, reading resumes at a metadata record (or a chunk)
                self._stream.write(self._stream_records)
            os.fsync(self._stream.fileno())

    def _add_metadata_copy(self) -> None:
        self._writer.add_metadata(self.format.metadata_name, self._metadata)
        self._metadata_copies += 1

    def close(self) -> None:
        """Write the last metadata copies and the summary, and close the file."""
        if self._closed:
            return
        with self._guard():
            self._writer.flush()
            while self._metadata_copies < METADATA_COPIES:
                self._add_metadata_copy()
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
            self._stream.close()
        self._closed = True

    def abort(self) -> None:
        """Close the file without a summary (after a failed write): it reads as an unfinished recording."""
        if not self._closed:
            self._closed = True
            with suppress(OSError):
                self._stream.close()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_schema(schema: Schema | None, path: Path, format: DatasetFormat) -> None:
    if schema is None or schema.name != format.message_name or schema.encoding != "protobuf":
        name = None if schema is None else schema.name
        raise DatasetFormatError(f"{path}: topic {format.topic} has schema {name!r}, expected {format.message_name!r}")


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
    decodes (for pairs: :class:`SceneRecord`). Opening reads and checks every record once (see the module
    docstring); ``reader.damaged`` lists what could not be read (:class:`DamagedPart`) and
    ``reader.recovered`` says whether there is any, in which case a :class:`DatasetRecoveredWarning`
    was issued; ``reader.duplicates`` lists scene indices found more than once (the first copy is read).
    """

    def __new__(cls, path: Path, *, format: DatasetFormat = PAIR_FORMAT) -> DatasetReader:
        # A manifest or a folder of shards is read as one dataset (relsim.shards.ShardedReader).
        if cls is DatasetReader:
            from relsim.shards import ShardedReader, is_sharded

            if is_sharded(Path(path)):
                return super().__new__(ShardedReader)
        return super().__new__(cls)

    def __init__(self, path: Path, *, format: DatasetFormat = PAIR_FORMAT) -> None:
        self.path = Path(path)
        self.format = format
        if not self.path.is_file():
            raise ValueError(f"{self.path} does not exist or is not a file")
        try:
            self._file: IO[bytes] = open(self.path, "rb")
        except OSError as error:
            raise ValueError(f"cannot read {self.path}: {error.strerror}") from None
        self._cached: tuple[_Unit, dict[int, bytes]] | None = None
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
            f"scenes, {lost} scenes lost. `relsim check` tells more; `{self.format.writer} --resume` completes it.",
            DatasetRecoveredWarning,
            stacklevel=3,
        )

    def _open(self) -> None:
        try:
            layout = _read_layout(self._file, self.path, [self.format.metadata_name])
        except OSError as error:
            raise ValueError(f"cannot read {self.path}: {error.strerror}") from None
        self.metadata = self._choose_metadata(layout)
        channels = {cid: c for cid, c in layout.of_kind(Channel).items() if c.topic == self.format.topic}
        if not channels and any(unit.messages for unit in layout.units):
            raise DatasetFormatError(f"{self.path}: not a {self.format.name} (no {self.format.topic} topic)")
        schemas = layout.of_kind(Schema)
        for channel in channels.values():
            _check_schema(schemas.get(channel.schema_id), self.path, self.format)
        self._channels = set(channels)
        self._units, self.duplicates = _index_units(layout.units, self._channels)
        self._in_order = all(a.last < b.first for a, b in pairwise(self._units))
        self._starts = [unit.first for unit in self._units]
        self.indices: list[int] = sorted(i for unit in self._units for i in unit.indices)
        self.intact_bytes = min([layout.intact_bytes, *(start for start, _, _ in layout.damage)])  # damaged metadata too
        self.damaged = self._damaged_parts(layout)
        self.recovered = bool(self.damaged)

    def _choose_metadata(self, layout: _Layout) -> dict[str, str]:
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
            other = next((f for f in _FORMATS.values() if f.metadata_name in others), None)
            hint = f": it is a {other.name}" if other is not None else ""
            if other is None and others:
                hint = f": its metadata record is {others[0]!r}" + (
                    " (a relprecond task dataset?)" if others[0] == "relprecond" else ""
                )
            raise ForeignDatasetError(
                f"{self.path} is an MCAP file but not a {self.format.name} (no '{name}' metadata record){hint}"
            )
        version = chosen.get("schema_version")
        if version != str(self.format.schema_version):
            raise DatasetFormatError(
                f"{self.path} has {self.format.name} schema version {version}; this version reads {self.format.schema_version} "
                f"(re-make it with `{self.format.writer}`, or read it with the version that wrote it)"
            )
        return chosen

    def _damaged_parts(self, layout: _Layout) -> list[DamagedPart]:
        """Each damaged byte range and the scenes lost there: those between the intact scenes around it."""
        by_offset = sorted(self._units, key=lambda unit: unit.offset)
        offsets = [unit.offset for unit in by_offset]
        expected = self.expected_indices
        parts = []
        for start, end, reason in _merged(layout.damage):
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

    def _unit_of(self, index: int) -> _Unit | None:
        if self._in_order:
            position = bisect.bisect_right(self._starts, index) - 1
            candidates = self._units[position : position + 1] if position >= 0 else []
        else:
            candidates = self._units
        return next((unit for unit in candidates if index in unit.indices), None)

    def _unit_scenes(self, unit: _Unit) -> dict[int, bytes]:
        """The scenes of one unit, read and checked again (the file may have changed since it was opened)."""
        if self._cached is not None and self._cached[0] is unit:
            return self._cached[1]
        self._file.seek(unit.offset)
        data = self._file.read(unit.end - unit.offset)
        try:
            if len(data) != unit.end - unit.offset:
                raise _Bad("the file is shorter than when it was opened")
            if unit.checked:
                records = _chunk_records(data[9:], unit.offset)
            else:
                records = [_message(data[9:], unit.offset)]
            found = {r.log_time // _NS: r.data for r in records if isinstance(r, Message) and r.channel_id in self._channels}
            scenes = {index: found[index] for index in unit.indices}
        except (_Bad, KeyError) as error:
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
                f"at {part.where}: {part.reason}; `relsim check` lists every damaged part"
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
                yield self.format.topic, index * _NS, data

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> DatasetReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def shard_range(metadata: dict[str, str], path: Path) -> range | None:
    """The scenes of a shard (its :data:`SHARD_FIELD`), or None for a file that is not a shard."""
    text = metadata.get(SHARD_FIELD)
    if not text:
        return None
    try:
        shard = json.loads(text)
        first, stop, rank, ranks = (shard[key] for key in ("first", "stop", "rank", "ranks"))
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (first, stop, rank, ranks)):
            raise TypeError
        if not (0 <= first <= stop and 0 <= rank < ranks):
            raise ValueError
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        shown = text[:200]
        raise DatasetFormatError(f"{path}: its metadata field '{SHARD_FIELD}' is not a shard description: {shown!r}") from None
    return range(first, stop)


def _index_units(units: list[_Unit], channels: set[int]) -> tuple[list[_Unit], list[int]]:
    """The units holding scenes of ``channels``, sorted by first scene, with their scene indices set
    (a range when contiguous); and the indices that appear more than once (only the first copy is kept)."""
    kept: list[_Unit] = []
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
    from relsim.batches import host_pool  # batches imports this module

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
    """Read every record of ``path`` as :class:`DatasetReader` does (CRCs and digests checked), decode
    every scene (in ``workers`` processes; the same report with any number), and report damage, gaps,
    out-of-range and repeated scenes, and an unfinished file."""
    from relsim.shards import dataset_size

    path = Path(path)
    report = CheckReport(ok=False, file_bytes=dataset_size(path))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DatasetRecoveredWarning)
            reader = DatasetReader(path, format=format)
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
