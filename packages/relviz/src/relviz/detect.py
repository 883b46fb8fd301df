"""What a file is, from its contents (not its name): the dispatcher of ``relviz replay``.

MCAP files by their metadata records (relsim pairs, relprecond tasks), zip archives (embeddings or a
checkpoint), JSON (relprecond results), JSON lines (a training log; scene specs are refused with what to do)
and run folders. Each kind is shown by a module of its own (:data:`VIEWS`); :data:`NOT_YET` lists kinds
recognised but not shown. The rules: docs/design/viewer.md.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

from relsim.datasets.manifest import MANIFEST_SUFFIX, dataset_files

MCAP_MAGIC = b"\x89MCAP0\r\n"

#: Kinds relviz shows, and the module that does.
VIEWS = {
    "pairs": "relviz.pairs",
    "checkpoint": "relviz.training",
    "training-log": "relviz.training",
    "embeddings": "relviz.embeddings",
    "task": "relviz.tasks",
    "predictions": "relviz.predictions",
}

#: Kinds recognised but not shown yet: what they are and what adds them (none at present).
NOT_YET: dict[str, tuple[str, str]] = {}


class UnsupportedFileError(ValueError):
    """A file relviz recognises but cannot show (yet), or does not recognise at all."""


@dataclass(frozen=True)
class Detected:
    """A recognised file: its ``kind`` (a key of :data:`VIEWS` or :data:`NOT_YET`) and the path to read."""

    kind: str
    path: Path


def _mcap_names(path: Path) -> tuple[set[str], set[str], set[str]]:
    """(metadata record names, schema names, topics) of an MCAP file, read as far as it is intact."""
    from mcap.records import Channel, Metadata, Schema
    from mcap.stream_reader import StreamReader

    metadata, schemas, topics = set(), set(), set()
    with open(path, "rb") as stream:
        try:
            for number, record in enumerate(StreamReader(stream, skip_magic=False).records):
                if isinstance(record, Metadata):
                    metadata.add(record.name)
                elif isinstance(record, Schema):
                    schemas.add(record.name)
                elif isinstance(record, Channel):
                    topics.add(record.topic)
                if "relsim" in metadata or "relprecond" in metadata or number > 100_000:
                    break
        except Exception:  # damage: what was read before it is all there is
            pass
    return metadata, schemas, topics


def _mcap_kind(path: Path) -> str:
    metadata, schemas, topics = _mcap_names(path)
    if "relsim" in metadata:
        return "pairs"
    if (
        "relprecond" in metadata
        or any(s.startswith("relprecond.") for s in schemas)
        or any(t.startswith("/relprecond") for t in topics)
    ):
        return "task"
    shown = ", ".join(sorted(metadata)) or "none"
    raise UnsupportedFileError(
        f"{path} is an MCAP file but not one of this workspace's (metadata records: {shown}; schemas: "
        f"{', '.join(sorted(schemas)) or 'none'}): relviz reads relsim pair datasets and relprecond task datasets"
    )


def _zip_kind(path: Path) -> str:
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except zipfile.BadZipFile:
        raise UnsupportedFileError(f"{path} is a damaged zip archive (a truncated .npz or checkpoint?)") from None
    if "embeddings.npy" in names:
        return "embeddings"
    if any(name.endswith("data.pkl") for name in names):
        return "checkpoint"
    raise UnsupportedFileError(f"{path} is a zip archive but neither `relembed embed` output nor a checkpoint")


def _json_kind(path: Path, text: str) -> str:
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        lines = [line for line in text.splitlines() if line.strip()]
        try:
            data = json.loads(lines[0])  # JSON lines: the first record tells
        except (json.JSONDecodeError, IndexError):
            raise UnsupportedFileError(f"{path} is neither JSON nor JSON lines (damaged?)") from None
    if isinstance(data, dict) and "epoch" in data:
        return "training-log"
    if isinstance(data, dict) and "anchor" in data and "referrant" in data:
        raise UnsupportedFileError(
            f"{path} holds relsim scene specs (the input of `relsim record --scenes-from`): record them, then replay the dataset"
        )
    if isinstance(data, dict) and isinstance(data.get("objects"), list) and "format" not in data:
        raise UnsupportedFileError(
            f"{path} holds relprecond task scene specs (the input of `relprecond make-task --scenes-from`): make the task "
            "dataset, then replay it"
        )
    if isinstance(data, dict) and (
        str(data.get("format", "")).startswith("relprecond") or "predictions" in data or "results" in data
    ):
        return "predictions"
    raise UnsupportedFileError(
        f"{path} is JSON but not a file relviz knows "
        "(not a relembed log.jsonl; no relprecond 'format', 'predictions' or 'results')"
    )


def detect(path: Path) -> Detected:
    """Recognise ``path``; raises :class:`UnsupportedFileError` (a ValueError) with the reason."""
    path = Path(path)
    if path.is_dir():
        checkpoint = path / "checkpoint.pt"
        if checkpoint.is_file():
            return Detected("checkpoint", checkpoint)
        raise UnsupportedFileError(f"{path} is a folder without a checkpoint.pt (not a relembed run)")
    if not path.exists():
        raise UnsupportedFileError(f"{path} does not exist")
    if not path.is_file():
        raise UnsupportedFileError(f"{path} is not a regular file")
    if path.name.endswith(MANIFEST_SUFFIX):  # a sharded recording (torchrun): the kind of its shards
        try:
            first = dataset_files(path)[0]
        except (ValueError, IndexError) as error:
            raise UnsupportedFileError(f"{path}: {error or 'a shard manifest without shards'}") from None
        return Detected(_mcap_kind(first), path)
    with open(path, "rb") as stream:
        head = stream.read(8)
    if not head:
        raise UnsupportedFileError(f"{path} is empty")
    if head == MCAP_MAGIC:
        return Detected(_mcap_kind(path), path)
    if head.startswith(b"PK"):
        return Detected(_zip_kind(path), path)
    if head[:1] == b"\x80":
        return Detected("checkpoint", path)  # a legacy (non-zip) torch pickle; the loader has the last word
    if head.lstrip()[:1] in (b"{", b"["):
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            raise UnsupportedFileError(f"{path} is not text (damaged JSON?)") from None
        return Detected(_json_kind(path, text), path)
    raise UnsupportedFileError(
        f"{path} is not a file relviz knows (relsim or relprecond .mcap, relembed checkpoint.pt, log.jsonl or embeddings "
        ".npz, relprecond eval result .json)"
    )


def refuse_not_yet(detected: Detected) -> None:
    """Raise the message for a kind that relviz does not show yet (no-op for shown kinds)."""
    from relviz import __version__

    if detected.kind in NOT_YET:
        what, plan = NOT_YET[detected.kind]
        raise UnsupportedFileError(
            f"{detected.path} is {what}, which relviz {__version__} cannot show yet (the file type did not exist when it "
            f"was written): {plan}"
        )
