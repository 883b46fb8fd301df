"""The damage-tolerant layout scanner of dataset files: one pass over an MCAP file's records.

A record that cannot be read is skipped up to the next one that can (a chunk found by its layout and
CRC, a metadata record by its name, the footer); what was skipped is listed as damage (byte ranges and
why). The reader builds datasets on this; see docs/design/datasets.md for the rules.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import ReadDataStream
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

from relsim.datasets.format import SCENE_TIME_NS, ForeignDatasetError

#: The magic number that starts and ends every MCAP file.
MAGIC = b"\x89MCAP0\r\n"
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, CRC
_MAX_CHUNK_BYTES = 1 << 30  # a larger uncompressed size is a damaged field, not a chunk this code wrote


class BadRecord(Exception):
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
        raise BadRecord(f"the file ends inside the record at byte {position}: truncated")
    opcode = data[position]
    (length,) = struct.unpack_from("<Q", data, position + 1)
    end = position + 9 + length
    if end > len(data):
        raise BadRecord(f"the record at byte {position} runs past the end of the file: truncated, or its length is damaged")
    return opcode, data[position + 9 : end], end


def _parse_record(content: bytes, read: Callable[[ReadDataStream], Any], what: str, position: int) -> Any:
    """A record parsed from its content; raises BadRecord unless the fields fill the content exactly."""
    stream = _StrictStream(io.BytesIO(content))
    try:
        record = read(stream)
    except (EndOfFile, struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError):
        record = None
    if record is None or stream.count != len(content):
        raise BadRecord(f"the {what} record at byte {position} is damaged: its fields do not fit its length")
    return record


def message_record(content: bytes, position: int) -> Message:
    return _parse_record(content, lambda stream: Message.read(stream, len(content)), "message", position)


def chunk_records(content: bytes, position: int) -> list[Any]:
    """The Schema, Channel and Message records of the chunk at ``position``, after checking its CRC."""
    chunk = _parse_record(content, Chunk.read, "chunk", position)
    if chunk.compression not in ("", "zstd", "lz4") or chunk.uncompressed_size > _MAX_CHUNK_BYTES:
        raise BadRecord(
            f"the chunk at byte {position} is damaged: compression {chunk.compression!r}, {chunk.uncompressed_size} bytes"
        )
    try:
        stream, length = get_chunk_data_stream(chunk, validate_crc=True)
        data = stream.read(length)
    except CRCValidationError:
        raise BadRecord(f"the chunk at byte {position} is damaged: its CRC does not match its content") from None
    except Exception as error:  # zstd / lz4 errors of damaged compressed data
        raise BadRecord(f"the chunk at byte {position} is damaged: it does not decompress, {type(error).__name__}") from None
    if len(data) != chunk.uncompressed_size:
        raise BadRecord(f"the chunk at byte {position} is damaged: {len(data)} bytes instead of {chunk.uncompressed_size}")
    records, offset = [], 0
    while offset < len(data):
        try:
            opcode, inner, offset = _record_at(data, offset)
        except BadRecord:  # its CRC matched, so it was written so: another writer's bug
            raise BadRecord(f"the chunk at byte {position} is malformed: its records do not fit its content") from None
        if opcode == Opcode.MESSAGE:
            records.append(message_record(inner, position))
        elif opcode == Opcode.CHANNEL:
            records.append(_parse_record(inner, Channel.read, "channel", position))
        elif opcode == Opcode.SCHEMA:
            records.append(_parse_record(inner, Schema.read, "schema", position))
    return records


# Trust of the copies of a schema or channel record: a CRC-checked copy in a chunk wins over the summary's
# (checked by the summary CRC), which wins over the unchecked copy at the start of the file.
_UNCHECKED, _SUMMARY, _IN_CHUNK = 0, 1, 2


@dataclass
class ScanUnit:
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
class ScanLayout:
    """What one pass over a file found."""

    size: int
    units: list[ScanUnit] = field(default_factory=list)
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
_CHECKED_ONLY: dict[int, Callable[[ReadDataStream], Any]] = {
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
        self.layout = ScanLayout(size=len(data))
        self._resync = _Resync(data, names)
        self._in_summary = False

    def run(self, *, metadata_only: bool = False) -> ScanLayout:
        """The layout; with ``metadata_only`` the pass ends at the first chunk (the metadata comes before it)."""
        layout, data = self.layout, self.data
        position, damaged_from, reason, last_end = len(MAGIC), None, "", len(MAGIC)
        while position < len(data):
            try:
                opcode, content, end = _record_at(data, position)
                if metadata_only and opcode == Opcode.CHUNK:
                    break
                end = self._take(opcode, content, position, end)
            except BadRecord as bad:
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
            for record in chunk_records(content, position):
                if isinstance(record, Message):
                    messages.append((record.channel_id, record.log_time // SCENE_TIME_NS))
                else:
                    layout.define(record, _IN_CHUNK)
            layout.units.append(ScanUnit(position, end, messages, checked=True))
        elif opcode == Opcode.MESSAGE:
            record = message_record(content, position)
            layout.units.append(ScanUnit(position, end, [(record.channel_id, record.log_time // SCENE_TIME_NS)], checked=False))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            record = _parse_record(
                content, Schema.read if opcode == Opcode.SCHEMA else Channel.read, "schema or channel", position
            )
            if self._in_summary:
                layout.summary_definitions.append(record)  # trusted once the summary CRC is checked
            else:
                layout.define(record, _UNCHECKED)
        elif opcode == Opcode.METADATA:
            layout.metadata.append((position, end, _parse_record(content, Metadata.read, "metadata", position)))
        elif opcode == Opcode.CHUNK_INDEX:
            layout.chunk_indexes.append(_parse_record(content, ChunkIndex.read, "chunk index", position))
        elif opcode == Opcode.FOOTER:
            return self._footer(content, position, end)
        elif opcode in _CHECKED_ONLY:
            _parse_record(content, _CHECKED_ONLY[opcode], Opcode(opcode).name.lower().replace("_", " "), position)
            self._in_summary = self._in_summary or opcode == Opcode.DATA_END
        else:
            raise BadRecord(f"byte {position} does not start an MCAP record: opcode {opcode}")
        return end

    def _footer(self, content: bytes, position: int, end: int) -> int:
        layout, data = self.layout, self.data
        footer = _parse_record(content, Footer.read, "footer", position)
        if data[end : end + len(MAGIC)] != MAGIC:
            raise BadRecord(f"the footer at byte {position} is not followed by the closing magic")
        start = footer.summary_start or position
        if not len(MAGIC) <= start <= position:
            raise BadRecord(f"the footer at byte {position} is damaged: summary start {footer.summary_start}")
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


def read_layout(file: IO[bytes], path: Path, names: Sequence[str], *, metadata_only: bool = False) -> ScanLayout:
    """The layout of the open MCAP file ``file``; raises :class:`ForeignDatasetError` for other files."""
    size = os.fstat(file.fileno()).st_size
    file.seek(0)
    head = file.read(len(MAGIC) + 9)
    # A damaged magic in front of an MCAP header record (opcode 1, a short length) is damage, not a foreign file.
    damaged_magic = head[: len(MAGIC)] != MAGIC
    header_follows = len(head) == 17 and head[8] == Opcode.HEADER and int.from_bytes(head[9:17], "little") < 1 << 16
    if size < len(MAGIC) or (damaged_magic and not header_follows):
        raise ForeignDatasetError(f"{path} is not an MCAP file (bad magic)")
    with mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as data:
        layout = _Scanner(data, names).run(metadata_only=metadata_only)
    if damaged_magic:
        layout.damage.insert(0, (0, len(MAGIC), "the magic number at the start of the file is damaged"))
        layout.intact_bytes = 0
    return layout


def merged_ranges(damage: list[tuple[int, int, str]]) -> list[tuple[int, int, str]]:
    """Byte ranges in order, overlapping ones merged (keeping the first reason)."""
    merged: list[tuple[int, int, str]] = []
    for start, end, reason in sorted(damage, key=lambda part: part[0]):  # stable: the first found reason wins
        if merged and start < merged[-1][1]:
            merged[-1] = (merged[-1][0], max(end, merged[-1][1]), merged[-1][2])
        else:
            merged.append((start, end, reason))
    return merged
