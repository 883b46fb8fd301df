"""Plain dataclass configurations of relsim, with the paper's numbers as defaults.

Every config converts to and from a JSON-compatible dict (stored in each dataset's metadata), so a
dataset says exactly how it was made.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from relvox.checks import non_negative, positive, positive_int, probability
from relvox.grid import RELATION_GRID_SHAPE, RELATION_VOXEL_SIZE
from relvox.options import option
from relvox.shapes import PRIMITIVE_KINDS

Placement = Literal["mix", "mixed", "uniform", "near", "touching", "resting", "overhanging", "leaning", "stacked", "supporting"]
#: The placements a mix draws from (``mix`` and the paper's ``mixed`` are mixes themselves).
MIX_PLACEMENTS = ("uniform", "near", "touching", "resting", "overhanging", "leaning", "stacked", "supporting")
#: The placements of block-on-block stacks, which draw two cuboids.
STACK_PLACEMENTS = ("stacked", "supporting")
#: The default mix (docs/design/physics.md, "Placements"): half the paper's near and uniform placements.
DEFAULT_PLACEMENT_MIX = (
    "near=0.35,uniform=0.15,touching=0.12,resting=0.1,overhanging=0.07,leaning=0.07,stacked=0.07,supporting=0.07"
)
#: The values of the fields added with the placement mix that reproduce the sampler before them: a
#: dataset's config without these fields was drawn with them.
LEGACY_SCENE_FIELDS = {"thin_fraction": 0.0, "turned_fraction": 0.0}
#: Most a mix's shares may miss a sum of 1 by.
SHARE_TOLERANCE = 1e-6

# What the pair grid and the simulation support; configs and scene specs beyond these bounds are refused.
#: Smallest and largest object dimension (edge, diameter, height) [m]: one voxel of the 1 cm pair grid (a
#: smaller object can vanish from it) and the grid's 1 m width (a larger one does not fit in it).
MIN_DIMENSION = RELATION_VOXEL_SIZE
MAX_DIMENSION = RELATION_GRID_SHAPE * RELATION_VOXEL_SIZE
#: Farthest referrant centre from the anchor's centre along each axis [m]: the pair grid's half width.
MAX_OFFSET = 0.5 * MAX_DIMENSION
#: Largest action magnitude [m]: the pair grid's width, the range of the voxel displacement targets.
MAX_MAGNITUDE = MAX_DIMENSION
#: Farthest object position from the world origin along each axis [m]: the float32 simulation state
#: resolves about 1 um there (at 1e6 m it resolves 6 cm).
MAX_POSITION = 10.0
#: Fewest steps of an action's motion (a coarser minimum-jerk path is no longer followed) and most steps
#: of a whole action (a finer one runs for hours).
MIN_MOVE_STEPS = 10
MAX_STEPS = 100_000
#: Most scenes of a recording (1e9 pair scenes are about 5 TB) and most worlds of one batch.
MAX_SCENES = 10**9
MAX_WORLDS = 65_536
#: Most scenes per batch when the worlds are not given: enough worlds to amortise launches on each device.
DEFAULT_WORLDS = {"cpu": 1024, "cuda": 8192}
#: Batches a default CPU recording is cut into at least (when it has that many scenes), so that up to
#: this many worker processes share the work.
CPU_BATCHES = 16


def default_worlds(scenes: int, device: str) -> int:
    """Scenes per batch when ``relsim record --worlds`` is not given. The worlds are part of the config (the
    batches fix the file's chunks), so they depend only on the scene count and the device kind: never on
    this machine's cores or workers, so the same command writes the same bytes anywhere and resumes anywhere."""
    if device != "cpu":
        return DEFAULT_WORLDS["cuda"]
    return max(1, min(DEFAULT_WORLDS["cpu"], math.ceil(scenes / CPU_BATCHES)))


def placement_shares(text: str) -> dict[str, float]:
    """The shares of a ``"name=share,..."`` placement mix (names from :data:`MIX_PLACEMENTS`, each once,
    shares >= 0 summing to 1); raises ``ValueError`` naming ``scene.placement_mix``."""
    shares: dict[str, float] = {}
    for item in str(text).split(","):
        name, equals, value = (part.strip() for part in item.partition("="))
        if not equals or name not in MIX_PLACEMENTS:
            raise ValueError(
                f"scene.placement_mix must be name=share items, names from {', '.join(MIX_PLACEMENTS)}, got {item.strip()!r}"
            )
        if name in shares:
            raise ValueError(f"scene.placement_mix names {name} twice")
        try:
            share = float(value)
        except ValueError:
            raise ValueError(f"scene.placement_mix: the share of {name} must be a number, got {value!r}") from None
        if not math.isfinite(share) or share < 0:
            raise ValueError(f"scene.placement_mix: the share of {name} must be finite and >= 0, got {value!r}")
        shares[name] = share
    total = sum(shares.values())
    if abs(total - 1.0) > SHARE_TOLERANCE:
        raise ValueError(f"scene.placement_mix: the shares must sum to 1, they sum to {total:.9g}")
    return shares


def _lists_as_tuples(section: dict[str, Any]) -> dict[str, Any]:
    """A config section read from JSON with its lists as the tuples the dataclass fields hold."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in section.items()}


def _check_range(name: str, value: tuple[float, ...], *, low: float, high: float) -> tuple[float, float]:
    numeric = len(value) == 2 and all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in value)
    if not numeric or not all(math.isfinite(v) for v in value) or not low <= value[0] <= value[1] <= high:
        raise ValueError(f"{name} must be (low, high) with {low} <= low <= high <= {high} [m], got {value!r}")
    return (float(value[0]), float(value[1]))


@dataclass(frozen=True)
class SceneConfig:
    """How anchor/referrant pairs are drawn (docs/design/physics.md, "Placements").

    The anchor is at the origin, upright; the referrant is placed around it by one of the placements:
    "uniform" in the ball of ``max_distance``; "near": a surface gap U[2 mm, ``near_gap``] along a random
    direction; "touching": a gap U[0, 2 mm] along a random direction; "resting": its bottom on the
    anchor's top, its centre over the top face; "overhanging": resting with its centre beyond the top's
    edge; "leaning": tilted 10-40 deg about a horizontal axis, touching the anchor's top or side;
    "stacked" / "supporting": two cuboids near the table's axes, the referrant on top of / below the
    anchor. "mixed" is the paper's mix ("near" with probability ``near_fraction``, else "uniform"); "mix"
    (the default) draws each scene's placement by the shares of ``placement_mix``: 35 % near, 15 %
    uniform, 12 % touching, 10 % resting, 7 % each overhanging, leaning, stacked and supporting. Thin
    objects and turned anchors come on top of any placement. ``placement="mixed"`` with
    ``thin_fraction=0`` and ``turned_fraction=0`` is the paper's sampler (and every dataset's before).

    Attributes:
        kinds: shape kinds of both objects (cuboid, cylinder, sphere); stacks are cuboids.
        size_range: every dimension (edge, diameter, height) uniform in this range [m].
        max_distance: the referrant centre lies within this distance of the anchor centre [m].
        yaw_range: the referrant turns about z by U[-yaw_range, yaw_range] [rad] (stacks: at most 5 deg).
        placement: the placement (above).
        placement_mix: shares of the placements of "mix", "name=share,..." summing to 1.
        near_gap: largest gap of near placements [m].
        near_fraction: share of near placements in the mixed mode.
        thin_fraction: chance that an object (each of the two on its own) is thin: its height (a sphere's
            diameter) drawn in ``thin_range`` instead.
        thin_range: (low, high) height of thin objects [m].
        turned_fraction: chance that the anchor turns about z by U[-anchor_yaw_range, anchor_yaw_range]
            (not in stacks); action directions then turn with it, so that they stay the same in the world.
        anchor_yaw_range: largest turn of a turned anchor [rad].
    """

    kinds: tuple[str, ...] = PRIMITIVE_KINDS
    size_range: tuple[float, float] = (0.04, 0.20)
    max_distance: float = 0.5
    yaw_range: float = math.pi / 6
    placement: Placement = option("mix", help="referrant placement (docs/design/physics.md, Placements)")
    placement_mix: str = option(
        DEFAULT_PLACEMENT_MIX, help="shares of the placements of --placement mix, name=share,... summing to 1"
    )
    near_gap: float = 0.05
    near_fraction: float = option(0.7, help="share of near placements in mixed mode", minimum=0, maximum=1)
    thin_fraction: float = option(0.3, help="chance that each object is thin (height in the thin range)", minimum=0, maximum=1)
    thin_range: tuple[float, float] = (0.015, 0.04)
    turned_fraction: float = option(0.4, help="chance that the anchor turns about z", minimum=0, maximum=1)
    anchor_yaw_range: float = math.pi / 2

    def __post_init__(self) -> None:
        unknown = [k for k in self.kinds if k not in PRIMITIVE_KINDS]
        if unknown or not self.kinds:
            raise ValueError(f"scene.kinds must be a non-empty subset of {list(PRIMITIVE_KINDS)}, got {list(self.kinds)}")
        object.__setattr__(self, "kinds", tuple(self.kinds))
        object.__setattr__(
            self, "size_range", _check_range("scene.size_range", tuple(self.size_range), low=MIN_DIMENSION, high=MAX_DIMENSION)
        )
        if not 0 < positive("scene.max_distance", self.max_distance) <= MAX_OFFSET:
            raise ValueError(
                f"scene.max_distance must be at most {MAX_OFFSET} m (the pair grid's half width), got {self.max_distance!r}"
            )
        if not 0 <= self.yaw_range <= math.pi:
            raise ValueError(f"scene.yaw_range must be in [0, pi], got {self.yaw_range!r}")
        if self.placement not in typing.get_args(Placement):
            raise ValueError(f"scene.placement must be one of {', '.join(typing.get_args(Placement))}, got {self.placement!r}")
        shares = self.placement_shares
        stacks = self.placement in STACK_PLACEMENTS or (
            self.placement == "mix" and any(shares[k] for k in STACK_PLACEMENTS if k in shares)
        )
        if stacks and "cuboid" not in self.kinds:
            raise ValueError("scene.kinds must hold cuboid for the stacked and supporting placements (block-on-block stacks)")
        if non_negative("scene.near_gap", self.near_gap) > MAX_OFFSET:
            raise ValueError(f"scene.near_gap must be at most {MAX_OFFSET} m (the pair grid's half width), got {self.near_gap!r}")
        probability("scene.near_fraction", self.near_fraction)
        probability("scene.thin_fraction", self.thin_fraction)
        probability("scene.turned_fraction", self.turned_fraction)
        object.__setattr__(
            self, "thin_range", _check_range("scene.thin_range", tuple(self.thin_range), low=MIN_DIMENSION, high=MAX_DIMENSION)
        )
        if not 0 <= self.anchor_yaw_range <= math.pi:
            raise ValueError(f"scene.anchor_yaw_range must be in [0, pi], got {self.anchor_yaw_range!r}")

    @property
    def placement_shares(self) -> dict[str, float]:
        """The shares of :attr:`placement_mix` by placement name."""
        return placement_shares(self.placement_mix)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SceneConfig:
        """A config from :func:`dataclasses.asdict` output; a dict without the fields added with the placement
        mix (every dataset written before) loads as the sampler that wrote it (:data:`LEGACY_SCENE_FIELDS`)."""
        return cls(**{**LEGACY_SCENE_FIELDS, **_lists_as_tuples(data)})


@dataclass(frozen=True)
class ActionConfig:
    """The perturbation actions of every scene.

    Attributes:
        directions: 18 (6 axes + 12 planar diagonals, the paper) or 26 (+ the 8 3-D diagonals, the authors' code).
        magnitude_range: the scene's fixed action magnitude is uniform in this range [m].
        adaptive: add one adaptive action per direction, of magnitude = the distance between the centres.
        release: add one release action after the pushes (the robot lets go; see relsim.actions).
    """

    directions: int = option(18, help="directions: 18 (paper) or 26 (+ 3-D diagonals)", choices=(18, 26), flag="actions")
    magnitude_range: tuple[float, float] = (0.05, 0.20)
    adaptive: bool = option(True, help="an adaptive action per direction besides the fixed-magnitude one")
    release: bool = option(True, help="a release action after the pushes: the robot lets go and gravity acts")

    def __post_init__(self) -> None:
        if self.directions not in (18, 26):
            raise ValueError(f"actions.directions must be 18 or 26, got {self.directions!r}")
        if not isinstance(self.release, bool):
            raise ValueError(f"actions.release must be true or false, got {self.release!r}")
        object.__setattr__(
            self,
            "magnitude_range",
            _check_range("actions.magnitude_range", tuple(self.magnitude_range), low=1e-4, high=MAX_MAGNITUDE),
        )

    @property
    def per_scene(self) -> int:
        """Actions (independent rollouts) per scene."""
        return self.directions * (2 if self.adaptive else 1) + (1 if self.release else 0)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ActionConfig:
        """A config from :func:`dataclasses.asdict` output, also of datasets written before ``release``
        existed: those have no release action."""
        data = _lists_as_tuples(data)
        data.setdefault("release", False)
        return cls(**data)


@dataclass(frozen=True)
class PhysicsConfig:
    """The simulation and the virtual robot.

    The robot drives the referrant along a minimum-jerk path to the commanded displacement over
    ``move_time`` and holds it for ``hold_time``; gravity is on and the robot carries the weight.

    Attributes:
        dt: time step [s].
        move_time, hold_time: duration of the motion and of the hold after it [s].
        linear_stiffness, linear_damping: prismatic XYZ drive gains [N/m], [N s/m] (paper: 100, 10).
        angular_stiffness, angular_damping: revolute XYZ drive gains [N m/rad], [N m s/rad] (paper: 10, 3).
        referrant_mass: mass of the referrant [kg]; its inertia is that of a uniform solid of that mass.
        friction: Coulomb friction coefficient of both objects.
        point_friction: Steel's point friction (``friction_anchor_beta=0``: two coupled tangent rows at
            every contact) instead of its persistent friction patches (friction at up to two anchors per
            contact region). Point friction is the default because it puts friction where the normal
            load is: a cuboid turned against the anchor's edge keeps the sideways tilt MuJoCo gives
            (< 1 mrad) where patches tilt it 15-19 mrad, two to five times the 4 mrad orientation
            threshold of the triplet loss; both match hand statics on an edge contact to 0.3 %; over 36
            sampled scenes it is a little closer to MuJoCo in delta theta; and it steps about 2.8 times
            faster on CPU. Its known flaw: sliding flat on a face it adds a torsion of up to 3 mrad about
            the contact normal (see tests/relsim/test_friction.py).
        contact_gap: distance at which contacts are generated ahead of touching [m].
        touch_tolerance: a contact counts as touching when the surfaces are closer than this [m].
        sample_period: time between contact and trajectory samples [s]; a whole number of steps, and the
            episode a whole number of samples (so a sample means the same instant at every ``dt``).
        max_contact_points: contact points kept per action (farthest-point reduction).
        solver_iterations: Gauss-Seidel iterations of the Steel solver.
        gravity: gravitational acceleration along -z [m/s^2].
    """

    dt: float = option(
        0.004, help="time step [s]; the sample period must be a whole number of steps", minimum=0, exclusive_minimum=True
    )
    move_time: float = option(0.5, help="duration of each action's motion [s]", minimum=0, exclusive_minimum=True)
    hold_time: float = option(0.5, help="hold after the motion [s]", minimum=0)
    linear_stiffness: float = 100.0
    linear_damping: float = 10.0
    angular_stiffness: float = 10.0
    angular_damping: float = 3.0
    referrant_mass: float = 0.5
    friction: float = 0.5
    point_friction: bool = True
    contact_gap: float = 0.005
    touch_tolerance: float = 0.001
    sample_period: float = 0.1
    max_contact_points: int = 16
    solver_iterations: int = 12
    gravity: float = 9.81

    def __post_init__(self) -> None:
        for name in ("dt", "move_time", "linear_stiffness", "angular_stiffness", "referrant_mass"):
            positive(f"physics.{name}", getattr(self, name))
        for name in ("hold_time", "linear_damping", "angular_damping", "friction", "contact_gap", "touch_tolerance", "gravity"):
            non_negative(f"physics.{name}", getattr(self, name))
        for name in ("max_contact_points", "solver_iterations"):
            positive_int(f"physics.{name}", getattr(self, name))
        if not isinstance(self.point_friction, bool):
            raise ValueError(f"physics.point_friction must be true or false, got {self.point_friction!r}")
        positive("physics.sample_period", self.sample_period)
        self._check_steps()
        ratio = self.sample_period / self.dt
        # A relative tolerance: 0.1 / 0.004 is 25.000000000000004 in floating point.
        if self.sample_steps < 1 or abs(ratio - self.sample_steps) > 1e-6 * max(ratio, 1.0):
            raise ValueError(f"physics.sample_period ({self.sample_period} s) must be a whole number of steps of dt {self.dt} s")
        if self.steps % self.sample_steps:
            raise ValueError(
                f"physics.sample_period: the episode ({self.steps} steps of {self.dt} s) must be a whole number of "
                f"sample periods ({self.sample_steps} steps)"
            )

    def _check_steps(self) -> None:
        """Refuse a ``dt`` too large for the motion (too few steps follow no path: at ``dt`` = 2 s an action
        has no step at all) or so small that an action takes more than ``MAX_STEPS`` steps."""
        if self.move_steps < MIN_MOVE_STEPS:
            raise ValueError(
                f"physics.dt ({self.dt} s) is too large: the {self.move_time} s motion of an action needs at least "
                f"{MIN_MOVE_STEPS} steps (dt <= {self.move_time / MIN_MOVE_STEPS:g} s, or a longer physics.move_time)"
            )
        if self.steps > MAX_STEPS:
            raise ValueError(
                f"physics.dt ({self.dt} s) is too small for actions of {self.move_time + self.hold_time} s (move_time + "
                f"hold_time): {self.steps:,} steps each, at most {MAX_STEPS:,}"
            )

    @property
    def steps(self) -> int:
        """Steps of one action's rollout."""
        return round((self.move_time + self.hold_time) / self.dt)

    @property
    def move_steps(self) -> int:
        return round(self.move_time / self.dt)

    @property
    def sample_steps(self) -> int:
        """Steps between two samples: ``sample_period / dt``."""
        return round(self.sample_period / self.dt)

    @property
    def samples(self) -> int:
        """Contact and trajectory samples per action, the last at the end of the hold."""
        return self.steps // self.sample_steps

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PhysicsConfig:
        """A config from :func:`dataclasses.asdict` output, also of datasets written before ``sample_period``
        and ``point_friction`` existed: those sampled every ``sample_every`` steps and used friction patches."""
        data = dict(data)
        if "sample_every" in data and "sample_period" not in data:
            data["sample_period"] = data.pop("sample_every") * data.get("dt", cls.dt)
            data.setdefault("point_friction", False)
        return cls(**data)


