"""Pair scenes: an anchor, a referrant around it, and the actions to try.

Poses are world poses [m]. Sampled scenes put the anchor at the world origin, upright, turned about z or
not, and the referrant by one of the placements (docs/design/physics.md, "Placements"); scenes from specs
may place and turn the anchor anywhere.

Every scene is a pure function of (seed, scene index), so any scene can be regenerated alone, a resumed
recording repeats exactly the scenes it lost, and scenes do not depend on how they were batched.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relsim.actions import PUSH_KINDS, Action, make_actions, release_action
from relsim.config import (
    MAX_DIMENSION,
    MAX_MAGNITUDE,
    MAX_OFFSET,
    MAX_POSITION,
    MIN_DIMENSION,
    STACK_PLACEMENTS,
    ActionConfig,
    SceneConfig,
)
from relsim.placement import is_upright, separation
from relvox import Cuboid, Cylinder, Pose, SceneObject, Sphere, sample_primitive

#: Smallest surface gap of a sampled placement [m]: the objects never start in contact.
MIN_GAP = 0.002
#: Overlap of the objects of a scene spec that is refused [m] (touching is fine; see :func:`overlapping`).
OVERLAP_TOLERANCE = 0.001
#: Largest surface gap of a touching placement [m] (where the near placement's gaps start).
TOUCH_GAP = MIN_GAP
#: Tilt of a leaning referrant about a horizontal axis [rad].
LEAN_TILT_RANGE = (math.radians(10.0), math.radians(40.0))
#: How far an overhanging referrant's centre lies beyond the anchor's top edge, as a share of the
#: referrant's own reach in that direction (below 1: part of it is still over the top).
OVERHANG_RANGE = (0.1, 0.9)
#: Largest yaw of either block of a stack [rad]: both near the table's axes.
STACK_YAW = math.radians(5.0)
#: Largest offset of a stacked block's centre from the other's, per axis, as a share of the smaller half size.
STACK_OFFSET = 0.25
#: Stream of a scene's generator that the placements added after the paper draw from (the placement of a
#: mix, thin objects, turned anchors), so that the paper's placements draw the scenes they always drew.
_EXTRA_STREAM = 1


@dataclass(frozen=True)
class PairScene:
    """One anchor/referrant pair and its actions.

    The anchor frame is the anchor's pose (its centre and its full rotation); effects are recorded in it.

    Attributes:
        index: scene index in the dataset.
        anchor: the static anchor; its pose is a world pose (sampled scenes: the world origin, upright,
            turned about z or not).
        referrant: the moved object; its pose is a world pose too.
        actions: the perturbations, each an independent rollout from this initial state; their directions
            are in the anchor frame (sampled scenes: turned with the anchor, so that action i pushes along
            the same world direction in every scene).
        placement: the placement that drew the scene (see :class:`relsim.config.SceneConfig`); "" for a
            scene from a spec.
    """

    index: int
    anchor: SceneObject
    referrant: SceneObject
    actions: tuple[Action, ...]
    placement: str = ""

    @property
    def centre_distance(self) -> float:
        """Distance between the anchor's and the referrant's centres [m]."""
        return float(np.linalg.norm(self.referrant.pose.position - self.anchor.pose.position))


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """The random generator of scene ``index`` under master ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def _random_direction(rng: np.random.Generator) -> np.ndarray:
    vector = rng.normal(size=3)
    return vector / np.linalg.norm(vector)


def _place_near(
    anchor: SceneObject, shape: Any, yaw: float, direction: np.ndarray, gap: float, limit: float
) -> SceneObject | None:
    """The referrant along ``direction`` from the anchor centre at surface gap ``gap`` (bisection), or None."""

    rotation = Pose.from_xyz_yaw(np.zeros(3), yaw).rotation  # checked once; the probes below share it

    def at(distance: float) -> SceneObject:
        return SceneObject(shape, Pose.trusted(np.asarray(distance * direction, dtype=np.float64), rotation))

    low, high = 0.0, limit
    if separation(anchor, at(high)) < gap:
        return None
    for _ in range(30):  # 0.5 m / 2^30: half a nanometre
        middle = 0.5 * (low + high)
        if separation(anchor, at(middle)) < gap:
            low = middle
        else:
            high = middle
    return SceneObject(shape, Pose.from_xyz_yaw(high * direction, yaw))


