"""The precondition benchmark's protocol on one task file: every split's models beside the trivial baselines.

For each split: the plugins (10 seeds, k-fold selection on the training split, 95 % bootstrap CIs), the
oracle row on the exact objects' relations (``NAME@exact``), the paper's sum readout (``NAME@sum``), the
majority, the one-feature rule and the logistic regression, and each row's paired difference to the
best. Cells run in parallel processes of one torch thread each and are cached under ``--out``, where
``report.md`` (the tables) and ``report.json`` (the same numbers) are written.

    python benchmarks/relprecond_protocol.py --task tasks/unstack.mcap --encoder runs/encoder/checkpoint.pt \\
        --splits 345-7 --out runs/protocol
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from relprecond.cells import CellJob, run_cells
from relprecond.config import EvalConfig
from relprecond.evaluate import read_task_file
from relprecond.inputs import file_digest
from relprecond.paper import PAPER
from relprecond.reproduce import paired_to_best, split_lines, split_summary
from relprecond.splits import split_named


def _scores(result: dict | None) -> dict | None:
    """A row's F1 and weighted F1 (mean, std over seeds, bootstrap CI), as the report's cell shows them."""
    if result is None or not result.get("applicable", True):
        return None
    return {metric: result[metric] for metric in ("f1", "weighted_f1")}


def split_record(task: str, split_name: str, rows: dict[str, dict], baselines: dict[str, dict]) -> dict:
    """The numbers of a split's table: every row's scores, the paper's (F1, wt-F1) where it has the row, and
    the row's paired wt-F1 difference to the best row."""
    paper = PAPER.get((task, split_name), {})
    named = {**rows, **{f"*{name}*": result for name, result in baselines.items()}}
    best, differences = paired_to_best(named)
    record = {}
    for name, result in named.items():
        difference = differences.get(name)
        record[name] = {
            "scores": _scores(result),
            "detail": result.get("detail") if result is not None else None,
            "paper": paper.get(name),
            "difference_to_best": None
            if difference is None
            else {"mean": difference.mean, "low": difference.low, "high": difference.high, "differs": difference.significant},
        }
    return {"best": best, "rows": record}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=Path, required=True)
    parser.add_argument("--encoder", type=Path, required=True)
    parser.add_argument("--splits", nargs="+", required=True)
    parser.add_argument("--plugins", nargs="+", default=["gnn_sparse", "gnn", "discrete_rel", "centroid_box"])
    parser.add_argument("--oracle", nargs="*", default=["gnn_sparse"], help="plugins also run on the exact objects' relations")
    parser.add_argument("--sum", nargs="*", default=["gnn_sparse"], help="plugins also run with the paper's sum readout")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--scale", default="paper", choices=("paper", "quick", "demo"))
    parser.add_argument("--processes", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--device", default="cpu", help="torch device of the encoder (the relation caches)")
    parser.add_argument("--cell-device", default="cpu", help="torch device of the precondition models (tiny: cpu)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    start = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    metadata, scenes = read_task_file(args.task)
    task = json.loads(metadata["config"])["task"]
    digest = file_digest(args.task)
    encoder_digest = file_digest(args.encoder)
    jobs = {}
    for split_name in args.splits:
        variants = [(name, name, {}) for name in args.plugins]
        variants += [(f"{name}@exact", name, {"relations": "exact"}) for name in args.oracle]
        variants += [(f"{name}@sum", name, {"readout": "sum"}) for name in args.sum]
        for label, plugin, options in variants:
            config = EvalConfig(
                plugin,
                args.task,
                split_name,
                args.encoder,
                tuple(range(args.seeds)),
                folds=args.folds,
                scale=args.scale,
                device=args.cell_device,
                **options,
            )
            jobs[(split_name, label)] = CellJob(args.out / split_name / f"{label}.json", config, digest)
    results = {}

    keys = {cell.path: key for key, cell in jobs.items()}

    def ended(job: CellJob, result: dict | None, error: str | None) -> None:
        key = keys[job.path]
        if error is not None:
            raise SystemExit(f"{key[0]} {key[1]}: {error}")
        results[key] = result
        print(f"{key[0]} {key[1]}: {result['seconds']:.0f} s", flush=True)

    # The relation caches on the encoder's device first, then the cells in processes of one torch thread each.
    run_cells(list(jobs.values()), processes=args.processes, relations_device=args.device, progress=True, done=ended)
    lines = [f"# The protocol on {args.task.name} ({len(scenes)} scenes), encoder sha256 {encoder_digest[:12]}", ""]
    record = {"task_file": args.task.name, "scenes": len(scenes), "encoder_sha256": encoder_digest, "splits": {}}
    for split_name in args.splits:
        split = split_named(task, split_name)
        train = [s for s in scenes if split.is_train(s)]
        test = [s for s in scenes if split.is_test(s)]
        rows = {label: results[(name, label)] for (name, label) in jobs if name == split_name}
        summary = split_summary(train, test)
        lines += split_lines(task, split_name, rows, summary)
        record["splits"][split_name] = split_record(task, split_name, rows, summary.baselines) | {
            "rule_share": summary.rule_share
        }
    seconds = time.perf_counter() - start
    lines.append(f"Wall time: {seconds:.0f} s with {args.processes} processes.")
    record |= {"seconds": seconds, "processes": args.processes}
    report = args.out / "report.md"
    report.write_text("\n".join(lines) + "\n")
    report.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
