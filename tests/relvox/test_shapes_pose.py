"""Poses and shapes: validation, exact inside queries, meshes, specs."""

import math

import numpy as np
import pytest
import trimesh

from relvox import Cuboid, Cylinder, Knife, MeshShape, Pose, SceneObject, Sphere, sample_primitive, shape_from_spec
from relvox.pose import quaternion_from_rotation, rotation_from_euler, rotation_from_quaternion, yaw_of


def test_pose_rejects_nan_and_non_rotations():
    with pytest.raises(ValueError, match="pose.position"):
        Pose(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="pose.rotation must be orthonormal"):
        Pose(np.zeros(3), np.diag([1.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="reflection"):
        Pose(np.zeros(3), np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match=r"pose.position must have shape \(3,\)"):
        Pose(np.zeros(2))


def test_pose_compose_inverse_and_yaw():
    rng = np.random.default_rng(1)
    for _ in range(20):
        pose = Pose.from_euler(rng.normal(size=3), roll=rng.uniform(-1, 1), pitch=rng.uniform(-1, 1), yaw=rng.uniform(-3, 3))
        identity = pose.compose(pose.inverse())
        np.testing.assert_allclose(identity.position, 0.0, atol=1e-12)
        np.testing.assert_allclose(identity.rotation, np.eye(3), atol=1e-12)
        points = rng.normal(size=(5, 3))
        np.testing.assert_allclose(pose.inverse().transform_points(pose.transform_points(points)), points, atol=1e-12)
    for yaw in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert yaw_of(rotation_from_euler(0.0, 0.0, yaw)) == pytest.approx(yaw)
    # A tilted body keeps its heading; a body whose x axis points up falls back on its y axis.
    assert Pose.from_euler((0, 0, 0), pitch=0.4, yaw=0.7).yaw == pytest.approx(0.7)
    assert yaw_of(rotation_from_euler(0.0, -math.pi / 2, 0.3)) == pytest.approx(0.3)


def test_quaternion_matches_euler():
    angle = 0.8
    quaternion = [0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)]
    np.testing.assert_allclose(rotation_from_quaternion(quaternion), rotation_from_euler(0, 0, angle), atol=1e-12)
    with pytest.raises(ValueError, match="quaternion must not be zero"):
        rotation_from_quaternion([0, 0, 0, 0])
    rng = np.random.default_rng(5)
    for _ in range(10):  # matrix -> quaternion -> matrix over random rotations
        rotation = Pose.from_euler(
            (0, 0, 0), roll=rng.uniform(-3, 3), pitch=rng.uniform(-1.5, 1.5), yaw=rng.uniform(-3, 3)
        ).rotation
        pose = Pose.from_quaternion((1, 2, 3), quaternion_from_rotation(rotation))
        np.testing.assert_allclose(pose.rotation, rotation, atol=1e-12)
        assert pose.position.tolist() == [1, 2, 3]


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: Cuboid((0.1, -0.1, 0.1)), r"cuboid.size\[y\]"),
        (lambda: Cuboid((0.1, 0.0, 0.1)), r"cuboid.size\[y\]"),
        (lambda: Cuboid((0.1, np.nan, 0.1)), "cuboid.size"),
        (lambda: Cylinder(radius=0.0, height=0.1), "cylinder.radius"),
        (lambda: Cylinder(radius=0.05, height=-1.0), "cylinder.height"),
        (lambda: Sphere(radius=float("inf")), "sphere.radius"),
        (lambda: Knife(blade_size=(0.1, 0.0, 0.03)), r"knife.blade_size\[y\]"),
    ],
)
def test_bad_sizes_name_the_field(build, field):
    with pytest.raises(ValueError, match=field):
        build()


def test_primitive_inside_queries_are_exact():
    box = Cuboid((0.2, 0.1, 0.05))
    assert box.contains(np.array([[0.0999, 0.0499, 0.0249], [0.1001, 0.0, 0.0], [0.0, 0.0, -0.0251]])).tolist() == [
        True,
        False,
        False,
    ]
    cylinder = Cylinder(radius=0.05, height=0.1)
    points = np.array([[0.035, 0.035, 0.0], [0.036, 0.036, 0.0], [0.0, 0.0, 0.0499], [0.0, 0.0, 0.0501]])
    assert cylinder.contains(points).tolist() == [True, False, True, False]
    sphere = Sphere(radius=0.05)
    assert sphere.contains(np.array([[0.0288, 0.0288, 0.0288], [0.029, 0.029, 0.029]])).tolist() == [True, False]


@pytest.mark.parametrize("shape", [Cuboid((0.1, 0.06, 0.14)), Cylinder(radius=0.05, height=0.12), Sphere(radius=0.07), Knife()])
def test_meshes_are_closed_and_match_the_analytic_volume(shape):
    mesh = shape.mesh()
    assert mesh.is_watertight or isinstance(shape, Knife)  # the knife is two closed boxes side by side
    # Tessellation shrinks curved solids a little: 64-gon cylinders by 0.16 %, level-3 icospheres by 1 %.
    assert mesh.volume == pytest.approx(shape.volume(), rel=0.011)
    np.testing.assert_allclose(mesh.bounds, shape.local_bounds(), atol=1e-9)


