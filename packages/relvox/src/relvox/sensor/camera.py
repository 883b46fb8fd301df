"""Pinhole depth cameras (OpenCV convention: +z forward, +x right, +y down in the camera frame)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from relvox.checks import finite_array, non_negative, positive, positive_int
from relvox.pose import Pose, rotation_from_quaternion


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
        width, height: image size [px].
        fx, fy: focal lengths [px]; cx, cy: principal point [px] (pixel (i, j) has its centre at i + 0.5, j + 0.5).
        pose: camera frame -> world frame.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    pose: Pose

    def __post_init__(self) -> None:
        positive_int("camera.width", self.width)
        positive_int("camera.height", self.height)
        for name in ("fx", "fy"):
            positive(f"camera.{name}", getattr(self, name))
        for name in ("cx", "cy"):
            finite_array(f"camera.{name}", getattr(self, name), ())

    @classmethod
    def look_at(
        cls,
        eye: Sequence[float] | np.ndarray,
        target: Sequence[float] | np.ndarray,
        *,
        up: Sequence[float] | np.ndarray = (0.0, 0.0, 1.0),
        width: int = 320,
        height: int = 240,
        fov_y_deg: float = 50.0,
    ) -> Camera:
        """A camera at ``eye`` looking at ``target`` (world, m) with vertical field of view ``fov_y_deg``."""
        eye_point, target_point = finite_array("camera.eye", eye, (3,)), finite_array("camera.target", target, (3,))
        forward = target_point - eye_point
        if np.linalg.norm(forward) < 1e-9:
            raise ValueError("camera.eye and camera.target must differ")
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, finite_array("camera.up", up, (3,)))
        if np.linalg.norm(right) < 1e-9:
            raise ValueError("camera.up must not be parallel to the viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        fov = positive("camera.fov_y_deg", fov_y_deg)
        if fov >= 180.0:
            raise ValueError(f"camera.fov_y_deg must be < 180, got {fov_y_deg}")
        focal = 0.5 * height / math.tan(math.radians(fov) / 2.0)
        rotation = np.stack([right, down, forward], axis=1)
        return cls(width, height, focal, focal, 0.5 * width, 0.5 * height, Pose(eye_point, rotation))

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit ray directions (H, W, 3) in the world frame through every pixel centre, and the (H, W)
        cosine between each ray and the optical axis (z-depth = distance * cosine)."""
        u = (np.arange(self.width) + 0.5 - self.cx) / self.fx
        v = (np.arange(self.height) + 0.5 - self.cy) / self.fy
        grid_u, grid_v = np.meshgrid(u, v)
        directions = np.stack([grid_u, grid_v, np.ones_like(grid_u)], axis=-1)
        norms = np.linalg.norm(directions, axis=-1, keepdims=True)
        directions /= norms
        return directions @ self.pose.rotation.T, 1.0 / norms[..., 0]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel column, row (int, may be outside the image) and z-depth [m] of (M, 3) world points."""
        with np.errstate(divide="ignore", invalid="ignore"):
            column, row, z = projection(np, np.asarray(points, dtype=np.float64), self)
        return column.astype(np.int64), row.astype(np.int64), z

    def perturbed(self, rng: np.random.Generator, *, translation_sigma: float, rotation_sigma: float) -> Camera:
        """The same camera with its pose off by Gaussian translation [m] and rotation [rad] errors."""
        translation_sigma = non_negative("translation_sigma", translation_sigma)
        rotation_sigma = non_negative("rotation_sigma", rotation_sigma)
        axis_angle = rng.normal(0.0, rotation_sigma, 3)
        angle = float(np.linalg.norm(axis_angle))
        if angle > 0.0:
            axis = axis_angle / angle
            quaternion = np.concatenate([axis * math.sin(angle / 2), [math.cos(angle / 2)]])
            delta = rotation_from_quaternion(quaternion)
        else:
            delta = np.eye(3)
        position = self.pose.position + rng.normal(0.0, translation_sigma, 3)
        pose = Pose(position, delta @ self.pose.rotation)
        return Camera(self.width, self.height, self.fx, self.fy, self.cx, self.cy, pose)


def projection(xp: Any, points: Any, camera: Camera) -> tuple[Any, Any, Any]:
    """Pixel column and row (floats, -1 where a point is behind the camera or projects nowhere) and z-depth
    [m] of (M, 3) float64 world points, with ``xp`` numpy or torch (the points' library).

    Written with elementwise products and sums, in one order, with no matmul (whose BLAS kernels may fuse or
    reorder them): numpy and torch, on any device, give the same bits.
    """
    position, rotation = camera.pose.position.tolist(), camera.pose.rotation.tolist()
    offsets = [points[:, axis] - position[axis] for axis in range(3)]
    local = [offsets[0] * rotation[0][j] + offsets[1] * rotation[1][j] + offsets[2] * rotation[2][j] for j in range(3)]
    z = local[2]
    column = xp.floor(camera.fx * local[0] / z + camera.cx)
    row = xp.floor(camera.fy * local[1] / z + camera.cy)
    bad = ~xp.isfinite(column) | ~xp.isfinite(row) | (z <= 0)
    return xp.where(bad, -1.0, column), xp.where(bad, -1.0, row), z


def default_rig(
    count: int = 5,
    *,
    target: Sequence[float] = (0.0, 0.0, 0.08),
    distance: float = 0.9,
    elevation_deg: float = 40.0,
    width: int = 320,
    height: int = 240,
    fov_y_deg: float = 50.0,
    azimuth_offset_deg: float = 0.0,
) -> list[Camera]:
    """``count`` cameras evenly spaced around the table, ``distance`` m from ``target``, looking down at it
    from ``elevation_deg`` above the horizontal (the paper's real setup had 5 cameras around the workspace)."""
    count = positive_int("count", count)
    distance = positive("distance", distance)
    elevation = math.radians(finite_array("elevation_deg", elevation_deg, ()))
    centre = finite_array("target", target, (3,))
    cameras = []
    for index in range(count):
        azimuth = math.radians(azimuth_offset_deg) + 2.0 * math.pi * index / count
        offset = distance * np.array(
            [math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)]
        )
        cameras.append(Camera.look_at(centre + offset, centre, width=width, height=height, fov_y_deg=fov_y_deg))
    return cameras
