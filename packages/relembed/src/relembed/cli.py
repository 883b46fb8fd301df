"""``relembed`` command line: ``train`` a relation encoder, ``embed`` scenes, ``eval`` a checkpoint.

``train``'s options are the fields of :class:`relembed.config.TrainConfig` (:mod:`relvox.options`), from
``--preset`` or a saved ``--config`` (the ``config.json`` every run folder holds).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from relembed.config import PRESETS, TrainConfig
from relvox.argtypes import bounded, device, folders_removed_if_refused, output_file
from relvox.options import add_options, given_options, read_config, replace_options


def _device(text: str) -> str:
    import torch

    if text != "cpu" and not torch.cuda.is_available():
        raise ValueError(f"--device {text}: CUDA is not available here")
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="relembed", description="Relation embeddings learned from simulated pair interactions.")
    commands = parser.add_subparsers(dest="command", required=True)
    train = commands.add_parser("train", help="train the relation encoder on relsim datasets")
    train.add_argument("--data", type=Path, nargs="+", required=True, help="relsim MCAP shards")
    train.add_argument(
        "--out", type=Path, required=True, help="run folder (config.json, checkpoint.pt, log.jsonl), made if missing"
    )
    train.add_argument(
        "--preset", choices=sorted(PRESETS), help="starting point of the options below (default paper; not with --config)"
    )
    add_options(train, TrainConfig, defaults=PRESETS["paper"])
    train.add_argument(
        "--direct-displacement",
        dest="residual",
        action="store_false",
        default=argparse.SUPPRESS,
        help="the same as --no-residual",
    )
    train.add_argument("--device", type=device, default="cpu", help="torch device: cpu or cuda:N (default cpu)")
    train.add_argument(
        "--compile",
        action="store_true",
        help="compile the encoder with torch.compile (the same function; it compiles first, then trains faster: docs/results.md)",
    )
    _add_workers(train)
    train.add_argument("--resume", action="store_true", help="continue the run in --out")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    for name in ("embed", "eval"):
        sub = commands.add_parser(
            name, help="write embeddings of every scene" if name == "embed" else "held-out errors and triplet accuracy"
        )
        sub.add_argument("--checkpoint", type=Path, required=True)
        sub.add_argument("--data", type=Path, nargs="+", required=True)
        sub.add_argument("--device", type=device, default="cpu", help="torch device: cpu or cuda:N (default cpu)")
        _add_workers(sub)
        if name == "embed":
            sub.add_argument(
                "--out", type=Path, required=True, help=".npz with embeddings (N, 256) and scene indices; folders are made"
            )
        else:
            sub.add_argument("--json", type=Path, help="also write the table as JSON here; folders are made")
    return parser


def _add_workers(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--workers",
        "--decode-workers",  # its earlier name, still read
        dest="workers",
        type=bounded(int, minimum=1),
        help="processes decoding the datasets' scenes (default: one per core, shared by torchrun's ranks on a host)",
    )


def _workers(args: argparse.Namespace) -> int:
    from relembed.data import default_load_workers

    return args.workers if args.workers is not None else default_load_workers()


def train_config(args: argparse.Namespace) -> TrainConfig:
    """The config of ``relembed train``: ``--config`` or ``--preset`` (default paper), with the flags given
    in place of their values; on ``--resume`` without ``--config``, epochs, head epochs and the augmentation not
    given are the run's own (a run of before ``--augment`` trained without it)."""
    if args.config is not None and args.preset is not None:
        raise ValueError("--config holds every option: leave out --preset")
    given = given_options(TrainConfig, args)
    if args.config is not None:
        return replace_options(read_config(TrainConfig, args.config), given)
    saved = Path(args.out) / "checkpoint.pt"
    if args.resume and saved.is_file():
        # Not given on --resume: the run's own epochs, head fit and augmentation, not the preset's.
        from relembed.checkpoint import load_checkpoint

        own = load_checkpoint(saved).config  # a damaged one: main() reports it
        for name in ("epochs", "head_epochs", "augment"):
            given.setdefault(name, getattr(own, name))
    return replace_options(PRESETS[args.preset or "paper"], given)


