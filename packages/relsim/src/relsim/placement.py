"""Exact separation of upright primitives, for placing referrants next to (not into) anchors.

Both objects of a relsim scene are upright (turned only about z), so a cuboid or a cylinder is a prism:
a footprint (rectangle or disc) times a z interval. The distance between two prisms is
sqrt(d_footprint^2 + d_z^2), and a sphere's distance to a prism is its centre's distance less its
radius. Everything below is exact and takes microseconds.
"""

from __future__ import annotations

import math

import numpy as np

from relvox import Cuboid, Cylinder, SceneObject, Sphere


def _rectangle(obj: SceneObject) -> np.ndarray:
    """(4, 2) footprint corners of an upright cuboid, counter-clockwise [m]."""
    shape = obj.shape
    assert isinstance(shape, Cuboid), "the prisms of a footprint are cuboids or cylinders"
    hx, hy = 0.5 * shape.size[0], 0.5 * shape.size[1]
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return corners @ obj.pose.rotation[:2, :2].T + obj.pose.position[:2]


def _point_polygon_distance(point: np.ndarray, polygon: np.ndarray) -> float:
    """Distance from a 2-D point to a convex counter-clockwise polygon (0 inside)."""
    edges = np.roll(polygon, -1, axis=0) - polygon
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    if np.all(np.einsum("ij,ij->i", point - polygon, normals) <= 0):
        return 0.0
    t = np.clip(np.einsum("ij,ij->i", point - polygon, edges) / np.einsum("ij,ij->i", edges, edges), 0.0, 1.0)
    return float(np.min(np.linalg.norm(polygon + t[:, None] * edges - point, axis=1)))


def _polygon_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between two convex polygons (0 if they overlap), by separating axes and vertex-edge distances."""
    for polygon, other in ((a, b), (b, a)):
        edges = np.roll(polygon, -1, axis=0) - polygon
        normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
        for vertex, normal in zip(polygon, normals, strict=True):
            if np.all((other - vertex) @ normal > 0):
                break
        else:
            continue
        # Separated: the closest points are a vertex of one and an edge of the other.
        return min(min(_point_polygon_distance(p, b) for p in a), min(_point_polygon_distance(p, a) for p in b))
    return 0.0


def _footprint_distance(a: SceneObject, b: SceneObject) -> float:
    """Distance between the footprints of two upright prisms (cuboid or cylinder) [m]."""
    if isinstance(a.shape, Cylinder) and isinstance(b.shape, Cylinder):
        return max(0.0, float(np.linalg.norm(a.pose.position[:2] - b.pose.position[:2])) - a.shape.radius - b.shape.radius)
    if isinstance(a.shape, Cylinder):
        a, b = b, a
    if isinstance(b.shape, Cylinder):
        return max(0.0, _point_polygon_distance(b.pose.position[:2], _rectangle(a)) - b.shape.radius)
    return _polygon_distance(_rectangle(a), _rectangle(b))


def _z_interval(obj: SceneObject) -> tuple[float, float]:
    bounds = obj.shape.local_bounds()[:, 2] + obj.pose.position[2]
    return float(bounds[0]), float(bounds[1])


def _point_prism_distance(point: np.ndarray, prism: SceneObject) -> float:
    low, high = _z_interval(prism)
    dz = max(low - point[2], 0.0, point[2] - high)
    if isinstance(prism.shape, Cylinder):
        dxy = max(0.0, float(np.linalg.norm(point[:2] - prism.pose.position[:2])) - prism.shape.radius)
    else:
        dxy = _point_polygon_distance(point[:2], _rectangle(prism))
    return math.hypot(dxy, dz)


def is_upright(obj: SceneObject) -> bool:
    """Whether the object is turned only about z (so the exact formulas apply)."""
    return bool(abs(obj.pose.rotation[2, 2] - 1.0) < 1e-9)


def separation(a: SceneObject, b: SceneObject) -> float:
    """Distance between the surfaces of two upright primitives [m]; 0 when they touch or overlap."""
    for obj in (a, b):
        if not isinstance(obj.shape, (Cuboid, Cylinder, Sphere)) or not is_upright(obj):
            raise ValueError(f"separation needs upright cuboids, cylinders or spheres, got {obj.shape.kind}")
    if isinstance(a.shape, Sphere) and isinstance(b.shape, Sphere):
        gap = float(np.linalg.norm(a.pose.position - b.pose.position)) - a.shape.radius - b.shape.radius
        return max(0.0, gap)
    if isinstance(a.shape, Sphere):
        a, b = b, a
    if isinstance(b.shape, Sphere):
        return max(0.0, _point_prism_distance(b.pose.position, a) - b.shape.radius)
    (a_low, a_high), (b_low, b_high) = _z_interval(a), _z_interval(b)
    dz = max(a_low - b_high, 0.0, b_low - a_high)
    return math.hypot(_footprint_distance(a, b), dz)
