"""Voxel grids as Rerun boxes or points.

Pair grids are relvox's (:func:`relvox.pair_grid`): voxels of the anchor-centred pair frame (the anchor's
origin, its yaw removed), so the view shows exactly what the relation encoder is given for that layout.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import rerun as rr

from relvox import Grid, SceneObject, pair_grid
from relvox.checks import positive, positive_int, probability
from relvox.options import option

VoxelStyle = Literal["boxes", "points", "off"]


@dataclass(frozen=True)
class VoxelConfig:
    """How pair voxels are made and drawn.

    Attributes:
        grid: voxels per axis (relembed's ``grid``; the paper's 100).
        extent: half width of the grid [m] (the paper's 0.5, so 1 cm voxels at grid 100).
        samples, fill: supersampling of the voxelizer (relembed's ``voxel_samples`` / ``voxel_fill``).
        style: "boxes" (one cube per voxel), "points" (one dot per voxel centre) or "off".
    """

    grid: int = option(100, help="pair grid voxels per axis", minimum=2)
    extent: float = option(0.5, help="pair grid half width [m]", minimum=0, exclusive_minimum=True)
    samples: int = option(1, help="voxelizer sub-points per axis", minimum=1, flag="voxel_samples")
    fill: float = option(0.5, help="voxel fill threshold", minimum=0, maximum=1, exclusive_minimum=True, flag="voxel_fill")
    style: VoxelStyle = option("boxes", help="pair voxels, or a task's sensed voxels", flag="voxels")

    def __post_init__(self) -> None:
        positive_int("voxels.grid", self.grid)
        positive("voxels.extent", self.extent)
        positive_int("voxels.samples", self.samples)
        if probability("voxels.fill", self.fill) == 0.0:
            raise ValueError("voxels.fill must be in (0, 1], got 0")
        if self.style not in ("boxes", "points", "off"):
            raise ValueError(f"voxels.style must be boxes, points or off, got {self.style!r}")

    @property
    def layout(self) -> Grid:
        """The grid layout in the pair frame."""
        return Grid.centered(self.grid, 2 * self.extent / self.grid)


def pair_masks(anchor: SceneObject, referrant: SceneObject, config: VoxelConfig) -> tuple[np.ndarray, str | None]:
    """((3, L, W, H) bool pair grid, None), or (an all-empty grid, the reason) when relvox cannot voxelize
    the pair on this layout (an object outside the grid, or thinner than a voxel)."""
    layout = config.layout
    try:
        return pair_grid(anchor, referrant, grid=layout, samples=config.samples, fill_threshold=config.fill), None
    except ValueError as error:
        return np.zeros((3, *layout.shape), dtype=bool), str(error)


def voxel_archetype(mask: np.ndarray, grid: Grid, style: VoxelStyle, color: Sequence[int]) -> Any:
    """Boxes3D or Points3D of the occupied voxels of an (L, W, H) mask, in the grid's frame [m]."""
    centres = grid.index_to_points(np.argwhere(mask)).astype(np.float32)
    if style == "points":
        return rr.Points3D(centres, radii=0.35 * grid.voxel_size, colors=[color])
    half = np.full_like(centres, 0.5 * grid.voxel_size)
    return rr.Boxes3D(centers=centres, half_sizes=half, colors=[color], fill_mode=rr.components.FillMode.Solid)
