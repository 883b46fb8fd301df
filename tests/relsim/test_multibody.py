"""Multi-body scenes: rest and falls against statics, a pushed block off an edge, agreement with MuJoCo."""

import numpy as np
import pytest

from relsim.config import MultiBodyPhysics
from relsim.engine import add_free_body, add_shape, new_builder, shape_config, transform
from relsim.inertia import mass_properties
from relsim.mujoco_reference import simulate_multibody_reference
from relsim.multibody import DrivenTool, MultiBodyScene, MultiBodySimulator, RigidBody
from relvox import Cuboid, Cylinder, Knife, MeshShape, Pose, SceneObject, Sphere

PHYSICS = MultiBodyPhysics()


def box(size, position, yaw=0.0):
    return SceneObject(Cuboid(size), Pose.from_xyz_yaw(position, yaw))


def stack(offset, index=0, height=0.04):
    """Two 10 cm blocks, the upper shifted by ``offset`` along x (it tips beyond 5 cm, half its length)."""
    lower = box((0.1, 0.05, height), (0.0, 0.0, height / 2))
    upper = box((0.1, 0.05, height), (offset, 0.0, 1.5 * height))
    return MultiBodyScene(index, (RigidBody.of(lower), RigidBody.of(upper)))


@pytest.fixture(scope="module")
def simulator():
    return MultiBodySimulator(PHYSICS)


def test_objects_at_rest_stay_within_a_tenth_of_a_millimetre_for_two_seconds(simulator):
    resting = [
        box((0.08, 0.06, 0.05), (0.1, -0.2, 0.025), 0.4),
        SceneObject(Cylinder(0.03, 0.09), Pose.from_xyz_yaw((-0.2, 0.1, 0.045))),
        SceneObject(Sphere(0.04), Pose.from_xyz_yaw((0.0, 0.25, 0.04))),
    ]
    # An L-shaped body of two parts: its centre of mass lies over the footprint, so it rests too.
    foot = box((0.12, 0.04, 0.03), (0.2, 0.2, 0.015))
    post = box((0.04, 0.04, 0.06), (0.16, 0.2, 0.06))
    scene = MultiBodyScene(0, (*(RigidBody.of(o) for o in resting), RigidBody((foot, post))))
    result = simulator.simulate([scene, stack(0.0, 1)], duration=2.0)
    assert result[0].times[-1] == pytest.approx(2.0) and result[0].poses.shape == (20, 4, 7)
    assert result[0].largest_displacement().max() < 1e-4
    assert result[1].largest_displacement().max() < 1e-4


def test_an_offset_block_stays_while_its_centre_of_mass_is_over_the_support_and_falls_beyond(simulator):
    offsets = (0.0, 0.02, 0.04, 0.046, 0.054, 0.07)  # the edge of support is at 0.05
    results = simulator.simulate([stack(o, i) for i, o in enumerate(offsets)], duration=2.0)
    moved = [float(r.largest_displacement()[1]) for r in results]
    assert all(m < 0.001 for m in moved[:4]), moved
    assert all(m > 0.01 for m in moved[4:]), moved  # tipped over the edge (centimetres, not microns)
    assert results[5].final[1, 2] < 0.07  # the fallen block lies lower than it stood (centre at 0.06)


def test_a_block_pushed_off_a_platform_edge_falls_to_the_table(simulator):
    platform = box((0.2, 0.2, 0.1), (0.0, 0.0, 0.05))
    block = box((0.05, 0.05, 0.05), (0.05, 0.0, 0.125))
    tool = DrivenTool((box((0.02, 0.1, 0.03), (0.0, 0.0, 0.12)),), np.array([0.2, 0.0, 0.0]))
    free = DrivenTool((box((0.02, 0.1, 0.03), (0.0, 0.5, 0.12)),), np.array([0.2, 0.0, 0.0]))
    scenes = [
        MultiBodyScene(0, (RigidBody.of(block),), fixed=(platform,), tool=tool),
        MultiBodyScene(1, (RigidBody.of(block),), fixed=(platform,)),  # no tool: the block stays
        MultiBodyScene(2, (), tool=free),  # the tool alone reaches its target
    ]
    results = simulator.simulate(scenes, duration=2.5, delay=0.5, move_time=1.0)
    pushed, alone, empty = results
    assert pushed.largest_displacement(until=0.5)[0] < 1e-4  # nothing moves before the skill starts
    assert pushed.final[0, 0] > 0.1 and pushed.final[0, 2] == pytest.approx(0.025, abs=0.003)  # on the table
    assert alone.largest_displacement()[0] < 1e-4
    np.testing.assert_allclose(empty.tool[-1, :3], [0.2, 0.5, 0.12], atol=0.001)
    assert np.linalg.norm(pushed.tool[4, :3] - [0.0, 0.0, 0.12]) < 1e-4  # still at rest at t = 0.5 s


