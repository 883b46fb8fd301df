"""The release action: the robot lets go and gravity acts; its outcome on scenes whose answer is known."""

import numpy as np
import pytest

from relsim import ActionConfig, PhysicsConfig
from relsim.physics import FALL_DROP, SLIDE_DISTANCE, TIP_ANGLE, PairSimulator, release_outcomes
from relsim.scenes import scene_from_spec, scene_to_spec

PHYSICS = PhysicsConfig()
#: A 20 x 20 x 10 cm block with its top face at z = 5 cm, and 6 cm cubes on it or around it.
BLOCK = {"shape": {"kind": "cuboid", "size": [0.2, 0.2, 0.1]}}
CUBE = {"kind": "cuboid", "size": [0.06, 0.06, 0.06]}
PUSH = {"kind": "fixed", "direction": [1, 0, 0], "magnitude": 0.05}


def spec(position, *, yaw=0.0, actions=(PUSH, {"kind": "release"})):
    return {"anchor": BLOCK, "referrant": {"shape": CUBE, "position": list(position), "yaw": yaw}, "actions": list(actions)}


@pytest.fixture(scope="module")
def released():
    specs = {
        "resting": spec((0.01, -0.02, 0.08)),  # squarely on the top face
        "overhanging": spec((0.12, 0.0, 0.08)),  # its centre of mass 2 cm beyond the edge at x = 0.1
        "in the air": spec((0.0, 0.3, 0.0)),  # beside the block, nothing below
        "corner": spec((0.09, 0.08, 0.08), yaw=0.3),  # turned, over the corner, its centre still inside
    }
    scenes = [scene_from_spec(i, s, actions=ActionConfig()) for i, s in enumerate(specs.values())]
    effects = PairSimulator(PHYSICS).simulate(scenes, trajectories=True)
    return dict(zip(specs, zip(scenes, effects, strict=True), strict=True))


def test_a_cube_resting_squarely_on_a_block_stays(released):
    for name in ("resting", "corner"):
        _, (push, release) = released[name]
        assert release.outcome == "stays" and push.outcome == ""
        moved = release.trajectory[:, :3] - release.trajectory[0, :3]
        assert np.abs(release.delta_position_world).max() < 1e-3 and np.abs(moved).max() < 1e-3, name
        assert np.linalg.norm(release.delta_rotation) < 3e-3 and release.contact, name


def test_an_overhanging_cube_tips_or_falls(released):
    _, (_, release) = released["overhanging"]
    assert release.outcome in ("tips", "falls") and release.delta_position_world[2] < -FALL_DROP


def test_a_cube_in_the_air_falls_freely(released):
    scene, (push, release) = released["in the air"]
    assert release.outcome == "falls" and not release.contact
    times = PHYSICS.sample_period * np.arange(1, PHYSICS.samples + 1)
    drop = scene.referrant.pose.position[2] - release.trajectory[:, 2]  # anchor at the origin, unturned
    # Semi-implicit Euler falls 0.5 g t (t + dt): 4 % ahead after 0.1 s, 0.4 % after 1 s.
    np.testing.assert_allclose(drop, 0.5 * PHYSICS.gravity * times**2, rtol=0.05)
    assert drop[-1] == pytest.approx(0.5 * PHYSICS.gravity * times[-1] ** 2, rel=0.01)
    assert np.abs(release.trajectory[:, :2] - scene.referrant.pose.position[:2]).max() < 1e-4
    # The fall of 4.9 m is counted in the voxels without wrapping, and the push before it is a push.
    assert release.voxel_displacement[2] == pytest.approx(-drop[-1] / 0.01, abs=1)
    assert np.abs(push.delta_position - [0.05, 0, 0]).max() < 2e-3


def test_the_release_changes_no_push_and_restores_the_robot():
    # Pushes before and after a release give the pushes' effects without it, bit for bit (the drives come
    # back), and a world beside it that pushes meanwhile keeps its robot.
    def batch(middle):
        on_top = scene_from_spec(0, spec((0.0, 0.0, 0.08), actions=(PUSH, middle, PUSH)), actions=ActionConfig())
        beside = scene_from_spec(1, spec((0.0, 0.3, 0.0), actions=(PUSH, PUSH, PUSH)), actions=ActionConfig())
        return PairSimulator(PHYSICS).simulate([on_top, beside])

    pushed, released = batch(PUSH), batch({"kind": "release"})
    for scene, action in ((0, 0), (0, 2), (1, 0), (1, 1), (1, 2)):
        want, got = pushed[scene][action], released[scene][action]
        assert np.array_equal(got.delta_position_world, want.delta_position_world), (scene, action)
        assert np.array_equal(got.delta_rotation, want.delta_rotation) and got.outcome == "", (scene, action)
    assert released[0][1].outcome == "stays" and abs(released[1][1].delta_position_world[2]) < 2e-3


