"""Physics against analytic cases and against an independent MuJoCo model of the same scenes."""

import math

import numpy as np
import pytest

from relsim import Action, ActionConfig, PairScene, PhysicsConfig, SceneConfig, action_directions, sample_scene
from relsim.mujoco_reference import simulate_reference
from relsim.physics import VOXEL_GRID, PairSimulator
from relvox import Cuboid, Cylinder, Pose, SceneObject, Sphere

PHYSICS = PhysicsConfig()
X, Y, Z = np.eye(3)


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
    again = PairSimulator(PHYSICS).simulate(scenes)
    for first, second in zip(effects, again, strict=True):
        for a, b in zip(first, second, strict=True):
            assert np.array_equal(a.delta_position, b.delta_position) and np.array_equal(a.contact_points, b.contact_points)


def test_trajectories_end_at_the_final_pose():
    scene = handmade_scenes()[1]
    scene = PairScene(scene.index, scene.anchor, scene.referrant, scene.actions[:2])
    effects = PairSimulator(PHYSICS).simulate([scene], trajectories=True)[0]
    for action, effect in zip(scene.actions, effects, strict=True):
        assert effect.trajectory.shape == (PHYSICS.steps // PHYSICS.sample_every, 7)
        np.testing.assert_allclose(effect.trajectory[-1, :3], scene.referrant.pose.position + effect.delta_position, atol=1e-6)
        assert np.linalg.norm(effect.trajectory[0, :3] - scene.referrant.pose.position) < action.magnitude


def test_agrees_with_an_independent_mujoco_model():
    """On scenes where the anchor is in reach, relsim and MuJoCo agree on which actions touch (measured
    98.6 % on 12 scenes) and on delta p where the anchor mattered (measured median 3.1 mm)."""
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
    from relsim.physics import _warp_and_newton

    if _warp_and_newton()[0].get_cuda_device_count() > 0:
        pytest.skip("this machine has a CUDA device; the refusal is for machines without one")
    with pytest.raises(ValueError, match="not available"):
        PairSimulator(PHYSICS, device="cuda:0")


def test_inertia_of_the_solids():
    from relsim.physics import rotation_vector, solid_inertia

    np.testing.assert_allclose(solid_inertia(Sphere(0.1), 2.0), np.eye(3) * 0.008)
    np.testing.assert_allclose(np.diag(solid_inertia(Cuboid((0.1, 0.2, 0.3)), 12.0)), [0.13, 0.1, 0.05])
    angle = 0.3
    turn = Pose.from_euler((0, 0, 0), roll=angle).rotation
    np.testing.assert_allclose(rotation_vector(turn), [angle, 0, 0], atol=1e-12)
    assert math.isclose(np.linalg.norm(rotation_vector(np.eye(3))), 0.0)
