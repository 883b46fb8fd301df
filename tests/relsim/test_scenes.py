"""Scene sampling, placement geometry, actions, specs and configs (no physics)."""

import json
import math

import numpy as np
import pytest

from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig, action_directions, read_scene_specs, sample_scene
from relsim.config import LEGACY_SCENE_FIELDS
from relsim.placement import separation
from relsim.scenes import MIN_GAP, scene_from_spec, scene_to_spec
from relvox import Cuboid, Cylinder, Pose, SceneObject, Sphere


def _grid(low, high, spacing):
    return np.linspace(low, high, max(2, int(np.ceil((high - low) / spacing)) + 1))


def surface_samples(obj, spacing=0.002):
    """Points on the surface of an upright primitive, every ``spacing`` at most, for a brute-force distance."""
    shape = obj.shape
    if isinstance(shape, Sphere):
        n = int(4 * math.pi * shape.radius**2 / spacing**2) + 1
        i = np.arange(n) + 0.5
        phi, theta = np.arccos(1 - 2 * i / n), math.pi * (1 + 5**0.5) * i
        local = shape.radius * np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    elif isinstance(shape, Cylinder):
        r, h = shape.radius, shape.height
        angles = _grid(0, 2 * math.pi, spacing / r)
        heights = _grid(-h / 2, h / 2, spacing)
        a, z = np.meshgrid(angles, heights)
        side = np.stack([r * np.cos(a).ravel(), r * np.sin(a).ravel(), z.ravel()], axis=1)
        radii = _grid(0, r, spacing)
        rr, aa = np.meshgrid(radii, angles)
        disc = np.stack([(rr * np.cos(aa)).ravel(), (rr * np.sin(aa)).ravel()], axis=1)
        caps = [np.column_stack([disc, np.full(len(disc), sign * h / 2)]) for sign in (-1, 1)]
        local = np.concatenate([side, *caps])
    else:
        half = 0.5 * np.array(shape.size)
        faces = []
        for axis in range(3):
            u, v = [a for a in range(3) if a != axis]
            gu, gv = np.meshgrid(_grid(-half[u], half[u], spacing), _grid(-half[v], half[v], spacing))
            for sign in (-1, 1):
                face = np.zeros((gu.size, 3))
                face[:, u], face[:, v], face[:, axis] = gu.ravel(), gv.ravel(), sign * half[axis]
                faces.append(face)
        local = np.concatenate(faces)
    return obj.pose.transform_points(local)


def test_directions_are_the_axes_and_diagonals_in_a_fixed_order():
    d18, d26 = action_directions(18), action_directions(26)
    assert d18.shape == (18, 3) and d26.shape == (26, 3)
    np.testing.assert_allclose(np.linalg.norm(d26, axis=1), 1.0)
    assert len({tuple(np.round(v, 6)) for v in d26}) == 26
    assert np.array_equal(np.abs(d18[:6]).sum(axis=1), np.ones(6))  # the axes first
    np.testing.assert_allclose(d26[:18], d18)
    assert np.all(np.count_nonzero(np.round(d26[18:], 6), axis=1) == 3)
    with pytest.raises(ValueError, match="18 or 26"):
        action_directions(20)


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        (SceneObject(Cuboid((0.1, 0.1, 0.1))), SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((0.13, 0, 0))), 0.03),
        (SceneObject(Sphere(0.05)), SceneObject(Sphere(0.02), Pose.from_xyz_yaw((0.0, 0.1, 0.0))), 0.03),
        (SceneObject(Cylinder(0.05, 0.1)), SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((0.0, 0.0, 0.12))), 0.02),
        (
            SceneObject(Cuboid((0.1, 0.1, 0.1))),
            SceneObject(Sphere(0.05), Pose.from_xyz_yaw((0.1, 0.1, 0.0))),
            math.hypot(0.05, 0.05) - 0.05,
        ),
        (SceneObject(Cuboid((0.1, 0.1, 0.1))), SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((0.08, 0, 0))), 0.0),
        # A box turned 45 degrees meets the other with its edge: 0.05 * sqrt(2) from its centre.
        (
            SceneObject(Cuboid((0.1, 0.1, 0.1))),
            SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((0.15, 0, 0), math.pi / 4)),
            0.1 - 0.05 * math.sqrt(2),
        ),
    ],
)
def test_separation_on_analytic_cases(a, b, expected):
    assert separation(a, b) == pytest.approx(expected, abs=1e-12)
    assert separation(b, a) == pytest.approx(expected, abs=1e-12)


