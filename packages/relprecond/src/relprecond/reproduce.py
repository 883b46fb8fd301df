"""``relprecond reproduce``: the whole pipeline, from pair interactions to the paper's tables, resumable.

Stages, each skipped when its output is complete: the pair datasets, the relation encoder and its held-out
table (with ``ablations``, one encoder per loss preset), the task datasets, one cell per (task, split,
plugin) beside the trivial baselines, and ``report.md`` beside the paper's numbers. The stages and their
files: docs/design/preconditions.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from relprecond.cells import CellJob, cell_device, run_cells
from relprecond.config import EvalConfig, ReproduceConfig, ReproducePreset
from relprecond.evaluate import read_task_file, score_text, write_result
from relprecond.paper import PAPER, TABLES
from relprecond.plugins import PluginRegistry, load_registry
from relprecond.rules import decided_shares
from relprecond.schema import TaskScene
from relprecond.splits import SPLITS, Split, preset_pools, split_named
from relprecond.stats import METRICS, Difference, bootstrap_interval, paired_difference, predictions_by_seed
from relprecond.tasks import GenerationConfig, SensingConfig, task_generator
from relprecond.trivial import Baseline, trivial_baselines
from relsim.files import replace_when_complete
from relvox.options import write_config

if TYPE_CHECKING:
    from relprecond.make import TaskPool


class Stages:
    """Wall time of each stage, kept in ``timings.json`` across resumed runs. While a stage runs its seconds
    are written every ``every`` seconds, so that a run stopped inside a stage (a time limit, a lost machine)
    leaves the time it spent there, to within ``every``, to the run that resumes it; a stage that fails
    keeps its time too."""

    def __init__(self, folder: Path, say: Callable[[str], None], *, every: float = 10.0) -> None:
        self.path = folder / "timings.json"
        self.say, self.every = say, every
        self.seconds: dict[str, float] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def run(self, name: str, work: Callable[[], Any]) -> Any:
        self.say(f"[{name}]")
        before, start = self.seconds.get(name, 0.0), time.perf_counter()
        stop = threading.Event()

        def note() -> None:
            # Written by the beat while the stage runs, then once here after it has stopped: never both at once.
            self.seconds[name] = before + time.perf_counter() - start
            with replace_when_complete(self.path) as stream:
                stream.write((json.dumps(self.seconds, indent=2) + "\n").encode())

        def beat() -> None:
            while not stop.wait(self.every):
                note()

        beating = threading.Thread(target=beat, name=f"timings of {name}", daemon=True)
        beating.start()
        try:
            return work()
        finally:
            stop.set()
            beating.join()
            note()


class _Bar:
    """A progress bar that a stage's ``progress(done, total, ...)`` callback moves; nothing when not ``shown``."""

    def __init__(self, shown: bool, total: int, unit: str, desc: str) -> None:
        self.bar = None
        if shown:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit=unit, desc=desc, dynamic_ncols=True, leave=False)

    def __call__(self, done: int, *_: Any) -> None:
        if self.bar is not None:
            self.bar.n = done
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _record(path: Path, scenes: int, seed: int, device: str, workers: int | None, progress: bool) -> None:
    from relsim import RecordConfig
    from relsim.config import default_worlds
    from relsim.datasets.check import check_dataset
    from relsim.record import record

    config = RecordConfig(scenes=scenes, seed=seed, worlds=default_worlds(scenes, device))
    if path.is_file() and check_dataset(path).ok:
        return
    with contextlib.closing(_Bar(progress, scenes, "scene", f"relsim record {path.name}")) as bar:
        record(path, config, device=device, workers=workers, resume=path.exists(), progress=bar)


