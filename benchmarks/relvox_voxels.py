"""relvox benchmark: pair voxelization throughput (CPU path, batched torch path) and sensor seconds per scene.

    python benchmarks/relvox_voxels.py [--grid 100] [--pairs 200] [--batch 256 1024] [--cpu-batch 16] [--scenes 5]

Prints one table. The CPU path is timed on one core (torch limited to one thread; numpy's elementwise
kernels are single-threaded). CUDA rows appear when torch sees a GPU; the sensor's CUDA row when warp does.
Rows of the batched path split a batch's time into its host half (numpy: poses, windows, buckets, packed
per-axis arrays) and its device half (torch: evaluation, scatter, the occupancy check), each timed
between device synchronisations.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

import numpy as np

from relvox import Grid, Pose, SceneObject, pair_grid, sample_primitive, sample_tabletop


def random_pairs(rng: np.random.Generator, count: int) -> list[tuple[SceneObject, SceneObject]]:
    """Pairs as relsim samples them: anchor at the origin, referrant within 0.5 m, upright, yaw +-pi/6."""
    pairs = []
    for _ in range(count):
        anchor = SceneObject(sample_primitive(rng))
        direction = rng.normal(size=3)
        position = direction / np.linalg.norm(direction) * rng.uniform(0.05, 0.3)
        referrant = SceneObject(sample_primitive(rng), Pose.from_xyz_yaw(position, rng.uniform(-math.pi / 6, math.pi / 6)))
        pairs.append((anchor, referrant))
    return pairs


def time_it(function, repeat: int, synchronize=lambda: None) -> float:
    """Median seconds of ``repeat`` calls after one warm-up, each between two ``synchronize()`` calls."""
    function()
    times = []
    for _ in range(repeat):
        synchronize()
        start = time.perf_counter()
        function()
        synchronize()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", type=int, default=100, help="voxels per axis of the pair grid (default 100)")
    parser.add_argument("--pairs", type=int, default=200, help="pairs for the CPU path (default 200)")
    parser.add_argument(
        "--batch",
        type=int,
        nargs="+",
        default=[256, 1024],
        help="pairs per batch for the batched path on CUDA (default 256 1024)",
    )
    parser.add_argument("--cpu-batch", type=int, default=16, help="pairs per batch for the batched path on the CPU (default 16)")
    parser.add_argument("--scenes", type=int, default=5, help="6-object scenes through the sensor (default 5)")
    args = parser.parse_args()

    import torch

    from relvox.sensor import Sensor, SensorConfig, workspace_grid

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    layout = Grid.centered(args.grid, 0.01)
    rows: list[tuple[str, str, str, str]] = []

    pairs = random_pairs(rng, args.pairs)
    start = time.perf_counter()
    for anchor, referrant in pairs:
        pair_grid(anchor, referrant, grid=layout)
    seconds = (time.perf_counter() - start) / len(pairs)
    rows.append(
        (
            "pair_grid, numpy CPU path",
            "cpu (1 thread)",
            f"{args.grid}^3, 1 pair",
            f"{1 / seconds:,.0f} pairs/s ({seconds * 1e3:.2f} ms/pair)",
        )
    )

    runs = [("cpu", args.cpu_batch)] + ([("cuda:0", b) for b in args.batch] if torch.cuda.is_available() else [])
    for device, batch in runs:
        rows += batched_rows(layout, random_pairs(rng, batch), device)

    try:
        import trimesh  # noqa: F401
        import warp  # noqa: F401
    except ImportError as missing:
        rows.append(("sensor", "-", "-", f"skipped: {missing.name} is not installed"))
        print_table(rows, torch.__version__)
        return
    if args.scenes == 0:
        print_table(rows, torch.__version__)
        return
    grid = workspace_grid()
    scenes = [sample_tabletop(np.random.default_rng(100 + i), 6) for i in range(args.scenes)]
    for device in ("cpu", "cuda:0"):
        if device != "cpu":
            import warp as wp  # initialised quietly by the CPU run above

            if wp.get_cuda_device_count() == 0:
                continue
        sensor = Sensor(SensorConfig(device=device))
        sensor.observe(scenes[0], grid)  # warm-up: kernel load, first BVH
        totals = {"render": 0.0, "noise": 0.0, "fuse": 0.0}
        for i, scene in enumerate(scenes):
            observation = sensor.observe(scene, grid, seed=i)
            for key, value in observation.seconds.items():
                totals[key] += value
        per_scene = {k: v / len(scenes) for k, v in totals.items()}
        camera = sensor.config.cameras[0]
        rows.append(
            (
                f"sensor (render on {device}, fuse numpy)",
                "cpu" if device == "cpu" else "cpu + gpu",
                f"6 objects, 5 cams {camera.width}x{camera.height}, {grid.shape}",
                f"{sum(per_scene.values()):.2f} s/scene ("
                + ", ".join(f"{stage} {value:.2f}" for stage, value in per_scene.items())
                + ")",
            )
        )

    print_table(rows, torch.__version__)


def batched_rows(layout: Grid, chunk: list[tuple[SceneObject, SceneObject]], device: str) -> list[tuple[str, str, str, str]]:
    """One row per coordinate dtype: pairs/s of ``pair_grids_batch``, its host and device time per batch,
    and how many voxels of the first 8 pairs differ from the CPU path (float64 must give none)."""
    import torch

    from relvox.batch import _plan_pairs, _run, _zeros, pair_grids_batch

    cuda = device != "cpu"
    synchronize = torch.cuda.synchronize if cuda else lambda: None
    repeat = 10 if cuda else 3
    options = {"outside": "clip", "samples": 1, "fill_threshold": 0.5}
    name = torch.cuda.get_device_name(0) if cuda else "cpu (1 thread)"
    size = 3 * len(chunk) * layout.num_voxels  # output voxels
    rows = []
    for dtype in (torch.float64, torch.float32):
        seconds = time_it(
            lambda dtype=dtype: pair_grids_batch(chunk, grid=layout, device=device, dtype=dtype), repeat, synchronize
        )
        # The two halves of pair_grids_batch: the host builds a plan (numpy), the device runs it (torch) into
        # a zeroed output (whose memset pair_grids_batch queues before planning, so that the two overlap).
        host = time_it(lambda: _plan_pairs(chunk, layout, device=device, **options), repeat, synchronize)
        plan = _plan_pairs(chunk, layout, device=device, **options)
        on_device = time_it(lambda plan=plan, dtype=dtype: _run(plan, _zeros(size, device), dtype=dtype), repeat, synchronize)
        checked = pair_grids_batch(chunk, grid=layout, device=device, dtype=dtype)[:8].cpu().numpy()
        wrong = sum(int((grid != pair_grid(*pair, grid=layout)).sum()) for grid, pair in zip(checked, chunk, strict=False))
        rows.append(
            (
                f"pair_grids_batch, torch {str(dtype).split('.')[-1]}",
                name,
                f"{layout.shape[0]}^3, batch {len(chunk)}",
                f"{len(chunk) / seconds:,.0f} pairs/s; per batch host {host * 1e3:.1f} ms + device {on_device * 1e3:.1f} ms; "
                f"{wrong} voxels differ from the CPU path in {len(checked)} pairs",
            )
        )
    return rows


def print_table(rows: list[tuple[str, str, str, str]], torch_version: str) -> None:
    print(f"\nrelvox benchmark on {platform.node()} ({platform.machine()}, {os.cpu_count()} cores), torch {torch_version}")
    header = ("what", "device", "size", "throughput")
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(header)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))


if __name__ == "__main__":
    main()
