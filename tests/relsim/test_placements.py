"""The sampler's placements: what each one claims, the default mix, the frames of turned anchors, refusals."""

import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest

from relsim import ActionConfig, RecordConfig, SceneConfig, action_directions, sample_scene
from relsim.config import LEGACY_SCENE_FIELDS, MIX_PLACEMENTS, RECORD_PRESETS
from relsim.placement import separation
from relsim.scenes import LEAN_TILT_RANGE, STACK_YAW, TOUCH_GAP, overlapping, scene_to_spec
from relvox import Cuboid, Cylinder, Sphere, signed_distance

ACTIONS = ActionConfig(release=False)  # the actions the digests below were taken with: the paper's pushes
#: SHA-256 of the specs (JSON, sorted keys) of scenes 0..49 of seed 0, drawn by the sampler before the
#: placement mix with its default config (placement "mixed") and with "near" and "uniform".
PAPER_DIGESTS = {
    "mixed": "a45285a89ccf68be35c957298c6d568d13b6e6ca19e38dca6c2535a0eab97f8b",
    "near": "e42490de108013e31c6750b0df17347673c5e48ea544208bc946863676365121",
    "uniform": "bd95d036638dec67445568907fa4a4868e7226ffd20221907637014529f90032",
}
#: The placements the paper's "mixed" drew for those scenes (n: near, u: uniform).
PAPER_MIXED_DRAWN = "nnnnnnnnnnnnuunuunnuunnnnnuuuuuunnuuuunnunnnnnnnnn"


def scenes_of(placement, count=40, seed=0, **fields):
    config = SceneConfig(placement=placement, **fields)
    return [sample_scene(i, seed=seed, scene=config, actions=ACTIONS) for i in range(count)]


def z_bounds(obj):
    return obj.world_bounds()[:, 2]


def inside_top(anchor, xy):
    """Whether the horizontal point ``xy`` lies over the upright anchor's top face (a sphere's: its top point)."""
    local = anchor.pose.rotation.T @ np.array([*(xy - anchor.pose.position[:2]), 0.0])
    if isinstance(anchor.shape, Cuboid):
        return bool(np.all(np.abs(local[:2]) <= 0.5 * np.asarray(anchor.shape.size[:2]) + 1e-9))
    if isinstance(anchor.shape, Cylinder):
        return bool(np.linalg.norm(local[:2]) <= anchor.shape.radius + 1e-9)
    return bool(np.linalg.norm(local[:2]) <= 1e-9)


def tilt(obj):
    return math.acos(np.clip(obj.pose.rotation[2, 2], -1.0, 1.0))


@pytest.mark.parametrize("placement", sorted(PAPER_DIGESTS))
def test_paper_placements_draw_the_scenes_they_always_drew(placement):
    config = SceneConfig(placement=placement, **LEGACY_SCENE_FIELDS)
    scenes = [sample_scene(i, seed=0, scene=config, actions=ACTIONS) for i in range(50)]
    specs = json.dumps([scene_to_spec(s) for s in scenes], sort_keys=True)
    assert hashlib.sha256(specs.encode()).hexdigest() == PAPER_DIGESTS[placement]
    drawn = "".join(s.placement[0] for s in scenes)
    assert drawn == (PAPER_MIXED_DRAWN if placement == "mixed" else placement[0] * 50)


def test_resting_puts_the_bottom_on_the_top_face():
    for scene in scenes_of("resting", thin_fraction=0.5, turned_fraction=0.5):
        anchor, referrant = scene.anchor, scene.referrant
        assert scene.placement == "resting"
        assert -1e-9 <= z_bounds(referrant)[0] - z_bounds(anchor)[1] <= 0.001
        assert not overlapping(anchor, referrant)
        assert separation(anchor, referrant) <= 0.001
        assert inside_top(anchor, referrant.pose.position[:2])


def test_overhanging_puts_the_centre_beyond_the_top_edge():
    for scene in scenes_of("overhanging", turned_fraction=0.5):
        anchor, referrant = scene.anchor, scene.referrant
        assert not inside_top(anchor, referrant.pose.position[:2])
        assert referrant.pose.position[2] > z_bounds(anchor)[1]  # above the top, partly supported
        assert separation(anchor, referrant) <= 0.001
        assert not overlapping(anchor, referrant)
        if not isinstance(referrant.shape, Sphere) and not isinstance(anchor.shape, Sphere):
            assert -1e-9 <= z_bounds(referrant)[0] - z_bounds(anchor)[1] <= 0.001


