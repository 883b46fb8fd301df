"""Warp-parallel pairwise interactions with Newton's Steel solver: many independent worlds per launch.

Each world holds one scene: the anchor as a static shape and the referrant on a D6 joint to the world,
whose six drives are the paper's virtual robot (prismatic XYZ K = 100 N/m, C = 10 N s/m; revolute XYZ
K = 10 N m/rad, C = 3 N m s/rad). For every action all worlds are reset to their initial state, the
linear drive targets follow a minimum-jerk path to the commanded displacement while a feed-forward
force carries the referrant's weight, and contacts (and trajectory poses) are sampled every
``sample_period`` seconds, whatever the time step. The steps between samples are captured once as a warp
graph and replayed (CPU and CUDA).

Why Steel: on this project's measurements it matched an independent MuJoCo model best (contact stops,
sticking under friction, no visible penetration), while XPBD's drive stiffness depended on its
iteration count and SemiImplicit diverged at these gains (see the relsim README). Friction is Steel's
point friction by default (``PhysicsConfig.point_friction`` says why).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from relsim.config import PhysicsConfig
from relsim.engine import (
    Engine,
    add_driven_body,
    add_shape,
    check_device,
    check_finite,
    kernels,
    new_builder,
    shape_config,
    warp_and_newton,
)
from relsim.scenes import PairScene
from relvox import Cuboid, Cylinder, Grid, Sphere, pair_frame
from relvox.pose import quaternion_from_rotation

#: Pair-grid layout used for the recorded voxel displacement (the paper's 1 cm grid), placed in the pair
#: frame :func:`relvox.pair_frame` of the anchor, the frame of the relation input.
VOXEL_GRID = Grid.centered()


@dataclass(frozen=True)
class Effect:
    """What one action did, all in the anchor frame (the anchor's pose: its position and full rotation)
    unless a name says otherwise.

    Attributes:
        delta_position_world: (3,) change of the referrant centre in the world frame [m].
        delta_position: (3,) the same change in the anchor frame [m].
        delta_rotation: (3,) rotation vector of the referrant's change of orientation, anchor frame [rad].
        voxel_displacement: (3,) int change of the voxel holding the referrant centre, in the 1 cm pair grid
            placed in :func:`relvox.pair_frame` of the anchor (the relation input's frame; for an anchor at
            the world origin without rotation, as sampled scenes have, the anchor frame itself).
        contact: whether the objects touched at any sample.
        contact_points: (K, 3) touching contact points [m], reduced to at most ``max_contact_points``.
        contact_normals: (K, 3) unit normals at those points, from the anchor towards the referrant.
        contact_mean: (3,) mean of all touching contact samples [m] (zeros without contact).
        contact_covariance: (3, 3) covariance of those samples [m^2] (zeros with fewer than two).
        contact_samples: number of touching contact samples behind the mean.
        peak_penetration: deepest interpenetration seen [m] (0 without contact).
        trajectory: (T, 7) referrant pose in the anchor frame at every sample (every ``sample_period``, the
            last at the end of the hold), or (0, 7): position R_a^T (p - p_a) [m] and the quaternion
            (x, y, z, w) of R_a^T R, where (p_a, R_a) is the anchor's pose and (p, R) the referrant's.
    """

    delta_position_world: np.ndarray
    delta_position: np.ndarray
    delta_rotation: np.ndarray
    voxel_displacement: np.ndarray
    contact: bool
    contact_points: np.ndarray
    contact_normals: np.ndarray
    contact_mean: np.ndarray
    contact_covariance: np.ndarray
    contact_samples: int
    peak_penetration: float
    trajectory: np.ndarray


def minimum_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position fraction s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and ds/dtau, for tau clipped to [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5, 30 * tau**2 - 60 * tau**3 + 30 * tau**4


def solid_inertia(shape: Any, mass: float) -> np.ndarray:
    """(3, 3) inertia [kg m^2] about the centre of a uniform solid primitive of ``mass``."""
    if isinstance(shape, Cuboid):
        a, b, c = shape.size
        return np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * mass / 12.0
    if isinstance(shape, Cylinder):
        r, h = shape.radius, shape.height
        side = mass * (3 * r * r + h * h) / 12.0
        return np.diag([side, side, 0.5 * mass * r * r])
    if isinstance(shape, Sphere):
        return np.eye(3) * 0.4 * mass * shape.radius**2
    raise ValueError(f"relsim simulates cuboids, cylinders and spheres, got {shape.kind!r}")


def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle vectors of (..., 3, 3) rotation matrices [rad]."""
    trace = np.trace(rotation, axis1=-2, axis2=-1)
    angle = np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))
    axis = np.stack(
        [
            rotation[..., 2, 1] - rotation[..., 1, 2],
            rotation[..., 0, 2] - rotation[..., 2, 0],
            rotation[..., 1, 0] - rotation[..., 0, 1],
        ],
        axis=-1,
    )
    sine = np.sin(angle)
    small = sine < 1e-6
    scale = np.where(small, 0.5, angle / (2.0 * np.where(small, 1.0, sine)))
    # Near pi the antisymmetric part vanishes; such turns cannot come from a stiff virtual robot.
    return axis * scale[..., None]


