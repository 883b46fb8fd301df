"""Mass properties of uniform solids: relvox's primitives, and bodies made of several posed parts.

The multi-body simulator hands these to the model builder instead of letting it integrate each shape:
the builder's own accumulation runs warp's Python-scope operators per shape, about half of building a
model of many worlds on the host (docs/design/physics.md).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from relvox import Cuboid, Cylinder, Knife, Pose, Sphere
from relvox.shapes import Shape


def solid_inertia(shape: Shape, mass: float) -> np.ndarray:
    """(3, 3) inertia [kg m^2] about the centre of a uniform solid primitive of ``mass`` [kg], in its frame
    (a cylinder's axis is z)."""
    if isinstance(shape, Cuboid):
        a, b, c = shape.size
        return np.diag([b * b + c * c, a * a + c * c, a * a + b * b]) * mass / 12.0
    if isinstance(shape, Cylinder):
        r, h = shape.radius, shape.height
        side = mass * (3 * r * r + h * h) / 12.0
        return np.diag([side, side, 0.5 * mass * r * r])
    if isinstance(shape, Sphere):
        return np.eye(3) * 0.4 * mass * shape.radius**2
    raise ValueError(f"relsim simulates cuboids, cylinders and spheres, got {shape.kind!r}")


def mass_properties(parts: Iterable[tuple[Shape, Pose]], density: float) -> tuple[float, np.ndarray, np.ndarray] | None:
    """Mass [kg], (3,) centre of mass [m] and (3, 3) inertia about it [kg m^2] of disjoint uniform solids
    of ``density`` [kg/m^3], each a shape at a pose in one frame, the result in that frame; None if a part
    is not a cuboid, cylinder, sphere or knife (a mesh: the builder integrates it)."""
    solids: list[tuple[Shape, Pose]] = []
    for shape, pose in parts:
        if isinstance(shape, Knife):
            solids.extend(shape.posed_boxes(pose))
        elif isinstance(shape, Cuboid | Cylinder | Sphere):
            solids.append((shape, pose))
        else:
            return None
    masses = np.array([density * shape.volume() for shape, _ in solids])
    centres = np.array([pose.position for _, pose in solids])
    mass = float(masses.sum())
    com = masses @ centres / mass
    inertia = np.zeros((3, 3))
    for (shape, pose), m, centre in zip(solids, masses, centres, strict=True):
        rotation = pose.rotation
        offset = centre - com  # parallel axes (Steiner)
        inertia += rotation @ solid_inertia(shape, m) @ rotation.T + m * (offset @ offset * np.eye(3) - np.outer(offset, offset))
    return mass, com, inertia
