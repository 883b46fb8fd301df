"""Pair scenes: an anchor, a referrant around it, and the actions to try.

Poses are world poses. Sampled scenes put the anchor at the world origin without rotation, so there the
anchor frame is the world frame; scenes from specs may place and turn the anchor anywhere.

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

from relsim.actions import Action, make_actions
from relsim.config import ActionConfig, SceneConfig
from relsim.placement import separation
from relvox import Pose, SceneObject, sample_primitive

#: Smallest surface gap of a sampled placement [m]: the objects never start in contact.
MIN_GAP = 0.002


@dataclass(frozen=True)
class PairScene:
    """One anchor/referrant pair and its actions.

    The anchor frame is the anchor's pose (its centre and its full rotation); effects are recorded in it.

    Attributes:
        index: scene index in the dataset.
        anchor: the static anchor; its pose is a world pose (sampled scenes: the world origin, no rotation).
        referrant: the moved object; its pose is a world pose too.
        actions: the perturbations, each an independent rollout from this initial state; their directions
            are in the anchor frame.
    """

    index: int
    anchor: SceneObject
    referrant: SceneObject
    actions: tuple[Action, ...]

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

    def at(distance: float) -> SceneObject:
        return SceneObject(shape, Pose.from_xyz_yaw(distance * direction, yaw))

    low, high = 0.0, limit
    if separation(anchor, at(high)) < gap:
        return None
    for _ in range(30):  # 0.5 m / 2^30: half a nanometre
        middle = 0.5 * (low + high)
        if separation(anchor, at(middle)) < gap:
            low = middle
        else:
            high = middle
    return at(high)


def sample_scene(index: int, *, seed: int, scene: SceneConfig, actions: ActionConfig, max_tries: int = 1000) -> PairScene:
    """Scene ``index``: shapes, placement (see :class:`SceneConfig`) and actions, all drawn from (seed, index)."""
    rng = scene_rng(seed, index)
    anchor = SceneObject(sample_primitive(rng, size_range=scene.size_range, kinds=scene.kinds), name="anchor")
    shape = sample_primitive(rng, size_range=scene.size_range, kinds=scene.kinds)
    fixed_magnitude = float(rng.uniform(*actions.magnitude_range))
    for _ in range(max_tries):
        yaw = float(rng.uniform(-scene.yaw_range, scene.yaw_range))
        near = scene.placement == "near" or (scene.placement == "mixed" and rng.random() < scene.near_fraction)
        if near:
            gap = float(rng.uniform(MIN_GAP, max(MIN_GAP, scene.near_gap)))
            referrant = _place_near(anchor, shape, yaw, _random_direction(rng), gap, scene.max_distance)
        else:
            position = _random_direction(rng) * scene.max_distance * rng.random() ** (1 / 3)  # uniform in the ball
            referrant = SceneObject(shape, Pose.from_xyz_yaw(position, yaw))
            if separation(anchor, referrant) < MIN_GAP:
                referrant = None
        if referrant is not None and np.linalg.norm(referrant.pose.position) <= scene.max_distance:
            distance = float(np.linalg.norm(referrant.pose.position))
            scene_actions = make_actions(
                fixed_magnitude=fixed_magnitude,
                centre_distance=distance,
                directions=actions.directions,
                adaptive=actions.adaptive,
            )
            return PairScene(index, anchor, SceneObject(shape, referrant.pose, name="referrant"), tuple(scene_actions))
    raise ValueError(f"scene {index}: could not place the referrant within {scene.max_distance} m after {max_tries} tries")


def scene_to_spec(scene: PairScene) -> dict[str, Any]:
    """A JSON-compatible spec of the scene (the format of ``--scenes-from`` lines)."""
    fixed = [a for a in scene.actions if a.kind == "fixed"]
    return {
        "anchor": scene.anchor.to_spec(),
        "referrant": scene.referrant.to_spec(),
        "fixed_magnitude": fixed[0].magnitude if fixed else None,
        "actions": [{"kind": a.kind, "direction": a.direction.tolist(), "magnitude": a.magnitude} for a in scene.actions],
    }


def scene_from_spec(index: int, spec: dict[str, Any], *, actions: ActionConfig) -> PairScene:
    """A scene from a spec: ``anchor`` and ``referrant`` as :meth:`relvox.SceneObject.to_spec` writes them
    (``rotation`` may be replaced by ``yaw`` [rad]; ``position`` [m] defaults to the origin), and either
    explicit ``actions`` (kind, direction, magnitude [m]; an adaptive action without a magnitude gets the
    centre distance) or a ``fixed_magnitude`` [m] for the standard action set.

    Both poses are world poses; action directions are in the anchor frame, so the anchor's rotation turns
    them (an anchor at the origin without rotation, as sampled scenes have, makes the two frames one)."""
    try:
        anchor = _object_from_spec(spec["anchor"], "anchor")
        referrant = _object_from_spec(spec["referrant"], "referrant")
    except KeyError as missing:
        raise ValueError(f"scene spec {index} lacks the field {missing}") from None
    distance = float(np.linalg.norm(referrant.pose.position - anchor.pose.position))
    if "actions" in spec:
        scene_actions = []
        for number, item in enumerate(spec["actions"]):
            try:
                direction = np.asarray(item["direction"], dtype=np.float64)
                kind = item.get("kind", "fixed")
                magnitude = float(item["magnitude"]) if "magnitude" in item else distance
            except (KeyError, TypeError, ValueError) as error:
                raise ValueError(f"scene spec {index}, action {number}: {error}") from None
            if direction.shape != (3,) or not np.all(np.isfinite(direction)) or np.linalg.norm(direction) == 0:
                raise ValueError(f"scene spec {index}, action {number}: direction must be 3 finite numbers, not all zero")
            if kind not in ("fixed", "adaptive") or not math.isfinite(magnitude) or magnitude <= 0:
                raise ValueError(f"scene spec {index}, action {number}: kind must be fixed/adaptive and magnitude > 0")
            norm = float(np.linalg.norm(direction))
            # Unit directions are kept bit for bit, so that specs round-trip exactly.
            scene_actions.append(Action(kind, direction if abs(norm - 1.0) < 1e-12 else direction / norm, magnitude))
        if not scene_actions:
            raise ValueError(f"scene spec {index} has an empty action list")
    else:
        magnitude = spec.get("fixed_magnitude")
        if magnitude is None:
            raise ValueError(f"scene spec {index} needs 'actions' or 'fixed_magnitude'")
        scene_actions = make_actions(
            fixed_magnitude=float(magnitude), centre_distance=distance, directions=actions.directions, adaptive=actions.adaptive
        )
    return PairScene(index, anchor, referrant, tuple(scene_actions))


def _object_from_spec(spec: dict[str, Any], name: str) -> SceneObject:
    if not isinstance(spec, dict):
        raise ValueError(f"{name} must be an object spec, got {spec!r}")
    if "rotation" not in spec:
        spec = {**spec, "rotation": Pose.from_xyz_yaw((0, 0, 0), float(spec.get("yaw", 0.0))).rotation.tolist()}
    spec = {**spec, "position": spec.get("position", [0.0, 0.0, 0.0])}
    obj = SceneObject.from_spec(spec)
    if obj.shape.kind not in ("cuboid", "cylinder", "sphere"):
        raise ValueError(f"{name}: relsim simulates cuboids, cylinders and spheres, got {obj.shape.kind!r}")
    return SceneObject(obj.shape, obj.pose, name=name)


def read_scene_specs(path: Path, *, actions: ActionConfig) -> list[PairScene]:
    """Scenes from a JSON-lines file, one spec per line (blank lines and lines starting with # are skipped)."""
    scenes = []
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as error:
        raise ValueError(f"cannot read scene specs {path}: {error.strerror}") from None
    for number, line in enumerate(lines, start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            spec = json.loads(line)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}:{number}: not valid JSON ({error.msg})") from None
        try:
            scenes.append(scene_from_spec(len(scenes), spec, actions=actions))
        except ValueError as error:
            raise ValueError(f"{path}:{number}: {error}") from None
    if not scenes:
        raise ValueError(f"{path} holds no scene specs")
    return scenes
