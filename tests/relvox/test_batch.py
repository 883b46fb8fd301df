"""The batched torch path gives the same grids as the CPU path."""

import math

import numpy as np
import pytest
import torch

from relvox import Cuboid, Cylinder, Grid, Knife, Pose, SceneObject, Sphere, pair_grid, sample_primitive, voxelize
from relvox import batch as batch_module
from relvox.batch import pair_grids_batch, primitive_parameters, voxelize_objects
from relvox.scene import transformed_bounds, transformed_bounds_array
from relvox.voxelize import overlaps_grid, pair_frame, pose_in_grid, within_grid


def tilted_pose(rng, position, tilt):
    """A pose at ``position`` with roll and pitch uniform in +-tilt and any yaw."""
    roll, pitch = rng.uniform(-tilt, tilt, 2)
    return Pose.from_euler(position, roll=roll, pitch=pitch, yaw=rng.uniform(-math.pi, math.pi))


def random_pairs(rng, count, *, spread=0.25):
    """Tilted anchors anywhere in +-1 m and tilted referrants within ``spread`` of them."""
    pairs = []
    for _ in range(count):
        anchor = SceneObject(sample_primitive(rng), tilted_pose(rng, rng.uniform(-1, 1, 3), 0.5))
        offset = rng.uniform(-spread, spread, 3)
        pairs.append((anchor, SceneObject(sample_primitive(rng), tilted_pose(rng, anchor.pose.position + offset, 1.5))))
    return pairs


def assert_as_cpu_path(pairs, layout, **options):
    """The batched grids and referrant coverages equal the CPU path's, pair by pair."""
    batched, coverage = pair_grids_batch(pairs, grid=layout, return_coverage=True, **options)
    assert batched.shape == (len(pairs), 3, *layout.shape) and batched.dtype == torch.bool and coverage.shape == (len(pairs),)
    for (anchor, referrant), grid, covered in zip(pairs, batched, coverage, strict=True):
        expected, expected_coverage = pair_grid(anchor, referrant, grid=layout, return_coverage=True, **options)
        assert np.array_equal(grid.numpy(), expected) and covered == expected_coverage
    assert torch.equal(pair_grids_batch(pairs, grid=layout, **options), batched)
    return batched


def test_batched_pair_grids_equal_the_cpu_path_bit_for_bit():
    pairs = random_pairs(np.random.default_rng(20), 24)
    assert {obj.shape.kind for pair in pairs for obj in pair} == {"cuboid", "cylinder", "sphere"}
    assert_as_cpu_path(pairs, Grid.centered(64, 0.01))


def test_batched_referrants_partly_and_wholly_outside_equal_the_cpu_path():
    layout = Grid.centered(48, 0.01)  # +-0.24 m: many referrants reach past it, some lie wholly outside
    pairs = random_pairs(np.random.default_rng(23), 40, spread=0.35)
    batched = assert_as_cpu_path(pairs, layout)
    grids = [layout.with_frame(pair_frame(anchor)) for anchor, _ in pairs]
    within = np.array([within_grid(r, g) for (_, r), g in zip(pairs, grids, strict=True)])
    overlapping = np.array([overlaps_grid(r, g) for (_, r), g in zip(pairs, grids, strict=True)])
    assert within.sum() >= 5 and (overlapping & ~within).sum() >= 5 and (~overlapping).sum() >= 5
    assert not batched[~overlapping, 2].any()


@pytest.mark.parametrize(("samples", "fill_threshold"), [(2, 1 / 8), (3, 0.5)])
def test_batched_supersampling_equals_the_cpu_path(samples, fill_threshold):
    layout = Grid.centered(24, 0.03)
    pairs = random_pairs(np.random.default_rng(22), 6)
    batched = assert_as_cpu_path(pairs, layout, samples=samples, fill_threshold=fill_threshold)
    if fill_threshold == 1 / 8:
        assert (batched.sum() > pair_grids_batch(pairs, grid=layout).sum()).item()  # "any sub-point" is conservative


