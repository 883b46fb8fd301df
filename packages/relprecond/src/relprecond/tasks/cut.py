"""Food cutting: is the knife held so that it can cut the food? Labels from the rules of
:mod:`relprecond.tasks.cutting_rules`.

A knife held above the table, a food item and 0 to 4 distractors; a candidate starts from the knife resting
on the food and is perturbed (lifted, moved sideways, tilted, slid along its blade, a distractor in its
stroke). Lengths in m; docs/design/tasks.md describes the perturbations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relprecond.tasks.common import Candidate, Pool, Verdict, settle_worlds, uniform
from relprecond.tasks.cutting_rules import STROKE, cutting_rules, knife_pose_for_edge
from relsim.multibody import MultiBodySimulator
from relvox import Cuboid, Cylinder, Knife, Pose, SceneObject, Shape, Sphere


@dataclass(frozen=True)
class CutConfig:
    """Every number of the cutting task.

    Attributes:
        knife: the knife held by the robot.
        food_kinds, food_size: the food's shapes and the range of each of its dimensions [m].
        distractor_size: the range of each dimension of a distractor (cuboids and cylinders) [m].
        extent: objects stand within +-extent of the table centre [m].
        perturb: probability of each of the five perturbations of the knife.
        rest_gap: the edge of an unperturbed knife is this far above the food's top [m].
    """

    knife: Knife = field(default_factory=Knife)
    food_kinds: tuple[str, ...] = ("cuboid", "cylinder", "sphere")
    food_size: tuple[float, float] = (0.04, 0.09)
    distractor_size: tuple[float, float] = (0.03, 0.08)
    extent: float = 0.3
    perturb: float = 0.22
    rest_gap: tuple[float, float] = (0.0, 0.006)


def _shape(rng: np.random.Generator, kinds: Sequence[str], size: tuple[float, float]) -> Shape:
    kind = kinds[int(rng.integers(len(kinds)))]
    if kind == "cuboid":
        size_x, size_y, size_z = (float(v) for v in rng.uniform(*size, 3))
        return Cuboid((size_x, size_y, size_z))
    if kind == "cylinder":
        return Cylinder(radius=0.5 * uniform(rng, size), height=uniform(rng, size))
    return Sphere(radius=0.5 * uniform(rng, size))


def _on_table(shape: Shape, x: float, y: float, yaw: float) -> SceneObject:
    return SceneObject(shape, Pose.from_xyz_yaw((x, y, -shape.local_bounds()[0, 2]), yaw))


def _apart(a: SceneObject, b: SceneObject, margin: float) -> bool:
    """Whether the world bounding boxes of ``a`` and ``b`` are at least ``margin`` apart on some axis."""
    (al, ah), (bl, bh) = a.world_bounds(), b.world_bounds()
    return bool(np.any(al > bh + margin) or np.any(bl > ah + margin))


class CutTask:
    """The cutting task's generator (see the module docstring)."""

    name = "cut"
    label_names: tuple[str, ...] = ("knife", "food", "distractor")

    def __init__(self, config: CutConfig | None = None) -> None:
        self.config = config if config is not None else CutConfig()

    def draw(self, rng: np.random.Generator, pool: Pool) -> Candidate:
        config = self.config
        if not 0 <= pool.count <= 4:
            raise ValueError(f"a cutting scene has 0 to 4 distractors (at most 6 objects), got a pool of {pool.count}")
        knife = config.knife
        food_shape = _shape(rng, config.food_kinds, config.food_size)
        food_x, food_y = rng.uniform(-0.15, 0.15, 2)
        food = _on_table(food_shape, food_x, food_y, uniform(rng, (-math.pi, math.pi)))
        food = SceneObject(food.shape, food.pose, label="food", name="food")
        top = float(food.world_bounds()[1, 2])
        blade = knife.blade_size[0]
        yaw, roll, pitch = uniform(rng, (-math.pi, math.pi)), uniform(rng, (-0.1, 0.1)), uniform(rng, (-0.1, 0.1))
        along = uniform(rng, (-0.3, 0.3)) * blade  # where along the edge the food's centre is
        sideways, lift = 0.0, uniform(rng, config.rest_gap)
        applied = [name for name in ("lift", "sideways", "tilt", "slide", "block") if rng.random() < config.perturb]
        half = 0.5 * float(np.linalg.norm(np.diff(food.shape.local_bounds()[:, :2], axis=0)))
        if "lift" in applied:
            lift = uniform(rng, (0.015, 0.06))
        if "sideways" in applied:
            sideways = (1 if rng.random() < 0.5 else -1) * uniform(rng, (half + 0.005, half + 0.05))
        if "tilt" in applied:
            roll = (1 if rng.random() < 0.5 else -1) * uniform(rng, (0.45, 1.2))
        if "slide" in applied:
            along = (1 if rng.random() < 0.5 else -1) * (0.5 * blade + half + uniform(rng, (0.0, 0.04)))
        heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        across = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        middle = food.pose.position.copy()
        middle[2] = top + lift
        middle += -along * heading + sideways * across
        knife_object = SceneObject(
            knife, knife_pose_for_edge(knife, yaw=yaw, roll=roll, pitch=pitch, edge_middle=middle), "knife", "knife"
        )
        objects = [knife_object, food]
        distractors: list[SceneObject] = []
        for number in range(pool.count):
            blocking = number == 0 and "block" in applied
            for _ in range(200):
                shape = _shape(rng, ("cuboid", "cylinder"), config.distractor_size)
                if blocking:  # beyond the blade's tip or behind the handle, within the stroke
                    end = knife.blade_size[0] if rng.random() < 0.5 else -knife.handle_size[0]
                    reach = np.sign(end) * uniform(rng, (0.0, 0.8 * STROKE)) + end
                    spot = knife_object.pose.transform_points(np.array([[reach, 0.0, 0.0]]))[0, :2]
                    spot += rng.normal(0.0, 0.004, 2)
                else:
                    spot = rng.uniform(-config.extent, config.extent, 2)
                candidate = _on_table(shape, float(spot[0]), float(spot[1]), uniform(rng, (-math.pi, math.pi)))
                # Clear of the food always; of the knife's own body too (the knife is in the air, not in the object).
                if all(_apart(candidate, other, 0.01) for other in [food, *distractors]) and _apart(
                    candidate, knife_object, 0.002
                ):
                    distractors.append(SceneObject(candidate.shape, candidate.pose, "distractor", f"distractor_{number}"))
                    break
            else:
                raise ValueError("could not place the cutting scene's distractors on the table")
        objects += distractors
        skill = {"knife": 0, "food": 1, "perturbations": applied, "stroke": STROKE}
        return Candidate(objects, list(range(1, len(objects))), skill)

    def judge(self, candidates: Sequence[Candidate], simulator: MultiBodySimulator, settle_time: float) -> list[Verdict]:
        """The settle check (the knife held still, food and distractors free), then the rules."""
        results = simulator.simulate(settle_worlds(candidates), duration=settle_time)
        verdicts = []
        for candidate, result in zip(candidates, results, strict=True):
            rules = cutting_rules(candidate.objects, candidate.skill["knife"], candidate.skill["food"])
            outcome: dict[str, Any] = {
                "edge_contact": rules.edge_contact,
                "passes_through": rules.passes_through,
                "stroke_clear": rules.stroke_clear,
                "edge_distance": rules.edge_distance,
                "edge_depth": rules.edge_depth,
                "blade_tilt": rules.blade_tilt,
                "edge_slope": rules.edge_slope,
                "obstacles": list(rules.obstacles),
            }
            verdicts.append(Verdict(float(result.largest_displacement().max(initial=0.0)), rules.holds, outcome))
        return verdicts
