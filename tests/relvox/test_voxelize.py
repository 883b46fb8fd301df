"""Voxelization: volumes against rigorous bounds, pair-grid invariances, errors, scene channels."""

import math

import numpy as np
import pytest

from relvox import (
    PAIR_CHANNELS,
    Cuboid,
    Cylinder,
    Grid,
    Knife,
    MeshShape,
    Pose,
    SceneObject,
    Sphere,
    anchor_centre,
    pair_frame,
    pair_grid,
    pair_grid_from_masks,
    pair_grids_from_masks,
    sample_primitive,
    scene_channels,
    scene_grid,
    voxelize,
)
from relvox.mask_batch import mask_pair_grids
from relvox.pose import rotation_about_z


def volume_bounds(shape, delta):
    """Exact bounds on the centre-sampled voxel volume of a convex solid.

    Every voxel cube whose centre is inside K lies within K dilated by delta = sqrt(3)/2 h, and the union
    of those cubes covers K eroded by delta (a point of the eroded body is within delta of the centre of
    the cube holding it, so that centre is in K). Hence V(K - delta) <= N h^3 <= V(K + delta), with the
    dilated volume from Steiner's formula V + S delta + M delta^2 + 4/3 pi delta^3.
    """
    if isinstance(shape, Cuboid):
        a, b, c = shape.size
        inner = max(a - 2 * delta, 0) * max(b - 2 * delta, 0) * max(c - 2 * delta, 0)
        outer = a * b * c + 2 * (a * b + b * c + a * c) * delta + math.pi * (a + b + c) * delta**2
    elif isinstance(shape, Cylinder):
        r, h = shape.radius, shape.height
        inner = math.pi * max(r - delta, 0) ** 2 * max(h - 2 * delta, 0)
        outer = math.pi * r * r * h + 2 * math.pi * r * (r + h) * delta + (math.pi * h + math.pi**2 * r) * delta**2
    else:
        r = shape.radius
        inner = 4 / 3 * math.pi * max(r - delta, 0) ** 3
        outer = 4 / 3 * math.pi * r**3 + 4 * math.pi * r * r * delta + 4 * math.pi * r * delta**2
    return inner, outer + 4 / 3 * math.pi * delta**3


def random_pose(rng, *, tilt=True):
    angles = rng.uniform(-math.pi, math.pi, 3) if tilt else (0.0, 0.0, rng.uniform(-math.pi, math.pi))
    return Pose.from_euler(rng.uniform(-0.1, 0.1, 3), roll=angles[0], pitch=angles[1], yaw=angles[2])


def test_voxel_volume_of_random_primitives_is_within_the_exact_bounds():
    rng = np.random.default_rng(10)
    grid = Grid.centered(60, 0.01)
    relative_errors = []
    for _ in range(60):
        shape = sample_primitive(rng)
        mask = voxelize(SceneObject(shape, random_pose(rng)), grid)
        volume = mask.sum() * grid.voxel_size**3
        low, high = volume_bounds(shape, math.sqrt(3) / 2 * grid.voxel_size)
        assert low <= volume <= high, (shape, volume, low, high)
        relative_errors.append(volume / shape.volume() - 1)
    # Centre sampling is unbiased: the errors of a random sample average out far inside the worst case.
    assert abs(np.mean(relative_errors)) < 0.02
    assert np.std(relative_errors) < 0.08


def test_finer_voxels_converge_to_the_analytic_volume():
    shape = Sphere(radius=0.073)
    obj = SceneObject(shape, Pose.from_xyz_yaw((0.0013, -0.0021, 0.0007)))
    errors = []
    for size in (0.02, 0.01, 0.005):
        grid = Grid.centered(round(0.2 / size), size)
        errors.append(abs(voxelize(obj, grid).sum() * size**3 / shape.volume() - 1))
    assert errors[2] < errors[0] and errors[2] < 0.01


