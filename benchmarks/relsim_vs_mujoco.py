"""relsim benchmark: actions per second of `relsim record` against a MuJoCo loop over the same scenes.

    python benchmarks/relsim_vs_mujoco.py [--scenes 1024] [--worlds 512] [--workers 2] [--mujoco-scenes 200]
    python benchmarks/relsim_vs_mujoco.py --device cuda:0 --worlds 4096 16384 --scenes 32768

relsim runs the whole recording pipeline (sampling, simulation, encoding, crash-safe MCAP writing) with
``--workers`` processes on the CPU (warp's CPU kernels use one thread each). On CUDA it runs two ways on
the same scenes: the pipeline (one process steps a model built once and rewritten per batch while
``--workers`` - 1 host processes sample and encode) and the plain path it replaced (one process does
everything and builds a model per batch). Each row is followed by its time per phase.
MuJoCo (C, through its Python bindings) simulates the same kind of scenes with the same virtual robot,
time step and episode, one scene after another per process: on one core, and in a pool of
``--workers`` processes, the fair peer of relsim's CPU row (the same number of cores) and of its CUDA
row (all the host's cores, the default). The ratio column compares each relsim row with the MuJoCo pool
on that many cores. MuJoCo's rate per action does not depend on how many scenes it runs, so it may run
a subset. Warp kernels are compiled (or loaded from the kernel cache) and the pool's processes started
before timing. Prints one table.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import itertools
import multiprocessing
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig, sample_scene
from relsim.mujoco_reference import simulate_reference
from relsim.physics import PairSimulator
from relsim.record import record


def _mujoco_scenes(indices: range, physics: PhysicsConfig) -> int:
    """Simulate the scenes ``indices`` (seed 1) in MuJoCo, one after another; the number of actions."""
    actions = ActionConfig()
    for index in indices:
        simulate_reference(sample_scene(index, seed=1, scene=SceneConfig(), actions=actions), physics)
    return len(indices) * actions.per_scene


def _mujoco_rate(scenes: int, workers: int, physics: PhysicsConfig) -> float:
    """Actions per second of ``workers`` MuJoCo processes sharing ``scenes`` scenes (timed after start-up)."""
    if workers == 1:
        start = time.perf_counter()
        count = _mujoco_scenes(range(scenes), physics)
        return count / (time.perf_counter() - start)
    bounds = np.linspace(0, scenes, workers + 1).astype(int)
    chunks = [range(int(a), int(b)) for a, b in itertools.pairwise(bounds)]
    context = multiprocessing.get_context("spawn")  # warp is initialised in this process: no fork
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
        list(pool.map(_mujoco_scenes, [range(i, i + 1) for i in range(workers)], [physics] * workers))  # start-up
        start = time.perf_counter()
        count = sum(pool.map(_mujoco_scenes, chunks, [physics] * workers))
        return count / (time.perf_counter() - start)


def _one_batch_profile(worlds: int, physics: PhysicsConfig, device: str) -> list[tuple[str, ...]]:
    """Where one action's time goes in one batch: the solver's stepping alone (the captured steps of every
    sample period, replayed back to back and synchronised once) against a whole action as relsim runs it
    (drive targets, reset, the contact gathering on the device, the one read-back per action)."""
    from relsim.engine import warp_and_newton
    from relsim.pair_world import PairWorld, scene_arrays

    wp, _ = warp_and_newton()
    scenes = [sample_scene(i, seed=2, scene=SceneConfig(), actions=ActionConfig()) for i in range(worlds)]
    world = PairWorld(scenes, physics, device=device, use_graph=True, reuse=True)
    world.run_action(0)  # warm
    wp.synchronize_device(device)
    start = time.perf_counter()
    for _ in range(physics.samples):
        world.engine.advance()
    wp.synchronize_device(device)
    stepping = time.perf_counter() - start
    start = time.perf_counter()
    world.run_action(1)
    action = time.perf_counter() - start
    start = time.perf_counter()
    arrays = scene_arrays(scenes, physics)  # in a recording, the host workers' share
    prepare = time.perf_counter() - start
    start = time.perf_counter()
    world.load(arrays)
    load = time.perf_counter() - start
    rate = worlds * physics.steps / stepping
    alone = f"  one action of {worlds} worlds: stepping alone {stepping * 1e3:.0f} ms"
    whole = (
        f"  the whole action {action * 1e3:.0f} ms; rewriting the model for a batch {load * 1e3:.0f} ms "
        f"(its SceneArrays, made on a host worker: {prepare * 1e3:.0f} ms)"
    )
    return [
        (alone, device, "", f"{worlds / stepping:,.0f}", "", f"{rate / 1e6:.2f}M"),
        (whole, device, "", f"{worlds / action:,.0f}", "", ""),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--scenes", type=int, default=1024, help="scenes recorded by relsim per world setting")
    parser.add_argument("--worlds", type=int, nargs="+", default=[512], help="worlds per batch (several: one row each)")
    parser.add_argument("--workers", type=int, default=os.cpu_count(), help="CPU worker processes (relsim and MuJoCo)")
    parser.add_argument(
        "--mujoco-scenes", type=int, default=200, help="scenes for each MuJoCo row, at least one per worker (0: skip)"
    )
    parser.add_argument("--dt", type=float, default=0.004)
    parser.add_argument(
        "--paths",
        nargs="+",
        choices=("pipeline", "plain"),
        default=["pipeline", "plain"],
        help="CUDA recordings to run (see below)",
    )
    parser.add_argument("--placements", action="store_true", help="also measure the contact fraction of each placement mode")
    args = parser.parse_args()

    physics = PhysicsConfig(dt=args.dt)
    actions = ActionConfig()
    rows = []
    # Warm-up: compile or load the kernels, and measure the world-step rate of one batch alone.
    warm = [sample_scene(i, seed=0, scene=SceneConfig(), actions=actions) for i in range(4)]
    PairSimulator(physics, device=args.device).simulate(warm)

    mujoco_rate = None
    try:
        import mujoco  # noqa: F401
    except ImportError:
        rows.append(("MuJoCo loop", "-", "-", "skipped: mujoco is not installed", "-", "-"))
        args.mujoco_scenes = 0
    if args.mujoco_scenes:
        one_core = _mujoco_rate(args.mujoco_scenes, 1, physics)
        size = f"{args.mujoco_scenes} scenes"
        rows.append(("MuJoCo C, one scene after another", "cpu, 1 core", size, f"{one_core:,.0f}", "-", "-"))
        mujoco_rate = one_core
        if args.workers > 1:
            mujoco_rate = _mujoco_rate(max(args.mujoco_scenes, args.workers), args.workers, physics)
            rows.append(
                (
                    "MuJoCo C, process pool (the peer)",
                    f"cpu, {args.workers} processes",
                    f"{max(args.mujoco_scenes, args.workers)} scenes",
                    f"{mujoco_rate:,.0f}",
                    "1.00",
                    "-",
                )
            )

    # On CUDA each world setting runs as many recordings as --paths names, on the same scenes: "pipeline"
    # (one process steps a reused model; workers sample and encode) and "plain" (before: one process
    # does everything and builds a model per batch).
    paths = {"pipeline": dict(pipeline=True, reuse_models=True), "plain": dict(pipeline=False, reuse_models=False, workers=1)}
    for worlds in args.worlds:
        config = RecordConfig(scenes=args.scenes, seed=1, worlds=worlds, actions=actions, physics=physics)
        for name in args.paths if args.device != "cpu" else ["cpu"]:
            options = {"workers": args.workers} if name == "cpu" else {"workers": max(1, args.workers - 1), **paths[name]}
            with tempfile.TemporaryDirectory() as folder:
                result = record(Path(folder) / "bench.mcap", config, device=args.device, **options)
            rate = result.actions / result.seconds
            where = f"cpu, {min(args.workers, len(config.batches()))} processes" if args.device == "cpu" else args.device
            if name == "pipeline":
                where += f" + {options['workers']} host processes"
            ratio = f"{rate / mujoco_rate:.2f}" if mujoco_rate else "-"
            world_steps = result.actions * physics.steps / result.seconds
            label = f"relsim record, {worlds} worlds/batch" + ("" if name == "cpu" else f", {name}")
            rows.append((label, where, f"{args.scenes} scenes", f"{rate:,.0f}", ratio, f"{world_steps / 1e6:.2f}M"))
            phases = ", ".join(f"{k} {v:.1f}" for k, v in result.phases.items())
            # 100,000 scenes at this run's rate, and for the pipeline (one reused model) with its build paid once.
            paper = 100_000 * actions.per_scene / rate
            built = result.phases["build"] + (result.seconds - result.phases["build"]) * 100_000 / args.scenes
            once = f" ({built / 60:.1f} with one build)" if name == "pipeline" else ""
            rows.append(
                (
                    f"  wall {result.seconds:.1f} s; by phase (s, summed over processes): {phases}",
                    "",
                    "",
                    "",
                    "",
                    f"100k scenes: {paper / 60:.1f} min{once}",
                )
            )
        rows.append((f"  contact in {100 * result.contact_fraction:.1f} % of actions", "", "", "", "", ""))
        if args.device != "cpu":
            rows.extend(_one_batch_profile(worlds, physics, args.device))

    if args.placements:
        for placement in ("uniform", "near", "mixed"):
            scenes = [sample_scene(i, seed=3, scene=SceneConfig(placement=placement), actions=actions) for i in range(128)]
            effects = PairSimulator(physics, device=args.device).simulate(scenes)
            fraction = np.mean([e.contact for scene_effects in effects for e in scene_effects])
            rows.append(
                (f"contact fraction, placement={placement}", args.device, "128 scenes", f"{100 * fraction:.1f} %", "", "")
            )

    print(
        f"\nrelsim benchmark on {platform.node()} ({platform.machine()}, {os.cpu_count()} cores); dt {physics.dt} s, "
        f"{physics.steps} steps per action, {actions.per_scene} actions per scene"
    )
    header = ("what", "where", "size", "actions/s", f"vs MuJoCo on {args.workers} cores", "world-steps/s")
    widths = [max(len(h), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    for row in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths, strict=True)))


if __name__ == "__main__":
    main()
