"""Physics against analytic cases and against an independent MuJoCo model of the same scenes."""

import dataclasses
import math

import numpy as np
import pytest

from relsim import Action, ActionConfig, PairScene, PhysicsConfig, SceneConfig, action_directions, sample_scene
from relsim.mujoco_reference import simulate_reference
from relsim.physics import VOXEL_GRID, Effect, PairSimulator, rotation_vector
from relvox import Cuboid, Cylinder, Knife, Pose, SceneObject, Sphere, pair_frame

PHYSICS = PhysicsConfig()
X, Y, Z = np.eye(3)


def rotation_matrix(vector):
    """(3, 3) rotation of a rotation vector [rad] (Rodrigues)."""
    angle = float(np.linalg.norm(vector))
    if angle < 1e-12:
        return np.eye(3)
    x, y, z = np.asarray(vector) / angle
    cross = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross


def fixed(direction, magnitude):
    direction = np.asarray(direction, dtype=float)
    return Action("fixed", direction / np.linalg.norm(direction), magnitude)


def handmade_scenes():
    box = SceneObject(Cuboid((0.1, 0.1, 0.1)), name="anchor")
    beside = SceneObject(Cuboid((0.08, 0.08, 0.08)), Pose.from_xyz_yaw((0.095, 0.0, 0.0)))  # 5 mm gap at +x
    pushing = PairScene(
        0,
        box,
        beside,
        (fixed(-X, 0.1), fixed(Y, 0.1), fixed(-X + Y, 0.1), fixed(Z, 0.12), Action("adaptive", -X, 0.095)),
    )
    far = SceneObject(Sphere(0.04), Pose.from_xyz_yaw((0.35, 0.1, 0.2)))
    free = PairScene(1, box, far, tuple(fixed(d, 0.15) for d in action_directions(18)))
    slab = SceneObject(Cuboid((0.2, 0.2, 0.05)), name="anchor")
    on_top = SceneObject(Cylinder(0.03, 0.06), Pose.from_xyz_yaw((0.02, -0.01, 0.058), 0.2))  # 3 mm above the slab
    pressing = PairScene(2, slab, on_top, (fixed(-Z, 0.05), fixed(X, 0.06)))
    return [pushing, free, pressing]


@pytest.fixture(scope="module")
def handmade():
    scenes = handmade_scenes()
    return scenes, PairSimulator(PHYSICS).simulate(scenes)


def test_free_space_actions_reach_the_command(handmade):
    scenes, effects = handmade
    for action, effect in zip(scenes[1].actions, effects[1], strict=True):
        error = np.linalg.norm(effect.delta_position - action.displacement)
        assert error <= 0.02 * action.magnitude
        assert not effect.contact and effect.peak_penetration == 0.0
        assert np.linalg.norm(effect.delta_rotation) < 1e-3
        start = VOXEL_GRID.index_of(scenes[1].referrant.pose.position)
        end = VOXEL_GRID.index_of(scenes[1].referrant.pose.position + effect.delta_position)
        assert np.array_equal(effect.voxel_displacement, end - start)
    for index in (1, 3):  # the free actions of the box scene
        action, effect = scenes[0].actions[index], effects[0][index]
        assert np.linalg.norm(effect.delta_position - action.displacement) <= 0.02 * action.magnitude
        assert not effect.contact


def test_a_box_driven_into_the_anchor_is_blocked(handmade):
    scenes, effects = handmade
    for index in (0, 4):  # fixed -x, and the adaptive action straight at the anchor's centre
        action, effect = scenes[0].actions[index], effects[0][index]
        assert np.dot(effect.delta_position, action.direction) / action.magnitude < 0.5
        assert effect.contact and effect.contact_samples > 0
        # Contacts lie on the anchor's +x face, normals point from the anchor to the referrant.
        np.testing.assert_allclose(effect.contact_points[:, 0], 0.05, atol=0.002)
        assert np.all(np.abs(effect.contact_points[:, 1:]) <= 0.04 + 0.002)
        np.testing.assert_allclose(effect.contact_normals, np.tile(X, (len(effect.contact_normals), 1)), atol=0.02)
        assert effect.contact_mean[0] == pytest.approx(0.05, abs=0.002)
        assert len(effect.contact_points) <= PHYSICS.max_contact_points