def test_supersampling_keeps_thin_parts_that_centre_sampling_loses():
    knife = SceneObject(Knife(blade_size=(0.12, 0.003, 0.03)), Pose.from_xyz_yaw((0.0, 0.010, 0.0)))
    grid = Grid.centered(40, 0.01)
    centre = voxelize(knife, grid)
    conservative = voxelize(knife, grid, samples=4, fill_threshold=1 / 64)
    blade = grid.axis_centers(0) > 0.0
    assert not centre[blade].any()  # the 3 mm blade falls between voxel centres
    assert conservative[blade].sum() >= 12 * 3  # 12 cm long, 3 cm tall: at least one voxel per column
    with pytest.raises(ValueError, match="occupies no voxel"):
        voxelize(SceneObject(Cuboid((0.003, 0.1, 0.1)), Pose.from_xyz_yaw((0.010, 0, 0))), grid)


def test_mesh_shapes_voxelize_like_their_analytic_twins():
    rng = np.random.default_rng(11)
    grid = Grid.centered(30, 0.01)
    for _ in range(3):
        pose = random_pose(rng)
        box = Cuboid(tuple(rng.uniform(0.05, 0.15, 3)))
        analytic = voxelize(SceneObject(box, pose), grid)
        meshed = voxelize(SceneObject(MeshShape.from_trimesh(box.mesh()), pose), grid)
        assert np.array_equal(analytic, meshed)


def test_pair_grid_layout_channels_and_anchor_centring():
    anchor = SceneObject(Cuboid((0.1, 0.06, 0.08)), Pose.from_xyz_yaw((0.4, -0.2, 0.3), 0.0))
    referrant = SceneObject(Sphere(0.05), Pose.from_xyz_yaw((0.55, -0.2, 0.3)))
    grid = pair_grid(anchor, referrant)
    assert grid.shape == (3, 100, 100, 100) and grid.dtype == bool
    assert PAIR_CHANNELS == ("both", "anchor", "referrant")
    assert np.array_equal(grid[0], grid[1] | grid[2])
    assert not (grid[1] & grid[2]).any()
    indices = np.argwhere(grid[1])
    assert np.array_equal(indices.min(axis=0), [45, 47, 46]) and np.array_equal(indices.max(axis=0), [54, 52, 53])
    # The referrant sits 15 cm along +x of the anchor.
    assert np.argwhere(grid[2]).mean(axis=0) == pytest.approx([64.5, 49.5, 49.5])


def test_pair_grid_translates_only_unless_asked_to_remove_the_yaw():
    anchor = SceneObject(Cuboid((0.12, 0.05, 0.05)), Pose.from_xyz_yaw((0, 0, 0), 0.0))
    referrant = SceneObject(Cuboid((0.04, 0.04, 0.04)), Pose.from_xyz_yaw((0.2, 0.0, 0.0), 0.0))
    small = Grid.centered(50, 0.01)
    reference = pair_grid(anchor, referrant, grid=small)
    turned_anchor = SceneObject(anchor.shape, Pose.from_xyz_yaw((0, 0, 0), math.pi / 2))
    turned_referrant = SceneObject(referrant.shape, Pose.from_xyz_yaw((0.0, 0.2, 0.0), math.pi / 2))
    assert np.array_equal(pair_grid(turned_anchor, turned_referrant, grid=small, remove_yaw=True), reference)
    # The default (the paper's) keeps the world's axes: the turned pair shows the referrant along +y.
    turned = pair_grid(turned_anchor, turned_referrant, grid=small)
    assert np.argwhere(turned[2]).mean(axis=0) == pytest.approx([24.5, 44.5, 24.5])
    assert np.array_equal(turned[1], np.swapaxes(reference[1], 0, 1))
    assert pair_frame(turned_anchor).rotation.tolist() == np.eye(3).tolist()


def test_pair_grid_centres_the_anchor_bounding_box_not_its_origin():
    # Origin where the blade meets the handle; the blade is thickened so that 1 cm voxels keep it.
    knife = SceneObject(Knife(blade_size=(0.12, 0.012, 0.032)), Pose.from_xyz_yaw((0.3, -0.1, 0.2), 0.0))
    np.testing.assert_allclose(anchor_centre(knife), [0.3 + 0.01, -0.1, 0.2])
    grid = pair_grid(knife, SceneObject(Sphere(0.03), Pose.from_xyz_yaw((0.3, 0.1, 0.2))), grid=Grid.centered(40, 0.01))
    bounds = np.argwhere(grid[1])
    assert np.array_equal(bounds.min(axis=0) + bounds.max(axis=0), [39, 39, 39])  # symmetric about the centre


