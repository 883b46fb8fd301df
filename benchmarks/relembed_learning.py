"""Does the relation encoder learn relations? Records pair data, trains an encoder, prints the held-out table.

    python benchmarks/relembed_learning.py --train-scenes 8000 --held-scenes 8000 --epochs 12
    python benchmarks/relembed_learning.py --train-data train.mcap --held-data held.mcap --preset paper --device cuda:0

The held-out scenes come from another relsim seed than the training scenes (no scene in both). The
default of 8,000 gives the "touching" band (surface gap within 5 mm) about 370 anchor scenes: with 2,000
(about 97) its orientation row moved by several points from one training run to the next. The table
(`relembed eval`'s) compares the trained encoder with the same architecture untrained (same seed), the
centre distance, the surface gap clipped at 0.2 m and the oracle (the effects themselves); the last
column is the trained encoder's margin over the best trivial column. Wall times of every stage are
printed, and the table is written as JSON with --json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import torch

from relembed.config import PRESETS
from relembed.data import load_scenes
from relembed.train import train
from relembed.validation import evaluation_report
from relsim import RecordConfig
from relsim.record import record


def _record(path: Path, scenes: int, seed: int, device: str) -> float:
    if path.exists():
        return 0.0
    start = time.perf_counter()
    worlds = 8192 if device != "cpu" else max(1, min(1024, -(-scenes // (os.cpu_count() or 1))))
    record(path, RecordConfig(scenes=scenes, seed=seed, worlds=worlds), device=device)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--folder", type=Path, default=Path("runs/learning"), help="datasets and the run go here")
    parser.add_argument("--train-data", type=Path, help="an existing training dataset (default: record one)")
    parser.add_argument("--held-data", type=Path, help="an existing held-out dataset (default: record one)")
    parser.add_argument("--train-scenes", type=int, default=8000)
    parser.add_argument("--held-scenes", type=int, default=8000)
    parser.add_argument("--preset", default="cpu-small", choices=sorted(PRESETS))
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--lr", type=float)
    parser.add_argument("--grid", type=int)
    parser.add_argument("--losses")
    parser.add_argument("--orientation-loss", choices=("l1", "l2"))
    parser.add_argument("--head-epochs", type=int, help="fit the head alone after training (relembed train --head-epochs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, help="write the table here as JSON")
    args = parser.parse_args()

    args.folder.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    train_data = args.train_data or args.folder / f"train-{args.train_scenes}.mcap"
    held_data = args.held_data or args.folder / f"held-{args.held_scenes}.mcap"
    seconds["record train"] = _record(train_data, args.train_scenes, 0, args.device) if args.train_data is None else 0.0
    seconds["record held-out"] = _record(held_data, args.held_scenes, 1, args.device) if args.held_data is None else 0.0
    overrides = {
        k: getattr(args, k)
        for k in ("epochs", "batch_size", "lr", "grid", "losses", "orientation_loss", "head_epochs")
        if getattr(args, k) is not None
    }
    config = dataclasses.replace(PRESETS[args.preset], seed=args.seed, validation_fraction=0.05, gradient_norms=True, **overrides)
    name = (
        f"{args.preset}-e{config.epochs}-b{config.batch_size}-lr{config.lr:g}-g{config.grid}-{config.losses}"
        f"-o{config.orientation_loss}-s{args.seed}" + (f"-h{config.head_epochs}" if config.head_epochs else "")
    )
    out = args.folder / name
    start = time.perf_counter()
    run = train([train_data], out, config, device=args.device, resume=(out / "checkpoint.pt").exists())
    seconds["train"] = time.perf_counter() - start
    start = time.perf_counter()
    table = load_scenes([held_data])
    report = evaluation_report(run, table, device=args.device)
    seconds["evaluate"] = time.perf_counter() - start
    device = torch.cuda.get_device_name(0) if args.device != "cpu" else f"{platform.machine()} CPU, {os.cpu_count()} cores"
    print(f"\nrelembed learning benchmark on {device}, torch {torch.__version__}, python {sys.version.split()[0]}")
    shape = f"{config.model} at {config.grid}^3, batch {config.batch_size}"
    print(f"train: {train_data} ({run.epoch} epochs, {run.step} steps, {shape})")
    print(f"held-out: {held_data} ({len(table):,} scenes, another seed)")
    print(report.render())
    print("wall time: " + ", ".join(f"{stage} {value:.0f} s" for stage, value in seconds.items()))
    history = run.history
    if history:
        epochs = [line for line in history if "head_epochs" not in line]
        keys = [k for k in epochs[0] if k.endswith("_prediction") or k.endswith("_triplet") or k.startswith("grad_")]
        print(
            "loss terms (first epoch -> last epoch): " + ", ".join(f"{k} {epochs[0][k]:.3g} -> {epochs[-1][k]:.3g}" for k in keys)
        )
        if "head_epochs" in history[-1]:
            head = {k: v for k, v in history[-1].items() if k.startswith("head_")}
            print("effect head fitted alone: " + ", ".join(f"{k} {v:.4g}" for k, v in head.items()))
    if args.json is not None:
        args.json.write_text(json.dumps({"table": report.to_dict(), "seconds": seconds, "history": history}, indent=2) + "\n")


if __name__ == "__main__":
    main()
