"""The explicit rules of the food-cutting precondition (no simulator can cut, so no physics decides).

Three rules on the ground-truth geometry, all of which must hold: ``edge_contact`` (the cutting edge within
``CONTACT_DISTANCE`` = 1 cm of the food, at most ``MAX_PENETRATION`` = 5 mm inside), ``passes_through`` (the
blade upright within ``MAX_TILT``, the edge level within ``MAX_SLOPE``, both 20 degrees, over the food's
centre) and ``stroke_clear`` (nothing in the 5 cm back-and-forth stroke, ``CLEARANCE`` 1 cm). The paper's
wording and the geometry: docs/design/tasks.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from relvox import Cuboid, Cylinder, Grid, Knife, Pose, SceneObject, Sphere, voxelize
from relvox.scene import transformed_bounds

CONTACT_DISTANCE = 0.01
MAX_PENETRATION = 0.005
MAX_TILT = math.radians(20.0)
MAX_SLOPE = math.radians(20.0)
STROKE = 0.05
CLEARANCE = 0.01
#: Voxel of the stroke-volume test [m] and points per metre along the edge.
STROKE_VOXEL = 0.002
EDGE_POINTS_PER_M = 1000


@dataclass(frozen=True)
class CuttingRules:
    """The three rules' results and the numbers behind them."""

    edge_contact: bool
    passes_through: bool
    stroke_clear: bool
    edge_distance: float  # smallest signed distance of the edge to the food's surface [m] (< 0 inside)
    edge_depth: float  # deepest point of the edge inside the food [m] (0 if none)
    blade_tilt: float  # angle of the blade plane from vertical [rad]
    edge_slope: float  # angle of the edge from horizontal [rad]
    obstacles: tuple[int, ...]  # indices (into the scene's objects) of the distractors in the stroke volume

    @property
    def holds(self) -> bool:
        return self.edge_contact and self.passes_through and self.stroke_clear


def signed_distance(points: np.ndarray, food: SceneObject) -> np.ndarray:
    """(P,) signed distance [m] from (P, 3) world points to the surface of a cuboid, cylinder or sphere
    (negative inside)."""
    local = (np.asarray(points, dtype=np.float64) - food.pose.position) @ food.pose.rotation
    shape = food.shape
    if isinstance(shape, Sphere):
        return np.linalg.norm(local, axis=1) - shape.radius
    if isinstance(shape, Cuboid):
        q = np.abs(local) - 0.5 * np.array(shape.size)
    elif isinstance(shape, Cylinder):
        q = np.stack([np.hypot(local[:, 0], local[:, 1]) - shape.radius, np.abs(local[:, 2]) - 0.5 * shape.height], axis=1)
    else:
        raise ValueError(f"food must be a cuboid, cylinder or sphere, got {shape.kind!r}")
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


def _food_half_width(food: SceneObject) -> float:
    shape = food.shape
    if isinstance(shape, Cuboid):
        return 0.5 * min(shape.size[0], shape.size[1])
    assert isinstance(shape, Cylinder | Sphere), "food is a cuboid, cylinder or sphere"
    return shape.radius


def stroke_volume(knife: SceneObject, *, table_height: float = 0.0) -> Grid:
    """The knife's stroke volume as a grid of ``STROKE_VOXEL`` voxels in its heading frame (see rule 3)."""
    heading = knife.pose.heading_frame()
    bounds = transformed_bounds(knife.shape.local_bounds(), heading.inverse().compose(knife.pose))
    lower = np.array([bounds[0, 0] - STROKE, bounds[0, 1] - CLEARANCE, table_height - heading.position[2]])
    upper = np.array([bounds[1, 0] + STROKE, bounds[1, 1] + CLEARANCE, bounds[1, 2]])
    return Grid.from_bounds(lower, upper, STROKE_VOXEL, frame=heading)


def cutting_rules(objects: list[SceneObject], knife_index: int, food_index: int, *, table_height: float = 0.0) -> CuttingRules:
    """Apply the three rules to a scene (``objects`` in the world frame)."""
    knife, food = objects[knife_index], objects[food_index]
    if not isinstance(knife.shape, Knife):
        raise ValueError(f"object {knife_index} must be a knife, got {knife.shape.kind!r}")
    ends = knife.pose.transform_points(knife.shape.cutting_edge())
    count = max(2, int(np.linalg.norm(ends[1] - ends[0]) * EDGE_POINTS_PER_M) + 1)
    edge = ends[0] + np.linspace(0.0, 1.0, count)[:, None] * (ends[1] - ends[0])
    distances = signed_distance(edge, food)
    edge_distance, edge_depth = float(distances.min()), float(max(0.0, -distances.min()))
    contact = edge_distance <= CONTACT_DISTANCE and edge_depth <= MAX_PENETRATION
    rotation = knife.pose.rotation
    blade_normal = rotation[:, 1]  # the blade's plane is the body's x-z plane
    tilt = float(math.asin(min(1.0, abs(blade_normal[2]))))
    direction = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
    slope = float(math.asin(min(1.0, abs(direction[2]))))
    # Where the food's centre falls under the edge: along it (within its length) and across the blade plane.
    along = float(np.dot(food.pose.position[:2] - ends[0][:2], direction[:2]) / max(np.linalg.norm(direction[:2]) ** 2, 1e-12))
    across_axis = np.array([-direction[1], direction[0]]) / max(np.linalg.norm(direction[:2]), 1e-12)
    across = abs(float(np.dot(food.pose.position[:2] - ends[0][:2], across_axis)))
    length = float(np.linalg.norm(ends[1][:2] - ends[0][:2]))
    under = 0.0 <= along <= length and across < _food_half_width(food)
    passes = tilt <= MAX_TILT and slope <= MAX_SLOPE and under
    volume = stroke_volume(knife, table_height=table_height)
    obstacles = tuple(
        i
        for i, obj in enumerate(objects)
        if i not in (knife_index, food_index) and voxelize(obj, volume, allow_empty=True, name=f"object {i}").any()
    )
    return CuttingRules(contact, passes, not obstacles, edge_distance, edge_depth, tilt, slope, obstacles)


def knife_pose_for_edge(knife: Knife, *, yaw: float, roll: float, pitch: float, edge_middle: np.ndarray) -> Pose:
    """The knife's pose with the given turn (Rz(yaw) Ry(pitch) Rx(roll)) whose cutting edge's middle is at
    ``edge_middle`` (world, m)."""
    rotation = Pose.from_euler((0, 0, 0), roll=roll, pitch=pitch, yaw=yaw).rotation
    middle = knife.cutting_edge().mean(axis=0)
    return Pose(np.asarray(edge_middle, dtype=np.float64) - rotation @ middle, rotation)
