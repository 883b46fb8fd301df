"""An independent reference: the same scenes and virtual robot in plain MuJoCo, one scene after another.

Used by the tests and the benchmark only (``mujoco`` is a test dependency). The referrant hangs on six joints
driven by position actuators with relsim's gains and the min-jerk target velocity, gravity compensated.
MuJoCo's contacts are soft (static friction creeps), so compare friction-driven tilts through each
simulator's own statics; docs/design/physics.md gives the numbers.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from relsim.config import MultiBodyPhysics, PhysicsConfig
from relsim.multibody import MultiBodyScene
from relsim.physics import minimum_jerk, rotation_vector
from relsim.scenes import PairScene
from relvox import Cuboid, Cylinder, Sphere


@dataclass(frozen=True)
class ReferenceEffect:
    """What MuJoCo says an action did (anchor frame): position change [m], rotation vector [rad], contact."""

    delta_position: np.ndarray
    delta_rotation: np.ndarray
    contact: bool


@functools.cache
def _mujoco() -> Any:
    try:
        import mujoco
    except ImportError:  # pragma: no cover - a test dependency
        raise ImportError("the MuJoCo reference needs mujoco: pip install mujoco") from None
    return mujoco


def _geom(shape: Any) -> str:
    if isinstance(shape, Cuboid):
        return 'type="box" size="{} {} {}"'.format(*(0.5 * s for s in shape.size))
    if isinstance(shape, Cylinder):
        return f'type="cylinder" size="{shape.radius} {0.5 * shape.height}"'
    if isinstance(shape, Sphere):
        return f'type="sphere" size="{shape.radius}"'
    raise ValueError(f"the MuJoCo reference simulates cuboids, cylinders and spheres, got {shape.kind!r}")


def _quat_wxyz(rotation: np.ndarray) -> str:
    mujoco = _mujoco()
    quaternion = np.zeros(4)
    mujoco.mju_mat2Quat(quaternion, np.ascontiguousarray(rotation, dtype=np.float64).ravel())
    return " ".join(repr(float(v)) for v in quaternion)


def scene_xml(scene: PairScene, physics: PhysicsConfig) -> str:
    """The MJCF model of one scene (anchor frame = world frame of the model)."""
    anchor, referrant = scene.anchor, scene.referrant
    friction = f'friction="{physics.friction} 0.005 0.0001"'
    slides = "".join(
        f'<joint name="{a}" type="slide" axis="{v}"/>' for a, v in zip("xyz", ("1 0 0", "0 1 0", "0 0 1"), strict=True)
    )
    hinges = "".join(
        f'<joint name="r{a}" type="hinge" axis="{v}"/>' for a, v in zip("xyz", ("1 0 0", "0 1 0", "0 0 1"), strict=True)
    )
    actuators = "".join(
        f'<position joint="{j}" kp="{physics.linear_stiffness}" kv="{physics.linear_damping}"/>' for j in "xyz"
    ) + "".join(f'<position joint="r{j}" kp="{physics.angular_stiffness}" kv="{physics.angular_damping}"/>' for j in "xyz")
    position = " ".join(repr(float(v)) for v in referrant.pose.position)
    anchor_position = " ".join(repr(float(v)) for v in anchor.pose.position)
    return f"""<mujoco>
  <option timestep="{physics.dt}" gravity="0 0 {-physics.gravity}" integrator="implicitfast"/>
  <worldbody>
    <geom {_geom(anchor.shape)} pos="{anchor_position}" quat="{_quat_wxyz(anchor.pose.rotation)}" {friction} margin="0"/>
    <body name="referrant" pos="{position}" gravcomp="1">
      {slides}{hinges}
      <geom {_geom(referrant.shape)} quat="{_quat_wxyz(referrant.pose.rotation)}" mass="{physics.referrant_mass}"
            {friction} margin="0"/>
    </body>
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>"""


def simulate_reference(scene: PairScene, physics: PhysicsConfig) -> list[ReferenceEffect]:
    """Every action of ``scene`` in MuJoCo, each from the same initial state."""
    mujoco = _mujoco()
    model = mujoco.MjModel.from_xml_string(scene_xml(scene, physics))
    data = mujoco.MjData(model)
    body = model.body("referrant").id
    to_anchor = scene.anchor.pose.rotation.T
    steps, move_steps = physics.steps, physics.move_steps
    tau = np.arange(1, steps + 1) / move_steps
    fraction, rate = minimum_jerk(tau)
    rate = np.where(tau < 1.0, rate, 0.0) / physics.move_time
    ratio = np.array([physics.linear_damping / physics.linear_stiffness] * 3)
    effects = []
    for action in scene.actions:
        mujoco.mj_resetData(model, data)
        mujoco.mj_forward(model, data)
        start_position = data.xpos[body].copy()
        start_rotation = data.xmat[body].reshape(3, 3).copy()
        displacement = scene.anchor.pose.rotation @ action.displacement
        contact = False
        for k in range(steps):
            data.ctrl[:3] = displacement * fraction[k] + ratio * displacement * rate[k]
            data.ctrl[3:] = 0.0
            mujoco.mj_step(model, data)
            if not contact and data.ncon and np.any(data.contact.dist[: data.ncon] <= physics.touch_tolerance):
                contact = True
        change = data.xmat[body].reshape(3, 3) @ start_rotation.T
        effects.append(
            ReferenceEffect(to_anchor @ (data.xpos[body] - start_position), to_anchor @ rotation_vector(change), contact)
        )
    return effects


def multibody_xml(scene: MultiBodyScene, physics: MultiBodyPhysics) -> str:
    """The MJCF model of a multi-body scene without a tool: free bodies of one part each, fixed shapes,
    the table plane; masses from the physics' density."""
    if scene.tool is not None:
        raise ValueError("the MuJoCo reference of multi-body scenes simulates no tool")
    friction = f'friction="{physics.friction} 0.005 0.0001"'
    bodies = []
    for number, body in enumerate(scene.bodies):
        if len(body.parts) != 1:
            raise ValueError("the MuJoCo reference simulates bodies of one part")
        part = body.parts[0]
        density = physics.density if body.density is None else body.density
        position = " ".join(repr(float(v)) for v in part.pose.position)
        bodies.append(
            f'<body name="b{number}" pos="{position}" quat="{_quat_wxyz(part.pose.rotation)}"><freejoint/>'
            f'<geom {_geom(part.shape)} density="{density}" {friction}/></body>'
        )
    fixed = "".join(
        f'<geom {_geom(o.shape)} pos="{" ".join(repr(float(v)) for v in o.pose.position)}" '
        f'quat="{_quat_wxyz(o.pose.rotation)}" {friction}/>'
        for o in scene.fixed
    )
    table = (
        "" if physics.table_height is None else f'<geom type="plane" size="0 0 1" pos="0 0 {physics.table_height}" {friction}/>'
    )
    return f"""<mujoco>
  <option timestep="{physics.dt}" gravity="0 0 {-physics.gravity}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <worldbody>{table}{fixed}{"".join(bodies)}</worldbody>
</mujoco>"""


def simulate_multibody_reference(scene: MultiBodyScene, physics: MultiBodyPhysics, *, duration: float) -> np.ndarray:
    """(B, 3) final body positions [m] of a tool-less multi-body scene after ``duration`` seconds in MuJoCo."""
    mujoco = _mujoco()
    model = mujoco.MjModel.from_xml_string(multibody_xml(scene, physics))
    data = mujoco.MjData(model)
    for _ in range(round(duration / physics.dt)):
        mujoco.mj_step(model, data)
    return np.array([data.xpos[model.body(f"b{number}").id] for number in range(len(scene.bodies))])