def _train_encoder(
    folder: Path, data: Path, preset: ReproducePreset, device: str, progress: bool, losses: str | None = None
) -> Path:
    from relembed.checkpoint import load_checkpoint
    from relembed.config import PRESETS as TRAIN_PRESETS
    from relembed.train import train

    checkpoint = folder / "checkpoint.pt"
    overrides: dict[str, Any] = {"epochs": preset.encoder_epochs}
    if preset.encoder_grid is not None:
        overrides["grid"] = preset.encoder_grid
    if losses is not None:
        overrides["losses"] = losses
    config = dataclasses.replace(TRAIN_PRESETS[preset.encoder], **overrides)
    if checkpoint.is_file():
        run = load_checkpoint(checkpoint)
        if dataclasses.replace(run.config, epochs=config.epochs) != config:  # e.g. another version's preset
            raise ValueError(f"{checkpoint} was trained with other settings than this run's; choose another --out")
        if run.epoch >= config.epochs:
            return checkpoint
    train([data], folder, config, device=device, resume=checkpoint.is_file(), progress=progress)
    return checkpoint


def _encoder_table(checkpoint: Path, held: Path, device: str) -> dict[str, Any]:
    from relembed.checkpoint import load_checkpoint
    from relembed.data import load_scenes
    from relembed.validation import evaluation_report

    out = checkpoint.parent / "eval.json"
    if out.is_file():
        return json.loads(out.read_text())
    run = load_checkpoint(checkpoint, device=device)
    report = evaluation_report(run, load_scenes([held]), device=device)
    table = {**report.to_dict(), "text": report.render()}
    write_result(table, out)
    return table


#: The demo's measured split: train on the first part of the relations-decide file, test on the rest.
SHOWCASE = Split("relations", "unstack", ((3, "standard"),), ((3, "standard"),), "relprecond.tasks.showcase")


def _is_showcase(task: str, name: str) -> bool:
    return (task, name) == (SHOWCASE.task, SHOWCASE.name)


def _split(task: str, name: str) -> Split:
    return SHOWCASE if _is_showcase(task, name) else split_named(task, name)


@dataclass(frozen=True)
class TaskJob:
    """A task file and what is evaluated on it: its splits, and the plugins (None: every one asked for)."""

    task: str
    path: Path
    splits: tuple[str, ...]
    plugins: tuple[str, ...] | None = None


def plugin_names(config: ReproduceConfig, registry: PluginRegistry) -> list[str]:
    """The plugins a run evaluates: the run's own, else its preset's, else every registered one."""
    if config.plugins is not None:
        return list(config.plugins)
    if config.preset.plugins is not None:
        return list(config.preset.plugins)
    return sorted(registry.models)


def _make_tasks(folder: Path, preset: ReproducePreset, device: str, workers: int | None, progress: bool) -> list[TaskJob]:
    from relprecond.make import task_pool

    folder.mkdir(parents=True, exist_ok=True)
    generation = GenerationConfig(sensing=SensingConfig(device=device))
    with task_pool(device, workers) as pool:  # its processes start once, for every file made
        return _make_task_files(folder, preset, generation, pool, progress)