def test_pair_grid_is_invariant_to_moving_the_pair_and_to_turning_it_with_remove_yaw():
    rng = np.random.default_rng(12)
    layout = Grid.centered(64, 0.01)
    for _ in range(12):
        anchor = SceneObject(sample_primitive(rng), Pose.from_xyz_yaw(rng.uniform(-1, 1, 3), rng.uniform(-3, 3)))
        offset = rng.uniform(-0.2, 0.2, 3)
        referrant = SceneObject(
            sample_primitive(rng),
            Pose.from_euler(anchor.pose.position + offset, roll=rng.uniform(-0.5, 0.5), yaw=rng.uniform(-3, 3)),
        )
        reference = pair_grid(anchor, referrant, grid=layout, remove_yaw=True)
        turn = Pose(rng.uniform(-2, 2, 3), rotation_about_z(rng.uniform(-math.pi, math.pi)))
        # Turn about the anchor's own vertical axis, then move: the whole pair as one rigid body.
        about_anchor = (
            Pose(anchor.pose.position, np.eye(3))
            .compose(Pose(np.zeros(3), turn.rotation))
            .compose(Pose(-anchor.pose.position, np.eye(3)))
        )
        motion = Pose(turn.position, np.eye(3)).compose(about_anchor)
        moved = [SceneObject(o.shape, motion.compose(o.pose)) for o in (anchor, referrant)]
        moved_grid = pair_grid(*moved, grid=layout, remove_yaw=True)
        # Rounding in the pose arithmetic (~1e-16 m) may flip a voxel whose centre lies on a surface.
        assert np.count_nonzero(moved_grid != reference) <= 2
        assert np.array_equal(moved_grid[0], moved_grid[1] | moved_grid[2])
        shifted = [SceneObject(o.shape, Pose(turn.position, np.eye(3)).compose(o.pose)) for o in (anchor, referrant)]
        assert np.count_nonzero(pair_grid(*shifted, grid=layout) != pair_grid(anchor, referrant, grid=layout)) <= 2


def test_outside_handling_and_bad_grids():
    grid = Grid.centered(20, 0.01)  # +-0.1 m
    partly = SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((0.08, 0, 0)))
    assert voxelize(partly, grid).sum() == 7 * 10 * 10  # x in [0.03, 0.13] clipped at 0.1: 7 layers
    with pytest.raises(ValueError, match="extends outside the grid"):
        voxelize(partly, grid, outside="error")
    far = SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((1.0, 0, 0)))
    with pytest.raises(ValueError, match="lies entirely outside the grid"):
        voxelize(far, grid)
    # A pair farther apart than the grid spans: the referrant channel is empty and its coverage 0.
    alone, coverage = pair_grid(SceneObject(Sphere(0.05)), far, grid=grid, return_coverage=True)
    assert coverage == 0.0 and not alone[2].any() and alone[1].any()
    with pytest.raises(ValueError, match="referrant extends outside the grid"):
        pair_grid(SceneObject(Sphere(0.05)), far, grid=grid, outside="error")
    half, coverage = pair_grid(SceneObject(Sphere(0.05)), partly, grid=grid, return_coverage=True)
    assert coverage == pytest.approx(0.7) and half[2].sum() == 700
    thin = SceneObject(Cuboid((0.002, 0.05, 0.05)), Pose.from_xyz_yaw((0.0523, 0.0, 0.0)))  # between voxel centres
    with pytest.raises(ValueError, match="occupies no voxel"):
        pair_grid(SceneObject(Sphere(0.03)), thin, grid=grid)
    with pytest.raises(ValueError, match="outside must be 'clip' or 'error'"):
        voxelize(partly, grid, outside="wrap")
    for kwargs, field in (
        ({"shape": (0, 10, 10), "voxel_size": 0.01, "origin": (0, 0, 0)}, "grid.shape"),
        ({"shape": (10, 10, 10), "voxel_size": -0.01, "origin": (0, 0, 0)}, "grid.voxel_size"),
        ({"shape": (10, 10, 10), "voxel_size": 0.01, "origin": (0, np.nan, 0)}, "grid.origin"),
        ({"shape": (10, 10), "voxel_size": 0.01, "origin": (0, 0, 0)}, "grid.shape"),
    ):
        with pytest.raises(ValueError, match=field):
            Grid(**kwargs)
    with pytest.raises(ValueError, match="grid.upper must exceed grid.lower"):
        Grid.from_bounds((0, 0, 0), (1, 0, 1), 0.01)
    with pytest.raises(ValueError, match="samples"):
        voxelize(partly, grid, samples=0)


