"""One-feature rules of each task: the ``rule`` baseline and the audit of how often one bit decides a pool.

Each task has a few named bits read off voxel masks in the workspace grid ((N, L, W, H) bool, one per
object): unstacking "nothing rests on the removed block"; cutting "the knife's edge is over the food"
and "the knife's stroke is clear"; sweeping "every object is in the stick's path". The ``rule`` baseline
reads them off the sensed masks and keeps the bit and polarity that score best on the training split;
the audit reads the task's first bit off the exact objects (voxelized without noise) and reports the
share of a pool's scenes whose label it gives. A task where that share is near 1 tests one bit only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from relprecond.schema import TaskScene
from relprecond.stats import f1_scores
from relprecond.tasks.cutting_rules import STROKE
from relvox import Grid, voxelize

#: How far above a block another must start to rest on it, or the knife above the food [voxels].
CONTACT_LAYERS = 2

#: A bit of a scene: (masks (N, L, W, H), the objects' task labels, the grid, the skill's parameters) -> bool.
Bit = Callable[[np.ndarray, Sequence[str | None], Grid, dict], bool]


def _rests_on(lower: np.ndarray, upper: np.ndarray, layers: int = CONTACT_LAYERS) -> bool:
    """Some voxel of ``upper`` lies 1 to ``layers`` voxels straight above a voxel of ``lower``."""
    if not lower.any() or not upper.any():
        return False
    for shift in range(1, layers + 1):
        if (lower[:, :, :-shift] & upper[:, :, shift:]).any():
            return True
    return False


def nothing_on_removed(masks: np.ndarray, labels: Sequence[str | None], grid: Grid, skill: dict) -> bool:
    """Unstacking: no other block rests on the block to be removed (its voxels start 1 or 2 voxels above it)."""
    removed = [i for i, label in enumerate(labels) if label == "remove"]
    return not any(_rests_on(masks[r], masks[j]) for r in removed for j in range(len(masks)) if j not in removed)


def edge_over_food(masks: np.ndarray, labels: Sequence[str | None], grid: Grid, skill: dict) -> bool:
    """Cutting: some voxel of the knife lies 1 or 2 voxels straight above the food."""
    knives = [masks[i] for i, label in enumerate(labels) if label == "knife"]
    foods = [masks[i] for i, label in enumerate(labels) if label == "food"]
    return any(_rests_on(food, knife) for food in foods for knife in knives)


def in_knife_stroke(knife: np.ndarray, mask: np.ndarray, grid: Grid) -> bool:
    """Cutting: some voxel of ``mask`` lies inside the footprint box of the ``knife`` mask widened by the
    stroke (5 cm) each side, from the table to the knife's top (False without a knife voxel)."""
    if not knife.any():
        return False
    points = np.argwhere(knife)
    reach = int(np.ceil(STROKE / grid.voxel_size))
    lo = np.maximum(points.min(axis=0)[:2] - reach, 0)
    hi = points.max(axis=0)[:2] + reach + 1
    top = points[:, 2].max() + 1
    return bool(mask[lo[0] : hi[0], lo[1] : hi[1], :top].any())


def stroke_clear(masks: np.ndarray, labels: Sequence[str | None], grid: Grid, skill: dict) -> bool:
    """Cutting: no distractor in the knife's stroke (:func:`in_knife_stroke`)."""
    knife = np.zeros(grid.shape, dtype=bool)
    for i, label in enumerate(labels):
        if label == "knife":
            knife |= masks[i]
    return not any(in_knife_stroke(knife, masks[i], grid) for i, label in enumerate(labels) if label == "distractor")