def _make_task_files(
    folder: Path, preset: ReproducePreset, generation: GenerationConfig, pool: TaskPool, progress: bool
) -> list[TaskJob]:
    from relprecond.make import TaskDatasetConfig, make_task
    from relprecond.schema import TASK_FORMAT
    from relprecond.tasks import Pool
    from relprecond.tasks.showcase import relations_decide_specs, write_specs
    from relsim.datasets.check import check_dataset

    jobs = []
    for task in SPLITS:
        splits = preset.splits.get(task) if preset.splits is not None else None
        if preset.splits is not None and not splits:
            continue
        path = folder / f"{task}.mcap"
        config = TaskDatasetConfig(task, preset_pools(task, preset.task_preset, splits=splits), generation)
        if not (path.is_file() and check_dataset(path, format=TASK_FORMAT).ok):
            with contextlib.closing(_Bar(progress, config.scenes, "scene", f"make-task {task}")) as bar:
                make_task(path, config, pool=pool, resume=path.exists(), progress=bar)
        jobs.append(TaskJob(task, path, tuple(splits) if splits is not None else tuple(SPLITS[task])))
    if preset.showcase_scenes:
        path = folder / "unstack-relations.mcap"
        if not (path.is_file() and check_dataset(path, format=TASK_FORMAT).ok):
            scenes = preset.showcase_scenes
            specs = write_specs(folder / "unstack-relations.jsonl", relations_decide_specs(scenes, train=scenes // 2))
            config = TaskDatasetConfig("unstack", (Pool(3, "standard", "test", 1),), generation)
            with contextlib.closing(_Bar(progress, scenes, "scene", "make-task unstack (relations decide)")) as bar:
                make_task(path, config, pool=pool, force=path.exists(), specs=specs, progress=bar)
        jobs.append(TaskJob("unstack", path, (SHOWCASE.name,), preset.showcase_plugins))
    return jobs


def baseline_result(baseline: Baseline, test: Sequence[TaskScene]) -> dict[str, Any]:
    """A trivial baseline's test predictions and scores, in the form of an evaluation result (one "seed")."""
    truth = np.array([s.label for s in test])
    result: dict[str, Any] = {"applicable": True, "detail": baseline.detail}
    for key in METRICS:
        result[key] = bootstrap_interval(truth, baseline.predicted[None], metric=key).to_dict()
    result["predictions"] = [
        {"seed": 0, "scene": s.index, "truth": bool(t), "predicted": bool(p)}
        for s, t, p in zip(test, truth, baseline.predicted, strict=True)
    ]
    return result


def paired_to_best(rows: dict[str, dict[str, Any] | None]) -> tuple[str | None, dict[str, Difference]]:
    """(the row with the best mean weighted F1, each other row's paired difference to it on the same test scenes)."""
    scored = {name: r for name, r in rows.items() if r is not None and r.get("applicable", True) and r.get("predictions")}
    if not scored:
        return None, {}
    best = max(scored, key=lambda name: scored[name]["weighted_f1"]["mean"])
    scenes, truth, reference = predictions_by_seed(scored[best])
    differences = {}
    for name, result in scored.items():
        if name == best:
            continue
        other_scenes, _, predicted = predictions_by_seed(result)
        if not np.array_equal(other_scenes, scenes):
            continue  # not the same test scenes: no paired comparison
        differences[name] = paired_difference(truth, predicted, reference)
    return best, differences


def _score(result: dict[str, Any] | None) -> str:
    if result is None:
        return "not run \\| not run"
    if not result.get("applicable", True):
        return "N/A \\| N/A"
    return f"{score_text(result['f1'])} \\| {score_text(result['weighted_f1'])}"


def _paper(value: tuple[float, float] | None, present: bool) -> str:
    if not present:
        return "-"
    return "N/A" if value is None else f"{value[0]:.3f} \\| {value[1]:.3f}"


def _difference(name: str, best: str | None, differences: dict[str, Difference]) -> str:
    if name == best:
        return "best"
    if name not in differences:
        return "-"
    d = differences[name]
    return f"{d.mean:+.3f} [{d.low:+.3f}, {d.high:+.3f}]" + (" **differs**" if d.significant else "")


def _in_short(
    folder: Path,
    preset: ReproducePreset,
    cells: dict[tuple[str, str, str], dict[str, dict[str, Any] | None]],
    summaries: dict[tuple[str, str, str], SplitSummary],
) -> list[str]:
    """The report's last lines: what was measured (each measured split's rows: wt-F1 and CI), what was
    only exercised, and where the report is."""
    lines, exercised = [], []
    for (task, name, tested_on), by_plugin in cells.items():
        where = f"{task} {name}" + (f" tested on {tested_on}" if tested_on else "")
        if not preset.measures and not _is_showcase(task, name):
            exercised.append(where)
            continue
        rows = {**by_plugin, **summaries.get((task, name, tested_on), SplitSummary({}, {})).baselines}
        scored = [
            f"{row} {r['weighted_f1']['mean']:.3f} [{r['weighted_f1']['low']:.3f}, {r['weighted_f1']['high']:.3f}]"
            for row, r in rows.items()
            if r is not None and r.get("applicable", True) and "low" in r["weighted_f1"]
        ]
        tests = next((r["test_scenes"] for r in by_plugin.values() if r and "test_scenes" in r), None)
        size = f" ({tests} test scenes)" if tests else ""
        lines.append(f"- measured, {where}{size}, wt-F1 [95 % CI]: " + "; ".join(scored))
    if exercised:
        lines.append(
            f"- exercised only (preset `{preset.name}`: pools of a few scenes, {preset.seeds} seed(s), short training; "
            f"these numbers measure nothing): {', '.join(exercised)}"
        )
    lines.append(f"- report: {folder / 'report.md'}")
    return lines


@dataclass
class SplitSummary:
    """What the report says of one split besides its cells: the trivial baselines' results and the share
    of its training and test scenes whose label each one-feature rule gives (exact objects)."""

    baselines: dict[str, dict[str, Any]]
    rule_share: dict[str, dict[str, float]]


def split_lines(
    task: str, split_name: str, by_plugin: dict[str, dict[str, Any] | None], summary: SplitSummary, *, tested_on: str = ""
) -> list[str]:
    """A split's section of the report: the rules' shares, then every row beside the paper's and the best
    (``tested_on``: the other task file the split's models were tested on; the paper has no number there)."""
    split = _split(task, split_name)
    paper = PAPER.get((task, split_name), {}) if not tested_on else {}
    where = f", tested on {tested_on}" if tested_on else ""
    lines = [f"## {task}: {split.describe()} ({TABLES.get((task, split_name), split.table)}){where}", ""]
    for part, shares in summary.rule_share.items():
        text = "; ".join(f"'{bit}' {share:.0%}" for bit, share in shares.items())
        lines += [f"Share of the {part} scenes whose label a one-feature rule gives (exact objects): {text}.", ""]
    # The paper's number stands beside our models; the trivial baselines have none.
    rows = {name: (result, _paper(paper.get(name), name in paper)) for name, result in by_plugin.items()}
    rows.update({f"*{name}* (trivial: {r['detail']})": (r, "-") for name, r in summary.baselines.items()})
    best, differences = paired_to_best({name: result for name, (result, _) in rows.items()})
    lines += [
        "| model | ours: F1 \\| wt-F1 | paper: F1 \\| wt-F1 | wt-F1 minus the best [95 % CI] |",
        "|---|---|---|---|",
    ]
    for name, (result, theirs) in rows.items():
        lines.append(f"| {name} | {_score(result)} | {theirs} | {_difference(name, best, differences)} |")
    return [*lines, ""]


def split_summary(train: Sequence[TaskScene], test: Sequence[TaskScene]) -> SplitSummary:
    """The trivial baselines of a split and its rules' shares."""
    label_names = task_generator(train[0].task).label_names
    return SplitSummary(
        {b.name: baseline_result(b, test) for b in trivial_baselines(train, test, label_names)},
        {"training": decided_shares(train), "test": decided_shares(test)},
    )


def write_report(
    folder: Path,
    preset: ReproducePreset,
    cells: dict[tuple[str, str, str], dict[str, dict[str, Any] | None]],
    summaries: dict[tuple[str, str, str], SplitSummary],
    encoder: dict[str, Any],
    seconds: dict[str, float],
    failures: dict[str, str],
) -> Path:
    """``report.md``: our numbers beside the paper's."""
    lines = [
        f"# Reproduction of Sharma & Kroemer (CoRL 2020), preset `{preset.name}`",
        "",
        f"Every cell: test F1 | weighted F1, mean +- standard deviation over {preset.seeds} seed(s) and the 95 % "
        f"bootstrap CI over test scenes and seeds, training scale `{preset.scale}`, hyper-parameters chosen by "
        f"{preset.folds}-fold cross-validation of the training split; the paper's number beside it. The last "
        "column is the paired bootstrap difference of weighted F1 to the split's best row on the same test "
        "scenes (**differs**: its 95 % CI excludes 0). `NAME@exact`: the model fed the exact objects' pair "
        "grids instead of the sensed ones (an oracle: it separates perception errors from the representation's); "
        "`NAME@LOSSES`: on an encoder trained with the loss preset LOSSES (Table 4). Task datasets: preset "
        f"`{preset.task_preset}` of `relprecond make-task` (synthetic scenes, physics or rules for the labels, a "
        "noisy 5-camera sensor for the voxels). The trivial baselines see the same sensed masks; *rule* is the "
        "best one-feature rule on the training split (`relprecond.rules`).",
        "",
    ]
    for (task, split_name, tested_on), by_plugin in cells.items():
        summary = summaries.get((task, split_name, tested_on), SplitSummary({}, {}))
        section = split_lines(task, split_name, by_plugin, summary, tested_on=tested_on)
        if _is_showcase(task, split_name):  # its own budget, not the preset's (ReproducePreset.showcase_*)
            seeds, folds, scale = preset.budget(showcase=True)
            line = f"This split's cells: {seeds} seed(s), training scale `{scale}`, {folds}-fold cross-validation."
            section[2:2] = [line, ""]
        lines += section
    lines += ["## The relation encoder on held-out pair scenes", "", "```", encoder.get("text", "not run"), "```", ""]
    tail = _in_short(folder, preset, cells, summaries)
    lines += [
        "## Wall time per stage",
        "",
        "Summed over the runs that worked on each stage, those stopped inside it included.",
        "",
    ]
    lines += ["| stage | seconds |", "|---|---|"]
    lines += [f"| {stage} | {value:.0f} |" for stage, value in seconds.items()]
    if failures:
        lines += ["", "## Cells that failed", ""] + [f"- {cell}: {message}" for cell, message in failures.items()]
    lines += ["", "## In short", "", *tail]
    report = folder / "report.md"
    with replace_when_complete(report) as stream:
        stream.write(("\n".join(lines) + "\n").encode())
    return report


def reproduce(folder: Path, config: ReproduceConfig, *, say: Callable[[str], None] = print, progress: bool = False) -> Path:
    """Run (or continue) the whole pipeline of ``config`` into ``folder``; returns the report's path.

    ``folder/config.json`` keeps ``config`` (``relprecond reproduce --config`` reads it). Every split of the
    test tasks' task is also tested on each of them. ``progress``: a bar over each stage's work."""
    folder.mkdir(parents=True, exist_ok=True)
    write_config(config, folder / "config.json")
    preset, device, workers, test_part = config.preset, config.device, config.workers, config.test_part
    stages = Stages(folder, say)
    pairs, held = folder / "pairs.mcap", folder / "pairs-held.mcap"
    stages.run("record pairs", lambda: _record(pairs, preset.pair_scenes, 0, device, workers, progress))
    stages.run("record held-out pairs", lambda: _record(held, preset.held_scenes, 1, device, workers, progress))
    checkpoint = stages.run("train encoder", lambda: _train_encoder(folder / "encoder", pairs, preset, device, progress))
    encoder = stages.run("evaluate encoder", lambda: _encoder_table(checkpoint, held, device))
    ablated = {
        losses: stages.run(
            f"train encoder ({losses})",
            functools.partial(_train_encoder, folder / f"encoder-{losses}", pairs, preset, device, progress, losses),
        )
        for losses in preset.ablations
    }
    files = stages.run("make tasks", lambda: _make_tasks(folder / "tasks", preset, device, workers, progress))
    registry = load_registry()
    names = plugin_names(config, registry)
    cells: dict[tuple[str, str, str], dict[str, dict[str, Any] | None]] = {}
    summaries: dict[tuple[str, str, str], SplitSummary] = {}
    failures: dict[str, str] = {}

    def evaluate_all() -> None:
        from relprecond.evaluate import task_of
        from relprecond.inputs import file_digest

        others = []  # (path, task, digest, scenes) of each test task
        pending: list[CellJob] = []
        places: dict[Path, tuple[str, str, str, str]] = {}  # a cell's result path -> (task, split, tested on, row)
        for other in config.test_tasks:
            metadata, scenes = read_task_file(other)
            kind = task_of(metadata, Path(other))
            if not any(job.task == kind for job in files):
                say(f"  {other} holds {kind} scenes; this preset evaluates no {kind} split: not tested on")
            others.append((Path(other), kind, file_digest(other), scenes))
        for job in files:
            task, path = job.task, job.path
            digest = file_digest(path)
            _, scenes = read_task_file(path)
            chosen = [name for name in names if job.plugins is None or name in job.plugins]
            for split_name in job.splits:
                split = _split(task, split_name)
                train = [s for s in scenes if split.is_train(s)]
                test = [s for s in scenes if split.is_test(s)]
                # (tested on, test task, its digest, its scenes)
                targets: list[tuple[str, Path | None, str, list[TaskScene]]] = [("", None, digest, test)]
                if not _is_showcase(task, split_name):
                    for other, kind, other_digest, other_scenes in others:
                        chosen_scenes = [s for s in other_scenes if test_part == "all" or split.is_test(s)]
                        if kind == task and chosen_scenes:
                            targets.append((str(other), other, other_digest, chosen_scenes))
                jobs = [(name, checkpoint, name, "sensed") for name in chosen]
                jobs += [(f"{name}@exact", checkpoint, name, "exact") for name in preset.oracle_plugins if name in chosen]
                ablation = preset.ablation_plugins.get(task, {}).get(split_name)
                jobs += [(f"{ablation}@{losses}", ablated[losses], ablation, "sensed") for losses in ablated if ablation in names]
                for tested_on, test_task, tested_digest, tested in targets:
                    summaries[(task, split_name, tested_on)] = split_summary(train, tested)
                    row = cells.setdefault((task, split_name, tested_on), {})
                    results = folder / "results" / task / split_name
                    if test_task is not None:
                        results = results / f"on-{test_task.stem}-{tested_digest[:12]}"
                    seeds, folds, scale = preset.budget(showcase=_is_showcase(task, split_name))
                    for label, encoder_path, plugin, source in jobs:
                        config_of_cell = EvalConfig(
                            plugin,
                            path,
                            split,
                            encoder_path,
                            tuple(range(seeds)),
                            folds=folds,
                            scale=scale,
                            grid_pool=preset.grid_pool,
                            relations=source,
                            device=cell_device(registry, plugin, device, host=config.host_cells),
                            test_task=test_task,
                            test_part=test_part if test_task is not None else "test",
                        )
                        row[label] = None  # its place in the table, filled when the cell ends
                        cell_job = CellJob(results / f"{label}.json", config_of_cell, tested_digest, digest)
                        places[cell_job.path] = (task, split_name, tested_on, label)
                        pending.append(cell_job)

        def ended(job: CellJob, result: dict[str, Any] | None, error: str | None) -> None:
            task, split_name, tested_on, label = places[job.path]
            say(f"  {task} {split_name} {label}" + (f" on {tested_on}" if tested_on else "") + (f": {error}" if error else ""))
            cells[(task, split_name, tested_on)][label] = result
            if error is not None:
                failures[f"{task} {split_name} {label} {tested_on}".strip()] = error

        run_cells(pending, processes=workers, registry=registry, relations_device=device, progress=progress, done=ended)

    stages.run("evaluate plugins", evaluate_all)
    return write_report(folder, preset, cells, summaries, encoder, stages.seconds, failures)
