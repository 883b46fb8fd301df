"""Dataset formats: what a kind of relsim dataset holds, its errors, and the metadata digest.

relsim's own format (:data:`PAIR_FORMAT`) holds ``relsim.v2.PairScene`` messages (and reads version 1); other packages register
formats of their own (relprecond's task scenes) and share the writer, reader and checks. The file
layout and its integrity rules are described in docs/design/datasets.md.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from relsim.physics import Effect
from relsim.scenes import PairScene
from relsim.schema import OLDER_VERSIONS, SCENE_MESSAGE, SCHEMA_VERSION, PairSceneMessage, decode_scene, encode_scene

if TYPE_CHECKING:
    from google.protobuf.message import Message

#: Log time of scene i in a dataset file [ns]: i seconds, so that viewers show scenes on a timeline.
SCENE_TIME_NS = 1_000_000_000
#: The metadata field that seals a metadata record: SHA-256 of its name and other fields (see :func:`metadata_digest`).
DIGEST_FIELD = "metadata_sha256"
#: Metadata field of a shard of a sharded recording (see :mod:`relsim.datasets.shards`): JSON
#: ``{"rank": r, "ranks": W, "first": i, "stop": j}``, the shard holding scenes ``i..j-1`` of the dataset.
SHARD_FIELD = "shard"
#: The metadata fields that make a dataset what it is: a resume must find them equal, and so must the
#: shards of one recording (but for their own part).
IDENTITY_FIELDS = ("config", "scenes_from_sha256", SHARD_FIELD)


class DatasetRecoveredWarning(UserWarning):
    """A damaged or unfinished dataset was read around the damage."""


class DatasetDamagedError(ValueError):
    """A requested scene, or the whole file, lies in a damaged part of the file."""


class DatasetFormatError(ValueError):
    """The file is not a relsim dataset of this schema version (foreign, or written by another version)."""


class ForeignDatasetError(DatasetFormatError):
    """The file is of another kind: another dataset format's MCAP file, an MCAP file of none, or not MCAP."""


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
        checker: the command that reads such a file whole and lists its damage (for messages).
        older_versions: older schema versions this code still reads, each with its message name; their
            messages must decode with ``message_class`` (fields only added). Files of them are read, never
            resumed.
    """

    name: str
    topic: str
    metadata_name: str
    schema_version: int
    message_class: type[Message]
    encode: Callable[[Any], tuple[int, bytes]]
    decode: Callable[[bytes], Any]
    writer: str
    checker: str = "relsim check"
    older_versions: dict[int, str] = field(default_factory=dict)

    @property
    def message_name(self) -> str:
        """Full name of the protobuf message (the MCAP schema name)."""
        return self.message_class.DESCRIPTOR.full_name

    def message_name_of(self, version: int) -> str | None:
        """The message name of schema ``version``, or None for a version this code does not read."""
        if version == self.schema_version:
            return self.message_name
        return self.older_versions.get(version)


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
    older_versions=dict(OLDER_VERSIONS),
)
assert PAIR_FORMAT.message_name == SCENE_MESSAGE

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


def registered_formats() -> dict[str, DatasetFormat]:
    """The known formats by metadata record name (relsim's own and those of :func:`register_format`)."""
    return dict(_FORMATS)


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
