"""Sharded datasets: one MCAP file per process of a ``torchrun`` recording, read as one dataset.

``torchrun --nproc-per-node W -m relsim record out.mcap ...`` writes shard r of W as
``out-0000r-of-0000W.mcap`` beside ``out.mcap`` (each a complete, crash-safe dataset file of its own,
with the scenes ``first..stop-1`` of the whole recording and a :data:`relsim.dataset.SHARD_FIELD` in its
metadata), and rank 0 writes the manifest ``out.shards.json`` when every shard is complete. The shards
hold whole batches of the one-process recording, in order, so that the dataset equals the one-process
one scene for scene.

:class:`relsim.dataset.DatasetReader` opens a manifest, or a folder (its one manifest, or else every
``.mcap`` file in it), as one dataset (:class:`ShardedReader`): every shard must come from the same
recording (same config and scene specs); a shard that is missing or unreadable loses its scenes, which
the reader reports as damage (as it does for the damaged parts of the shards themselves), and a manifest
that does not match its digest is refused with the advice to open the folder instead.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from relsim.batches import IDENTITY_FIELDS, replace_when_complete
from relsim.dataset import (
    PAIR_FORMAT,
    SHARD_FIELD,
    DamagedPart,
    DatasetDamagedError,
    DatasetFormat,
    DatasetFormatError,
    DatasetReader,
    DatasetRecoveredWarning,
)

#: Format tag of the manifests this code writes and reads.
MANIFEST_FORMAT = "relsim-shards-1"
#: A manifest's name: the dataset's stem and this suffix.
MANIFEST_SUFFIX = ".shards.json"
#: Metadata fields that every shard of one recording shares: what identifies a recording, but its part.
_SHARED_FIELDS = tuple(name for name in IDENTITY_FIELDS if name != SHARD_FIELD)


@dataclass(frozen=True)
class ShardEntry:
    """One shard in a manifest: its file (in the manifest's folder) and its scenes ``first..stop-1``."""

    file: str
    first: int
    stop: int

    @property
    def scenes(self) -> range:
        return range(self.first, self.stop)


@dataclass(frozen=True)
class Manifest:
    """What a manifest says: the dataset format's name, the scenes of the whole dataset, the shards."""

    dataset: str
    scenes: int
    shards: tuple[ShardEntry, ...]


def shard_path(out: Path, rank: int, ranks: int) -> Path:
    """The file of shard ``rank`` of ``ranks`` for the dataset ``out`` (``out-00003-of-00008.mcap``)."""
    out = Path(out)
    return out.with_name(f"{out.stem}-{rank:05d}-of-{ranks:05d}{out.suffix or '.mcap'}")


def manifest_path(out: Path) -> Path:
    """The manifest of the sharded dataset ``out`` (``out.shards.json``)."""
    out = Path(out)
    return out.with_name(out.stem + MANIFEST_SUFFIX)


def split_batches(batches: Sequence[range], ranks: int) -> list[list[range]]:
    """The batches of each of ``ranks`` processes: contiguous runs, as even as whole batches allow (a rank
    gets none when there are fewer batches than ranks)."""
    if ranks < 1:
        raise ValueError(f"ranks must be >= 1, got {ranks}")
    base, extra = divmod(len(batches), ranks)
    groups, start = [], 0
    for rank in range(ranks):
        count = base + (1 if rank < extra else 0)
        groups.append(list(batches[start : start + count]))
        start += count
    return groups


def batches_span(batches: Sequence[range]) -> range:
    """The scenes of contiguous ``batches`` (empty for none)."""
    return range(batches[0].start, batches[-1].stop) if batches else range(0)


def shard_field(rank: int, ranks: int, batches: Sequence[range]) -> str:
    """The :data:`SHARD_FIELD` metadata of shard ``rank`` holding ``batches`` (contiguous)."""
    span = batches_span(batches)
    return json.dumps({"rank": rank, "ranks": ranks, "first": span.start, "stop": span.stop}, sort_keys=True)


def _digest(fields: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()


def write_manifest(path: Path, manifest: Manifest) -> None:
    """Write ``manifest`` to ``path``, sealed by a SHA-256 digest; written beside and renamed when complete."""
    fields = {
        "format": MANIFEST_FORMAT,
        "dataset": manifest.dataset,
        "scenes": manifest.scenes,
        "shards": [{"file": s.file, "first": s.first, "stop": s.stop, "scenes": len(s.scenes)} for s in manifest.shards],
    }
    text = json.dumps({**fields, "sha256": _digest(fields)}, indent=1, sort_keys=True) + "\n"
    with replace_when_complete(Path(path)) as stream:
        stream.write(text.encode())


def read_manifest(path: Path) -> Manifest:
    """The manifest at ``path``; raises ``ValueError`` (with what is wrong) for a foreign, damaged or
    impossible one."""
    path = Path(path)
    folder_hint = f"open the folder {path.parent} instead (relsim reads its shards without the manifest)"
    try:
        fields = json.loads(path.read_bytes())
    except OSError as error:
        raise ValueError(f"cannot read {path}: {error.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise DatasetDamagedError(f"{path} is not a readable shard manifest (not JSON); {folder_hint}") from None
    if not isinstance(fields, dict) or fields.get("format") != MANIFEST_FORMAT:
        shown = fields.get("format") if isinstance(fields, dict) else type(fields).__name__
        raise DatasetFormatError(f"{path} is not a relsim shard manifest (format {shown!r}, expected {MANIFEST_FORMAT!r})")
    digest = fields.pop("sha256", None)
    if digest != _digest(fields):
        raise DatasetDamagedError(f"{path} is damaged: its SHA-256 digest does not match its content; {folder_hint}")
    try:
        shards = tuple(ShardEntry(str(s["file"]), int(s["first"]), int(s["stop"])) for s in fields["shards"])
        manifest = Manifest(str(fields["dataset"]), int(fields["scenes"]), shards)
    except (KeyError, TypeError, ValueError):
        raise DatasetFormatError(f"{path}: a shard manifest needs 'dataset', 'scenes' and 'shards' (file, first, stop)") from None
    for shard in manifest.shards:
        # Names only: a manifest may not point outside its folder.
        if Path(shard.file).name != shard.file or shard.file in ("", ".", ".."):
            raise DatasetFormatError(f"{path}: shard file {shard.file!r} is not a plain file name in the manifest's folder")
        if not 0 <= shard.first <= shard.stop <= manifest.scenes:
            raise DatasetFormatError(
                f"{path}: shard {shard.file} claims scenes {shard.first}..{shard.stop - 1} of a {manifest.scenes}-scene dataset"
            )
    return manifest


def is_sharded(path: Path) -> bool:
    """Whether ``path`` names a sharded dataset: a manifest or a folder."""
    path = Path(path)
    return path.is_dir() or path.name.endswith(MANIFEST_SUFFIX)


def _folder_contents(folder: Path) -> tuple[Path | None, list[Path]]:
    """A folder's one manifest (or None), else its ``.mcap`` files in name order."""
    manifests = sorted(folder.glob("*" + MANIFEST_SUFFIX))
    if len(manifests) > 1:
        names = ", ".join(m.name for m in manifests)
        raise ValueError(f"{folder} holds several shard manifests ({names}); name the one to read")
    if manifests:
        return manifests[0], []
    files = sorted(p for p in folder.glob("*.mcap") if p.is_file())
    if not files:
        raise ValueError(f"{folder} holds no dataset: no {MANIFEST_SUFFIX} manifest and no .mcap file")
    return None, files


def dataset_files(path: Path) -> list[Path]:
    """The files that make the dataset ``path``: itself, a manifest's shards, or a folder's."""
    path = Path(path)
    if not is_sharded(path):
        return [path]
    manifest = path
    if path.is_dir():
        found, files = _folder_contents(path)
        if found is None:
            return files
        manifest = found
    return [manifest.parent / shard.file for shard in read_manifest(manifest).shards]


def dataset_size(path: Path) -> int:
    """Bytes of the files of the dataset ``path`` that exist."""
    try:
        return sum(f.stat().st_size for f in dataset_files(Path(path)) if f.is_file())
    except ValueError:
        return 0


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
        manifest_file = self.path
        files: list[Path] = []
        if self.path.is_dir():
            found, files = _folder_contents(self.path)
            manifest_file = found
        elif not self.path.is_file():
            raise ValueError(f"{self.path} does not exist or is not a file")
        manifest = read_manifest(manifest_file) if manifest_file is not None else None
        if manifest is not None:
            files = [manifest_file.parent / shard.file for shard in manifest.shards]
            if manifest.dataset != self.format.name:
                raise DatasetFormatError(f"{manifest_file} lists shards of a {manifest.dataset}, not of a {self.format.name}")
        damaged: list[DamagedPart] = []
        opened: list[tuple[DatasetReader, range | None]] = []
        for position, file in enumerate(files):
            listed = manifest.shards[position].scenes if manifest is not None else None
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DatasetRecoveredWarning)
                    reader = DatasetReader(file, format=self.format)
            except ValueError as error:
                if manifest is None:
                    raise ValueError(f"{self.path}: {error}") from None
                damaged.append(DamagedPart(0, 0, listed, f"the shard cannot be read ({error})", file.name))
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
                "`relsim check` lists every damaged part"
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
        for _, reader, mine in sorted(parts, key=lambda part: part[0]):
            for index, data in reader.iter_raw(reader.position_of(min(mine)), reader.position_of(max(mine)) + 1):
                if index in mine:
                    yield index, data

    def close(self) -> None:
        for reader in self._readers:
            reader.close()


def _span(indices: range | None) -> str:
    if indices is None:
        return "(unknown)"
    return f"{indices.start}..{indices.stop - 1}" if len(indices) else "(none)"
