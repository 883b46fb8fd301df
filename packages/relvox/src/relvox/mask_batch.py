"""The pair grids of sensed voxel masks in torch, on any device ("cpu", "cuda:N"), bit for bit those of
:func:`relvox.pair_grids_from_masks`: the host plans (:func:`relvox.voxelize.mask_pair_plan`), the device
samples every pair of a scene at once. Details: docs/design/sensor.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from relvox.batch import _import_torch
from relvox.grid import Grid
from relvox.voxelize import MaskPairPlan, mask_pair_plan

if TYPE_CHECKING:
    import torch


def mask_pair_grids(
    masks: np.ndarray,
    scene: Grid,
    *,
    pairs: Sequence[tuple[int, int]] | None = None,
    grid: Grid | None = None,
    samples: int = 1,
    fill_threshold: float = 0.5,
    device: str = "cpu",
) -> tuple[torch.Tensor, np.ndarray]:
    """:func:`relvox.pair_grids_from_masks` on a torch device, bit for bit: ((P, 3, l, w, h) bool pair
    grids on ``device``, (P,) float64 coverage).

    The host plans (:func:`relvox.voxelize.mask_pair_plan`: the sub-points' scene indices, the coverage);
    the device samples every (anchor window, member object) row of the scene at once, one axis at a time:
    each axis is one ``index_select`` of whole planes (the sub-points' rows; a sub-point outside the scene
    takes an all-zero row appended for it), a sum over the ``samples`` sub-points, and a transpose that
    brings the next axis first. So a scene costs about a dozen device calls whatever its object count.
    Both host buffers reach a GPU from pinned memory without waiting: the host plans the next scene while
    the device works.
    """
    torch = _import_torch()
    masks = np.asarray(masks)
    plan = mask_pair_plan(masks, scene, pairs=pairs, grid=grid, samples=samples, fill_threshold=fill_threshold)
    layout = plan.layout.shape
    if not plan.pairs:
        return torch.zeros((0, 3, *layout), dtype=torch.bool, device=device), plan.coverage
    rows, windows = _mask_rows(plan)
    count = len(rows.members)
    # Per axis, the (R, samples, layout length) row of every sub-point in that axis' plane table: row r's
    # plane (r * size + index), or the zero plane after the table when the sub-point lies outside the scene.
    extents = [len(masks), count, count]  # the table's leading length before each axis: objects, then rows
    flat = []
    for axis in range(3):
        size = scene.shape[axis]
        index = windows[axis][rows.windows]  # (R, samples, length)
        owner = rows.members if axis == 0 else np.arange(count)
        row = owner[:, None, None] * size + index
        flat.append(np.where((index >= 0) & (index < size), row, extents[axis] * size).reshape(-1))
    sizes = [len(a) for a in (rows.anchors, rows.referrants, *flat)]
    indices = _to_device(torch, np.concatenate([rows.anchors, rows.referrants, *flat]).astype(np.int64), device)
    anchors, referrants, *flat_indices = torch.split(indices, sizes)
    length, width, height = scene.shape
    table = np.zeros((len(masks) * length + 1, width * height), dtype=np.uint8)  # the last plane is the zero one
    table[:-1] = masks.reshape(len(masks) * length, width * height)
    dtype = torch.uint8 if samples**3 <= 255 else torch.int32
    planes = _to_device(torch, table, device).to(dtype)
    counts = None
    rest: tuple[int, ...]
    for axis in range(3):
        if counts is not None:  # (R, k, rest...) -> a table of (R * scene length of this axis + 1) planes
            moved = counts.movedim(axis + 1, 1)  # (R, size, ...): this axis' scene index second
            planes = torch.zeros((count * moved.shape[1] + 1, math.prod(moved.shape[2:])), dtype=dtype, device=device)
            planes[:-1].view(moved.shape).copy_(moved)
            rest = tuple(moved.shape[2:])
        else:
            rest = (width, height)
        part = planes.index_select(0, flat_indices[axis]).view(count, samples, layout[axis], *rest)
        summed = part[:, 0] if samples == 1 else part.sum(dim=1, dtype=dtype)
        # (R, this axis' layout length, the axes still in scene voxels...), back in axis order
        counts = summed if axis == 0 else summed.movedim(1, axis + 1)
    assert counts is not None
    occupied = counts >= plan.minimum  # (R, l, w, h)
    del counts, planes, part, summed  # the largest tables: not alive beside the output
    grids = torch.empty((len(anchors), 3, *layout), dtype=torch.bool, device=device)
    grids[:, 1], grids[:, 2] = occupied.index_select(0, anchors), occupied.index_select(0, referrants)
    torch.logical_or(grids[:, 1], grids[:, 2], out=grids[:, 0])
    return grids, plan.coverage


@dataclass(frozen=True)
class _MaskRows:
    """The rows the device samples: one per (anchor window, member object) of a scene's plan.

    Attributes:
        members: (R,) the object of each row; windows: (R,) its anchor's window number.
        anchors, referrants: (P,) per pair, the row of its anchor and of its referrant in the anchor's window.
    """

    members: np.ndarray
    windows: np.ndarray
    anchors: np.ndarray
    referrants: np.ndarray


def _mask_rows(plan: MaskPairPlan) -> tuple[_MaskRows, list[np.ndarray]]:
    """The rows of ``plan`` and, per axis, its windows' (K, samples, layout length) scene indices."""
    members: list[int] = []
    windows: list[int] = []
    anchors = np.zeros(len(plan.pairs), dtype=np.int64)
    referrants = np.zeros(len(plan.pairs), dtype=np.int64)
    for window, (anchor, numbers) in enumerate(plan.by_anchor.items()):
        objects = sorted({anchor, *(plan.pairs[n][1] for n in numbers)})
        row_of = {m: len(members) + k for k, m in enumerate(objects)}
        members += objects
        windows += [window] * len(objects)
        anchors[numbers] = row_of[anchor]
        referrants[numbers] = [row_of[plan.pairs[n][1]] for n in numbers]
    axes = [np.stack([plan.indices[anchor][axis] for anchor in plan.by_anchor]) for axis in range(3)]
    return _MaskRows(np.array(members), np.array(windows), anchors, referrants), axes


def _to_device(torch: Any, array: np.ndarray, device: str) -> torch.Tensor:
    """``array`` on ``device``; to a GPU from pinned memory without waiting for the device's queue (a
    copy from pageable memory waits for it)."""
    tensor = torch.from_numpy(array)
    if torch.device(device).type != "cuda":
        return tensor.to(device)
    return tensor.pin_memory().to(device, non_blocking=True)
