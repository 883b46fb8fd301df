"""Sharded datasets on disk: shard file names, the sealed manifest, and the files a dataset path names.

``torchrun --nproc-per-node W -m relsim record out.mcap ...`` writes shard r of W as
``out-0000r-of-0000W.mcap`` beside ``out.mcap`` (each a complete dataset file with the scenes
``first..stop-1`` of the recording and a :data:`relsim.datasets.format.SHARD_FIELD` in its metadata), and
rank 0 writes the manifest ``out.shards.json`` (sealed by a SHA-256 digest) when every shard is complete.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from relsim.datasets.format import DatasetDamagedError, DatasetFormatError
from relsim.files import replace_when_complete

#: Format tag of the manifests this code writes and reads.
MANIFEST_FORMAT = "relsim-shards-1"
#: A manifest's name: the dataset's stem and this suffix.
MANIFEST_SUFFIX = ".shards.json"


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


def folder_contents(folder: Path) -> tuple[Path | None, list[Path]]:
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
        found, files = folder_contents(path)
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
