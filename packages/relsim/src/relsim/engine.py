"""The simulation engine that relsim's simulators share: Newton's Steel solver stepping many worlds of one
model, one scene per world.

A simulator builds a model with the helpers here (shapes of every kind, compound bodies, the virtual
robot's D6 drive), then hands it to :class:`Engine`, which owns the solver, the collision pipeline, the
states and the step counter, resets every world to the model's initial joint state, and advances one
sample period at a time: a step (the caller's drive kernels, collision, solve) from each of the two
states is captured once as a warp graph and replayed, on the CPU and on CUDA.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from relvox import Cuboid, Cylinder, Knife, MeshShape, Pose, Shape, Sphere
from relvox.pose import quaternion_from_rotation
from relvox.warp_support import init_warp


@functools.cache
def warp_and_newton() -> tuple[Any, Any]:
    """warp (initialised quietly) and newton, imported on first use."""
    wp = init_warp("cpu")
    import newton

    _share_narrow_phase_kernels()
    return wp, newton


def _share_narrow_phase_kernels() -> None:
    """Make Newton's narrow phase reuse its kernels across collision pipelines.

    ``NarrowPhase`` builds its kernels anew, from factories, for every ``CollisionPipeline``; warp then
    hashes and loads each new kernel at its first launch: about 0.2 s a model on one CPU core, most of a
    task batch's model build. A factory's kernel depends only on its arguments (warp names the kernel's
    module after them), so each factory keeps the kernel it made for the same arguments. Newton without
    this module layout is left as it is.
    """
    try:
        from newton._src.geometry import narrow_phase
    except ImportError:
        return
    for name, factory in list(vars(narrow_phase).items()):
        if name.lstrip("_").startswith("create_") and inspect.isfunction(factory) and not hasattr(factory, "made"):
            setattr(narrow_phase, name, _keeping_what_it_made(factory))


def _keeping_what_it_made(factory: Callable[..., Any]) -> Callable[..., Any]:
    """``factory``, returning what it made before for equal (hashable) arguments."""
    made: dict[Any, Any] = {}

    @functools.wraps(factory)
    def reuse(*args: Any, **kwargs: Any) -> Any:
        key = (args, tuple(sorted(kwargs.items())))
        try:
            return made[key]
        except TypeError:  # an unhashable argument: nothing to reuse
            return factory(*args, **kwargs)
        except KeyError:
            made[key] = factory(*args, **kwargs)
            return made[key]

    reuse.made = made  # type: ignore[attr-defined]
    return reuse


@functools.cache
def kernels() -> Any:
    """The module of relsim's warp kernels (``relsim._kernels``), imported once warp is initialised."""
    warp_and_newton()
    from relsim import _kernels

    return _kernels


def check_device(device: str) -> None:
    """Raise ``ValueError`` unless ``device`` is "cpu" or a CUDA device warp sees."""
    wp, _ = warp_and_newton()
    if device != "cpu" and (not device.startswith("cuda") or wp.get_cuda_device_count() == 0):
        raise ValueError(f"device {device!r} is not available (warp sees {wp.get_cuda_device_count()} CUDA devices)")


def transform(pose: Pose) -> Any:
    """A warp transform of a relvox pose."""
    wp, _ = warp_and_newton()
    return wp.transform(wp.vec3(*pose.position), wp.quat(*quaternion_from_rotation(pose.rotation)))


def new_builder(*, gravity: float) -> Any:
    """A Newton model builder with gravity ``gravity`` [m/s^2] along -z."""
    _, newton = warp_and_newton()
    return newton.ModelBuilder(gravity=(0.0, 0.0, -gravity))


def shape_config(*, friction: float, contact_gap: float, density: float = 0.0) -> Any:
    """Shape settings: Coulomb ``friction``, contacts generated ``contact_gap`` [m] ahead of touching, no
    restitution, and ``density`` [kg/m^3] (0: the body's mass is given explicitly)."""
    _, newton = warp_and_newton()
    return newton.ModelBuilder.ShapeConfig(mu=friction, gap=contact_gap, density=density, restitution=0.0)


def add_shape(builder: Any, body: int, shape: Shape, pose: Pose | None, cfg: Any) -> int:
    """Add ``shape`` to ``body`` (-1: static, in the current world) at ``pose`` in the body frame; returns
    the (first) shape index. Cuboids, cylinders and spheres are Newton primitives; a knife is its two
    boxes; a :class:`relvox.MeshShape` becomes a triangle mesh."""
    if isinstance(shape, Knife):
        frame = pose if pose is not None else Pose.identity()
        indices = [add_shape(builder, body, box, box_pose, cfg) for box, box_pose in shape.posed_boxes(frame)]
        return indices[0]
    xform = None if pose is None else transform(pose)
    if isinstance(shape, Cuboid):
        hx, hy, hz = (0.5 * s for s in shape.size)
        return builder.add_shape_box(body, xform=xform, hx=hx, hy=hy, hz=hz, cfg=cfg)
    if isinstance(shape, Cylinder):
        return builder.add_shape_cylinder(body, xform=xform, radius=shape.radius, half_height=0.5 * shape.height, cfg=cfg)
    if isinstance(shape, Sphere):
        return builder.add_shape_sphere(body, xform=xform, radius=shape.radius, cfg=cfg)
    if isinstance(shape, MeshShape):
        _, newton = warp_and_newton()
        mesh = newton.Mesh(shape.vertices.astype(np.float32), shape.faces.astype(np.int32).ravel())
        return builder.add_shape_mesh(body, xform=xform, mesh=mesh, cfg=cfg)
    raise ValueError(f"relsim simulates cuboids, cylinders, spheres, knives and meshes, got {shape.kind!r}")


