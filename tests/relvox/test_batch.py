"""The batched torch path gives the same grids as the CPU path."""

import math

import numpy as np
import pytest
import torch

from relvox import Cuboid, Grid, Knife, Pose, SceneObject, Sphere, pair_grid, sample_primitive
from relvox.batch import pair_grids_batch, voxelize_objects


def random_pairs(rng, count):
    pairs = []
    for _ in range(count):
        anchor = SceneObject(
            sample_primitive(rng),
            Pose.from_euler(rng.uniform(-1, 1, 3), roll=rng.uniform(-0.3, 0.3), yaw=rng.uniform(-math.pi, math.pi)),
        )
        offset = rng.uniform(-0.25, 0.25, 3)
        referrant = SceneObject(
            sample_primitive(rng),
            Pose.from_euler(
                anchor.pose.position + offset, roll=rng.uniform(-1, 1), pitch=rng.uniform(-1, 1), yaw=rng.uniform(-3, 3)
            ),
        )
        pairs.append((anchor, referrant))
    return pairs


def test_batched_pair_grids_equal_the_cpu_path_bit_for_bit():
    rng = np.random.default_rng(20)
    layout = Grid.centered(64, 0.01)
    pairs = random_pairs(rng, 24)
    batched = pair_grids_batch(pairs, grid=layout, device="cpu")
    assert batched.shape == (24, 3, 64, 64, 64) and batched.dtype == torch.bool
    for (anchor, referrant), grid in zip(pairs, batched, strict=True):
        assert np.array_equal(grid.numpy(), pair_grid(anchor, referrant, grid=layout))


def test_batched_supersampling_equals_the_cpu_path():
    rng = np.random.default_rng(22)
    layout = Grid.centered(24, 0.03)
    pairs = random_pairs(rng, 6)
    batched = pair_grids_batch(pairs, grid=layout, samples=2, fill_threshold=1 / 8)
    for (anchor, referrant), grid in zip(pairs, batched, strict=True):
        assert np.array_equal(grid.numpy(), pair_grid(anchor, referrant, grid=layout, samples=2, fill_threshold=1 / 8))
    assert (batched.sum() > pair_grids_batch(pairs, grid=layout).sum()).item()  # "any sub-point" is conservative


def test_batched_path_on_the_default_grid_and_float32():
    rng = np.random.default_rng(21)
    pairs = random_pairs(rng, 3)
    exact = pair_grids_batch(pairs)
    assert exact.shape == (3, 3, 100, 100, 100)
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
    batched = pair_grids_batch(pairs, grid=layout)
    for (a, r), grid in zip(pairs, batched, strict=True):
        assert np.array_equal(grid.numpy(), pair_grid(a, r, grid=layout))
    assert batched[0, 2].any() and not batched[1, 2].any() and batched[1, 1].any()


def test_batched_path_refuses_what_it_cannot_do():
    grid = Grid.centered(20, 0.01)
    with pytest.raises(ValueError, match="supports cuboid, cylinder, sphere; got 'knife'"):
        voxelize_objects([SceneObject(Knife())], [grid])
    with pytest.raises(ValueError, match="share shape, voxel_size and origin"):
        voxelize_objects([SceneObject(Cuboid((0.1,) * 3))] * 2, [grid, Grid.centered(30, 0.01)])
    with pytest.raises(ValueError, match="one grid per object"):
        voxelize_objects([], [])
    far = SceneObject(Cuboid((0.05,) * 3), Pose.from_xyz_yaw((5.0, 0, 0)))
    with pytest.raises(ValueError, match="entirely outside the grid"):
        voxelize_objects([far], [grid])
    tiny = SceneObject(Cuboid((0.002, 0.002, 0.002)), Pose.from_xyz_yaw((0.0, 0.0, 0.0)))
    with pytest.raises(ValueError, match="anchor of pair 0 occupies no voxel"):
        pair_grids_batch([(tiny, SceneObject(Cuboid((0.05,) * 3)))], grid=grid)
