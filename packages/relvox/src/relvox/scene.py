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
    """(2, 3) axis-aligned bounds, in the parent frame, of a (2, 3) local box moved by ``pose`` [m]."""
    corners = np.array(np.meshgrid(*local_bounds.T, indexing="ij")).reshape(3, -1).T
    moved = pose.transform_points(corners)
    return np.stack([moved.min(axis=0), moved.max(axis=0)])
