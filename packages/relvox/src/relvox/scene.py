"""Objects placed in a scene: a shape, its pose and an optional task label."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relvox.pose import Pose
from relvox.shapes import Shape, shape_from_spec


@dataclass(frozen=True)
class SceneObject:
    """A shape at a pose in the scene (world) frame.

    Attributes:
        shape: the solid, in its body frame.
        pose: body frame -> world frame.
        label: optional task label ("knife", "food", "distractor", "remove", ...), used for label channels.
        name: optional human-readable name.
    """

    shape: Shape
    pose: Pose = field(default_factory=Pose.identity)
    label: str | None = None
    name: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.shape, Shape):
            raise ValueError(f"scene_object.shape must be a relvox Shape, got {type(self.shape).__name__}")
        if not isinstance(self.pose, Pose):
            raise ValueError(f"scene_object.pose must be a relvox Pose, got {type(self.pose).__name__}")

    def world_bounds(self) -> np.ndarray:
        """(2, 3) world-frame axis-aligned bounds of the body's local bounding box corners [m]."""
        return transformed_bounds(self.shape.local_bounds(), self.pose)

    def world_mesh(self) -> Any:
        """The shape's trimesh mesh moved into the world frame."""
        mesh = self.shape.mesh()
        transform = np.eye(4)
        transform[:3, :3] = self.pose.rotation
        transform[:3, 3] = self.pose.position
        mesh.apply_transform(transform)
        return mesh

    def to_spec(self) -> dict[str, Any]:
        """A JSON-compatible description (shape spec, position, row-major rotation, label, name)."""
        return {
            "shape": self.shape.to_spec(),
            "position": self.pose.position.tolist(),
            "rotation": self.pose.rotation.tolist(),
            "label": self.label,
            "name": self.name,
        }

    @classmethod
    def from_spec(cls, spec: dict[str, Any]) -> SceneObject:
        """Inverse of :meth:`to_spec`."""
        try:
            pose = Pose(np.asarray(spec["position"], float), np.asarray(spec["rotation"], float))
            return cls(shape_from_spec(spec["shape"]), pose, spec.get("label"), spec.get("name"))
        except KeyError as missing:
            raise ValueError(f"scene object spec lacks the field {missing}") from None


def transformed_bounds(local_bounds: np.ndarray, pose: Pose) -> np.ndarray:
    """(2, 3) axis-aligned bounds, in the parent frame, of a (2, 3) local box moved by ``pose`` [m].

    It is :func:`transformed_bounds_array` for one box, so the CPU voxelizer and the batched one round alike.
    """
    return transformed_bounds_array(np.asarray(local_bounds, dtype=np.float64), pose.position, pose.rotation)


def transformed_bounds_array(local_bounds: np.ndarray, positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """(..., 2, 3) parent-frame axis-aligned bounds [m] of (..., 2, 3) local boxes [min, max] [m] moved by
    poses given as positions (..., 3) [m] and rotations (..., 3, 3); the leading dimensions broadcast.

    Bound i is the min (max) over the 8 corners of ``R[i, 0] c0 + R[i, 1] c1 + R[i, 2] c2 + t[i]``, summed in
    that order with elementwise products: no matmul, whose BLAS kernels may fuse (FMA) or reorder the
    terms, and may do so differently for one matrix and a stack, so one box and a batch of boxes give the
    same bits. Rounded addition is monotone, so that min over corners is exactly the sum of the per-term
    minima, which is what is computed (no corner is formed).
    """
    # (..., 3 parent axes i, 3 body axes j): R[i, j] * min_j and R[i, j] * max_j.
    at_min, at_max = (rotations * local_bounds[..., None, end, :] for end in (0, 1))
    ends = []
    for terms in (np.minimum(at_min, at_max), np.maximum(at_min, at_max)):  # lowest / highest term
        ends.append(terms[..., 0] + terms[..., 1] + terms[..., 2] + positions)
    return np.stack(ends, axis=-2)
