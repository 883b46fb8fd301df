"""Built-in plugin: Real2Sim, the paper's simulator baseline (appendix, "Baselines: Real2Sim").

Every sensed mask becomes one free rigid body (an exact cover of its voxels by boxes, :func:`box_cover`)
and the skill is simulated: ``unstack`` leaves the other blocks alone for ``label_time`` seconds (stable
when no centre of mass moves more than a threshold [m] chosen on the training split), ``sweep`` pushes
the stick placed by the paper's rule; no simulator cuts, so ``cut`` is N/A. Sensor noise is kept, as it
made Real2Sim fail in the paper. Details and the cache of simulated scenes: docs/design/preconditions.md.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from relprecond import ModelSpec, hookimpl
from relprecond.inputs import SceneInputs
from relprecond.plugins import ModelContext
from relprecond.tasks.common import GenerationConfig
from relprecond.tasks.sweep import SweepConfig, tool_for
from relprecond.tasks.unstack import UnstackConfig
from relsim.config import MultiBodyPhysics
from relsim.multibody import DrivenTool, MultiBodyResult, MultiBodyScene, MultiBodySimulator, RigidBody
from relvox import Cuboid, Grid, Pose, SceneObject, mask_bounds, mask_centroid

log = logging.getLogger(__name__)

#: The paper's grid of stability thresholds for unstacking [m].
THRESHOLDS = (0.0005, 0.001, 0.0015, 0.002, 0.003, 0.004)
#: The most scene results the module keeps (least recently used ones go first).
CACHE_SIZE = 100_000

_CACHE: OrderedDict[str, float] = OrderedDict()
#: What the module's simulations took: scenes simulated, cache hits, seconds and boxes (for reports).
STATS: dict[str, float] = {"simulated": 0, "cached": 0, "seconds": 0.0, "bodies": 0, "boxes": 0}


def clear_cache() -> None:
    """Forget every cached scene result (and reset :data:`STATS`)."""
    _CACHE.clear()
    STATS.update(simulated=0, cached=0, seconds=0.0, bodies=0, boxes=0)


# ---------------------------------------------------------------------------------------------------
# Voxels -> boxes -> bodies


def _cover_in_order(mask: np.ndarray) -> np.ndarray:
    """(K, 2, 3) [lo, hi) boxes covering ``mask`` exactly: runs along axis 0, merged along axis 1 where
    the runs match, then along axis 2 where the rectangles match."""
    edges = np.diff(np.pad(mask, ((1, 1), (0, 0), (0, 0))).astype(np.int8), axis=0)
    starts, ends = np.argwhere(edges == 1), np.argwhere(edges == -1)
    # Order both by (axis 2, axis 1, axis 0): the k-th start and the k-th end then bound one run.
    starts = starts[np.lexsort((starts[:, 0], starts[:, 1], starts[:, 2]))]
    ends = ends[np.lexsort((ends[:, 0], ends[:, 1], ends[:, 2]))]
    rectangles: list[list[int]] = []  # [a0, a1, b0, b1, c]
    open_rectangles: dict[tuple[int, int, int], int] = {}
    for (a0, b, c), a1 in zip(starts.tolist(), ends[:, 0].tolist(), strict=True):
        k = open_rectangles.get((c, a0, a1))
        if k is not None and rectangles[k][3] == b:
            rectangles[k][3] = b + 1
        else:
            open_rectangles[(c, a0, a1)] = len(rectangles)
            rectangles.append([a0, a1, b, b + 1, c])
    boxes: list[list[int]] = []  # [a0, a1, b0, b1, c0, c1]
    open_boxes: dict[tuple[int, int, int, int], int] = {}
    for a0, a1, b0, b1, c in sorted(rectangles, key=lambda r: r[4]):
        k = open_boxes.get((a0, a1, b0, b1))
        if k is not None and boxes[k][5] == c:
            boxes[k][5] = c + 1
        else:
            open_boxes[(a0, a1, b0, b1)] = len(boxes)
            boxes.append([a0, a1, b0, b1, c, c + 1])
    table = np.array(boxes, dtype=np.int64).reshape(-1, 3, 2)
    return np.ascontiguousarray(table.transpose(0, 2, 1))


def box_cover(mask: np.ndarray) -> np.ndarray:
    """An exact cover of a voxel mask by disjoint axis-aligned boxes.

    Greedy merging: runs of voxels along one axis, merged along a second axis where consecutive runs have
    the same extent, then along the third where consecutive rectangles match; done for each of the six
    axis orders, the cover with the fewest boxes kept (the first order on ties).

    Args:
        mask: (L, W, H) bool voxels.

    Returns:
        (K, 2, 3) int64 voxel index boxes ``[lo, hi)`` (per axis): disjoint, their union the mask.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3:
        raise ValueError(f"mask must be (L, W, H), got shape {mask.shape}")
    occupied = np.argwhere(mask)
    if not len(occupied):
        return np.zeros((0, 2, 3), dtype=np.int64)
    low, high = occupied.min(axis=0), occupied.max(axis=0) + 1
    crop = mask[low[0] : high[0], low[1] : high[1], low[2] : high[2]]
    best = None
    for order in itertools.permutations(range(3)):
        boxes = _cover_in_order(np.ascontiguousarray(crop.transpose(order)))[:, :, np.argsort(order)]
        if best is None or len(boxes) < len(best):
            best = boxes
    return best + low