def brute_force_distance(points_a, points_b, chunk=2000):
    return min(
        float(np.sqrt(((points_a[:, None, :] - points_b[None, start : start + chunk, :]) ** 2).sum(-1)).min())
        for start in range(0, len(points_b), chunk)
    )


def test_separation_matches_a_brute_force_surface_distance():
    for index in range(12):
        scene = sample_scene(index, seed=5, scene=SceneConfig(placement="near"), actions=ActionConfig())
        exact = separation(scene.anchor, scene.referrant)
        points_a, points_b = surface_samples(scene.anchor, 0.003), surface_samples(scene.referrant, 0.003)
        # Only points near the other object's box can hold the minimum distance.
        reach = exact + 0.01
        near_a = points_a[np.all(np.abs(points_a - np.clip(points_a, *scene.referrant.world_bounds())) <= reach, axis=1)]
        near_b = points_b[np.all(np.abs(points_b - np.clip(points_b, *scene.anchor.world_bounds())) <= reach, axis=1)]
        brute = brute_force_distance(near_a, near_b)
        # Surface samples 3 mm apart overestimate the distance by at most about one spacing.
        assert exact - 1e-9 <= brute <= exact + 0.004, (index, exact, brute)


def test_sampled_scenes_follow_the_config():
    config = SceneConfig(placement="mixed", **LEGACY_SCENE_FIELDS)  # the paper's sampler
    for index in range(60):
        scene = sample_scene(index, seed=1, scene=config, actions=ActionConfig())
        referrant = scene.referrant
        assert np.linalg.norm(referrant.pose.position) <= config.max_distance
        assert abs(referrant.pose.yaw) <= config.yaw_range + 1e-12
        assert referrant.pose.rotation[2, 2] == pytest.approx(1.0)  # upright
        assert separation(scene.anchor, referrant) >= MIN_GAP - 1e-9
        assert np.array_equal(scene.anchor.pose.position, np.zeros(3))
        for obj in (scene.anchor, referrant):
            extent = np.diff(obj.shape.local_bounds(), axis=0)[0]
            assert np.all((extent >= 0.04 - 1e-12) & (extent <= 0.2 + 1e-12))
        fixed = [a for a in scene.actions if a.kind == "fixed"]
        adaptive = [a for a in scene.actions if a.kind == "adaptive"]
        assert len(fixed) == len(adaptive) == 18
        assert len({a.magnitude for a in fixed}) == 1 and 0.05 <= fixed[0].magnitude <= 0.2
        for action in adaptive:  # the adaptive magnitude is the centre distance
            assert action.magnitude == pytest.approx(scene.centre_distance, rel=1e-12)


def test_near_placements_sit_within_the_near_gap():
    config = SceneConfig(placement="near", near_gap=0.03)
    gaps = [
        separation((s := sample_scene(i, seed=2, scene=config, actions=ActionConfig())).anchor, s.referrant) for i in range(40)
    ]
    assert min(gaps) >= MIN_GAP - 1e-9 and max(gaps) <= 0.03 + 1e-6


