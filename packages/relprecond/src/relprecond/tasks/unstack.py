"""Block unstacking: once one marked block is taken away, does the rest stay where it is?

A scene holds 3 to 7 blocks built into stable structures: towers, offset stacks (staircases), bridges
(two pillars and a beam), pyramids and blocks side by side, a main structure and the remaining blocks
beside it. One block is marked for removal. Each candidate is simulated twice in one model: the whole
structure left alone for the settle time (it must not move: an unstable build is drawn again), and
the structure without the marked block for ``label_time``; the precondition holds when no remaining
block moves more than ``stability_threshold`` (5 mm by default; the paper's Real2Sim grid for noisy
voxels went from 0.5 to 4 mm, and a real fall moves a block centimetres).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relprecond.tasks.common import Candidate, Pool, Verdict, settle_worlds, uniform
from relsim.multibody import MultiBodyScene, MultiBodySimulator, RigidBody
from relvox import Cuboid, Cylinder, Pose, SceneObject, Shape
from relvox.scene import transformed_bounds


@dataclass(frozen=True)
class BlockFamily:
    """The blocks of one family: cuboids (length, width, height ranges [m]) and a share of cylinders
    (radius and height ranges [m]), all resting on their largest face."""

    length: tuple[float, float]
    width: tuple[float, float]
    height: tuple[float, float]
    cylinder_share: float = 0.0
    radius: tuple[float, float] = (0.02, 0.035)
    cylinder_height: tuple[float, float] = (0.03, 0.05)


@dataclass(frozen=True)
class UnstackConfig:
    """Every number of the unstacking task.

    Attributes:
        families: block families by name ("standard": the training blocks; "different": other shapes and sizes).
        structures: relative weights of the main structure's kind.
        offset: largest offset of a block on the one below, as a share of the lower block's length.
        gap: gaps between neighbouring blocks in a row [m].
        extent: the structures stand within +-extent of the table centre [m].
        label_time: how long the structure without the marked block is simulated [s].
        stability_threshold: the most a remaining block may move for the structure to count as stable [m].
    """

    families: dict[str, BlockFamily] = field(
        default_factory=lambda: {
            "standard": BlockFamily((0.06, 0.10), (0.035, 0.05), (0.025, 0.04)),
            "different": BlockFamily((0.03, 0.16), (0.025, 0.07), (0.015, 0.05), cylinder_share=0.35),
        }
    )
    structures: dict[str, float] = field(
        default_factory=lambda: {"tower": 1.0, "staircase": 1.0, "bridge": 1.0, "pyramid": 1.0, "side_by_side": 0.5}
    )
    offset: float = 0.45
    gap: tuple[float, float] = (0.004, 0.03)
    extent: float = 0.3
    label_time: float = 2.0
    stability_threshold: float = 0.005


@dataclass
class _Block:
    shape: Shape
    x: float
    y: float
    yaw: float
    supports: list[int]


def _draw_block(rng: np.random.Generator, family: BlockFamily, *, long: bool = False, height: float | None = None) -> Shape:
    """A block of the family: a beam (the upper part of the length range) with ``long``; with ``height``
    a cuboid of that height (rows and pillars that must carry something level)."""
    if not long and height is None and rng.random() < family.cylinder_share:
        return Cylinder(radius=uniform(rng, family.radius), height=uniform(rng, family.cylinder_height))
    length = uniform(rng, family.length)
    if long:
        length = family.length[1] - 0.3 * (family.length[1] - family.length[0]) * float(rng.random())
    return Cuboid((length, uniform(rng, family.width), uniform(rng, family.height) if height is None else height))


def _half_length(shape: Shape) -> float:
    return shape.size[0] / 2 if isinstance(shape, Cuboid) else shape.radius


def _half_width(shape: Shape) -> float:
    return shape.size[1] / 2 if isinstance(shape, Cuboid) else shape.radius


def _tower(rng: np.random.Generator, family: BlockFamily, count: int, config: UnstackConfig, *, staircase: bool) -> list[_Block]:
    """Blocks on top of each other, each shifted on the one below (a staircase always the same way)."""
    blocks = [_Block(_draw_block(rng, family), 0.0, 0.0, 0.0, [])]
    direction = 1.0 if rng.random() < 0.5 else -1.0
    for i in range(1, count):
        below = blocks[-1]
        reach = config.offset * _half_length(below.shape) * 2
        dx = direction * uniform(rng, (0.25 * reach, reach)) if staircase else uniform(rng, (-reach, reach))
        dy = uniform(rng, (-0.2, 0.2)) * _half_width(below.shape)
        blocks.append(_Block(_draw_block(rng, family), below.x + dx, below.y + dy, 0.0, [i - 1]))
    return blocks


def _bridge(rng: np.random.Generator, family: BlockFamily, count: int, config: UnstackConfig) -> list[_Block]:
    """Two pillars (one or two blocks each, turned across), a beam resting on both, the rest stacked on it."""
    beam = _draw_block(rng, family, long=True)
    span = beam.size[0] if isinstance(beam, Cuboid) else 2 * beam.radius
    levels = 2 if count >= 5 and rng.random() < 0.5 else 1
    # Both pillars of the same heights, so that the beam lies level.
    heights = [uniform(rng, family.height) for _ in range(levels)]
    blocks: list[_Block] = []
    tops = []
    for side in (-1.0, 1.0):
        x = side * uniform(rng, (0.25, 0.42)) * span
        previous: list[int] = []
        for height in heights:
            shape = _draw_block(rng, family, height=height)
            blocks.append(_Block(shape, x + uniform(rng, (-0.004, 0.004)), 0.0, math.pi / 2, previous))
            previous = [len(blocks) - 1]
        tops.append(len(blocks) - 1)
    blocks.append(_Block(beam, 0.0, uniform(rng, (-0.005, 0.005)), 0.0, tops))
    while len(blocks) < count:
        below = blocks[-1]
        reach = config.offset * _half_length(below.shape) * 2
        blocks.append(_Block(_draw_block(rng, family), below.x + uniform(rng, (-reach, reach)), below.y, 0.0, [len(blocks) - 1]))
    return blocks[:count] if len(blocks) > count else blocks


def _pyramid(rng: np.random.Generator, family: BlockFamily, count: int, config: UnstackConfig) -> list[_Block]:
    """Rows of blocks side by side (turned across, one height per row), each row one shorter and resting
    lengthwise across the gaps of the row below."""
    rows = 1
    while rows * (rows + 1) // 2 < count:
        rows += 1
    blocks: list[_Block] = []
    previous: list[int] = []
    for row in range(rows):
        width = rows - row
        height = uniform(rng, family.height)
        shapes = [_draw_block(rng, family, height=height) for _ in range(width)]
        if row == 0:
            xs, cursor = [], 0.0
            for shape in shapes:
                xs.append(cursor + _half_width(shape))
                cursor += 2 * _half_width(shape) + uniform(rng, config.gap)
            xs = [x - 0.5 * cursor for x in xs]
            current = []
            for shape, x in zip(shapes, xs, strict=True):
                blocks.append(_Block(shape, x, 0.0, math.pi / 2, []))
                current.append(len(blocks) - 1)
        else:
            current = []
            for k, shape in enumerate(shapes):
                left, right = blocks[previous[k]], blocks[previous[k + 1]]
                x = 0.5 * (left.x + right.x) + uniform(rng, (-0.2, 0.2)) * (right.x - left.x)
                blocks.append(_Block(shape, x, 0.0, 0.0, [previous[k], previous[k + 1]]))
                current.append(len(blocks) - 1)
        previous = current
        if len(blocks) >= count:
            break
    return blocks[:count]


def _side_by_side(rng: np.random.Generator, family: BlockFamily, count: int, config: UnstackConfig) -> list[_Block]:
    """Blocks in a row on the table, some carrying one more."""
    blocks: list[_Block] = []
    cursor = 0.0
    while len(blocks) < count:
        shape = _draw_block(rng, family)
        blocks.append(_Block(shape, cursor + _half_width(shape), 0.0, math.pi / 2, []))
        cursor += 2 * _half_width(shape) + uniform(rng, config.gap)
        if len(blocks) < count and rng.random() < 0.4:
            below = blocks[-1]
            blocks.append(
                _Block(_draw_block(rng, family), below.x + uniform(rng, (-0.005, 0.005)), 0.0, math.pi / 2, [len(blocks) - 1])
            )
    return blocks


_BUILDERS: dict[str, Callable[..., list[_Block]]] = {
    "tower": lambda rng, family, count, config: _tower(rng, family, count, config, staircase=False),
    "staircase": lambda rng, family, count, config: _tower(rng, family, count, config, staircase=True),
    "bridge": _bridge,
    "pyramid": _pyramid,
    "side_by_side": _side_by_side,
}


def _objects(groups: list[list[_Block]], places: list[tuple[float, float, float]]) -> list[SceneObject]:
    """The blocks of every group moved to its place (x, y, yaw) and stacked: each rests on its supports."""
    objects: list[SceneObject] = []
    for group, (gx, gy, gyaw) in zip(groups, places, strict=True):
        turn = np.array([[math.cos(gyaw), -math.sin(gyaw)], [math.sin(gyaw), math.cos(gyaw)]])
        offset = len(objects)
        tops: list[float] = []
        for block in group:
            bottom = max((tops[s] for s in block.supports), default=0.0)
            half_height = 0.5 * (block.shape.size[2] if isinstance(block.shape, Cuboid) else block.shape.height)
            x, y = turn @ np.array([block.x, block.y]) + (gx, gy)
            pose = Pose.from_xyz_yaw((x, y, bottom + half_height), gyaw + block.yaw)
            objects.append(SceneObject(block.shape, pose, label="block", name=f"block_{offset + len(tops)}"))
            tops.append(bottom + 2 * half_height)
    return objects


def _footprint_radius(group: list[_Block]) -> tuple[float, float, float]:
    """(centre x, centre y, radius) of a circle around a group's blocks in its own frame [m]."""
    points = []
    for block in group:
        bounds = transformed_bounds(block.shape.local_bounds(), Pose.from_xyz_yaw((block.x, block.y, 0.0), block.yaw))
        points += [bounds[0, :2], bounds[1, :2], (bounds[0, 0], bounds[1, 1]), (bounds[1, 0], bounds[0, 1])]
    points = np.array(points)
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    return float(centre[0]), float(centre[1]), float(np.linalg.norm(points - centre, axis=1).max())


