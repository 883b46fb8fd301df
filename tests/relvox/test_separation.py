"""Signed distances between objects against analytic cases and an independent reference (box SAT, sampled surfaces)."""

import itertools
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from relvox import Cuboid, Cylinder, Knife, Pose, SceneObject, Sphere, height_above_table, signed_distance


def placed(shape, position, rotation=None):
    rotation = np.eye(3) if rotation is None else rotation
    return SceneObject(shape, Pose(np.asarray(position, dtype=float), rotation))


def turn(axis, angle):
    x, y, z = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    c, s, t = math.cos(angle), math.sin(angle), 1 - math.cos(angle)
    return np.array(
        [[t * x * x + c, t * x * y - s * z, t * x * z + s * y], [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
         [t * x * z - s * y, t * y * z + s * x, t * z * z + c]]
    )  # fmt: skip


def box_sat(first, second):
    """The largest projection gap of two boxes over the separating-axis theorem's 15 axes: minus the penetration
    depth where they overlap (exact), a lower bound of their distance where they do not."""
    corners = np.array(list(itertools.product((-0.5, 0.5), repeat=3)))
    points = [o.pose.position + (corners * o.shape.size) @ o.pose.rotation.T for o in (first, second)]
    faces = [o.pose.rotation.T for o in (first, second)]
    axes = [*faces[0], *faces[1]] + [np.cross(a, b) for a in faces[0] for b in faces[1]]
    gaps = []
    for axis in axes:
        if np.linalg.norm(axis) < 1e-9:
            continue
        axis = axis / np.linalg.norm(axis)
        a, b = points[0] @ axis, points[1] @ axis
        gaps.append(max(b.min() - a.max(), a.min() - b.max()))
    return max(gaps)


def test_analytic_cases():
    cube = Cuboid((0.1, 0.1, 0.1))
    base = placed(cube, (0, 0, 0.05))
    assert signed_distance(base, placed(cube, (0, 0, 0.147))) == pytest.approx(-0.003, abs=1e-6)
    assert signed_distance(base, placed(cube, (0, 0, 0.177))) == pytest.approx(0.027, abs=1e-6)
    assert signed_distance(base, placed(cube, (0.13, 0.13, 0.05))) == pytest.approx(math.hypot(0.03, 0.03), abs=1e-6)
    edge_down = placed(cube, (0, 0, 0.1 + 0.05 * math.sqrt(2) + 0.002), turn((1, 0, 0), math.pi / 4))
    assert signed_distance(base, edge_down) == pytest.approx(0.002, abs=1e-6)
    assert height_above_table(edge_down) == pytest.approx(0.102, abs=1e-9)
    ball, small = placed(Sphere(0.05), (0, 0, 0.05)), placed(Sphere(0.03), (0.07, 0.02, 0.06))
    assert signed_distance(ball, small) == pytest.approx(np.linalg.norm([0.07, 0.02, 0.01]) - 0.08, abs=1e-6)
    lying = placed(Cylinder(0.03, 0.1), (0.0, 0.0, 0.13), turn((0, 1, 0), math.pi / 2))  # axis along x
    assert signed_distance(base, lying) == pytest.approx(-0.0, abs=1e-6)
    assert height_above_table(lying) == pytest.approx(0.1, abs=1e-9)
    standing = placed(Cylinder(0.03, 0.1), (0.2, 0.0, 0.05))
    assert signed_distance(base, standing) == pytest.approx(0.12, abs=1e-6)


def test_boxes_against_the_separating_axis_theorem():
    rng, overlaps = np.random.default_rng(0), 0
    for _ in range(40):
        boxes = [
            placed(
                Cuboid(tuple(rng.uniform(0.02, 0.12, 3))),
                rng.uniform(-0.06, 0.06, 3),
                turn(rng.normal(size=3), rng.uniform(0, math.pi)),
            )
            for _ in range(2)
        ]
        reference, distance = box_sat(*boxes), signed_distance(*boxes)
        overlaps += reference < 0
        if reference < 0:
            assert distance == pytest.approx(reference, abs=2e-6)
        else:
            assert distance >= reference - 1e-7
    assert 10 <= overlaps <= 30


def test_separated_shapes_against_sampled_surfaces():
    rng = np.random.default_rng(1)
    shapes = (Cuboid((0.06, 0.03, 0.02)), Cylinder(0.02, 0.07), Sphere(0.025), Knife())
    for first, second in itertools.product(shapes, repeat=2):
        a = placed(first, (0, 0, 0), turn(rng.normal(size=3), rng.uniform(0, math.pi)))
        b = placed(second, (0.25, 0.05, 0.02), turn(rng.normal(size=3), rng.uniform(0, math.pi)))
        points = [np.asarray(o.world_mesh().sample(5000, seed=0)) for o in (a, b)]
        sampled = cKDTree(points[0]).query(points[1])[0].min()
        distance = signed_distance(a, b)
        # Sampled surface points can only be further apart than the surfaces.
        assert distance <= sampled + 1e-6 and sampled - distance < 3e-3, (first, second, distance, sampled)


def test_a_knife_is_the_union_of_its_boxes():
    knife = placed(Knife(), (0, 0, 0.3))
    block = placed(Cuboid((0.05, 0.05, 0.05)), (0, 0, 0.025))
    parts = [SceneObject(box, Pose(knife.pose.position + offset, knife.pose.rotation)) for offset, box in Knife().boxes()]
    assert signed_distance(knife, block) == pytest.approx(min(signed_distance(p, block) for p in parts))