def test_mesh_shape_winding_number_agrees_with_the_analytic_box():
    rng = np.random.default_rng(2)
    box = Cuboid((0.1, 0.08, 0.06))
    mesh_shape = MeshShape.from_trimesh(box.mesh())
    points = rng.uniform(-0.07, 0.07, (4000, 3))
    # Points within 1 um of a face may go either way; every other point must agree.
    margin = np.min(np.abs(np.abs(points) - 0.5 * np.array(box.size)), axis=1) > 1e-6
    assert np.array_equal(mesh_shape.contains(points)[margin], box.contains(points)[margin])
    assert mesh_shape.volume() == pytest.approx(box.volume())


def test_mesh_shape_refuses_inside_out_and_malformed_meshes():
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="positive volume"):
        MeshShape(mesh.vertices, mesh.faces[:, ::-1])
    with pytest.raises(ValueError, match="mesh.faces index vertices"):
        MeshShape(mesh.vertices, mesh.faces + 100)
    with pytest.raises(ValueError, match="mesh.vertices"):
        MeshShape(np.zeros((3, 3)), mesh.faces)


def test_knife_has_a_cutting_edge_on_the_blade():
    knife = Knife(blade_size=(0.12, 0.003, 0.03), handle_size=(0.1, 0.02, 0.025))
    edge = knife.cutting_edge()
    assert edge[:, 2].tolist() == [-0.015, -0.015]
    assert edge[1, 0] - edge[0, 0] == pytest.approx(0.12)
    # Just above the edge is blade, just below is air; the handle is at -x.
    middle, up = edge.mean(axis=0), np.array([0.0, 0.0, 0.001])
    assert knife.contains(middle + up) and not knife.contains(middle - up)
    assert knife.contains(np.array([-0.05, 0.009, 0.0])) and not knife.contains(np.array([0.05, 0.009, 0.0]))
    assert knife.volume() == pytest.approx(0.12 * 0.003 * 0.03 + 0.1 * 0.02 * 0.025)


def test_a_posed_knife_is_the_union_of_its_posed_boxes():
    knife = Knife(blade_size=(0.12, 0.003, 0.03), handle_size=(0.1, 0.02, 0.025))
    pose = Pose.from_euler((0.1, -0.2, 0.3), roll=0.4, pitch=-0.7, yaw=2.0)
    lower, upper = knife.local_bounds()
    points = pose.transform_points(np.random.default_rng(3).uniform(lower - 0.005, upper + 0.005, size=(20_000, 3)))
    inside_knife = knife.contains(pose.inverse().transform_points(points))
    inside_boxes = np.zeros(len(points), dtype=bool)
    for box, box_pose in knife.posed_boxes(pose):
        inside_boxes |= box.contains(box_pose.inverse().transform_points(points))
    assert 1_000 < inside_knife.sum() < 19_000
    np.testing.assert_array_equal(inside_boxes, inside_knife)


def test_shape_and_object_specs_round_trip():
    rng = np.random.default_rng(3)
    shapes = [sample_primitive(rng) for _ in range(6)] + [Knife(), MeshShape.from_trimesh(trimesh.creation.icosphere(1, 0.05))]
    for shape in shapes:
        rebuilt = shape_from_spec(shape.to_spec())
        assert type(rebuilt) is type(shape)
        assert rebuilt.to_spec() == shape.to_spec()
    obj = SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((0.1, 0.2, 0.3), 0.4), label="food", name="apple")
    rebuilt = SceneObject.from_spec(obj.to_spec())
    assert rebuilt.label == "food" and rebuilt.name == "apple"
    np.testing.assert_array_equal(rebuilt.pose.rotation, obj.pose.rotation)
    with pytest.raises(ValueError, match="unknown shape kind 'cone'; known kinds: cuboid, cylinder, knife, mesh, sphere"):
        shape_from_spec({"kind": "cone"})
    with pytest.raises(ValueError, match="bad fields for shape kind 'sphere'"):
        shape_from_spec({"kind": "sphere", "diameter": 1})
    with pytest.raises(ValueError, match="lacks the field 'position'"):
        SceneObject.from_spec({"shape": {"kind": "sphere", "radius": 0.1}})


def test_sample_primitive_follows_the_paper_size_range():
    rng = np.random.default_rng(4)
    shapes = [sample_primitive(rng) for _ in range(300)]
    assert {s.kind for s in shapes} == {"cuboid", "cylinder", "sphere"}
    for shape in shapes:
        extent = np.diff(shape.local_bounds(), axis=0)[0]
        assert np.all(extent >= 0.04 - 1e-12) and np.all(extent <= 0.20 + 1e-12)
    with pytest.raises(ValueError, match="kinds must be a non-empty subset"):
        sample_primitive(rng, kinds=("torus",))