def test_scenes_depend_only_on_seed_and_index():
    config, actions = SceneConfig(), ActionConfig()
    first = sample_scene(7, seed=3, scene=config, actions=actions)
    second = sample_scene(7, seed=3, scene=config, actions=actions)
    assert scene_to_spec(first) == scene_to_spec(second)
    assert scene_to_spec(sample_scene(7, seed=4, scene=config, actions=actions)) != scene_to_spec(first)
    assert scene_to_spec(sample_scene(8, seed=3, scene=config, actions=actions)) != scene_to_spec(first)


def test_specs_round_trip_and_errors(tmp_path):
    actions = ActionConfig(directions=26)
    scenes = [sample_scene(i, seed=0, scene=SceneConfig(), actions=actions) for i in range(3)]
    path = tmp_path / "specs.jsonl"
    path.write_text("# three scenes\n" + "\n".join(json.dumps(scene_to_spec(s)) for s in scenes) + "\n\n")
    loaded = read_scene_specs(path, actions=actions)
    assert [scene_to_spec(s) for s in loaded] == [scene_to_spec(s) for s in scenes]
    short = {
        "anchor": {"shape": {"kind": "cuboid", "size": [0.1, 0.1, 0.1]}},
        "referrant": {"shape": {"kind": "sphere", "radius": 0.03}, "position": [0.2, 0, 0], "yaw": 0.1},
        "fixed_magnitude": 0.1,
    }
    scene = scene_from_spec(0, short, actions=ActionConfig())
    assert len(scene.actions) == 37 and scene.referrant.pose.yaw == pytest.approx(0.1)
    assert scene.actions[-1].is_release and not any(a.is_release for a in scene.actions[:-1])
    assert len(scene_from_spec(0, short, actions=ActionConfig(release=False)).actions) == 36
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps(short) + "\n{not json\n")
    with pytest.raises(ValueError, match=r"bad.jsonl:2: not valid JSON"):
        read_scene_specs(bad, actions=ActionConfig())
    bad.write_text(json.dumps({**short, "referrant": {"shape": {"kind": "knife"}}}) + "\n")
    with pytest.raises(ValueError, match=r"bad.jsonl:1: .*knife"):
        read_scene_specs(bad, actions=ActionConfig())
    bad.write_text(json.dumps({k: v for k, v in short.items() if k != "fixed_magnitude"}) + "\n")
    with pytest.raises(ValueError, match="needs 'actions' or 'fixed_magnitude'"):
        read_scene_specs(bad, actions=ActionConfig())
    with pytest.raises(ValueError, match="cannot read scene specs"):
        read_scene_specs(tmp_path / "missing.jsonl", actions=ActionConfig())


def test_configs_validate_and_round_trip():
    config = RecordConfig(scenes=10, seed=3, worlds=4, actions=ActionConfig(directions=26))
    assert RecordConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert [list(b) for b in RecordConfig(scenes=5, worlds=2).batches()] == [[0, 1], [2, 3], [4]]
    assert PhysicsConfig().steps == 250 and ActionConfig().per_scene == 37 and ActionConfig(release=False).per_scene == 36
    # A config written before the release existed (every older file) has no release action.
    older = config.to_dict()
    del older["actions"]["release"]
    assert RecordConfig.from_dict(older).actions == ActionConfig(directions=26, release=False)
    for build, field in (
        (lambda: SceneConfig(size_range=(0.2, 0.1)), "scene.size_range"),
        (lambda: SceneConfig(kinds=("torus",)), "scene.kinds"),
        (lambda: ActionConfig(directions=6), "actions.directions"),
        (lambda: ActionConfig(release="yes"), "actions.release"),
        (lambda: PhysicsConfig(dt=0.0), "physics.dt"),
        (lambda: PhysicsConfig(sample_period=0.03), "physics.sample_period"),
        (lambda: RecordConfig(scenes=0), "scenes must be"),
        (lambda: RecordConfig(seed=-1), "seed must be"),
    ):
        with pytest.raises(ValueError, match=field):
            build()
    with pytest.raises(ValueError, match="not a relsim record config"):
        RecordConfig.from_dict({"scenes": 1})