def test_scene_channels_ids_and_labels():
    grid = Grid.from_bounds((-0.3, -0.3, 0.0), (0.3, 0.3, 0.3), 0.01)
    objects = [
        SceneObject(Knife(blade_size=(0.12, 0.012, 0.03)), Pose.from_xyz_yaw((-0.1, 0.0, 0.1)), label="knife"),
        SceneObject(Sphere(0.05), Pose.from_xyz_yaw((0.1, 0.0, 0.05)), label="food"),
        SceneObject(Cuboid((0.06, 0.06, 0.06)), Pose.from_xyz_yaw((0.0, 0.2, 0.03)), label="distractor"),
    ]
    masks = np.stack([voxelize(o, grid) for o in objects])
    channels = scene_grid(objects, grid, ids=True, label_names=("knife", "food", "distractor"))
    assert channels.shape == (5, *grid.shape) and channels.dtype == np.uint8
    assert np.array_equal(channels[0], masks.any(axis=0))
    for i in range(3):
        assert np.array_equal(channels[1] == i + 1, masks[i])
        assert np.array_equal(channels[2 + i].astype(bool), masks[i])
    assert scene_grid(objects, grid).shape == (1, *grid.shape)
    with pytest.raises(ValueError, match="at most 255 objects"):
        scene_channels(np.zeros((256, 2, 2, 2), dtype=bool))
    with pytest.raises(ValueError, match="labels must have one entry per mask"):
        scene_channels(masks, labels=["knife"], label_names=("knife",))


def test_pair_grid_from_masks_matches_the_object_pair_grid():
    scene = Grid.from_bounds((-0.5, -0.5, 0.0), (0.5, 0.5, 0.5), 0.01)
    anchor = SceneObject(Cuboid((0.1, 0.08, 0.06)), Pose.from_xyz_yaw((0.1, 0.2, 0.03)))
    referrant = SceneObject(Cylinder(0.04, 0.1), Pose.from_xyz_yaw((0.25, 0.13, 0.05)))
    from_masks = pair_grid_from_masks(voxelize(anchor, scene), voxelize(referrant, scene), scene, grid=Grid.centered(60, 0.01))
    assert np.array_equal(from_masks, pair_grid(anchor, referrant, grid=Grid.centered(60, 0.01)))
    with pytest.raises(ValueError, match="anchor_mask is empty"):
        pair_grid_from_masks(np.zeros(scene.shape, bool), voxelize(referrant, scene), scene)
    with pytest.raises(ValueError, match="referrant_mask must have shape"):
        pair_grid_from_masks(voxelize(anchor, scene), np.zeros((3, 3, 3), bool), scene)


