"""Signed distance between objects [m]: the gap between two objects, minus their overlap where they overlap.

For convex bodies the signed distance is the largest gap between their projections over all directions
(positive: the distance; negative: minus the penetration depth). It is found from the shapes' support
functions: a coarse search over directions and the separating axes of flat faces and edges, refined by
a local ascent (box pairs exact; the tests' sphere and cylinder cases within 1 um). A knife is the union of
its boxes; mesh shapes are not handled. Derivation: docs/design/separation.md.
"""

from __future__ import annotations

import math

import numpy as np

from relvox.scene import SceneObject
from relvox.shapes import Cuboid, Cylinder, Knife, Sphere

#: Directions of the coarse search (a Fibonacci sphere) before the local refinement.
SEARCH_DIRECTIONS = 4096


def _fibonacci_directions(count: int) -> np.ndarray:
    index = np.arange(count) + 0.5
    z = 1.0 - 2.0 * index / count
    radius = np.sqrt(1.0 - z * z)
    angle = math.pi * (1.0 + math.sqrt(5.0)) * index
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=1)


_SEARCH = _fibonacci_directions(SEARCH_DIRECTIONS)


class _ConvexPart:
    """A convex primitive in the world frame, answering support queries."""

    def __init__(self, shape: Cuboid | Cylinder | Sphere, centre: np.ndarray, rotation: np.ndarray) -> None:
        self.shape, self.centre, self.rotation = shape, centre, rotation

    def support(self, directions: np.ndarray) -> np.ndarray:
        """(K,) largest ``p . n`` over the part's points for (K, 3) unit directions [m]."""
        reach = directions @ self.centre
        local = directions @ self.rotation  # (K, 3): the directions in the body frame
        if isinstance(self.shape, Cuboid):
            return reach + np.abs(local) @ (0.5 * np.asarray(self.shape.size, dtype=float))
        if isinstance(self.shape, Cylinder):
            along = np.abs(local[:, 2])
            across = np.sqrt(np.maximum(0.0, 1.0 - along * along))
            return reach + 0.5 * self.shape.height * along + self.shape.radius * across
        return reach + self.shape.radius

    def axes(self) -> np.ndarray:
        """(A, 3) the part's own directions in the world frame: a box's face normals, a cylinder's axis, none
        for a sphere."""
        if isinstance(self.shape, Cuboid):
            return self.rotation.T
        if isinstance(self.shape, Cylinder):
            return self.rotation.T[2:]
        return np.empty((0, 3))


def _convex_parts(obj: SceneObject) -> list[_ConvexPart] | None:
    """The convex primitives whose union is ``obj``, or None for a mesh shape (not checked)."""
    if isinstance(obj.shape, Knife):
        return [_ConvexPart(box, pose.position, pose.rotation) for box, pose in obj.shape.posed_boxes(obj.pose)]
    if isinstance(obj.shape, (Cuboid, Cylinder, Sphere)):
        return [_ConvexPart(obj.shape, np.asarray(obj.pose.position, dtype=float), np.asarray(obj.pose.rotation, dtype=float))]
    return None


def _gaps(first: _ConvexPart, second: _ConvexPart, directions: np.ndarray) -> np.ndarray:
    # The gap along n between the projections: min over the second of q.n minus max over the first of p.n.
    return -second.support(-directions) - first.support(directions)


def _refine(first: _ConvexPart, second: _ConvexPart, direction: np.ndarray, gap: float) -> float:
    """Local ascent of the gap on the sphere around ``direction``, with a shrinking step [rad]."""
    step = 2.0 * math.sqrt(4.0 * math.pi / SEARCH_DIRECTIONS)
    while step > 1e-6:
        a = np.cross(direction, [1.0, 0.0, 0.0] if abs(direction[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(direction, a)
        turns = np.linspace(0.0, 2.0 * math.pi, 12, endpoint=False)
        candidates = math.cos(step) * direction + math.sin(step) * (np.cos(turns)[:, None] * a + np.sin(turns)[:, None] * b)
        gaps = _gaps(first, second, candidates)
        best = int(np.argmax(gaps))
        if gaps[best] > gap:
            direction, gap = candidates[best], float(gaps[best])
        else:
            step *= 0.5
    return gap


def _natural_axes(first: _ConvexPart, second: _ConvexPart) -> np.ndarray:
    """Face normals of boxes, axes of cylinders, their cross products and the centres' difference: where
    flat faces and edges meet, the best direction is one of these (the separating-axis theorem)."""
    mine, theirs = first.axes(), second.axes()
    candidates = [*mine, *theirs, *(np.cross(a, b) for a in mine for b in theirs), second.centre - first.centre]
    axes = np.array([axis for axis in candidates if np.linalg.norm(axis) > 1e-9]).reshape(-1, 3)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return np.concatenate([axes, -axes])


def _part_distance(first: _ConvexPart, second: _ConvexPart) -> float:
    """Signed distance between two convex parts [m] (negative: their penetration depth)."""
    directions = np.concatenate([_SEARCH, _natural_axes(first, second)])
    gaps = _gaps(first, second, directions)
    best = int(np.argmax(gaps))
    return _refine(first, second, directions[best], float(gaps[best]))


def signed_distance(first: SceneObject, second: SceneObject) -> float | None:
    """Signed distance between two objects [m]: their distance, or minus the deepest overlap of their
    convex parts; None where either is a mesh shape."""
    parts_first, parts_second = _convex_parts(first), _convex_parts(second)
    if parts_first is None or parts_second is None:
        return None
    return min(_part_distance(a, b) for a in parts_first for b in parts_second)


def height_above_table(obj: SceneObject) -> float:
    """The height of the object's lowest point above the table plane z = 0 [m]."""
    parts = _convex_parts(obj)
    if parts is None:
        return float(obj.world_mesh().vertices[:, 2].min())
    down = np.array([[0.0, 0.0, -1.0]])
    return float(min(-part.support(down)[0] for part in parts))
