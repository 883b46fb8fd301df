"""Warp kernels of the physics loop (a module of their own: warp reads real annotations, so no
``from __future__ import annotations`` here). Imported only once warp is initialised."""

import warp as wp


@wp.kernel
def drive_targets(
    step: wp.array(dtype=int),
    start_step: int,
    move_steps: int,
    move_time: float,
    displacement: wp.array(dtype=wp.vec3),
    coord_start: wp.array(dtype=int),
    dof_start: wp.array(dtype=int),
    target_q: wp.array(dtype=float),
    target_qd: wp.array(dtype=float),
):
    """Minimum-jerk linear targets (position and velocity) of every drive at step ``step[0] + 1``: at rest
    until ``start_step``, then to ``displacement`` over ``move_steps`` steps (``move_time`` seconds). The
    drives' first linear coordinate and degree of freedom are ``coord_start`` and ``dof_start`` (they differ
    where the model also holds free joints, of 7 coordinates and 6 degrees of freedom)."""
    world = wp.tid()
    tau = wp.clamp(float(step[0] + 1 - start_step) / float(move_steps), 0.0, 1.0)
    s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    ds = 0.0
    if tau > 0.0 and tau < 1.0:
        ds = 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / move_time
    d = displacement[world]
    for axis in range(3):
        target_q[coord_start[world] + axis] = d[axis] * s
        target_qd[dof_start[world] + axis] = d[axis] * ds


@wp.kernel
def advance(step: wp.array(dtype=int)):
    """Count one step (inside the captured graph, so replays keep time)."""
    step[0] = step[0] + 1
