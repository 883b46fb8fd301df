"""Reading a dataset path: one file (:class:`DatasetReader`) or the shards of a recording as one dataset.

:func:`open_dataset` opens a file, a manifest, or a folder (its one manifest, or else every ``.mcap``
file in it). Every shard must come from the same recording (same config and scene specs); a missing or
unreadable shard loses its scenes, reported as damage like the damaged parts of the shards themselves;
a manifest that does not match its digest is refused with the advice to open the folder instead.
"""

from __future__ import annotations

import bisect
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import replace
from pathlib import Path

from relsim.datasets.format import (
    IDENTITY_FIELDS,
    PAIR_FORMAT,
    SHARD_FIELD,
    DatasetDamagedError,
    DatasetFormat,
    DatasetFormatError,
    DatasetRecoveredWarning,
)
from relsim.datasets.manifest import folder_contents, is_sharded, read_manifest
from relsim.datasets.reader import DamagedPart, DatasetReader

#: Metadata fields that every shard of one recording shares: what identifies a recording, but its part.
_SHARED_FIELDS = tuple(name for name in IDENTITY_FIELDS if name != SHARD_FIELD)


class ShardedReader(DatasetReader):
    """The shards of a manifest or a folder as one dataset, with :class:`DatasetReader`'s interface.

    ``metadata`` is the shards' shared metadata (without their :data:`SHARD_FIELD`); ``damaged`` lists
    the damaged parts of every shard (with its file) and the shards that are missing or unreadable;
    ``duplicates`` the scene indices found in more than one place (the first copy is read).
    """

    def __init__(self, path: Path, *, format: DatasetFormat = PAIR_FORMAT) -> None:
        self.path = Path(path)
        self.format = format
        self._cached = None
        self._readers: list[DatasetReader] = []
        try:
            self._open_shards()
            if self.recovered:
                self._warn()
        except BaseException:
            self.close()
            raise

    def _open_shards(self) -> None:
        manifest_file: Path | None = self.path
        files: list[Path] = []
        if self.path.is_dir():
            found, files = folder_contents(self.path)
            manifest_file = found
        elif not self.path.is_file():
            raise ValueError(f"{self.path} does not exist or is not a file")
        manifest = read_manifest(manifest_file) if manifest_file is not None else None
        if manifest_file is not None and manifest is not None:
            files = [manifest_file.parent / shard.file for shard in manifest.shards]
            if manifest.dataset != self.format.name:
                raise DatasetFormatError(f"{manifest_file} lists shards of a {manifest.dataset}, not of a {self.format.name}")
        damaged: list[DamagedPart] = []
        opened: list[tuple[DatasetReader, range | None]] = []
        for position, file in enumerate(files):
            listed: range | None = manifest.shards[position].scenes if manifest is not None else None
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DatasetRecoveredWarning)
                    reader = DatasetReader(file, format=self.format)
            except ValueError as error:
                if manifest is None:
                    raise ValueError(f"{self.path}: {error}") from None
                lost = manifest.shards[position].scenes
                damaged.append(DamagedPart(0, 0, lost, f"the shard cannot be read ({error})", file.name))
                continue
            self._readers.append(reader)
            opened.append((reader, listed))
        if not self._readers:
            raise ValueError(f"{self.path}: none of its {len(files)} shards can be read")
        self.metadata = self._shared_metadata([reader for reader, _ in opened])
        for reader, listed in opened:
            own = reader.expected_indices
            if listed is not None and own != listed:
                raise DatasetFormatError(
                    f"{reader.path} holds scenes {_span(own)}, but {manifest_file} lists it with scenes {_span(listed)}"
                )
            damaged += [replace(part, file=reader.path.name) for part in reader.damaged]
        self._readers.sort(key=lambda r: r.expected_indices.start if r.expected_indices is not None else 0)
        self._starts = [r.expected_indices.start if r.expected_indices is not None else 0 for r in self._readers]
        seen: set[int] = set()
        self.duplicates = []
        self._owned: list[list[int]] = []
        for reader in self._readers:
            self.duplicates += reader.duplicates
            fresh = [index for index in reader.indices if index not in seen]
            self.duplicates += [index for index in reader.indices if index in seen]
            seen.update(fresh)
            self._owned.append(fresh)
        self.indices = sorted(seen)
        self.intact_bytes = sum(reader.intact_bytes for reader in self._readers)
        self.damaged = damaged
        self.recovered = bool(damaged)

    def _shared_metadata(self, readers: Sequence[DatasetReader]) -> dict[str, str]:
        """The metadata every shard shares; refuses shards of different recordings."""
        first = readers[0]
        for reader in readers[1:]:
            differing = [name for name in _SHARED_FIELDS if reader.metadata.get(name, "") != first.metadata.get(name, "")]
            if differing:
                raise DatasetFormatError(
                    f"{self.path}: {reader.path.name} and {first.path.name} are not shards of one recording "
                    f"(their {' and '.join(differing)} differ)"
                )
        return {key: value for key, value in first.metadata.items() if key != SHARD_FIELD}

    def _reader_of(self, index: int) -> DatasetReader | None:
        for position in range(bisect.bisect_right(self._starts, index) - 1, -1, -1):
            if index in self._readers[position].indices:  # a range or a short list per shard
                return self._readers[position]
        return next((reader for reader in self._readers if index in reader.indices), None)

    def raw(self, index: int) -> bytes:
        reader = self._reader_of(index)
        if reader is not None:
            return reader.raw(index)
        part = next((p for p in self.damaged if index in p.scenes), None)
        if part is not None:
            raise DatasetDamagedError(
                f"{self.path}: scene {index} was lost in a damaged part ({part.where}: {part.reason}); "
                f"`{self.format.checker} {self.path}` lists every damaged part"
            )
        raise KeyError(f"scene {index} is not in {self.path}")

    def iter_raw(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, bytes]]:
        chosen = self.indices[start:stop]
        if not chosen:
            return
        wanted = None if len(chosen) == len(self.indices) else set(chosen)
        parts = []
        for reader, owned in zip(self._readers, self._owned, strict=True):
            mine = owned if wanted is None else [i for i in owned if i in wanted]
            if mine:
                parts.append((mine[0], reader, set(mine)))
        for _, reader, wanted_here in sorted(parts, key=lambda part: part[0]):
            for index, data in reader.iter_raw(reader.position_of(min(wanted_here)), reader.position_of(max(wanted_here)) + 1):
                if index in wanted_here:
                    yield index, data

    def close(self) -> None:
        for reader in self._readers:
            reader.close()


def _span(indices: range | None) -> str:
    if indices is None:
        return "(unknown)"
    return f"{indices.start}..{indices.stop - 1}" if len(indices) else "(none)"


def open_dataset(path: Path, *, format: DatasetFormat = PAIR_FORMAT) -> DatasetReader:
    """A reader of the dataset ``path``: a :class:`ShardedReader` for a shard manifest or a folder, else a
    :class:`DatasetReader` of the one file (both have the same interface)."""
    path = Path(path)
    if is_sharded(path):
        return ShardedReader(path, format=format)
    return DatasetReader(path, format=format)