@dataclass(frozen=True)
class MultiBodyPhysics:
    """Several free bodies on a table under gravity, and optionally a tool on the virtual robot.

    The engine, the solver and the contact settings are the pair simulator's (:class:`PhysicsConfig`);
    what differs is said here.

    Attributes:
        dt: time step [s].
        gravity: gravitational acceleration along -z [m/s^2].
        friction: Coulomb friction coefficient of every shape, the table's too.
        contact_gap: distance at which contacts are generated ahead of touching [m].
        table_height: z of the table plane [m] (an infinite plane), or None for no table.
        solver_iterations: Gauss-Seidel iterations of the Steel solver.
        point_friction: Steel's point friction instead of friction patches. Off by default, unlike the
            pair simulator's: stacked blocks need static friction that holds without creep, which is what
            patches give (an offset block on another creeps 0.3 to 2 mm in 2 s with point friction,
            under 0.1 mm with patches), while nothing here depends on the sideways tilt that decided the
            pair simulator's choice.
        sample_period: time between samples of the body poses [s], a whole number of steps.
        density: density of the bodies [kg/m^3] unless a body says otherwise (wood: 500-700).
        tool_mass: mass of a driven tool [kg]; the robot carries its weight.
        tool_linear_gains: (stiffness [N/m], damping [N s/m]) of the tool's prismatic drives; stiffer than
            the pair simulator's virtual robot (a sweep pushes several objects, whose friction the paper's
            100 N/m would turn into centimetres of lag), critically damped for ``tool_mass``.
        tool_angular_gains: (stiffness [N m/rad], damping [N m s/rad]) of its revolute drives.
        tool_contact_rows: constraint rows of the tool (Steel's per-articulation limit): a sweep pushing six
            objects needs about 40, more than Steel's default 32.
        body_contact_rows: constraint rows of a world's free bodies (Steel's limit): bodies of many boxes
            (Real2Sim's voxel bodies) needed up to 3305 (sweeps of several sensed objects), more than
            Steel's default 512; rows past the limit are dropped with a warning.
    """

    dt: float = 0.004
    gravity: float = 9.81
    friction: float = 0.5
    contact_gap: float = 0.005
    table_height: float | None = 0.0
    solver_iterations: int = 16
    point_friction: bool = False
    sample_period: float = 0.1
    density: float = 600.0
    tool_mass: float = 1.0
    tool_linear_gains: tuple[float, float] = (2000.0, 90.0)
    tool_angular_gains: tuple[float, float] = (200.0, 10.0)
    tool_contact_rows: int = 128
    body_contact_rows: int = 6144

    def __post_init__(self) -> None:
        for name in ("dt", "sample_period", "density", "tool_mass"):
            positive(f"multibody.{name}", getattr(self, name))
        for name in ("gravity", "friction", "contact_gap"):
            non_negative(f"multibody.{name}", getattr(self, name))
        if self.table_height is not None and not math.isfinite(self.table_height):
            raise ValueError(f"multibody.table_height must be finite or None, got {self.table_height!r}")
        positive_int("multibody.solver_iterations", self.solver_iterations)
        positive_int("multibody.tool_contact_rows", self.tool_contact_rows)
        positive_int("multibody.body_contact_rows", self.body_contact_rows)
        for name in ("tool_linear_gains", "tool_angular_gains"):
            gains = tuple(getattr(self, name))
            if len(gains) != 2:
                raise ValueError(f"multibody.{name} must be (stiffness, damping), got {gains!r}")
            object.__setattr__(
                self, name, (positive(f"multibody.{name}[0]", gains[0]), non_negative(f"multibody.{name}[1]", gains[1]))
            )
        self.steps_of("multibody.sample_period", self.sample_period)

    @property
    def sample_steps(self) -> int:
        """Steps between two samples."""
        return round(self.sample_period / self.dt)

    def steps_of(self, name: str, seconds: float) -> int:
        """``seconds`` as a whole number of sample periods, in steps; raises ``ValueError`` naming ``name``."""
        periods = seconds / self.sample_period
        if seconds < 0 or abs(periods - round(periods)) > 1e-6 * max(periods, 1.0):
            raise ValueError(f"{name} ({seconds} s) must be a whole number >= 0 of sample periods ({self.sample_period} s)")
        steps = self.sample_period / self.dt
        if abs(steps - round(steps)) > 1e-6 * max(steps, 1.0):
            raise ValueError(f"multibody.sample_period ({self.sample_period} s) must be a whole number of steps of {self.dt} s")
        return round(periods) * round(steps)


