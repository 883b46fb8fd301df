"""``relsim`` command line: ``record`` a dataset, ``info`` about one, ``check`` one for damage."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from relsim.config import MAX_SCENES, MAX_WORLDS, ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
from relvox.argtypes import bounded

#: Most scenes per batch when --worlds is not given: enough worlds to amortise launches on each device.
DEFAULT_WORLDS = {"cpu": 1024, "cuda": 8192}
#: Batches a default CPU recording is cut into at least (when it has that many scenes), so that up to
#: this many worker processes share the work.
CPU_BATCHES = 16


def default_worlds(scenes: int, device: str) -> int:
    """Scenes per batch when --worlds is not given. The worlds are part of the config (the batches fix
    the file's chunks), so they depend only on the scene count and the device kind: never on this
    machine's cores or --workers, so the same command writes the same bytes anywhere and resumes anywhere."""
    if device != "cpu":
        return DEFAULT_WORLDS["cuda"]
    return max(1, min(DEFAULT_WORLDS["cpu"], math.ceil(scenes / CPU_BATCHES)))


_positive_int = bounded(int, minimum=1)
_non_negative_int = bounded(int, minimum=0)
_positive_float = bounded(float, minimum=0, exclusive_minimum=True)
_fraction = bounded(float, minimum=0, maximum=1)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="relsim", description="Pairwise object interactions, simulated in parallel, recorded to MCAP."
    )
    commands = parser.add_subparsers(dest="command", required=True)

    rec = commands.add_parser("record", help="simulate pair scenes and write them to an MCAP dataset")
    rec.add_argument("out", type=Path, help="the dataset to write (.mcap)")
    rec.add_argument(
        "--scenes", type=bounded(int, minimum=1, maximum=MAX_SCENES), default=1000, help="number of scenes (default 1000)"
    )
    rec.add_argument(
        "--seed", type=_non_negative_int, default=0, help="master seed; scene i depends only on (seed, i) (default 0)"
    )
    rec.add_argument("--device", default="cpu", help="cpu or cuda:N (default cpu)")
    rec.add_argument(
        "--worlds",
        type=bounded(int, minimum=1, maximum=MAX_WORLDS),
        help="scenes simulated together, one world each (default: 8192 on cuda; on cpu 1024, or fewer so that "
        f"there are {CPU_BATCHES} batches; never dependent on this machine, so that the file is the same everywhere)",
    )
    rec.add_argument(
        "--workers",
        type=_positive_int,
        help="worker processes: on cpu each simulates whole batches (default one per core); on cuda they sample "
        "and encode while the main process steps (default one per core but one)",
    )
    rec.add_argument("--actions", type=int, choices=(18, 26), default=18, help="directions: 18 (paper) or 26 (+ 3-D diagonals)")
    rec.add_argument("--no-adaptive", action="store_true", help="only fixed-magnitude actions (default: fixed and adaptive)")
    rec.add_argument(
        "--placement", choices=("mixed", "near", "uniform"), default="mixed", help="referrant placement (default mixed)"
    )
    rec.add_argument("--near-fraction", type=_fraction, default=0.7, help="share of near placements in mixed mode (default 0.7)")
    rec.add_argument(
        "--dt",
        type=_positive_float,
        default=0.004,
        help=f"time step [s] (default 0.004); the {PhysicsConfig.sample_period} s sample period must be a whole number of steps",
    )
    rec.add_argument("--move-time", type=_positive_float, default=0.5, help="duration of each action's motion [s] (default 0.5)")
    rec.add_argument("--hold-time", type=_positive_float, default=0.5, help="hold after the motion [s] (default 0.5)")
    rec.add_argument(
        "--trajectories",
        action="store_true",
        help=f"also record the referrant pose (anchor frame) every {PhysicsConfig.sample_period} s, the contact sample period",
    )
    rec.add_argument("--scenes-from", type=Path, help="simulate the scene specs of this JSON-lines file instead of sampling")
    state = rec.add_mutually_exclusive_group()
    state.add_argument("--resume", action="store_true", help="continue an interrupted recording of the same settings")
    state.add_argument("--force", action="store_true", help="overwrite an existing file")
    rec.add_argument("--no-progress", action="store_true", help="no progress bar")

    info = commands.add_parser("info", help="schema version, counts, config and effect statistics of a dataset")
    info.add_argument("file", type=Path)
    check = commands.add_parser("check", help="verify every record; say exactly what is damaged or missing")
    check.add_argument("file", type=Path)
    check.add_argument("--workers", type=int, default=0, help="processes decoding the scenes (default: one per core)")
    return parser