@functools.cache
def _free_axes() -> tuple[Any, ...]:
    """The six unlimited, undriven axes of a free joint (x, y, z linear, then angular), made once: Newton
    makes them anew for every free joint, normalising each axis with warp's Python-scope operators,
    about a third of a task batch's model build on the host. ``add_joint`` reads their values and keeps
    none of them but the axis vector, which nothing writes."""
    _, newton = warp_and_newton()
    unit = (newton.Axis.X, newton.Axis.Y, newton.Axis.Z)
    return tuple(newton.ModelBuilder.JointDofConfig.create_unlimited(axis) for axis in (*unit, *unit))


def add_free_body(
    builder: Any,
    *,
    xform: Any,
    mass: float = 0.0,
    com: tuple[float, float, float] | None = None,
    inertia: np.ndarray | None = None,
    label: str | None = None,
) -> int:
    """A body at the warp transform ``xform`` on a free joint to the world, in an articulation of its own:
    what ``ModelBuilder.add_body`` makes (``mass`` [kg], ``com`` [m] in the body frame, (3, 3)
    ``inertia`` [kg m^2] about the centre of mass; 0 and None leave them to the shapes), with the free
    joint's axes made once (:func:`_free_axes`). Returns the body's index."""
    _, newton = warp_and_newton()
    axes = _free_axes()
    body = builder.add_link(xform=xform, com=com, inertia=inertia, mass=mass, label=label)
    joint = builder.add_joint(
        newton.JointType.FREE,
        -1,
        body,
        label=f"{label}_free_joint" if label else None,
        linear_axes=list(axes[:3]),
        angular_axes=list(axes[3:]),
    )
    # A free joint to the world with identity anchors: its coordinates are the body's pose (position, xyzw).
    start = builder.joint_q_start[joint]
    builder.joint_q[start : start + 7] = list(xform)
    builder.add_articulation([joint], label=f"{label}_articulation" if label else None)
    return body


def add_driven_body(
    builder: Any,
    *,
    pose: Pose,
    mass: float,
    inertia: np.ndarray,
    linear_gains: tuple[float, float],
    angular_gains: tuple[float, float],
) -> tuple[int, int]:
    """The virtual robot: a body at ``pose`` on a D6 joint to the world whose six drives are springs and
    dampers ((stiffness [N/m], damping [N s/m]) linear, (stiffness [N m/rad], damping [N m s/rad])
    angular) about the initial pose. Joint axes are world axes at the initial position; the child frame
    carries the initial turn, so joint coordinates 0 are the initial pose. Returns (body, joint)."""
    wp, newton = warp_and_newton()

    def dof(axis: Any, gains: tuple[float, float]) -> Any:
        return newton.ModelBuilder.JointDofConfig(axis=axis, target_ke=gains[0], target_kd=gains[1])

    axes = (newton.Axis.X, newton.Axis.Y, newton.Axis.Z)
    quaternion = quaternion_from_rotation(pose.rotation)
    body = builder.add_link(
        xform=wp.transform(wp.vec3(*pose.position), wp.quat(*quaternion)),
        mass=mass,
        inertia=wp.mat33(*np.asarray(inertia, dtype=np.float64).ravel()),
        lock_inertia=True,
    )
    joint = builder.add_joint_d6(
        -1,
        body,
        linear_axes=[dof(a, linear_gains) for a in axes],
        angular_axes=[dof(a, angular_gains) for a in axes],
        parent_xform=wp.transform(wp.vec3(*pose.position), wp.quat_identity()),
        child_xform=wp.transform(wp.vec3(0.0, 0.0, 0.0), wp.quat_inverse(wp.quat(*quaternion))),
    )
    builder.add_articulation([joint])
    return body, joint


class StepSettings(Protocol):
    """What :class:`Engine` reads of a simulation's settings (:class:`relsim.config.PhysicsConfig`,
    :class:`relsim.multibody.MultiBodyPhysics`)."""

    @property
    def dt(self) -> float: ...
    @property
    def sample_steps(self) -> int: ...
    @property
    def solver_iterations(self) -> int: ...
    @property
    def point_friction(self) -> bool: ...