def test_a_scene_gives_the_same_result_alone_and_in_a_batch(simulator):
    alone = simulator.simulate([stack(0.03)], duration=1.0)[0]
    batch = simulator.simulate([stack(0.06, 0), stack(0.03, 1), stack(0.0, 2)], duration=1.0)[1]
    assert np.array_equal(alone.poses, batch.poses)


def test_steps_replayed_from_graphs_and_shared_kernels_give_the_plain_loops_bits(simulator):
    # The engine replays each step from one of two warp graphs, and every model's collision pipeline
    # reuses Newton's narrow-phase kernels (relsim.engine): neither may change a bit. Odd steps a period
    # (25 here) end on the second state, which the engine copies back.
    from newton._src.geometry import narrow_phase

    platform = box((0.2, 0.2, 0.1), (0.0, 0.0, 0.05))
    pushed = MultiBodyScene(
        0,
        (RigidBody.of(box((0.05, 0.05, 0.05), (0.05, 0.0, 0.125))),),
        fixed=(platform,),
        tool=DrivenTool((box((0.02, 0.1, 0.03), (0.0, 0.0, 0.12)),), np.array([0.2, 0.0, 0.0])),
    )
    scenes = [pushed, stack(0.06, 1)]
    assert PHYSICS.sample_steps % 2 == 1
    replayed = simulator.simulate(scenes, duration=1.5, delay=0.2, move_time=1.0)
    plain = MultiBodySimulator(PHYSICS, use_graph=False).simulate(scenes, duration=1.5, delay=0.2, move_time=1.0)
    for a, b in zip(replayed, plain, strict=True):
        assert np.array_equal(a.poses, b.poses) and (a.tool is None or np.array_equal(a.tool, b.tool))
    assert replayed[0].final[0, 0] > 0.1  # the push happened
    assert narrow_phase.create_narrow_phase_primitive_kernel.made  # kept for the next model


def test_stacks_agree_with_an_independent_mujoco_model(simulator):
    """Stand or fall alike, and where they stand, within a millimetre."""
    rng = np.random.default_rng(3)
    scenes = []
    for index in range(8):
        offset = rng.uniform(0.0, 0.075)
        lower = box((0.1, 0.05, 0.04), (0.0, 0.0, 0.02), rng.uniform(-0.3, 0.3))
        upper = box((rng.uniform(0.06, 0.12), 0.05, 0.03), (offset, rng.uniform(-0.01, 0.01), 0.055), rng.uniform(-0.2, 0.2))
        scenes.append(MultiBodyScene(index, (RigidBody.of(lower), RigidBody.of(upper))))
    ours = simulator.simulate(scenes, duration=2.0)
    verdicts = []
    for scene, result in zip(scenes, ours, strict=True):
        reference = simulate_multibody_reference(scene, PHYSICS, duration=2.0)
        start = np.array([b.pose.position for b in scene.bodies])
        theirs = np.linalg.norm(reference - start, axis=1).max()
        mine = result.largest_displacement().max()
        verdicts.append((mine > 0.005, theirs > 0.005))
        if theirs < 0.001 and mine < 0.001:
            np.testing.assert_allclose(result.final[:, :3], reference, atol=0.001)
    assert all(a == b for a, b in verdicts), verdicts
    assert any(a for a, _ in verdicts) and not all(a for a, _ in verdicts)  # both outcomes occur


def test_bad_durations_and_bodies_are_refused(simulator):
    with pytest.raises(ValueError, match="duration"):
        simulator.simulate([stack(0.0)], duration=0.15)
    with pytest.raises(ValueError, match="at least one part"):
        RigidBody(())
    with pytest.raises(ValueError, match="multibody.sample_period"):
        MultiBodyPhysics(sample_period=0.05)