def sample_scene(index: int, *, seed: int, scene: SceneConfig, actions: ActionConfig, max_tries: int = 1000) -> PairScene:
    """Scene ``index``: shapes, placement (see :class:`SceneConfig`) and actions, all drawn from (seed, index)."""
    rng = scene_rng(seed, index)
    extra = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), _EXTRA_STREAM]))
    placement: str = scene.placement
    if placement == "mix":
        shares = scene.placement_shares
        placement = str(extra.choice(list(shares), p=np.array(list(shares.values())) / sum(shares.values())))
    kinds = ("cuboid",) if placement in STACK_PLACEMENTS else scene.kinds
    anchor_shape = _thin(sample_primitive(rng, size_range=scene.size_range, kinds=kinds), extra, scene)
    shape = _thin(sample_primitive(rng, size_range=scene.size_range, kinds=kinds), extra, scene)
    fixed_magnitude = float(rng.uniform(*actions.magnitude_range))
    turned = extra.random() < scene.turned_fraction
    anchor_yaw = float(extra.uniform(-scene.anchor_yaw_range, scene.anchor_yaw_range))
    if placement in STACK_PLACEMENTS:
        anchor_yaw, turned = float(rng.uniform(-STACK_YAW, STACK_YAW)), True
    # An unturned anchor keeps the identity pose bit for bit (the paper's scenes).
    anchor = SceneObject(anchor_shape, Pose.from_xyz_yaw(np.zeros(3), anchor_yaw) if turned else Pose.identity(), name="anchor")
    for _ in range(max_tries):
        if placement in ("uniform", "near", "mixed"):
            referrant, drawn = _place_paper(anchor, shape, rng, scene, placement)
        else:
            referrant, drawn = _PLACERS[placement](anchor, shape, rng, scene), placement
        if referrant is not None and np.linalg.norm(referrant.pose.position) <= scene.max_distance:
            distance = float(np.linalg.norm(referrant.pose.position))
            scene_actions = make_actions(
                fixed_magnitude=fixed_magnitude,
                centre_distance=distance,
                directions=actions.directions,
                adaptive=actions.adaptive,
                release=actions.release,
            )
            return PairScene(
                index,
                anchor,
                SceneObject(shape, referrant.pose, name="referrant"),
                _turned_with(scene_actions, anchor) if turned else tuple(scene_actions),
                placement=drawn,
            )
    raise ValueError(f"scene {index}: could not place the referrant within {scene.max_distance} m after {max_tries} tries")


def _turned_with(scene_actions: list[Action], anchor: SceneObject) -> tuple[Action, ...]:
    """The actions with their directions d turned into the anchor frame (R_a^T d): each then pushes along
    the same world direction whatever the anchor's turn (the pair grid's axes are the world's)."""
    rotation = anchor.pose.rotation
    return tuple(Action(a.kind, rotation.T @ a.direction, a.magnitude) for a in scene_actions)


def _thin(shape: Any, extra: np.random.Generator, scene: SceneConfig) -> Any:
    """``shape``, or with chance ``thin_fraction`` a flat one: a cuboid's or cylinder's height in ``thin_range``.

    A sphere stays as it is: a ball cannot be flat, and one under 1.8 cm across can fall between the sample
    points of a 1 cm grid and occupy no voxel (a slab of 1.5 cm always holds a layer of them)."""
    if not extra.random() < scene.thin_fraction:
        return shape
    height = float(extra.uniform(*scene.thin_range))
    if isinstance(shape, Cuboid):
        return Cuboid((shape.size[0], shape.size[1], height))
    if isinstance(shape, Cylinder):
        return Cylinder(radius=shape.radius, height=height)
    return shape


