"""``relprecond`` command line, one command per step of the pipeline.

``make-task`` generates a task dataset, ``info`` describes one and lists its damage (``--baselines``: trivial
baselines per split); ``eval`` scores a plugin on a split; ``train`` saves a fitted model (.relp) and
``predict`` answers with it; ``probe`` fits linear probes of relation features on task scenes' object
pairs; ``plugins`` lists the models; ``reproduce`` runs the whole pipeline into one folder. The flags of
``make-task``'s generation, ``eval``, ``train``, ``probe`` and ``reproduce`` are the fields of their configs
(:mod:`relprecond.config`, :class:`relprecond.tasks.GenerationConfig`; :mod:`relvox.options`).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from relvox.argtypes import bounded, device, folders_removed_if_refused, output_file, output_folder
from relvox.options import add_options, given_options, parse_config, replace_options

if TYPE_CHECKING:
    from relprecond.config import EvalConfig, MakeTaskConfig, ReproduceConfig

if TYPE_CHECKING:
    from relprecond.make import TaskDatasetConfig, TaskPool
    from relsim.datasets.reader import DamagedPart

_non_negative_int = bounded(int, minimum=0)


def build_parser() -> argparse.ArgumentParser:
    from relprecond.config import REPRODUCE_PRESETS, EvalConfig, MakeTaskConfig, ProbeConfig, ReproduceConfig
    from relprecond.splits import PRESET_SIZES
    from relprecond.tasks import TASKS

    parser = argparse.ArgumentParser(prog="relprecond", description="Skill preconditions from object relations.")
    commands = parser.add_subparsers(dest="command", required=True)
    make = commands.add_parser(
        "make-task", help="generate a task dataset (sweep, cut, unstack): physics or rules label, a noisy sensor sees"
    )
    make.add_argument("task", nargs="?", choices=sorted(TASKS), help="the task (with --preset: only its file)")
    target = make.add_mutually_exclusive_group(required=True)
    target.add_argument("--out", type=Path, help="the dataset to write (.mcap); missing folders are made")
    target.add_argument("--out-dir", type=Path, help="with --preset: one dataset per task into this folder (made if missing)")
    make.add_argument("--preset", choices=tuple(PRESET_SIZES), help="every pool of the paper's splits, for every task")
    make.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="start from a task file that --counts made (its task, pools and generation) or a saved config (JSON); "
        "flags given override it",
    )
    add_options(make, MakeTaskConfig, config_file=False)
    make.add_argument("--scenes-from", type=Path, help="label and sense the explicit scenes of this JSON-lines file")
    state = make.add_mutually_exclusive_group()
    state.add_argument("--resume", action="store_true", help="continue an interrupted run of the same settings")
    state.add_argument("--force", action="store_true", help="overwrite an existing file")
    _add_no_progress(make)
    info = commands.add_parser("info", help="task, class balance per pool, sensor settings; trivial baselines per split")
    info.add_argument("file", type=Path)
    info.add_argument(
        "--baselines",
        action="store_true",
        help="also the trivial baselines per split (majority class, one-feature rule, logistic regression) "
        "and the share of each pool that the task's one-feature rule decides",
    )
    evaluate = commands.add_parser("eval", help="train a plugin's model on a split and score it on the split's test scenes")
    _add_eval_config(evaluate)
    add_options(evaluate, EvalConfig, config_file=False)
    evaluate.add_argument("--out", type=Path, help="write the result (scores, predictions, fingerprints, config) as JSON here")
    _add_no_progress(evaluate)
    fit = commands.add_parser("train", help="fit a plugin's model on a split's training scenes and save it (.relp)")
    _add_eval_config(fit)
    add_options(fit, EvalConfig, skip=_EVAL_ONLY, config_file=False)
    fit.add_argument("--out", type=Path, required=True, help="the model file to write (.relp); missing folders are made")
    _add_no_progress(fit)
    predict = commands.add_parser("predict", help="a saved model's probability and answer for every scene of a task file")
    predict.add_argument("--model", type=Path, required=True, help="a model of `relprecond train` (.relp)")
    predict.add_argument("--task", type=Path, required=True, help="a task file of the model's task (make-task, --scenes-from)")
    predict.add_argument("--encoder", type=Path, help="the model's encoder checkpoint (default: the one its card names)")
    predict.add_argument("--seed", type=_non_negative_int, help="answer with this seed's model (default: the card's)")
    predict.add_argument("--device", type=device, default="cpu", help="torch device: cpu or cuda:N (default cpu)")
    predict.add_argument("--out", type=Path, help="write the predictions as JSON here (`relviz replay TASK --predictions`)")
    _add_no_progress(predict)
    probe = commands.add_parser(
        "probe", help="linear probes of relation features (learned, untrained, DiscreteRel, centroids) on task scenes' pairs"
    )
    probe.add_argument(
        "--config",
        type=Path,
        metavar="FILE.json",
        help="start from this config: a saved one, or the config of a probe result (`relprecond probe --out`); "
        "flags given override it",
    )
    add_options(probe, ProbeConfig, config_file=False)
    probe.add_argument("--out", type=Path, help="write the result as JSON here and its table as Markdown beside it (.md)")
    _add_no_progress(probe)
    commands.add_parser(
        "plugins", help="list the plugins (built-in, or their distribution and version) and their models' names and inputs"
    )
    reproduce_parser = commands.add_parser(
        "reproduce", help="the whole pipeline: pairs, encoder, tasks, every plugin on every split, a report beside the paper's"
    )
    reproduce_parser.add_argument(
        "--preset", choices=tuple(REPRODUCE_PRESETS), help="how big (default demo; not with --config, which holds its own)"
    )
    reproduce_parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE.json",
        help="rerun the config.json of an earlier run (its preset and options); flags given override it",
    )
    reproduce_parser.add_argument(
        "--out", type=Path, required=True, help="the folder of everything it makes, created if missing (resumes what is there)"
    )
    add_options(reproduce_parser, ReproduceConfig, config_file=False)
    _add_no_progress(reproduce_parser)
    return parser


#: The options of an evaluation that ``train`` has not: it reads the training split only.
_EVAL_ONLY = ("test_task", "test_part")


def _add_eval_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE.json",
        help="start from this config: a saved one, or the config of an eval result (`relprecond eval --out`); "
        "flags given override it",
    )


def _add_no_progress(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _configs(args: argparse.Namespace) -> tuple[list[tuple[Path, TaskDatasetConfig]], int | None]:
    """(output path, TaskDatasetConfig) of every dataset the command asks for, and the worker processes."""
    from relprecond.config import MakeTaskConfig
    from relprecond.make import TaskDatasetConfig
    from relprecond.splits import preset_pools
    from relprecond.tasks import TASKS, Pool

    task, options = _make_task_options(args)
    pool_flags = [f"--{name}" for name in ("counts", "scenes", "family", "part") if name in given_options(MakeTaskConfig, args)]
    if args.preset is not None:
        if args.out_dir is None:
            raise ValueError("--preset writes one dataset per task: give --out-dir, not --out")
        if pool_flags or args.scenes_from:
            given = ", ".join([*pool_flags, *(["--scenes-from"] if args.scenes_from else [])])
            raise ValueError(f"--preset defines the pools itself: leave out {given}")
        output_folder(args.out_dir, flag="--out-dir")
        tasks = [task] if task else list(TASKS)
        configs = [
            (args.out_dir / f"{task}.mcap", TaskDatasetConfig(task, preset_pools(task, args.preset), options.generation))
            for task in tasks
        ]
        return configs, options.workers
    if task is None:
        raise ValueError("name the task (sweep, cut or unstack), or give --preset")
    if args.out is None:
        raise ValueError("--out-dir goes with --preset; give --out FILE.mcap")
    if args.scenes_from is not None:
        if options.counts:
            raise ValueError("--scenes-from gives the scenes: leave out --counts")
        pools: tuple[Pool, ...] = (Pool(0, options.family, options.part, 1),)  # replaced by the specs' own
    else:
        if not options.counts:
            raise ValueError("give --counts (e.g. --counts 3 4), --scenes-from or --preset")
        pools = options.pools()
    config = TaskDatasetConfig(task, pools, options.generation)
    return [(output_file(args.out, flag="--out"), config)], options.workers


def _make_task_options(args: argparse.Namespace) -> tuple[str | None, MakeTaskConfig]:
    """The task and options of ``make-task``: ``--config`` (a task file or a saved config), else the defaults,
    with the task and the flags given in place of theirs."""
    from relprecond.config import MakeTaskConfig
    from relsim.datasets.scan import MAGIC

    if args.config is None:
        return args.task, parse_config(MakeTaskConfig, args)
    try:
        with open(args.config, "rb") as stream:
            is_task_file = stream.read(len(MAGIC)) == MAGIC
    except OSError:
        is_task_file = False  # read_config says why it cannot be read
    if not is_task_file:
        return args.task, parse_config(MakeTaskConfig, args)
    if args.preset is not None or args.scenes_from is not None:
        leave = "--preset" if args.preset is not None else "--scenes-from"
        raise ValueError(f"--config {args.config} gives the pools of a --counts run: leave out {leave}")
    task, saved = _options_of_task_file(args.config)
    if args.task is not None and args.task != task:
        raise ValueError(f"--config {args.config} is a {task} task file: leave out the task {args.task} or name {task}")
    return task, replace_options(saved, given_options(MakeTaskConfig, args))


def _options_of_task_file(path: Path) -> tuple[str, MakeTaskConfig]:
    """The task and the ``make-task`` options that made the task file ``path`` (one of ``--counts``)."""
    from relprecond.config import MakeTaskConfig
    from relprecond.make import TaskDatasetConfig
    from relprecond.schema import TASK_FORMAT
    from relsim.datasets.format import DatasetRecoveredWarning
    from relsim.datasets.shards import open_dataset

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetRecoveredWarning)  # its config is whole in a damaged file too
        with open_dataset(path, format=TASK_FORMAT) as reader:
            metadata, identity = dict(reader.metadata), reader.config
    try:
        config = TaskDatasetConfig.from_identity(identity)
    except ValueError as error:
        raise ValueError(f"--config {path}: {error}") from None
    pools = config.pools
    if metadata.get("scenes_from_sha256") or len({(p.scenes, p.family, p.part) for p in pools}) > 1:
        how = "made by --scenes-from" if metadata.get("scenes_from_sha256") else "its pools differ in size, family or part"
        raise ValueError(f"--config {path}: {how}, which --counts cannot repeat; rerun it the way it was made")
    first = pools[0]
    counts = tuple(pool.count for pool in pools)
    return config.task, MakeTaskConfig(
        counts=counts, scenes=first.scenes, family=first.family, part=first.part, generation=config.generation
    )


def run_make(args: argparse.Namespace) -> int:
    from relprecond.make import task_pool

    configs, workers = _configs(args)
    if len(configs) == 1:
        return _make_files(args, configs, workers=workers, pool=None)
    # --preset: the files share one pool of processes, started once
    try:
        with task_pool(configs[0][1].generation.sensing.device, workers) as pool:
            return _make_files(args, configs, workers=None, pool=pool)
    except KeyboardInterrupt:  # a second Ctrl-C while the pool winds down
        print("\nrelprecond: interrupted; the finished batches are kept; rerun with --resume", file=sys.stderr)
        return 130


def _make_files(
    args: argparse.Namespace,
    configs: list[tuple[Path, TaskDatasetConfig]],
    *,
    workers: int | None,
    pool: TaskPool | None,
) -> int:
    """``make-task``'s files, one after another, each with its summary."""
    from relprecond.make import PHASES, make_task
    from relsim.batches import phase_seconds

    for path, config in configs:
        bar = None
        if not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(total=config.scenes, unit="scene", desc=f"make-task {config.task}", dynamic_ncols=True)

        def progress(done: int, total: int, counters: dict[str, int], bar=bar) -> None:
            if bar is not None:
                bar.n = done
                bar.set_postfix_str(f"{counters.get('candidates', 0)} candidates")
                bar.refresh()

        try:
            result = make_task(
                path,
                config,
                workers=workers,
                pool=pool,
                resume=args.resume,
                force=args.force,
                specs=args.scenes_from,
                progress=progress,
            )
        except KeyboardInterrupt:
            print(f"\nrelprecond: interrupted; the finished batches are in {path}; rerun with --resume", file=sys.stderr)
            return 130
        finally:
            if bar is not None:
                bar.close()
        counters = result.counters
        print(
            f"wrote {result.path}: {result.scenes} {config.task} scenes ({result.computed} made, "
            f"{result.scenes - result.computed} kept) in {result.seconds:.1f} s; {counters.get('positive', 0)} of "
            f"{result.computed} positive; {counters.get('candidates', 0)} candidates, {counters.get('unsettled', 0)} "
            f"did not settle, {counters.get('label_misses', 0)} scenes missed their target label"
        )
        if result.computed:
            phases = phase_seconds(counters, PHASES)
            print("time by phase (s, summed over processes): " + ", ".join(f"{k} {v:.1f}" for k, v in phases.items()))
    return 0