def in_stick_path(mask: np.ndarray, grid: Grid, skill: dict) -> bool:
    """Sweeping: some voxel of ``mask`` lies inside the band the stick sweeps (its y and z extent)."""
    centre, size = np.asarray(skill["tool_start"], float), np.asarray(skill["tool_size"], float)
    y = grid.axis_centers(1)
    z = grid.axis_centers(2)
    half = 0.5 * grid.voxel_size
    rows = (y >= centre[1] - 0.5 * size[1] - half) & (y <= centre[1] + 0.5 * size[1] + half)
    layers = (z >= centre[2] - 0.5 * size[2] - half) & (z <= centre[2] + 0.5 * size[2] + half)
    return bool(mask[:, rows][:, :, layers].any())


def all_in_path(masks: np.ndarray, labels: Sequence[str | None], grid: Grid, skill: dict) -> bool:
    """Sweeping: every seen object is in the stick's path (:func:`in_stick_path`)."""
    return all(in_stick_path(mask, grid, skill) for mask in masks if mask.any())


#: The bits of each task, the one the audit reads first; True predicts that the precondition holds.
BITS: dict[str, dict[str, Bit]] = {
    "unstack": {"nothing on the removed block": nothing_on_removed},
    "cut": {"knife edge over the food": edge_over_food, "stroke clear": stroke_clear},
    "sweep": {"every object in the stick's path": all_in_path},
}


def task_bits(task: str) -> dict[str, Bit]:
    if task not in BITS:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(BITS)}")
    return BITS[task]


def exact_masks(scene: TaskScene) -> np.ndarray:
    """(N, L, W, H) the scene's exact objects voxelized on its grid without noise (thin parts supersampled)."""
    masks = []
    for obj in scene.objects:
        mask = voxelize(obj, scene.grid, allow_empty=True)
        if not mask.any():  # thinner than a voxel (a knife's blade): any voxel it reaches into
            mask = voxelize(obj, scene.grid, allow_empty=True, samples=4, fill_threshold=1 / 64)
        masks.append(mask)
    return np.stack(masks)


def scene_bits(scene: TaskScene, *, exact: bool = False) -> dict[str, bool]:
    """Every bit of the scene's task, read off its sensed masks (or, with ``exact``, its exact objects)."""
    masks = exact_masks(scene) if exact else scene.masks
    labels = [obj.label for obj in scene.objects]
    return {name: bool(bit(masks, labels, scene.grid, scene.skill)) for name, bit in task_bits(scene.task).items()}


@dataclass(frozen=True)
class Rule:
    """A one-feature rule: predict ``bit`` (or its negation, without ``polarity``)."""

    bit: str
    polarity: bool = True

    def predict(self, bits: Sequence[dict[str, bool]]) -> np.ndarray:
        return np.array([b[self.bit] == self.polarity for b in bits], dtype=bool)

    def describe(self) -> str:
        return self.bit if self.polarity else f"not ({self.bit})"


def best_rule(task: str, bits: Sequence[dict[str, bool]], labels: np.ndarray) -> Rule:
    """The bit and polarity with the best weighted F1 on these (training) scenes; ties go to the first listed."""
    best: tuple[float, Rule] | None = None
    for name in task_bits(task):
        for polarity in (True, False):
            rule = Rule(name, polarity)
            score = f1_scores(labels, rule.predict(bits))[1]
            if best is None or score > best[0]:
                best = (score, rule)
    assert best is not None
    return best[1]


def decided_shares(scenes: Sequence[TaskScene], *, exact: bool = True) -> dict[str, float]:
    """Share of ``scenes`` whose label each bit of their task gives (True predicting success), read off
    the exact objects by default; the first bit is the task's rule of the audit."""
    if not scenes:
        raise ValueError("the audit needs at least one scene")
    bits = [scene_bits(s, exact=exact) for s in scenes]
    labels = np.array([s.label for s in scenes])
    return {name: float(np.mean(Rule(name).predict(bits) == labels)) for name in task_bits(scenes[0].task)}


def decided_share(scenes: Sequence[TaskScene], *, exact: bool = True) -> float:
    """Share of ``scenes`` whose label the task's first bit gives (read off the exact objects by default)."""
    return next(iter(decided_shares(scenes, exact=exact).values()))
