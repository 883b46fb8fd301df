"""Read a saved .rrd back: which entities and archetypes it holds, and every row's times and values.

Built on ``rerun.chunk.RrdReader``. Rows are ordered by their time points and then by logging order, so
two recordings of the same data compare equal however Rerun chunked them (row and chunk ids differ run to
run and are left out).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: A row's time points: ((timeline, value), ...) sorted by timeline name, values as integers (nanoseconds
#: for timestamp and duration timelines); () for static data.
TimePoint = tuple[tuple[str, int], ...]


@dataclass
class RecordingContents:
    """One recording store of an .rrd file.

    Attributes:
        application_id, recording_id: the store's identity.
        archetypes: entity path -> archetype names of its columns.
        data: (entity path, component) -> [(time point, value), ...] in time order.
    """

    application_id: str
    recording_id: str
    archetypes: dict[str, set[str]] = field(default_factory=dict)
    data: dict[tuple[str, str], list[tuple[TimePoint, Any]]] = field(default_factory=dict)

    @property
    def entities(self) -> set[str]:
        return set(self.archetypes)

    def rows(self, entity: str, component: str) -> list[tuple[TimePoint, Any]]:
        """The rows of one component (``Archetype:field``, e.g. ``Boxes3D:half_sizes``); [] if absent."""
        return self.data.get((entity, component), [])

    def values(self, entity: str, component: str) -> list[Any]:
        """The values of :meth:`rows`, without their times."""
        return [value for _, value in self.rows(entity, component)]

    def at(self, entity: str, component: str, timeline: str, value: int) -> list[Any]:
        """The values logged at ``timeline == value`` (static values count everywhere)."""
        return [v for point, v in self.rows(entity, component) if not point or dict(point).get(timeline) == value]

    def comparable(self) -> dict[tuple[str, str], list[tuple[TimePoint, Any]]]:
        """The data without the property entity (what two runs of one command must agree on)."""
        return {key: rows for key, rows in self.data.items() if not key[0].startswith("/__properties")}


def _integers(column: Any) -> list[int | None]:
    """A timeline column as integers (sequence values, or nanoseconds for timestamps and durations)."""
    import pyarrow as pa

    if pa.types.is_temporal(column.type):
        column = column.cast(pa.int64())
    return column.to_pylist()


def _field_kind(field_: Any) -> str:
    metadata = field_.metadata or {}
    return (metadata.get(b"rerun:kind") or b"").decode()


def read_recording(path: Path, *, blueprint: bool = False) -> RecordingContents:
    """The first recording (or, with ``blueprint``, blueprint) store of an .rrd file.

    Raises:
        ValueError: the file is missing, not an .rrd, or holds no such store.
    """
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} does not exist")
    try:
        reader = RrdReader(path)
        stores = reader.blueprints() if blueprint else reader.recordings()
    except Exception as error:  # the bindings raise their own types
        raise ValueError(f"{path} is not a readable .rrd file: {error}") from None
    if not stores:
        raise ValueError(f"{path} holds no {'blueprint' if blueprint else 'recording'}")
    store = stores[0]
    contents = RecordingContents(store.application_id, store.recording_id)
    gathered: dict[tuple[str, str], list[tuple[TimePoint, bytes, Any]]] = defaultdict(list)
    archetypes: dict[str, set[str]] = defaultdict(set)
    for chunk in reader.stream(store=store):
        batch = chunk.to_record_batch()
        entity = chunk.entity_path
        kinds = {f.name: _field_kind(f) for f in batch.schema}
        timelines = sorted(name for name, kind in kinds.items() if kind == "index")
        times = {name: _integers(batch.column(name)) for name in timelines}
        row_ids = batch.column(next(n for n, k in kinds.items() if k == "control")).to_pylist()
        for f in batch.schema:
            if kinds[f.name] != "data":
                continue
            archetype = (f.metadata or {}).get(b"rerun:archetype", b"").decode()
            archetypes[entity].add(archetype)
            for row, value in enumerate(batch.column(f.name).to_pylist()):
                if value is None:
                    continue
                point = tuple((name, stamp) for name in timelines if (stamp := times[name][row]) is not None)
                gathered[(entity, f.name)].append((point, row_ids[row], value))
        archetypes.setdefault(entity, set())
    for key, rows in gathered.items():
        rows.sort(key=lambda item: (item[0], item[1]))
        contents.data[key] = [(point, value) for point, _, value in rows]
    contents.archetypes = dict(archetypes)
    return contents


def blueprint_views(path: Path) -> list[tuple[str, str]]:
    """(name, view class) of every view in the .rrd's blueprint, sorted (classes: "3D", "TimeSeries", ...)."""
    contents = read_recording(path, blueprint=True)
    views = []
    for (entity, component), rows in contents.data.items():
        if component == "ViewBlueprint:class_identifier":
            names = contents.values(entity, "ViewBlueprint:display_name")
            views.append((names[-1][0] if names else "", rows[-1][1][0]))
    return sorted(views)