def read_task_scenes(path: Path) -> tuple[dict[str, str], list, list[DamagedPart]]:
    """(metadata, scenes, damaged parts) of a task dataset; a damaged file is read up to the damage, with a warning."""
    from relprecond.schema import TASK_FORMAT
    from relsim.datasets.format import DatasetRecoveredWarning
    from relsim.datasets.shards import open_dataset

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DatasetRecoveredWarning)
        with open_dataset(path, format=TASK_FORMAT) as reader:
            scenes = list(reader)
            metadata, damaged = dict(reader.metadata), list(reader.damaged)
    for warning in caught:
        print(f"relprecond: warning: {warning.message}", file=sys.stderr)
    return metadata, scenes, damaged


def _pools_of(scenes: Sequence) -> dict[tuple[str, str, int], list]:
    """The scenes of each (part, family, count) pool."""
    pools = collections.defaultdict(list)
    for scene in scenes:
        pools[(scene.part, scene.family, scene.count)].append(scene)
    return dict(pools)


def run_info(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from relprecond.make import class_balance
    from relprecond.splits import SPLITS
    from relprecond.tasks import task_generator
    from relprecond.trivial import trivial_baselines

    metadata, scenes, damaged = read_task_scenes(args.file)
    config = json.loads(metadata["config"])
    task = config["task"]
    state = " [recovered: incomplete or damaged]" if damaged else ""
    print(
        f"file: {args.file} ({args.file.stat().st_size:,} bytes){state}, {metadata.get('schema')}, "
        f"written by {metadata.get('writer')}"
    )
    for damage in damaged:
        print(f"  damaged: {damage.describe()}")
    print(f"task: {task}; scenes: {len(scenes)} of {config['scenes']}; {class_balance([s.label for s in scenes])}")
    print(f"source revision: {metadata.get('source_revision')}")
    groups = {pool: [s.label for s in chosen] for pool, chosen in _pools_of(scenes).items()}
    noun = "distractors" if task == "cut" else "objects"
    for (part, family, count), labels in sorted(groups.items()):
        print(f"  {part:>5} {family:<9} {count} {noun}: {len(labels):>3} scenes, {class_balance(labels)}")
    if scenes:
        grid = scenes[0].grid
        print(f"sensor: {json.dumps(scenes[0].sensor)} (seed per scene); grid {grid.shape} at {grid.voxel_size} m")
    generation = config["generation"]
    print(
        f"generation: seed {generation['seed']}, settle {generation['settle_time']} s within {generation['settle_threshold']} m, "
        f"up to {generation['max_attempts']} candidates per scene"
    )
    if args.baselines:
        from relprecond.rules import decided_shares
        from relprecond.stats import f1_scores

        label_names = task_generator(task).label_names
        print("share of each pool's scenes whose label each one-feature rule gives (exact objects; the first is the audit's):")
        for (part, family, count), chosen in sorted(_pools_of(scenes).items()):
            shares = ", ".join(f"{name} {share:.3f}" for name, share in decided_shares(chosen).items())
            print(f"  {part:>5} {family:<9} {count} {noun}: {shares}")
        print("trivial baselines (test F1 / weighted F1):")
        for split in SPLITS.get(task, {}).values():
            train = [s for s in scenes if split.is_train(s)]
            test = [s for s in scenes if split.is_test(s)]
            if not train or not test:
                print(f"  {split.name:<9} {split.describe()}: not in this file")
                continue
            truth = np.array([s.label for s in test])
            parts = []
            for baseline in trivial_baselines(train, test, label_names):
                f1, weighted = f1_scores(truth, baseline.predicted)
                parts.append(f"{baseline.name} ({baseline.detail}) {f1:.3f} / {weighted:.3f}")
            sizes = f"{len(train)} / {len(test)} scenes, test {class_balance([s.label for s in test])}"
            print(f"  {split.name:<9} {split.describe()} ({sizes}):\n    " + "\n    ".join(parts))
    return 0


def _check_out(path: Path | None) -> None:
    if path is not None:
        output_file(path, flag="--out")


def _check_device(device: str) -> None:
    if device != "cpu":
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"--device {device}: CUDA is not available here")


