"""relsim (Newton's Steel solver) against MuJoCo Warp (Newton's SolverMuJoCo) on the same Newton model.

    python benchmarks/relsim_vs_mujoco_warp.py --device cuda:0 --worlds 1024 4096 [--actions 4] [--json rows.json]
    python benchmarks/relsim_vs_mujoco_warp.py --device cpu --worlds 4 --actions 2

Both engines simulate the same scenes (``relsim.sample_scene``, seed ``--seed``), time step, episode and
virtual-robot drive on the same device, and the table gives actions/s and world-steps/s of each (over
stepping and read-back; builds excluded, kernels compiled by a warm-up batch first) and their ratio:

* relsim: ``PairSimulator(physics, device=...).run(scenes)`` as it runs by default (primitive scenes go
  into its reusable layout, see ``relsim.pair_world``), reading back every sample's poses and contacts;
  ``last_seconds`` gives its build, step and read shares.
* MuJoCo Warp: relsim's model of a batch in its built layout (``relsim.pair_world.PairWorld``: the anchor
  a static shape, the referrant a body on a D6 joint with drives, its weight carried through
  ``control.joint_f``), made with relsim's own helpers and stepped by ``newton.solvers.SolverMuJoCo``
  with MuJoCo's own collision detection, one MuJoCo world per scene. Before every step relsim's
  ``drive_targets`` kernel writes the minimum-jerk targets; every action starts from the model's initial
  joint coordinates; the referrant poses are copied on the device once per sample period and read back
  once per action, as relsim does (contacts are not read). A sample period's steps are captured once
  as a warp graph and replayed (on the CPU too); should a capture fail, the script says so.

Only one shape kind (``--scenes-kind``, default cuboid) is sampled: MuJoCo Warp needs every world to
have the same structure (``separate_worlds`` compiles one template world and replicates it: geom
sizes may differ per world, geom types may not), while relsim's scenes mix cuboids, cylinders and
spheres from world to world.

One change to the model on the MuJoCo side: Newton infers the drive mode POSITION from the gains, which
SolverMuJoCo maps to ``kp (q* - q) - kd qd``, ignoring ``joint_target_qd`` (the referrant then lags
relsim's by up to 5 cm mid-motion); the drives are set to POSITION_VELOCITY, ``kp (q* - q) + kd (qd* -
qd)``, the law Steel applies. A printed check compares the final referrant displacement of both engines
on free-space and contact actions (contact differs: MuJoCo's contacts are soft). Warp compiles kernels
on first use (minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

import relsim
from relsim.config import PhysicsConfig
from relsim.engine import check_device, kernels, warp_and_newton
from relsim.pair_world import build_model
from relsim.physics import PairSimulator


def sample_scenes(count: int, *, kind: str, actions: int, seed: int) -> list[relsim.PairScene]:
    """``count`` scenes of one shape kind, each cut to its first ``actions`` actions."""
    config = relsim.SceneConfig(kinds=(kind,))
    scenes = [relsim.sample_scene(i, seed=seed, scene=config, actions=relsim.ActionConfig()) for i in range(count)]
    return [dataclasses.replace(s, actions=s.actions[:actions]) for s in scenes]


class MujocoWarpWorld:
    """relsim's batch model stepped by SolverMuJoCo (MuJoCo Warp), driven as ``PairWorld._drive`` does."""

    def __init__(self, scenes: list[relsim.PairScene], physics: PhysicsConfig, device: str, use_graph: bool = True):
        wp, newton = warp_and_newton()
        self.wp, self.newton, self.scenes, self.physics, self.device = wp, newton, scenes, physics, device
        model = self.model = build_model(scenes, physics, device=device, reuse=False)[0]
        # Track joint_target_qd as Steel does (see the module docstring).
        model.joint_target_mode.fill_(int(newton.JointTargetMode.POSITION_VELOCITY))
        # MuJoCo's own contacts, one MuJoCo world per scene; integrator, solver and cone are Newton's
        # defaults (implicitfast, Newton, pyramidal), the integrator that relsim's MuJoCo reference uses.
        self.solver = newton.solvers.SolverMuJoCo(model, separate_worlds=True, use_mujoco_contacts=True)
        self.states, self.control = [model.state(), model.state()], model.control()
        self.dof_start = wp.array(model.joint_qd_start.numpy()[: len(scenes)].astype(np.int32), dtype=int, device=device)
        joint_f = np.zeros(model.joint_dof_count, dtype=np.float32)
        joint_f[self.dof_start.numpy() + 2] = physics.referrant_mass * physics.gravity  # the robot carries the weight
        self.control.joint_f.assign(joint_f)
        self.displacement = wp.zeros(len(scenes), dtype=wp.vec3, device=device)
        self.step_counter = wp.zeros(1, dtype=int, device=device)
        self.sampled = wp.empty(physics.samples * model.body_count, dtype=wp.transform, device=device)
        self.graph = None
        self.reset()
        self._steps()  # compiles and loads every kernel (MuJoCo Warp makes some lazily) before a capture
        if use_graph:
            self.reset()
            try:
                with wp.ScopedCapture(device=device) as capture:
                    self._steps()
                self.graph = capture.graph
            except Exception as error:  # stepped without a graph then, and the table says so
                print(f"MuJoCo Warp: no warp graph of a sample period ({type(error).__name__}: {error})")

    def _steps(self) -> None:
        """One sample period: drive targets, step, count; ends with the newest state in ``states[0]``."""
        wp, physics = self.wp, self.physics
        drive_targets, advance = kernels().drive_targets, kernels().advance
        for k in range(physics.sample_steps):
            current, following = self.states[k % 2], self.states[(k + 1) % 2]
            wp.launch(
                drive_targets,
                dim=len(self.scenes),
                inputs=[self.step_counter, 0, physics.move_steps, physics.move_time, self.displacement, *[self.dof_start] * 2],
                outputs=[self.control.joint_target_q, self.control.joint_target_qd],
                device=self.device,
            )
            self.solver.step(current, following, self.control, None, physics.dt)
            wp.launch(advance, dim=1, inputs=[self.step_counter], device=self.device)
        if physics.sample_steps % 2:
            for name in ("joint_q", "joint_qd", "body_q", "body_qd"):
                wp.copy(getattr(self.states[0], name), getattr(self.states[1], name))

    def reset(self) -> None:
        """Every world at the model's initial joint coordinates, at rest, MuJoCo's buffers cleared."""
        state = self.states[0]
        self.wp.copy(state.joint_q, self.model.joint_q)
        state.joint_qd.zero_()
        self.newton.eval_fk(self.model, state.joint_q, state.joint_qd, state)
        self.solver.reset(state)
        self.step_counter.zero_()

    def run_action(self, action: int) -> np.ndarray:
        """(samples, worlds, 7) referrant poses of action ``action`` in every world (body i is world i's)."""
        displacement = np.zeros((len(self.scenes), 3), dtype=np.float32)
        for index, scene in enumerate(self.scenes):
            if action < len(scene.actions):
                displacement[index] = scene.anchor.pose.rotation @ scene.actions[action].displacement
        self.displacement.assign(displacement)
        self.reset()
        bodies = self.model.body_count
        for sample in range(self.physics.samples):
            self.wp.capture_launch(self.graph) if self.graph is not None else self._steps()
            self.wp.copy(self.sampled, self.states[0].body_q, dest_offset=sample * bodies)
        return self.sampled.numpy().copy().reshape(self.physics.samples, bodies, 7)


