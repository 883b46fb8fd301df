"""Writing dataset files: scenes in index order into a new MCAP file, synced batch by batch.

The writer closes and fsyncs a chunk at every :meth:`DatasetWriter.sync`, so a crash loses at most the
batch in flight; the layout it writes (metadata copies, chunks) is in docs/design/datasets.md.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Any

from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Schema
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from relsim.datasets.format import (
    DIGEST_FIELD,
    PAIR_FORMAT,
    SCENE_TIME_NS,
    DatasetFormat,
    DatasetWriteError,
    metadata_digest,
)

#: Uncompressed bytes of a chunk at most (a chunk also ends at every sync).
CHUNK_SIZE = 128 * 1024
#: Copies of the metadata record in every finished file, so that one damaged copy leaves the file readable:
#: at the start, after the first chunk of scenes and before the summary (apart, so that one damaged
#: stretch of the disk cannot take them all; an unfinished file has the first two).
METADATA_COPIES = 3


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
            self._writer.add_message(
                self._channel, log_time=index * SCENE_TIME_NS, data=data, publish_time=index * SCENE_TIME_NS, sequence=index
            )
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