def _check_device(device: str) -> str:
    if device == "cpu":
        return "cpu"
    if not device.startswith("cuda"):
        raise ValueError(f"--device must be cpu or cuda:N, got {device!r}")
    from relsim.engine import warp_and_newton

    wp, _ = warp_and_newton()
    count = wp.get_cuda_device_count()
    index = int(device.split(":", 1)[1]) if ":" in device else 0
    if index >= count:
        raise ValueError(f"--device {device}: CUDA is not available here (warp sees {count} CUDA devices)")
    return f"cuda:{index}"


def _physics(args: argparse.Namespace) -> PhysicsConfig:
    try:
        return PhysicsConfig(dt=args.dt, move_time=args.move_time, hold_time=args.hold_time)
    except ValueError as error:
        raise ValueError(f"{error} (flags --dt, --move-time, --hold-time)") from None


def run_record(args: argparse.Namespace) -> int:
    from relsim.distributed import rank_device, shutdown, torchrun_launch
    from relsim.record import record, specs_digest
    from relsim.scenes import read_scene_specs

    launch = torchrun_launch()  # under torchrun: this rank writes its shard (relsim.datasets.manifest)
    device = _check_device(rank_device(args.device, launch))
    actions = ActionConfig(directions=args.actions, adaptive=not args.no_adaptive)
    explicit, digest = None, None
    if args.scenes_from is not None:
        explicit = read_scene_specs(args.scenes_from, actions=actions)
        digest = specs_digest(args.scenes_from)
    scenes = len(explicit) if explicit is not None else args.scenes
    worlds = args.worlds if args.worlds is not None else default_worlds(scenes, device)
    config = RecordConfig(
        scenes=scenes,
        seed=args.seed,
        worlds=worlds,
        scene=SceneConfig(placement=args.placement, near_fraction=args.near_fraction),
        actions=actions,
        physics=_physics(args),
        trajectories=args.trajectories,
    )
    bar = None
    main_rank = launch is None or launch.is_main
    if not args.no_progress and main_rank:
        from tqdm import tqdm

        from relsim.datasets.manifest import batches_span, split_batches

        shown = config.scenes if launch is None else len(batches_span(split_batches(config.batches(), launch.ranks)[0]))
        desc = "relsim record" if launch is None else f"relsim record (rank 0 of {launch.ranks})"
        bar = tqdm(total=shown, unit="scene", desc=desc, dynamic_ncols=True)

    def progress(done: int, total: int, rate: float) -> None:
        if bar is not None:
            bar.n = done
            bar.set_postfix_str(f"{rate:,.0f} actions/s")
            bar.refresh()

    try:
        result = record(
            args.out,
            config,
            device=device,
            workers=args.workers,
            resume=args.resume,
            force=args.force,
            scenes=explicit,
            scenes_from=digest,
            progress=progress,
            launch=launch,
        )
    except KeyboardInterrupt:
        print(
            f"\nrelsim: interrupted; the finished batches are in {args.out}; rerun with --resume to complete it", file=sys.stderr
        )
        return 130
    finally:
        if bar is not None:
            bar.close()
        if launch is not None:
            shutdown()
    if not main_rank:
        return 0
    kept = result.scenes - result.simulated
    print(
        f"wrote {result.path}: {result.scenes} scenes ({result.simulated} simulated, {kept} kept from before), "
        f"{result.actions} actions in {result.seconds:.1f} s ({result.actions / max(result.seconds, 1e-9):,.0f} actions/s), "
        f"contact in {100 * result.contact_fraction:.1f} % of actions"
    )
    if result.simulated:
        print("time by phase (s, summed over processes): " + ", ".join(f"{k} {v:.1f}" for k, v in result.phases.items()))
    return 0


