"""Multi-body scenes: free bodies on a table under gravity, static obstacles, and a tool on the virtual robot.

Each scene is one world of a Newton model, many per launch, stepped by :mod:`relsim.engine` (Steel, the
graph-captured sample period) on the CPU or CUDA. A body is one or more parts of one density; a tool on a D6
drive rests ``delay`` [s], then follows a minimum-jerk path by its displacement [m] and holds.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from relsim.config import MultiBodyPhysics
from relsim.engine import (
    Engine,
    add_driven_body,
    add_free_body,
    add_shape,
    check_device,
    check_finite,
    kernels,
    new_builder,
    shape_config,
    transform,
    warp_and_newton,
)
from relsim.inertia import mass_properties
from relvox import Pose, SceneObject
from relvox.checks import finite_array, positive
from relvox.scene import transformed_bounds


@dataclass(frozen=True)
class RigidBody:
    """A free body: ``parts`` (shapes posed in the world frame) moving as one, of uniform ``density``.

    The body frame is the first part's frame; mass, centre of mass and inertia follow from the parts'
    volumes (give disjoint parts: overlapping ones count twice). ``density`` None takes the physics
    config's.
    """

    parts: tuple[SceneObject, ...]
    density: float | None = None
    name: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "parts", tuple(self.parts))
        if not self.parts or not all(isinstance(p, SceneObject) for p in self.parts):
            raise ValueError("a rigid body needs at least one part, each a relvox SceneObject")
        if self.density is not None:
            positive("body.density", self.density)

    @classmethod
    def of(cls, obj: SceneObject, *, density: float | None = None) -> RigidBody:
        """A body of one part."""
        return cls((obj,), density, obj.name)

    @property
    def pose(self) -> Pose:
        """The body frame in the world: the first part's pose."""
        return self.parts[0].pose

    def world_bounds(self) -> np.ndarray:
        """(2, 3) world axis-aligned bounds of all parts [m]."""
        bounds = np.stack([p.world_bounds() for p in self.parts])
        return np.stack([bounds[:, 0].min(axis=0), bounds[:, 1].max(axis=0)])


@dataclass(frozen=True)
class DrivenTool:
    """A tool (``parts`` posed in the world) held by the virtual robot, which moves it by ``displacement``
    (world frame [m]) once the simulation's delay has passed."""

    parts: tuple[SceneObject, ...]
    displacement: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "parts", tuple(self.parts))
        if not self.parts:
            raise ValueError("a tool needs at least one part")
        object.__setattr__(self, "displacement", finite_array("tool.displacement", self.displacement, (3,)))


@dataclass(frozen=True)
class MultiBodyScene:
    """One world: free ``bodies``, ``fixed`` static shapes (world frame) and an optional ``tool``."""

    index: int
    bodies: tuple[RigidBody, ...]
    fixed: tuple[SceneObject, ...] = ()
    tool: DrivenTool | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "bodies", tuple(self.bodies))
        object.__setattr__(self, "fixed", tuple(self.fixed))


@dataclass(frozen=True)
class MultiBodyResult:
    """What happened in one world.

    Attributes:
        times: (T,) sample times [s] (every sample period, the last at the end).
        initial: (B, 7) body poses at t = 0 (position [m], quaternion x y z w), in the scene's body order.
        poses: (T, B, 7) body poses at every sample.
        tool: (T, 7) the tool's pose at every sample, or None without a tool.
    """

    times: np.ndarray
    initial: np.ndarray
    poses: np.ndarray
    tool: np.ndarray | None = field(default=None)

    @property
    def final(self) -> np.ndarray:
        """(B, 7) body poses at the end."""
        return self.poses[-1]

    def displacement(self) -> np.ndarray:
        """(T, B) distance of each body's origin from where it started, at every sample [m]."""
        return np.linalg.norm(self.poses[:, :, :3] - self.initial[None, :, :3], axis=-1)

    def largest_displacement(self, *, until: float | None = None) -> np.ndarray:
        """(B,) the largest distance each body's origin moved from its start, over the samples up to
        time ``until`` [s] (default: all) [m]; zeros for a scene without bodies."""
        moved = self.displacement()
        if until is not None:
            moved = moved[self.times <= until + 1e-9]
        return moved.max(axis=0) if moved.size else np.zeros(moved.shape[1])


def _box_inertia(bounds: np.ndarray, mass: float) -> np.ndarray:
    a, b, c = bounds[1] - bounds[0]
    return np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * mass / 12.0


class MultiBodySimulator:
    """Simulates batches of multi-body scenes, one scene per world.

    Args:
        physics: the simulation settings.
        device: warp device, "cpu" or "cuda:N".
        use_graph: capture each sample period as a warp graph (faster; off for debugging).
    """

    def __init__(self, physics: MultiBodyPhysics | None = None, *, device: str = "cpu", use_graph: bool = True) -> None:
        self.physics = physics if physics is not None else MultiBodyPhysics()
        self.device = device
        self.use_graph = use_graph
        #: Seconds of the last batch: "build" (model, solver, graph capture) and "step".
        self.last_seconds: dict[str, float] = {}
        #: The same, summed over every batch this simulator ran.
        self.total_seconds: dict[str, float] = {"build": 0.0, "step": 0.0}
        check_device(device)

    def simulate(
        self, scenes: Sequence[MultiBodyScene], *, duration: float, delay: float = 0.0, move_time: float = 1.0
    ) -> list[MultiBodyResult]:
        """Run every scene for ``duration`` seconds; tools rest ``delay`` seconds, then move over ``move_time``.

        ``duration`` and ``delay`` must be whole numbers of sample periods.
        """
        physics = self.physics
        samples = physics.steps_of("duration", duration) // physics.sample_steps
        if samples < 1:
            raise ValueError(f"duration must cover at least one sample period ({physics.sample_period} s), got {duration}")
        delay_steps = physics.steps_of("delay", delay)
        move_steps = round(positive("move_time", move_time) / physics.dt)
        if not scenes:
            return []
        start = time.perf_counter()
        world = _MultiBodyWorld(scenes, physics, self.device, self.use_graph, delay_steps, move_steps, move_time)
        built = time.perf_counter()
        world.engine.reset()
        history = [world.engine.body_q()]
        for _ in range(samples):
            world.engine.advance()
            history.append(world.engine.body_q())
        poses = np.stack(history)  # (T + 1, all bodies, 7)
        check_finite(poses[-1], world.body_world, [s.index for s in scenes])
        self.last_seconds = {"build": built - start, "step": time.perf_counter() - built}
        for phase, seconds in self.last_seconds.items():
            self.total_seconds[phase] += seconds
        times = np.arange(1, samples + 1) * physics.sample_period
        results = []
        for w, ids in enumerate(world.body_ids):
            tool = world.tool_ids[w]
            results.append(
                MultiBodyResult(
                    times=times,
                    initial=poses[0, ids],
                    poses=poses[1:, ids],
                    tool=None if tool is None else poses[1:, tool],
                )
            )
        return results


