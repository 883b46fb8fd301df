"""relsim: pairwise object interactions simulated in parallel with Newton on warp, recorded to MCAP."""

from relsim.actions import Action, action_directions, make_actions
from relsim.config import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
from relsim.scenes import PairScene, read_scene_specs, sample_scene, scene_from_spec, scene_to_spec

__version__ = "0.1.0"

__all__ = [
    "Action",
    "ActionConfig",
    "PairScene",
    "PhysicsConfig",
    "RecordConfig",
    "SceneConfig",
    "action_directions",
    "make_actions",
    "read_scene_specs",
    "sample_scene",
    "scene_from_spec",
    "scene_to_spec",
]
