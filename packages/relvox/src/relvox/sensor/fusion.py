"""Volumetric TSDF fusion (Curless & Levoy 1996) of depth frames onto a voxel grid, with object masks.

The signed distance along each camera's axis [m], truncated to +-``truncation``, is averaged over the cameras
that see a voxel; insides no camera sees are solid by space carving. Object masks come from a vote over the
rendered instance ids, weighted by the distance behind the surface, so touching objects embed into each
other as in the paper's real scenes. docs/design/sensor.md has the rules.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from relvox.checks import positive
from relvox.grid import Grid
from relvox.sensor.camera import Camera, projection
from relvox.sensor.render import NO_RETURN_ID, DepthFrames

#: Voxels per chunk of the fusion loop (small enough for its temporaries to stay in cache).
_CHUNK = 32768
#: Voxels per chunk on a GPU: the whole 1 cm workspace (500,000 voxels) in one pass.
_DEVICE_CHUNK = 1 << 20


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
    device: str = "cpu",
) -> FusedScene:
    """Fuse depth frames seen from ``cameras`` (the poses the fusion believes) onto ``grid``.

    Args:
        frames: (K, H, W) depth [m], ids (-1 none, 0 table, i + 1 object i).
        cameras: the K cameras.
        grid: the output grid (world placement through its frame).
        num_objects: N, the number of object ids to extract.
        truncation: TSDF truncation distance [m].
        max_behind: how far behind a surface an observation still votes for that surface's id [m].
        device: "cpu", or a GPU ("cuda:N"): there the fusion runs in torch, with the same bits (numpy
            where torch or its CUDA build is missing).
    """
    if len(cameras) != len(frames.depth):
        raise ValueError(f"got {len(frames.depth)} frames for {len(cameras)} cameras")
    truncation = positive("truncation", truncation)
    max_behind = positive("max_behind", max_behind)
    if num_objects < 1:
        raise ValueError(f"num_objects must be >= 1, got {num_objects}")
    centres = grid.frame.transform_points(grid.voxel_centers().reshape(-1, 3))
    # float64 depth and int32 ids: exact widenings, the types of the arrays they are read into
    depths = frames.depth.reshape(len(frames.depth), -1).astype(np.float64)
    ids = frames.ids.reshape(len(frames.ids), -1).astype(np.int32)
    torch = _torch_for(device)
    if torch is None:
        with np.errstate(invalid="ignore", divide="ignore"):
            masks, tsdf, solid = _volume(_NUMPY, centres, depths, ids, cameras, num_objects, truncation, max_behind)
    else:
        backend = _torch_backend(torch, device)
        centres, depths, ids = (torch.from_numpy(np.ascontiguousarray(a)).to(device) for a in (centres, depths, ids))
        arrays = _volume(backend, centres, depths, ids, cameras, num_objects, truncation, max_behind)
        masks, tsdf, solid = (a.cpu().numpy() for a in arrays)
    shape = grid.shape
    return FusedScene(grid, masks.reshape(num_objects, *shape), tsdf.reshape(shape), solid.reshape(shape))


def _torch_for(device: str) -> Any:
    """torch, where ``device`` is a GPU that torch can reach; None for numpy (the same bits, on the CPU)."""
    if not device.startswith("cuda"):
        return None
    try:
        import torch
    except ImportError:
        return None
    return torch if torch.cuda.is_available() else None


@dataclass(frozen=True)
class _Backend:
    """What :func:`_volume` needs of an array library beyond the operators numpy and torch share."""

    xp: Any
    zeros: Callable[..., Any]  # zeros(count or shape, kind): kind "float", "int" or "bool"
    nonzero: Callable[[Any], Any]  # the flat indices of a 1-D bool array's True entries
    to_int: Callable[[Any], Any]  # an array as int64
    to_float32: Callable[[Any], Any]
    chunk: int


_NUMPY_KINDS = {"float": np.float64, "int": np.int32, "bool": bool}
_NUMPY = _Backend(
    np,
    lambda shape, kind: np.zeros(shape, dtype=_NUMPY_KINDS[kind]),
    np.flatnonzero,
    lambda a: a.astype(np.int64),
    lambda a: a.astype(np.float32),
    _CHUNK,
)


def _torch_backend(torch: Any, device: str) -> _Backend:
    kinds = {"float": torch.float64, "int": torch.int32, "bool": torch.bool}
    return _Backend(
        torch,
        lambda shape, kind: torch.zeros(shape, dtype=kinds[kind], device=device),
        lambda a: torch.nonzero(a).squeeze(1),
        lambda a: a.to(torch.int64),
        lambda a: a.to(torch.float32),
        _DEVICE_CHUNK,
    )


def _volume(
    backend: _Backend,
    centres: Any,
    depths: Any,
    ids: Any,
    cameras: Sequence[Camera],
    num_objects: int,
    truncation: float,
    max_behind: float,
) -> tuple[Any, Any, Any]:
    """(N, V) masks, (V,) float32 TSDF and (V,) solid of the (V, 3) voxel ``centres``, from the (K, H*W)
    float64 ``depths`` and int32 ``ids``, in ``backend``'s arrays (the same operations in the same order on each)."""
    xp, zeros = backend.xp, backend.zeros
    count = len(centres)
    tsdf_sum, weight, behind = zeros(count, "float"), zeros(count, "float"), zeros(count, "int")
    # Per id (row 0: the table) and voxel; a camera casts at most one vote per voxel, so each camera's votes
    # are added with one indexed sum. Rows per id keep the argmax below to contiguous passes.
    votes = zeros((num_objects + 1, count), "float")
    voted = zeros(count, "bool")
    height, width = cameras[0].height, cameras[0].width
    for start in range(0, count, backend.chunk):
        points = centres[start : start + backend.chunk]
        chunk = slice(start, start + len(points))
        for k, camera in enumerate(cameras):
            column, row, z = projection(xp, points, camera)
            visible = backend.nonzero((column >= 0) & (column < width) & (row >= 0) & (row < height))
            pixels = backend.to_int(row[visible] * width + column[visible])
            pixel_depth = zeros(len(points), "float")
            pixel_id = zeros(len(points), "int") + NO_RETURN_ID
            pixel_depth[visible] = depths[k][pixels]
            pixel_id[visible] = ids[k][pixels]
            observed = (pixel_depth > 0) & (pixel_id != NO_RETURN_ID)  # False wherever no pixel was read
            sdf = pixel_depth - z
            in_front = observed & (sdf >= -truncation)
            scaled = sdf / truncation
            tsdf_sum[chunk] += xp.where(in_front, xp.where(scaled < 1.0, scaled, 1.0), 0.0)
            weight[chunk] += in_front
            behind[chunk] += observed & (sdf < -truncation)
            rows = backend.nonzero(observed & (sdf <= truncation) & (sdf >= -max_behind))
            distance = -sdf[rows]
            vote = truncation / xp.where(distance > truncation, distance, truncation)
            votes[backend.to_int(pixel_id[rows]), start + rows] += vote
            voted[start + rows] = True
    tsdf = tsdf_sum / weight
    solid = xp.where(weight > 0, tsdf < 0, behind > 0)
    label = zeros(count, "int")  # argmax over the ids, the first largest, in contiguous passes
    largest = votes[0] + 0.0
    for index in range(1, num_objects + 1):
        larger = votes[index] > largest
        label[larger] = index
        largest = xp.where(larger, votes[index], largest)
    labelled = solid & voted  # votes are positive, so a voxel with any vote has a positive largest one
    masks = xp.stack([labelled & (label == i + 1) for i in range(num_objects)])
    return masks, backend.to_float32(tsdf), solid