class _MultiBodyWorld:
    """The Newton model of one batch of multi-body scenes and its engine."""

    def __init__(
        self,
        scenes: Sequence[MultiBodyScene],
        physics: MultiBodyPhysics,
        device: str,
        use_graph: bool,
        delay_steps: int,
        move_steps: int,
        move_time: float,
    ) -> None:
        wp, _ = warp_and_newton()
        self.wp, self.device = wp, device
        self.delay_steps, self.move_steps, self.move_time = delay_steps, move_steps, move_time
        builder = new_builder(gravity=physics.gravity)
        static_cfg = shape_config(friction=physics.friction, contact_gap=physics.contact_gap)
        if physics.table_height is not None:
            builder.add_ground_plane(height=physics.table_height, cfg=static_cfg)  # shared by every world
        self.body_ids: list[list[int]] = []
        self.tool_ids: list[int | None] = []
        tools: list[tuple[int, np.ndarray]] = []  # (joint, displacement)
        for scene in scenes:
            builder.begin_world()
            for obj in scene.fixed:
                add_shape(builder, -1, obj.shape, obj.pose, static_cfg)
            ids = []
            for body in scene.bodies:
                density = physics.density if body.density is None else body.density
                frame = body.pose
                to_body = frame.inverse()
                # The body frame is the first part's: its pose there is the identity, not a rounded one.
                first, *others = body.parts
                parts = [(first.shape, Pose.identity()), *((p.shape, to_body.compose(p.pose)) for p in others)]
                props = mass_properties(parts, density)
                if props is None:  # a mesh part: the builder integrates the shapes of this density
                    cfg = shape_config(friction=physics.friction, contact_gap=physics.contact_gap, density=density)
                    index = add_free_body(builder, xform=transform(frame), label=body.name)
                else:  # given whole, the shapes add no mass of their own
                    mass, com, inertia = props
                    cfg = static_cfg
                    index = add_free_body(
                        builder, xform=transform(frame), mass=mass, com=tuple(com), inertia=inertia, label=body.name
                    )
                for shape, pose in parts:
                    add_shape(builder, index, shape, pose, cfg)
                ids.append(index)
            self.body_ids.append(ids)
            if scene.tool is None:
                self.tool_ids.append(None)
            else:
                frame = scene.tool.parts[0].pose
                bounds = np.stack(
                    [transformed_bounds(p.shape.local_bounds(), frame.inverse().compose(p.pose)) for p in scene.tool.parts]
                )
                extent = np.stack([bounds[:, 0].min(axis=0), bounds[:, 1].max(axis=0)])
                index, joint = add_driven_body(
                    builder,
                    pose=frame,
                    mass=physics.tool_mass,
                    inertia=_box_inertia(extent, physics.tool_mass),
                    linear_gains=physics.tool_linear_gains,
                    angular_gains=physics.tool_angular_gains,
                )
                for part in scene.tool.parts:
                    add_shape(builder, index, part.shape, frame.inverse().compose(part.pose), static_cfg)
                self.tool_ids.append(index)
                tools.append((joint, scene.tool.displacement))
            builder.end_world()
        model = builder.finalize(device=device)
        self.body_world = model.body_world.numpy()
        self.tool_count = len(tools)
        if tools:
            joints = [joint for joint, _ in tools]
            dof_start = model.joint_qd_start.numpy()[joints].astype(np.int32)
            self.dof_start = wp.array(dof_start, dtype=int, device=device)
            self.coord_start = wp.array(model.joint_q_start.numpy()[joints].astype(np.int32), dtype=int, device=device)
            self.displacement = wp.array(np.array([d for _, d in tools], dtype=np.float32), dtype=wp.vec3, device=device)
        self.engine = Engine(
            model,
            physics,
            device=device,
            use_graph=use_graph,
            before_step=self._drive if tools else None,
            articulation_rows=physics.tool_contact_rows,
            free_body_rows=physics.body_contact_rows,
        )
        if tools:
            self.engine.carry_weight(dof_start, physics.tool_mass * physics.gravity)

    def _drive(self, engine: Engine) -> None:
        drive_targets = kernels().drive_targets
        control = engine.control
        self.wp.launch(
            drive_targets,
            dim=self.tool_count,
            inputs=[
                engine.step_counter,
                self.delay_steps,
                self.move_steps,
                self.move_time,
                self.displacement,
                self.coord_start,
                self.dof_start,
            ],
            outputs=[control.joint_target_q, control.joint_target_qd],
            device=self.device,
        )
