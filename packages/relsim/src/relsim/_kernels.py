"""Warp kernels of the physics loop (a module of their own: warp reads real annotations, so no
``from __future__ import annotations`` here). Imported only once warp is initialised."""

import warp as wp


@wp.kernel
def drive_targets(
    step: wp.array(dtype=int),
    move_steps: int,
    move_time: float,
    displacement: wp.array(dtype=wp.vec3),
    dof_start: wp.array(dtype=int),
    target_q: wp.array(dtype=float),
    target_qd: wp.array(dtype=float),
):
    """Minimum-jerk linear targets (position and velocity) of every world's drive at step ``step[0] + 1``."""
    world = wp.tid()
    tau = wp.min(float(step[0] + 1) / float(move_steps), 1.0)
    s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    ds = 0.0
    if tau < 1.0:
        ds = 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / move_time
    d = displacement[world]
    start = dof_start[world]
    for axis in range(3):
        target_q[start + axis] = d[axis] * s
        target_qd[start + axis] = d[axis] * ds


@wp.kernel
def advance(step: wp.array(dtype=int)):
    """Count one step (inside the captured graph, so replays keep time)."""
    step[0] = step[0] + 1