@pytest.mark.parametrize(("overhead", "chunk"), [(0, 1500), (1 << 40, 1 << 24)])
def test_bucketing_and_chunking_do_not_change_the_grids(monkeypatch, overhead, chunk):
    # One bucket per object size class and tiny chunks, or one padded bucket per shape: the same bits.
    monkeypatch.setitem(batch_module._BUCKET_OVERHEAD_VOXELS, "cpu", overhead)
    monkeypatch.setattr(batch_module, "_CHUNK_VOXELS", chunk)
    assert_as_cpu_path(random_pairs(np.random.default_rng(24), 12), Grid.centered(48, 0.01), samples=2, fill_threshold=0.25)


def test_batched_path_on_the_default_grid_and_float32():
    rng = np.random.default_rng(21)
    pairs = random_pairs(rng, 3)
    exact = pair_grids_batch(pairs)
    assert exact.shape == (3, 3, 100, 100, 100) and exact.is_contiguous()
    assert np.array_equal(exact[0].numpy(), pair_grid(*pairs[0]))
    # float32 may flip only voxels whose centre lies within float32 rounding of a surface.
    single = pair_grids_batch(pairs, dtype=torch.float32)
    assert (single != exact).sum().item() <= 0.001 * exact.sum().item()


def test_batched_referrants_past_the_grid_match_the_cpu_path():
    layout = Grid.centered(30, 0.01)  # +-0.15 m
    anchor = SceneObject(Cuboid((0.06, 0.06, 0.06)), Pose.from_xyz_yaw((0.2, 0.1, 0.3), 0.5))
    pairs = [
        (anchor, SceneObject(Sphere(0.04), Pose.from_xyz_yaw((0.36, 0.1, 0.3)))),  # partly past the +x face
        (anchor, SceneObject(Sphere(0.04), Pose.from_xyz_yaw((0.9, 0.1, 0.3)))),  # wholly outside
        (anchor, SceneObject(Cuboid((0.05,) * 3), Pose.from_xyz_yaw((0.2, 0.2, 0.3)))),
    ]
    batched = assert_as_cpu_path(pairs, layout)
    assert batched[0, 2].any() and not batched[1, 2].any() and batched[1, 1].any()
    coverage = pair_grids_batch(pairs, grid=layout, return_coverage=True)[1]
    assert 0 < coverage[0] < 1 and coverage[1] == 0 and coverage[2] == 1


def test_pair_poses_are_the_cpu_paths_poses_bit_for_bit():
    pairs = random_pairs(np.random.default_rng(25), 16)
    primitives = batch_module._Primitives.gather([obj for pair in pairs for obj in pair])
    positions, rotations = batch_module._pair_poses(primitives)
    for b, (anchor, referrant) in enumerate(pairs):
        grid = Grid.centered(10, 0.01).with_frame(pair_frame(anchor))
        for row, obj in zip((2 * b, 2 * b + 1), (anchor, referrant), strict=True):
            pose = pose_in_grid(obj, grid)
            assert np.array_equal(positions[row], pose.position) and np.array_equal(rotations[row], pose.rotation)


def test_gathered_primitives_match_the_shapes():
    shapes = [Cuboid((0.1, 0.2, 0.05)), Cylinder(radius=0.03, height=0.11), Sphere(0.07)]
    primitives = batch_module._Primitives.gather([SceneObject(shape) for shape in shapes])
    for shape, code, params, bounds in zip(shapes, primitives.codes, primitives.params, primitives.local_bounds, strict=True):
        expected_code, expected_params = primitive_parameters(shape)
        assert code == expected_code == batch_module.PRIMITIVE_CODES[type(shape)]
        assert np.array_equal(params, expected_params) and np.array_equal(bounds, shape.local_bounds())