def test_body_mass_properties_match_the_builders_own_integration_of_the_shapes():
    """A turned body of a box, a cylinder, a sphere and a knife: what the simulator hands the builder
    equals what Newton's builder integrates from the shapes at a density."""
    density = 700.0
    frame = Pose.from_euler((0.1, -0.2, 0.3), roll=0.3, pitch=-0.5, yaw=1.1)
    parts = [
        (Cuboid((0.1, 0.05, 0.03)), Pose.identity()),
        (Cylinder(0.02, 0.08), Pose.from_euler((0.07, 0.0, 0.04), roll=1.2)),
        (Sphere(0.03), Pose.from_xyz_yaw((-0.06, 0.05, 0.0))),
        (Knife(), Pose.from_euler((0.0, -0.08, 0.02), pitch=0.4, yaw=-0.7)),
    ]
    builder = new_builder(gravity=9.81)
    index = builder.add_body(xform=transform(frame))
    cfg = shape_config(friction=0.5, contact_gap=0.001, density=density)
    for shape, pose in parts:
        add_shape(builder, index, shape, pose, cfg)
    mass, com, inertia = mass_properties(parts, density)
    np.testing.assert_allclose(mass, builder.body_mass[index], rtol=1e-6)
    np.testing.assert_allclose(com, np.array(builder.body_com[index]), atol=1e-7)
    np.testing.assert_allclose(inertia, np.array(builder.body_inertia[index]).reshape(3, 3), rtol=1e-4, atol=1e-10)
    assert np.linalg.eigvalsh(inertia).min() > 0
    box_mesh = Cuboid((0.02, 0.02, 0.02)).mesh()
    with_mesh = [parts[0], (MeshShape(box_mesh.vertices, box_mesh.faces), Pose.identity())]
    assert mass_properties(with_mesh, density) is None  # the builder integrates meshes


def test_a_free_body_is_the_model_newtons_add_body_makes():
    """Two turned bodies, one given its mass properties and one left to its shapes' density, in two
    worlds: every joint, body and articulation array of the finalized model equals add_body's."""
    poses = [Pose.from_euler((0.1, -0.2, 0.3), roll=0.3, pitch=-0.5, yaw=1.1), Pose.from_xyz_yaw((0.0, 0.4, 0.1), 2.0)]
    inertia = np.diag([1e-3, 2e-3, 3e-3])
    cfg = shape_config(friction=0.5, contact_gap=0.001, density=500.0)

    def build(add):
        builder = new_builder(gravity=9.81)
        for k, pose in enumerate(poses):
            builder.begin_world()
            given = dict(mass=0.7, com=(0.01, 0.0, -0.02), inertia=inertia) if k == 0 else {}
            index = add(builder, xform=transform(pose), label=f"block_{k}", **given)
            add_shape(builder, index, Cuboid((0.1, 0.05, 0.03)), None, cfg)
            builder.end_world()
        return builder.finalize(device="cpu")

    ours = build(add_free_body)
    theirs = build(lambda builder, **options: builder.add_body(**options))
    names = (
        *("joint_" + n for n in ("type", "parent", "child", "q", "qd", "q_start", "qd_start", "axis", "dof_dim")),
        *("joint_" + n for n in ("X_p", "X_c", "limit_lower", "limit_upper", "limit_ke", "limit_kd", "target_ke")),
        *("joint_" + n for n in ("target_kd", "target_mode", "armature", "effort_limit", "velocity_limit")),
        *("joint_" + n for n in ("friction", "enabled", "world", "articulation")),
        *("body_" + n for n in ("q", "mass", "com", "inertia", "inv_mass", "world")),
        "articulation_start",
        "articulation_world",
        "shape_collision_filter_pairs",
    )
    for name in names:
        mine, reference = getattr(ours, name), getattr(theirs, name)
        if hasattr(reference, "numpy"):
            np.testing.assert_array_equal(mine.numpy(), reference.numpy(), err_msg=name)
        else:
            assert mine == reference, name
    assert ours.joint_label == theirs.joint_label and ours.articulation_label == theirs.articulation_label
