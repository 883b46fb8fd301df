"""Saved precondition models (``.relp`` files): a JSON card and named arrays, sealed by a SHA-256 digest.

Layout: the line ``relprecond model 1``, then ``sha256 `` and the hex digest of everything after that line
and a newline; then the card's length (8 bytes, little-endian) and the card (UTF-8 JSON); then the
arrays, a ``torch.save`` of a flat {name: tensor} dict, read back with ``weights_only=True``, so that
loading a file never runs pickled code. The file is written beside its target and renamed over it when
complete. What the card holds is described in :mod:`relprecond.precondition`.
"""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import struct
from pathlib import Path
from typing import Any

import numpy as np

MODEL_FORMAT = "relprecond-model-1"
MODEL_SUFFIX = ".relp"
_HEADER = b"relprecond model 1\nsha256 "
_HEADER_BYTES = len(_HEADER) + 64 + 1

#: How other files start, to say what a foreign file really is.
_FOREIGN = (
    (b"\x89MCAP", "an MCAP file (a relsim pair dataset or a relprecond task file)"),
    (b"relembed checkpoint", "a relembed encoder checkpoint"),
    (b"PK\x03\x04", "a zip file (a bare torch.save file?)"),
    (b"{", "a JSON file"),
    (b"relprecond model", "a relprecond model of another version of the format"),
)


def write_model(path: Path, card: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write ``card`` (JSON-compatible) and ``arrays`` to ``path`` (beside it, then renamed over it)."""
    import torch

    from relsim.files import replace_when_complete

    tensors = {name: torch.from_numpy(np.ascontiguousarray(value)) for name, value in arrays.items()}
    buffer = io.BytesIO()
    torch.save(tensors, buffer)
    card_bytes = json.dumps(card, sort_keys=True).encode()
    body = struct.pack("<Q", len(card_bytes)) + card_bytes + buffer.getvalue()
    with replace_when_complete(Path(path)) as stream:
        stream.write(_HEADER + hashlib.sha256(body).hexdigest().encode() + b"\n")
        stream.write(body)


def what_file_is(head: bytes) -> str:
    """What a file that starts with ``head`` looks like ("an MCAP file ...", "empty", "unknown bytes")."""
    if not head:
        return "an empty file"
    for start, name in _FOREIGN:
        if head.startswith(start):
            return name
    return "of unknown content"


def read_model(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(card, arrays) of a file of :func:`write_model`.

    Raises:
        ValueError: a missing, foreign, cut-off or damaged file (one line that says which and what it is).
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"model {path} does not exist")
    with open(path, "rb") as stream:  # the header first: a foreign file (a large dataset) is not read whole
        head = stream.read(_HEADER_BYTES)
        if not head.startswith(_HEADER) or len(head) < _HEADER_BYTES or not head.endswith(b"\n"):
            if head and (_HEADER.startswith(head) or head.startswith(_HEADER)):
                raise ValueError(f"{path} is a cut-off relprecond model ({len(head)} bytes): train it again")
            raise ValueError(f"{path} is not a relprecond model: it is {what_file_is(head)}")
        body = stream.read()
    if hashlib.sha256(body).hexdigest().encode() != head[len(_HEADER) : -1]:
        raise ValueError(
            f"{path} is damaged: its SHA-256 digest does not match its content (a changed bit, or a cut-off copy); train it again"
        )
    try:
        (length,) = struct.unpack("<Q", body[:8])
        card = json.loads(body[8 : 8 + length].decode())
        loaded = torch.load(io.BytesIO(body[8 + length :]), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(f"{path} is not a relprecond model: it holds Python objects other than tensors") from None
    except Exception as error:  # a sealed file that still does not parse was written by something else
        raise ValueError(f"{path} is not a readable relprecond model ({type(error).__name__}: {str(error)[:200]})") from None
    if not isinstance(card, dict) or card.get("format") != MODEL_FORMAT:
        found = card.get("format") if isinstance(card, dict) else type(card).__name__
        raise ValueError(f"{path} is not a relprecond model of format {MODEL_FORMAT} (format: {found!r})")
    if not isinstance(loaded, dict) or not all(isinstance(v, torch.Tensor) for v in loaded.values()):
        raise ValueError(f"{path} is not a relprecond model: its arrays are not a mapping of tensors")
    return card, {str(name): tensor.numpy() for name, tensor in loaded.items()}
