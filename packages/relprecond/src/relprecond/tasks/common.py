"""What every task generator shares: pools of scenes, the candidate loop with its settle check, the sensor.

Scene i depends only on (seed, i); it takes the first candidate that settles (no free object moves more
than ``settle_threshold`` [m] in ``settle_time`` [s]) and has its target label by the ground truth, which
balances the classes without changing any label. Accepted scenes are sensed by relvox's noisy 5-camera
sensor into the per-object masks and scene grid the models see. docs/design/tasks.md has the details.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from relprecond.schema import TaskScene
from relsim.config import MultiBodyPhysics
from relsim.multibody import MultiBodyScene, MultiBodySimulator, RigidBody
from relvox import Grid, SceneObject, argtypes, scene_channels
from relvox.checks import non_negative, non_negative_int, positive, positive_int, probability
from relvox.options import option
from relvox.sensor import DepthNoise, Sensor, SensorConfig, default_rig, workspace_grid

#: The shape families of the tasks' splits.
FAMILIES = ("standard", "different")
#: The parts of a task dataset's pools.
PARTS = ("train", "test")


@dataclass(frozen=True)
class Pool:
    """``scenes`` scenes of one object (or distractor) ``count``, shape ``family`` and ``part`` (no defaults:
    ``make-task``'s are those of :class:`relprecond.config.MakeTaskConfig`)."""

    count: int
    family: str
    part: str
    scenes: int

    def __post_init__(self) -> None:
        non_negative_int("pool.count", self.count)
        if self.family not in FAMILIES:
            raise ValueError(f"pool.family must be one of {', '.join(FAMILIES)}, got {self.family!r}")
        if self.part not in PARTS:
            raise ValueError(f"pool.part must be one of {', '.join(PARTS)}, got {self.part!r}")
        positive_int("pool.scenes", self.scenes)


@dataclass(frozen=True)
class SensingConfig:
    """The sensor of the task scenes.

    Attributes:
        noise: noise level of relvox's depth-noise model (0 perfect, 1 the default model).
        cameras: depth cameras around the table.
        half_width, height, voxel_size: the workspace grid [m] (x, y in +-half_width, z up to height).
        device: warp device of the ray casting.
    """

    noise: float = option(1.0, help="sensor noise level: 0 perfect, 1 default", minimum=0)
    cameras: int = 5
    half_width: float = 0.5
    height: float = 0.5
    voxel_size: float = 0.01
    device: str = option("cpu", help="warp device of the physics and ray casting: cpu or cuda:N", parse=argtypes.device)

    def __post_init__(self) -> None:
        non_negative("sensing.noise", self.noise)
        positive_int("sensing.cameras", self.cameras)
        for name in ("half_width", "height", "voxel_size"):
            positive(f"sensing.{name}", getattr(self, name))

    @property
    def grid(self) -> Grid:
        return workspace_grid(half_width=self.half_width, height=self.height, voxel_size=self.voxel_size)

    def sensor(self, seed: int) -> Sensor:
        return Sensor(
            SensorConfig(
                cameras=tuple(default_rig(self.cameras)), noise=DepthNoise.at_level(self.noise), seed=seed, device=self.device
            )
        )

    def describe(self, seed: int) -> dict[str, Any]:
        return {"noise_level": self.noise, "cameras": self.cameras, "seed": seed, "fusion": "tsdf", "voxel_size": self.voxel_size}


#: The candidates a round's model holds on CUDA unless ``GenerationConfig.round_candidates`` says: a model
#: of 16 sweeping candidates stepped in 1.2 s on one H200, one of 256 in 1.7 s (1024: 2.4 s), while
#: building one costs the host about 12 ms a world (docs/design/tasks.md).
CUDA_ROUND_CANDIDATES = 128


@dataclass(frozen=True)
class GenerationConfig:
    """How scenes are drawn, accepted and sensed (every number of the tasks lives in the task's config).

    Attributes:
        seed: master seed; scene i depends only on (seed, i).
        positive_fraction: share of scenes whose target label is positive.
        max_attempts: candidates a scene may draw before it keeps its last settled one.
        per_round: candidates of each pending scene simulated together, at the least (the accepted attempt
            is the same whatever it is; not part of a task file's identity; None: 1 on the CPU, where each
            candidate costs its own stepping, 4 on CUDA: docs/design/tasks.md).
        round_candidates: the candidates a round's pending scenes share, each taking at least
            ``per_round`` (so a round holds more where many scenes are pending): later rounds, with fewer
            scenes pending, try more attempts of each. Like ``per_round`` it changes no scene on the CPU
            (on CUDA, physics is not bit-reproducible anyway) and is not part of the identity. None:
            :data:`CUDA_ROUND_CANDIDATES` on CUDA, no sharing on the CPU; 0: no sharing.
        settle_time: how long the objects are left alone before the skill [s].
        settle_threshold: the most any free object may move in that time [m].
        physics: the multi-body simulation.
        sensing: the sensor.
    """

    seed: int = option(0, help="master seed; scene i depends only on (seed, i)", minimum=0)
    positive_fraction: float = option(0.5, help="share of positive scenes drawn", minimum=0, maximum=1)
    max_attempts: int = 40
    per_round: int | None = None
    round_candidates: int | None = None
    settle_time: float = 0.5
    settle_threshold: float = 0.002
    physics: MultiBodyPhysics = field(default_factory=MultiBodyPhysics)
    sensing: SensingConfig = field(default_factory=SensingConfig)

    @property
    def candidates_per_round(self) -> int:
        """``per_round``, or its default on the sensor's device."""
        if self.per_round is not None:
            return self.per_round
        return 1 if self.sensing.device == "cpu" else 4

    def round_width(self, pending: int) -> int:
        """Attempts of each of ``pending`` scenes that one round simulates: ``per_round``, or their share of
        ``round_candidates`` where that is more."""
        shared = self.round_candidates
        if shared is None:
            shared = 0 if self.sensing.device == "cpu" else CUDA_ROUND_CANDIDATES
        return max(self.candidates_per_round, shared // max(pending, 1))

    def __post_init__(self) -> None:
        non_negative_int("seed", self.seed)
        probability("positive_fraction", self.positive_fraction)
        positive_int("max_attempts", self.max_attempts)
        if self.per_round is not None:
            positive_int("per_round", self.per_round)
        if self.round_candidates is not None:
            non_negative_int("round_candidates", self.round_candidates)
        positive("settle_time", self.settle_time)
        positive("settle_threshold", self.settle_threshold)


@dataclass
class Candidate:
    """A drawn scene before sensing: the objects and what the task needs to label it.

    Attributes:
        objects: every object (world frame), with its task label.
        free: indices of the objects that are free bodies on the table (the others are held or fixed).
        skill: the skill's parameters (JSON-compatible).
        extra: anything else the task's labelling needs (not stored).
    """

    objects: list[SceneObject]
    free: list[int]
    skill: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)

    def settle_scene(self, index: int) -> MultiBodyScene:
        """The objects left alone: free ones as bodies, the others fixed where they are."""
        fixed = [obj for i, obj in enumerate(self.objects) if i not in self.free]
        return MultiBodyScene(index, tuple(RigidBody.of(self.objects[i]) for i in self.free), fixed=tuple(fixed))


@dataclass(frozen=True)
class Verdict:
    """What the ground truth says of a candidate: how far its free objects moved when left alone
    (``settle_displacement`` [m], the settle check), its label and what was seen (JSON-compatible)."""

    settle_displacement: float
    label: bool
    outcome: dict[str, Any]


class TaskGenerator(Protocol):
    """A task: how its candidates are drawn and judged. The candidate loop and the sensor are shared
    (:func:`accept_candidates`, :func:`sense`)."""

    name: str
    #: The scene grid's label channels, in order.
    label_names: tuple[str, ...]

    def draw(self, rng: np.random.Generator, pool: Pool) -> Candidate:
        """A candidate scene of ``pool``."""
        ...

    def judge(self, candidates: Sequence[Candidate], simulator: MultiBodySimulator, settle_time: float) -> list[Verdict]:
        """The settle check and the label of each candidate, all simulated in one model."""
        ...


def candidate_rng(seed: int, index: int, attempt: int) -> np.random.Generator:
    """The generator of candidate ``attempt`` of scene ``index`` under master ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(attempt)]))


def target_labels(seed: int, pool_number: int, size: int, positive_fraction: float) -> np.ndarray:
    """(size,) the labels the scenes of pool ``pool_number`` are drawn to have: round(size x fraction)
    positives in an order shuffled by (seed, pool number), so that every pool is balanced exactly."""
    positives = round(size * positive_fraction)
    order = np.random.default_rng(np.random.SeedSequence([int(seed), int(pool_number), 1 << 20])).permutation(size)
    return order < positives


def settle_worlds(candidates: Sequence[Candidate], first: int = 0) -> list[MultiBodyScene]:
    """One world per candidate with its objects left alone (numbered from ``first``)."""
    return [c.settle_scene(first + k) for k, c in enumerate(candidates)]


@dataclass
class GenerationStats:
    """Counters of a batch: candidates drawn, rejected by the settle check, scenes that missed their target label."""

    candidates: int = 0
    unsettled: int = 0
    label_misses: int = 0

    def as_counters(self) -> dict[str, int]:
        return {"candidates": self.candidates, "unsettled": self.unsettled, "label_misses": self.label_misses}


def accept_candidates(
    generator: TaskGenerator,
    indices: Sequence[int],
    pools: Sequence[Pool],
    targets: Sequence[bool],
    config: GenerationConfig,
    simulator: MultiBodySimulator,
) -> tuple[dict[int, tuple[Candidate, Verdict]], GenerationStats]:
    """Run the candidate loop for the scenes ``indices`` (``pools[k]`` is the pool of ``indices[k]`` and
    ``targets[k]`` its target label): each round judges the next attempts of every pending scene in one
    model (:meth:`GenerationConfig.round_width` of them; the first match is the same whatever their
    number). Returns {index: (candidate, verdict)} with the candidate's attempt in
    ``verdict.outcome["attempt"]``."""
    stats = GenerationStats()
    pool_of = dict(zip(indices, pools, strict=True))
    target_of = dict(zip(indices, targets, strict=True))
    accepted: dict[int, tuple[Candidate, Verdict]] = {}
    fallback: dict[int, tuple[Candidate, Verdict]] = {}
    pending = list(indices)
    first = 0
    while pending and first < config.max_attempts:
        attempts = range(first, min(first + config.round_width(len(pending)), config.max_attempts))
        first = attempts.stop
        keys = [(index, attempt) for index in pending for attempt in attempts]
        drawn = [generator.draw(candidate_rng(config.seed, index, attempt), pool_of[index]) for index, attempt in keys]
        stats.candidates += len(drawn)
        verdicts = generator.judge(drawn, simulator, config.settle_time)
        for (index, attempt), candidate, verdict in zip(keys, drawn, verdicts, strict=True):
            if index in accepted:
                continue  # an earlier attempt of this round matched
            if verdict.settle_displacement > config.settle_threshold:
                stats.unsettled += 1
                continue
            verdict = Verdict(verdict.settle_displacement, verdict.label, {**verdict.outcome, "attempt": attempt})
            if verdict.label == target_of[index]:
                accepted[index] = (candidate, verdict)
            else:
                fallback[index] = (candidate, verdict)
        pending = [i for i in pending if i not in accepted]
    for index in pending:
        if index not in fallback:
            raise ValueError(
                f"scene {index}: no candidate of {generator.name} settled in {config.max_attempts} attempts "
                f"(settle threshold {config.settle_threshold} m); the pool {pool_of[index]} may be unbuildable"
            )
        accepted[index] = fallback[index]
        stats.label_misses += 1
    return accepted, stats


def sense(
    generator: TaskGenerator,
    index: int,
    pool: Pool,
    candidate: Candidate,
    verdict: Verdict,
    config: GenerationConfig,
    *,
    seconds: dict[str, float] | None = None,
) -> TaskScene:
    """The stored scene: the candidate seen through the noisy sensor. ``seconds``, if given, gets the time
    of the sensor's stages added ("render", "noise", "fuse")."""
    sensing = config.sensing
    grid = sensing.grid
    seed = int(np.random.SeedSequence([config.seed, index, 1 << 21]).generate_state(1)[0])
    observation = sensing.sensor(seed).observe(candidate.objects, grid)
    masks = observation.masks
    if seconds is not None:
        for stage, spent in observation.seconds.items():
            seconds[stage] = seconds.get(stage, 0.0) + spent
    labels = [obj.label for obj in candidate.objects]
    channels = ("occupancy", "ids", *generator.label_names)
    grid_input = scene_channels(masks, labels=labels, ids=True, label_names=generator.label_names)
    return TaskScene(
        index=index,
        task=generator.name,
        objects=tuple(candidate.objects),
        label=verdict.label,
        count=pool.count,
        family=pool.family,
        part=pool.part,
        skill=candidate.skill,
        outcome=_json_ready({**verdict.outcome, "settle_displacement": verdict.settle_displacement}),
        sensor=sensing.describe(seed),
        grid=grid,
        masks=masks,
        scene_grid=grid_input,
        channels=channels,
    )


def _json_ready(value: Any) -> Any:
    """``value`` with numpy scalars and arrays turned into plain Python (finite floats rounded to 1e-9)."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_json_ready(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return round(float(value), 9) if math.isfinite(value) else None
    return value


def uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    """A float uniform in ``bounds``."""
    return float(rng.uniform(*bounds))