def test_touching_leaves_a_gap_of_at_most_two_millimetres():
    gaps = [separation(s.anchor, s.referrant) for s in scenes_of("touching", thin_fraction=0.5, turned_fraction=0.5)]
    assert all(0.0 <= gap <= TOUCH_GAP + 1e-9 for gap in gaps)
    assert not any(overlapping(s.anchor, s.referrant) for s in scenes_of("touching", count=10))


def test_leaning_tilts_the_referrant_and_touches_without_overlap():
    for scene in scenes_of("leaning", count=30, turned_fraction=0.5):
        anchor, referrant = scene.anchor, scene.referrant
        assert LEAN_TILT_RANGE[0] - 1e-9 <= tilt(referrant) <= LEAN_TILT_RANGE[1] + 1e-9
        assert -1e-6 <= signed_distance(anchor, referrant) <= 0.001
        assert not overlapping(anchor, referrant)


@pytest.mark.parametrize("placement", ["stacked", "supporting"])
def test_stacks_are_aligned_blocks_one_on_the_other(placement):
    for scene in scenes_of(placement):
        anchor, referrant = scene.anchor, scene.referrant
        assert isinstance(anchor.shape, Cuboid) and isinstance(referrant.shape, Cuboid)
        for obj in (anchor, referrant):
            assert abs(math.atan2(obj.pose.rotation[1, 0], obj.pose.rotation[0, 0])) <= STACK_YAW + 1e-12
        lower, upper = (anchor, referrant) if placement == "stacked" else (referrant, anchor)
        assert -1e-9 <= z_bounds(upper)[0] - z_bounds(lower)[1] <= 0.001
        assert inside_top(lower, upper.pose.position[:2]) or inside_top(upper, lower.pose.position[:2])
        assert not overlapping(anchor, referrant)


def test_turned_anchors_stay_in_the_yaw_range_and_the_world_direction_of_each_action():
    config = SceneConfig(placement="near", turned_fraction=1.0, anchor_yaw_range=0.6)
    world = np.concatenate([action_directions(18), action_directions(18)])
    turned = 0
    for index in range(30):
        scene = sample_scene(index, seed=1, scene=config, actions=ACTIONS)
        rotation = scene.anchor.pose.rotation
        assert rotation[2, 2] == pytest.approx(1.0)
        yaw = math.atan2(rotation[1, 0], rotation[0, 0])
        assert abs(yaw) <= 0.6 + 1e-12
        turned += abs(yaw) > 0.01
        directions = np.array([rotation @ a.direction for a in scene.actions])
        np.testing.assert_allclose(directions, world, atol=1e-12)
    assert turned >= 25
    unturned = sample_scene(0, seed=1, scene=dataclasses.replace(config, turned_fraction=0.0), actions=ACTIONS)
    np.testing.assert_array_equal(unturned.anchor.pose.rotation, np.eye(3))
    np.testing.assert_array_equal(np.array([a.direction for a in unturned.actions]), world)


def test_thin_objects_have_a_height_in_the_thin_range():
    heights = {"anchor": [], "referrant": []}
    for scene in scenes_of("uniform", count=60, thin_fraction=1.0, thin_range=(0.015, 0.04)):
        for name in heights:
            obj = getattr(scene, name)
            height = float(np.diff(obj.shape.local_bounds()[:, 2])[0])
            if isinstance(obj.shape, Sphere):  # a ball is never flat
                assert height >= 0.04
                continue
            assert 0.015 <= height <= 0.04
            heights[name].append(height)
    assert all(min(h) < 0.02 and max(h) > 0.035 for h in heights.values())
    none = scenes_of("uniform", count=20, thin_fraction=0.0)
    assert all(np.diff(s.referrant.shape.local_bounds(), axis=0).min() >= 0.04 for s in none)