def test_transformed_bounds_are_the_corner_bounds_and_batch_like_single_boxes():
    rng = np.random.default_rng(26)
    count = 64
    local = np.sort(rng.uniform(-0.3, 0.3, (count, 2, 3)), axis=1)
    poses = [tilted_pose(rng, rng.uniform(-2, 2, 3), math.pi) for _ in range(count)]
    batched = transformed_bounds_array(local, np.array([p.position for p in poses]), np.array([p.rotation for p in poses]))
    for box, pose, bounds in zip(local, poses, batched, strict=True):
        corners = np.array(np.meshgrid(*box.T, indexing="ij")).reshape(3, -1).T  # (8, 3)
        moved = corners @ pose.rotation.T + pose.position
        assert np.allclose(bounds, [moved.min(axis=0), moved.max(axis=0)], rtol=0, atol=1e-12)
        # The corners moved with the helper's sum order give its bounds exactly (rounding is monotone).
        r, t = pose.rotation, pose.position
        ordered = np.stack(
            [corners[:, 0] * r[i, 0] + corners[:, 1] * r[i, 1] + corners[:, 2] * r[i, 2] + t[i] for i in range(3)], 1
        )
        assert np.array_equal(bounds, [ordered.min(axis=0), ordered.max(axis=0)])
        assert np.array_equal(bounds, transformed_bounds(box, pose))  # a batch rounds like one box


def test_voxelize_objects_matches_voxelize_in_translated_and_turned_grids():
    rng = np.random.default_rng(27)
    objects = [SceneObject(sample_primitive(rng), tilted_pose(rng, rng.uniform(-0.05, 0.05, 3), 1.0)) for _ in range(6)]
    layout = Grid.centered(24, 0.01)
    for frames in (
        [Pose.from_xyz_yaw(rng.uniform(-0.02, 0.02, 3)) for _ in objects],
        [tilted_pose(rng, (0, 0, 0), 1.0) for _ in objects],
    ):
        grids = [layout.with_frame(frame) for frame in frames]
        batched = voxelize_objects(objects, grids)
        for obj, grid, mask in zip(objects, grids, batched, strict=True):
            assert np.array_equal(mask.numpy(), voxelize(obj, grid))


def test_batched_path_refuses_what_it_cannot_do():
    grid = Grid.centered(20, 0.01)
    box = SceneObject(Cuboid((0.05,) * 3))
    with pytest.raises(ValueError, match="supports cuboid, cylinder, sphere; got 'knife'"):
        voxelize_objects([SceneObject(Knife())], [grid])
    with pytest.raises(ValueError, match="share shape, voxel_size and origin"):
        voxelize_objects([SceneObject(Cuboid((0.1,) * 3))] * 2, [grid, Grid.centered(30, 0.01)])
    with pytest.raises(ValueError, match="one grid per object"):
        voxelize_objects([], [])
    far = SceneObject(Cuboid((0.05,) * 3), Pose.from_xyz_yaw((5.0, 0, 0)))
    with pytest.raises(ValueError, match="object 1 lies entirely outside the grid"):
        voxelize_objects([box, far], [grid, grid])
    tiny = SceneObject(Cuboid((0.002, 0.002, 0.002)), Pose.from_xyz_yaw((0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="anchor of pair 0 occupies no voxel"):
        pair_grids_batch([(tiny, box)], grid=grid)
    thin = SceneObject(Cuboid((0.05, 0.05, 0.002)), Pose.from_xyz_yaw((0.0, 0.0, 0.0)))  # between voxel centres
    with pytest.raises(ValueError, match="referrant of pair 1 occupies no voxel"):
        pair_grids_batch([(box, box), (box, thin)], grid=grid)
    near = SceneObject(Sphere(0.03), Pose.from_xyz_yaw((0.09, 0.0, 0.0)))  # reaches past the +-0.1 m grid
    with pytest.raises(ValueError, match=r"object 3 extends outside the grid: its bounds .* are not within"):
        pair_grids_batch([(box, box), (box, near)], grid=grid, outside="error")
    with pytest.raises(ValueError, match="outside must be 'clip' or 'error'"):
        pair_grids_batch([(box, box)], grid=grid, outside="crop")
    with pytest.raises(ValueError, match="samples must be an integer >= 1"):
        pair_grids_batch([(box, box)], grid=grid, samples=0)
    with pytest.raises(ValueError, match="fill_threshold must be in"):
        pair_grids_batch([(box, box)], grid=grid, fill_threshold=0.0)