def run_info(args: argparse.Namespace) -> int:
    from relsim.datasets.manifest import dataset_size
    from relsim.datasets.shards import open_dataset

    kinds, effects = [], []
    with open_dataset(args.file) as reader:
        meta, config, recovered, count, damaged = reader.metadata, reader.config, reader.recovered, len(reader), reader.damaged
        for record in reader:  # one pass over the file
            kinds += [a.kind for a in record.scene.actions]
            effects += record.effects
    state = " [recovered: incomplete or damaged]" if recovered else ""
    print(f"file: {args.file} ({dataset_size(args.file):,} bytes){state}")
    for part in damaged:
        print(f"  damaged: {part.describe()}")
    print(
        f"schema: {meta.get('schema')} (version {meta.get('schema_version')}), "
        f"written by {meta.get('writer')} on {meta.get('device')}"
    )
    print(f"source revision: {meta.get('source_revision')}; packages: {meta.get('packages')}")
    lost = sum(len(part.scenes) for part in damaged)
    print(
        f"scenes: {count} of {config.get('scenes', '?')}"
        + (f" ({lost} lost to damage)" if lost else "")
        + f"; actions: {len(effects)}"
    )
    print(f"config: {json.dumps(config, sort_keys=True)}")
    if effects:
        contact = np.array([e.contact for e in effects])
        moved = np.array([np.linalg.norm(e.delta_position) for e in effects])
        turned = np.array([np.linalg.norm(e.delta_rotation) for e in effects])
        penetration = np.array([e.peak_penetration for e in effects]) * 1e3
        print("effects:")
        for kind in ("fixed", "adaptive"):
            chosen = np.array([k == kind for k in kinds])
            if chosen.any():
                print(
                    f"  {kind:>8}: {chosen.sum()} actions, contact {100 * contact[chosen].mean():.1f} %, "
                    f"|dp| median {np.median(moved[chosen]) * 1e3:.1f} mm, |dtheta| median {np.median(turned[chosen]):.4f} rad"
                )
        touching = np.median(penetration[contact]) if contact.any() else 0.0
        print(f"  peak penetration: median {touching:.2f} mm over contact actions, max {penetration.max():.2f} mm")
    return 0


def run_check(args: argparse.Namespace) -> int:
    from relsim.datasets.check import check_dataset

    report = check_dataset(args.file, workers=args.workers or os.cpu_count() or 1)
    if report.foreign is not None:
        raise ValueError(report.foreign)
    expected = "?" if report.expected is None else report.expected
    if report.ok:
        print(f"{args.file}: OK, {report.scenes} of {expected} scenes intact, {report.file_bytes:,} bytes")
        return 0
    intact = (
        f" (intact up to byte {report.intact_bytes:,} of {report.file_bytes:,})"
        if report.intact_bytes < report.file_bytes
        else ""
    )
    print(f"{args.file}: DAMAGED or INCOMPLETE, {report.scenes} of {expected} scenes intact{intact}")
    for problem in report.problems:
        print(f"  - {problem}")
    return 1


def _show_warning(message: Warning | str, *_: object, **__: object) -> None:
    print(f"relsim: warning: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    from relsim.datasets.format import DatasetRecoveredWarning

    args = build_parser().parse_args(argv)
    commands = {"record": run_record, "info": run_info, "check": run_check}
    with warnings.catch_warnings():
        # A damaged file is always said (once, in one line), never raised.
        warnings.simplefilter("default", DatasetRecoveredWarning)
        warnings.showwarning = _show_warning
        try:
            return commands[args.command](args)
        except ValueError as error:
            print(f"relsim: error: {error}", file=sys.stderr)
            return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
