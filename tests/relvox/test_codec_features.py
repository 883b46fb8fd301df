"""Serialisation round trips and damage; relational features on hand-built configurations."""

import numpy as np
import pytest

from relvox import (
    DISCRETE_REGIONS,
    Cuboid,
    Grid,
    Pose,
    SceneObject,
    Sphere,
    centroid_box_features,
    discrete_region_counts,
    discrete_relation,
    mask_bounds,
    mask_box,
    mask_centroid,
    pack_voxels,
    pair_grid,
    region_name,
    to_dense,
    to_sparse,
    unpack_voxels,
)
from relvox.codec import SparseVoxels


@pytest.mark.parametrize("compress", [True, False])
@pytest.mark.parametrize("shape", [(3, 100, 100, 100), (1, 7, 5, 3), (13,), (2, 9, 9, 9)])
def test_pack_round_trips_bit_exactly(shape, compress):
    rng = np.random.default_rng(sum(shape))
    boolean = rng.random(shape) < 0.1
    assert np.array_equal(unpack_voxels(pack_voxels(boolean, compress=compress)), boolean)
    labels = rng.integers(0, 256, shape, dtype=np.uint8)
    unpacked = unpack_voxels(pack_voxels(labels, compress=compress))
    assert unpacked.dtype == np.uint8 and np.array_equal(unpacked, labels)


def test_packed_pair_grids_are_compact():
    anchor = SceneObject(Cuboid((0.1, 0.1, 0.1)))
    referrant = SceneObject(Sphere(0.05), Pose.from_xyz_yaw((0.1, 0.0, 0.08)))
    grid = pair_grid(anchor, referrant)
    blob = pack_voxels(grid)
    assert len(blob) < 5_000 < 3 * 100**3 // 8  # zlib of packed bits; raw packed bits are 375 kB
    assert np.array_equal(unpack_voxels(blob), grid)


def test_damaged_blobs_are_refused_with_the_reason():
    blob = pack_voxels(np.random.default_rng(0).random((2, 8, 8, 8)) < 0.5)
    flipped = bytearray(blob)
    flipped[-3] ^= 0x10
    with pytest.raises(ValueError, match="damaged: payload checksum"):
        unpack_voxels(bytes(flipped))
    with pytest.raises(ValueError, match="truncated: payload is"):
        unpack_voxels(blob[:-5])
    with pytest.raises(ValueError, match="trailing bytes"):
        unpack_voxels(blob + b"\0")
    with pytest.raises(ValueError, match="truncated inside its header"):
        unpack_voxels(blob[:10])
    with pytest.raises(ValueError, match="not a relvox voxel blob"):
        unpack_voxels(b"PK\x03\x04" + blob[4:])
    with pytest.raises(ValueError, match="format version 9 is not supported"):
        unpack_voxels(blob[:4] + bytes([9]) + blob[5:])
    with pytest.raises(ValueError, match="too short"):
        unpack_voxels(b"RV")
    with pytest.raises(ValueError, match="bool or uint8"):
        pack_voxels(np.zeros(4, dtype=np.float32))


def test_sparse_form_round_trips():
    rng = np.random.default_rng(5)
    dense = rng.random((3, 6, 7, 8)) < 0.2
    sparse = to_sparse(dense)
    assert sparse.indices.shape == (dense.sum(), 4) and sparse.values is None
    assert np.array_equal(to_dense(sparse), dense)
    ids = (rng.integers(0, 4, (6, 7, 8)) * (rng.random((6, 7, 8)) < 0.3)).astype(np.uint8)
    assert np.array_equal(to_dense(to_sparse(ids)), ids)
    with pytest.raises(ValueError, match="fall outside the shape"):
        SparseVoxels((2, 2), np.array([[0, 2]]))


