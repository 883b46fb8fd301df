"""relembed benchmark: training samples per second, the share of time spent waiting for data, FLOPs.

    python benchmarks/relembed_train.py --device cuda:0 [--model resnet18 --grid 100 --batch-size 256]
    python benchmarks/relembed_train.py --device cpu --batch-size 4 --steps 3

A small relsim dataset is recorded first (on the same device); every step voxelizes its batch on the
training device (the data pipeline) and runs forward, backward and Adam (bf16 autocast and channels-last
on CUDA). FLOPs per sample count the convolutions and linear layers of the forward pass, times 3 for
training. Prints one table.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from relembed.data import load_scenes, make_batch
from relembed.models import conv_flops
from relembed.train import PRESETS, new_run, train_step
from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
from relsim.record import record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--model", default="resnet18")
    parser.add_argument("--grid", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--scenes", type=int, default=512, help="scenes of the recorded dataset")
    parser.add_argument("--peak-tflops", type=float, default=989.0, help="the card's dense bf16 rate (H100/H200 SXM: 989)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "pairs.mcap"
        config = RecordConfig(
            scenes=args.scenes,
            seed=0,
            worlds=args.scenes,
            scene=SceneConfig(placement="near"),
            actions=ActionConfig(),
            physics=PhysicsConfig(move_time=0.3, hold_time=0.2),
        )
        record(path, config, device=args.device if args.device != "cpu" else "cpu", workers=1)
        table = load_scenes([path])
    train_config = dataclasses.replace(PRESETS["paper"], model=args.model, grid=args.grid, batch_size=args.batch_size)
    run = new_run(train_config, fingerprint="benchmark")
    flops = 3 * conv_flops(run.encoder, min(args.grid, 100))
    run.encoder.to(args.device)
    run.head.to(args.device)
    cuda = args.device != "cpu"
    if cuda:
        run.encoder.to(memory_format=torch.channels_last_3d)
    rng = np.random.default_rng(0)
    wait = compute = 0.0
    for step in range(args.steps + 2):  # two warm-up steps
        rows = rng.choice(len(table), size=args.batch_size, replace=len(table) < args.batch_size)
        started = time.perf_counter()
        batch = make_batch(table, rows, train_config.voxel_grid, device=args.device, channels_last=cuda)
        if cuda:
            torch.cuda.synchronize()
        ready = time.perf_counter()
        train_step(run, batch, device=args.device)
        if cuda:
            torch.cuda.synchronize()
        if step >= 2:
            wait += ready - started
            compute += time.perf_counter() - ready
    samples = args.steps * args.batch_size
    rate = samples / (wait + compute)
    achieved = rate * flops / 1e12
    device_name = torch.cuda.get_device_name(0) if cuda else f"{platform.machine()} cpu ({torch.get_num_threads()} threads)"
    print(f"\nrelembed training benchmark on {device_name}, torch {torch.__version__}")
    rows_out = [
        (
            "model / grid / batch",
            f"{args.model} / {args.grid}^3 / {args.batch_size}" + (" / bf16, channels-last" if cuda else " / fp32"),
        ),
        ("training FLOPs per sample", f"{flops / 1e9:.1f} GFLOP (3 x forward)"),
        ("samples/s", f"{rate:,.1f}"),
        ("data wait (voxelizing on the device)", f"{100 * wait / (wait + compute):.1f} % of step time"),
        (
            "achieved",
            f"{achieved:.1f} TFLOP/s"
            + (f" = {100 * achieved / args.peak_tflops:.1f} % of {args.peak_tflops:.0f} bf16" if cuda else ""),
        ),
        ("one epoch of 100,000 scenes", f"{100_000 / rate / 60:.1f} min"),
    ]
    width = max(len(r[0]) for r in rows_out)
    for name, value in rows_out:
        print(f"{name.ljust(width)}  {value}")


if __name__ == "__main__":
    main()