def _eval_config(args: argparse.Namespace, *, skip: Sequence[str] = ()) -> EvalConfig:
    """The config of ``eval`` (``train``: ``skip`` its options that only evaluations have): ``--config`` (its
    test task left out for ``train``), else the defaults, with the flags given in place of their values."""
    from relprecond.config import EvalConfig, read_eval_config

    if args.config is None:
        config = parse_config(EvalConfig, args, skip=skip)
    else:
        config = replace_options(read_eval_config(args.config), given_options(EvalConfig, args, skip=skip))
        if skip:
            config = dataclasses.replace(config, test_task=None, test_part="test")
    _check_device(config.device)
    _check_out(args.out)
    return config


def run_eval(args: argparse.Namespace) -> int:
    from relprecond.evaluate import evaluate_plugin, format_table, write_result

    config = _eval_config(args)
    if config.test_task is None and config.test_part != "test":
        raise ValueError("--test-part goes with --test-task")
    result = evaluate_plugin(config, progress=not args.no_progress)
    print(format_table([result]))
    if args.out is not None:
        write_result(result, args.out)
        print(f"wrote {args.out}")
    return 0


def run_train(args: argparse.Namespace) -> int:
    from relprecond.precondition import train_precondition

    config = _eval_config(args, skip=_EVAL_ONLY)
    precondition = train_precondition(config, progress=not args.no_progress)
    precondition.save(args.out)
    print(f"wrote {args.out}: {precondition.describe()}")
    for entry in precondition.card["seeds"]:
        print(
            f"  seed {entry['seed']}: training log loss {entry['train_log_loss']:.4f}, F1 {entry['train_f1']:.3f}, "
            f"wt-F1 {entry['train_weighted_f1']:.3f}"
        )
    return 0


