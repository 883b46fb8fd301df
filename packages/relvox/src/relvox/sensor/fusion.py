"""Volumetric TSDF fusion (Curless & Levoy 1996) of depth frames onto a voxel grid, with object masks.

The signed distance along each camera's axis [m], truncated to +-``truncation``, is averaged over the cameras
that see a voxel; insides no camera sees are solid by space carving. Object masks come from a vote over the
rendered instance ids, weighted by the distance behind the surface, so touching objects embed into each
other as in the paper's real scenes. docs/design/sensor.md has the rules.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from relvox.checks import positive
from relvox.grid import Grid
from relvox.sensor.camera import Camera
from relvox.sensor.render import NO_RETURN_ID, DepthFrames

#: Voxels per chunk of the fusion loop (bounds memory to ~100 MB at 7 objects).
_CHUNK = 262_144


@dataclass(frozen=True)
class FusedScene:
    """The fused volume.

    Attributes:
        grid: the grid the volume lives on.
        masks: (N, L, W, H) boolean per-object masks.
        tsdf: (L, W, H) float32 truncated signed distance in units of the truncation (NaN where unobserved).
        solid: (L, W, H) boolean occupancy before labelling (table and unlabelled voxels included).
    """

    grid: Grid
    masks: np.ndarray
    tsdf: np.ndarray
    solid: np.ndarray


def fuse(
    frames: DepthFrames,
    cameras: Sequence[Camera],
    grid: Grid,
    *,
    num_objects: int,
    truncation: float = 0.015,
    max_behind: float = 0.3,
) -> FusedScene:
    """Fuse depth frames seen from ``cameras`` (the poses the fusion believes) onto ``grid``.

    Args:
        frames: (K, H, W) depth [m], ids (-1 none, 0 table, i + 1 object i).
        cameras: the K cameras.
        grid: the output grid (world placement through its frame).
        num_objects: N, the number of object ids to extract.
        truncation: TSDF truncation distance [m].
        max_behind: how far behind a surface an observation still votes for that surface's id [m].
    """
    if len(cameras) != len(frames.depth):
        raise ValueError(f"got {len(frames.depth)} frames for {len(cameras)} cameras")
    truncation = positive("truncation", truncation)
    max_behind = positive("max_behind", max_behind)
    if num_objects < 1:
        raise ValueError(f"num_objects must be >= 1, got {num_objects}")
    centres = grid.frame.transform_points(grid.voxel_centers().reshape(-1, 3))
    count = len(centres)
    tsdf_sum = np.zeros(count)
    weight = np.zeros(count)
    behind = np.zeros(count, dtype=np.int32)
    votes = np.zeros((count, num_objects + 1))  # column 0: table
    height, width = frames.depth.shape[1:]
    for start in range(0, count, _CHUNK):
        points = centres[start : start + _CHUNK]
        chunk = slice(start, start + len(points))
        for k, camera in enumerate(cameras):
            column, row, z = camera.project(points)
            visible = (column >= 0) & (column < width) & (row >= 0) & (row < height)
            pixel_depth = np.zeros(len(points))
            pixel_id = np.full(len(points), NO_RETURN_ID, dtype=np.int16)
            pixel_depth[visible] = frames.depth[k, row[visible], column[visible]]
            pixel_id[visible] = frames.ids[k, row[visible], column[visible]]
            observed = visible & (pixel_depth > 0) & (pixel_id != NO_RETURN_ID)
            sdf = pixel_depth - z
            in_front = observed & (sdf >= -truncation)
            tsdf_sum[chunk] += np.where(in_front, np.minimum(sdf / truncation, 1.0), 0.0)
            weight[chunk] += in_front
            is_behind = observed & (sdf < -truncation)
            behind[chunk] += is_behind
            voting = observed & (sdf <= truncation) & (sdf >= -max_behind)
            rows = np.flatnonzero(voting)
            vote_weight = truncation / np.maximum(-sdf[rows], truncation)
            np.add.at(votes[chunk], (rows, pixel_id[rows].astype(np.int64)), vote_weight)
    with np.errstate(invalid="ignore", divide="ignore"):
        tsdf = tsdf_sum / weight
    solid = np.where(weight > 0, tsdf < 0, behind > 0)
    label = np.argmax(votes, axis=1)
    labelled = solid & (votes.max(axis=1) > 0)
    masks = np.stack([labelled & (label == i + 1) for i in range(num_objects)])
    shape = grid.shape
    return FusedScene(grid, masks.reshape(num_objects, *shape), tsdf.astype(np.float32).reshape(shape), solid.reshape(shape))
