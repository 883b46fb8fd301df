"""Random table-top scenes of upright primitives resting on the table, for demos, tests and benchmarks."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from relvox.checks import positive
from relvox.pose import Pose
from relvox.scene import SceneObject
from relvox.shapes import PRIMITIVE_KINDS, sample_primitive


def sample_tabletop(
    rng: np.random.Generator,
    count: int,
    *,
    half_width: float = 0.3,
    size_range: tuple[float, float] = (0.04, 0.20),
    kinds: Sequence[str] = PRIMITIVE_KINDS,
    gap: float = 0.01,
    table_height: float = 0.0,
    max_tries: int = 1000,
) -> list[SceneObject]:
    """``count`` primitives resting upright on the table (yaw uniform), footprints at least ``gap`` m apart,
    centres within +-``half_width`` m of the origin.

    Raises ``ValueError`` when the objects do not fit after ``max_tries`` draws.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    half_width = positive("half_width", half_width)
    objects: list[SceneObject] = []
    radii: list[float] = []
    for _ in range(max_tries):
        if len(objects) == count:
            break
        shape = sample_primitive(rng, size_range=size_range, kinds=kinds)
        bounds = shape.local_bounds()
        # The footprint's circumscribed radius: a conservative no-overlap test for any yaw.
        radius = float(np.hypot(*np.abs(bounds[:, :2]).max(axis=0)))
        xy = rng.uniform(-half_width, half_width, 2)
        if any(math.dist(xy, other.pose.position[:2]) < radius + r + gap for other, r in zip(objects, radii, strict=True)):
            continue
        position = (xy[0], xy[1], table_height - bounds[0, 2])
        objects.append(
            SceneObject(shape, Pose.from_xyz_yaw(position, rng.uniform(-math.pi, math.pi)), name=f"{shape.kind}_{len(objects)}")
        )
        radii.append(radius)
    if len(objects) < count:
        raise ValueError(f"could not place {count} objects without overlap within +-{half_width} m after {max_tries} tries")
    return objects