def test_a_diagonal_action_along_a_face_slides(handmade):
    scenes, effects = handmade
    effect = effects[0][2]
    commanded = scenes[0].actions[2].displacement
    assert abs(effect.delta_position[0]) < 0.01  # held by the face
    assert effect.delta_position[1] > 0.3 * commanded[1]  # but slides along it
    assert effect.contact


def test_an_object_pressed_onto_a_slab_stops_on_its_top(handmade):
    _, effects = handmade
    down, across = effects[2]
    assert down.contact and down.delta_position[2] == pytest.approx(-0.003, abs=0.002)
    np.testing.assert_allclose(down.contact_points[:, 2], 0.025, atol=0.002)
    assert across.delta_position[0] == pytest.approx(0.06, rel=0.02)  # slides freely above the slab
    assert not across.contact


def test_no_nan_and_penetration_stays_small(handmade):
    _, effects = handmade
    for scene_effects in effects:
        for effect in scene_effects:
            for value in (effect.delta_position, effect.delta_rotation, effect.contact_mean, effect.contact_points):
                assert np.all(np.isfinite(value))
            assert effect.peak_penetration < 0.003


def test_same_batch_same_effects(handmade):
    scenes, effects = handmade
    second_run = PairSimulator(PHYSICS).simulate(scenes)
    for first, second in zip(effects, second_run, strict=True):
        for a, b in zip(first, second, strict=True):
            assert np.array_equal(a.delta_position, b.delta_position) and np.array_equal(a.contact_points, b.contact_points)


def test_a_batch_cut_into_parts_has_the_effects_of_the_whole():
    """A GPU process hands the effects of a simulated batch to host workers in parts of its worlds: the
    parts' effects must be the whole batch's, bit for bit (contacts and trajectories included)."""
    scenes = handmade_scenes()
    batch = PairSimulator(PHYSICS).run(scenes)
    whole = batch.effects(trajectories=True)
    assert any(e.contact for effects in whole for e in effects)
    for parts in (2, 3, 5):
        pieces = batch.split(parts)
        assert [len(p.scenes) for p in pieces] == ([2, 1] if parts == 2 else [1, 1, 1])
        joined = [effects for piece in pieces for effects in piece.effects(trajectories=True)]
        for first, second in zip(whole, joined, strict=True):
            for a, b in zip(first, second, strict=True):
                for field in dataclasses.fields(Effect):
                    assert np.array_equal(getattr(a, field.name), getattr(b, field.name)), field.name


def test_a_reused_model_gives_the_effects_of_a_new_one():
    """Batches of primitives reuse one model per size, rewritten in place: the rewritten model must hold
    what a new one of the same scenes holds (every array), and give the same effects, bit for bit."""
    from relsim.pair_world import PairWorld

    actions = ActionConfig(adaptive=False)
    first = [sample_scene(i, seed=1, scene=SceneConfig(), actions=actions) for i in range(6)]
    second = [
        dataclasses.replace(s, actions=s.actions[:4])
        for s in (sample_scene(i, seed=2, scene=SceneConfig(), actions=actions) for i in range(6))
    ]
    assert {type(s.anchor.shape) for s in first} != {type(s.anchor.shape) for s in second} or any(
        type(a.referrant.shape) is not type(b.referrant.shape) for a, b in zip(first, second, strict=True)
    )  # the kinds change between the batches
    simulator = PairSimulator(PHYSICS)
    simulator.run([dataclasses.replace(s, actions=s.actions[:1]) for s in first])  # builds the model
    reused = simulator.simulate(second, trajectories=True)  # rewrites it
    new = PairSimulator(PHYSICS, reuse=False).simulate(second, trajectories=True)
    for first_effects, second_effects in zip(reused, new, strict=True):
        for a, b in zip(first_effects, second_effects, strict=True):
            for field in dataclasses.fields(Effect):
                assert np.array_equal(getattr(a, field.name), getattr(b, field.name)), field.name
    loaded = simulator._reusable[6].model
    built = PairWorld(second, PHYSICS, device="cpu", use_graph=False, reuse=True).model
    for name, value in vars(built).items():
        if hasattr(value, "numpy") and not name.startswith("bvh_"):  # the ray-casting BVH is filled per state
            assert np.array_equal(getattr(loaded, name).numpy(), value.numpy()), name


