"""Warp-parallel pairwise interactions with Newton's Steel solver: many independent worlds per launch.

Each world holds one scene: the static anchor and the referrant on the virtual robot's D6 drives (prismatic
K = 100 N/m, C = 10 N s/m; revolute K = 10 N m/rad, C = 3 N m s/rad), a min-jerk path per action, contacts
sampled every ``sample_period`` [s]. :mod:`relsim.pair_world` builds and steps the model; this module turns
what was read back into :class:`Effect` s. Why Steel and point friction: docs/design/physics.md.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from relsim.config import PhysicsConfig
from relsim.engine import check_device
from relsim.pair_world import CONTACT_FIELDS, BatchLayout, PairWorld, RawAction, RawContacts, SceneArrays, scene_arrays
from relsim.scenes import PairScene
from relvox import Grid, pair_frame
from relvox.pose import quaternion_from_rotation

#: Pair-grid layout used for the recorded voxel displacement (the paper's 1 cm grid), placed in the pair
#: frame :func:`relvox.pair_frame` of the anchor, the frame of the relation input.
VOXEL_GRID = Grid.centered()

# What a release did, judged from the referrant's largest motion over the rollout (docs/design/physics.md,
# "The release action"), worst first. A referrant that stays settles into the contact by well under a
# millimetre and turns by a few mrad at most, while one left without support falls 4.9 m in the 1 s
# rollout: the thresholds lie far from both, a few times the 1 cm voxel and the orientation triplets'
# 8 mrad, so that an outcome is what the voxels and the relation are about, not solver noise.
#: Release outcomes, in precedence order: the first whose test passes is the outcome.
RELEASE_OUTCOMES = ("falls", "tips", "slides", "stays")
#: Drop of the referrant's centre along gravity beyond which it falls [m].
FALL_DROP = 0.02
#: Turn of the referrant beyond which it tips [rad] (about 6 degrees).
TIP_ANGLE = 0.1
#: Horizontal travel of the referrant's centre (across gravity) beyond which it slides [m].
SLIDE_DISTANCE = 0.005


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
        outcome: what a release action did to the referrant ("stays", "slides", "tips" or "falls"); "" for
            a push.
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
    outcome: str = ""


def minimum_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position fraction s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 and ds/dtau, for tau clipped to [0, 1]."""
    tau = np.clip(tau, 0.0, 1.0)
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5, 30 * tau**2 - 60 * tau**3 + 30 * tau**4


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


