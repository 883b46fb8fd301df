"""Batched voxelization of primitive pairs in torch, on any device ("cpu", "cuda:N").

The poses are computed on the host exactly as in :mod:`relvox.voxelize`, and the per-voxel arithmetic
is the same (:func:`relvox.voxelize.body_coordinates` and the shapes' inside tests), so in float64 the
batched path gives bit-identical grids to the CPU path. Each object is evaluated only over a bounding
window (the largest in the batch) and scattered into the dense output.

torch is imported when these functions are called, not when relvox is imported.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from relvox.grid import Grid
from relvox.scene import SceneObject
from relvox.shapes import Cuboid, Cylinder, Shape, Sphere, cuboid_inside, cylinder_inside, sphere_inside
from relvox.voxelize import Outside, body_coordinates, index_window, overlaps_grid, pair_frame, pose_in_grid, within_grid

if TYPE_CHECKING:
    import torch

#: Integer codes of the shapes the batched path supports.
PRIMITIVE_CODES: dict[type[Shape], int] = {Cuboid: 0, Cylinder: 1, Sphere: 2}


def _import_torch() -> Any:
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a workspace dependency
        raise ImportError("relvox's batched path needs torch: pip install 'torch>=2.4'") from None
    return torch


def primitive_parameters(shape: Shape) -> tuple[int, np.ndarray]:
    """(code, (3,) parameters) of a primitive: cuboid half sizes; cylinder (radius, half height, 0); sphere (radius, 0, 0)."""
    if isinstance(shape, Cuboid):
        return 0, np.array([0.5 * s for s in shape.size])
    if isinstance(shape, Cylinder):
        return 1, np.array([shape.radius, 0.5 * shape.height, 0.0])
    if isinstance(shape, Sphere):
        return 2, np.array([shape.radius, 0.0, 0.0])
    raise ValueError(
        f"the batched voxelizer supports {', '.join(c.kind for c in PRIMITIVE_CODES)}; got {shape.kind!r} "
        "(use relvox.voxelize for it)"
    )


def voxelize_objects(
    objects: Sequence[SceneObject],
    grids: Sequence[Grid],
    *,
    device: str = "cpu",
    dtype: Any = None,
    outside: Outside = "clip",
    samples: int = 1,
    fill_threshold: float = 0.5,
) -> torch.Tensor:
    """Boolean (B, L, W, H) occupancy of ``objects[b]`` on ``grids[b]`` (all grids share one layout).

    Args:
        device: torch device to evaluate on.
        dtype: float dtype of the coordinates; float64 (the default) matches the CPU path bit for bit,
            float32 is faster on GPUs and may flip voxels whose centre lies within ~1e-7 m of a surface.
        outside, samples, fill_threshold: see :func:`relvox.voxelize.voxelize`.
    """
    torch = _import_torch()
    layout = _common_layout(grids, len(objects))
    out = torch.zeros(len(objects), layout.num_voxels + 1, dtype=torch.bool, device=device)
    rows = torch.arange(len(objects), device=device)
    _scatter_objects(objects, grids, out, rows, dtype=dtype, outside=outside, samples=samples, fill_threshold=fill_threshold)
    return out[:, :-1].view(len(objects), *layout.shape)


def _common_layout(grids: Sequence[Grid], count: int) -> Grid:
    if count == 0 or count != len(grids):
        raise ValueError(f"need one grid per object and at least one object, got {count} and {len(grids)}")
    layout = grids[0]
    if any(g.shape != layout.shape or g.voxel_size != layout.voxel_size or g.origin != layout.origin for g in grids):
        raise ValueError("all grids of a batch must share shape, voxel_size and origin (frames may differ)")
    return layout


def _scatter_objects(
    objects: Sequence[SceneObject],
    grids: Sequence[Grid],
    out: torch.Tensor,
    rows: torch.Tensor,
    *,
    dtype: Any,
    outside: Outside,
    samples: int = 1,
    fill_threshold: float = 0.5,
    may_leave: Sequence[bool] | None = None,
) -> np.ndarray:
    """Set the occupied voxels of ``objects[b]`` in row ``rows[b]`` of ``out`` ((R, L*W*H + 1) bool).

    The last column of every row is a spare slot that absorbs the window positions outside the solid.
    Objects flagged in ``may_leave`` may lie wholly outside their grid (their rows stay empty). Returns
    the (B,) bool array of the objects that reach past their grid.
    """
    torch = _import_torch()
    layout = _common_layout(grids, len(objects))
    dtype = torch.float64 if dtype is None else dtype
    device = out.device
    batch = len(objects)
    codes = np.empty(batch, dtype=np.int64)
    params = np.empty((batch, 3))
    positions = np.empty((batch, 3))
    rotations = np.empty((batch, 3, 3))
    lows = np.empty((batch, 3), dtype=np.int64)
    highs = np.empty((batch, 3), dtype=np.int64)
    reaching = np.zeros(batch, dtype=bool)
    for b, (obj, grid) in enumerate(zip(objects, grids, strict=True)):
        codes[b], params[b] = primitive_parameters(obj.shape)
        pose = pose_in_grid(obj, grid)
        positions[b], rotations[b] = pose.position, pose.rotation
        reaching[b] = not within_grid(obj, grid)
        if may_leave is not None and may_leave[b] and outside == "clip" and not overlaps_grid(obj, grid):
            lows[b] = highs[b] = 0  # wholly outside: an empty window
            continue
        lows[b], highs[b] = index_window(obj.shape.local_bounds(), pose, grid, outside=outside, name=f"object {b}")
    window = np.maximum((highs - lows).max(axis=0), 1)

    def tensor(array: np.ndarray, kind: Any = dtype) -> torch.Tensor:
        return torch.as_tensor(array, dtype=kind, device=device)

    def along(axis: int, values: torch.Tensor) -> torch.Tensor:
        """(B, S) per-axis values shaped to broadcast over (B, Sx, Sy, Sz)."""
        shape = [batch, 1, 1, 1]
        shape[axis + 1] = -1
        return values.view(shape)

    rot = tensor(rotations)
    rotation = [[rot[:, a, i].view(batch, 1, 1, 1) for i in range(3)] for a in range(3)]
    index = [tensor(lows[:, a, None], torch.int64) + torch.arange(int(window[a]), device=device) for a in range(3)]
    centres = [
        layout.origin[a] + (index[a].to(dtype) + 0.5) * layout.voxel_size - tensor(positions[:, a, None]) for a in range(3)
    ]
    p = [tensor(params[:, i]).view(batch, 1, 1, 1) for i in range(3)]
    code = tensor(codes, torch.int64).view(batch, 1, 1, 1)
    # Sub-point offsets and order as in the CPU path, so that both round identically.
    sub = ((np.arange(samples) + 0.5) / samples - 0.5) * layout.voxel_size
    count = None
    for ox in sub:
        for oy in sub:
            for oz in sub:
                offsets = [along(a, centres[a] + float(o)) for a, o in enumerate((ox, oy, oz))]
                x, y, z = body_coordinates(*offsets, rotation)
                hit = torch.where(
                    code == 0,
                    cuboid_inside(x, y, z, p[0], p[1], p[2]),
                    torch.where(code == 1, cylinder_inside(x, y, z, p[0], p[1]), sphere_inside(x, y, z, p[0])),
                ).to(torch.int32)
                count = hit if count is None else count + hit
    inside = count >= fill_threshold * samples**3
    for a in range(3):
        inside &= along(a, index[a] < tensor(highs[:, a, None], torch.int64))
    _, width, height = layout.shape
    flat = (along(0, index[0]) * width + along(1, index[1])) * height + along(2, index[2])
    flat = torch.where(inside, flat, torch.full_like(flat, layout.num_voxels))
    flat = flat + along(0, rows.view(batch, 1).to(torch.int64) * (layout.num_voxels + 1))
    out.view(-1).scatter_(0, flat.reshape(-1), inside.reshape(-1))
    return reaching


def pair_grids_batch(
    pairs: Sequence[tuple[SceneObject, SceneObject]],
    *,
    grid: Grid | None = None,
    device: str = "cpu",
    dtype: Any = None,
    outside: Outside = "clip",
    samples: int = 1,
    fill_threshold: float = 0.5,
) -> torch.Tensor:
    """Boolean (B, 3, L, W, H) relation inputs of (anchor, referrant) pairs, as :func:`relvox.pair_grid` gives
    (translation only, centred on the anchor's bounding box; a referrant wholly outside leaves its
    channel empty).

    ``samples`` / ``fill_threshold`` supersample as in :func:`relvox.voxelize.voxelize` (coarse grids need
    it for small objects). Raises ``ValueError`` where the CPU path does: an anchor that occupies no
    voxel, or a referrant that lies within the grid and occupies none.
    """
    torch = _import_torch()
    layout = grid if grid is not None else Grid.centered()
    batch = len(pairs)
    grids = [layout.with_frame(pair_frame(anchor)) for anchor, _ in pairs]
    out = torch.zeros(batch, 3, layout.num_voxels + 1, dtype=torch.bool, device=device)
    rows = torch.arange(batch, device=device) * 3
    objects = [obj for pair in pairs for obj in pair]
    # Row 3b + 1 holds anchor b, row 3b + 2 referrant b, row 3b their union.
    object_rows = torch.stack([rows + 1, rows + 2], dim=1).reshape(-1)
    object_grids = [g for g in grids for _ in range(2)]
    reaching = _scatter_objects(
        objects,
        object_grids,
        out,
        object_rows,
        dtype=dtype,
        outside=outside,
        samples=samples,
        fill_threshold=fill_threshold,
        may_leave=[False, True] * batch,
    )
    out = out[:, :, :-1]
    # An empty channel is an error unless it is a referrant that reaches past the grid.
    excused = torch.as_tensor(reaching.reshape(batch, 2) & np.array([False, True]), device=out.device)
    empty = ~out[:, 1:].any(dim=2) & ~excused
    if bool(empty.any()):
        b, which = (int(v) for v in torch.nonzero(empty)[0])
        raise ValueError(f"{('anchor', 'referrant')[which]} of pair {b} occupies no voxel of the grid")
    torch.logical_or(out[:, 1], out[:, 2], out=out[:, 0])
    return out.view(batch, 3, *layout.shape)
