"""Seconds per relational evaluation cell: the per-seed loop against the stacked trainer, on one task and split.

Each plugin's cell (selection by k-fold CV of the training split, then every seed on the whole split) is
run twice on the same inputs and threads: by ``TorchEstimator``'s sequential loop, one model after another,
and by ``relprecond.evaluate.fit_models`` (the stacked trainer); both are scored on the split's test scenes.
Writes ``--out`` (Markdown) and the same numbers as JSON beside it. The relation cache is made first.

    python benchmarks/relprecond_speed.py --task tasks/unstack.mcap --split 345-7 --encoder runs/encoder/checkpoint.pt \\
        --threads 1 --out benchmarks/results/relprecond_speed-cpu.md
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from relprecond.config import EvalConfig
from relprecond.evaluate import THRESHOLD, Cell, fit_models, open_cell
from relprecond.stats import f1_scores
from relprecond.training import TorchEstimator, selection_folds

#: What the table and the JSON keep of each selection's choice.
CHOICE_KEYS = ("learning_rate", "batch_size", "epochs", "cv_loss", "cv_weighted_f1")


def sequential(cell: Cell, config: EvalConfig, train_inputs: list) -> list[TorchEstimator]:
    """The cell's models fitted by the per-seed loop: the same factory's pieces in a plain TorchEstimator."""
    labels = np.array([s.label for s in cell.train])

    def plain(context):
        made = cell.model.factory(context)
        return TorchEstimator(made.build, None, made.options, seed=made.seed, device=made.device, prepare=made.prepare,
                              restore_collate=made.restore_collate)  # fmt: skip

    contexts = cell.contexts(config, None)
    first = plain(contexts[0])
    choice = first.select(train_inputs, labels, selection_folds(labels, config.folds, config.seeds[0]))
    estimators = [first, *(plain(c) for c in contexts[1:])]
    for estimator in estimators:
        estimator.adopt(choice)
        estimator.fit(train_inputs, labels, [], np.zeros(0, dtype=bool))
    return estimators


def scored(estimators: list, test_inputs: list, truth: np.ndarray) -> tuple[float, dict]:
    """(mean wt-F1 over seeds, the selection's choice) of fitted estimators."""
    weighted = [f1_scores(truth, np.asarray(e.predict(test_inputs)) >= THRESHOLD)[1] for e in estimators]
    return float(np.mean(weighted)), estimators[0].choice


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=Path, required=True)
    parser.add_argument("--split", required=True)
    parser.add_argument("--encoder", type=Path, required=True)
    parser.add_argument("--plugins", nargs="+", default=["gnn_sparse", "gnn", "rn", "discrete_rel", "centroid_box"])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--scale", default="paper", choices=("paper", "quick", "demo"))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=2, help="runs of each trainer; the table keeps the faster")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for plugin in args.plugins:
        config = EvalConfig(plugin, args.task, args.split, args.encoder, seeds=tuple(range(args.seeds)), folds=args.folds,
                            scale=args.scale, device=args.device)  # fmt: skip
        cell = open_cell(config)
        train_inputs, test_inputs = cell.inputs(cell.train, config), cell.inputs(cell.test, config)
        truth = np.array([s.label for s in cell.test])
        old_seconds, new_seconds = np.inf, np.inf
        for _ in range(args.repeats):  # the faster run of each: the machine's other work only slows a run down
            start = time.perf_counter()
            old = sequential(cell, config, train_inputs)
            old_seconds = min(old_seconds, time.perf_counter() - start)
            start = time.perf_counter()
            new, _ = fit_models(cell, config, train_inputs)
            new_seconds = min(new_seconds, time.perf_counter() - start)
        (old_f1, old_choice), (new_f1, new_choice) = scored(old, test_inputs, truth), scored(new, test_inputs, truth)
        row = {
            "plugin": plugin,
            "sequential_s": old_seconds,
            "stacked_s": new_seconds,
            "speedup": old_seconds / new_seconds,
            "sequential_weighted_f1": old_f1,
            "stacked_weighted_f1": new_f1,
            "sequential_choice": {k: old_choice[k] for k in CHOICE_KEYS},
            "stacked_choice": {k: new_choice[k] for k in CHOICE_KEYS},
        }
        rows.append(row)
        print(
            f"{plugin}: sequential {old_seconds:.1f} s (wt-F1 {old_f1:.4f}), stacked {new_seconds:.1f} s (wt-F1 {new_f1:.4f})",
            flush=True,
        )
    machine = {
        "device": args.device,
        "cores": os.cpu_count(),
        "threads": args.threads,
        "torch": torch.__version__,
        "python": platform.python_version(),
    }
    settings = {
        "task": args.task.name,
        "split": args.split,
        "seeds": args.seeds,
        "folds": args.folds,
        "scale": args.scale,
        "repeats": args.repeats,
    }
    lines = [
        f"# Seconds per relational cell, per-seed loop vs stacked ({args.device}, {machine['cores']} cores, "
        f"{args.threads} thread(s), torch {machine['torch']})",
        "",
        f"{args.task.name}, split {args.split}, {args.seeds} seeds, {args.folds}-fold selection, scale {args.scale}; one "
        "cell = selection + every seed's fit (the relations cached beforehand); each trainer run "
        f"{args.repeats} times, the faster run kept. wt-F1: the mean over seeds on the test scenes.",
        "",
        "| plugin | sequential s | stacked s | speed-up | chosen (seq.) | chosen (stacked) | wt-F1 seq. | wt-F1 stacked |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        chosen = [f"lr {c['learning_rate']:g}, {c['epochs']} ep" for c in (row["sequential_choice"], row["stacked_choice"])]
        lines.append(
            f"| {row['plugin']} | {row['sequential_s']:.1f} | {row['stacked_s']:.1f} | {row['speedup']:.1f}x | {chosen[0]} | "
            f"{chosen[1]} | {row['sequential_weighted_f1']:.4f} | {row['stacked_weighted_f1']:.4f} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    args.out.with_suffix(".json").write_text(
        json.dumps({"machine": machine, "settings": settings, "rows": rows}, indent=1) + "\n"
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