def time_relsim(scenes, physics, device) -> dict:
    simulator = PairSimulator(physics, device=device)
    start = time.perf_counter()
    simulator.run(scenes)
    return {"total": time.perf_counter() - start, **simulator.last_seconds}


def time_mujoco_warp(scenes, physics, device) -> dict:
    start = time.perf_counter()
    world = MujocoWarpWorld(scenes, physics, device)
    built = time.perf_counter()
    for action in range(max(len(s.actions) for s in scenes)):
        world.run_action(action)
    end = time.perf_counter()
    return {"total": end - start, "build": built - start, "step": end - built, "graph": world.graph is not None}


def check(physics: PhysicsConfig, device: str, args) -> None:
    """Final referrant displacement of MuJoCo Warp against relsim's, on free-space and contact actions."""
    scenes = sample_scenes(args.check_worlds, kind=args.scenes_kind, actions=args.check_actions, seed=args.seed)
    effects = PairSimulator(physics, device=device).simulate(scenes)
    world = MujocoWarpWorld(scenes, physics, device)
    start = np.array([s.referrant.pose.position for s in scenes])
    errors = {False: [], True: []}
    for action in range(len(scenes[0].actions)):
        moved = world.run_action(action)[-1, :, :3] - start
        for w, scene_effects in enumerate(effects):
            effect = scene_effects[action]
            errors[effect.contact].append(np.linalg.norm(moved[w] - effect.delta_position_world))
    print(f"check: final referrant displacement, MuJoCo Warp - relsim ({len(scenes)} scenes, {len(scenes[0].actions)} actions)")
    for contact, label in ((False, "free space"), (True, "contact (relsim)")):
        e = np.array(errors[contact]) * 1e3
        stats = f": median {np.median(e):7.2f} mm, max {e.max():7.2f} mm" if len(e) else ""
        print(f"  {label:17s} {len(e):4d} actions{stats}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", help='"cpu" or "cuda:N"')
    parser.add_argument("--worlds", type=int, nargs="+", default=[256], help="worlds per batch (one row pair each)")
    parser.add_argument("--scenes-kind", default="cuboid", choices=("cuboid", "cylinder", "sphere"))
    parser.add_argument("--actions", type=int, default=36, help="actions of each scene to run (at most 36)")
    parser.add_argument("--dt", type=float, default=0.004)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--check-worlds", type=int, default=8, help="scenes of the correctness check (0: skip it)")
    parser.add_argument("--check-actions", type=int, default=6, help="actions per scene of the check")
    parser.add_argument("--json", help="also write the rows to this file")
    args = parser.parse_args()
    if args.actions < 1 or min(args.worlds) < 1:
        parser.error("--actions and --worlds must be positive")
    check_device(args.device)
    physics = PhysicsConfig(dt=args.dt)
    _, newton = warp_and_newton()
    try:
        newton.solvers.SolverMuJoCo.import_mujoco()
    except ImportError as error:
        raise SystemExit(f"MuJoCo Warp is not installed ({error}): pip install mujoco-warp") from None

    # Warm-up: compile (or load from warp's kernel cache) both engines' kernels on a small batch.
    warm = sample_scenes(2, kind=args.scenes_kind, actions=1, seed=args.seed)
    time_relsim(warm, physics, args.device)
    time_mujoco_warp(warm, physics, args.device)
    if args.check_worlds:
        check(physics, args.device, args)

    rows = []
    for worlds in args.worlds:
        scenes = sample_scenes(worlds, kind=args.scenes_kind, actions=args.actions, seed=args.seed)
        actions = sum(len(s.actions) for s in scenes)
        results = {"relsim (Steel)": time_relsim(scenes, physics, args.device)}
        results["MuJoCo Warp"] = time_mujoco_warp(scenes, physics, args.device)
        for engine, seconds in results.items():
            rows.append(
                {
                    "engine": engine,
                    "device": args.device,
                    "worlds": worlds,
                    "actions": actions,
                    "actions_per_s": actions / seconds["step"],
                    "world_steps_per_s": actions * physics.steps / seconds["step"],
                    "seconds": seconds,
                }
            )
        rows[-2]["relsim_over_mujoco_warp"] = rows[-2]["actions_per_s"] / rows[-1]["actions_per_s"]

    print(
        f"\ndevice {args.device}, {args.scenes_kind} scenes, dt {physics.dt} s, {physics.steps} steps per action, "
        f"sampled every {physics.sample_steps} steps; rates over stepping + read-back (build excluded)"
    )
    columns = ("worlds", 7), ("actions", 8), ("build s", 8), ("step s", 8), ("read s", 7), ("actions/s", 10)
    columns += (("world-steps/s", 14),)
    header = f"{'engine':15s} " + " ".join(f"{name:>{width}s}" for name, width in columns) + " relsim/MJW"
    print(header + "\n" + "-" * len(header))
    for row in rows:
        s = row["seconds"]
        read = f"{s['read']:7.2f}" if "read" in s else f"{'-':>7s}"
        ratio = f"{row['relsim_over_mujoco_warp']:10.2f}" if "relsim_over_mujoco_warp" in row else ""
        print(
            f"{row['engine']:15s} {row['worlds']:7d} {row['actions']:8d} {s['build']:8.2f} {s['step']:8.2f} {read} "
            f"{row['actions_per_s']:10.1f} {row['world_steps_per_s']:14.3g} {ratio}"
        )
    print("MuJoCo Warp steps replayed as a warp graph: " + ", ".join(str(r["seconds"]["graph"]) for r in rows[1::2]))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(rows, handle, indent=2)


if __name__ == "__main__":
    main()