def assert_same_effects(first, second):
    for first_effects, second_effects in zip(first, second, strict=True):
        assert len(first_effects) == len(second_effects)
        for a, b in zip(first_effects, second_effects, strict=True):
            for field in dataclasses.fields(Effect):
                assert np.array_equal(getattr(a, field.name), getattr(b, field.name)), field.name


def test_a_small_batch_stepped_in_a_larger_model_gives_its_own_effects():
    """On the GPU the last, smaller batch of a recording is stepped in the kept model of the full batch
    size, its spare worlds repeating its scenes: the effects must be those of a model of its own size."""
    actions = ActionConfig(adaptive=False)
    full = [sample_scene(i, seed=5, scene=SceneConfig(), actions=actions) for i in range(7)]
    small = [dataclasses.replace(s, actions=s.actions[:3]) for s in full[:3]]
    small[1] = dataclasses.replace(small[1], actions=small[1].actions[:2])  # the action counts differ
    padding = PairSimulator(PHYSICS, pad=True)
    padding.run([dataclasses.replace(s, actions=s.actions[:1]) for s in full])
    padded = padding.run(small)
    assert list(padding._reusable) == [7]  # no model was built for 3 worlds
    assert [len(a.body_q[0]) for a in padded.actions] == [3, 3, 3] and len(padded.layout.anchor_shapes) == 3
    alone = PairSimulator(PHYSICS, pad=False)
    assert_same_effects(padded.effects(trajectories=True), alone.simulate(small, trajectories=True))
    assert list(alone._reusable) == [3]


def test_scene_arrays_of_parts_join_into_those_of_the_batch():
    """The pipeline's workers make the arrays of parts of a batch; joined they must be the batch's, also
    when the parts' scenes have different numbers of actions or other shapes than primitives."""
    from relsim.pair_world import SceneArrays, scene_arrays

    scenes = [sample_scene(i, seed=6, scene=SceneConfig(), actions=ActionConfig()) for i in range(5)]
    scenes[3] = dataclasses.replace(scenes[3], actions=scenes[3].actions[:2])
    whole = scene_arrays(scenes, PHYSICS)
    joined = SceneArrays.concatenate([scene_arrays(scenes[:3], PHYSICS), scene_arrays(scenes[3:], PHYSICS)])
    for field in dataclasses.fields(SceneArrays):
        assert np.array_equal(getattr(whole, field.name), getattr(joined, field.name)), field.name
    assert whole.action_counts.tolist() == [len(s.actions) for s in scenes]
    assert np.all(whole.displacements[3, 2:] == 0)
    np.testing.assert_allclose(
        whole.displacements[0, 0], scenes[0].anchor.pose.rotation @ scenes[0].actions[0].displacement, rtol=1e-6
    )
    assert np.array_equal(whole.take(np.array([4, 0, 4])).indices, [4, 0, 4])
    knife = dataclasses.replace(scenes[0], anchor=dataclasses.replace(scenes[0].anchor, shape=Knife()))
    mixed = SceneArrays.concatenate([scene_arrays([knife], PHYSICS), scene_arrays(scenes[1:], PHYSICS)])
    assert mixed.kinds is None and mixed.anchor_scales is None and len(mixed) == 5


def test_a_rewritten_model_derives_newtons_collision_data_for_many_shapes():
    """The rewrite computes the broad-phase radii, local bounds, contact-reduction voxel grids and inverse
    inertias of all shapes at once; on 400 scenes of every kind and size they must equal what Newton's
    builder derives for the same scenes, value for value."""
    from relsim.pair_world import PairWorld

    first = [sample_scene(i, seed=3, scene=SceneConfig(), actions=ActionConfig()) for i in range(400)]
    second = [sample_scene(i, seed=4, scene=SceneConfig(), actions=ActionConfig()) for i in range(400)]
    world = PairWorld(first, PHYSICS, device="cpu", use_graph=False, reuse=True)
    world.load(second)
    built = PairWorld(second, PHYSICS, device="cpu", use_graph=False, reuse=True).model
    for name in (
        "shape_scale",
        "shape_collision_radius",
        "shape_collision_aabb_lower",
        "shape_collision_aabb_upper",
        "_shape_voxel_resolution",
        "body_inertia",
        "body_inv_inertia",
    ):
        assert np.array_equal(getattr(world.model, name).numpy(), getattr(built, name).numpy()), name


