"""``relembed`` command line: ``train`` a relation encoder, ``embed`` scenes, ``eval`` a checkpoint."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from relembed.config import PRESETS
from relembed.data import POSITION_RATIOS
from relembed.losses import LOSS_PRESETS
from relembed.models import ENCODERS
from relvox.argtypes import bounded


def _device(text: str) -> str:
    import torch

    if text == "cpu":
        return text
    if not text.startswith("cuda"):
        raise ValueError(f"--device must be cpu or cuda:N, got {text!r}")
    if not torch.cuda.is_available():
        raise ValueError(f"--device {text}: CUDA is not available here")
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="relembed", description="Relation embeddings learned from simulated pair interactions.")
    commands = parser.add_subparsers(dest="command", required=True)
    train = commands.add_parser("train", help="train the relation encoder on relsim datasets")
    train.add_argument("--data", type=Path, nargs="+", required=True, help="relsim MCAP shards")
    train.add_argument("--out", type=Path, required=True, help="run folder (checkpoint.pt, log.jsonl)")
    train.add_argument(
        "--preset", choices=sorted(PRESETS), default="paper", help="starting point of the options below (default paper)"
    )
    train.add_argument("--model", choices=ENCODERS)
    train.add_argument("--grid", type=bounded(int, minimum=8), help="voxels per axis (the grid spans +-0.5 m)")
    train.add_argument("--batch-size", type=bounded(int, minimum=2))
    train.add_argument("--lr", type=bounded(float, minimum=0, exclusive_minimum=True))
    train.add_argument("--epochs", type=bounded(int, minimum=1))
    train.add_argument("--losses", choices=sorted(LOSS_PRESETS), help="loss preset (ablations of the paper's Table 5)")
    train.add_argument(
        "--pool",
        type=bounded(int, minimum=1),
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="ResNet trunk pooling cells (features = 512 x X x Y x Z; the paper preset's 3 1 1 gives its 1536)",
    )
    train.add_argument(
        "--position-ratio",
        choices=POSITION_RATIOS,
        help="reading of the paper's position ratio: commanded (default) or literal (an ablation; see relembed.data)",
    )
    train.add_argument(
        "--orientation-loss",
        choices=("l1", "l2"),
        help="norm of the orientation prediction loss: l1 (the paper, default) or l2 (predicts the mean turn)",
    )
    train.add_argument(
        "--head-epochs",
        type=bounded(int, minimum=0),
        help="after the epochs, fit the effect head alone for this many epochs on the frozen embeddings "
        "(L2 on every target; default 0, the paper; with --resume also on a finished run, from its joint head)",
    )
    train.add_argument(
        "--direct-displacement",
        action="store_true",
        help="predict the voxel displacement directly, as the paper, instead of as a correction of the commanded one",
    )
    train.add_argument("--seed", type=bounded(int, minimum=0))
    train.add_argument("--device", default="cpu")
    train.add_argument(
        "--compile",
        action="store_true",
        help="compile the encoder with torch.compile (the same function; about half a minute of compiling first; "
        "the paper preset trained 1,851 against 1,706 samples/s on an H200)",
    )
    _add_decode_workers(train)
    train.add_argument("--resume", action="store_true", help="continue the run in --out")
    train.add_argument("--no-progress", action="store_true")
    for name in ("embed", "eval"):
        sub = commands.add_parser(
            name, help="write embeddings of every scene" if name == "embed" else "held-out errors and triplet accuracy"
        )
        sub.add_argument("--checkpoint", type=Path, required=True)
        sub.add_argument("--data", type=Path, nargs="+", required=True)
        sub.add_argument("--device", default="cpu")
        _add_decode_workers(sub)
        if name == "embed":
            sub.add_argument("--out", type=Path, required=True, help=".npz with embeddings (N, 256) and scene indices")
        else:
            sub.add_argument("--json", type=Path, help="also write the table as JSON here")
    return parser


def _add_decode_workers(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--decode-workers",
        type=bounded(int, minimum=1),
        help="processes decoding the datasets' scenes (default: one per core, shared by torchrun's ranks on a host)",
    )


def _decode_workers(args: argparse.Namespace) -> int:
    from relembed.data import default_load_workers

    return args.decode_workers if args.decode_workers is not None else default_load_workers()


def run_train(args: argparse.Namespace) -> int:
    from relembed.train import train
    from relsim.distributed import shutdown, torchrun_launch

    base = PRESETS[args.preset]
    overrides = {
        k: getattr(args, k)
        for k in (
            "model",
            "grid",
            "batch_size",
            "lr",
            "epochs",
            "losses",
            "seed",
            "position_ratio",
            "orientation_loss",
            "head_epochs",
        )
        if getattr(args, k) is not None
    }
    if args.pool is not None:
        overrides["pool"] = tuple(args.pool)
    if args.direct_displacement:
        overrides["residual"] = False
    saved = Path(args.out) / "checkpoint.pt"
    if args.resume and saved.is_file():
        # Not given on --resume: the run's own epochs and head fit, not the preset's.
        from relembed.checkpoint import load_checkpoint

        own = load_checkpoint(saved).config  # a damaged one: main() reports it
        for name in ("epochs", "head_epochs"):
            overrides.setdefault(name, getattr(own, name))
    config = dataclasses.replace(base, **overrides)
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
            decode_workers=_decode_workers(args),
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
    from relsim.files import check_writable, replace_when_complete

    device = _device(args.device)
    # The outputs are checked before anything is computed, and written beside and renamed when complete.
    if args.command == "embed":
        check_writable(args.out, flag="--out")
    elif args.json is not None:
        check_writable(args.json, flag="--json")
    run = load_checkpoint(args.checkpoint, device=device)
    table = load_scenes(args.data, workers=_decode_workers(args))
    rows = np.arange(len(table))
    if args.command == "embed":
        embeddings = embed_table(run, table, rows, device=device).cpu().numpy()
        with replace_when_complete(args.out) as stream:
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
        with replace_when_complete(args.json) as stream:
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
            return run_train(args) if args.command == "train" else run_embed_or_eval(args)
        except ValueError as error:
            print(f"relembed: error: {error}", file=sys.stderr)
            return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