def release_outcomes(initial_positions: np.ndarray, initial_rotations: np.ndarray, poses: np.ndarray) -> list[str]:
    """What a release did in every world, from the referrant's world poses (``RELEASE_OUTCOMES``).

    Args:
        initial_positions: (worlds, 3) referrant centres before the release, world frame [m].
        initial_rotations: (worlds, 3, 3) its orientations then.
        poses: (samples, worlds, 7) its poses at the samples of the rollout (position [m], quaternion
            x y z w), world frame; gravity acts along -z.
    Returns:
        one outcome per world: "falls" if the centre dropped more than ``FALL_DROP`` at some sample, else
        "tips" if it turned by more than ``TIP_ANGLE``, else "slides" if it moved more than
        ``SLIDE_DISTANCE`` horizontally, else "stays".
    """
    moved = poses[..., :3] - initial_positions
    drop = (-moved[..., 2]).max(axis=0, initial=0.0)
    horizontal = np.linalg.norm(moved[..., :2], axis=-1).max(axis=0, initial=0.0)
    change = np.einsum("twij,wkj->twik", quaternion_matrices(poses[..., 3:]), initial_rotations)
    # The angle from the trace, right up to pi (a tumbling referrant turns that far).
    turn = np.arccos(np.clip((np.trace(change, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)).max(axis=0, initial=0.0)
    tests = np.stack([drop > FALL_DROP, turn > TIP_ANGLE, horizontal > SLIDE_DISTANCE, np.ones_like(drop, dtype=bool)])
    return [RELEASE_OUTCOMES[i] for i in np.argmax(tests, axis=0)]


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

    :meth:`simulate` gives the effects; :meth:`run` only steps and reads back the raw samples
    (:class:`BatchRun`), whose effects any process can compute later (:meth:`BatchRun.effects`, numpy
    only), so that a GPU process can hand that work to host processes and go on stepping; :meth:`step`
    does the same from the batch's :class:`relsim.pair_world.SceneArrays`, which host processes make.

    Args:
        physics: the simulation settings.
        device: warp device, "cpu" or "cuda:N".
        use_graph: capture the steps between samples as a warp graph (faster; off for debugging).
        reuse: keep a model per batch size and rewrite it for the next batch of primitives.
        pad: step a batch smaller than a kept model in that model, its spare worlds repeating the
            batch's scenes (their results dropped), instead of building a model of its size. Default: on
            CUDA, where stepping more worlds costs little and a new model costs a build and a graph
            capture; on the CPU stepping costs per world. The same effects either way.
    """

    def __init__(
        self,
        physics: PhysicsConfig,
        *,
        device: str = "cpu",
        use_graph: bool = True,
        reuse: bool = True,
        pad: bool | None = None,
    ) -> None:
        self.physics = physics
        self.device = device
        self.use_graph = use_graph
        #: Build one model per number of worlds and rewrite it for every batch of primitives (see
        #: :mod:`relsim.pair_world`); off: a new model for every batch (the same effects, slower).
        self.reuse = reuse
        self.pad = pad if pad is not None else not device.startswith("cpu")
        self._reusable: dict[int, PairWorld] = {}
        #: Seconds of the last batch: "build" (model, solver, graph capture, rewrite), "step" (all actions,
        #: stepping and read-back), "read" (the read-back's share of "step") and, from :meth:`simulate`,
        #: "effects".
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
        batch = self.run(scenes, on_action=on_action)
        start = time.perf_counter()
        effects = batch.effects(trajectories=trajectories)
        self.last_seconds["effects"] = time.perf_counter() - start
        return effects

    def run(self, scenes: Sequence[PairScene], *, on_action: Callable[[int, int], None] | None = None) -> BatchRun:
        """Step every action of every scene and read back its samples; raises ``FloatingPointError``
        naming the scenes whose simulation diverged."""
        layout, actions = self.step(scene_arrays(scenes, self.physics), scenes=scenes, on_action=on_action)
        return BatchRun(tuple(scenes), self.physics, layout, actions)

    def step(
        self,
        arrays: SceneArrays,
        *,
        scenes: Sequence[PairScene] | None = None,
        on_action: Callable[[int, int], None] | None = None,
    ) -> tuple[BatchLayout, tuple[RawAction, ...]]:
        """:meth:`run` of the batch ``arrays`` describes: its layout and every action's samples, for
        ``BatchRun(scenes, physics, *result)``. ``scenes`` (the same batch) is needed only where a model
        must be built for them (not only primitives, or ``reuse`` off)."""
        if not len(arrays):
            raise ValueError("a batch to step needs at least one scene")
        start = time.perf_counter()
        world = self._world(arrays, scenes)
        built = time.perf_counter()
        read, actions = world.read_seconds, []
        most = int(arrays.action_counts.max(initial=0))
        for action in range(most):
            actions.append(world.run_action(action))
            if on_action is not None:
                on_action(action + 1, most)
        self.last_seconds = {"build": built - start, "step": time.perf_counter() - built, "read": world.read_seconds - read}
        layout = world.layout()
        if world.worlds == len(arrays):
            return layout, tuple(actions)
        return split_worlds(layout, tuple(actions), [range(len(arrays))])[0]  # drop the spare worlds

    def _world(self, arrays: SceneArrays, scenes: Sequence[PairScene] | None) -> PairWorld:
        """The model of this batch: a reusable one with the batch loaded, or a new one built for it."""
        if not self.reuse or arrays.kinds is None:
            if scenes is None:
                raise ValueError("a batch of other shapes than cuboids, cylinders and spheres needs its scenes to build a model")
            return PairWorld(scenes, self.physics, device=self.device, use_graph=self.use_graph, reuse=False, arrays=arrays)
        count = len(arrays)
        larger = [worlds for worlds in self._reusable if worlds > count]
        if count not in self._reusable and self.pad and larger:
            count = min(larger)
            arrays = arrays.take(np.arange(count) % len(arrays))
        world = self._reusable.get(count)
        if world is None:
            # A recording has at most two batch sizes (the last batch may be smaller): keep two models.
            if len(self._reusable) >= 2:
                self._reusable.pop(next(iter(self._reusable)))
            world = PairWorld.reusable(count, self.physics, device=self.device, use_graph=self.use_graph)
            self._reusable[count] = world
        world.load(arrays)
        return world


@dataclass(frozen=True)
class BatchRun:
    """A simulated batch before its effects are computed: picklable, numpy only."""

    scenes: tuple[PairScene, ...]
    physics: PhysicsConfig
    layout: BatchLayout
    actions: tuple[RawAction, ...]

    def split(self, parts: int) -> list[BatchRun]:
        """The batch as up to ``parts`` runs of consecutive worlds (to compute their effects in parallel):
        the effects of the parts, concatenated, are the effects of the whole, bit for bit."""
        ranges = consecutive_parts(len(self.scenes), parts)
        if len(ranges) <= 1:
            return [self]
        pieces = split_worlds(self.layout, self.actions, ranges)
        return [BatchRun(self.scenes[r.start : r.stop], self.physics, *piece) for r, piece in zip(ranges, pieces, strict=True)]

    def effects(self, *, trajectories: bool = False) -> list[list[Effect]]:
        """Effects of every action of every scene, ``result[scene][action]`` (see :class:`Effect`)."""
        frames = _Frames(self.scenes)
        results: list[list[Effect]] = [[] for _ in self.scenes]
        for action, raw in enumerate(self.actions):
            released = [index for index, s in enumerate(self.scenes) if action < len(s.actions) and s.actions[action].is_release]
            if released:
                raw, diverged = cut_diverged(raw, released, frames, self.layout)
            effects = _action_effects(frames, self.layout, raw, self.physics, trajectories=trajectories)
            if released:
                outcomes = release_outcomes(
                    frames.initial_positions[released],
                    frames.initial_rotations[released],
                    raw.body_q[:, released].astype(np.float64),
                )
                for index, outcome in zip(released, outcomes, strict=True):
                    # Cut at the singular turn of the drive chain, which lies 90 degrees from the start.
                    if diverged[index] and outcome in ("slides", "stays"):
                        outcome = "tips"
                    effects[index] = replace(effects[index], outcome=outcome)
            for index, scene in enumerate(self.scenes):
                if action < len(scene.actions):
                    results[index].append(effects[index])
        return results


def cut_diverged(raw: RawAction, released: Sequence[int], frames: _Frames, layout: BatchLayout) -> tuple[RawAction, np.ndarray]:
    """A release's samples with each released world cut where its simulation stopped being finite, and the
    (worlds,) bool of the worlds cut.

    Without the robot's drives a tumbling referrant can reach the turn where its three revolute coordinates
    are singular (the middle one at 90 degrees from the start) and the solver gives NaN there. From that sample
    on the world holds its last finite pose (its initial pose if none was finite) and no contacts, so that its
    effect is finite; :meth:`BatchRun.effects` judges a cut world at least "tips", since it turned that far.
    """
    samples, worlds = raw.body_q.shape[:2]
    columns = np.asarray(released, dtype=np.int64)
    bad = ~np.isfinite(raw.body_q[:, columns]).all(axis=2)  # (samples, released worlds)
    diverged = np.zeros(worlds, dtype=bool)
    diverged[columns] = bad.any(axis=0)
    if not diverged.any():
        return raw, diverged
    first_bad = np.full(worlds, samples)
    first_bad[columns] = np.where(diverged[columns], bad.argmax(axis=0), samples)
    body_q = raw.body_q.copy()
    for world in np.flatnonzero(diverged):  # rare: only these worlds are rewritten
        if first_bad[world] > 0:
            body_q[first_bad[world] :, world] = body_q[first_bad[world] - 1, world]
        else:
            rotation = frames.initial_rotations[world]
            body_q[:, world] = np.concatenate([frames.initial_positions[world], quaternion_from_rotation(rotation)])
    contacts: list[RawContacts | None] = []
    for sample, sampled in enumerate(raw.contacts):
        if sampled is None:
            contacts.append(None)
            continue
        shape0 = sampled.shape0.copy()
        cut = (shape0 >= 0) & (sample >= first_bad[layout.shape_world[np.maximum(shape0, 0)]])
        shape0[cut] = -1
        contacts.append(replace(sampled, shape0=shape0))
    return RawAction(body_q, tuple(contacts)), diverged


def split_worlds(
    layout: BatchLayout, actions: Sequence[RawAction], ranges: Sequence[range]
) -> list[tuple[BatchLayout, tuple[RawAction, ...]]]:
    """The layout and samples of the consecutive world ranges ``ranges`` (from world 0 on, in order; worlds
    after the last range are dropped), each as if it were a batch of its own; all worlds in one range are
    the batch as it is."""
    if list(ranges) == [range(len(layout.anchor_shapes))]:
        return [(layout, tuple(actions))]
    edges = np.array([r.start for r in ranges] + [ranges[-1].stop])
    pieces: list[list[RawAction]] = [[] for _ in ranges]
    for raw in actions:
        cut = [_world_order(contacts, layout, edges) for contacts in raw.contacts]
        for part, (low, high) in enumerate(itertools.pairwise(edges)):
            contacts = tuple(
                None if c is None else _contacts_part(c, order[bounds[part] : bounds[part + 1]])
                for c, (order, bounds) in zip(raw.contacts, cut, strict=True)
            )
            pieces[part].append(RawAction(raw.body_q[:, low:high], contacts))
    return [
        (BatchLayout(layout.anchor_shapes[low:high], layout.shape_world - low), tuple(actions))
        for (low, high), actions in zip(itertools.pairwise(edges), pieces, strict=True)
    ]


def consecutive_parts(count: int, parts: int) -> list[range]:
    """``range(count)`` as up to ``parts`` consecutive, non-empty ranges of nearly equal size."""
    edges = [round(k * count / max(parts, 1)) for k in range(max(parts, 1) + 1)]
    return [range(a, b) for a, b in itertools.pairwise(edges) if b > a]


def _world_order(contacts: RawContacts | None, layout: BatchLayout, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The contacts ordered by world (stably: their order within a world is kept) and where each world
    range [edges[i], edges[i + 1]) starts in that order. Unused slots (shape -1) go with world 0."""
    if contacts is None:
        return np.zeros(0, dtype=np.int64), np.zeros(len(edges), dtype=np.int64)
    worlds = layout.shape_world[np.maximum(contacts.shape0, 0)]
    order = np.argsort(worlds, kind="stable")
    return order, np.searchsorted(worlds[order], edges)


def _contacts_part(contacts: RawContacts, rows: np.ndarray) -> RawContacts | None:
    if not len(rows):
        return None
    return RawContacts(*(getattr(contacts, name)[rows] for name in CONTACT_FIELDS))


class _Frames:
    """The per-world frames of a batch that effects are expressed in (all numpy, (worlds, ...))."""

    def __init__(self, scenes: Sequence[PairScene]) -> None:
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


def _touching(
    raw: RawContacts, body_q: np.ndarray, layout: BatchLayout, touch_tolerance: float, penetration: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(worlds, points, normals) of one sample's touching contacts, world frame; updates ``penetration``."""
    shape0 = raw.shape0
    point0, point1 = raw.point0.astype(np.float64), raw.point1.astype(np.float64)
    normal = raw.normal.astype(np.float64)
    margin0, margin1 = raw.margin0.astype(np.float64), raw.margin1.astype(np.float64)
    valid = shape0 >= 0
    worlds = layout.shape_world[np.maximum(shape0, 0)]
    anchor_first = shape0 == layout.anchor_shapes[worlds]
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
    touch = valid & (gap <= touch_tolerance)
    np.maximum.at(penetration, worlds[touch], -gap[touch])
    return worlds[touch].astype(np.int64), midpoint[touch], towards_referrant[touch]


def _action_effects(
    frames: _Frames, layout: BatchLayout, raw: RawAction, physics: PhysicsConfig, *, trajectories: bool
) -> list[Effect]:
    """The effects of one action in every world."""
    worlds_count = raw.body_q.shape[1]
    poses = raw.body_q.astype(np.float64)
    penetration = np.zeros(worlds_count)
    touching = [
        _touching(contacts, body_q, layout, physics.touch_tolerance, penetration)
        for contacts, body_q in zip(raw.contacts, poses, strict=True)
        if contacts is not None
    ]
    if touching:
        worlds, points, normals = (np.concatenate(parts) for parts in zip(*touching, strict=True))
    else:
        worlds, points, normals = np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    # Group the samples by world, keeping their time order within each world.
    order = np.argsort(worlds, kind="stable")
    bounds = np.searchsorted(worlds[order], np.arange(worlds_count + 1))
    grouped = [(points[order[a:b]], normals[order[a:b]]) for a, b in itertools.pairwise(bounds)]
    return _effects(frames, physics, poses[-1], grouped, penetration, poses if trajectories else None)


def _effects(
    frames: _Frames,
    physics: PhysicsConfig,
    body_q: np.ndarray,
    touching: list[tuple[np.ndarray, np.ndarray]],
    penetration: np.ndarray,
    poses: np.ndarray | None,
) -> list[Effect]:
    """The :class:`Effect` of every world from its final pose ``body_q`` (worlds, 7), its touching contact
    samples (world frame, time order), its deepest ``penetration`` and, for trajectories, its ``poses``
    (samples, worlds, 7)."""
    # Everything per world at once; only the contact reduction needs the worlds one by one.
    to_anchor = np.transpose(frames.anchor_rotations, (0, 2, 1))
    delta_world = body_q[:, :3] - frames.initial_positions
    delta_anchor = np.einsum("wij,wj->wi", to_anchor, delta_world)
    change = np.einsum("wij,wkj->wik", quaternion_matrices(body_q[:, 3:]), frames.initial_rotations)
    delta_rotation = np.einsum("wij,wj->wi", to_anchor, rotation_vector(change))
    to_frame = np.transpose(frames.frame_rotations, (0, 2, 1))
    start = VOXEL_GRID.index_of(np.einsum("wij,wj->wi", to_frame, frames.initial_positions - frames.frame_positions))
    end = VOXEL_GRID.index_of(np.einsum("wij,wj->wi", to_frame, body_q[:, :3] - frames.frame_positions))
    voxels = (end - start).astype(np.int32)
    if poses is not None:
        local = np.einsum("wij,twj->twi", to_anchor, poses[:, :, :3] - frames.anchor_positions)
        turns = quaternion_product(np.broadcast_to(frames.anchor_conjugates, poses[:, :, 3:].shape), poses[:, :, 3:])
        trajectories = np.concatenate([local, turns], axis=2)
    no_points, no_covariance = np.zeros((0, 3)), np.zeros((3, 3))
    effects = []
    for w in range(len(touching)):
        points, normals = touching[w]
        if len(points):
            points = (points - frames.anchor_positions[w]) @ to_anchor[w].T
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
