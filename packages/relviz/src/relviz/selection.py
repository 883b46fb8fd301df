"""Scene selections such as ``0:50``, ``7``, ``0:100:10`` or ``3,8,20:25`` (``--scenes``).

Each part is a scene index or a Python-style slice ``start:stop[:step]`` over scene indices (the index
relsim gives a scene, which is also its time in the file), so ``0:50`` means scenes 0..49 whichever of
them the file holds. Negative numbers are not accepted: they would depend on the file's length.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class SceneSelection:
    """A union of index ranges; ``text`` is what the user wrote."""

    text: str
    ranges: tuple[range, ...]

    def pick(self, indices: Sequence[int]) -> list[int]:
        """The selected ones of ``indices`` (sorted, each once)."""
        return sorted(i for i in set(indices) if any(i in r for r in self.ranges))


def _number(text: str, spec: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"--scenes {spec!r}: {text!r} is not a scene index") from None
    if value < 0:
        raise ValueError(f"--scenes {spec!r}: scene indices are >= 0, got {value}")
    return value


def parse_selection(spec: str) -> SceneSelection:
    """Parse a ``--scenes`` value; raises ValueError with the reason."""
    ranges = []
    for part in spec.split(","):
        part = part.strip()
        if not part:
            raise ValueError(f"--scenes {spec!r}: empty part")
        fields = part.split(":")
        if len(fields) == 1:
            index = _number(fields[0], spec)
            ranges.append(range(index, index + 1))
            continue
        if len(fields) > 3:
            raise ValueError(f"--scenes {spec!r}: {part!r} has more than start:stop:step")
        start = _number(fields[0], spec) if fields[0] else 0
        stop = _number(fields[1], spec) if fields[1] else 2**63
        step = _number(fields[2], spec) if len(fields) == 3 and fields[2] else 1
        if step == 0:
            raise ValueError(f"--scenes {spec!r}: the step must be >= 1")
        ranges.append(range(start, stop, step))
    return SceneSelection(spec, tuple(ranges))


def choose_scenes(reader: Any, selection: SceneSelection) -> list[int]:
    """The selected scene indices of a dataset reader (relsim's, of any format); raises ValueError when there are none."""
    chosen = selection.pick(reader.indices)
    if not chosen:
        shown = f"indices {reader.indices[0]}..{reader.indices[-1]}" if reader.indices else "no scenes"
        raise ValueError(f"--scenes {selection.text} selects none of the scenes of {reader.path} (it holds {shown})")
    return chosen


def iter_scenes(reader: Any, chosen: Sequence[int], *, skip_damaged: bool, skipped: list[str], progress: bool) -> Iterator[Any]:
    """The chosen scenes of a dataset reader in order, under a progress bar. A scene that cannot be read
    is an error, or with ``skip_damaged`` left out and named in ``skipped``."""
    from tqdm import tqdm

    for index in tqdm(chosen, desc="logging scenes", unit="scene", disable=not progress, leave=False):
        try:
            scene = reader.scene(index)
        except (KeyError, ValueError) as error:
            if not skip_damaged:
                raise ValueError(f"{reader.path}: scene {index}: {error} (pass --allow-damaged to leave it out)") from None
            skipped.append(f"scene {index}: {error}")
            continue
        yield scene


def dataset_text(
    reader: Any, chosen: Sequence[int], selection: SceneSelection, *, kind: str, config: Any, hidden: Sequence[str]
) -> str:
    """The markdown of a dataset's text panel: ``kind`` (what the file is), the scene counts, and its
    metadata (without the ``hidden`` fields) and ``config`` as JSON."""
    metadata = {k: v for k, v in reader.metadata.items() if k not in hidden}
    return "\n".join(
        [
            f"### {Path(reader.path).name}",
            "",
            f"{kind}: {len(reader)} scenes"
            + (" (damaged file: intact scenes only)" if reader.recovered else "")
            + f"; showing {len(chosen)} (--scenes {selection.text})",
            "",
            "```json",
            json.dumps({"metadata": metadata, "config": config}, indent=1, sort_keys=True),
            "```",
        ]
    )
