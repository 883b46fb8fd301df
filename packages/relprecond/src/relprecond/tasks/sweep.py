"""Sweeping objects in a line: does a stick swept along +X push every object ahead of it?

3 to 6 objects in a row along X with sideways offsets; a stick along X starts ``start_gap`` [m] behind the
row and is swept until its front is ``end_margin`` [m] past it. The precondition holds when every object's
centre ends ahead of the stick's front; the label comes from simulating the sweep (docs/design/tasks.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from relprecond.tasks.common import Candidate, Pool, Verdict, uniform
from relsim.multibody import DrivenTool, MultiBodyScene, MultiBodySimulator, RigidBody
from relvox import Cuboid, Cylinder, Pose, SceneObject, Shape, Sphere
from relvox.scene import transformed_bounds


@dataclass(frozen=True)
class SweepFamily:
    """Shapes and sizes of one family: kinds, footprint size (edge or diameter) and height ranges [m]."""

    kinds: tuple[str, ...]
    footprint: tuple[float, float]
    height: tuple[float, float]


@dataclass(frozen=True)
class SweepConfig:
    """Every number of the sweeping task.

    Attributes:
        families: shape families by name ("standard": the training objects; "different": other shapes and sizes).
        spread: the scene's sideways spread: each object's offset from the line is normal with a standard
            deviation drawn from this range [m].
        line_y: y of the line [m]; centre_x: x of the row's middle [m].
        gap: surface gap between neighbours along the row [m]; yaw: objects turn by U[-yaw, yaw] [rad].
        tool_size: the stick (length along X, width, height) [m].
        start_gap: the tool's front starts this far behind the objects' smallest x [m].
        end_margin: ...and stops this far past their largest x [m].
        move_time: duration of the sweep [s]; hold_time: time after it before the label is read [s].
    """

    families: dict[str, SweepFamily] = field(
        default_factory=lambda: {
            "standard": SweepFamily(("cuboid", "cylinder"), (0.03, 0.07), (0.04, 0.08)),
            "different": SweepFamily(("cuboid", "cylinder", "sphere"), (0.025, 0.11), (0.03, 0.12)),
        }
    )
    spread: tuple[float, float] = (0.0, 0.045)
    line_y: tuple[float, float] = (-0.1, 0.1)
    centre_x: tuple[float, float] = (-0.05, 0.05)
    gap: tuple[float, float] = (0.01, 0.04)
    yaw: float = math.pi / 4
    tool_size: tuple[float, float, float] = (0.3, 0.04, 0.02)
    start_gap: float = 0.02
    end_margin: float = 0.05
    move_time: float = 3.0
    hold_time: float = 0.5


def _shape(rng: np.random.Generator, family: SweepFamily) -> Shape:
    kind = family.kinds[int(rng.integers(len(family.kinds)))]
    if kind == "cuboid":
        return Cuboid((uniform(rng, family.footprint), uniform(rng, family.footprint), uniform(rng, family.height)))
    if kind == "cylinder":
        return Cylinder(radius=0.5 * uniform(rng, family.footprint), height=uniform(rng, family.height))
    return Sphere(radius=0.5 * uniform(rng, family.footprint))


class RowObject(Protocol):
    """What :func:`tool_for` reads of an object: its world bounds ((2, 3) [m]) and its pose."""

    @property
    def pose(self) -> Pose: ...

    def world_bounds(self) -> np.ndarray: ...


def tool_for(objects: Sequence[RowObject], config: SweepConfig) -> tuple[SceneObject, np.ndarray, dict[str, Any]]:
    """The stick and its displacement for a row of objects (the paper's rule: front at min-x minus the
    start gap, y and z at the median of the object centres), and the skill parameters."""
    corners = np.stack([obj.world_bounds() for obj in objects])
    low, high = float(corners[:, 0, 0].min()), float(corners[:, 1, 0].max())
    centres = np.array([obj.pose.position for obj in objects])
    length, _, height = config.tool_size
    # The median height of the centres, but never into the table (short objects).
    z = max(float(np.median(centres[:, 2])), 0.5 * height + 0.003)
    front = low - config.start_gap
    travel = high + config.end_margin - front
    tool = SceneObject(
        Cuboid(config.tool_size), Pose.from_xyz_yaw((front - 0.5 * length, float(np.median(centres[:, 1])), z)), name="tool"
    )
    skill = {
        "tool_size": list(config.tool_size),
        "tool_start": tool.pose.position.tolist(),
        "tool_front_start": front,
        "travel": travel,
        "move_time": config.move_time,
        "hold_time": config.hold_time,
    }
    return tool, np.array([travel, 0.0, 0.0]), skill


class SweepTask:
    """The sweeping task's generator (see the module docstring)."""

    name = "sweep"
    label_names: tuple[str, ...] = ()

    def __init__(self, config: SweepConfig | None = None) -> None:
        self.config = config if config is not None else SweepConfig()

    def draw(self, rng: np.random.Generator, pool: Pool) -> Candidate:
        config = self.config
        if pool.count < 1:
            raise ValueError(f"a sweep scene needs at least one object, got a pool of {pool.count}")
        family = config.families[pool.family]
        spread = uniform(rng, config.spread)
        line = uniform(rng, config.line_y)
        shapes, yaws, extents = [], [], []
        for _ in range(pool.count):
            shape, yaw = _shape(rng, family), uniform(rng, (-config.yaw, config.yaw))
            shapes.append(shape)
            yaws.append(yaw)
            extents.append(transformed_bounds(shape.local_bounds(), Pose.from_xyz_yaw((0, 0, 0), yaw)))
        gaps = [uniform(rng, config.gap) for _ in range(pool.count - 1)]
        widths = [e[1, 0] - e[0, 0] for e in extents]
        start = uniform(rng, config.centre_x) - 0.5 * (sum(widths) + sum(gaps))
        objects = []
        for i, (shape, yaw, extent) in enumerate(zip(shapes, yaws, extents, strict=True)):
            x = start - extent[0, 0]
            position = (x, line + float(rng.normal(0.0, spread)), -extent[0, 2])
            objects.append(SceneObject(shape, Pose.from_xyz_yaw(position, yaw), name=f"{shape.kind}_{i}"))
            start += widths[i] + (gaps[i] if i < len(gaps) else 0.0)
        tool, displacement, skill = tool_for(objects, config)
        skill["spread"] = spread
        return Candidate(objects, list(range(len(objects))), skill, {"tool": tool, "displacement": displacement})

    def judge(self, candidates: Sequence[Candidate], simulator: MultiBodySimulator, settle_time: float) -> list[Verdict]:
        """One world per candidate: the objects rest for ``settle_time`` (the settle check), then the sweep."""
        config = self.config
        scenes = [
            MultiBodyScene(
                k, tuple(RigidBody.of(obj) for obj in c.objects), tool=DrivenTool((c.extra["tool"],), c.extra["displacement"])
            )
            for k, c in enumerate(candidates)
        ]
        duration = settle_time + config.move_time + config.hold_time
        results = simulator.simulate(scenes, duration=duration, delay=settle_time, move_time=config.move_time)
        verdicts = []
        for result in results:
            assert result.tool is not None, "every sweeping scene drives its stick"
            tool = result.tool[-1]
            front = tool[:3] + Pose.from_quaternion(tool[:3], tool[3:]).rotation @ np.array([0.5 * config.tool_size[0], 0.0, 0.0])
            ahead = result.final[:, 0] > front[0]
            outcome = {
                "tool_front_end": float(front[0]),
                "final_positions": result.final[:, :3],
                "ahead_of_tool": ahead,
                "moved": result.largest_displacement(),
            }
            verdicts.append(Verdict(float(result.largest_displacement(until=settle_time).max()), bool(ahead.all()), outcome))
        return verdicts
