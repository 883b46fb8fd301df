"""The Newton model of a batch of pair scenes and its engine: one world per scene, the anchor a static
shape, the referrant on the virtual robot's D6 joint; rolling out an action and reading back its samples.

Two layouts: built for the batch (any shapes), or reusable (cuboids, cylinders, spheres: every kind in every
world, the unused ones parked far away), built once per number of worlds and rewritten in place from
:class:`SceneArrays` per batch. Both give the same effects bit for bit on the CPU. Why parking, and what
a rewrite changes: docs/design/physics.md.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from relsim.config import PhysicsConfig
from relsim.engine import Engine, add_driven_body, add_shape, check_finite, kernels, new_builder, shape_config, warp_and_newton
from relsim.inertia import solid_inertia
from relsim.scenes import PairScene
from relvox import Cuboid, Cylinder, Pose, SceneObject, Sphere
from relvox.pose import quaternion_from_rotation

#: The kinds of the reusable layout, in slot order, and the small shape each slot holds while parked.
REUSABLE_KINDS = (Cuboid, Cylinder, Sphere)
_PARKED = (Cuboid((0.01, 0.01, 0.01)), Cylinder(0.005, 0.01), Sphere(0.005))
#: Where parked shapes wait [m]: the anchors' below the world origin (static), the referrant's above its
#: body (they move with it, by at most a metre). Scenes lie within 10 m of the origin (relsim.config).
_PARKED_ANCHOR_Z, _PARKED_REFERRANT_Z = -100.0, 100.0
#: Armature of the referrant's revolute coordinates while released [kg m^2]: a tenth of the inertia of the
#: smallest referrant of the default sampler (a 4 cm sphere of 0.5 kg: 8e-5), enough to keep the
#: mass matrix of a tumbling referrant invertible at the coordinates' singularity.
RELEASE_ARMATURE = 1e-5


def reusable(scenes: Sequence[PairScene]) -> bool:
    """Whether every object of the scenes is a primitive of the reusable layout."""
    return all(type(o.shape) in REUSABLE_KINDS for s in scenes for o in (s.anchor, s.referrant))


@dataclass(frozen=True)
class SceneArrays:
    """What stepping a batch of ``n`` scenes needs of them, as a few numpy arrays.

    :func:`scene_arrays` makes it from the scenes (a Python loop over scenes, best run where cores are
    free); it is cheap to send between processes, where the scenes themselves are not (8,192 scenes as
    objects take seconds of the receiver's time to unpickle, these arrays milliseconds).

    Attributes:
        indices: (n,) the scenes' indices.
        action_counts: (n,) actions of each scene.
        displacements: (n, actions, 3) float32 commanded displacement of every action in world axes [m]
            (zero past a scene's last action).
        releases: (n, actions) bool: whether the action is a release (the robot lets go; False past a
            scene's last action).
        kinds: (n, 2) the slots of each anchor's and referrant's kind in the reusable layout; None when a
            scene has another shape (then so are the fields below: only a model built for the batch fits).
        anchor_transforms: (n, 7) float32 anchor poses, world frame (position [m], quaternion x y z w).
        anchor_scales, referrant_scales: (n, 3) float32 Newton shape scales [m].
        referrant_inertia: (n, 3, 3) float32 inertia about the referrant's centre [kg m^2].
        referrant_positions: (n, 3) float32 initial referrant positions [m];
        referrant_quaternions: (n, 4) float32 initial orientations (x y z w).
    """

    indices: np.ndarray
    action_counts: np.ndarray
    displacements: np.ndarray
    releases: np.ndarray
    kinds: np.ndarray | None = None
    anchor_transforms: np.ndarray | None = None
    anchor_scales: np.ndarray | None = None
    referrant_scales: np.ndarray | None = None
    referrant_inertia: np.ndarray | None = None
    referrant_positions: np.ndarray | None = None
    referrant_quaternions: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.indices)

    def take(self, rows: np.ndarray) -> SceneArrays:
        """The scenes ``rows`` (indices into this batch, repeats allowed)."""
        chosen = {f.name: getattr(self, f.name) for f in fields(self)}
        return replace(self, **{name: value[rows] for name, value in chosen.items() if value is not None})

    @staticmethod
    def concatenate(parts: Sequence[SceneArrays]) -> SceneArrays:
        """The batch of the parts' scenes, in order (at least one part)."""
        most = max(p.displacements.shape[1] for p in parts)
        padded = [np.pad(p.displacements, ((0, 0), (0, most - p.displacements.shape[1]), (0, 0))) for p in parts]
        releases = [np.pad(p.releases, ((0, 0), (0, most - p.releases.shape[1]))) for p in parts]
        joined: dict[str, Any] = {"displacements": np.concatenate(padded), "releases": np.concatenate(releases)}
        for f in fields(SceneArrays):
            values = [getattr(p, f.name) for p in parts]
            if f.name not in joined:
                joined[f.name] = None if any(v is None for v in values) else np.concatenate(values)
        if joined["kinds"] is None:  # one part has other shapes: the whole batch needs a built model
            joined.update({f.name: None for f in fields(SceneArrays) if f.default is None})
        return SceneArrays(**joined)


def scene_arrays(scenes: Sequence[PairScene], physics: PhysicsConfig) -> SceneArrays:
    """The :class:`SceneArrays` of ``scenes`` (the values a model built for them holds, bit for bit)."""
    most = max((len(s.actions) for s in scenes), default=0)
    displacements = np.zeros((len(scenes), most, 3))
    releases = np.zeros((len(scenes), most), dtype=bool)
    for index, scene in enumerate(scenes):
        for action, command in enumerate(scene.actions):
            # Commanded in the anchor frame, driven along world axes.
            displacements[index, action] = scene.anchor.pose.rotation @ command.displacement
            releases[index, action] = command.is_release
    base = SceneArrays(
        indices=np.array([s.index for s in scenes], dtype=np.int64),
        action_counts=np.array([len(s.actions) for s in scenes], dtype=np.int64),
        displacements=displacements.astype(np.float32),
        releases=releases,
    )
    if not reusable(scenes):
        return base
    return replace(
        base,
        kinds=_kinds(scenes),
        anchor_transforms=np.array([_transform_values(s.anchor.pose) for s in scenes], dtype=np.float32).reshape(-1, 7),
        anchor_scales=np.array([_scale(s.anchor.shape) for s in scenes], dtype=np.float32).reshape(-1, 3),
        referrant_scales=np.array([_scale(s.referrant.shape) for s in scenes], dtype=np.float32).reshape(-1, 3),
        referrant_inertia=np.array(
            [solid_inertia(s.referrant.shape, physics.referrant_mass) for s in scenes], dtype=np.float32
        ).reshape(-1, 3, 3),
        referrant_positions=np.array([s.referrant.pose.position for s in scenes], dtype=np.float32).reshape(-1, 3),
        referrant_quaternions=np.array(
            [quaternion_from_rotation(s.referrant.pose.rotation) for s in scenes], dtype=np.float32
        ).reshape(-1, 4),
    )


@dataclass(frozen=True)
class RawContacts:
    """The contacts of one sample as the collision pipeline left them (float32), touching or not.

    Attributes:
        shape0: (n,) first shape of each contact (-1: unused slot).
        point0, point1: (n, 3) contact points in the frame of their shape's body (world for static shapes) [m].
        normal: (n, 3) unit normals from shape 0 towards shape 1, world frame.
        margin0, margin1: (n,) surface margins of the two shapes [m].
    """

    shape0: np.ndarray
    point0: np.ndarray
    point1: np.ndarray
    normal: np.ndarray
    margin0: np.ndarray
    margin1: np.ndarray


#: The contact arrays read back (``rigid_contact_<name>``), in the order of :class:`RawContacts`' fields.
CONTACT_FIELDS = ("shape0", "point0", "point1", "normal", "margin0", "margin1")


@dataclass(frozen=True)
class RawAction:
    """What one action's rollout left, read back from the device.

    Attributes:
        body_q: (samples, worlds, 7) float32 referrant pose (position [m], quaternion x y z w) at every
            sample, world frame; the last sample is the end of the hold.
        contacts: per sample, its contacts, or None where there were none.
    """

    body_q: np.ndarray
    contacts: tuple[RawContacts | None, ...]


@dataclass(frozen=True)
class BatchLayout:
    """Where a batch's shapes are in the model: ``anchor_shapes`` (worlds,) the anchor's (first) shape of
    every world, ``shape_world`` (shapes,) every shape's world."""

    anchor_shapes: np.ndarray
    shape_world: np.ndarray


def build_model(
    scenes: Sequence[PairScene], physics: PhysicsConfig, *, device: str, reuse: bool
) -> tuple[Any, list[list[int]], list[list[int]]]:
    """The finalized Newton model of a batch, one world per scene (the built layout, or with ``reuse`` the
    reusable one), and the shapes of every world's anchor and referrant slots: (model, anchors, referrants).
    Body i is world i's referrant on its D6 joint."""
    builder = new_builder(gravity=physics.gravity)
    shape_cfg = shape_config(friction=physics.friction, contact_gap=physics.contact_gap)
    anchor_slots, referrant_slots = [], []
    for scene in scenes:
        builder.begin_world()
        anchors = [scene.anchor.shape] if not reuse else [_slot_shape(scene.anchor.shape, k) for k in range(3)]
        poses = [scene.anchor.pose] if not reuse else [_anchor_slot_pose(scene.anchor, k) for k in range(3)]
        anchor_slots.append([add_shape(builder, -1, shape, pose, shape_cfg) for shape, pose in zip(anchors, poses, strict=True)])
        body, _ = add_driven_body(
            builder,
            pose=scene.referrant.pose,
            mass=physics.referrant_mass,
            inertia=solid_inertia(scene.referrant.shape, physics.referrant_mass),
            linear_gains=(physics.linear_stiffness, physics.linear_damping),
            angular_gains=(physics.angular_stiffness, physics.angular_damping),
        )
        referrants = [scene.referrant.shape] if not reuse else [_slot_shape(scene.referrant.shape, k) for k in range(3)]
        in_body: list[Pose | None] = [None] if not reuse else [_referrant_slot_pose(scene.referrant.shape, k) for k in range(3)]
        referrant_slots.append(
            [add_shape(builder, body, shape, pose, shape_cfg) for shape, pose in zip(referrants, in_body, strict=True)]
        )
        builder.end_world()
    return builder.finalize(device=device), anchor_slots, referrant_slots


class PairWorld:
    """The model of a batch of pair scenes, its engine and the read-back of its samples.

    Args:
        scenes: the batch (one world each).
        physics: the simulation settings.
        device: warp device; use_graph: capture a sample period as a warp graph.
        reuse: build the reusable layout (only primitives; see the module docstring), so that
            :meth:`load` can put other scenes of the same number in it.
        arrays: the scenes' :class:`SceneArrays`, where the caller has them already.
    """

    def __init__(
        self,
        scenes: Sequence[PairScene],
        physics: PhysicsConfig,
        *,
        device: str,
        use_graph: bool,
        reuse: bool,
        arrays: SceneArrays | None = None,
    ) -> None:
        wp, _ = warp_and_newton()
        self.wp, self.physics, self.device, self.reuse = wp, physics, device, reuse
        model, anchor_slots, referrant_slots = build_model(scenes, physics, device=device, reuse=reuse)
        #: (worlds, slots) shape indices of every world's anchor and referrant slots (one slot when built).
        self.anchor_slots, self.referrant_slots = np.array(anchor_slots), np.array(referrant_slots)
        self.model, self.worlds = model, len(scenes)
        self.dof_start = model.joint_qd_start.numpy()[: self.worlds].astype(np.int32)
        self.displacement = wp.zeros(self.worlds, dtype=wp.vec3, device=device)
        self.dof_start_device = wp.array(self.dof_start, dtype=int, device=device)
        self.engine = Engine(
            model,
            physics,
            device=device,
            use_graph=use_graph,
            before_step=self._drive,
            # The built layout's capacity (one shape pair per world): parked pairs never touch.
            rigid_contact_max=_contact_capacity(self.worlds) if reuse else None,
        )
        joint_f = self.engine.carry_weight(self.dof_start, physics.referrant_mass * physics.gravity)
        # The robot's drives and weight compensation as built, and the worlds where they are off now (a release).
        self._held = (
            model.joint_target_ke.numpy().copy(),
            model.joint_target_kd.numpy().copy(),
            joint_f,
            model.joint_armature.numpy().copy(),
        )
        self._released = np.zeros(self.worlds, dtype=bool)
        self.contacts, self.shape_world = self.engine.contacts, self.engine.shape_world
        self.read_seconds = 0.0
        # The contacts of every sample of an action are appended on the device to these buffers (a sample
        # holds at most ``capacity``) and read back once per action: a few host synchronisations per
        # action instead of eight per sample, and only the contacts there are.
        samples, self.capacity = physics.samples, self.contacts.rigid_contact_shape0.shape[0]
        self.sampled = {
            name: wp.empty(samples * self.capacity, dtype=getattr(self.contacts, f"rigid_contact_{name}").dtype, device=device)
            for name in CONTACT_FIELDS
        }
        self.sampled_counts = wp.zeros(samples, dtype=int, device=device)
        self.cursor = wp.zeros(1, dtype=int, device=device)
        self.sampled_body_q = wp.empty(samples * model.body_count, dtype=self.engine.states[0].body_q.dtype, device=device)
        #: The batch in the model.
        self.arrays = arrays if arrays is not None else scene_arrays(scenes, physics)
        # Each world's (anchor, referrant) slot in use: 0 in the built layout (one shape each).
        kinds = self.arrays.kinds if reuse else np.zeros((self.worlds, 2), dtype=np.int64)
        assert kinds is not None, "a reusable model is built of primitives only (the build refuses others)"
        self.kinds: np.ndarray = kinds
        if reuse:
            self._types = model.shape_type.numpy()
            # Every slot parked; load() puts each world's two shapes in.
            self._parked_transforms = np.zeros((model.shape_count, 7), dtype=np.float32)
            self._parked_scales = np.zeros((model.shape_count, 3), dtype=np.float32)
            for k, shape in enumerate(_PARKED):
                self._parked_transforms[self.anchor_slots[:, k]] = _transform_values(
                    Pose.from_xyz_yaw((0.0, 0.0, _PARKED_ANCHOR_Z - k))
                )
                self._parked_transforms[self.referrant_slots[:, k]] = _transform_values(
                    Pose.from_xyz_yaw((0.0, 0.0, _PARKED_REFERRANT_Z + k))
                )
                self._parked_scales[self.anchor_slots[:, k]] = self._parked_scales[self.referrant_slots[:, k]] = _scale(shape)

    def layout(self) -> BatchLayout:
        """Where this batch's shapes are (the anchors' slots in use)."""
        anchors = self.anchor_slots[np.arange(self.worlds), self.kinds[:, 0]].astype(np.int64)
        return BatchLayout(anchors, np.asarray(self.shape_world, dtype=np.int64))

    @classmethod
    def reusable(cls, worlds: int, physics: PhysicsConfig, *, device: str, use_graph: bool) -> PairWorld:
        """An empty reusable model of ``worlds`` worlds (what it holds until :meth:`load`: parked shapes)."""
        parked = SceneObject(_PARKED[0], Pose.identity())
        placeholder = PairScene(0, parked, replace(parked, pose=Pose.from_xyz_yaw((0.0, 0.0, 1.0))), ())
        return cls([placeholder] * worlds, physics, device=device, use_graph=use_graph, reuse=True)

    def load(self, batch: Sequence[PairScene] | SceneArrays) -> None:
        """Put a batch (scenes or their :class:`SceneArrays`; as many as worlds, primitives only) into the
        reusable model, in place."""
        arrays = batch if isinstance(batch, SceneArrays) else scene_arrays(batch, self.physics)
        if not self.reuse or len(arrays) != self.worlds or arrays.kinds is None:
            raise ValueError(f"load needs {self.worlds} scenes of cuboids, cylinders and spheres and a reusable model")
        _, newton = warp_and_newton()
        model = self.model
        inertia, positions, quaternions = arrays.referrant_inertia, arrays.referrant_positions, arrays.referrant_quaternions
        assert inertia is not None and positions is not None and quaternions is not None, "arrays with kinds hold them all"
        self.arrays, self.kinds = arrays, arrays.kinds
        worlds = np.arange(self.worlds)
        active_anchor = self.anchor_slots[worlds, self.kinds[:, 0]]
        active_referrant = self.referrant_slots[worlds, self.kinds[:, 1]]
        transforms, scales = self._parked_transforms.copy(), self._parked_scales.copy()
        transforms[active_anchor] = arrays.anchor_transforms
        transforms[active_referrant] = _transform_values(Pose.identity())
        scales[active_anchor] = arrays.anchor_scales
        scales[active_referrant] = arrays.referrant_scales
        radius, half, voxels = _derived(self._types, scales)
        model.shape_transform.assign(transforms)
        model.shape_scale.assign(scales)
        model.shape_collision_radius.assign(radius)
        model.shape_collision_aabb_lower.assign(-half)
        model.shape_collision_aabb_upper.assign(half)
        model._shape_voxel_resolution.assign(voxels)
        # The referrant: body i is world i's (its initial pose, inertia and D6 joint frames, as built).
        model.body_inertia.assign(inertia)
        model.body_inv_inertia.assign(_inverse_inertia(inertia))
        model.body_q.assign(np.concatenate([positions, quaternions], axis=1))
        model.joint_X_p.assign(
            np.concatenate([positions, np.tile(np.array([0, 0, 0, 1], dtype=np.float32), (self.worlds, 1))], axis=1)
        )
        model.joint_X_c.assign(
            np.concatenate([np.zeros_like(positions), quaternions * np.array([-1, -1, -1, 1], dtype=np.float32)], axis=1)
        )
        # Steel refreshes what it derives from these into buffers of its own, at fixed addresses: the graph
        # captured when the model was built replays the rewritten model as it is.
        flags = newton.ModelFlags
        self.engine.solver.notify_model_changed(
            flags.SHAPE_PROPERTIES | flags.BODY_PROPERTIES | flags.BODY_INERTIAL_PROPERTIES | flags.JOINT_PROPERTIES
        )

    def _drive(self, engine: Engine) -> None:
        """The minimum-jerk drive targets of every world's virtual robot at the coming step."""
        physics, control = self.physics, engine.control
        drive_targets = kernels().drive_targets
        self.wp.launch(
            drive_targets,
            dim=self.worlds,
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

    def _let_go(self, released: np.ndarray) -> None:
        """Switch the virtual robot off in the worlds ``released`` (worlds,) bool and on in the others: zero
        stiffness and damping on all six drives and no weight compensation, so that only gravity and the
        contacts act on the referrant. Rewrites the model in place only where the worlds change."""
        if np.array_equal(released, self._released):
            return
        _, newton = warp_and_newton()
        stiffness, damping, joint_f, armature = (values.copy() for values in self._held)
        dofs = (self.dof_start[released, None] + np.arange(6)).ravel()
        stiffness[dofs], damping[dofs] = 0.0, 0.0
        joint_f[self.dof_start[released] + 2] = 0.0
        # The turn is three revolute coordinates, singular where the middle one reaches +-pi/2: without the
        # drives a tumbling referrant gets there and the mass matrix with it. RELEASE_ARMATURE keeps it invertible.
        armature[(self.dof_start[released, None] + np.arange(3, 6)).ravel()] = RELEASE_ARMATURE
        self.model.joint_target_ke.assign(stiffness)
        self.model.joint_target_kd.assign(damping)
        self.model.joint_armature.assign(armature)
        self.engine.control.joint_f.assign(joint_f)
        # The drive gains and the armature enter Steel's factored mass matrix.
        flags = newton.ModelFlags
        self.engine.solver.notify_model_changed(flags.JOINT_DOF_FORCE_PROPERTIES | flags.JOINT_DOF_INERTIAL_PROPERTIES)
        self._released = released.copy()

    def run_action(self, action: int) -> RawAction:
        """Roll out action ``action`` of every scene (worlds whose scene has fewer actions stay still; in
        worlds where it is a release, the robot lets go for the whole rollout)."""
        wp, contacts, samples = self.wp, self.contacts, self.physics.samples
        commanded = self.arrays.displacements
        past = action >= commanded.shape[1]
        self.displacement.assign(np.zeros((self.worlds, 3), np.float32) if past else commanded[:, action])
        self._let_go(np.zeros(self.worlds, dtype=bool) if past else self.arrays.releases[:, action])
        self.engine.reset()
        self.cursor.zero_()
        append, count_appended = kernels().append_contacts, kernels().count_appended
        bodies = self.model.body_count
        sources = [getattr(contacts, f"rigid_contact_{name}") for name in CONTACT_FIELDS]
        for sample in range(samples):
            self.engine.advance()
            wp.launch(
                append,
                dim=self.capacity,
                inputs=[contacts.rigid_contact_count, self.cursor, *sources],
                outputs=[self.sampled[name] for name in CONTACT_FIELDS],
                device=self.device,
            )
            wp.launch(
                count_appended,
                dim=1,
                inputs=[contacts.rigid_contact_count, sample, self.capacity],
                outputs=[self.cursor, self.sampled_counts],
                device=self.device,
            )
            wp.copy(self.sampled_body_q, self.engine.states[0].body_q, dest_offset=sample * bodies)
        start = time.perf_counter()
        counts = self.sampled_counts.numpy()
        ends = np.cumsum(counts)
        fields = {name: _host_copy(self.sampled[name][: int(ends[-1])]) for name in CONTACT_FIELDS} if ends[-1] else {}
        poses = _host_copy(self.sampled_body_q).reshape(samples, bodies, 7)
        self.read_seconds += time.perf_counter() - start
        per_sample = tuple(
            RawContacts(*(fields[name][end - count : end] for name in CONTACT_FIELDS)) if count else None
            for count, end in zip(counts, ends, strict=True)
        )
        # Body i is the referrant of world i. A released referrant may tumble into the turn where its drive
        # chain is singular; its rollout is cut there when the effects are made (relsim.physics.cut_diverged).
        held = np.flatnonzero(~self._released)
        check_finite(poses[-1, held], np.arange(len(held)), self.arrays.indices[held].tolist())
        return RawAction(poses, per_sample)


def _host_copy(array: Any) -> np.ndarray:
    """A host copy of a warp array (``numpy()`` of a CPU array is a view of memory the next step overwrites)."""
    return array.numpy().copy() if array.device.is_cpu else array.numpy()


def _contact_capacity(worlds: int) -> int:
    """Newton's contact capacity of the built layout (one primitive pair per world: 5 contacts, at least
    1,000 in all), which the reusable layout keeps: its parked pairs never touch."""
    from newton._src.sim import collide

    return max(collide._RIGID_CONTACT_MIN_CAPACITY, collide._RIGID_CONTACTS_PER_PRIMITIVE_PAIR * worlds)


def _kind(shape: Any) -> int:
    return REUSABLE_KINDS.index(type(shape))


def _kinds(scenes: Sequence[PairScene]) -> np.ndarray:
    """(worlds, 2) the slots of each scene's anchor and referrant kinds in the reusable layout."""
    return np.array([[_kind(s.anchor.shape), _kind(s.referrant.shape)] for s in scenes], dtype=np.int64).reshape(-1, 2)


def _slot_shape(shape: Any, slot: int) -> Any:
    """What slot ``slot`` of an object holds: its shape if of that kind, else the parked one."""
    return shape if _kind(shape) == slot else _PARKED[slot]


def _anchor_slot_pose(anchor: Any, slot: int) -> Pose:
    return anchor.pose if _kind(anchor.shape) == slot else Pose.from_xyz_yaw((0.0, 0.0, _PARKED_ANCHOR_Z - slot))


def _referrant_slot_pose(shape: Any, slot: int) -> Pose:
    """In the referrant's body frame: the identity for its own shape."""
    return Pose.identity() if _kind(shape) == slot else Pose.from_xyz_yaw((0.0, 0.0, _PARKED_REFERRANT_Z + slot))


def _transform_values(pose: Pose) -> np.ndarray:
    """(7,) float32 of the warp transform the builder makes of ``pose`` (position, quaternion x y z w)."""
    position, quaternion = (
        np.asarray(pose.position, dtype=np.float32),
        np.asarray(quaternion_from_rotation(pose.rotation), dtype=np.float32),
    )
    return np.concatenate([position, quaternion])


def _scale(shape: Any) -> tuple[float, float, float]:
    """Newton's ``shape_scale`` of a primitive: box half extents, (radius, half height, 0), (radius, 0, 0)."""
    if isinstance(shape, Cuboid):
        size_x, size_y, size_z = shape.size
        return (0.5 * size_x, 0.5 * size_y, 0.5 * size_z)
    if isinstance(shape, Cylinder):
        return (shape.radius, 0.5 * shape.height, 0.0)
    return (shape.radius, 0.0, 0.0)


def _derived(shape_types: np.ndarray, scales: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What ``ModelBuilder.finalize`` derives from primitives' float32 scales (shapes (n,) and (n, 3)), for
    all of a batch's shapes at once: the broad-phase radius (n,) float32, the local half extents (n, 3)
    float32 (the bounds are -half, +half) and the contact-reduction voxel resolution (n, 3) int32.

    The same expressions as Newton's ``compute_shape_radius`` and ``finalize``, in the same float64
    arithmetic, element by element (the reusable-model test compares every array with a built model's);
    one shape at a time they cost about a second per 8,192 worlds on the stepping process."""
    _, newton = warp_and_newton()
    from newton._src.geometry.contact_reduction import NUM_VOXEL_DEPTH_SLOTS

    geo = newton.GeoType
    scale = np.asarray(scales, dtype=np.float32).astype(np.float64)
    box, cylinder, sphere = (shape_types == geo.BOX), (shape_types == geo.CYLINDER), (shape_types == geo.SPHERE)
    if not np.all(box | cylinder | sphere):
        odd = sorted({int(t) for t in shape_types[~(box | cylinder | sphere)]})
        raise ValueError(f"the reusable layout holds boxes, cylinders and spheres, not shape types {odd}")
    r, h = np.abs(scale[:, 0]), np.abs(scale[:, 1])
    # compute_shape_radius: |r| (sphere), |r| + |h| (cylinder), the norm of the half extents (box).
    radius = np.where(sphere, r, np.where(cylinder, r + h, np.sqrt((scale * scale).sum(axis=1))))
    half = np.where(box[:, None], scale, np.where(cylinder[:, None], scale[:, [0, 0, 1]], scale[:, [0, 0, 0]]))
    return radius.astype(np.float32), half.astype(np.float32), _voxel_resolution(-half, half, NUM_VOXEL_DEPTH_SLOTS)


def _voxel_resolution(lower: np.ndarray, upper: np.ndarray, budget: int) -> np.ndarray:
    """Newton's contact-reduction voxel grids (``finalize``'s own rule) of (n, 3) local bounds: cubic voxels
    within ``budget``, the largest axis reduced first, one voxel at a time; (n, 3) int32."""
    size = np.maximum(upper - lower, 1e-6)
    v = np.maximum((size[:, 0] * size[:, 1] * size[:, 2] / budget) ** (1.0 / 3.0), 1e-6)
    # np.rint rounds half to even, as Python's round does.
    counts = np.maximum(1, np.rint(size / v[:, None])).astype(np.int64)
    while True:
        nx, ny, nz = counts.T
        over = nx * ny * nz > budget
        if not over.any():
            break
        reduce_x = over & (nx >= ny) & (nx >= nz) & (nx > 1)
        reduce_y = over & ~reduce_x & (ny >= nz) & (ny > 1)
        reduce_z = over & ~reduce_x & ~reduce_y & (nz > 1)
        if not (reduce_x | reduce_y | reduce_z).any():
            break  # all ones: within any budget >= 1
        counts[:, 0] -= reduce_x
        counts[:, 1] -= reduce_y
        counts[:, 2] -= reduce_z
    return counts.astype(np.int32)


def _inverse_inertia(inertia: np.ndarray) -> np.ndarray:
    """The builder's inverses of (n, 3, 3) body inertias: its rule (float64 inverse of the float32 matrix,
    zero for a singular one), for all bodies at once; (n, 3, 3) float32."""
    matrices = np.asarray(inertia, dtype=np.float32).astype(np.float64)
    try:
        return np.linalg.inv(matrices).astype(np.float32)
    except np.linalg.LinAlgError:  # some matrix is singular: invert one at a time, as the builder does
        wp, _ = warp_and_newton()
        from newton._src.sim.builder import _inverse_inertia as newton_inverse

        return np.array([np.array(newton_inverse(wp.mat33(*m.ravel()))) for m in matrices], dtype=np.float32).reshape(-1, 3, 3)
