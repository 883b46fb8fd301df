"""Plain dataclass configurations of relsim, with the paper's numbers as defaults.

Every config converts to and from a JSON-compatible dict (stored in each dataset's metadata), so a
dataset says exactly how it was made.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

from relvox.checks import non_negative, positive, positive_int, probability
from relvox.shapes import PRIMITIVE_KINDS

Placement = Literal["uniform", "near", "mixed"]


def _check_range(name: str, value: tuple[float, float], *, low: float = 0.0) -> tuple[float, float]:
    if len(value) != 2 or not all(math.isfinite(v) for v in value) or value[0] < low or value[1] < value[0]:
        raise ValueError(f"{name} must be (low, high) with {low} <= low <= high, got {value!r}")
    return (float(value[0]), float(value[1]))


@dataclass(frozen=True)
class SceneConfig:
    """How anchor/referrant pairs are drawn.

    Attributes:
        kinds: shape kinds of both objects (cuboid, cylinder, sphere).
        size_range: every dimension (edge, diameter, height) uniform in this range [m].
        max_distance: the referrant centre lies within this distance of the anchor centre [m].
        yaw_range: the referrant turns about z by U[-yaw_range, yaw_range] [rad]; it stays upright.
        placement: "uniform" in the ball of ``max_distance``; "near": a surface gap U[0, ``near_gap``]
            from the anchor along a random direction; "mixed": "near" with probability ``near_fraction``.
        near_gap: largest gap of near placements [m].
        near_fraction: share of near placements in the mixed mode.
    """

    kinds: tuple[str, ...] = PRIMITIVE_KINDS
    size_range: tuple[float, float] = (0.04, 0.20)
    max_distance: float = 0.5
    yaw_range: float = math.pi / 6
    placement: Placement = "mixed"
    near_gap: float = 0.05
    near_fraction: float = 0.7

    def __post_init__(self) -> None:
        unknown = [k for k in self.kinds if k not in PRIMITIVE_KINDS]
        if unknown or not self.kinds:
            raise ValueError(f"scene.kinds must be a non-empty subset of {list(PRIMITIVE_KINDS)}, got {list(self.kinds)}")
        object.__setattr__(self, "kinds", tuple(self.kinds))
        object.__setattr__(self, "size_range", _check_range("scene.size_range", tuple(self.size_range), low=1e-3))
        positive("scene.max_distance", self.max_distance)
        if not 0 <= self.yaw_range <= math.pi:
            raise ValueError(f"scene.yaw_range must be in [0, pi], got {self.yaw_range!r}")
        if self.placement not in ("uniform", "near", "mixed"):
            raise ValueError(f"scene.placement must be 'uniform', 'near' or 'mixed', got {self.placement!r}")
        non_negative("scene.near_gap", self.near_gap)
        probability("scene.near_fraction", self.near_fraction)


@dataclass(frozen=True)
class ActionConfig:
    """The perturbation actions of every scene.

    Attributes:
        directions: 18 (6 axes + 12 planar diagonals, the paper) or 26 (+ the 8 3-D diagonals, the authors' code).
        magnitude_range: the scene's fixed action magnitude is uniform in this range [m].
        adaptive: add one adaptive action per direction, of magnitude = the distance between the centres.
    """

    directions: int = 18
    magnitude_range: tuple[float, float] = (0.05, 0.20)
    adaptive: bool = True

    def __post_init__(self) -> None:
        if self.directions not in (18, 26):
            raise ValueError(f"actions.directions must be 18 or 26, got {self.directions!r}")
        object.__setattr__(
            self, "magnitude_range", _check_range("actions.magnitude_range", tuple(self.magnitude_range), low=1e-4)
        )

    @property
    def per_scene(self) -> int:
        """Actions (independent rollouts) per scene."""
        return self.directions * (2 if self.adaptive else 1)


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
        contact_gap: distance at which contacts are generated ahead of touching [m].
        touch_tolerance: a contact counts as touching when the surfaces are closer than this [m].
        sample_every: steps between contact and trajectory samples.
        max_contact_points: contact points kept per action (farthest-point reduction).
        solver_iterations: Gauss-Seidel iterations of the Steel solver.
        gravity: gravitational acceleration along -z [m/s^2].
    """

    dt: float = 0.004
    move_time: float = 0.5
    hold_time: float = 0.5
    linear_stiffness: float = 100.0
    linear_damping: float = 10.0
    angular_stiffness: float = 10.0
    angular_damping: float = 3.0
    referrant_mass: float = 0.5
    friction: float = 0.5
    contact_gap: float = 0.005
    touch_tolerance: float = 0.001
    sample_every: int = 25
    max_contact_points: int = 16
    solver_iterations: int = 12
    gravity: float = 9.81

    def __post_init__(self) -> None:
        for name in ("dt", "move_time", "linear_stiffness", "angular_stiffness", "referrant_mass"):
            positive(f"physics.{name}", getattr(self, name))
        for name in ("hold_time", "linear_damping", "angular_damping", "friction", "contact_gap", "touch_tolerance", "gravity"):
            non_negative(f"physics.{name}", getattr(self, name))
        for name in ("sample_every", "max_contact_points", "solver_iterations"):
            positive_int(f"physics.{name}", getattr(self, name))
        if self.steps % self.sample_every:
            raise ValueError(
                f"physics: the episode's {self.steps} steps must be a multiple of sample_every ({self.sample_every})"
            )

    @property
    def steps(self) -> int:
        """Steps of one action's rollout."""
        return round((self.move_time + self.hold_time) / self.dt)

    @property
    def move_steps(self) -> int:
        return round(self.move_time / self.dt)


@dataclass(frozen=True)
class RecordConfig:
    """One ``relsim record`` run. ``seed`` and the scene index determine every scene.

    Attributes:
        scenes: number of scenes.
        seed: master seed.
        worlds: scenes simulated together in one batch (one physics world each).
        scene: scene sampling; actions: the actions; physics: the simulation.
        trajectories: also record the referrant's pose every ``sample_every`` steps.
    """

    scenes: int = 1000
    seed: int = 0
    worlds: int = 256
    scene: SceneConfig = field(default_factory=SceneConfig)
    actions: ActionConfig = field(default_factory=ActionConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    trajectories: bool = False

    def __post_init__(self) -> None:
        positive_int("scenes", self.scenes)
        positive_int("worlds", self.worlds)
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
                scene=SceneConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data["scene"].items()}),
                actions=ActionConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data["actions"].items()}),
                physics=PhysicsConfig(**data["physics"]),
                trajectories=data["trajectories"],
            )
        except (KeyError, TypeError) as error:
            raise ValueError(f"not a relsim record config: {error}") from None

    def batches(self) -> list[range]:
        """Scene index ranges of the batches; fixed by (scenes, worlds) so that a resumed run repeats them."""
        return [range(start, min(start + self.worlds, self.scenes)) for start in range(0, self.scenes, self.worlds)]
