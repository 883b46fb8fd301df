"""Rigid poses: a position (m) and a rotation matrix.

A :class:`Pose` maps points from the body frame into the parent frame: ``p_parent = R @ p_body + t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from relvox.checks import finite_array

_ORTHONORMAL_TOLERANCE = 1e-6


def rotation_about_z(yaw: float) -> np.ndarray:
    """Return the (3, 3) rotation by ``yaw`` (rad) about the z axis."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Return the (3, 3) rotation R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (rad, extrinsic x-y-z)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return rotation_about_z(yaw) @ ry @ rx


def rotation_from_quaternion(quaternion_xyzw: object) -> np.ndarray:
    """Return the (3, 3) rotation of a unit quaternion given as (x, y, z, w); it is normalised first."""
    q = finite_array("quaternion", quaternion_xyzw, (4,))
    norm = float(np.linalg.norm(q))
    if norm < 1e-12:
        raise ValueError("quaternion must not be zero")
    x, y, z, w = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_rotation(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a (3, 3) rotation matrix (Shepperd's method), w >= 0 not enforced."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    norm = math.sqrt(sum(v * v for v in q))
    return (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)


def yaw_of(rotation: np.ndarray) -> float:
    """Return the heading (rad) of a rotation: the angle of its x axis projected on the xy plane.

    Where the x axis is (nearly) vertical the heading of the y axis, less pi/2, is used instead.
    """
    x_axis, y_axis = rotation[:, 0], rotation[:, 1]
    if math.hypot(x_axis[0], x_axis[1]) > 1e-6:
        return math.atan2(x_axis[1], x_axis[0])
    return math.atan2(y_axis[1], y_axis[0]) - math.pi / 2


@dataclass(frozen=True)
class Pose:
    """A rigid transform from a body frame into its parent frame.

    Attributes:
        position: (3,) translation of the body origin in the parent frame [m].
        rotation: (3, 3) rotation matrix whose columns are the body axes in the parent frame.
    """

    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        position = finite_array("pose.position", self.position, (3,))
        rotation = finite_array("pose.rotation", self.rotation, (3, 3))
        if not np.allclose(rotation.T @ rotation, np.eye(3), atol=_ORTHONORMAL_TOLERANCE):
            raise ValueError("pose.rotation must be orthonormal (R^T R = I)")
        if np.linalg.det(rotation) < 0.0:
            raise ValueError("pose.rotation must be a proper rotation (det = +1), got a reflection")
        position.setflags(write=False)
        rotation.setflags(write=False)
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "rotation", rotation)

    @classmethod
    def trusted(cls, position: np.ndarray, rotation: np.ndarray) -> Pose:
        """A pose of a float64 (3,) position and a (3, 3) rotation already known to be valid (made by this
        module), without the checks: for inner loops such as a placement bisection, which builds
        thousands of poses per scene. The arrays are taken as they are and made read-only."""
        position.setflags(write=False)
        rotation.setflags(write=False)
        pose = object.__new__(cls)
        object.__setattr__(pose, "position", position)
        object.__setattr__(pose, "rotation", rotation)
        return pose

    @classmethod
    def identity(cls) -> Pose:
        """The pose that leaves points where they are."""
        return cls.trusted(np.zeros(3), np.eye(3))

    @classmethod
    def from_xyz_yaw(cls, position: object, yaw: float = 0.0) -> Pose:
        """An upright pose at ``position`` (m) turned by ``yaw`` (rad) about z."""
        return cls(np.asarray(position, dtype=np.float64), rotation_about_z(float(yaw)))

    @classmethod
    def from_euler(cls, position: object, *, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> Pose:
        """A pose at ``position`` (m) with rotation Rz(yaw) Ry(pitch) Rx(roll) (rad)."""
        return cls(np.asarray(position, dtype=np.float64), rotation_from_euler(roll, pitch, yaw))

    @classmethod
    def from_quaternion(cls, position: object, quaternion_xyzw: object) -> Pose:
        """A pose at ``position`` (m) with the rotation of the quaternion (x, y, z, w)."""
        return cls(np.asarray(position, dtype=np.float64), rotation_from_quaternion(quaternion_xyzw))

    @property
    def yaw(self) -> float:
        """Heading of the body's x axis about the parent z axis [rad] (see :func:`yaw_of`)."""
        return yaw_of(self.rotation)

    def inverse(self) -> Pose:
        """The transform from the parent frame back into the body frame."""
        rotation_t = self.rotation.T
        return Pose.trusted(-(rotation_t @ self.position), rotation_t.copy())

    def compose(self, other: Pose) -> Pose:
        """``self * other``: first ``other``, then ``self`` (``other`` is expressed in this pose's body frame).

        Both are valid poses, so their product is one (to rounding): it is not checked again."""
        return Pose.trusted(self.rotation @ other.position + self.position, self.rotation @ other.rotation)

    def transform_points(self, points: np.ndarray) -> np.ndarray:
        """Map (..., 3) points from the body frame into the parent frame [m]."""
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.position

    def heading_frame(self) -> Pose:
        """The upright frame at this pose's position that keeps only its yaw: tilt is left in the body."""
        return Pose.from_xyz_yaw(self.position, self.yaw)