def quaternion_matrices(quaternions: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 4) quaternions (x, y, z, w), normalised first."""
    q = quaternions / np.linalg.norm(quaternions, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def quaternion_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 4) Hamilton products a b of (..., 4) quaternions (x, y, z, w): the rotation b, then a."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def farthest_points(points: np.ndarray, count: int) -> np.ndarray:
    """Indices of up to ``count`` points chosen by farthest-point sampling (deterministic: starts at point 0)."""
    if len(points) <= count:
        return np.arange(len(points))
    chosen = [0]
    distance = np.linalg.norm(points - points[0], axis=1)
    for _ in range(count - 1):
        index = int(np.argmax(distance))
        chosen.append(index)
        distance = np.minimum(distance, np.linalg.norm(points - points[index], axis=1))
    return np.array(chosen)


class PairSimulator:
    """Simulates batches of pair scenes, one scene per world, all actions of a scene in turn.

    Args:
        physics: the simulation settings.
        device: warp device, "cpu" or "cuda:N".
        use_graph: capture the steps between samples as a warp graph (faster; off for debugging).
    """

    def __init__(self, physics: PhysicsConfig, *, device: str = "cpu", use_graph: bool = True) -> None:
        self.physics = physics
        self.device = device
        self.use_graph = use_graph
        #: Seconds of the last batch: "build" (model, solver, graph capture) and "step" (all actions).
        self.last_seconds: dict[str, float] = {}
        check_device(device)

    def simulate(
        self,
        scenes: Sequence[PairScene],
        *,
        trajectories: bool = False,
        on_action: Callable[[int, int], None] | None = None,
    ) -> list[list[Effect]]:
        """Effects of every action of every scene: ``result[scene][action]``.

        Args:
            scenes: the batch (one world each); scenes may have different action counts.
            trajectories: record the referrant pose at every sample.
            on_action: called as ``on_action(done, total)`` after each action step of the batch.
        """
        if not scenes:
            return []
        start = time.perf_counter()
        world = _BatchWorld(scenes, self.physics, self.device, self.use_graph)
        built = time.perf_counter()
        most = max(len(s.actions) for s in scenes)
        results: list[list[Effect]] = [[] for _ in scenes]
        for action in range(most):
            effects = world.run_action(action, trajectories=trajectories)
            for index, scene in enumerate(scenes):
                if action < len(scene.actions):
                    results[index].append(effects[index])
            if on_action is not None:
                on_action(action + 1, most)
        self.last_seconds = {"build": built - start, "step": time.perf_counter() - built}
        return results


class _BatchWorld:
    """The Newton model of one batch (the anchor static, the referrant on the virtual robot) and its engine."""

    def __init__(self, scenes: Sequence[PairScene], physics: PhysicsConfig, device: str, use_graph: bool) -> None:
        wp, _ = warp_and_newton()
        self.wp, self.scenes, self.physics, self.device = wp, scenes, physics, device
        builder = new_builder(gravity=physics.gravity)
        shape_cfg = shape_config(friction=physics.friction, contact_gap=physics.contact_gap)
        self.anchor_shapes, self.referrant_shapes = [], []
        for scene in scenes:
            builder.begin_world()
            self.anchor_shapes.append(add_shape(builder, -1, scene.anchor.shape, scene.anchor.pose, shape_cfg))
            body, _ = add_driven_body(
                builder,
                pose=scene.referrant.pose,
                mass=physics.referrant_mass,
                inertia=solid_inertia(scene.referrant.shape, physics.referrant_mass),
                linear_gains=(physics.linear_stiffness, physics.linear_damping),
                angular_gains=(physics.angular_stiffness, physics.angular_damping),
            )
            self.referrant_shapes.append(add_shape(builder, body, scene.referrant.shape, None, shape_cfg))
            builder.end_world()
        model = builder.finalize(device=device)
        self.model = model
        self.dof_start = model.joint_qd_start.numpy()[: len(scenes)].astype(np.int32)
        self.displacement = wp.zeros(len(scenes), dtype=wp.vec3, device=device)
        self.dof_start_device = wp.array(self.dof_start, dtype=int, device=device)
        self.initial_positions = np.array([s.referrant.pose.position for s in scenes])
        self.initial_rotations = np.array([s.referrant.pose.rotation for s in scenes])
        self.anchor_rotations = np.array([s.anchor.pose.rotation for s in scenes])
        self.anchor_positions = np.array([s.anchor.pose.position for s in scenes])
        # Conjugates of the anchor quaternions (x, y, z, w): q_a^* q is the referrant's turn in the anchor frame.
        self.anchor_conjugates = np.array([quaternion_from_rotation(r) for r in self.anchor_rotations]) * [-1, -1, -1, 1]
        # The voxel displacement is counted in relvox's pair frame, so that it stays the relation input's frame.
        frames = [pair_frame(s.anchor) for s in scenes]
        self.frame_rotations = np.array([f.rotation for f in frames])
        self.frame_positions = np.array([f.position for f in frames])
        self.engine = Engine(
            model,
            dt=physics.dt,
            sample_steps=physics.sample_steps,
            iterations=physics.solver_iterations,
            point_friction=physics.point_friction,
            device=device,
            use_graph=use_graph,
            before_step=self._drive,
        )
        joint_f = np.zeros(model.joint_dof_count, dtype=np.float32)
        joint_f[self.dof_start + 2] = physics.referrant_mass * physics.gravity  # the robot carries the weight
        self.engine.control.joint_f.assign(joint_f)
        self.contacts, self.shape_world = self.engine.contacts, self.engine.shape_world

    def _drive(self, engine: Engine) -> None:
        """The minimum-jerk drive targets of every world's virtual robot at the coming step."""
        physics, control = self.physics, engine.control
        drive_targets, _ = kernels()
        self.wp.launch(
            drive_targets,
            dim=len(self.scenes),
            inputs=[
                engine.step_counter,
                0,
                physics.move_steps,
                physics.move_time,
                self.displacement,
                self.dof_start_device,  # D6 joints only: coordinates and degrees of freedom coincide
                self.dof_start_device,
            ],
            outputs=[control.joint_target_q, control.joint_target_qd],
            device=self.device,
        )

    def run_action(self, action: int, *, trajectories: bool) -> list[Effect]:
        physics, scenes = self.physics, self.scenes
        displacement = np.zeros((len(scenes), 3))
        for index, scene in enumerate(scenes):
            if action < len(scene.actions):
                # Commanded in the anchor frame, driven along world axes.
                displacement[index] = scene.anchor.pose.rotation @ scene.actions[action].displacement
        self.displacement.assign(displacement.astype(np.float32))
        self.engine.reset()
        samples = physics.samples
        touching: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (worlds, points, normals) per sample
        penetration = np.zeros(len(scenes))
        poses = []
        for _ in range(samples):
            self.engine.advance()
            body_q = self.engine.body_q()
            sample = self._sample_contacts(body_q, penetration)
            if sample is not None:
                touching.append(sample)
            if trajectories:
                poses.append(body_q)
        body_q = self.engine.body_q()
        check_finite(body_q, np.arange(len(scenes)), [s.index for s in scenes])  # body i is the referrant of world i
        if touching:
            worlds, points, normals = (np.concatenate(parts) for parts in zip(*touching, strict=True))
        else:
            worlds, points, normals = np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        # Group the samples by world, keeping their time order within each world.
        order = np.argsort(worlds, kind="stable")
        bounds = np.searchsorted(worlds[order], np.arange(len(scenes) + 1))
        grouped = [(points[order[a:b]], normals[order[a:b]]) for a, b in itertools.pairwise(bounds)]
        return self._effects(body_q, grouped, penetration, np.array(poses) if trajectories else None)

    def _sample_contacts(self, body_q: np.ndarray, penetration: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(worlds, points, normals) of the touching contacts now, world frame; updates ``penetration``."""
        contacts = self.contacts
        count = int(contacts.rigid_contact_count.numpy()[0])
        if count == 0:
            return None
        shape0 = contacts.rigid_contact_shape0.numpy()[:count]
        point0 = contacts.rigid_contact_point0.numpy()[:count].astype(np.float64)
        point1 = contacts.rigid_contact_point1.numpy()[:count].astype(np.float64)
        normal = contacts.rigid_contact_normal.numpy()[:count].astype(np.float64)
        margin0 = contacts.rigid_contact_margin0.numpy()[:count].astype(np.float64)
        margin1 = contacts.rigid_contact_margin1.numpy()[:count].astype(np.float64)
        valid = shape0 >= 0
        worlds = self.shape_world[np.maximum(shape0, 0)]
        anchor_first = shape0 == np.array(self.anchor_shapes)[worlds]
        # Body-frame points of the referrant (body index = world) to world; the anchor's are world already.
        positions, quaternions = body_q[worlds, :3], body_q[worlds, 3:]
        rotations = quaternion_matrices(quaternions)
        moved0 = np.where(anchor_first[:, None], point0, np.einsum("nij,nj->ni", rotations, point0) + positions)
        moved1 = np.where(anchor_first[:, None], np.einsum("nij,nj->ni", rotations, point1) + positions, point1)
        gap = np.einsum("ni,ni->n", moved1 - moved0, normal) - (margin0 + margin1)
        surface0 = moved0 + normal * margin0[:, None]
        surface1 = moved1 - normal * margin1[:, None]
        midpoint = 0.5 * (surface0 + surface1)
        towards_referrant = np.where(anchor_first[:, None], normal, -normal)
        touch = valid & (gap <= self.physics.touch_tolerance)
        np.maximum.at(penetration, worlds[touch], -gap[touch])
        return worlds[touch].astype(np.int64), midpoint[touch], towards_referrant[touch]

    def _effects(
        self, body_q: np.ndarray, touching: list[tuple[np.ndarray, np.ndarray]], penetration: np.ndarray, poses: np.ndarray | None
    ) -> list[Effect]:
        physics = self.physics
        # Everything per world at once; only the contact reduction needs the worlds one by one.
        to_anchor = np.transpose(self.anchor_rotations, (0, 2, 1))
        delta_world = body_q[:, :3] - self.initial_positions
        delta_anchor = np.einsum("wij,wj->wi", to_anchor, delta_world)
        change = np.einsum("wij,wkj->wik", quaternion_matrices(body_q[:, 3:]), self.initial_rotations)
        delta_rotation = np.einsum("wij,wj->wi", to_anchor, rotation_vector(change))
        to_frame = np.transpose(self.frame_rotations, (0, 2, 1))
        start = VOXEL_GRID.index_of(np.einsum("wij,wj->wi", to_frame, self.initial_positions - self.frame_positions))
        end = VOXEL_GRID.index_of(np.einsum("wij,wj->wi", to_frame, body_q[:, :3] - self.frame_positions))
        voxels = (end - start).astype(np.int32)
        if poses is not None:
            local = np.einsum("wij,twj->twi", to_anchor, poses[:, :, :3] - self.anchor_positions)
            turns = quaternion_product(np.broadcast_to(self.anchor_conjugates, poses[:, :, 3:].shape), poses[:, :, 3:])
            trajectories = np.concatenate([local, turns], axis=2)
        no_points, no_covariance = np.zeros((0, 3)), np.zeros((3, 3))
        effects = []
        for w in range(len(self.scenes)):
            points, normals = touching[w]
            if len(points):
                points = (points - self.anchor_positions[w]) @ to_anchor[w].T
                normals = normals @ to_anchor[w].T
                keep = farthest_points(points, physics.max_contact_points)
                mean = points.mean(axis=0)
                covariance = np.cov(points.T, bias=True) if len(points) > 1 else no_covariance
                kept_points, kept_normals = points[keep], normals[keep]
            else:
                mean, covariance, kept_points, kept_normals = np.zeros(3), no_covariance, no_points, no_points
            effects.append(
                Effect(
                    delta_position_world=delta_world[w],
                    delta_position=delta_anchor[w],
                    delta_rotation=delta_rotation[w],
                    voxel_displacement=voxels[w],
                    contact=bool(len(points)),
                    contact_points=kept_points,
                    contact_normals=kept_normals,
                    contact_mean=mean,
                    contact_covariance=covariance,
                    contact_samples=len(points),
                    peak_penetration=float(max(penetration[w], 0.0)),
                    trajectory=trajectories[:, w] if poses is not None else np.zeros((0, 7)),
                )
            )
        return effects
