"""Explicit task scenes (``make-task TASK --scenes-from specs.jsonl``): one JSON object per line.

Every line holds ``objects`` (as :meth:`relvox.SceneObject.to_spec` writes them: positions [m] in the world
frame, the table the plane z = 0, angles [rad]) and the task's fields (unstack ``remove``; cut ``knife`` and
``food``; sweep the optional tool placement), optionally ``family`` and ``part``. Blank and # lines are
skipped; a bad line is refused naming its number and field, and so is a scene of one object, objects
that overlap by more than 1 mm and objects that float (docs/design/separation.md). The fields:
docs/design/tasks.md.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from relprecond.tasks.common import FAMILIES, PARTS, Candidate, Pool
from relprecond.tasks.sweep import SweepConfig, tool_for
from relvox import Knife, Pose, SceneObject, height_above_table, signed_distance

#: Deepest overlap between two objects of a spec that counts as touching [m].
OVERLAP_TOLERANCE = 1e-3
#: Largest gap to the table or to a resting object that still counts as resting on it [m].
SUPPORT_TOLERANCE = 2e-3


def _index(spec: dict[str, Any], name: str, count: int, line: int) -> int:
    value = spec.get(name)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < count:
        raise ValueError(f"line {line}: field {name!r} must be an object index in 0..{count - 1}, got {value!r}")
    return value


def _number(spec: dict[str, Any], name: str, line: int) -> float | None:
    value = spec.get(name)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"line {line}: field {name!r} must be a finite number, got {value!r}")
    return float(value)


def _objects(spec: dict[str, Any], line: int) -> list[SceneObject]:
    items = spec.get("objects")
    if not isinstance(items, list) or not items:
        raise ValueError(f"line {line}: field 'objects' must be a non-empty list of object specs")
    objects = []
    for number, item in enumerate(items):
        if not isinstance(item, dict):
            raise ValueError(f"line {line}: objects[{number}] must be an object spec, got {item!r}")
        item = dict(item)
        if "rotation" not in item:
            yaw = _number(item, "yaw", line) or 0.0
            item["rotation"] = Pose.from_xyz_yaw((0, 0, 0), yaw).rotation.tolist()
        try:
            obj = SceneObject.from_spec(item)
        except ValueError as error:
            raise ValueError(f"line {line}: objects[{number}]: {error}") from None
        if height_above_table(obj) < -1e-6 and not isinstance(obj.shape, Knife):
            raise ValueError(f"line {line}: objects[{number}] reaches below the table (z = 0)")
        objects.append(SceneObject(obj.shape, obj.pose, None, obj.name or f"object_{number}"))
    return objects


def _bounds_gap(first: SceneObject, second: SceneObject) -> float:
    """A lower bound of the distance between two objects: the gap between their world boxes [m]."""
    a, b = first.world_bounds(), second.world_bounds()
    return float(np.max(np.maximum(a[0] - b[1], b[0] - a[1])))


def _distances(objects: list[SceneObject]) -> dict[tuple[int, int], float]:
    """Signed distances [m] of the pairs (i < j) whose world boxes come within the support tolerance."""
    found = {}
    for i, first in enumerate(objects):
        for j in range(i + 1, len(objects)):
            if _bounds_gap(first, objects[j]) <= SUPPORT_TOLERANCE:
                distance = signed_distance(first, objects[j])
                if distance is not None:
                    found[i, j] = distance
    return found


def check_contacts(objects: list[SceneObject], line: int, *, held: frozenset[int] = frozenset()) -> None:
    """Refuse a scene whose objects overlap, or that float, with a message naming the objects.

    An object rests when a chain of objects, each within :data:`SUPPORT_TOLERANCE` of the next, links it
    to the table; ``held`` objects (a knife in the robot's hand) need no support and give none. Mesh shapes
    are not checked against others (their distance is not computed).
    """
    if len(objects) < 2:
        raise ValueError(f"line {line}: a scene needs at least 2 objects (preconditions are learned from relations between them)")
    distances = _distances(objects)
    for (i, j), distance in distances.items():
        if distance < -OVERLAP_TOLERANCE:
            raise ValueError(
                f"line {line}: objects[{i}] and objects[{j}] overlap by {-distance * 1e3:.1f} mm "
                f"(at most {OVERLAP_TOLERANCE * 1e3:.0f} mm)"
            )
    heights = [height_above_table(obj) for obj in objects]
    resting = {i for i, height in enumerate(heights) if height <= SUPPORT_TOLERANCE and i not in held}
    grew = True
    while grew:
        grew = False
        for (i, j), distance in distances.items():
            if distance <= SUPPORT_TOLERANCE and not held & {i, j} and (i in resting) != (j in resting):
                resting |= {i, j}
                grew = True
    floating = [i for i in range(len(objects)) if i not in resting | held]
    if floating:
        gaps = {}  # (floating object, its nearest support) -> the gap between them [m]
        for i in floating:
            gaps[i, "the table"] = heights[i]
            for j in sorted(resting):
                signed = signed_distance(objects[i], objects[j])
                gaps[i, f"objects[{j}]"] = _bounds_gap(objects[i], objects[j]) if signed is None else signed
        (lowest, support), gap = min(gaps.items(), key=lambda item: item[1])
        raise ValueError(
            f"line {line}: objects[{lowest}] floats {gap * 1e3:.1f} mm clear of its nearest support ({support}); "
            f"an object must rest within {SUPPORT_TOLERANCE * 1e3:.0f} mm of the table or of a resting object"
        )


def candidate_from_spec(task: str, spec: dict[str, Any], line: int) -> tuple[Candidate, Pool]:
    """The candidate and pool of one explicit scene of ``task``."""
    objects = _objects(spec, line)
    candidate, pool = _task_candidate(task, spec, objects, line)
    check_contacts(objects, line, held=frozenset([spec["knife"]]) if task == "cut" else frozenset())
    return candidate, pool


def _task_candidate(task: str, spec: dict[str, Any], objects: list[SceneObject], line: int) -> tuple[Candidate, Pool]:
    family, part = spec.get("family", "standard"), spec.get("part", "test")
    if family not in FAMILIES or part not in PARTS:
        raise ValueError(f"line {line}: 'family' must be one of {FAMILIES} and 'part' one of {PARTS}")
    if task == "unstack":
        remove = _index(spec, "remove", len(objects), line)
        labelled = [SceneObject(o.shape, o.pose, "remove" if i == remove else "block", o.name) for i, o in enumerate(objects)]
        candidate = Candidate(
            labelled, list(range(len(objects))), {"remove": remove, "structure": "explicit"}, {"removed": remove}
        )
        return candidate, Pool(len(objects), family, part, 1)
    if task == "cut":
        knife, food = _index(spec, "knife", len(objects), line), _index(spec, "food", len(objects), line)
        if knife == food or not isinstance(objects[knife].shape, Knife):
            raise ValueError(f"line {line}: 'knife' must index a knife shape and differ from 'food'")
        order = [knife, food] + [i for i in range(len(objects)) if i not in (knife, food)]
        names = ["knife", "food"] + ["distractor"] * (len(objects) - 2)
        labelled = [
            SceneObject(objects[i].shape, objects[i].pose, label, objects[i].name) for i, label in zip(order, names, strict=True)
        ]
        skill = {"knife": 0, "food": 1, "perturbations": ["explicit"]}
        return Candidate(labelled, list(range(1, len(labelled))), skill), Pool(len(objects) - 2, family, part, 1)
    if task == "sweep":
        config = SweepConfig()
        tool, displacement, skill = tool_for(objects, config)
        front = _number(spec, "tool_front_x", line)
        y, z, travel = (_number(spec, name, line) for name in ("tool_y", "tool_z", "travel"))
        position = tool.pose.position.copy()
        if front is not None:
            position[0] = front - 0.5 * config.tool_size[0]
        position[1] = position[1] if y is None else y
        position[2] = position[2] if z is None else z
        if travel is not None:
            if travel <= 0:
                raise ValueError(f"line {line}: field 'travel' must be > 0, got {travel}")
            displacement = np.array([travel, 0.0, 0.0])
        tool = SceneObject(tool.shape, Pose(position, tool.pose.rotation), name="tool")
        skill.update({"tool_start": position.tolist(), "tool_front_start": float(position[0] + 0.5 * config.tool_size[0])})
        skill["travel"] = float(displacement[0])
        return Candidate(objects, list(range(len(objects))), skill, {"tool": tool, "displacement": displacement}), Pool(
            len(objects), family, part, 1
        )
    raise ValueError(f"unknown task {task!r}")