def test_the_default_mix_draws_its_shares():
    config = SceneConfig()
    assert config.placement == "mix"
    count = 2000
    scenes = [sample_scene(i, seed=3, scene=config, actions=ACTIONS) for i in range(count)]
    drawn = [s.placement for s in scenes]
    for name, share in config.placement_shares.items():
        tolerance = 4 * math.sqrt(share * (1 - share) / count)  # four standard errors of a binomial share
        assert abs(drawn.count(name) / count - share) <= tolerance, name
    assert set(drawn) <= set(MIX_PLACEMENTS)
    stacks = sum(p in ("stacked", "supporting") for p in drawn)
    turned = sum(
        abs(s.anchor.pose.rotation[1, 0]) > 1e-12
        for s, p in zip(scenes, drawn, strict=True)
        if p not in ("stacked", "supporting")
    )
    expected = config.turned_fraction * (count - stacks)
    assert abs(turned - expected) <= 4 * math.sqrt(expected)
    flat = [s for s in scenes if not isinstance(s.referrant.shape, Sphere)]  # a ball is never made flat
    thin = sum(float(np.diff(s.referrant.shape.local_bounds()[:, 2])[0]) <= config.thin_range[1] for s in flat)
    assert thin / len(flat) >= 0.9 * config.thin_fraction and thin / count >= 0.1
    assert config.placement_shares["resting"] >= 0.05 and config.turned_fraction >= 0.2 and config.thin_fraction >= 0.1


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"placement_mix": "near=0.5,uniform=0.4"}, "scene.placement_mix"),
        ({"placement_mix": "near=1.2,uniform=-0.2"}, "scene.placement_mix"),
        ({"placement_mix": "near=0.5,falling=0.5"}, "scene.placement_mix"),
        ({"placement_mix": "near=0.5,near=0.5"}, "scene.placement_mix"),
        ({"placement_mix": "mixed=1"}, "scene.placement_mix"),
        ({"placement_mix": "near=half,uniform=0.5"}, "scene.placement_mix"),
        ({"size_range": (-0.04, 0.2)}, "scene.size_range"),
        ({"size_range": (0.2, 0.04)}, "scene.size_range"),
        ({"thin_range": (0.001, 0.04)}, "scene.thin_range"),
        ({"thin_range": (0.015, 1.5)}, "scene.thin_range"),
        ({"thin_range": (0.04, 0.015)}, "scene.thin_range"),
        ({"near_gap": 0.8}, "scene.near_gap"),
        ({"near_gap": -0.01}, "scene.near_gap"),
        ({"placement": "floating"}, "scene.placement"),
        ({"thin_fraction": 1.5}, "scene.thin_fraction"),
        ({"turned_fraction": -0.1}, "scene.turned_fraction"),
        ({"anchor_yaw_range": 4.0}, "scene.anchor_yaw_range"),
        ({"kinds": ("sphere",)}, "scene.kinds"),
        ({"kinds": ("sphere",), "placement": "stacked"}, "scene.kinds"),
    ],
)
def test_impossible_sampler_options_are_refused_naming_the_field(fields, named):
    with pytest.raises(ValueError, match=named) as error:
        SceneConfig(**fields)
    assert "\n" not in str(error.value)


def test_a_mix_without_stacks_may_leave_out_cuboids():
    config = SceneConfig(kinds=("sphere",), placement_mix="near=0.5,resting=0.5")
    assert {type(s.referrant.shape) for s in [sample_scene(i, seed=0, scene=config, actions=ACTIONS) for i in range(5)]} == {
        Sphere
    }


def test_a_config_written_before_the_placement_mix_loads_as_the_sampler_that_wrote_it():
    old = RecordConfig().to_dict()
    old["scene"] = {k: v for k, v in old["scene"].items() if k not in ("placement_mix", "thin_fraction", "thin_range")}
    old["scene"] = {k: v for k, v in old["scene"].items() if k not in ("turned_fraction", "anchor_yaw_range")}
    old["scene"]["placement"] = "mixed"  # every recording before the mix stored one of the paper's placements
    old["actions"] = {k: v for k, v in old["actions"].items() if k != "release"}
    loaded = RecordConfig.from_dict(json.loads(json.dumps(old)))
    assert loaded.scene.thin_fraction == 0.0 and loaded.scene.turned_fraction == 0.0
    assert loaded.scene.placement == "mixed"
    specs = [scene_to_spec(sample_scene(i, seed=0, scene=loaded.scene, actions=loaded.actions)) for i in range(50)]
    assert hashlib.sha256(json.dumps(specs, sort_keys=True).encode()).hexdigest() == PAPER_DIGESTS["mixed"]
    new = RecordConfig()
    assert RecordConfig.from_dict(json.loads(json.dumps(new.to_dict()))) == new


def test_the_paper_preset_draws_the_paper_scenes_with_pushes_only():
    paper = RECORD_PRESETS["paper"]
    assert not paper.actions.release and paper.actions.per_scene == 36
    specs = [scene_to_spec(sample_scene(i, seed=0, scene=paper.scene, actions=paper.actions)) for i in range(50)]
    assert hashlib.sha256(json.dumps(specs, sort_keys=True).encode()).hexdigest() == PAPER_DIGESTS["mixed"]
    assert RECORD_PRESETS["relations"] == RecordConfig()
