"""Regular voxel grids: layout (shape, voxel size, origin) in a frame placed in the world."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from relvox.checks import finite_array, positive, positive_int_triple
from relvox.pose import Pose

#: The paper's relation grid: 100^3 voxels of 1 cm, centred on the anchor (+-0.5 m).
RELATION_GRID_SHAPE = 100
RELATION_VOXEL_SIZE = 0.01


@dataclass(frozen=True)
class Grid:
    """A regular grid of cubic voxels.

    Voxel ``(i, j, k)`` spans ``origin + [i, i+1) * voxel_size`` (likewise for j, k) in the grid frame,
    and its centre is ``origin + (index + 0.5) * voxel_size``. Arrays over the grid have shape
    ``(..., L, W, H)`` with ``L, W, H = shape`` along the grid frame's x, y, z axes.

    Attributes:
        shape: voxels along x, y, z (L, W, H).
        voxel_size: edge length of one voxel [m].
        origin: (3,) minimum corner of the grid in the grid frame [m].
        frame: the grid frame in the world (grid frame -> world).
    """

    shape: tuple[int, int, int]
    voxel_size: float
    origin: tuple[float, float, float]
    frame: Pose = field(default_factory=Pose.identity)

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape", positive_int_triple("grid.shape", self.shape))
        object.__setattr__(self, "voxel_size", positive("grid.voxel_size", self.voxel_size))
        origin = finite_array("grid.origin", self.origin, (3,))
        object.__setattr__(self, "origin", tuple(float(v) for v in origin))
        if not isinstance(self.frame, Pose):
            raise ValueError(f"grid.frame must be a relvox Pose, got {type(self.frame).__name__}")

    @classmethod
    def centered(
        cls,
        shape: int | Sequence[int] = RELATION_GRID_SHAPE,
        voxel_size: float = RELATION_VOXEL_SIZE,
        *,
        center: Sequence[float] = (0.0, 0.0, 0.0),
        frame: Pose | None = None,
    ) -> Grid:
        """A grid whose centre is at ``center`` (grid frame, m); the default is the paper's relation grid."""
        dims = positive_int_triple("grid.shape", shape)
        size = positive("grid.voxel_size", voxel_size)
        centre = finite_array("grid.center", center, (3,))
        origin = centre - 0.5 * size * np.array(dims, dtype=np.float64)
        return cls(dims, size, tuple(origin), frame if frame is not None else Pose.identity())

    @classmethod
    def from_bounds(
        cls,
        lower: Sequence[float] | np.ndarray,
        upper: Sequence[float] | np.ndarray,
        voxel_size: float,
        *,
        frame: Pose | None = None,
    ) -> Grid:
        """The grid of ``voxel_size`` voxels that covers the box [lower, upper] (grid frame, m), rounded up."""
        size = positive("grid.voxel_size", voxel_size)
        low, high = finite_array("grid.lower", lower, (3,)), finite_array("grid.upper", upper, (3,))
        if np.any(high <= low):
            raise ValueError(f"grid.upper must exceed grid.lower on every axis, got {low.tolist()} and {high.tolist()}")
        nx, ny, nz = (int(n) for n in np.ceil((high - low) / size - 1e-9))
        return cls((nx, ny, nz), size, tuple(low), frame if frame is not None else Pose.identity())

    @property
    def lower(self) -> np.ndarray:
        """(3,) minimum corner in the grid frame [m]."""
        return np.array(self.origin)

    @property
    def upper(self) -> np.ndarray:
        """(3,) maximum corner in the grid frame [m]."""
        return self.lower + self.voxel_size * np.array(self.shape)

    @property
    def num_voxels(self) -> int:
        """L * W * H."""
        return int(np.prod(self.shape))

    def with_frame(self, frame: Pose) -> Grid:
        """The same layout placed at another frame."""
        return replace(self, frame=frame)

    def axis_centers(self, axis: int, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Grid-frame coordinates [m] of voxel centres ``start..stop`` along ``axis`` (0, 1, 2)."""
        stop = self.shape[axis] if stop is None else stop
        return self.origin[axis] + (np.arange(start, stop, dtype=np.float64) + 0.5) * self.voxel_size

    def voxel_centers(self) -> np.ndarray:
        """(L, W, H, 3) grid-frame coordinates of every voxel centre [m]."""
        axes = [self.axis_centers(a) for a in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def index_of(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) integer voxel indices of (..., 3) grid-frame points [m] (may fall outside the grid)."""
        return np.floor((np.asarray(points, dtype=np.float64) - self.lower) / self.voxel_size).astype(np.int64)

    def index_to_points(self, indices: np.ndarray) -> np.ndarray:
        """(..., 3) grid-frame voxel centres [m] of (..., 3) integer indices."""
        return self.lower + (np.asarray(indices, dtype=np.float64) + 0.5) * self.voxel_size

    def check_array(self, name: str, array: np.ndarray, *, leading: int | None = None) -> None:
        """Raise ``ValueError`` unless ``array``'s last three dimensions are this grid's shape."""
        shape = tuple(array.shape)
        if shape[-3:] != self.shape or (leading is not None and len(shape) != 3 + leading):
            expected = ("C, " * (leading or 0)) + "L, W, H"
            raise ValueError(f"{name} must have shape ({expected}) = (..., {self.shape}), got {shape}")
