"""``relsim`` command line: ``record`` a dataset, ``info`` about one, ``check`` one for damage.

``record``'s options are the fields of :class:`relsim.config.RecordConfig` (:mod:`relvox.options`); its
``--config FILE`` takes the JSON that ``info --config-out`` writes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from relsim.config import RECORD_PRESETS, RecordConfig, default_worlds
from relvox.argtypes import bounded, device, folders_removed_if_refused, output_file
from relvox.options import add_options, given_options, parse_config, write_config

_positive_int = bounded(int, minimum=1)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="relsim", description="Pairwise object interactions, simulated in parallel, recorded to MCAP."
    )
    commands = parser.add_subparsers(dest="command", required=True)

    record_parser = commands.add_parser("record", help="simulate pair scenes and write them to an MCAP dataset")
    record_parser.add_argument("out", type=Path, help="the dataset to write (.mcap); missing folders are made")
    record_parser.add_argument(
        "--preset",
        choices=sorted(RECORD_PRESETS),
        help="starting point of the options below: relations (the defaults) or paper (the paper's sampling, pushes "
        "only); not with --config",
    )
    add_options(record_parser, RecordConfig)
    record_parser.add_argument("--device", type=device, default="cpu", help="warp device: cpu or cuda:N (default cpu)")
    record_parser.add_argument(
        "--workers",
        type=_positive_int,
        help="worker processes: on cpu each simulates whole batches (default one per core); on cuda they sample "
        "and encode while the main process steps (default one per core but one)",
    )
    record_parser.add_argument(
        "--scenes-from", type=Path, help="simulate the scene specs of this JSON-lines file instead of sampling"
    )
    state = record_parser.add_mutually_exclusive_group()
    state.add_argument("--resume", action="store_true", help="continue an interrupted recording of the same settings")
    state.add_argument("--force", action="store_true", help="overwrite an existing file")
    record_parser.add_argument("--no-progress", action="store_true", help="no progress bar")

    info = commands.add_parser("info", help="schema version, counts, config and effect statistics of a dataset")
    info.add_argument("file", type=Path)
    info.add_argument(
        "--config-out", type=Path, metavar="FILE.json", help="also write the dataset's config here (for record --config)"
    )
    check = commands.add_parser("check", help="verify every record; say exactly what is damaged or missing")
    check.add_argument("file", type=Path)
    check.add_argument("--workers", type=_positive_int, help="processes decoding the scenes (default one per core)")
    return parser


def _check_device(device: str) -> str:
    if device == "cpu":
        return "cpu"
    from relsim.engine import warp_and_newton

    wp, _ = warp_and_newton()
    count = wp.get_cuda_device_count()
    index = int(device.split(":", 1)[1]) if ":" in device else 0
    if index >= count:
        raise ValueError(f"--device {device}: CUDA is not available here (warp sees {count} CUDA devices)")
    return f"cuda:{index}"


def run_record(args: argparse.Namespace) -> int:
    from relsim.distributed import rank_device, shutdown, torchrun_launch
    from relsim.record import record, specs_digest
    from relsim.scenes import read_scene_specs

    launch = torchrun_launch()  # under torchrun: this rank writes its shard (relsim.datasets.manifest)
    device = _check_device(rank_device(args.device, launch))
    try:
        if args.config is not None and args.preset is not None:
            raise ValueError("--config holds every option: leave out --preset")
        config = parse_config(RecordConfig, args, base=None if args.preset is None else RECORD_PRESETS[args.preset])
    except ValueError as error:
        flags = " (flags --dt, --move-time, --hold-time)" if str(error).startswith("physics.") else ""
        raise ValueError(f"{error}{flags}") from None
    explicit, digest = None, None
    if args.scenes_from is not None:
        explicit = read_scene_specs(args.scenes_from, actions=config.actions)
        digest = specs_digest(args.scenes_from)
        config = dataclasses.replace(config, scenes=len(explicit))
    if args.config is None and "worlds" not in given_options(RecordConfig, args):
        config = dataclasses.replace(config, worlds=default_worlds(config.scenes, device))
    output_file(args.out, flag="out")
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
    if args.config_out is not None:
        write_config(RecordConfig.from_dict(config), output_file(args.config_out, flag="--config-out"))
        print(f"wrote {args.config_out}")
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
            with folders_removed_if_refused():
                return commands[args.command](args)
        except ValueError as error:
            print(f"relsim: error: {error}", file=sys.stderr)
            return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