def test_the_pair_grids_of_a_whole_scene_are_those_of_each_pair_bit_for_bit():
    """Every ordered pair at once, against the per-pair reference: supersampled and coarser grids, a
    window reaching past the scene, sensor-like noisy masks, an object at the scene's edge."""
    scene = Grid.from_bounds((-0.5, -0.5, 0.0), (0.5, 0.5, 0.5), 0.01)
    rng = np.random.default_rng(3)
    objects = [
        SceneObject(Cuboid((0.1, 0.08, 0.06)), Pose.from_xyz_yaw((0.1, 0.2, 0.03))),
        SceneObject(Cylinder(0.04, 0.1), Pose.from_xyz_yaw((0.25, 0.13, 0.05))),
        SceneObject(Cuboid((0.14, 0.03, 0.02)), Pose.from_xyz_yaw((-0.3, -0.1, 0.01), 0.7)),
        SceneObject(Sphere(0.05), Pose.from_xyz_yaw((0.46, -0.46, 0.05))),  # at the corner: windows leave the scene
    ]
    masks = np.stack([voxelize(o, scene) for o in objects])
    masks[1] ^= (rng.random(scene.shape) < 0.002) & np.roll(masks[1], 1, axis=0)  # holes, as a sensor leaves
    for layout, samples, fill in (
        (Grid.centered(48, 0.5 / 24), 2, 0.125),
        (Grid.centered(60, 0.01), 1, 0.5),
        (Grid.centered(30, 0.025), 3, 0.4),
        (Grid.centered(6, 0.12), 7, 0.3),  # 343 sub-points: counts past a byte
    ):
        grids, coverage = pair_grids_from_masks(masks, scene, grid=layout, samples=samples, fill_threshold=fill)
        pairs = [(i, j) for i in range(4) for j in range(4) if i != j]
        assert grids.shape == (12, 3, *layout.shape)
        for (i, j), grid, covered in zip(pairs, grids, coverage, strict=True):
            expected, expected_coverage = pair_grid_from_masks(
                masks[i], masks[j], scene, grid=layout, samples=samples, fill_threshold=fill, return_coverage=True
            )
            assert np.array_equal(grid, expected), (i, j, layout.shape)
            assert covered == expected_coverage
        on_torch, torch_coverage = mask_pair_grids(masks, scene, grid=layout, samples=samples, fill_threshold=fill)
        assert np.array_equal(on_torch.numpy(), grids) and np.array_equal(torch_coverage, coverage)
    chosen, _ = pair_grids_from_masks(masks, scene, pairs=[(2, 0)], grid=Grid.centered(60, 0.01))
    some = [(2, 0), (1, 3), (2, 1), (0, 2)]  # anchors out of order, one of them twice
    on_torch, torch_coverage = mask_pair_grids(masks, scene, pairs=some, grid=Grid.centered(60, 0.01))
    expected, expected_coverage = pair_grids_from_masks(masks, scene, pairs=some, grid=Grid.centered(60, 0.01))
    assert np.array_equal(on_torch.numpy(), expected) and np.array_equal(torch_coverage, expected_coverage)
    assert np.array_equal(chosen[0], pair_grid_from_masks(masks[2], masks[0], scene, grid=Grid.centered(60, 0.01)))
    masks[3] = False
    with pytest.raises(ValueError, match=r"the masks of objects \[3\] are empty"):
        pair_grids_from_masks(masks, scene)
    assert pair_grids_from_masks(masks, scene, pairs=[(0, 1)], grid=Grid.centered(8, 0.1))[0].shape == (1, 3, 8, 8, 8)


def test_simulated_and_sensed_pair_inputs_agree_for_turned_anchors_far_pairs_and_coarse_grids():
    """One scene through both paths: exact shapes (simulation) and voxel masks (perception)."""
    scene = Grid.from_bounds((-0.5, -0.5, 0.0), (0.5, 0.5, 0.5), 0.01)
    turned = SceneObject(Cuboid((0.14, 0.06, 0.08)), Pose.from_xyz_yaw((-0.1, 0.0, 0.04), math.pi / 4))
    beside = SceneObject(Cuboid((0.05, 0.05, 0.1)), Pose.from_xyz_yaw((0.02, 0.1, 0.05), 0.3))
    edge = SceneObject(Sphere(0.06), Pose.from_xyz_yaw((0.32, 0.0, 0.06)))  # 42 cm away: across a 40 cm half-width
    far = SceneObject(Sphere(0.04), Pose.from_xyz_yaw((0.45, 0.0, 0.3)))  # wholly past it
    objects = {"turned": turned, "beside": beside, "edge": edge, "far": far}
    masks = {name: voxelize(obj, scene) for name, obj in objects.items()}
    for name in ("beside", "edge", "far"):
        referrant = objects[name]
        for layout, samples in ((Grid.centered(80, 0.01), 1), (Grid.centered(40, 0.02), 2)):
            exact, exact_coverage = pair_grid(turned, referrant, grid=layout, samples=samples, return_coverage=True)
            sensed, sensed_coverage = pair_grid_from_masks(
                masks["turned"], masks[name], scene, grid=layout, samples=samples, return_coverage=True
            )
            assert np.array_equal(exact, sensed), (name, layout.shape)
            assert exact_coverage == pytest.approx(sensed_coverage, abs=0.02)
    coverages = [pair_grid(turned, objects[name], grid=Grid.centered(80, 0.01), return_coverage=True)[1] for name in objects]
    assert coverages[1] == 1.0 and 0.0 < coverages[2] < 1.0 and coverages[3] == 0.0
