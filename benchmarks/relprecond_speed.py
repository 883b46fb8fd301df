"""The decision side's speed on one device: relation pairs/s, seconds per relational cell, make-task seconds.

- ``pairs``: every ordered pair of ``--pair-scenes`` scenes of the task file embedded by the encoder
  (``relprecond.inputs.compute_relations``: pair grids from the sensed masks, or from the exact objects),
  ``--batch-sizes`` pairs a batch, no cache.
- ``cells``: each plugin's cell (selection by k-fold CV of the training split, then every seed on the whole
  split) by the stacked trainer (``relprecond.evaluate.fit_models``) and, with ``--trainers ... sequential``,
  by ``TorchEstimator``'s per-seed loop on the same inputs; both scored on the split's test scenes.
- ``make``: ``make-task`` of each task's paper-preset pools cut to ``--make-scenes`` scenes a pool.
- ``worlds``: one judging of ``--worlds`` candidates of the paper preset's pool of each task's most objects in
  one physics model (``TaskGenerator.judge``): the seconds of building and of stepping it, by world count
  (how the stepping grows with the worlds a launch holds decides make-task's batching on CUDA).
- ``cnn-step``: a CNN baseline's (``--cnn``) batch and training step at the scene grid ``--grid``: the
  host's batch against the grids kept on the device, and the step as the plugin builds it (on CUDA in
  bf16 and fp32, each as written and replayed as a CUDA graph).

``--encoder`` is a checkpoint, or ``untrained:PRESET`` (a relembed preset, e.g. ``untrained:paper``,
freshly initialised: it costs what the trained one costs). Writes ``--out`` (Markdown) and JSON beside it;
``--side-by-side A.json B.json --out X.md`` puts two devices' runs in one table.

    python benchmarks/relprecond_speed.py --task tasks/unstack.mcap --split 345-7 --encoder runs/encoder/checkpoint.pt \\
        --threads 2 --out benchmarks/results/relprecond_speed-cpu.md
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from relprecond.config import EvalConfig
from relprecond.evaluate import THRESHOLD, Cell, fit_models, open_cell, read_task_file, scenes_to_test
from relprecond.inputs import Encoder, compute_relations, visible_objects
from relprecond.stats import f1_scores
from relprecond.training import TorchEstimator, selection_folds

#: What the table and the JSON keep of each selection's choice.
CHOICE_KEYS = ("learning_rate", "batch_size", "epochs", "cv_loss", "cv_weighted_f1")
PARTS = ("pairs", "cells", "make", "worlds", "cnn-step")


def encoder_file(spec: str, work: Path) -> Path:
    """The checkpoint ``spec`` names: a path, or ``untrained:PRESET`` saved freshly initialised under ``work``."""
    if not spec.startswith("untrained:"):
        return Path(spec)
    from relembed.checkpoint import new_run, save_checkpoint
    from relembed.config import PRESETS

    preset = spec.split(":", 1)[1]
    path = work / f"untrained-{preset}.pt"
    save_checkpoint(new_run(PRESETS[preset], fingerprint=f"untrained {preset}"), path)
    return path


def rate(value: float) -> str:
    """A rate as a table shows it: whole numbers from 100, one decimal below."""
    return f"{value:,.0f}" if value >= 100 else f"{value:.1f}"


def synchronized(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize(device)


def fastest(work: Any, repeats: int, device: str) -> tuple[float, Any]:
    """(seconds of the fastest of ``repeats`` runs of ``work()``, the last run's result): the machine's other
    work only slows a run down."""
    seconds, result = np.inf, None
    for _ in range(repeats):
        synchronized(device)
        start = time.perf_counter()
        result = work()
        synchronized(device)
        seconds = min(seconds, time.perf_counter() - start)
    return seconds, result


def pair_rates(task: Path, encoder_path: Path, device: str, *, scenes: int, batch_sizes: list[int], sources: list[str],
               repeats: int) -> list[dict[str, Any]]:  # fmt: skip
    """Ordered pairs a second of ``compute_relations`` on the first ``scenes`` scenes, for each source and batch."""
    _, every = read_task_file(task)
    chosen = every[:scenes]
    pairs = sum(len(v) * (len(v) - 1) for v in map(visible_objects, chosen))
    encoder = Encoder.load(encoder_path, device=device)
    rows = []
    for source in sources:
        compute_relations(chosen[:1], encoder, device=device, source=source)  # warm-up: kernels, autotuning
        for batch_size in batch_sizes:
            work = functools.partial(compute_relations, chosen, encoder, device=device, batch_size=batch_size, source=source)
            best, _ = fastest(work, repeats, device)
            rows.append({"source": source, "batch_size": batch_size, "scenes": len(chosen), "pairs": pairs,
                         "seconds": best, "pairs_per_s": pairs / best})  # fmt: skip
            print(f"pairs ({source}, batch {batch_size}): {pairs} in {best:.2f} s, {rate(pairs / best)} pairs/s", flush=True)
    return rows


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


def cell_seconds(args: argparse.Namespace, encoder_path: Path) -> list[dict[str, Any]]:
    """Seconds of each plugin's cell by each trainer (the faster of ``--repeats`` runs) and its test wt-F1."""
    trainers = {"stacked": lambda cell, config, inputs: fit_models(cell, config, inputs)[0], "sequential": sequential}
    rows = []
    for plugin in args.plugins:
        config = EvalConfig(plugin, args.task, args.split, encoder_path, seeds=tuple(range(args.seeds)), folds=args.folds,
                            scale=args.scale, device=args.device, test_task=args.test_task)  # fmt: skip
        cell = open_cell(config)
        test, _, test_relations = scenes_to_test(cell, config)
        train_inputs, test_inputs = cell.inputs(cell.train, config), cell.inputs(test, config, test_relations)
        truth = np.array([s.label for s in test])
        row: dict[str, Any] = {"plugin": plugin}
        for name in args.trainers:
            seconds, fitted = fastest(functools.partial(trainers[name], cell, config, train_inputs), args.repeats, args.device)
            weighted, choice = scored(fitted, test_inputs, truth)
            row |= {f"{name}_s": seconds, f"{name}_weighted_f1": weighted,
                    f"{name}_choice": {k: choice[k] for k in CHOICE_KEYS}}  # fmt: skip
            print(f"{plugin} ({name}): {seconds:.1f} s, wt-F1 {weighted:.4f}", flush=True)
        if "stacked_s" in row and "sequential_s" in row:
            row["speedup"] = row["sequential_s"] / row["stacked_s"]
        rows.append(row)
    return rows


def make_seconds(
    tasks: list[str],
    device: str,
    *,
    scenes: int,
    workers: list[int | None],
    batch_sizes: list[int],
    work: Path,
    per_round: tuple[int | None, ...] = (None,),
    round_candidates: tuple[int | None, ...] = (None,),
) -> list[dict[str, Any]]:
    """Seconds of ``make-task`` for each task's paper-preset pools, each cut to ``scenes`` scenes, with each
    number of ``workers``, of scenes a batch in ``batch_sizes``, of candidates ``per_round`` and of
    ``round_candidates`` (None: the device's defaults), and where they went (:data:`relprecond.make.PHASES`,
    summed over processes)."""
    from relprecond.make import PHASES, TaskDatasetConfig, make_task
    from relprecond.splits import preset_pools
    from relprecond.tasks import GenerationConfig, SensingConfig
    from relsim.batches import phase_seconds

    rows = []
    for task in tasks:
        paper = preset_pools(task, "paper")
        pools = tuple(dataclasses.replace(pool, scenes=min(pool.scenes, scenes)) for pool in paper)
        for count, batch_size, rounds, shared in itertools.product(workers, batch_sizes, per_round, round_candidates):
            generation = GenerationConfig(per_round=rounds, round_candidates=shared, sensing=SensingConfig(device=device))
            config = TaskDatasetConfig(task, pools, generation, batch_size=batch_size)
            start = time.perf_counter()
            result = make_task(work / f"{task}.mcap", config, workers=count, force=True)
            seconds = time.perf_counter() - start
            rows.append({"task": task, "workers": count, "batch_size": batch_size, "pools": len(pools),
                         "per_round": generation.candidates_per_round, "round_candidates": shared,
                         "scenes": result.scenes, "seconds": seconds, "seconds_per_scene": seconds / result.scenes,
                         "candidates": result.counters.get("candidates", 0),
                         "phases": phase_seconds(result.counters, PHASES),
                         "paper_scenes": sum(p.scenes for p in paper)})  # fmt: skip
            print(f"make-task {task}, {count or 'default'} workers, batch {batch_size}, {generation.candidates_per_round} "
                  f"a round, round candidates {'default' if shared is None else shared}: {result.scenes} scenes in "
                  f"{seconds:.1f} s", flush=True)  # fmt: skip
    return rows


def world_seconds(tasks: list[str], device: str, *, counts: list[int], repeats: int) -> list[dict[str, Any]]:
    """Seconds of building and of stepping one physics model of ``count`` candidates of each task: each the
    fastest of ``repeats``, taken apart so that a slow build is not hidden behind a fast step, and the first
    build of each count apart again. A warm-up of 2 candidates compiles the kernels first; on CUDA Newton's
    solver compiles some kernels for a model's sizes (dofs a world, world count), which a first build of a
    larger model then pays, the fastest not."""
    from relprecond.splits import preset_pools
    from relprecond.tasks import GenerationConfig, task_generator
    from relprecond.tasks.common import candidate_rng
    from relsim.multibody import MultiBodySimulator

    generation = GenerationConfig()
    simulator = MultiBodySimulator(generation.physics, device=device)
    rows = []
    for task in tasks:
        generator = task_generator(task)
        pool = max(preset_pools(task, "paper"), key=lambda p: (p.count, p.scenes))
        drawn = [generator.draw(candidate_rng(0, i, 0), pool) for i in range(max(counts))]
        generator.judge(drawn[:2], simulator, generation.settle_time)  # compiles the kernels
        for count in counts:
            best: dict[str, float] = {}
            for _ in range(repeats):
                generator.judge(drawn[:count], simulator, generation.settle_time)
                best.setdefault("first_build", simulator.last_seconds["build"])
                for phase, seconds in simulator.last_seconds.items():
                    best[phase] = min(seconds, best.get(phase, seconds))
            rows.append({"task": task, "objects": pool.count, "candidates": count, **{f"{k}_s": v for k, v in best.items()}})
            print(f"worlds {task}: {count} candidates, build {best['build']:.2f} s, step {best['step']:.2f} s", flush=True)
    return rows


def _step_ms(module: torch.nn.Module, grids: torch.Tensor, *, graphed: bool, repeats: int, device: str) -> float:
    """Milliseconds of one training step of ``module`` on ``grids`` (the fastest of ``repeats``): as written
    (``eager_step``, fused Adam) or, with ``graphed``, replayed as a CUDA graph as the shared training loop
    steps on CUDA (``relprecond.graphed.GraphedSteps``)."""
    from relprecond.graphed import GraphedSteps, eager_step, graph_optimizer

    targets = torch.ones(len(grids), device=device)
    if graphed:
        steps = GraphedSteps(module, graph_optimizer(module, 1e-4))
        for _ in range(GraphedSteps.WARMUP + 1):  # the warm-up's steps, then the recording's
            steps(grids, targets)
        return 1e3 * fastest(functools.partial(steps, grids, targets), repeats, device)[0]
    optimizer = torch.optim.Adam(module.parameters(), lr=1e-4, fused=True)
    return 1e3 * fastest(functools.partial(eager_step, module, optimizer, grids, targets), repeats, device)[0]


def cnn_step_ms(
    plugin: str, device: str, *, grid: tuple[int, int, int], channels: int, batch_sizes: list[int], repeats: int
) -> list[dict[str, Any]]:
    """Milliseconds of the CNN baseline ``plugin``'s batches and training step on random occupancy grids of
    ``channels`` x ``grid`` voxels (the fastest of ``repeats`` runs): the host's batch (``grid_batch``: stack
    and copy), one of grids kept on the device (``GridCollate``), and one step (forward, backward, fused
    Adam) as the plugin builds it for ``device``: on the CPU in fp32; on CUDA in each precision of
    ``relprecond.plugins.cnn.CUDA_PRECISIONS``, as written and replayed as a CUDA graph."""
    from relprecond.inputs import SceneInputs
    from relprecond.plugins import ModelContext
    from relprecond.plugins.cnn import CUDA_PRECISIONS, GridCollate, ResNetBaselineConfig, VGGBaselineConfig, grid_batch

    rng = np.random.default_rng(0)
    scenes = [
        SceneInputs(i, bool(i % 2), np.arange(2), np.eye(2, dtype=np.float32),
                    grid=(rng.random((channels, *grid)) < 0.05).astype(np.float32))
        for i in range(max(batch_sizes))
    ]  # fmt: skip
    context = ModelContext("unstack", ("remove", "block"), None, channels, 0, device)
    cuda = device.startswith("cuda")
    variants = [(p, g) for p in CUDA_PRECISIONS for g in (False, True)] if cuda else [("fp32", False)]
    rows = []
    for size in batch_sizes:
        batch = scenes[:size]
        row: dict[str, Any] = {"plugin": plugin, "batch_size": size, "grid": list(grid), "channels": channels}
        row["host_batch_ms"] = 1e3 * fastest(functools.partial(grid_batch, batch, device), repeats, device)[0]
        row["kept_batch_ms"] = 1e3 * fastest(functools.partial(GridCollate(), batch, device), repeats, device)[0]
        for precision, graphed in variants:
            config = (
                VGGBaselineConfig(precision=precision)
                if plugin == "vgg"
                else ResNetBaselineConfig(depth=plugin, precision=precision)
            )
            torch.manual_seed(0)
            module = config.estimator(context).build().to(device)
            name = precision + ("_graphed" if graphed else "")
            row[f"step_{name}_ms"] = _step_ms(module, grid_batch(batch, device), graphed=graphed, repeats=repeats, device=device)
        print(f"{plugin}, batch {size}: " + ", ".join(f"{k} {v:.1f}" for k, v in row.items() if k.endswith("_ms")), flush=True)
        rows.append(row)
    return rows


def markdown(result: dict[str, Any]) -> list[str]:
    """The tables of one run."""
    machine, settings = result["machine"], result["settings"]
    lines = [
        f"# The decision side's speed ({machine['device']}, {machine['cores']} cores, {machine['threads']} thread(s), "
        f"torch {machine['torch']})",
        "",
    ]
    if result.get("pairs"):
        lines += [
            f"Relations: every ordered pair of the first {result['pairs'][0]['scenes']} scenes of {settings['task']}, "
            f"encoder {settings['encoder']}; the faster of {settings['pair_repeats']} run(s).",
            "",
            "| pair grids | batch | pairs | s | pairs/s |",
            "|---|---|---|---|---|",
            *(
                f"| {r['source']} | {r['batch_size']} | {r['pairs']} | {r['seconds']:.2f} | {rate(r['pairs_per_s'])} |"
                for r in result["pairs"]
            ),
            "",
        ]
    if result.get("cells"):
        trainers = settings["trainers"]
        lines += [
            f"Cells: {settings['task']}, split {settings['split']}"
            + (f" tested on {settings['test_task']}" if settings.get("test_task") else "")
            + f", {settings['seeds']} seeds, {settings['folds']}-fold "
            f"selection, scale {settings['scale']}, encoder {settings['cell_encoder']}; one cell = selection + every "
            "seed's fit (the relations cached beforehand). wt-F1: the mean over seeds on the test scenes.",
            "",
            "| plugin | " + " | ".join(f"{t} s | chosen ({t}) | wt-F1 {t}" for t in trainers) + " |",
            "|---|" + "---|---|---|" * len(trainers),
        ]
        for row in result["cells"]:
            cells = []
            for t in trainers:
                choice = row[f"{t}_choice"]
                cells += [f"{row[f'{t}_s']:.1f}", f"lr {choice['learning_rate']:g}, {choice['epochs']} ep",
                          f"{row[f'{t}_weighted_f1']:.4f}"]  # fmt: skip
            lines.append(f"| {row['plugin']} | " + " | ".join(cells) + " |")
        lines.append("")
    if result.get("make"):
        from relprecond.make import PHASES

        lines += [
            f"make-task: each task's paper-preset pools, at most {settings['make_scenes']} scenes a pool; the phases'"
            " seconds are summed over the worker processes.",
            "",
            "| task | workers | batch | per round | round candidates | scenes | candidates | s | s/scene | "
            + " | ".join(f"{p} s" for p in PHASES)
            + " | paper preset's scenes |",
            "|---|---|---|---|---|---|---|---|---|" + "---|" * len(PHASES) + "---|",
            *(
                f"| {r['task']} | {r.get('workers') or 'default'} | {r.get('batch_size', '-')} | "
                f"{r.get('per_round', '-')} | {_shared(r)} | {r['scenes']} | "
                f"{r.get('candidates', '-')} | {r['seconds']:.1f} | {r['seconds_per_scene']:.2f} | "
                + " | ".join(f"{r['phases'][p]:.1f}" if "phases" in r else "-" for p in PHASES)
                + f" | {r['paper_scenes']} |"
                for r in result["make"]
            ),
            "",
        ]
    if result.get("worlds"):
        lines += [
            "One physics model of a task's candidates (of its paper-preset pool of the most objects): seconds to build"
            f" it and to step it through the task's whole simulation (each the fastest of {settings['repeats']} runs),"
            " and its first build (with any kernel compiled for its sizes).",
            "",
            "| task | objects | candidates | first build s | build s | step s | step ms per candidate |",
            "|---|---|---|---|---|---|---|",
            *(
                f"| {r['task']} | {r['objects']} | {r['candidates']} | {r['first_build_s']:.2f} | "
                f"{r['build_s']:.2f} | {r['step_s']:.2f} | {1e3 * r['step_s'] / r['candidates']:.1f} |"
                for r in result["worlds"]
            ),
            "",
        ]
    if result.get("cnn_step"):
        rows = result["cnn_step"]
        steps = [key for key in rows[0] if key.startswith("step_")]
        grid = " x ".join(str(n) for n in [rows[0]["channels"], *rows[0]["grid"]])
        lines += [
            f"A CNN baseline's batch and training step on {grid} float32 grids, ms (the fastest of "
            f"{settings['repeats']} runs): the host's batch (stack and copy), grids kept on the device, the step.",
            "",
            "| plugin | batch | host batch | kept batch | "
            + " | ".join(k.removeprefix("step_").removesuffix("_ms") for k in steps)
            + " |",
            "|---|---|---|---|" + "---|" * len(steps),
            *(
                f"| {r['plugin']} | {r['batch_size']} | {r['host_batch_ms']:.1f} | {r['kept_batch_ms']:.2f} | "
                + " | ".join(f"{r[k]:.1f}" for k in steps)
                + " |"
                for r in rows
            ),
            "",
        ]
    return lines


def _shared(row: dict[str, Any]) -> str:
    """A make row's round candidates: the number, "default" or "-" (rows made before they existed)."""
    if "round_candidates" not in row:
        return "-"
    return "default" if row["round_candidates"] is None else str(row["round_candidates"])


def side_by_side(first: dict[str, Any], second: dict[str, Any]) -> list[str]:
    """Two runs' numbers in one table (pairs/s, stacked cell seconds, make-task seconds per scene)."""
    names = [
        f"{r['machine'].get('card', r['machine']['device'])} ({r['machine']['cores']} cores, {r['machine']['threads']} thread(s))"
        for r in (first, second)
    ]
    lines = [f"# The decision side's speed: {names[0]} and {names[1]}", "", f"| measure | {names[0]} | {names[1]} |",
             "|---|---|---|"]  # fmt: skip

    def keyed(result: dict[str, Any], part: str, key: Any) -> dict[Any, dict[str, Any]]:
        return {key(row): row for row in result.get(part, [])}

    for part, key, label, value in (
        ("pairs", lambda r: (r["source"], r["batch_size"]), lambda k: f"{k[0]} pairs/s, batch {k[1]}",
         lambda r: f"{rate(r['pairs_per_s'])}"),
        ("cells", lambda r: r["plugin"], lambda k: f"{k} cell s (stacked)",
         lambda r: f"{r['stacked_s']:.1f}" if "stacked_s" in r else "-"),
        ("make", lambda r: (r["task"], r.get("workers"), r.get("per_round"), r.get("batch_size"), _shared(r)),
         lambda k: f"make-task {k[0]} s/scene ({k[1] or 'default'} workers" + (f", {k[2]} a round" if k[2] else "")
         + (f", batch {k[3]}" if k[3] else "") + (f", round candidates {k[4]})" if k[4] != "-" else ")"),
         lambda r: f"{r['seconds_per_scene']:.2f}"),
    ):  # fmt: skip
        rows = [keyed(first, part, key), keyed(second, part, key)]
        for k in dict.fromkeys([*rows[0], *rows[1]]):
            lines.append(f"| {label(k)} | " + " | ".join(value(r[k]) if k in r else "-" for r in rows) + " |")
    return lines


def write(lines: list[str], out: Path, result: dict[str, Any] | None) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    if result is not None:
        out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", default=["pairs", "cells"], choices=PARTS)
    parser.add_argument("--task", type=Path, help="the task file of the pairs and the cells")
    parser.add_argument("--split", default="345-7")
    parser.add_argument("--test-task", type=Path, help="the cells' test scenes from this task file (eval --test-task)")
    parser.add_argument("--encoder", default="untrained:paper", help="a checkpoint, or untrained:PRESET")
    parser.add_argument("--cell-encoder", help="the cells' encoder (default --encoder)")
    parser.add_argument("--pair-scenes", type=int, default=40, help="scenes whose pairs are embedded")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--sources", nargs="+", default=["sensed", "exact"], choices=("sensed", "exact"))
    parser.add_argument("--plugins", nargs="+", default=["gnn_sparse", "gnn", "rn", "discrete_rel", "centroid_box"])
    parser.add_argument("--trainers", nargs="+", default=["stacked", "sequential"], choices=("stacked", "sequential"))
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--scale", default="paper", choices=("paper", "quick", "demo"))
    parser.add_argument("--make-tasks", nargs="+", default=["sweep", "cut", "unstack"])
    parser.add_argument("--make-scenes", type=int, default=4, help="scenes a pool of make-task's paper-preset pools")
    parser.add_argument(
        "--workers",
        type=int,
        nargs="+",
        default=[None],
        help="make-task's processes, one run each (default: make-task's)",
    )
    parser.add_argument("--make-batch", type=int, nargs="+", default=[16], help="make-task's scenes a batch, one run each")
    parser.add_argument(
        "--per-round",
        type=int,
        nargs="+",
        default=[None],
        help="make-task's candidates per scene and round, one run each (default: the device's, 1 CPU, 4 CUDA)",
    )
    parser.add_argument(
        "--round-candidates",
        type=int,
        nargs="+",
        default=[None],
        help="make-task's candidates a round shares among its pending scenes, one run each (default: the device's)",
    )
    parser.add_argument("--worlds", type=int, nargs="+", default=[16, 64, 256], help="worlds' candidates a model")
    parser.add_argument("--cnn", default="resnet18", help="the CNN baseline of cnn-step")
    parser.add_argument("--grid", type=int, nargs=3, default=[100, 100, 50], help="cnn-step's scene grid (voxels)")
    parser.add_argument("--grid-channels", type=int, default=3, help="cnn-step's grid channels (occupancy and labels)")
    parser.add_argument("--cnn-batch-sizes", type=int, nargs="+", default=[4, 8, 16])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=2, help="runs of each measurement; the table keeps the faster")
    parser.add_argument("--pair-repeats", type=int, help="runs of the pairs (default --repeats)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--side-by-side", type=Path, nargs=2, metavar="JSON", help="put two runs' JSON in one table")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    if args.side_by_side:
        first, second = (json.loads(path.read_text()) for path in args.side_by_side)
        write(side_by_side(first, second), args.out, None)
        return
    if {"pairs", "cells"} & set(args.parts) and args.task is None:
        parser.error("--task: the pairs and the cells read a task file")
    torch.set_num_threads(args.threads)
    machine = {"device": args.device, "cores": os.cpu_count(), "threads": args.threads, "torch": torch.__version__,
               "python": platform.python_version()}  # fmt: skip
    if args.device.startswith("cuda"):
        machine["card"] = torch.cuda.get_device_name(args.device)
    settings = {key: getattr(args, key) for key in ("split", "seeds", "folds", "scale", "repeats", "trainers", "make_scenes")}
    settings["pair_repeats"] = args.pair_repeats or args.repeats
    settings |= {"task": args.task.name if args.task else None, "encoder": args.encoder,
                 "cell_encoder": args.cell_encoder or args.encoder,
                 "test_task": args.test_task.name if args.test_task else None}  # fmt: skip
    result: dict[str, Any] = {"machine": machine, "settings": settings}
    with tempfile.TemporaryDirectory() as work:
        encoder = encoder_file(args.encoder, Path(work))
        if "pairs" in args.parts:
            repeats = settings["pair_repeats"]
            result["pairs"] = pair_rates(args.task, encoder, args.device, scenes=args.pair_scenes,
                                         batch_sizes=args.batch_sizes, sources=args.sources, repeats=repeats)  # fmt: skip
        if "cells" in args.parts:
            cell_encoder = encoder_file(args.cell_encoder, Path(work)) if args.cell_encoder else encoder
            result["cells"] = cell_seconds(args, cell_encoder)
        if "make" in args.parts:
            result["make"] = make_seconds(args.make_tasks, args.device, scenes=args.make_scenes, workers=args.workers,
                                          batch_sizes=args.make_batch, work=Path(work),
                                          per_round=tuple(args.per_round),
                                          round_candidates=tuple(args.round_candidates))  # fmt: skip
        if "worlds" in args.parts:
            result["worlds"] = world_seconds(args.make_tasks, args.device, counts=args.worlds, repeats=args.repeats)
        if "cnn-step" in args.parts:
            result["cnn_step"] = cnn_step_ms(args.cnn, args.device, grid=tuple(args.grid), channels=args.grid_channels,
                                             batch_sizes=args.cnn_batch_sizes, repeats=args.repeats)  # fmt: skip
    write(markdown(result), args.out, result)


if __name__ == "__main__":
    main()
