"""relvox: shapes, poses, object-centric voxel grids, a noisy multi-camera sensor and discrete relations.

Every other package of the workspace builds on this one. Units are SI (metres, radians) unless a name
says voxels. torch and warp are imported only by the functions that use them (:mod:`relvox.batch`,
:mod:`relvox.sensor`).
"""

from relvox.codec import SparseVoxels, pack_voxels, to_dense, to_sparse, unpack_voxels
from relvox.features import (
    DISCRETE_REGIONS,
    centroid_box_features,
    discrete_region_counts,
    discrete_relation,
    mask_bounds,
    mask_box,
    mask_centroid,
    mask_index_bounds,
    occupied_indices,
    region_name,
)
from relvox.grid import Grid
from relvox.pose import Pose
from relvox.scene import SceneObject
from relvox.separation import height_above_table, signed_distance
from relvox.shapes import (
    PRIMITIVE_KINDS,
    SHAPE_KINDS,
    Cuboid,
    Cylinder,
    Knife,
    MeshShape,
    Shape,
    Sphere,
    sample_primitive,
    shape_from_spec,
)
from relvox.tabletop import sample_tabletop
from relvox.voxelize import (
    PAIR_CHANNELS,
    anchor_centre,
    pair_frame,
    pair_grid,
    pair_grid_from_masks,
    pair_grids_from_masks,
    scene_channels,
    scene_grid,
    voxelize,
)

__version__ = "0.1.0"

__all__ = [
    "DISCRETE_REGIONS",
    "PAIR_CHANNELS",
    "PRIMITIVE_KINDS",
    "SHAPE_KINDS",
    "Cuboid",
    "Cylinder",
    "Grid",
    "Knife",
    "MeshShape",
    "Pose",
    "SceneObject",
    "Shape",
    "SparseVoxels",
    "Sphere",
    "anchor_centre",
    "centroid_box_features",
    "discrete_region_counts",
    "discrete_relation",
    "height_above_table",
    "mask_bounds",
    "mask_box",
    "mask_centroid",
    "mask_index_bounds",
    "occupied_indices",
    "pack_voxels",
    "pair_frame",
    "pair_grid",
    "pair_grid_from_masks",
    "pair_grids_from_masks",
    "region_name",
    "sample_primitive",
    "sample_tabletop",
    "scene_channels",
    "scene_grid",
    "shape_from_spec",
    "signed_distance",
    "to_dense",
    "to_sparse",
    "unpack_voxels",
    "voxelize",
]
