"""The table's actions and effects are world-aligned: action i means the same whatever the anchor's turn."""

import dataclasses

import numpy as np

from relembed.data import _scene_row
from relembed.models import ACTION_SCALE, TARGET_VOXEL
from relsim import ActionConfig, SceneConfig, action_directions, sample_scene
from relsim.physics import Effect
from relsim.schema import encode_scene

ACTIONS = ActionConfig(release=False)  # the pushes: a release has no direction to turn
PAPER = SceneConfig(placement="mixed", thin_fraction=0.0, turned_fraction=0.0)


def effects_of(scene, rng):
    """Well-formed effects whose world and anchor-frame changes agree (as the simulator's do)."""
    rotation = scene.anchor.pose.rotation
    effects = []
    for action in scene.actions:
        anchor_frame = rng.normal(size=3)
        effects.append(
            Effect(
                delta_position_world=rotation @ anchor_frame,
                delta_position=anchor_frame,
                delta_rotation=rng.normal(size=3) * 0.01,
                voxel_displacement=rng.integers(-20, 20, 3).astype(np.int32),
                contact=True,
                contact_points=np.zeros((0, 3)),
                contact_normals=np.zeros((0, 3)),
                contact_mean=rng.normal(size=3) * 0.05,
                contact_covariance=np.zeros((3, 3)),
                contact_samples=1,
                peak_penetration=0.0,
                trajectory=np.zeros((0, 7)),
                outcome="falls" if action.is_release else "",
            )
        )
    return effects


def test_unturned_anchors_give_the_targets_of_the_anchor_frame_bit_for_bit():
    rng = np.random.default_rng(0)
    for index in range(8):
        scene = sample_scene(index, seed=0, scene=PAPER, actions=ACTIONS)
        effects = effects_of(scene, rng)
        row = _scene_row(encode_scene(scene, effects))
        expected_actions = np.array([np.concatenate([a.displacement / ACTION_SCALE, a.one_hot]) for a in scene.actions])
        np.testing.assert_array_equal(row[2], expected_actions)
        np.testing.assert_array_equal(row[5], np.array([e.delta_position for e in effects]))
        np.testing.assert_array_equal(row[6], np.array([e.delta_rotation for e in effects]))
        np.testing.assert_array_equal(row[8], np.array([e.contact_mean for e in effects]) / TARGET_VOXEL)


def test_turned_anchors_give_world_aligned_actions_and_effects():
    rng = np.random.default_rng(1)
    config = dataclasses.replace(PAPER, placement="near", turned_fraction=1.0)
    world = np.concatenate([action_directions(18), action_directions(18)])
    for index in range(4):
        scene = sample_scene(index, seed=2, scene=config, actions=ACTIONS)
        rotation = scene.anchor.pose.rotation
        assert not np.allclose(rotation, np.eye(3))
        effects = effects_of(scene, rng)
        row = _scene_row(encode_scene(scene, effects))
        magnitudes = np.array([a.magnitude for a in scene.actions])
        np.testing.assert_allclose(row[2][:, :3] * ACTION_SCALE, world * magnitudes[:, None], atol=1e-12)
        np.testing.assert_allclose(row[5], np.array([e.delta_position_world for e in effects]), atol=1e-12)
        np.testing.assert_allclose(row[6], np.array([rotation @ e.delta_rotation for e in effects]), atol=1e-12)
        np.testing.assert_allclose(row[8], np.array([rotation @ e.contact_mean for e in effects]) / TARGET_VOXEL, atol=1e-12)