def voxel_body(mask: np.ndarray, grid: Grid, *, name: str | None = None, density: float | None = None) -> RigidBody:
    """One composite body of a voxel mask: a :class:`relvox.Cuboid` part for each box of
    :func:`box_cover`, posed (world frame) at the box's centre."""
    boxes = box_cover(mask)
    if not len(boxes):
        raise ValueError(f"cannot import an empty mask{f' ({name})' if name else ''}")
    size = grid.voxel_size
    parts = []
    for low, high in boxes:
        centre = grid.frame.transform_points(grid.lower + 0.5 * (low + high) * size)
        parts.append(SceneObject(Cuboid(tuple((high - low) * size)), Pose(centre, grid.frame.rotation), name=name))
    return RigidBody(tuple(parts), density, name)


def _world_centroid(mask: np.ndarray, grid: Grid) -> np.ndarray:
    """(3,) world-frame centre of mass of a uniform voxel body: the mean voxel centre [m]."""
    return grid.frame.transform_points(mask_centroid(mask, grid))


def _rotate(quaternions: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) ``vectors`` by (..., 4) unit quaternions (x, y, z, w)."""
    q, w = quaternions[..., :3], quaternions[..., 3:]
    t = 2.0 * np.cross(q, vectors)
    return vectors + w * t + np.cross(q, t)


def centroid_paths(result: MultiBodyResult, centroids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((B, 3) initial, (T, B, 3) sampled) world positions of points fixed in the bodies, given at t = 0
    (``centroids``, (B, 3)): the bodies' centres of mass, wherever the first part (the body frame) is."""
    initial = result.initial
    conjugate = initial[:, 3:] * np.array([-1.0, -1.0, -1.0, 1.0])
    local = _rotate(conjugate, centroids - initial[:, :3])  # in the body frames
    paths = result.poses[:, :, :3] + _rotate(result.poses[:, :, 3:], np.broadcast_to(local, result.poses[:, :, :3].shape))
    return initial[:, :3] + _rotate(initial[:, 3:], local), paths


# ---------------------------------------------------------------------------------------------------
# The two skills in simulation, with the module's cache


@dataclass(frozen=True)
class _Job:
    """One scene to simulate: its world (index filled in later) and the bodies' initial centroids."""

    key: str
    bodies: tuple[RigidBody, ...]
    centroids: np.ndarray
    tool: DrivenTool | None = None


def _digest(kind: str, grid: Grid, masks: Sequence[np.ndarray], settings: str) -> str:
    digest = hashlib.sha256()
    digest.update(f"{kind}|{grid.shape}|{grid.voxel_size!r}|{grid.origin}|{settings}".encode())
    digest.update(np.asarray(grid.frame.position, dtype=np.float64).tobytes())
    digest.update(np.asarray(grid.frame.rotation, dtype=np.float64).tobytes())
    for mask in masks:
        digest.update(b"|mask")
        digest.update(np.packbits(np.asarray(mask, dtype=bool)).tobytes())
    return digest.hexdigest()


