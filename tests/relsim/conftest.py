"""Shared helpers of the relsim tests."""

import numpy as np
import pytest

from relsim import ActionConfig, SceneConfig, sample_scene
from relsim.physics import RELEASE_OUTCOMES, Effect


def synthetic_effects(scene, rng):
    """Random but well-formed effects for every action (format tests need no physics)."""
    effects = []
    for action in scene.actions:
        contacts = int(rng.integers(0, 4))
        covariance = rng.normal(size=(3, 3))
        effects.append(
            Effect(
                delta_position_world=rng.normal(size=3),
                delta_position=rng.normal(size=3),
                delta_rotation=rng.normal(size=3) * 0.01,
                voxel_displacement=rng.integers(-20, 20, 3).astype(np.int32),
                contact=contacts > 0,
                contact_points=rng.normal(size=(contacts, 3)),
                contact_normals=rng.normal(size=(contacts, 3)),
                contact_mean=rng.normal(size=3),
                contact_covariance=covariance @ covariance.T,
                contact_samples=contacts * 3,
                peak_penetration=float(rng.random() * 1e-3),
                trajectory=rng.normal(size=(int(rng.integers(0, 3)), 7)),
                outcome=str(rng.choice(RELEASE_OUTCOMES)) if action.is_release else "",
            )
        )
    return effects


@pytest.fixture
def synthetic_records():
    rng = np.random.default_rng(0)
    scenes = [sample_scene(i, seed=0, scene=SceneConfig(), actions=ActionConfig()) for i in range(40)]
    return [(scene, synthetic_effects(scene, rng)) for scene in scenes]


@pytest.fixture
def push_records():
    """Four scenes of pushes only, as schema version 1 held them."""
    rng = np.random.default_rng(0)
    scenes = [sample_scene(i, seed=0, scene=SceneConfig(), actions=ActionConfig(release=False)) for i in range(4)]
    return [(scene, synthetic_effects(scene, rng)) for scene in scenes]