def _place_paper(
    anchor: SceneObject, shape: Any, rng: np.random.Generator, scene: SceneConfig, placement: str
) -> tuple[SceneObject | None, str]:
    """One try of the paper's placements ("near", "uniform" or their mix "mixed"): the referrant or None,
    and the placement drawn."""
    yaw = float(rng.uniform(-scene.yaw_range, scene.yaw_range))
    near = placement == "near" or (placement == "mixed" and rng.random() < scene.near_fraction)
    if near:
        gap = float(rng.uniform(MIN_GAP, max(MIN_GAP, scene.near_gap)))
        return _place_near(anchor, shape, yaw, _random_direction(rng), gap, scene.max_distance), "near"
    position = _random_direction(rng) * scene.max_distance * rng.random() ** (1 / 3)  # uniform in the ball
    referrant = SceneObject(shape, Pose.from_xyz_yaw(position, yaw))
    return (None if separation(anchor, referrant) < MIN_GAP else referrant), "uniform"


def _top(anchor: SceneObject) -> float:
    """Height of the (upright) anchor's top [m]."""
    return float(anchor.pose.position[2] + anchor.shape.local_bounds()[1, 2])


def _top_point(anchor: SceneObject, rng: np.random.Generator) -> np.ndarray:
    """A point drawn uniformly on the upright anchor's top face (a sphere's: its top point), world frame [m]."""
    shape = anchor.shape
    if isinstance(shape, Cuboid):
        local = np.array([*(rng.uniform(-0.5, 0.5, 2) * np.asarray(shape.size[:2])), 0.5 * shape.size[2]])
    elif isinstance(shape, Cylinder):
        radius, angle = shape.radius * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
        local = np.array([radius * math.cos(angle), radius * math.sin(angle), 0.5 * shape.height])
    else:
        assert isinstance(shape, Sphere), "pair scenes hold primitives only"
        local = np.array([0.0, 0.0, shape.radius])
    return anchor.pose.transform_points(local[None])[0]


def _reach(obj_shape: Any, yaw: float, direction: np.ndarray) -> float:
    """Distance from an upright shape's centre to the edge of its footprint along the horizontal unit
    ``direction`` when turned by ``yaw`` [m] (a sphere's: its radius)."""
    if isinstance(obj_shape, Cuboid):
        local = Pose.from_xyz_yaw(np.zeros(3), yaw).rotation.T @ direction
        halves = 0.5 * np.asarray(obj_shape.size[:2])
        return float(min(h / abs(c) for h, c in zip(halves, local[:2], strict=True) if abs(c) > 1e-12))
    return float(obj_shape.radius)


def _above(anchor: SceneObject, shape: Any, xy: np.ndarray, rotation: np.ndarray) -> SceneObject:
    """The upright referrant at ``xy`` lowered onto the anchor from above until they touch (bisection of the
    exact separation; the gap left is below a nanometre)."""

    def at(z: float) -> SceneObject:
        return SceneObject(shape, Pose.trusted(np.array([xy[0], xy[1], z]), rotation))

    low = float(anchor.pose.position[2])  # the footprints overlap, so the objects do too
    high = _top(anchor) - float(shape.local_bounds()[0, 2]) + 0.001  # its bottom 1 mm above the anchor's top
    for _ in range(40):
        middle = 0.5 * (low + high)
        if separation(anchor, at(middle)) > 0.0:
            high = middle
        else:
            low = middle
    return SceneObject(shape, Pose(at(high).pose.position, rotation))


def _place_resting(anchor: SceneObject, shape: Any, rng: np.random.Generator, scene: SceneConfig) -> SceneObject:
    """The referrant's bottom on the anchor's top (gap 0), its centre over a point of the top face."""
    yaw = float(rng.uniform(-scene.yaw_range, scene.yaw_range))
    centre = _top_point(anchor, rng)
    centre[2] = _top(anchor) - float(shape.local_bounds()[0, 2])
    return SceneObject(shape, Pose.from_xyz_yaw(centre, yaw))


def _place_overhanging(anchor: SceneObject, shape: Any, rng: np.random.Generator, scene: SceneConfig) -> SceneObject:
    """Resting on the anchor with its centre beyond the top face's edge, along a random horizontal
    direction, by a share :data:`OVERHANG_RANGE` of its own reach (so part of it is still over the top)."""
    yaw = float(rng.uniform(-scene.yaw_range, scene.yaw_range))
    angle = rng.uniform(-math.pi, math.pi)
    direction = np.array([math.cos(angle), math.sin(angle), 0.0])
    anchor_yaw = math.atan2(anchor.pose.rotation[1, 0], anchor.pose.rotation[0, 0])
    edge = 0.0 if isinstance(anchor.shape, Sphere) else _reach(anchor.shape, anchor_yaw, direction)
    beyond = float(rng.uniform(*OVERHANG_RANGE)) * _reach(shape, yaw, direction)
    xy = anchor.pose.position[:2] + (edge + beyond) * direction[:2]
    return _above(anchor, shape, xy, Pose.from_xyz_yaw(np.zeros(3), yaw).rotation)