class Engine:
    """Steel on a finalized model: reset, and advance one sample period of ``sample_steps`` steps.

    Args:
        model: the finalized Newton model (all worlds).
        physics: its ``dt`` (time step [s]), ``sample_steps`` (steps per :meth:`advance`),
            ``solver_iterations`` (Gauss-Seidel iterations) and ``point_friction`` (Steel's point friction
            instead of friction patches, see :class:`relsim.config.PhysicsConfig`).
        before_step: launches the caller's kernels before every step (drive targets); it is captured in
            the graph, so it must only launch kernels on arrays that live as long as the engine.
        articulation_rows: constraint rows per articulation (Steel's ``articulation_constraint_max``): a
            driven body touching many objects at once needs more than the default 32.
        free_body_rows: constraint rows of the free bodies of a world (Steel's ``free_body_constraint_max``):
            bodies made of many boxes (Real2Sim's voxel bodies) touch in many places at once.
        rigid_contact_max: contact capacity of the collision pipeline (default: Newton's estimate).
        device: warp device; use_graph: replay each step from a warp graph (off for debugging).
    """

    def __init__(
        self,
        model: Any,
        physics: StepSettings,
        *,
        device: str,
        use_graph: bool = True,
        before_step: Callable[[Engine], None] | None = None,
        articulation_rows: int = 32,
        free_body_rows: int = 512,
        rigid_contact_max: int | None = None,
    ) -> None:
        wp, newton = warp_and_newton()
        self.wp, self.model, self.device = wp, model, device
        self.dt, self.sample_steps, self.before_step = physics.dt, physics.sample_steps, before_step
        self.solver = newton.solvers.SolverSteel(
            model,
            iterations=physics.solver_iterations,
            friction_anchor_beta=0.0 if physics.point_friction else None,
            articulation_constraint_max=articulation_rows,
            free_body_constraint_max=free_body_rows,
        )
        self.pipeline = newton.CollisionPipeline(model, deterministic=True, rigid_contact_max=rigid_contact_max)
        self.contacts = self.pipeline.contacts()
        self.states = [model.state(), model.state()]
        self.control = model.control()
        self.step_counter = wp.zeros(1, dtype=int, device=device)
        self.shape_world = model.shape_world.numpy()
        # One graph per step, from each of the two states: capturing costs Python work per launch (on the
        # CPU about ten replays of what it records), so two steps are captured, not a whole period.
        self.graphs: list[Any] = []
        if use_graph:
            self.reset()
            for k in range(min(2, self.sample_steps)):
                with wp.ScopedCapture(device=device) as capture:
                    self._step(k)
                self.graphs.append(capture.graph)

    def carry_weight(self, dofs: np.ndarray, weight: float) -> np.ndarray:
        """The robot carries ``weight`` [N] of each driven body: an upward force on the z axis of the (N,)
        prismatic ``dofs`` of their drives (the x, y, z axes first), for every step from now on; returns the
        (joint_dof_count,) float32 joint forces set."""
        joint_f = np.zeros(self.model.joint_dof_count, dtype=np.float32)
        joint_f[np.asarray(dofs) + 2] = weight
        self.control.joint_f.assign(joint_f)
        return joint_f

    def _step(self, k: int) -> None:
        """Step ``k`` of a period: from ``states[k % 2]`` to the other state."""
        current, following = self.states[k % 2], self.states[(k + 1) % 2]
        if self.before_step is not None:
            self.before_step(self)
        self.pipeline.collide(current, self.contacts)
        self.solver.step(current, following, self.control, self.contacts, self.dt)
        self.wp.launch(kernels().advance, dim=1, inputs=[self.step_counter], device=self.device)

    def _newest_first(self) -> None:
        """After an odd number of steps the newest state is ``states[1]``: copy it to ``states[0]``."""
        if self.sample_steps % 2:
            last, first = self.states[1], self.states[0]
            for name in ("joint_q", "joint_qd", "body_q", "body_qd"):
                self.wp.copy(getattr(first, name), getattr(last, name))

    def reset(self) -> None:
        """Every world back to the model's initial joint coordinates, at rest, step counter 0."""
        _, newton = warp_and_newton()
        state = self.states[0]
        self.wp.copy(state.joint_q, self.model.joint_q)
        state.joint_qd.zero_()
        newton.eval_fk(self.model, state.joint_q, state.joint_qd, state)
        self.solver.reset(state)
        self.step_counter.zero_()

    def advance(self) -> None:
        """One sample period; ends with the newest state in ``states[0]``."""
        for k in range(self.sample_steps):
            if self.graphs:
                self.wp.capture_launch(self.graphs[k % 2])
            else:
                self._step(k)
        self._newest_first()

    def body_q(self) -> np.ndarray:
        """(bodies, 7) float64 poses now: position [m], quaternion x y z w."""
        return self.states[0].body_q.numpy().astype(np.float64)


def check_finite(body_q: np.ndarray, body_world: np.ndarray, scene_indices: Sequence[int]) -> None:
    """Raise ``FloatingPointError`` naming the scenes whose bodies hold NaN or inf."""
    if not np.all(np.isfinite(body_q)):
        worlds = sorted({int(body_world[i]) for i in np.flatnonzero(~np.isfinite(body_q).all(axis=1))})
        raise FloatingPointError(f"the simulation diverged (NaN) in scenes {[scene_indices[w] for w in worlds]}")