def test_outcomes_follow_the_thresholds_in_order_of_precedence():
    start = np.zeros((1, 3)), np.eye(3)[None]

    def outcome(position, angle=0.0):
        half = 0.5 * angle
        pose = np.array([[[*position, np.sin(half), 0.0, 0.0, np.cos(half)]]])  # a turn about x
        return release_outcomes(*start, pose)[0]

    assert outcome((0, 0, 0)) == "stays"
    assert outcome((0.8 * SLIDE_DISTANCE, 0, -0.5 * FALL_DROP), 0.5 * TIP_ANGLE) == "stays"
    assert outcome((0.8 * SLIDE_DISTANCE, 0.8 * SLIDE_DISTANCE, 0)) == "slides"
    assert outcome((0.1, 0, 0), 1.2 * TIP_ANGLE) == "tips"
    assert outcome((0.1, 0, -1.1 * FALL_DROP), 3.0) == "falls"
    assert outcome((0, 0, 1.0)) == "stays"  # rising is no drop


def test_release_specs_round_trip_and_errors():
    scene = scene_from_spec(0, spec((0.0, 0.0, 0.08)), actions=ActionConfig())
    assert scene.actions[1].is_release and scene.actions[1].magnitude == 0.0
    assert scene_to_spec(scene)["actions"][1] == {"kind": "release"}
    assert scene_to_spec(scene_from_spec(0, scene_to_spec(scene), actions=ActionConfig())) == scene_to_spec(scene)
    with pytest.raises(ValueError, match="action 1: a release takes no magnitude"):
        scene_from_spec(0, spec((0.0, 0.0, 0.08), actions=(PUSH, {"kind": "release", "magnitude": 0.1})), actions=ActionConfig())
    with pytest.raises(ValueError, match="kind must be fixed, adaptive or release"):
        scene_from_spec(0, spec((0.0, 0.0, 0.08), actions=({**PUSH, "kind": "drop"},)), actions=ActionConfig())
    with pytest.raises(ValueError, match="action-type input"):
        scene.actions[1].one_hot  # noqa: B018


def test_a_release_that_diverges_is_cut_at_its_last_finite_sample():
    from relsim.pair_world import BatchLayout, RawAction, RawContacts
    from relsim.physics import _Frames, cut_diverged

    scenes = [scene_from_spec(i, spec((0.0, 0.3 + 0.1 * i, 0.0)), actions=ActionConfig()) for i in range(3)]
    frames = _Frames(scenes)
    poses = np.tile(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], np.float32), (5, 3, 1))
    poses[:, :, 2] = -np.arange(5, dtype=np.float32)[:, None] * 0.01
    poses[3:, 0] = np.nan  # world 0 diverges at sample 3
    poses[0:, 1] = np.nan  # world 1 at once
    poses[4:, 2] = np.nan  # world 2 too, but it is not released here
    # One contact per sample in each world (shape w is world w's).
    contact = RawContacts(
        np.arange(3), np.zeros((3, 3), np.float32), np.zeros((3, 3), np.float32), np.tile([0, 0, 1.0], (3, 1)), *np.zeros((2, 3))
    )
    layout = BatchLayout(anchor_shapes=np.arange(3), shape_world=np.arange(3))
    raw, diverged = cut_diverged(RawAction(poses, (contact,) * 5), [0, 1], frames, layout)
    assert diverged.tolist() == [True, True, False]
    assert np.array_equal(raw.body_q[3:, 0], np.broadcast_to(poses[2, 0], (2, 7)))
    np.testing.assert_allclose(raw.body_q[:, 1, :3], np.broadcast_to(frames.initial_positions[1], (5, 3)))
    assert np.isnan(raw.body_q[4, 2]).all()  # a held world is the simulator's to refuse
    assert [c.shape0.tolist() for c in raw.contacts] == [[0, -1, 2]] * 3 + [[-1, -1, 2]] * 2
    assert cut_diverged(RawAction(poses, (contact,) * 5), [2], frames, layout)[1].tolist() == [False, False, True]