def turned_anchor_scene():
    """A box anchor away from the origin and turned by 0.7 rad, a cuboid turned by 0.2 rad (world) in free space."""
    anchor = SceneObject(Cuboid((0.1, 0.08, 0.06)), Pose.from_xyz_yaw((0.3, -0.2, 0.1), 0.7), name="anchor")
    referrant = SceneObject(Cuboid((0.05, 0.04, 0.03)), Pose.from_xyz_yaw((0.05, 0.3, 0.25), 0.2), name="referrant")
    return PairScene(3, anchor, referrant, (fixed(X, 0.12), fixed(Y + Z, 0.1)))


def test_trajectories_end_at_the_final_pose():
    scene = handmade_scenes()[1]
    scene = PairScene(scene.index, scene.anchor, scene.referrant, scene.actions[:2])
    effects = PairSimulator(PHYSICS).simulate([scene], trajectories=True)[0]
    for action, effect in zip(scene.actions, effects, strict=True):
        assert effect.trajectory.shape == (PHYSICS.samples, 7) == (10, 7)
        np.testing.assert_allclose(effect.trajectory[-1, :3], scene.referrant.pose.position + effect.delta_position, atol=1e-6)
        assert np.linalg.norm(effect.trajectory[0, :3] - scene.referrant.pose.position) < action.magnitude


def test_trajectories_of_a_turned_anchor_are_in_its_frame():
    """Positions R_a^T (p - p_a) and orientations R_a^T R: a free referrant keeps its turn relative to the
    anchor, -0.5 rad about z, not its world yaw 0.2; actions move it along the anchor's axes."""
    scene = turned_anchor_scene()
    anchor = scene.anchor.pose
    start = anchor.rotation.T @ (scene.referrant.pose.position - anchor.position)
    relative = anchor.rotation.T @ scene.referrant.pose.rotation
    effects = PairSimulator(PHYSICS).simulate([scene], trajectories=True)[0]
    for action, effect in zip(scene.actions, effects, strict=True):
        assert not effect.contact
        np.testing.assert_allclose(effect.delta_position, action.displacement, atol=0.02 * action.magnitude)
        np.testing.assert_allclose(effect.delta_position_world, anchor.rotation @ effect.delta_position, atol=1e-9)
        np.testing.assert_allclose(effect.trajectory[-1, :3], start + effect.delta_position, atol=1e-6)
        final = Pose.from_quaternion((0, 0, 0), effect.trajectory[-1, 3:]).rotation
        expected = rotation_matrix(effect.delta_rotation) @ relative  # the change, anchor frame, then the start
        np.testing.assert_allclose(final, expected, atol=1e-5)
        for row in effect.trajectory:
            orientation = Pose.from_quaternion((0, 0, 0), row[3:]).rotation
            assert np.linalg.norm(rotation_vector(orientation @ relative.T)) < 2e-3  # a free referrant does not turn
        assert Pose.from_quaternion((0, 0, 0), effect.trajectory[0, 3:]).yaw == pytest.approx(-0.5, abs=2e-3)
        # The voxel displacement is counted in relvox's pair frame of the anchor.
        frame = pair_frame(scene.anchor)
        world_start, world_end = scene.referrant.pose.position, scene.referrant.pose.position + effect.delta_position_world
        voxels = VOXEL_GRID.index_of(frame.rotation.T @ (world_end - frame.position)) - VOXEL_GRID.index_of(
            frame.rotation.T @ (world_start - frame.position)
        )
        assert np.array_equal(effect.voxel_displacement, voxels)


