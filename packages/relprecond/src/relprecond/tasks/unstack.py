"""Block unstacking: once one marked block is taken away, does the rest stay where it is?

Scenes hold 3 to 7 blocks in robot-built structures aligned with the table (group yaw near 0 or pi/2):
beams on off-centre pillars, blocks straddling two supports, cantilevers (propped, or held by a
counterweight), pyramids, towers, staircases, blocks side by side, and the rest beside them. The marked
block mostly carries something, and the centre of mass over the support that remains is drawn across its
edge, so exact positions decide (docs/design/unstack.md). Each candidate is simulated left alone (the
settle check) and without the marked block for ``label_time``: stable when no block moves more than
``stability_threshold``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relprecond.tasks.common import Candidate, Pool, Verdict, settle_worlds, uniform
from relsim.multibody import MultiBodyScene, MultiBodySimulator, RigidBody
from relvox import Cuboid, Cylinder, Pose, SceneObject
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
        offset: largest offset of a block on the one below in towers, as a share of the lower block's length.
        gap: gaps between neighbouring blocks in a row, and between two supports [m].
        extent: the structures stand within +-extent of the table centre [m].
        yaw_jitter: a group's yaw is 0 or pi/2 plus a uniform jitter within +-yaw_jitter [rad].
        support_share: share of candidates whose marked block carries something.
        counterweight_share: share of the other candidates that are cantilevers losing their counterweight
            (the rest mark a block carrying nothing at random: a top block, a block beside).
        margin: the centre of mass over the support that remains lands uniformly within +-margin of that
            support's edge (inside: stays; outside: falls) [m].
        settle_margin: the least distance of a centre of mass inside its supports before the removal [m].
        two_levels: share of pillars built of two blocks where the block count allows.
        tries: draws of a structure's geometry before it gives up on that kind (a tower instead).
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
        default_factory=lambda: {
            "pillars": 2.0,
            "straddle": 1.0,
            "cantilever": 1.5,
            "pyramid": 0.3,
            "tower": 0.15,
            "staircase": 0.15,
            "bridge": 0.0,
            "side_by_side": 0.0,
        }
    )
    offset: float = 0.45
    gap: tuple[float, float] = (0.004, 0.03)
    extent: float = 0.3
    yaw_jitter: float = math.radians(3.0)
    support_share: float = 0.92
    counterweight_share: float = 0.75
    margin: float = 0.025
    settle_margin: float = 0.006
    two_levels: float = 0.5
    tries: int = 30
    label_time: float = 2.0
    stability_threshold: float = 0.005


@dataclass
class _Block:
    shape: Cuboid | Cylinder
    x: float
    y: float
    yaw: float
    supports: list[int]


def _draw_block(
    rng: np.random.Generator, family: BlockFamily, *, long: bool = False, height: float | None = None, round_ok: bool = False
) -> Cuboid | Cylinder:
    """A block of the family: a beam (the upper part of the length range) with ``long``; with ``height``
    a block of that height (rows and pillars that must carry something level), a cylinder only with ``round_ok``."""
    if not long and (height is None or round_ok) and rng.random() < family.cylinder_share:
        h = uniform(rng, family.cylinder_height) if height is None else height
        return Cylinder(radius=uniform(rng, family.radius), height=h)
    length = uniform(rng, family.length)
    if long:
        length = family.length[1] - 0.3 * (family.length[1] - family.length[0]) * float(rng.random())
    return Cuboid((length, uniform(rng, family.width), uniform(rng, family.height) if height is None else height))


def _half_length(shape: Cuboid | Cylinder) -> float:
    return shape.size[0] / 2 if isinstance(shape, Cuboid) else shape.radius


def _half_width(shape: Cuboid | Cylinder) -> float:
    return shape.size[1] / 2 if isinstance(shape, Cuboid) else shape.radius


def _half_x(block: _Block) -> float:
    """Half the block's extent along its group's x (its yaw is 0 or pi/2)."""
    turned = abs(math.sin(block.yaw)) > 0.5
    return _half_width(block.shape) if turned else _half_length(block.shape)


def _height(shape: Cuboid | Cylinder) -> float:
    return shape.size[2] if isinstance(shape, Cuboid) else shape.height


def _carriers(blocks: list[_Block]) -> list[int]:
    """The blocks something rests on."""
    return sorted({s for block in blocks for s in block.supports})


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


# --- structures whose marked block is drawn with them: (blocks, the marked block or None) ----------------


def _com_x(blocks: Sequence[_Block]) -> float:
    masses = [b.shape.volume() for b in blocks]
    return sum(m * b.x for m, b in zip(masses, blocks, strict=True)) / sum(masses)


def _column(rng: np.random.Generator, family: BlockFamily, heights: list[float]) -> list[_Block]:
    """A support of one block per height, turned across or along at random, the widest (along x) at the
    bottom; every block at x = 0 (the caller moves them)."""
    yaw = math.pi / 2 if rng.random() < 0.6 else 0.0
    blocks = [_Block(_draw_block(rng, family, height=h, round_ok=True), 0.0, 0.0, yaw, []) for h in heights]
    order = sorted(range(len(blocks)), key=lambda k: -_half_x(blocks[k]))
    shapes = [blocks[k].shape for k in order]
    return [_Block(shape, 0.0, uniform(rng, (-0.003, 0.003)), yaw, []) for shape in shapes]


def _loads(
    rng: np.random.Generator, family: BlockFamily, beam: Cuboid, count: int, kind: str, config: UnstackConfig
) -> list[_Block] | None:
    """``count`` blocks on the beam (beam frame, the beam's top at z 0): a stack for pillars and straddles,
    a counterweight at one end and a load on the other end for cantilevers. None when they do not fit."""
    half = beam.size[0] / 2
    loads: list[_Block] = []
    if count == 0:
        return loads
    if kind == "cantilever":
        weight = _draw_block(rng, family)
        yaw = 0.0 if _half_length(weight) < 0.6 * half else math.pi / 2
        block = _Block(weight, 0.0, 0.0, yaw, [-1])
        block.x = -(half - _half_x(block) * uniform(rng, (0.3, 1.0)))
        loads.append(block)
        if count > 1:
            load = _Block(_draw_block(rng, family), 0.0, 0.0, 0.0, [-1])
            load.yaw = 0.0 if _half_x(load) < 0.5 * half else math.pi / 2
            load.x = half - _half_x(load) * uniform(rng, (0.3, 1.0))
            if load.x - _half_x(load) < block.x + _half_x(block) + 0.004:
                return None
            loads.append(load)
    else:
        for k in range(count):
            shape = _draw_block(rng, family)
            block = _Block(shape, 0.0, 0.0, 0.0 if rng.random() < 0.7 else math.pi / 2, [-1 if k == 0 else k - 1])
            if k == 0:
                block.x = uniform(rng, (-0.8, 0.8)) * (half - config.settle_margin)
            else:
                below = loads[-1]
                block.x = below.x + uniform(rng, (-0.25, 0.25)) * _half_x(below)
            loads.append(block)
    for block in loads:
        if abs(block.x) > half - config.settle_margin:
            return None
    for k in range(1, len(loads)):
        if (
            loads[k].supports == [k - 1]
            and abs(_com_x(loads[k:]) - loads[k - 1].x) > _half_x(loads[k - 1]) - config.settle_margin
        ):
            return None
    return loads


def _two_supports(
    rng: np.random.Generator, family: BlockFamily, count: int, config: UnstackConfig, kind: str
) -> tuple[list[_Block], int] | None:
    """A beam (pillars, cantilever) or a block (straddle) on two supports of equal height, loads on it; the
    marked block is the top of one support, and the centre of mass of the beam and its loads lands a drawn
    margin inside or outside the other support's edge. None when the drawn sizes do not fit."""
    levels = 1 if count < 5 or rng.random() >= config.two_levels else 2
    loads_count = min(2, max(0, count - 1 - 2 * levels))
    if kind == "straddle":
        loads_count = min(loads_count, 1)
    if kind == "straddle":  # an ordinary block (a cuboid) across the two supports
        beam = _draw_block(rng, family, height=uniform(rng, family.height))
    else:
        beam = _draw_block(rng, family, long=True)
    assert isinstance(beam, Cuboid)
    loads = _loads(rng, family, beam, loads_count, kind, config)
    if loads is None:
        return None
    beam_block = _Block(beam, 0.0, 0.0, 0.0, [])
    com = _com_x([beam_block, *loads])
    side = 1.0 if com > 0 or (com == 0 and rng.random() < 0.5) else -1.0
    u = side * com  # the frame where the support that remains is on +x
    heights = [uniform(rng, family.height) for _ in range(levels)]
    keep, drop = _column(rng, family, heights), _column(rng, family, heights)
    half = beam.size[0] / 2
    edge = u - uniform(rng, (-config.margin, config.margin))  # the inner edge of the support that remains
    keep_x = edge + _half_x(keep[-1])
    if keep_x > half or u > edge + 2 * _half_x(keep[-1]) - config.settle_margin:
        return None
    drop_high = edge - uniform(rng, config.gap) - _half_x(drop[-1])
    drop_low = -half
    if drop_high < drop_low or u < drop_high - _half_x(drop[-1]) + config.settle_margin:
        return None
    drop_x = uniform(rng, (drop_low, drop_high))
    blocks: list[_Block] = []
    tops = []
    for column, x in ((drop, drop_x), (keep, keep_x)):
        previous: list[int] = []
        for block in column:
            blocks.append(_Block(block.shape, side * x, block.y, block.yaw, previous))
            previous = [len(blocks) - 1]
        tops.append(len(blocks) - 1)
    marked = tops[0]
    blocks.append(_Block(beam, 0.0, uniform(rng, (-0.003, 0.003)), 0.0, tops))
    beam_index = len(blocks) - 1
    for load in loads:
        support = [beam_index] if load.supports == [-1] else [beam_index + 1 + load.supports[0]]
        blocks.append(_Block(load.shape, load.x, uniform(rng, (-0.003, 0.003)), load.yaw, support))
    return blocks, marked


def _counterweight(
    rng: np.random.Generator, family: BlockFamily, count: int, config: UnstackConfig
) -> tuple[list[_Block], int] | None:
    """A beam on one support, overhanging, held by a counterweight on its back end (an optional load on the
    overhang); the marked block is the counterweight, and the centre of mass of the beam and load lands a
    drawn margin inside or outside the support's front edge. None when the drawn sizes do not fit."""
    levels = 2 if count >= 5 and rng.random() < config.two_levels else 1
    with_load = count - levels - 2 >= 1
    beam = _draw_block(rng, family, long=True)
    assert isinstance(beam, Cuboid)
    half = beam.size[0] / 2
    column = _column(rng, family, [uniform(rng, family.height) for _ in range(levels)])
    h_support = _half_x(column[-1])
    parts = [_Block(beam, 0.0, 0.0, 0.0, [])]
    if with_load:
        load = _Block(_draw_block(rng, family), 0.0, 0.0, 0.0, [])
        load.x = half - _half_x(load) * uniform(rng, (0.3, 1.0))
        if load.x < 0 or load.x > half - config.settle_margin:
            return None
        parts.append(load)
    front = _com_x(parts)
    edge = front - uniform(rng, (-config.margin, config.margin))  # the support's front edge
    weight = _Block(_draw_block(rng, family), 0.0, 0.0, 0.0, [])
    if _half_x(weight) > 0.45 * half:
        weight.yaw = math.pi / 2
    low, high = edge - 2 * h_support + config.settle_margin, min(edge - config.settle_margin, front - 0.002)
    if high <= low:
        return None
    target = uniform(rng, (low, high))  # the centre of mass with the counterweight
    mass = sum(p.shape.volume() for p in parts)
    weight.x = (target * (mass + weight.shape.volume()) - front * mass) / weight.shape.volume()
    if abs(weight.x) > half - config.settle_margin or (
        with_load and weight.x + _half_x(weight) > parts[1].x - _half_x(parts[1]) - 0.004
    ):
        return None
    side = 1.0 if rng.random() < 0.5 else -1.0
    blocks: list[_Block] = []
    previous: list[int] = []
    for block in column:
        blocks.append(_Block(block.shape, side * (edge - h_support), block.y, block.yaw, previous))
        previous = [len(blocks) - 1]
    blocks.append(_Block(beam, 0.0, uniform(rng, (-0.003, 0.003)), 0.0, previous))
    beam_index = len(blocks) - 1
    for part in [*parts[1:], weight]:
        blocks.append(_Block(part.shape, side * part.x, uniform(rng, (-0.003, 0.003)), part.yaw, [beam_index]))
    return blocks, len(blocks) - 1


_BUILDERS: dict[str, Callable[..., list[_Block]]] = {
    "tower": lambda rng, family, count, config: _tower(rng, family, count, config, staircase=False),
    "staircase": lambda rng, family, count, config: _tower(rng, family, count, config, staircase=True),
    "bridge": _bridge,
    "pyramid": _pyramid,
    "side_by_side": _side_by_side,
}
#: Structures drawn with their marked block: (rng, family, count, config, carries) -> (blocks, marked) or None.
_MARKED: dict[str, Callable[..., tuple[list[_Block], int] | None]] = {
    "pillars": lambda rng, family, count, config, carries: _two_supports(rng, family, count, config, "pillars"),
    "straddle": lambda rng, family, count, config, carries: _two_supports(rng, family, count, config, "straddle"),
    "cantilever": lambda rng, family, count, config, carries: (
        _two_supports(rng, family, count, config, "cantilever") if carries else _counterweight(rng, family, count, config)
    ),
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
            half_height = 0.5 * _height(block.shape)
            x, y = turn @ np.array([block.x, block.y]) + (gx, gy)
            pose = Pose.from_xyz_yaw((x, y, bottom + half_height), gyaw + block.yaw)
            objects.append(SceneObject(block.shape, pose, label="block", name=f"block_{offset + len(tops)}"))
            tops.append(bottom + 2 * half_height)
    return objects


def _footprint_radius(group: list[_Block]) -> tuple[float, float, float]:
    """(centre x, centre y, radius) of a circle around a group's blocks in its own frame [m]."""
    corners = []
    for block in group:
        bounds = transformed_bounds(block.shape.local_bounds(), Pose.from_xyz_yaw((block.x, block.y, 0.0), block.yaw))
        corners += [bounds[0, :2], bounds[1, :2], (bounds[0, 0], bounds[1, 1]), (bounds[1, 0], bounds[0, 1])]
    points = np.array(corners)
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
        carries = bool(rng.random() < config.support_share)
        if not carries and pool.count >= 3 and rng.random() < config.counterweight_share:
            kind = "cantilever"  # its counterweight, which carries nothing, goes
        marked: int | None = None
        if pool.count >= 3 and kind in (*_MARKED, "pyramid", "bridge"):
            main = max(main, 3)  # a block resting on two others
        if kind in _MARKED and pool.count >= 3:
            for _ in range(config.tries):
                built = _MARKED[kind](rng, family, main, config, carries)
                if built is not None:
                    group, marked = built
                    break
            else:
                kind, group = "tower", _tower(rng, family, main, config, staircase=False)
        else:
            if kind in _MARKED:
                kind = "tower"
            group = _BUILDERS[kind](rng, family, main, config)
        groups = [group]
        remaining = pool.count - len(groups[0])
        while remaining > 0:
            size = min(remaining, 1 + int(rng.random() < 0.3))
            groups.append(_tower(rng, family, size, config, staircase=False))
            remaining -= size
        places = self._place(rng, groups)
        objects = _objects(groups, places)
        removed = self._marked(rng, groups, carries, marked)
        objects[removed] = SceneObject(objects[removed].shape, objects[removed].pose, label="remove", name=objects[removed].name)
        skill = {"remove": removed, "structure": kind, "groups": [len(g) for g in groups]}
        return Candidate(objects, list(range(len(objects))), skill, {"removed": removed})

    @staticmethod
    def _marked(rng: np.random.Generator, groups: list[list[_Block]], carries: bool, marked: int | None) -> int:
        """The block to remove: the structure's own choice where it made one that fits ``carries`` (a
        counterweight carries nothing), else one at random among the blocks that carry something (of the
        main structure) or that carry nothing (of every group)."""
        main = _carriers(groups[0])
        if marked is not None and (marked in main) == carries:
            return marked
        if carries and main:
            return main[int(rng.integers(len(main)))]
        free, offset = [], 0
        for group in groups:
            carrying = set(_carriers(group))
            free += [offset + k for k in range(len(group)) if k not in carrying]
            offset += len(group)
        return free[int(rng.integers(len(free)))]

    def _place(self, rng: np.random.Generator, groups: list[list[_Block]]) -> list[tuple[float, float, float]]:
        """Places (x, y, yaw) of the groups on the table, their footprint circles 2 cm apart, each turned
        along or across the table (yaw 0 or pi/2) up to ``yaw_jitter``."""
        circles: list[tuple[float, float, float]] = []
        places = []
        jitter = self.config.yaw_jitter
        for index, group in enumerate(groups):
            cx, cy, radius = _footprint_radius(group)
            for _ in range(200):
                yaw = (math.pi / 2 if rng.random() < 0.5 else 0.0) + uniform(rng, (-jitter, jitter))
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
            verdicts.append(Verdict(settle, not moved_blocks(outcome), outcome))
        return verdicts


def moved_blocks(outcome: dict[str, Any]) -> set[str]:
    """Names of the blocks that moved more than the outcome's ``stability_threshold`` [m] once the marked
    block was taken away (none: the structure is stable, the label)."""
    threshold = float(outcome["stability_threshold"])
    return {name for name, move in outcome["moved"].items() if float(move) > threshold}
