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


@wp.kernel
def append_contacts(
    count: wp.array(dtype=wp.int32),
    cursor: wp.array(dtype=int),
    shape0: wp.array(dtype=wp.int32),
    point0: wp.array(dtype=wp.vec3),
    point1: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
    margin0: wp.array(dtype=float),
    margin1: wp.array(dtype=float),
    out_shape0: wp.array(dtype=wp.int32),
    out_point0: wp.array(dtype=wp.vec3),
    out_point1: wp.array(dtype=wp.vec3),
    out_normal: wp.array(dtype=wp.vec3),
    out_margin0: wp.array(dtype=float),
    out_margin1: wp.array(dtype=float),
):
    """Copy the ``count[0]`` contacts of this sample (at most the buffer's capacity) behind the
    ``cursor[0]`` contacts of the earlier samples of the action."""
    i = wp.tid()
    if i < wp.min(count[0], shape0.shape[0]):
        j = cursor[0] + i
        out_shape0[j] = shape0[i]
        out_point0[j] = point0[i]
        out_point1[j] = point1[i]
        out_normal[j] = normal[i]
        out_margin0[j] = margin0[i]
        out_margin1[j] = margin1[i]


@wp.kernel
def count_appended(
    count: wp.array(dtype=wp.int32), sample: int, capacity: int, cursor: wp.array(dtype=int), counts: wp.array(dtype=int)
):
    """After :func:`append_contacts`: note the sample's contact count and move the cursor behind them."""
    n = wp.min(int(count[0]), capacity)
    counts[sample] = n
    cursor[0] = cursor[0] + n
