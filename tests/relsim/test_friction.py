"""Where friction acts: tilts of a sliding referrant against hand statics and the MuJoCo reference.

A friction force f in a contact plane at lever arm a from the referrant centre turns it by a f / K
against the revolute drive (K = 10 N m/rad). The statics is determinate only where the contact cannot
carry a couple of its own: a line contact along the tilt axis, straight behind the centre. A flat face
carries the couple with its normal pressure, so a sliding plate should not tilt at all.
"""

import math

import numpy as np
import pytest

from relsim import Action, PairScene, PhysicsConfig
from relsim.mujoco_reference import simulate_reference
from relsim.physics import PairSimulator
from relvox import Cuboid, Pose, SceneObject

#: The rotational drive settles with time constant C / K = 0.3 s; a 1.5 s hold leaves 1e-2 of the lag.
SETTLED = PhysicsConfig(hold_time=1.5)
DEFAULT = PhysicsConfig()
CUBE = SceneObject(Cuboid((0.2, 0.2, 0.2)), name="anchor")  # the +x face at x = 0.1


def fixed(direction, magnitude):
    direction = np.asarray(direction, dtype=float)
    return Action("fixed", direction / np.linalg.norm(direction), magnitude)


def edge_on_scene():
    """A 1 cm thin cuboid turned about z so that the diagonal to one vertical edge lies along -x: that edge
    touches the face, a line along z at lever a = 30.4 mm straight behind the centre. Pushed into the face
    (-x) while moved along it (+-y), it is blocked in x and slides in y."""
    thickness, width = 0.01, 0.06
    corner = np.array([-thickness / 2, -width / 2])
    lever = float(np.linalg.norm(corner))
    yaw = math.pi - math.atan2(corner[1], corner[0])
    referrant = SceneObject(Cuboid((thickness, width, 0.08)), Pose.from_xyz_yaw((0.1 + lever + 0.003, 0.0, 0.0), yaw))
    actions = (fixed((-1, 1, 0), 0.1), fixed((-1, 1, 0), 0.2), fixed((-1, -1, 0), 0.15))
    return PairScene(0, CUBE, referrant, actions), lever


def edge_statics(scene, lever, effects, physics):
    """(tilt about z [rad], its bound at the Coulomb limit) from each action's own forces at rest.

    N = K_lin (dx - x*) is the blocked part of the command, f = K_lin (y* - dy) the friction that holds the
    rest of it. Friction -f y at r = -a (cos t, sin t) turns the cuboid by +a f cos t about z; the normal
    force N x at the same point adds a N sin t (the edge swings off the line through the centre), so
    K t = a f + a N t and t = a f / (K - a N). f <= mu N bounds it.
    """
    tilts, bounds = [], []
    for action, effect in zip(scene.actions, effects, strict=True):
        command = action.displacement
        normal = physics.linear_stiffness * (effect.delta_position[0] - command[0])
        friction = physics.linear_stiffness * (command[1] - effect.delta_position[1])
        stiffness = physics.angular_stiffness - lever * normal
        tilts.append(lever * friction / stiffness)
        bounds.append(lever * physics.friction * normal / stiffness)
    return np.array(tilts), np.array(bounds)


@pytest.fixture(scope="module")
def edge_on():
    scene, lever = edge_on_scene()
    return scene, lever, PairSimulator(SETTLED).simulate([scene])[0], simulate_reference(scene, SETTLED)


def test_an_edge_contact_tilts_as_the_statics_says(edge_on):
    """Measured: relsim 0.00954, 0.01996, -0.01469 rad against statics 0.00956, 0.02002, -0.01473 (0.3 %);
    the default 0.5 s hold reaches 95 % of it. Steel holds f = 0.91 mu N, so the tilts stay under the
    Coulomb bound (0.0105, 0.0220, 0.0162)."""
    scene, lever, effects, _ = edge_on
    tilt = np.array([e.delta_rotation[2] for e in effects])
    statics, bound = edge_statics(scene, lever, effects, SETTLED)
    np.testing.assert_allclose(tilt, statics, rtol=0.02)
    assert np.all(np.abs(tilt) <= np.abs(bound))
    assert np.all(np.sign(tilt) == [1, 1, -1])  # the sign follows the slide
    for effect in effects:
        assert np.all(np.abs(effect.delta_rotation[:2]) < 2e-4)  # no tilt about the other axes


