"""``relviz`` command line: ``replay`` any file of the workspace, ``embeddings``, ``raw`` MCAP conversion, ``screenshot``."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from relviz.detect import Detected, detect, refuse_not_yet
from relviz.pairs import PairViewConfig
from relviz.raw import CONVERT_TIMEOUT
from relviz.recording import Output, Recording, recording_id
from relviz.screenshot import ScreenshotConfig
from relviz.selection import parse_selection
from relvox.argtypes import bounded, device, folders_removed_if_refused
from relvox.options import add_options, given_options, parse_config, replace_options

if TYPE_CHECKING:
    from relviz.embeddings import EmbeddingTable

DEFAULT_PAIR_SCENES = "0:50"
DEFAULT_TASK_SCENES = "0:50"
DEFAULT_EMBEDDING_SCENES = "0:"


def _add_output(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("output (choose one)")
    choice = group.add_mutually_exclusive_group(required=True)
    choice.add_argument("--save", type=Path, metavar="OUT.rrd", help="write an .rrd file (no display needed)")
    choice.add_argument(
        "--serve-web", action="store_true", help="serve the web viewer (HTTP --web-port, data on gRPC --grpc-port) until Ctrl-C"
    )
    choice.add_argument("--spawn", action="store_true", help="open the native viewer on this machine (needs a display)")
    add_options(group, Output, config_file=False)  # type: ignore[arg-type]  # an argument group adds arguments as a parser does


def _add_scenes(parser: argparse.ArgumentParser, default: str) -> None:
    parser.add_argument(
        "--scenes",
        default=None,
        metavar="SPEC",
        help=f"scene indices: 7, 0:50, 0:1000:10, 3,8,20:25 (default {default})",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="relviz", description="Rerun views of relsim datasets, relembed runs and embeddings.")
    commands = parser.add_subparsers(dest="command", required=True)

    replay = commands.add_parser(
        "replay",
        help="show a file: relsim pairs .mcap, relprecond task .mcap (with --predictions: eval results), relembed "
        "checkpoint.pt / run folder / log.jsonl, embeddings .npz",
    )
    replay.add_argument("file", type=Path)
    replay.add_argument(
        "--predictions",
        type=Path,
        nargs="+",
        action="extend",
        metavar="RESULTS.json",
        help="relprecond eval results (`relprecond eval --out`) of the task file: each test scene coloured by whether "
        "each plugin was right, per plugin and split",
    )
    _add_scenes(replay, f"{DEFAULT_PAIR_SCENES} for datasets, the predicted scenes with --predictions, all for embeddings")
    add_options(replay, PairViewConfig, config_file=False)
    replay.add_argument("--allow-damaged", action="store_true", help="show the intact scenes of a damaged or unfinished dataset")
    replay.add_argument("--data", type=Path, nargs="+", help="datasets of an embeddings .npz (default: the shards it names)")
    replay.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_output(replay)

    embeddings = commands.add_parser("embeddings", help="3-D PCA of relation embeddings, coloured by effects")
    source = embeddings.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path, help="a relembed checkpoint: embed --data with its encoder")
    source.add_argument("--embeddings", type=Path, metavar="EMB.npz", help="`relembed embed` output")
    embeddings.add_argument("--data", type=Path, nargs="+", help="relsim datasets (required with --checkpoint)")
    _add_scenes(embeddings, "all")
    embeddings.add_argument("--device", type=device, default="cpu", help="torch device: cpu or cuda:N (with --checkpoint)")
    embeddings.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_output(embeddings)

    raw = commands.add_parser("raw", help="a relsim .mcap as Rerun's own MCAP importer reads it (rerun mcap convert, checked)")
    raw.add_argument("file", type=Path)
    raw.add_argument("--save", type=Path, required=True, metavar="OUT.rrd")
    raw.add_argument(
        "--timeout",
        type=bounded(float, minimum=1),
        default=CONVERT_TIMEOUT,
        help=f"seconds before the converter is stopped (default {CONVERT_TIMEOUT:g})",
    )

    shot = commands.add_parser("screenshot", help="PNG of a saved .rrd in the headless viewer (needs Vulkan, no display)")
    shot.add_argument("file", type=Path, metavar="FILE.rrd")
    shot.add_argument("out", type=Path, metavar="OUT.png")
    add_options(shot, ScreenshotConfig, config_file=False)
    return parser


def _output(args: argparse.Namespace) -> Output:
    chosen = Output(save=args.save, serve_web=args.serve_web, spawn=args.spawn)
    return replace_options(chosen, given_options(Output, args))


def _report(output: Output, what: str) -> None:
    if output.save is not None:
        print(f"relviz: wrote {output.save}: {what}", flush=True)
    else:
        print(f"relviz: logged {what}", flush=True)


def _prediction_files(args: argparse.Namespace, detected: Detected) -> list[Path]:
    """The --predictions files, each checked to be a relprecond eval result; refused beside a file that is no task dataset."""
    paths = list(args.predictions or [])
    if paths and detected.kind not in ("task", "predictions"):
        raise ValueError(
            f"--predictions goes with the relprecond task dataset it was evaluated on; {detected.path} is a {detected.kind} file"
        )
    for path in paths:
        kind = detect(path).kind
        if kind != "predictions":
            raise ValueError(f"--predictions {path} is not a relprecond evaluation result (it is a {kind} file)")
    return paths


def _task_file_of(result: Path) -> Path:
    """The task file a result names (task_file.path, as given or beside the result), for `relviz replay RESULT.json`."""
    import json

    try:
        named = json.loads(result.read_text()).get("task_file", {}).get("path")
    except (OSError, ValueError, AttributeError):
        named = None
    named = named if isinstance(named, str) and named else None
    candidates = [Path(named), result.parent / named, result.parent / Path(named).name] if named else []
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    where = f" (it names {named}, which is not here)" if named else ""
    raise ValueError(
        f"{result} is a relprecond evaluation result; give the task file it was evaluated on{where}: "
        f"relviz replay TASK.mcap --predictions {result}"
    )


def run_tasks(args: argparse.Namespace, task_file: Path, prediction_files: list[Path]) -> int:
    from relviz.selection import SceneSelection, choose_scenes
    from relviz.tasks import APPLICATION, TaskViewConfig, log_tasks, open_task_file, tasks_blueprint

    config = TaskViewConfig(voxels=parse_config(PairViewConfig, args).voxels.style)
    output = _output(args)
    with open_task_file(task_file, allow_damaged=args.allow_damaged) as reader:
        results, overlay = [], None
        application, kind, blueprint = APPLICATION, "tasks", tasks_blueprint()
        if prediction_files:
            from relviz import predictions

            results = predictions.load_results(prediction_files, task_file, reader)
            overlay = predictions.PredictionOverlay(results)
            application, kind, blueprint = predictions.APPLICATION, "predictions", predictions.predictions_blueprint(results)
            for result in results:
                if not result.by_scene:
                    why = "it does not apply to this task" if not result.applicable else "it holds no predictions"
                    print(f"relviz: warning: {result.path}: {result.name} predicted no scene ({why})", flush=True)
        predicted = predictions.predicted_scenes(results) if results else []
        if args.scenes is None and predicted:
            selection = SceneSelection("(the predicted scenes)", tuple(range(i, i + 1) for i in predicted))
        else:
            selection = parse_selection(args.scenes or DEFAULT_TASK_SCENES)
        chosen = choose_scenes(reader, selection)
        if results and not set(chosen) & set(predicted):
            print(f"relviz: warning: --scenes {selection.text} selects none of the predicted (test) scenes", flush=True)
        options = {"scenes": chosen, "voxels": config.voxels, "allow_damaged": args.allow_damaged}
        rid = recording_id(kind, [task_file, *prediction_files], options)
        name = f"{task_file.name} scenes {selection.text}" + (f" with {len(results)} results" if results else "")
        with Recording(application, rid, output, blueprint, name=name) as stream:
            if overlay is not None:
                overlay.log_static(stream)
            summary = log_tasks(
                stream,
                reader,
                chosen,
                selection,
                config,
                overlay=overlay,
                skip_damaged=args.allow_damaged,
                progress=not args.no_progress,
            )
    what = (
        f"{len(summary.scenes)} {summary.task} scenes ({summary.positive} with the precondition), {summary.objects} objects, "
        f"{summary.voxels} sensed voxels"
    )
    if overlay is not None:
        scores = ", ".join(f"{name} right in {overlay.right[name]} of {count}" for name, count in overlay.shown.items())
        what += f"; predictions (scenes right in every seed): {scores}"
    for skipped in summary.skipped:
        print(f"relviz: warning: left out {skipped}", flush=True)
    if summary.skipped:
        what += f"; left out {len(summary.skipped)} damaged scenes"
    _report(output, what)
    return 0


def run_pairs(args: argparse.Namespace, detected: Detected) -> int:
    from relviz.pairs import APPLICATION, choose_scenes, log_pairs, open_pairs, pairs_blueprint

    selection = parse_selection(args.scenes or DEFAULT_PAIR_SCENES)
    config = parse_config(PairViewConfig, args)
    voxels = config.voxels
    output = _output(args)
    with open_pairs(detected.path, allow_damaged=args.allow_damaged) as reader:
        chosen = choose_scenes(reader, selection)
        options = {
            "scenes": chosen,
            "voxels": dataclasses.asdict(voxels),
            "trajectories": config.trajectories,
            "allow_damaged": args.allow_damaged,
        }
        rid = recording_id("pairs", [detected.path], options)
        with Recording(
            APPLICATION, rid, output, pairs_blueprint(), name=f"{detected.path.name} scenes {selection.text}"
        ) as stream:
            summary = log_pairs(stream, reader, selection, config, skip_damaged=args.allow_damaged, progress=not args.no_progress)
    what = f"{len(summary.scenes)} scenes, {summary.actions} actions, {summary.samples} trajectory samples"
    for skipped in summary.skipped:
        print(f"relviz: warning: left out {skipped}", flush=True)
    if summary.skipped:
        what += f"; left out {len(summary.skipped)} damaged scenes"
    _report(output, what)
    return 0


def run_training(args: argparse.Namespace, detected: Detected) -> int:
    from relviz.training import APPLICATION, load_checkpoint_run, load_log, log_training, metric_groups, training_blueprint

    run = load_checkpoint_run(detected.path) if detected.kind == "checkpoint" else load_log(detected.path)
    groups = metric_groups(run)
    output = _output(args)
    rid = recording_id("training", [detected.path], {})
    with Recording(APPLICATION, rid, output, training_blueprint(groups), name=str(detected.path)) as stream:
        log_training(stream, run)
    _report(output, f"{len(run.history)} epochs, {sum(len(v) for v in groups.values())} metrics")
    return 0


def _show_embeddings(table: EmbeddingTable, output: Output, selection_text: str, progress: bool) -> int:
    from relviz.embeddings import APPLICATION, embeddings_blueprint, log_embeddings, project

    coords, explained = project(table.embeddings)
    rid = recording_id("embeddings", table.files, {"scenes": table.sources})
    with Recording(APPLICATION, rid, output, embeddings_blueprint(), name=f"embeddings: {table.origin}") as stream:
        log_embeddings(stream, table, coords, explained, progress=progress)
    _report(output, f"{len(coords)} embeddings (--scenes {selection_text}), PCA explained variance {explained.sum():.3f}")
    return 0


def run_embeddings_file(args: argparse.Namespace, detected: Detected) -> int:
    from relviz.embeddings import from_npz

    selection = parse_selection(args.scenes or DEFAULT_EMBEDDING_SCENES)
    table = from_npz(detected.path, args.data, selection)
    return _show_embeddings(table, _output(args), selection.text, not args.no_progress)


def run_replay(args: argparse.Namespace) -> int:
    detected = detect(args.file)
    refuse_not_yet(detected)
    prediction_files = _prediction_files(args, detected)
    if detected.kind == "task":
        return run_tasks(args, detected.path, prediction_files)
    if detected.kind == "predictions":
        return run_tasks(args, _task_file_of(detected.path), [detected.path, *prediction_files])
    if detected.kind == "pairs":
        return run_pairs(args, detected)
    if detected.kind in ("checkpoint", "training-log"):
        return run_training(args, detected)
    return run_embeddings_file(args, detected)


def run_embeddings(args: argparse.Namespace) -> int:
    selection = parse_selection(args.scenes or DEFAULT_EMBEDDING_SCENES)
    if args.checkpoint is not None:
        from relviz.embeddings import from_checkpoint

        if not args.data:
            raise ValueError("--checkpoint needs --data: the relsim datasets to embed")
        for path in (args.checkpoint, *args.data):
            if not Path(path).exists():
                raise ValueError(f"{path} does not exist")
        table = from_checkpoint(args.checkpoint, args.data, selection, device=_device(args.device))
    else:
        from relviz.embeddings import from_npz

        if not args.embeddings.is_file():
            raise ValueError(f"{args.embeddings} does not exist")
        table = from_npz(args.embeddings, args.data, selection)
    return _show_embeddings(table, _output(args), selection.text, not args.no_progress)


def _device(text: str) -> str:
    if text == "cpu":
        return text
    import torch

    if not torch.cuda.is_available():
        raise ValueError(f"--device {text}: CUDA is not available here")
    return text


def run_raw(args: argparse.Namespace) -> int:
    from relviz.raw import convert_mcap

    detected = detect(args.file)
    if detected.kind != "pairs":
        refuse_not_yet(detected)
        raise ValueError(f"{args.file}: `relviz raw` converts relsim .mcap datasets; this is a {detected.kind} file")
    if args.save.suffix != ".rrd":
        raise ValueError(f"--save {args.save}: the file name must end in .rrd")
    result = convert_mcap(detected.path, args.save, timeout=args.timeout)
    print(f"relviz: wrote {result.path}: {result.scenes} scenes as Rerun's MCAP importer reads them", flush=True)
    return 0


def run_screenshot(args: argparse.Namespace) -> int:
    from relviz.screenshot import screenshot

    shot = screenshot(args.file, args.out, config=parse_config(ScreenshotConfig, args))
    where = f" at {shot.timeline}={shot.time}" if shot.timeline is not None else ""
    print(f"relviz: wrote {shot.path}{where}: {len(shot.views)} views", flush=True)
    for report in shot.reports:
        print(f"relviz: warning: {report}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handlers = {"replay": run_replay, "embeddings": run_embeddings, "raw": run_raw, "screenshot": run_screenshot}
    try:
        with folders_removed_if_refused():
            return handlers[args.command](args)
    except ValueError as error:
        print(f"relviz: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("relviz: interrupted (an --save file is not written)", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
