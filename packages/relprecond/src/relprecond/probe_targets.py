"""The ground-truth relations of a task scene's ordered object pairs (a, b): the targets of ``relprecond probe``.

Every target is computed from the exact objects (shapes and poses) and is defined only where it means
something (elsewhere None: the pair is left out, not negative): ``rests_on``, ``touch`` and ``above`` on
every pair; ``removal_moves`` on unstacking's (removed block, other block); ``in_stroke`` on cutting's
(knife, other object); ``in_path`` on sweeping's (stick, object), the stick made from the skill's
parameters. Lengths in metres; the definitions: docs/design/probe.md.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from relprecond.rules import exact_masks, in_knife_stroke, in_stick_path
from relprecond.schema import TaskScene
from relprecond.tasks.unstack import moved_blocks
from relvox import Cuboid, Cylinder, Knife, Pose, SceneObject, Sphere, signed_distance

TARGETS = ("rests_on", "touch", "above", "removal_moves", "in_stroke", "in_path")

#: How far b's lowest point may lie below a's highest for b to be above a [m]: half a 1 cm voxel, less
#: than the sensor can tell (a block resting on a slightly tilted one dips below the other's top corner).
ABOVE_TOLERANCE = 0.005
#: The largest surface gap of a block resting on another [m]: half a 1 cm voxel (the settled task scenes
#: rest within a millimetre; a wider gap is a block held up by something else).
REST_GAP = 0.005
#: The largest surface gap of two touching objects [m]: the pair scenes' sampler keeps every pair at least
#: this far apart, so "touch" is what the encoder's training data never shows.
TOUCH_GAP = 0.002
#: The least overlap of two footprints [m]: footprints that overlap by less only graze (objects placed
#: edge to edge), which no 1 cm voxel shows.
FOOTPRINT_OVERLAP = 0.001


@dataclass(frozen=True)
class PairTargets:
    """One ordered pair of a scene and its targets.

    Attributes:
        anchor, referrant: indices into the scene's objects (the sweeping stick: ``len(objects)``).
        targets: {target: True, False or None (not defined on this pair)}, every name of :data:`TARGETS`.
    """

    anchor: int
    referrant: int
    targets: dict[str, bool | None]


def stick_of(scene: TaskScene) -> SceneObject:
    """The sweeping stick at its start (a cuboid of the skill's ``tool_size`` at ``tool_start``); it is not
    one of the scene's objects, and no sensor saw it."""
    return SceneObject(Cuboid(tuple(scene.skill["tool_size"])), Pose.from_xyz_yaw(tuple(scene.skill["tool_start"])), name="tool")


def _hull(points: np.ndarray) -> np.ndarray:
    """(K, 2) the corners of the convex hull of (P, 2) points, counter-clockwise."""
    from scipy.spatial import ConvexHull

    return points[ConvexHull(points).vertices]


def footprint_overlap(first: np.ndarray, second: np.ndarray) -> float:
    """How deep two convex (K, 2) footprints overlap [m] (negative: how far apart along the best axis),
    by the separating axes of their edges."""
    normals = []
    for polygon in (first, second):
        edges = np.roll(polygon, -1, axis=0) - polygon
        normals.append(np.stack([edges[:, 1], -edges[:, 0]], axis=1))
    axes = np.concatenate(normals)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    a, b = first @ axes.T, second @ axes.T  # (K, A) projections
    return float((np.minimum(a.max(axis=0), b.max(axis=0)) - np.maximum(a.min(axis=0), b.min(axis=0))).min())


@dataclass(frozen=True)
class _Extent:
    """An exact object's lowest and highest point [m] and its xy footprint (its convex hull, (K, 2) [m])."""

    bottom: float
    top: float
    footprint: np.ndarray

    @classmethod
    def of(cls, obj: SceneObject) -> _Extent:
        vertices = np.asarray(obj.world_mesh().vertices)
        return cls(float(vertices[:, 2].min()), float(vertices[:, 2].max()), _hull(vertices[:, :2]))


def _geometric(lower: _Extent, upper: _Extent, gap: float | None) -> dict[str, bool | None]:
    """``rests_on``, ``touch`` and ``above`` of the pair (a = ``lower``, b = ``upper``); ``gap``: their
    surface gap (None for mesh shapes: rests_on and touch undefined)."""
    overlapping = footprint_overlap(lower.footprint, upper.footprint) > FOOTPRINT_OVERLAP
    above = upper.bottom >= lower.top - ABOVE_TOLERANCE and overlapping
    return {
        "rests_on": None if gap is None else bool(above and gap <= REST_GAP),
        "touch": None if gap is None else bool(gap <= TOUCH_GAP),
        "above": bool(above),
    }


def _surface_gap(first: SceneObject, second: SceneObject) -> float | None:
    """The surface gap of two objects [m] as the targets need it (None where either is a mesh shape): exact
    up to ``REST_GAP``; beyond, the gap of their bounding boxes, a lower bound that is already larger than
    every tolerance (and about a hundred times cheaper than :func:`relvox.signed_distance`)."""
    (low_a, high_a), (low_b, high_b) = first.world_bounds(), second.world_bounds()
    box_gap = float(np.linalg.norm(np.maximum(0.0, np.maximum(low_b - high_a, low_a - high_b))))
    if box_gap > REST_GAP:
        primitives = all(isinstance(obj.shape, (Cuboid, Cylinder, Knife, Sphere)) for obj in (first, second))
        return box_gap if primitives else None  # signed_distance's shapes
    return signed_distance(first, second)


def scene_pair_targets(scene: TaskScene, visible: Sequence[int], *, masks: np.ndarray | None = None) -> list[PairTargets]:
    """The targets of every ordered pair (a, b), a != b, of the ``visible`` objects of ``scene``, and for a
    sweeping scene of every (stick, visible object); ``masks``: the scene's :func:`relprecond.rules.exact_masks`
    where the caller has them."""
    extents = [_Extent.of(obj) for obj in scene.objects]
    masks = exact_masks(scene) if masks is None else masks
    gaps: dict[tuple[int, int], float | None] = {}
    for k, a in enumerate(visible):
        for b in visible[k + 1 :]:
            gaps[a, b] = gaps[b, a] = _surface_gap(scene.objects[a], scene.objects[b])
    moved = moved_blocks(scene.outcome) if scene.task == "unstack" and "moved" in scene.outcome else None
    names = [obj.name for obj in scene.objects]
    rows = []
    for a in visible:
        for b in visible:
            if a == b:
                continue
            targets: dict[str, bool | None] = dict.fromkeys(TARGETS)
            targets.update(_geometric(extents[a], extents[b], gaps[a, b]))
            label_a, label_b = scene.objects[a].label, scene.objects[b].label
            if moved is not None and label_a == "remove" and label_b == "block":
                targets["removal_moves"] = names[b] in moved
            if scene.task == "cut" and label_a == "knife":
                targets["in_stroke"] = in_knife_stroke(masks[a], masks[b], scene.grid)
            rows.append(PairTargets(int(a), int(b), targets))
    if scene.task == "sweep":
        stick = len(scene.objects)
        for b in visible:
            targets = dict.fromkeys(TARGETS)
            targets["in_path"] = in_stick_path(masks[b], scene.grid, scene.skill)
            rows.append(PairTargets(stick, int(b), targets))
    return rows
