"""``relprecond reproduce``: the whole pipeline, from pair interactions to the paper's tables, resumable.

Stages, each skipped when its output is complete (and continued when it was interrupted):

1. pair datasets: ``pairs.mcap`` (the encoder's training data) and ``pairs-held.mcap`` (another seed, for
   the encoder's held-out table), by relsim's recorder;
2. the relation encoder ``encoder/checkpoint.pt`` (relembed), and its held-out table ``encoder/eval.json``
   against the untrained encoder and the trivial features; with ``ablations``, one more encoder per loss
   preset of the paper's Table 4 (``encoder-<preset>/``);
3. the task datasets ``tasks/<task>.mcap`` (relprecond make-task);
4. one cell per (task, split, plugin): ``results/<task>/<split>/<plugin>.json`` (relprecond eval), the
   trivial baselines of every split beside them;
5. ``report.md``: every cell's F1 and weighted F1 (mean +- std over seeds) beside the paper's numbers,
   the trivial baselines, the encoder's table and the wall time of each stage.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from relprecond.evaluate import EvalConfig, evaluate_plugin, read_task_file, write_result
from relprecond.paper import PAPER, TABLES
from relprecond.plugins import PluginRegistry, load_registry
from relprecond.splits import SPLITS, preset_pools, split_named
from relprecond.tasks import GenerationConfig, SensingConfig, task_generator
from relprecond.trivial import trivial_baselines


@dataclass(frozen=True)
class ReproducePreset:
    """How big each stage is.

    Attributes:
        pair_scenes, held_scenes: pair scenes of the encoder's training data and held-out data.
        encoder: relembed preset name; encoder_epochs: its epochs.
        task_preset: the pools of the task datasets (:data:`relprecond.splits.PRESET_SIZES`).
        splits: the splits evaluated, per task (None: all of the paper's).
        seeds: training runs per cell; scale: the plugins' training scale ("paper", "quick" or "demo");
        grid_pool: the CNNs' grid pooling.
        ablations: loss presets of extra encoders (Table 4), evaluated with ``ablation_plugins``.
    """

    name: str
    pair_scenes: int
    held_scenes: int
    encoder: str
    encoder_epochs: int
    task_preset: str
    splits: dict[str, tuple[str, ...]] | None
    seeds: int
    scale: str
    grid_pool: int
    ablations: tuple[str, ...] = ()
    ablation_plugins: dict[tuple[str, str], str] = field(
        default_factory=lambda: {("cut", "012-4"): "gnn", ("unstack", "345-7"): "gnn_sparse"}
    )


PRESETS: dict[str, ReproducePreset] = {
    "demo": ReproducePreset(
        "demo", 600, 300, "cpu-small", 4, "demo", {"sweep": ("34-4",), "cut": ("01-2",), "unstack": ("345-7",)}, 1, "demo", 4
    ),
    # every split of the paper within about 30 minutes on two CPU cores: small pools, one seed, short training
    "quick": ReproducePreset("quick", 1500, 500, "cpu-small", 4, "quick", None, 1, "quick", 4),
    "paper": ReproducePreset(
        "paper",
        100_000,
        2000,
        "paper",
        10,
        "paper",
        None,
        5,
        "paper",
        1,
        ablations=("predictive-only", "no-contact-predictive", "contrastive-only", "position-only"),
    ),
}


class Stages:
    """Wall time of each stage, kept in ``timings.json`` across resumed runs."""

    def __init__(self, folder: Path, say: Callable[[str], None]) -> None:
        self.path = folder / "timings.json"
        self.say = say
        self.seconds: dict[str, float] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def run(self, name: str, work: Callable[[], Any]) -> Any:
        self.say(f"[{name}]")
        start = time.perf_counter()
        result = work()
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start
        temporary = self.path.with_name(self.path.name + ".tmp")
        temporary.write_text(json.dumps(self.seconds, indent=2) + "\n")
        os.replace(temporary, self.path)
        return result


def _record(path: Path, scenes: int, seed: int, device: str, workers: int | None) -> None:
    from relsim import RecordConfig
    from relsim.cli import default_worlds
    from relsim.dataset import check_dataset
    from relsim.record import record

    config = RecordConfig(scenes=scenes, seed=seed, worlds=default_worlds(scenes, device))
    if path.is_file() and check_dataset(path).ok:
        return
    record(path, config, device=device, workers=workers, resume=path.exists())


def _train_encoder(folder: Path, data: Path, preset: ReproducePreset, device: str, losses: str | None = None) -> Path:
    from relembed.train import PRESETS as TRAIN_PRESETS
    from relembed.train import load_checkpoint, train

    checkpoint = folder / "checkpoint.pt"
    overrides: dict[str, Any] = {"epochs": preset.encoder_epochs}
    if losses is not None:
        overrides["losses"] = losses
    config = dataclasses.replace(TRAIN_PRESETS[preset.encoder], **overrides)
    if checkpoint.is_file() and load_checkpoint(checkpoint).epoch >= config.epochs:
        return checkpoint
    train([data], folder, config, device=device, resume=checkpoint.is_file())
    return checkpoint


def _encoder_table(checkpoint: Path, held: Path, device: str) -> dict[str, Any]:
    from relembed.data import load_scenes
    from relembed.train import evaluation_report, load_checkpoint

    out = checkpoint.parent / "eval.json"
    if out.is_file():
        return json.loads(out.read_text())
    run = load_checkpoint(checkpoint, device=device)
    report = evaluation_report(run, load_scenes([held]), device=device)
    table = {**report.to_dict(), "text": report.render()}
    write_result(table, out)
    return table


def _make_tasks(folder: Path, preset: ReproducePreset, device: str, workers: int | None) -> dict[str, Path]:
    from relprecond.make import TaskDatasetConfig, make_task
    from relprecond.schema import TASK_FORMAT
    from relsim.dataset import check_dataset

    folder.mkdir(parents=True, exist_ok=True)
    files = {}
    for task in SPLITS:
        splits = preset.splits.get(task) if preset.splits is not None else None
        if preset.splits is not None and not splits:
            continue
        path = folder / f"{task}.mcap"
        generation = GenerationConfig(sensing=SensingConfig(device=device))
        config = TaskDatasetConfig(task, preset_pools(task, preset.task_preset, splits=splits), generation)
        if not (path.is_file() and check_dataset(path, format=TASK_FORMAT).ok):
            make_task(path, config, workers=workers, resume=path.exists())
        files[task] = path
    return files


def _cell(path: Path, config: EvalConfig, registry: PluginRegistry, digest: str) -> dict[str, Any]:
    """A cached result when it was made for the same task file, seeds and scale; else a new one."""
    if path.is_file():
        try:
            cached = json.loads(path.read_text())
            if (
                cached.get("task_file", {}).get("sha256") == digest
                and cached.get("config", {}).get("seeds") == list(config.seeds)
                and cached.get("config", {}).get("scale") == config.scale
            ):
                return cached
        except (OSError, json.JSONDecodeError):
            pass  # a damaged cell is recomputed
    result = evaluate_plugin(config, registry=registry)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_result(result, path)
    return result


def _score(result: dict[str, Any] | None) -> str:
    if result is None:
        return "not run"
    if not result.get("applicable", True):
        return "N/A"
    f1, weighted = result["f1"], result["weighted_f1"]
    return f"{f1['mean']:.3f} +- {f1['std']:.3f} \\| {weighted['mean']:.3f} +- {weighted['std']:.3f}"


def _paper(value: tuple[float, float] | None, present: bool) -> str:
    if not present:
        return "-"
    return "N/A" if value is None else f"{value[0]:.3f} \\| {value[1]:.3f}"


def write_report(
    folder: Path,
    preset: ReproducePreset,
    cells: dict[tuple[str, str], dict[str, dict[str, Any]]],
    baselines: dict[tuple[str, str], dict[str, tuple[float, float]]],
    encoder: dict[str, Any],
    seconds: dict[str, float],
    failures: dict[str, str],
) -> Path:
    """``report.md``: our numbers beside the paper's."""
    lines = [
        f"# Reproduction of Sharma & Kroemer (CoRL 2020), preset `{preset.name}`",
        "",
        f"Every cell: test F1 | weighted F1, mean +- standard deviation over {preset.seeds} seed(s), "
        f"training scale `{preset.scale}`; the paper's number beside it (F1 | weighted F1). Task datasets: "
        f"preset `{preset.task_preset}` of `relprecond make-task` (synthetic scenes, physics or rules for the "
        "labels, a noisy 5-camera sensor for the voxels). The trivial baselines see the same sensed masks.",
        "",
    ]
    for (task, split_name), by_plugin in cells.items():
        split = split_named(task, split_name)
        paper = PAPER.get((task, split_name), {})
        lines += [f"## {task}: {split.describe()} ({TABLES.get((task, split_name), split.table)})", ""]
        lines += ["| model | ours: F1 \\| wt-F1 | paper: F1 \\| wt-F1 |", "|---|---|---|"]
        for name, result in by_plugin.items():
            lines.append(f"| {name} | {_score(result)} | {_paper(paper.get(name), name in paper)} |")
        for name, (f1, weighted) in baselines.get((task, split_name), {}).items():
            lines.append(f"| *{name}* (trivial) | {f1:.3f} \\| {weighted:.3f} | - |")
        lines.append("")
    lines += ["## The relation encoder on held-out pair scenes", "", "```", encoder.get("text", "not run"), "```", ""]
    lines += ["## Wall time per stage", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {stage} | {value:.0f} |" for stage, value in seconds.items()]
    if failures:
        lines += ["", "## Cells that failed", ""] + [f"- {cell}: {message}" for cell, message in failures.items()]
    report = folder / "report.md"
    temporary = report.with_name(report.name + ".tmp")
    temporary.write_text("\n".join(lines) + "\n")
    os.replace(temporary, report)
    return report


def reproduce(
    folder: Path,
    preset: ReproducePreset,
    *,
    device: str = "cpu",
    workers: int | None = None,
    plugins: Sequence[str] | None = None,
    say: Callable[[str], None] = print,
) -> Path:
    """Run (or continue) the whole pipeline into ``folder``; returns the report's path."""
    folder.mkdir(parents=True, exist_ok=True)
    stages = Stages(folder, say)
    pairs, held = folder / "pairs.mcap", folder / "pairs-held.mcap"
    stages.run("record pairs", lambda: _record(pairs, preset.pair_scenes, 0, device, workers))
    stages.run("record held-out pairs", lambda: _record(held, preset.held_scenes, 1, device, workers))
    checkpoint = stages.run("train encoder", lambda: _train_encoder(folder / "encoder", pairs, preset, device))
    encoder = stages.run("evaluate encoder", lambda: _encoder_table(checkpoint, held, device))
    ablated = {
        losses: stages.run(
            f"train encoder ({losses})",
            lambda losses=losses: _train_encoder(folder / f"encoder-{losses}", pairs, preset, device, losses),
        )
        for losses in preset.ablations
    }
    files = stages.run("make tasks", lambda: _make_tasks(folder / "tasks", preset, device, workers))
    registry = load_registry()
    names = list(plugins) if plugins is not None else sorted(registry.models)
    cells: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    baselines: dict[tuple[str, str], dict[str, tuple[float, float]]] = {}
    failures: dict[str, str] = {}

    def evaluate_all() -> None:
        from relprecond.inputs import file_digest

        for task, path in files.items():
            digest = file_digest(path)
            _, scenes = read_task_file(path)
            splits = preset.splits.get(task, ()) if preset.splits is not None else tuple(SPLITS[task])
            for split_name in splits:
                split = split_named(task, split_name)
                train = [s for s in scenes if split.is_train(s)]
                test = [s for s in scenes if split.is_test(s)]
                baselines[(task, split_name)] = trivial_baselines(train, test, task_generator(task).label_names)
                row = cells.setdefault((task, split_name), {})
                jobs = [(name, checkpoint, name) for name in names]
                ablation = preset.ablation_plugins.get((task, split_name))
                jobs += [(f"{ablation}@{losses}", ablated[losses], ablation) for losses in ablated if ablation in names]
                for label, encoder_path, plugin in jobs:
                    config = EvalConfig(
                        plugin,
                        path,
                        split_name,
                        encoder_path,
                        tuple(range(preset.seeds)),
                        scale=preset.scale,
                        grid_pool=preset.grid_pool,
                        device=device,
                    )
                    say(f"  {task} {split_name} {label}")
                    try:
                        row[label] = _cell(folder / "results" / task / split_name / f"{label}.json", config, registry, digest)
                    except Exception as error:  # one failing cell must not lose the others
                        failures[f"{task} {split_name} {label}"] = f"{type(error).__name__}: {error}"
                        row[label] = None

    stages.run("evaluate plugins", evaluate_all)
    return write_report(folder, preset, cells, baselines, encoder, stages.seconds, failures)
