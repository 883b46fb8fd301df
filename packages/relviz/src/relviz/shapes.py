"""relvox objects as Rerun archetypes: the shape in its body frame, the pose as a Transform3D.

Primitives become Rerun's own primitives (Boxes3D, Cylinders3D with the axis along body z, as relvox's
cylinders, Ellipsoids3D for spheres); a knife is its two boxes (handle and blade, :meth:`relvox.Knife.boxes`)
as one Boxes3D of two instances; any other shape (a mesh) becomes a Mesh3D of its triangles.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import rerun as rr

from relvox import Cuboid, Cylinder, Knife, Pose, Sphere

Color = Sequence[int]


def shape_archetype(shape: Any, color: Color, *, fill_mode: str = "solid", label: str | None = None) -> Any:
    """The archetype that draws ``shape`` centred at its body origin.

    Args:
        shape: a relvox shape (dimensions in m).
        color: RGBA, 0..255.
        fill_mode: "solid", "wireframe" or "transparent" (a translucent fill with a wireframe); meshes are
            always solid.
        label: text shown next to the shape.
    """
    fill = {
        "solid": rr.components.FillMode.Solid,
        "wireframe": rr.components.FillMode.MajorWireframe,
        "transparent": rr.components.FillMode.TransparentFillMajorWireframe,
    }[fill_mode]
    labels = [label] if label else None
    if isinstance(shape, Cuboid):
        return rr.Boxes3D(half_sizes=[0.5 * np.array(shape.size)], colors=[color], fill_mode=fill, labels=labels)
    if isinstance(shape, Cylinder):
        return rr.Cylinders3D(lengths=[shape.height], radii=[shape.radius], colors=[color], fill_mode=fill, labels=labels)
    if isinstance(shape, Sphere):
        return rr.Ellipsoids3D(half_sizes=[[shape.radius] * 3], colors=[color], fill_mode=fill, labels=labels)
    if isinstance(shape, Knife):
        parts = shape.boxes()
        return rr.Boxes3D(
            centers=[centre for centre, _ in parts],
            half_sizes=[0.5 * np.array(box.size) for _, box in parts],
            colors=[color],
            fill_mode=fill,
            labels=labels,
        )
    mesh = shape.mesh()
    return rr.Mesh3D(
        vertex_positions=np.asarray(mesh.vertices, dtype=np.float32),
        triangle_indices=np.asarray(mesh.faces, dtype=np.uint32),
        vertex_normals=np.asarray(mesh.vertex_normals, dtype=np.float32),
        albedo_factor=color,
    )


def shape_archetypes(shape: Any, color: Color, *, fill_mode: str = "solid", label: str | None = None) -> list[Any]:
    """:func:`shape_archetype` together with empty instances of the other shape archetypes.

    An entity whose shape changes kind over time (a cuboid in one scene, a sphere in the next) would
    otherwise keep showing the previous kind: logging Boxes3D does not clear an earlier Ellipsoids3D.
    """
    drawn = shape_archetype(shape, color, fill_mode=fill_mode, label=label)
    empty = [
        rr.Boxes3D(half_sizes=np.zeros((0, 3))),
        rr.Cylinders3D(lengths=np.zeros(0), radii=np.zeros(0)),
        rr.Ellipsoids3D(half_sizes=np.zeros((0, 3))),
        rr.Mesh3D(vertex_positions=np.zeros((0, 3))),
    ]
    return [drawn, *(e for e in empty if type(e) is not type(drawn))]


def transform(pose: Pose) -> rr.Transform3D:
    """The Transform3D that places a child entity at ``pose`` (child frame -> parent frame)."""
    return rr.Transform3D(translation=pose.position, mat3x3=pose.rotation)


def shape_summary(shape: Any) -> str:
    """One line: kind and dimensions in cm."""
    if isinstance(shape, Cuboid):
        x, y, z = (100 * v for v in shape.size)
        return f"cuboid {x:.1f} x {y:.1f} x {z:.1f} cm"
    if isinstance(shape, Cylinder):
        return f"cylinder r {100 * shape.radius:.1f} cm, h {100 * shape.height:.1f} cm"
    if isinstance(shape, Sphere):
        return f"sphere r {100 * shape.radius:.1f} cm"
    if isinstance(shape, Knife):
        return f"knife: blade {100 * shape.blade_size[0]:.1f} cm, handle {100 * shape.handle_size[0]:.1f} cm"
    return str(getattr(shape, "kind", type(shape).__name__))