def box_mask(grid, lo, hi):
    mask = np.zeros(grid.shape, dtype=bool)
    mask[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = True
    return mask


@pytest.mark.parametrize(
    ("lo", "hi", "expected"),
    [
        ((8, 8, 13), (12, 12, 16), "+z"),  # above
        ((8, 8, 0), (12, 12, 4), "-z"),  # below
        ((8, 14, 8), (12, 18, 12), "+y"),  # left (the anchor's +y side)
        ((8, 1, 8), (12, 5, 12), "-y"),  # right
        ((14, 8, 8), (18, 12, 12), "+x"),  # in front
        ((14, 8, 13), (18, 12, 17), "+x+z"),  # diagonal: in front and above
        ((0, 0, 0), (4, 4, 4), "-x-y-z"),  # the far corner
    ],
)
def test_discrete_relation_on_hand_built_configurations(lo, hi, expected):
    grid = Grid.centered(20, 0.01)
    anchor = box_mask(grid, (7, 7, 7), (13, 13, 13))
    one_hot = discrete_relation(anchor, box_mask(grid, lo, hi))
    assert one_hot.shape == (26,) and one_hot.sum() == 1.0
    assert region_name(DISCRETE_REGIONS[int(np.argmax(one_hot))]) == expected


def test_discrete_relation_counts_majority_and_edge_cases():
    grid = Grid.centered(20, 0.01)
    anchor = box_mask(grid, (7, 7, 7), (13, 13, 13))
    # A referrant straddling +z (3 layers) and +x+z (1 layer): the majority wins.
    referrant = box_mask(grid, (10, 8, 14), (14, 12, 16))
    counts = discrete_region_counts(anchor, referrant)
    assert counts[DISCRETE_REGIONS.index((0, 0, 1))] == 3 * 4 * 2
    assert counts[DISCRETE_REGIONS.index((1, 0, 1))] == 1 * 4 * 2
    assert region_name(DISCRETE_REGIONS[int(np.argmax(discrete_relation(anchor, referrant)))]) == "+z"
    assert not discrete_relation(anchor, box_mask(grid, (8, 8, 8), (10, 10, 10))).any()  # inside: no region
    assert len(set(DISCRETE_REGIONS)) == 26 and (0, 0, 0) not in DISCRETE_REGIONS
    with pytest.raises(ValueError, match="anchor_mask is empty"):
        discrete_relation(np.zeros(grid.shape, bool), anchor)
    with pytest.raises(ValueError, match="differ in shape"):
        discrete_relation(anchor, anchor[:5])
    with pytest.raises(ValueError, match="26 regions"):
        region_name((0, 0, 0))


def test_discrete_relation_from_a_voxelized_pair():
    anchor = SceneObject(Cuboid((0.2, 0.2, 0.05)), Pose.from_xyz_yaw((0, 0, 0.025)))
    on_top = SceneObject(Sphere(0.04), Pose.from_xyz_yaw((0.03, -0.02, 0.09)))
    grid = pair_grid(anchor, on_top)
    assert region_name(DISCRETE_REGIONS[int(np.argmax(discrete_relation(grid[1], grid[2])))]) == "+z"


def test_bounds_centroid_and_box_features():
    grid = Grid.centered(20, 0.01)
    mask = box_mask(grid, (2, 4, 6), (5, 6, 7))
    np.testing.assert_allclose(mask_bounds(mask, grid), [[-0.08, -0.06, -0.04], [-0.05, -0.04, -0.03]], atol=1e-12)
    np.testing.assert_allclose(mask_centroid(mask, grid), [-0.065, -0.05, -0.035], atol=1e-12)
    features = centroid_box_features(mask, grid)
    assert features.shape == (9,) and features.dtype == np.float32
    with pytest.raises(ValueError, match="mask is empty"):
        mask_centroid(np.zeros(grid.shape, bool), grid)
    with pytest.raises(ValueError, match="mask must have shape"):
        mask_bounds(np.ones((3, 3, 3), bool), grid)


def test_mask_box_is_the_extent_of_argwhere():
    rng = np.random.default_rng(3)
    for shape, density in (((7, 5, 9), 0.02), ((6, 6, 6), 0.5), ((4, 3, 2), 0.0), ((10, 1, 3), 1.0)):
        mask = rng.random(shape) < density
        expected = None if not mask.any() else np.stack([np.argwhere(mask).min(axis=0), np.argwhere(mask).max(axis=0)])
        box = mask_box(mask)
        assert (box is None) if expected is None else np.array_equal(box, expected), shape
    single = np.zeros((5, 6, 7), bool)
    single[4, 0, 6] = True
    assert np.array_equal(mask_box(single), [[4, 0, 6], [4, 0, 6]])
    assert np.array_equal(mask_box(single[::-1]), [[0, 0, 6], [0, 0, 6]])  # a view that is not contiguous
    with pytest.raises(ValueError, match="3-D"):
        mask_box(np.ones((2, 2), bool))