def test_contact_flags_do_not_depend_on_the_time_step():
    """Samples come every sample_period seconds (25 steps at 4 ms, 100 at 1 ms), so the same instants are
    sampled at every dt and clear contact / no-contact actions keep their flags."""
    scenes = [handmade_scenes()[0], handmade_scenes()[2]]
    flags, counts = {}, {}
    for dt in (0.004, 0.002, 0.001):
        physics = PhysicsConfig(dt=dt)
        assert physics.samples == 10 and physics.sample_steps == round(0.1 / dt)
        effects = PairSimulator(physics).simulate(scenes, trajectories=True)
        flags[dt] = [e.contact for scene_effects in effects for e in scene_effects]
        counts[dt] = {len(e.trajectory) for scene_effects in effects for e in scene_effects}
    assert flags[0.004] == flags[0.002] == flags[0.001] == [True, False, True, False, True, True, False]
    assert counts[0.004] == counts[0.002] == counts[0.001] == {10}


def test_the_sample_period_is_validated_and_old_configs_still_load():
    assert PhysicsConfig().sample_steps == 25 and PhysicsConfig().samples == 10  # as sample_every = 25 was
    assert PhysicsConfig(dt=0.001).sample_steps == 100
    for build in (
        lambda: PhysicsConfig(sample_period=0.03),  # 7.5 steps
        lambda: PhysicsConfig(sample_period=0.3),  # 1 s is not a whole number of 0.3 s periods
        lambda: PhysicsConfig(dt=0.003),  # 0.1 s is not a whole number of 3 ms steps
        lambda: PhysicsConfig(sample_period=0.0),
    ):
        with pytest.raises(ValueError, match="physics.sample_period"):
            build()
    legacy = dataclasses.asdict(PhysicsConfig(dt=0.002))
    del legacy["sample_period"], legacy["point_friction"]
    old = PhysicsConfig.from_dict({**legacy, "sample_every": 50})
    assert old.sample_period == pytest.approx(0.1) and old.sample_steps == 50 and old.point_friction is False


def test_agrees_with_an_independent_mujoco_model():
    """On scenes where the anchor is in reach, relsim and MuJoCo agree on which actions touch and on delta p
    where the anchor mattered. Measured with point friction on these 6 scenes: contact agreement 98.1 %,
    median |delta p| difference on the 50 contact actions 1.8 mm, free actions 0.009 mm (12 scenes:
    98.6 % and 3.3 mm; friction patches gave 98.1 % and 1.8 mm here, 98.6 % and 3.3 mm on 12)."""
    scenes = [sample_scene(i, seed=11, scene=SceneConfig(placement="near"), actions=ActionConfig()) for i in range(6)]
    ours = PairSimulator(PHYSICS).simulate(scenes)
    differences, agree, free = [], [], []
    for scene, effects in zip(scenes, ours, strict=True):
        for effect, reference in zip(effects, simulate_reference(scene, PHYSICS), strict=True):
            difference = float(np.linalg.norm(effect.delta_position - reference.delta_position))
            agree.append(effect.contact == reference.contact)
            (differences if effect.contact or reference.contact else free).append(difference)
    assert len(differences) >= 20  # the scenes do exercise contact
    assert np.median(differences) <= 0.006
    assert np.mean(agree) >= 0.9
    assert np.median(free) <= 0.001


def test_cuda_requested_without_a_gpu_is_refused():
    from relsim.engine import warp_and_newton

    if warp_and_newton()[0].get_cuda_device_count() > 0:
        pytest.skip("this machine has a CUDA device; the refusal is for machines without one")
    with pytest.raises(ValueError, match="not available"):
        PairSimulator(PHYSICS, device="cuda:0")


def test_inertia_of_the_solids():
    from relsim.inertia import solid_inertia
    from relsim.physics import rotation_vector

    np.testing.assert_allclose(solid_inertia(Sphere(0.1), 2.0), np.eye(3) * 0.008)
    np.testing.assert_allclose(np.diag(solid_inertia(Cuboid((0.1, 0.2, 0.3)), 12.0)), [0.13, 0.1, 0.05])
    angle = 0.3
    turn = Pose.from_euler((0, 0, 0), roll=angle).rotation
    np.testing.assert_allclose(rotation_vector(turn), [angle, 0, 0], atol=1e-12)
    assert math.isclose(np.linalg.norm(rotation_vector(np.eye(3))), 0.0)