def _place_touching(anchor: SceneObject, shape: Any, rng: np.random.Generator, scene: SceneConfig) -> SceneObject | None:
    """A surface gap U[0, TOUCH_GAP] from the anchor along a random direction."""
    yaw = float(rng.uniform(-scene.yaw_range, scene.yaw_range))
    gap = float(rng.uniform(0.0, TOUCH_GAP))
    return _place_near(anchor, shape, yaw, _random_direction(rng), gap, scene.max_distance)


def _support(shape: Any, rotation: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """The point of ``shape`` (centred at the origin, turned by ``rotation``) farthest along the unit
    ``direction`` [m]; one of them where a face or an edge is farthest."""
    local = rotation.T @ direction
    if isinstance(shape, Cuboid):
        point = np.sign(local) * 0.5 * np.asarray(shape.size)
    elif isinstance(shape, Cylinder):
        across = float(np.linalg.norm(local[:2]))
        rim = shape.radius * local[:2] / across if across > 1e-12 else np.zeros(2)
        point = np.array([rim[0], rim[1], np.sign(local[2]) * 0.5 * shape.height])
    else:
        point = shape.radius * local
    return rotation @ point


def _anchor_side_point(anchor: SceneObject, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A point drawn on the upright anchor's side and the horizontal outward normal there, world frame."""
    shape, rotation = anchor.shape, anchor.pose.rotation
    if isinstance(shape, Cuboid):
        axis, sign = int(rng.integers(2)), float(rng.choice([-1.0, 1.0]))
        halves = 0.5 * np.asarray(shape.size)
        local = rng.uniform(-1.0, 1.0, 3) * halves
        local[axis] = sign * halves[axis]
        normal = np.zeros(3)
        normal[axis] = sign
    else:
        angle = rng.uniform(-math.pi, math.pi)
        normal = np.array([math.cos(angle), math.sin(angle), 0.0])
        if isinstance(shape, Cylinder):
            local = np.array([*(shape.radius * normal[:2]), rng.uniform(-0.5, 0.5) * shape.height])
        else:
            assert isinstance(shape, Sphere), "pair scenes hold primitives only"
            local = shape.radius * normal
    return anchor.pose.transform_points(local[None])[0], rotation @ normal


def _place_leaning(anchor: SceneObject, shape: Any, rng: np.random.Generator, scene: SceneConfig) -> SceneObject:
    """Tilted by :data:`LEAN_TILT_RANGE` about a horizontal axis, touching the anchor's top (its lowest point
    on the top face) or side (its top leaning towards the anchor). The referrant's point farthest towards
    the anchor is put at a point of the anchor's surface: the tangent plane there separates the two convex
    objects, so they touch without overlapping."""
    yaw = float(rng.uniform(-scene.yaw_range, scene.yaw_range))
    tilt = float(rng.uniform(*LEAN_TILT_RANGE))
    if rng.random() < 0.5:
        contact, normal = _top_point(anchor, rng), np.array([0.0, 0.0, 1.0])
        angle = rng.uniform(-math.pi, math.pi)
        axis = np.array([math.cos(angle), math.sin(angle), 0.0])
    else:
        contact, normal = _anchor_side_point(anchor, rng)
        axis = np.cross(normal, [0.0, 0.0, 1.0])  # turns the referrant's top towards the anchor
        axis /= np.linalg.norm(axis)
    rotation = _axis_rotation(axis, tilt) @ Pose.from_xyz_yaw(np.zeros(3), yaw).rotation
    return SceneObject(shape, Pose(contact - _support(shape, rotation, -normal), rotation))


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` [rad] about the unit ``axis`` (Rodrigues)."""
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * cross + (1.0 - math.cos(angle)) * cross @ cross


def _place_stack(anchor: SceneObject, shape: Any, rng: np.random.Generator, scene: SceneConfig, *, on_top: bool) -> SceneObject:
    """Block on block: the referrant (a cuboid, yaw at most :data:`STACK_YAW`) on top of or below the
    anchor, face to face (gap 0), its centre off the anchor's by at most :data:`STACK_OFFSET` of the
    smaller half size per axis."""
    assert isinstance(anchor.shape, Cuboid) and isinstance(shape, Cuboid), "stacks are of cuboids"
    yaw = float(rng.uniform(-STACK_YAW, STACK_YAW))
    halves = 0.5 * np.minimum(np.asarray(anchor.shape.size[:2]), np.asarray(shape.size[:2]))
    offset = rng.uniform(-STACK_OFFSET, STACK_OFFSET, 2) * halves
    anchor_half, half = 0.5 * anchor.shape.size[2], 0.5 * shape.size[2]
    height = anchor_half + half if on_top else -(anchor_half + half)
    return SceneObject(shape, Pose.from_xyz_yaw(anchor.pose.position + np.array([*offset, height]), yaw))


_PLACERS: dict[str, Any] = {
    "touching": _place_touching,
    "resting": _place_resting,
    "overhanging": _place_overhanging,
    "leaning": _place_leaning,
    "stacked": lambda anchor, shape, rng, scene: _place_stack(anchor, shape, rng, scene, on_top=True),
    "supporting": lambda anchor, shape, rng, scene: _place_stack(anchor, shape, rng, scene, on_top=False),
}


def scene_to_spec(scene: PairScene) -> dict[str, Any]:
    """A JSON-compatible spec of the scene (the format of ``--scenes-from`` lines)."""
    fixed = [a for a in scene.actions if a.kind == "fixed"]
    return {
        "anchor": scene.anchor.to_spec(),
        "referrant": scene.referrant.to_spec(),
        "fixed_magnitude": fixed[0].magnitude if fixed else None,
        "actions": [
            {"kind": a.kind} if a.is_release else {"kind": a.kind, "direction": a.direction.tolist(), "magnitude": a.magnitude}
            for a in scene.actions
        ],
    }


def scene_from_spec(index: int, spec: dict[str, Any], *, actions: ActionConfig) -> PairScene:
    """A scene from a spec: ``anchor`` and ``referrant`` as :meth:`relvox.SceneObject.to_spec` writes them
    (``rotation`` may be replaced by ``yaw`` [rad]; ``position`` [m] defaults to the origin), and either
    explicit ``actions`` (kind, direction, magnitude [m]; an adaptive action without a magnitude gets the
    centre distance; ``{"kind": "release"}``, without direction or magnitude, lets go) or a
    ``fixed_magnitude`` [m] for the standard action set (with a release when ``actions.release``).

    Both poses are world poses; action directions are in the anchor frame, so the anchor's rotation turns
    them (an anchor at the origin without rotation makes the two frames one).

    What the pair grid and the simulation cannot represent is refused with a ``ValueError`` naming the
    field (see the bounds in :mod:`relsim.config`): dimensions outside ``MIN_DIMENSION..MAX_DIMENSION``,
    positions beyond ``MAX_POSITION``, a referrant centre farther than ``MAX_OFFSET`` from the anchor's
    along an axis, objects overlapping at the start, magnitudes that are not finite or above
    ``MAX_MAGNITUDE``."""
    if not isinstance(spec, dict):
        raise ValueError(f"a scene spec must be a JSON object, got {type(spec).__name__} {spec!r:.60}")
    for name in ("anchor", "referrant"):
        if name not in spec:
            raise ValueError(f"scene spec {index} lacks the field '{name}'")
    anchor = _object_from_spec(spec["anchor"], "anchor")
    referrant = _object_from_spec(spec["referrant"], "referrant")
    _check_placement(anchor, referrant)
    distance = float(np.linalg.norm(referrant.pose.position - anchor.pose.position))
    if "actions" in spec:
        scene_actions = _actions_from_spec(index, spec["actions"], distance)
    else:
        magnitude = spec.get("fixed_magnitude")
        if magnitude is None:
            raise ValueError(f"scene spec {index} needs 'actions' or 'fixed_magnitude'")
        scene_actions = make_actions(
            fixed_magnitude=_magnitude("fixed_magnitude", magnitude),
            centre_distance=distance,
            directions=actions.directions,
            adaptive=actions.adaptive,
            release=actions.release,
        )
    return PairScene(index, anchor, referrant, tuple(scene_actions))


def _magnitude(name: str, value: Any) -> float:
    """An action magnitude [m]: a finite number in (0, MAX_MAGNITUDE]; raises ValueError naming ``name``."""
    try:
        magnitude = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number [m], got {value!r}") from None
    if not (math.isfinite(magnitude) and 0 < magnitude <= MAX_MAGNITUDE):
        raise ValueError(f"{name} must be finite, > 0 and <= {MAX_MAGNITUDE} m (the pair grid's width), got {value!r}")
    return magnitude


def _actions_from_spec(index: int, items: Any, distance: float) -> list[Action]:
    if not isinstance(items, list) or not items:
        raise ValueError(f"scene spec {index}: actions must be a non-empty list of action objects, got {items!r:.60}")
    scene_actions = []
    for number, item in enumerate(items):
        where = f"scene spec {index}, action {number}"
        if not isinstance(item, dict):
            raise ValueError(f"{where}: an action must be an object with direction and magnitude, got {item!r:.60}")
        if item.get("kind") == "release":
            extra = sorted(set(item) - {"kind"})
            if extra:
                raise ValueError(f"{where}: a release takes no {' or '.join(extra)} (the robot lets go), got {item!r:.80}")
            scene_actions.append(release_action())
            continue
        try:
            direction = np.asarray(item.get("direction"), dtype=np.float64)
        except (TypeError, ValueError):
            direction = np.zeros(0)
        if direction.shape != (3,) or not np.all(np.isfinite(direction)) or np.linalg.norm(direction) == 0:
            raise ValueError(f"{where}: direction must be 3 finite numbers, not all zero")
        kind = item.get("kind", "fixed")
        if kind not in PUSH_KINDS:
            raise ValueError(f"{where}: kind must be fixed, adaptive or release, got {kind!r}")
        magnitude = _magnitude(f"{where}: magnitude", item["magnitude"]) if "magnitude" in item else distance
        norm = float(np.linalg.norm(direction))
        # Unit directions are kept bit for bit, so that specs round-trip exactly.
        scene_actions.append(Action(kind, direction if abs(norm - 1.0) < 1e-12 else direction / norm, magnitude))
    return scene_actions


def _object_from_spec(spec: Any, name: str) -> SceneObject:
    if not isinstance(spec, dict):
        raise ValueError(f"{name} must be an object spec, got {spec!r:.60}")
    try:
        if "rotation" not in spec:
            yaw = spec.get("yaw", 0.0)
            if not isinstance(yaw, (int, float)) or isinstance(yaw, bool) or not math.isfinite(yaw):
                raise ValueError(f"yaw must be a finite number [rad], got {yaw!r}")
            spec = {**spec, "rotation": Pose.from_xyz_yaw((0, 0, 0), float(yaw)).rotation.tolist()}
        spec = {**spec, "position": spec.get("position", [0.0, 0.0, 0.0])}
        obj = SceneObject.from_spec(spec)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name}: {error}") from None
    if obj.shape.kind not in ("cuboid", "cylinder", "sphere"):
        raise ValueError(f"{name}: relsim simulates cuboids, cylinders and spheres, got {obj.shape.kind!r}")
    extent = np.diff(obj.shape.local_bounds(), axis=0)[0]
    if not np.all((extent >= MIN_DIMENSION) & (extent <= MAX_DIMENSION)):
        raise ValueError(
            f"{name}.shape: its dimensions {np.round(extent, 6).tolist()} m must lie in {MIN_DIMENSION}..{MAX_DIMENSION} m "
            "(one voxel of the pair grid to its width)"
        )
    if np.max(np.abs(obj.pose.position)) > MAX_POSITION:
        raise ValueError(
            f"{name}.position {obj.pose.position.tolist()} m is beyond {MAX_POSITION} m of the origin along an axis "
            "(the float32 simulation loses precision there)"
        )
    return SceneObject(obj.shape, obj.pose, name=name)


def _check_placement(anchor: SceneObject, referrant: SceneObject) -> None:
    """The referrant's centre must lie in the pair grid around the anchor, and the objects must not overlap."""
    offset = referrant.pose.position - anchor.world_bounds().mean(axis=0)
    if np.max(np.abs(offset)) > MAX_OFFSET:
        raise ValueError(
            f"referrant.position: the referrant's centre is {np.round(offset, 6).tolist()} m from the anchor's, beyond the "
            f"pair grid's {MAX_OFFSET} m along an axis"
        )
    if overlapping(anchor, referrant):
        raise ValueError(
            f"referrant.position: the referrant overlaps the anchor at the start (by more than {OVERLAP_TOLERANCE * 1e3:g} mm); "
            "objects may touch but not interpenetrate"
        )


def _shrunk(obj: SceneObject, margin: float) -> SceneObject:
    """The object with every surface moved inwards by ``margin`` [m] (smaller than half its dimensions)."""
    shape = obj.shape
    if isinstance(shape, Cuboid):
        smaller: Any = Cuboid(tuple(np.asarray(shape.size) - 2 * margin))
    elif isinstance(shape, Cylinder):
        smaller = Cylinder(radius=shape.radius - margin, height=shape.height - 2 * margin)
    else:
        assert isinstance(shape, Sphere), "pair scenes hold primitives only"
        smaller = Sphere(radius=shape.radius - margin)
    return SceneObject(smaller, obj.pose)


def _lattice_inside(a: SceneObject, b: SceneObject, cells: int = 24) -> bool:
    """Whether a point of a cells^3 lattice inside ``a`` (cell centres, so none on its surface) is inside ``b``."""
    low, high = a.shape.local_bounds()
    axes = [low[i] + (np.arange(cells) + 0.5) * (high[i] - low[i]) / cells for i in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    world = a.pose.transform_points(points[a.shape.contains(points)])
    return bool(np.any(b.shape.contains(b.pose.inverse().transform_points(world))))


def overlapping(anchor: SceneObject, referrant: SceneObject) -> bool:
    """Whether two primitives interpenetrate by more than about ``OVERLAP_TOLERANCE`` (touching is not
    overlapping): exact for upright objects (both shrunk by half the tolerance must still be apart);
    for turned ones a lattice test, which sees overlaps deeper than about 1/24 of the objects' size."""
    if is_upright(anchor) and is_upright(referrant):
        margin = 0.5 * OVERLAP_TOLERANCE
        return separation(_shrunk(anchor, margin), _shrunk(referrant, margin)) == 0.0
    return _lattice_inside(anchor, referrant) or _lattice_inside(referrant, anchor)


def read_spec_lines(path: Path) -> list[tuple[int, dict[str, Any]]]:
    """(line number, spec) of every spec of a JSON-lines file: one JSON object per line, blank lines and
    lines starting with # skipped. A file that cannot be read, a line that is not a JSON object and a
    file without specs raise ``ValueError`` naming the file and the line. Shared by every ``--scenes-from``."""
    try:
        lines = Path(path).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"cannot read scene specs {path}: {getattr(error, 'strerror', None) or error}") from None
    specs = []
    for number, line in enumerate(lines, start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            spec = json.loads(line)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}:{number}: not valid JSON ({error.msg})") from None
        except RecursionError:
            raise ValueError(f"{path}:{number}: not valid JSON (nested too deeply)") from None
        if not isinstance(spec, dict):
            raise ValueError(f"{path}:{number}: a scene spec must be a JSON object, got {type(spec).__name__} {spec!r:.60}")
        specs.append((number, spec))
    if not specs:
        raise ValueError(f"{path} holds no scene specs")
    return specs


def read_scene_specs(path: Path, *, actions: ActionConfig) -> list[PairScene]:
    """Pair scenes from a JSON-lines file of specs (:func:`read_spec_lines`); a bad spec raises
    ``ValueError`` naming the file, the line and the field."""
    scenes: list[PairScene] = []
    for number, spec in read_spec_lines(path):
        try:
            scenes.append(scene_from_spec(len(scenes), spec, actions=actions))
        except ValueError as error:
            raise ValueError(f"{path}:{number}: {error}") from None
    return scenes