def _cached(key: str) -> float | None:
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    return None


def _store(key: str, value: float) -> None:
    _CACHE[key] = value
    _CACHE.move_to_end(key)
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)


@dataclass
class Real2SimSimulation:
    """Imports sensed scenes and simulates a skill on them (the shared part of both estimators).

    Attributes:
        physics: the multi-body simulation (the task generators' default).
        device: warp device.
        unstack: the unstacking task's settings (``label_time``).
        sweep: the sweeping task's settings (tool, gaps, move and hold times).
        settle_time: rest before the sweep starts [s] (the ground truth's settle time).
    """

    physics: MultiBodyPhysics = field(default_factory=MultiBodyPhysics)
    device: str = "cpu"
    unstack: UnstackConfig = field(default_factory=UnstackConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    settle_time: float = field(default_factory=lambda: GenerationConfig().settle_time)

    def __post_init__(self) -> None:
        self._simulator: MultiBodySimulator | None = None

    @property
    def simulator(self) -> MultiBodySimulator:
        if self._simulator is None:
            self._simulator = MultiBodySimulator(self.physics, device=self.device)
        return self._simulator

    def _settings(self, kind: str) -> str:
        if kind == "unstack":
            task = f"label_time={self.unstack.label_time!r}"
        else:
            config = self.sweep
            task = f"{config.tool_size}|{config.start_gap!r}|{config.end_margin!r}|{config.move_time!r}|{config.hold_time!r}"
            task += f"|settle={self.settle_time!r}"
        return f"{task}|{self.physics!r}|{self.device}"

    def _run(self, jobs: Sequence[_Job], duration: float, delay: float, move_time: float) -> list[MultiBodyResult]:
        scenes = [MultiBodyScene(k, job.bodies, tool=job.tool) for k, job in enumerate(jobs)]
        start = time.perf_counter()
        results = self.simulator.simulate(scenes, duration=duration, delay=delay, move_time=move_time)
        seconds = time.perf_counter() - start
        STATS["simulated"] += len(jobs)
        STATS["seconds"] += seconds
        STATS["bodies"] += sum(len(job.bodies) for job in jobs)
        STATS["boxes"] += sum(len(body.parts) for job in jobs for body in job.bodies)
        log.info("real2sim: simulated %d scenes in %.1f s (%s)", len(jobs), seconds, self.simulator.last_seconds)
        return results

    def unstack_moves(self, scenes: Sequence[SceneInputs]) -> np.ndarray:
        """(N,) per scene the largest distance [m] any imported block's centre of mass moved from its start
        within ``label_time`` (0 where no block is left once the marked ones are taken away)."""
        moves: list[float | None] = []
        jobs: list[_Job] = []
        positions: list[int] = []
        for inputs in scenes:
            scene = inputs.scene
            if scene is None:
                raise ValueError("real2sim needs the scene input (consumes=('scene',))")
            kept = [int(i) for i in inputs.visible if scene.objects[int(i)].label != "remove"]
            masks = [scene.masks[i] for i in kept]
            key = _digest("unstack", scene.grid, masks, self._settings("unstack"))
            value = 0.0 if not masks else _cached(key)
            if value is not None:
                STATS["cached"] += bool(masks)
                moves.append(float(value))
                continue
            bodies = tuple(voxel_body(m, scene.grid, name=scene.objects[i].name) for i, m in zip(kept, masks, strict=True))
            centroids = np.stack([_world_centroid(m, scene.grid) for m in masks])
            positions.append(len(moves))
            moves.append(None)
            jobs.append(_Job(key, bodies, centroids))
        if jobs:
            label_time = self.unstack.label_time
            for job, position, result in zip(jobs, positions, self._run(jobs, label_time, 0.0, 1.0), strict=True):
                start, paths = centroid_paths(result, job.centroids)
                moved = np.linalg.norm(paths - start, axis=-1)[result.times <= label_time + 1e-9]
                value = float(moved.max()) if moved.size else 0.0
                _store(job.key, value)
                moves[position] = value
        return np.array(moves, dtype=np.float64)

    def sweep_outcomes(self, scenes: Sequence[SceneInputs]) -> np.ndarray:
        """(N,) bool per scene: did every imported object end ahead of the swept tool's front?"""
        outcomes: list[bool | None] = []
        jobs: list[_Job] = []
        positions: list[int] = []
        config = self.sweep
        for inputs in scenes:
            scene = inputs.scene
            if scene is None:
                raise ValueError("real2sim needs the scene input (consumes=('scene',))")
            visible = [int(i) for i in inputs.visible]
            masks = [scene.masks[i] for i in visible]
            if not masks:
                outcomes.append(True)  # nothing to sweep: nothing is left behind
                continue
            key = _digest("sweep", scene.grid, masks, self._settings("sweep"))
            value = _cached(key)
            if value is not None:
                STATS["cached"] += 1
                outcomes.append(bool(value))
                continue
            tool, displacement, _ = tool_for(sensed_objects(masks, scene.grid), config)
            bodies = tuple(voxel_body(m, scene.grid, name=scene.objects[i].name) for i, m in zip(visible, masks, strict=True))
            centroids = np.stack([_world_centroid(m, scene.grid) for m in masks])
            positions.append(len(outcomes))
            outcomes.append(None)
            jobs.append(_Job(key, bodies, centroids, DrivenTool((tool,), displacement)))
        if jobs:
            duration = self.settle_time + config.move_time + config.hold_time
            results = self._run(jobs, duration, self.settle_time, config.move_time)
            for job, position, result in zip(jobs, positions, results, strict=True):
                value = bool(sweep_success(result, job.centroids, config))
                _store(job.key, value)
                outcomes[position] = value
        return np.array(outcomes, dtype=bool)


@dataclass(frozen=True)
class _SensedObject:
    """What :func:`relprecond.tasks.sweep.tool_for` reads of an object, from its sensed mask: the world
    bounds of its voxels and its centre (the mask's centroid)."""

    bounds: np.ndarray
    pose: Pose

    def world_bounds(self) -> np.ndarray:
        return self.bounds


def sensed_objects(masks: Sequence[np.ndarray], grid: Grid) -> list[_SensedObject]:
    """The sensed objects as the sweep's tool rule sees them (world-aligned grids only: the bounds of
    a turned grid's voxels are taken around their corners)."""
    objects = []
    for mask in masks:
        low, high = mask_bounds(mask, grid)
        corners = np.array(list(itertools.product(*zip(low, high, strict=True))))
        world = grid.frame.transform_points(corners)
        objects.append(
            _SensedObject(np.stack([world.min(axis=0), world.max(axis=0)]), Pose(_world_centroid(mask, grid), np.eye(3)))
        )
    return objects


def sweep_success(result: MultiBodyResult, centroids: np.ndarray, config: SweepConfig) -> bool:
    """The sweep task's judgement (:meth:`SweepTask.judge`) on voxel bodies: every body's centre of mass
    ends ahead (in x) of the tool's front."""
    if result.tool is None:
        raise ValueError("the sweep's simulation holds no tool poses")
    tool = result.tool[-1]
    front = tool[:3] + _rotate(tool[3:], np.array([0.5 * config.tool_size[0], 0.0, 0.0]))
    _, paths = centroid_paths(result, centroids)
    return bool((paths[-1, :, 0] > front[0]).all())


# ---------------------------------------------------------------------------------------------------
# The estimators


def _scenes_of(*groups: Sequence[SceneInputs]) -> list[SceneInputs]:
    return [s for group in groups for s in group]


class Real2SimUnstack:
    """Real2Sim on unstacking: stable (1.0) if no remaining block moves more than the threshold.

    ``fit`` simulates the whole training split (the training and the validation scenes: Real2Sim learns
    nothing but the threshold, so every seed chooses on the same scenes) and keeps the threshold of
    :data:`THRESHOLDS` with the best F1 on it (ties: the smaller).

    Attributes:
        threshold: the chosen threshold [m] (None before ``fit``).
        train_f1: {threshold: training F1} of the grid.
    """

    def __init__(self, simulation: Real2SimSimulation, thresholds: Sequence[float] = THRESHOLDS) -> None:
        self.simulation = simulation
        self.thresholds = tuple(sorted(float(t) for t in thresholds))
        self.threshold: float | None = None
        self.train_f1: dict[float, float] = {}

    def fit(
        self, train: Sequence[SceneInputs], labels: np.ndarray, validation: Sequence[SceneInputs], validation_labels: np.ndarray
    ) -> None:
        from relprecond.stats import f1_scores

        truth = np.concatenate([np.asarray(labels, bool), np.asarray(validation_labels, bool)])
        moves = self.simulation.unstack_moves(_scenes_of(train, validation))
        self.train_f1 = {t: f1_scores(truth, moves <= t)[0] for t in self.thresholds}
        best = max(self.train_f1.values())
        self.threshold = min(t for t, f1 in self.train_f1.items() if f1 == best)
        log.info("real2sim unstack: threshold %.4f m (training F1 %.3f; grid %s)", self.threshold, best, self.train_f1)

    def predict(self, scenes: Sequence[SceneInputs]) -> np.ndarray:
        if self.threshold is None:
            raise RuntimeError("real2sim: predict before fit (the stability threshold is chosen by fit)")
        moves = self.simulation.unstack_moves(scenes)
        return (moves <= self.threshold).astype(np.float64)

    def report(self) -> dict[str, object]:
        """What was chosen: the threshold and the grid's training F1."""
        return {"threshold": self.threshold, "train_f1": {str(t): f for t, f in self.train_f1.items()}}

    def state(self) -> tuple[dict[str, object], dict[str, np.ndarray]]:
        if self.threshold is None:
            raise ValueError("state before fit")
        return self.report(), {}

    def restore(self, meta: dict, arrays: dict[str, np.ndarray]) -> None:
        threshold = meta.get("threshold")
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or threshold < 0:
            raise ValueError(f"the saved Real2Sim threshold must be a number >= 0, got {threshold!r}")
        self.threshold = float(threshold)
        self.train_f1 = {float(t): float(f) for t, f in dict(meta.get("train_f1", {})).items()}


class Real2SimSweep:
    """Real2Sim on sweeping: success (1.0) if every imported object ends ahead of the tool.

    ``fit`` has nothing to choose (the tool's placement and the judgement are the task's rules) and does
    nothing; ``predict`` simulates the sweep.
    """

    def __init__(self, simulation: Real2SimSimulation) -> None:
        self.simulation = simulation

    def fit(
        self, train: Sequence[SceneInputs], labels: np.ndarray, validation: Sequence[SceneInputs], validation_labels: np.ndarray
    ) -> None:
        return None

    def predict(self, scenes: Sequence[SceneInputs]) -> np.ndarray:
        return self.simulation.sweep_outcomes(scenes).astype(np.float64)

    def report(self) -> dict[str, object]:
        return {}

    def state(self) -> tuple[dict[str, object], dict[str, np.ndarray]]:
        return {}, {}

    def restore(self, meta: dict, arrays: dict[str, np.ndarray]) -> None:
        return None


TASKS = ("sweep", "unstack")


@dataclass(frozen=True, kw_only=True)
class Real2SimConfig:
    """Real2Sim's settings: the unstacking thresholds to choose from [m]; the simulation's are those of
    :class:`Real2SimSimulation` (the task generators'), on the run's device."""

    thresholds: tuple[float, ...] = THRESHOLDS

    def estimator(self, context: ModelContext) -> Real2SimUnstack | Real2SimSweep:
        """The Real2Sim estimator of ``context.task`` (sweep or unstack)."""
        simulation = Real2SimSimulation(device=context.device)
        if context.task == "unstack":
            return Real2SimUnstack(simulation, self.thresholds)
        if context.task == "sweep":
            return Real2SimSweep(simulation)
        raise ValueError(f"real2sim applies to {', '.join(TASKS)}, not to {context.task!r} (no simulator cuts)")


@hookimpl
def relprecond_models() -> list[ModelSpec]:
    return [
        ModelSpec(
            name="real2sim",
            factory=Real2SimConfig().estimator,
            consumes=("scene",),
            description="sensed voxels imported into the simulator as box bodies, the skill simulated (paper: Real2Sim)",
            tasks=TASKS,
        )
    ]