@dataclass(frozen=True)
class RecordConfig:
    """One ``relsim record`` run. ``seed`` and the scene index determine every scene.

    Attributes:
        scenes: number of scenes.
        seed: master seed.
        worlds: scenes simulated together in one batch (one physics world each).
        scene: scene sampling; actions: the actions; physics: the simulation.
        trajectories: also record the referrant's pose (anchor frame) every ``physics.sample_period``.
    """

    scenes: int = option(1000, help="number of scenes", minimum=1, maximum=MAX_SCENES)
    seed: int = option(0, help="master seed; scene i depends only on (seed, i)", minimum=0)
    worlds: int = option(
        256,
        help="scenes simulated together, one world each; never dependent on this machine, so that the file is the same "
        "everywhere",
        minimum=1,
        maximum=MAX_WORLDS,
        default_text=f"{DEFAULT_WORLDS['cuda']} on cuda; on cpu {DEFAULT_WORLDS['cpu']}, or fewer so that there are "
        f"{CPU_BATCHES} batches",
    )
    scene: SceneConfig = field(default_factory=SceneConfig)
    actions: ActionConfig = field(default_factory=ActionConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    trajectories: bool = option(
        False, help=f"also record the referrant pose (anchor frame) every {PhysicsConfig.sample_period} s (the contact samples')"
    )

    def __post_init__(self) -> None:
        positive_int("scenes", self.scenes)
        positive_int("worlds", self.worlds)
        for name, most in (("scenes", MAX_SCENES), ("worlds", MAX_WORLDS)):
            if getattr(self, name) > most:
                raise ValueError(f"{name} must be at most {most:,}, got {getattr(self, name):,}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RecordConfig:
        try:
            return cls(
                scenes=data["scenes"],
                seed=data["seed"],
                worlds=data["worlds"],
                scene=SceneConfig.from_dict(data["scene"]),
                actions=ActionConfig.from_dict(data["actions"]),
                physics=PhysicsConfig.from_dict(data["physics"]),
                trajectories=data["trajectories"],
            )
        except (KeyError, TypeError) as error:
            raise ValueError(f"not a relsim record config: {error}") from None

    def batches(self) -> list[range]:
        """Scene index ranges of the batches; fixed by (scenes, worlds) so that a resumed run repeats them."""
        return [range(start, min(start + self.worlds, self.scenes)) for start in range(0, self.scenes, self.worlds)]


#: Starting points of ``relsim record --preset``: "relations" (the defaults: the placement mix, thin and turned
#: objects, the release action) and "paper" (the paper's sampling: the near/uniform mix, every dimension in
#: ``size_range``, an unturned anchor, pushes only), which is what every dataset before them was made with.
RECORD_PRESETS: dict[str, RecordConfig] = {
    "relations": RecordConfig(),
    "paper": RecordConfig(
        scene=SceneConfig(placement="mixed", thin_fraction=0.0, turned_fraction=0.0), actions=ActionConfig(release=False)
    ),
}
