"""Relational features read off voxel masks (ground truth or noisy): bounds, centroid, DiscreteRel."""

from __future__ import annotations

import numpy as np

from relvox.grid import Grid

#: The 26 DiscreteRel regions around an anchor's voxel bounds, as (dx, dy, dz) in {-1, 0, 1}^3 minus the
#: centre, in the order of :func:`discrete_relation`'s one-hot vector (lexicographic).
DISCRETE_REGIONS: tuple[tuple[int, int, int], ...] = tuple(
    (dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) != (0, 0, 0)
)
_CENTRE_CODE = 13  # 9 * 1 + 3 * 1 + 1


def region_name(offset: tuple[int, int, int]) -> str:
    """A readable name for a region offset: (0, 0, 1) -> "+z", (-1, 1, 0) -> "-x+y"."""
    if offset not in DISCRETE_REGIONS:
        raise ValueError(f"offset must be one of the 26 regions in {{-1, 0, 1}}^3 minus the centre, got {offset!r}")
    return "".join(f"{'+' if d > 0 else '-'}{axis}" for d, axis in zip(offset, "xyz", strict=True) if d)


def _checked(mask: np.ndarray, name: str) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.ndim != 3:
        raise ValueError(f"{name} must be a 3-D (L, W, H) mask, got shape {mask.shape}")
    return mask


def mask_box(mask: np.ndarray, *, name: str = "mask") -> np.ndarray | None:
    """(2, 3) inclusive [min, max] voxel indices of the occupied voxels, or None for an empty mask (one
    pass that finds the occupied voxels: an object is a small part of a large grid)."""
    mask = _checked(mask, name)
    flat = np.flatnonzero(mask)
    if len(flat) == 0:
        return None
    _, width, height = mask.shape
    x, rest = np.divmod(flat, width * height)
    y, z = np.divmod(rest, height)
    return np.array([[x[0], y.min(), z.min()], [x[-1], y.max(), z.max()]])


def occupied_indices(mask: np.ndarray, *, name: str = "mask") -> np.ndarray:
    """(V, 3) ``np.argwhere(mask)`` (the same rows in the same order), found within the mask's box."""
    box = mask_box(mask, name=name)
    if box is None:
        return np.zeros((0, 3), dtype=np.int64)
    return np.argwhere(np.asarray(mask)[tuple(slice(low, high + 1) for low, high in box.T)]) + box[0]


def _indices(mask: np.ndarray, name: str) -> np.ndarray:
    indices = occupied_indices(mask, name=name)
    if len(indices) == 0:
        raise ValueError(f"{name} is empty: no occupied voxel")
    return indices


def mask_index_bounds(mask: np.ndarray, *, name: str = "mask") -> np.ndarray:
    """(2, 3) inclusive [min, max] voxel indices of the occupied voxels."""
    box = mask_box(mask, name=name)
    if box is None:
        raise ValueError(f"{name} is empty: no occupied voxel")
    return box


def mask_bounds(mask: np.ndarray, grid: Grid, *, name: str = "mask") -> np.ndarray:
    """(2, 3) grid-frame [min, max] corners [m] of the box around the occupied voxels (outer faces)."""
    grid.check_array(name, np.asarray(mask), leading=0)
    bounds = mask_index_bounds(mask, name=name)
    return np.stack([grid.lower + bounds[0] * grid.voxel_size, grid.lower + (bounds[1] + 1) * grid.voxel_size])


def mask_centroid(mask: np.ndarray, grid: Grid, *, name: str = "mask") -> np.ndarray:
    """(3,) grid-frame mean [m] of the occupied voxel centres."""
    grid.check_array(name, np.asarray(mask), leading=0)
    return grid.index_to_points(_indices(mask, name)).mean(axis=0)


def centroid_box_features(mask: np.ndarray, grid: Grid, *, name: str = "mask") -> np.ndarray:
    """(9,) float32 [centroid xyz, box min xyz, box max xyz] [m], the paper's mean-position + bounds input."""
    bounds = mask_bounds(mask, grid, name=name)
    return np.concatenate([mask_centroid(mask, grid, name=name), bounds[0], bounds[1]]).astype(np.float32)


def discrete_region_counts(anchor_mask: np.ndarray, referrant_mask: np.ndarray) -> np.ndarray:
    """(26,) referrant voxel counts per region (order :data:`DISCRETE_REGIONS`) around the anchor's bounds.

    Per axis, a voxel index below the anchor's minimum is -1, within [min, max] is 0, above is +1;
    referrant voxels inside the anchor's bounding box (the centre region) are not counted.
    """
    if np.shape(anchor_mask) != np.shape(referrant_mask):
        raise ValueError(f"anchor_mask {np.shape(anchor_mask)} and referrant_mask {np.shape(referrant_mask)} differ in shape")
    bounds = mask_index_bounds(anchor_mask, name="anchor_mask")
    indices = _indices(referrant_mask, "referrant_mask")
    codes = (indices >= bounds[0]).astype(np.int64) + (indices > bounds[1])
    region = codes[:, 0] * 9 + codes[:, 1] * 3 + codes[:, 2]
    counts = np.bincount(region, minlength=27)
    return np.delete(counts, _CENTRE_CODE)


def discrete_relation(anchor_mask: np.ndarray, referrant_mask: np.ndarray) -> np.ndarray:
    """DiscreteRel: float32 (26,) one-hot of the region holding most referrant voxels.

    Ties go to the first region in :data:`DISCRETE_REGIONS`. A referrant wholly inside the anchor's
    bounds has no region and gives the zero vector.
    """
    counts = discrete_region_counts(anchor_mask, referrant_mask)
    one_hot = np.zeros(len(DISCRETE_REGIONS), dtype=np.float32)
    if counts.any():
        one_hot[int(np.argmax(counts))] = 1.0
    return one_hot