def run_train(args: argparse.Namespace) -> int:
    from relembed.train import train
    from relsim.distributed import shutdown, torchrun_launch

    config = train_config(args)
    device = _device(args.device)

    def report(metrics: dict[str, float]) -> None:
        shown = {
            k: round(v, 4)
            for k, v in metrics.items()
            if k
            in (
                "epoch",
                "total",
                "head_epochs",
                "val_position_triplet_accuracy",
                "val_orientation_triplet_accuracy",
                "val_orientation_rmse",
                "samples_per_second",
            )
        }
        print(json.dumps(shown), flush=True)

    launch = torchrun_launch()  # under torchrun: data-parallel, rank 0 reports
    try:
        run = train(
            args.data,
            args.out,
            config,
            device=device,
            resume=args.resume,
            progress=not args.no_progress,
            on_epoch=report,
            launch=launch,
            decode_workers=_workers(args),
            compiled=args.compile,
        )
    finally:
        if launch is not None:
            shutdown()
    if launch is None or launch.is_main:
        ranks = f" on {launch.ranks} ranks" if launch is not None else ""
        print(f"trained {run.epoch} epochs ({run.step} steps){ranks}; checkpoint {args.out / 'checkpoint.pt'}")
    return 0


def run_embed_or_eval(args: argparse.Namespace) -> int:
    from relembed.checkpoint import load_checkpoint
    from relembed.data import data_fingerprint, load_scenes
    from relembed.inference import embed_table
    from relembed.validation import evaluation_report
    from relsim.files import check_output_file, replace_when_complete

    device = _device(args.device)
    # The outputs are checked before anything is computed, and written beside and renamed when complete.
    # Missing folders are made when the output is written.
    if args.command == "embed":
        check_output_file(args.out, flag="--out")
    elif args.json is not None:
        check_output_file(args.json, flag="--json")
    run = load_checkpoint(args.checkpoint, device=device)
    table = load_scenes(args.data, workers=_workers(args))
    rows = np.arange(len(table))
    if args.command == "embed":
        embeddings = embed_table(run, table, rows, device=device).cpu().numpy()
        with replace_when_complete(output_file(args.out, flag="--out")) as stream:
            np.savez_compressed(
                stream,
                embeddings=embeddings,
                shards=np.array([s for s, _ in table.sources]),
                indices=np.array([i for _, i in table.sources]),
            )
        print(f"wrote {args.out}: {embeddings.shape[0]} embeddings of size {embeddings.shape[1]}")
        return 0
    if run.fingerprint in (data_fingerprint(args.data), data_fingerprint(args.data, legacy=True)):
        print(
            "relembed: warning: this is the data the checkpoint was trained on; the numbers below are not held-out",
            file=sys.stderr,
        )
    report = evaluation_report(run, table, device=device)
    print(f"held-out evaluation of {args.checkpoint} (epoch {run.epoch}, {run.config.model}, grid {run.config.grid})")
    print(report.render())
    if args.json is not None:
        with replace_when_complete(output_file(args.json, flag="--json")) as stream:
            stream.write((json.dumps(report.to_dict(), indent=2) + "\n").encode())
        print(f"wrote {args.json}")
    return 0


def _show_warning(message: Warning | str, *_: object, **__: object) -> None:
    print(f"relembed: warning: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    from relsim.datasets.format import DatasetRecoveredWarning

    args = build_parser().parse_args(argv)
    with warnings.catch_warnings():
        # Scenes lost to damage in a dataset are always said (once, in one line), never raised.
        warnings.simplefilter("default", DatasetRecoveredWarning)
        warnings.showwarning = _show_warning
        try:
            with folders_removed_if_refused():
                return run_train(args) if args.command == "train" else run_embed_or_eval(args)
        except ValueError as error:
            print(f"relembed: error: {error}", file=sys.stderr)
            return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