def run_predict(args: argparse.Namespace) -> int:
    from relprecond.evaluate import write_result
    from relprecond.predict import predict_task_file, prediction_lines

    _check_device(args.device)
    _check_out(args.out)
    result = predict_task_file(
        args.model, args.task, encoder=args.encoder, seed=args.seed, device=args.device, progress=not args.no_progress
    )
    print("\n".join(prediction_lines(result)))
    if args.out is not None:
        write_result(result, args.out)
        print(f"wrote {args.out}")
    return 0


def run_probe(args: argparse.Namespace) -> int:
    from relprecond.config import ProbeConfig, read_probe_config
    from relprecond.probe import probe_markdown, probe_task_files, write_probe

    if args.config is None:
        config = parse_config(ProbeConfig, args)
    else:
        config = replace_options(read_probe_config(args.config), given_options(ProbeConfig, args))
    _check_device(config.device)
    _check_out(args.out)
    result = probe_task_files(config, progress=not args.no_progress)
    print(probe_markdown(result))
    if args.out is not None:
        markdown = write_probe(result, args.out)
        print(f"wrote {args.out} and {markdown}")
    return 0


def _table(rows: Sequence[tuple[str, ...]]) -> list[str]:
    """Rows as left-aligned columns (the last one as it is)."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    return ["  ".join([*(cell.ljust(width) for cell, width in zip(row, widths, strict=False)), row[-1]]) for row in rows]


def run_plugins(args: argparse.Namespace) -> int:
    from relprecond.plugins import load_registry

    registry = load_registry()
    origins = registry.plugin_origins()
    plugins = [("plugin", "distribution")]
    plugins += [(name, "built-in" if dist is None else " ".join(dist)) for name, dist in origins.items()]
    models = [("model", "plugin", "consumes", "tasks", "description")]
    for model in sorted(registry.models.values(), key=lambda m: m.name):
        tasks = "all" if model.tasks is None else ",".join(sorted(model.tasks))
        models.append((model.name, model.source, ",".join(sorted(model.consumes)) or "-", tasks, model.description))
    print("\n".join([*_table(plugins), "", *_table(models)]))
    for message in [*registry.failures.values(), *registry.conflicts.values()]:
        print(f"relprecond: warning: {message}", file=sys.stderr)
    return 0


def reproduce_config(args: argparse.Namespace) -> ReproduceConfig:
    """The config of ``reproduce``: ``--config`` or ``--preset`` (default demo), with the flags given in place
    of their values."""
    from relprecond.config import REPRODUCE_PRESETS, ReproduceConfig

    if args.config is not None and args.preset is not None:
        raise ValueError("--config holds its preset: leave out --preset")
    if args.config is not None:
        return parse_config(ReproduceConfig, args)
    return parse_config(ReproduceConfig, args, base=ReproduceConfig(preset=REPRODUCE_PRESETS[args.preset or "demo"]))


def run_reproduce(args: argparse.Namespace) -> int:
    from relprecond.reproduce import reproduce

    config = reproduce_config(args)
    if args.out.exists() and not args.out.is_dir():
        raise ValueError(f"--out: {args.out} exists and is not a folder")
    if config.plugins:
        from relprecond.plugins import load_registry

        registry = load_registry()
        for name in config.plugins:
            registry.get(name)  # unknown names fail now, with the known ones, not after hours of work
    from relprecond.evaluate import read_task_file

    for path in config.test_tasks:
        read_task_file(path)  # a missing, damaged or foreign file fails now, not after hours of work
    output_folder(args.out, flag="--out")
    report = reproduce(args.out, config, progress=not args.no_progress)
    print(report.read_text())
    print(f"wrote {report}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    commands = {
        "make-task": run_make,
        "info": run_info,
        "eval": run_eval,
        "train": run_train,
        "predict": run_predict,
        "probe": run_probe,
        "plugins": run_plugins,
        "reproduce": run_reproduce,
    }
    try:
        with folders_removed_if_refused():
            return commands[args.command](args)
    except ValueError as error:
        print(f"relprecond: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