def test_mujoco_tilts_the_edge_contact_as_its_own_statics_says(edge_on):
    """MuJoCo's soft friction creeps during the hold (it holds only 0.6 mu N after 1.5 s, Steel 0.91), so
    its tilt is smaller (0.00635, 0.01360, -0.00990 rad); with its own forces the same statics gives
    0.00614, 0.01312, -0.00956 (3.5 % less, the drive lagging the creep)."""
    scene, lever, _, reference = edge_on
    tilt = np.array([r.delta_rotation[2] for r in reference])
    statics, _ = edge_statics(scene, lever, reference, SETTLED)
    np.testing.assert_allclose(tilt, statics, rtol=0.05)


def turned_against_an_edge():
    """A 4 cm thin cuboid turned by 0.49 rad, pushed straight (-x) onto the vertical edge x = y = 0.1 of a
    box whose top (z = 0.07) cuts the contact line in half: the scene where Steel's friction patches tilt
    the referrant sideways."""
    anchor = SceneObject(Cuboid((0.2, 0.2, 0.14)), name="anchor")
    referrant = SceneObject(Cuboid((0.04, 0.2, 0.1)), Pose.from_xyz_yaw((0.15, 0.1, 0.07), 0.49))
    return PairScene(1, anchor, referrant, (fixed((-1, 0, 0), 0.2), fixed((-1, 0, 0), 0.25)))


def flat_on_a_face():
    """A 2 cm thin plate flat against the face, 3 mm away, pushed into it while moved along y or z."""
    plate = SceneObject(Cuboid((0.02, 0.06, 0.06)), Pose.from_xyz_yaw((0.113, 0.0, 0.0)))
    return PairScene(2, CUBE, plate, (fixed((-1, 1, 0), 0.2), fixed((-1, 0, 1), 0.15)))


@pytest.fixture(scope="module")
def contact_lines():
    scenes = [turned_against_an_edge(), flat_on_a_face()]
    return scenes, PairSimulator(DEFAULT).simulate(scenes)


def test_a_turned_cuboid_against_an_edge_gets_no_sideways_tilt(contact_lines):
    """The contact is a vertical line on the anchor's edge, z in [0.02, 0.07], and the y force it carries
    at rest is only K_lin dy (about 0.6 N): applied where the normal pressure is, the couple about x is
    at most 0.05 m x 0.6 N, 3 mrad. Measured (x, y) tilts: point friction (0, -0.0005) and (0, -0.0006),
    MuJoCo (0.0001, -0.0023) and (0.0001, -0.0025); friction patches (-0.0149, -0.0085) and (-0.0192,
    -0.0110), more than twice the 0.008 rad at which the triplet loss calls two orientations different."""
    scenes, effects = contact_lines
    reference = simulate_reference(scenes[0], DEFAULT)
    for effect, theirs in zip(effects[0], reference, strict=True):
        assert effect.contact
        sideways = effect.delta_rotation[:2]
        assert np.linalg.norm(sideways) < 0.004
        assert np.linalg.norm(sideways - theirs.delta_rotation[:2]) < 0.004


def test_a_plate_sliding_flat_on_a_face_does_not_tilt(contact_lines):
    """The face carries the friction couple (a 5 mm shift of the centre of pressure), so there is no tilt
    about the axis normal to the face and the slide (MuJoCo and friction patches: < 0.3 mrad). Point
    friction's known flaw is a spurious turn about the face normal (x), measured -0.0026 rad on the y
    slide and 0 on the z slide (patches and MuJoCo: < 0.1 mrad); it stays under the 0.004 rad at which
    the triplet loss calls two orientations similar."""
    _, effects = contact_lines
    along_y, along_z = effects[1]
    assert along_y.contact and along_z.contact
    assert abs(along_y.delta_rotation[2]) < 0.001 and abs(along_z.delta_rotation[1]) < 0.001
    assert abs(along_y.delta_position[1]) > 0.05 and abs(along_z.delta_position[2]) > 0.03  # they do slide
    for effect in (along_y, along_z):
        assert abs(effect.delta_rotation[0]) < 0.004