class UnstackTask:
    """The unstacking task's generator (see the module docstring)."""

    name = "unstack"
    label_names: tuple[str, ...] = ("remove", "block")

    def __init__(self, config: UnstackConfig | None = None) -> None:
        self.config = config if config is not None else UnstackConfig()

    def draw(self, rng: np.random.Generator, pool: Pool) -> Candidate:
        config = self.config
        if pool.count < 2:
            raise ValueError(f"an unstacking scene needs at least 2 blocks, got a pool of {pool.count}")
        family = config.families[pool.family]
        kinds = list(config.structures)
        weights = np.array([config.structures[k] for k in kinds])
        kind = kinds[int(rng.choice(len(kinds), p=weights / weights.sum()))]
        main = max(2, min(pool.count, int(rng.integers(max(2, pool.count - 2), pool.count + 1))))
        groups = [_BUILDERS[kind](rng, family, main, config)]
        remaining = pool.count - len(groups[0])
        while remaining > 0:
            size = min(remaining, 1 + int(rng.random() < 0.3))
            groups.append(_tower(rng, family, size, config, staircase=False))
            remaining -= size
        places = self._place(rng, groups)
        objects = _objects(groups, places)
        removed = int(rng.integers(len(objects)))
        objects[removed] = SceneObject(objects[removed].shape, objects[removed].pose, label="remove", name=objects[removed].name)
        skill = {"remove": removed, "structure": kind, "groups": [len(g) for g in groups]}
        return Candidate(objects, list(range(len(objects))), skill, {"removed": removed})

    def _place(self, rng: np.random.Generator, groups: list[list[_Block]]) -> list[tuple[float, float, float]]:
        """Places (x, y, yaw) of the groups on the table, their footprint circles 2 cm apart."""
        circles: list[tuple[float, float, float]] = []
        places = []
        for index, group in enumerate(groups):
            cx, cy, radius = _footprint_radius(group)
            for _ in range(200):
                yaw = uniform(rng, (-math.pi, math.pi))
                spot = rng.uniform(-0.1, 0.1, 2) if index == 0 else rng.uniform(-self.config.extent, self.config.extent, 2)
                if all(math.dist(spot, (x, y)) > radius + r + 0.02 for x, y, r in circles):
                    break
            else:
                raise ValueError("could not place the unstacking groups apart on the table")
            turn = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
            origin = spot - turn @ np.array([cx, cy])
            places.append((float(origin[0]), float(origin[1]), yaw))
            circles.append((float(spot[0]), float(spot[1]), radius))
        return places

    def judge(self, candidates: Sequence[Candidate], simulator: MultiBodySimulator, settle_time: float) -> list[Verdict]:
        """Two worlds per candidate: the whole structure (settle check) and the structure without the marked block."""
        config = self.config
        settling = settle_worlds(candidates)
        removals = [
            MultiBodyScene(
                len(candidates) + k, tuple(RigidBody.of(o) for i, o in enumerate(c.objects) if i != c.extra["removed"])
            )
            for k, c in enumerate(candidates)
        ]
        duration = max(settle_time, config.label_time)
        results = simulator.simulate([*settling, *removals], duration=duration)
        verdicts = []
        for k, candidate in enumerate(candidates):
            moved = results[len(candidates) + k].largest_displacement(until=config.label_time)
            remaining = [i for i in range(len(candidate.objects)) if i != candidate.extra["removed"]]
            outcome: dict[str, Any] = {
                "moved": dict(zip((candidate.objects[i].name for i in remaining), moved, strict=True)),
                "largest_move": float(moved.max(initial=0.0)),
                "stability_threshold": config.stability_threshold,
            }
            settle = float(results[k].largest_displacement(until=settle_time).max(initial=0.0))
            verdicts.append(Verdict(settle, bool(moved.max(initial=0.0) <= config.stability_threshold), outcome))
        return verdicts
