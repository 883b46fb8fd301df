"""Two runs side by side, paired on the same scenes: two protocol folders, or two probe results.

Two folders of ``benchmarks/relprecond_protocol.py`` on the same task file (with two encoders, say): each
row's test weighted F1 in both and the paired difference, every bootstrap sample drawing one set of
scenes for both runs and each run's seeds on its own (:func:`relprecond.stats.paired_difference`). Two
``relprecond probe --out`` results on the same task files: each target's and column's F1 in both and the
paired difference over scenes (:func:`relprecond.probe.compare_probes`).

    python benchmarks/relprecond_versus.py runs/protocol-a runs/protocol-b --names a b --out versus.md
    python benchmarks/relprecond_versus.py probe-a.json probe-b.json --names a b
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from relprecond.probe import compare_probes
from relprecond.stats import paired_difference, predictions_by_seed


def _cells(folder: Path) -> dict[tuple[str, str], dict]:
    """{(split, row): the cell's result} of a protocol folder."""
    return {(path.parent.name, path.stem): json.loads(path.read_text()) for path in sorted(folder.glob("*/*.json"))}


def compare(first: Path, second: Path) -> list[dict]:
    """Per row of both folders: (split, row, first's and second's mean wt-F1, second minus first [95 % CI]).

    Raises:
        ValueError: the folders' cells were tested on different task files or scenes.
    """
    a, b = _cells(first), _cells(second)
    rows = []
    for key in sorted(a.keys() & b.keys()):
        ra, rb = a[key], b[key]
        if not (ra.get("applicable", True) and rb.get("applicable", True)):
            continue
        if ra["task_file"]["sha256"] != rb["task_file"]["sha256"]:
            raise ValueError(f"{key[0]} {key[1]}: the two runs were tested on different task files")
        scenes, truth, predicted_a = predictions_by_seed(ra)
        other_scenes, _, predicted_b = predictions_by_seed(rb)
        if not np.array_equal(scenes, other_scenes):
            raise ValueError(f"{key[0]} {key[1]}: the two runs were tested on different scenes")
        difference = paired_difference(truth, predicted_b, predicted_a)
        rows.append(
            {
                "split": key[0],
                "row": key[1],
                "first": ra["weighted_f1"]["mean"],
                "second": rb["weighted_f1"]["mean"],
                **difference.to_dict(),
            }
        )
    return rows


def table(rows: list[dict], names: tuple[str, str], keys: tuple[str, str] = ("split", "row")) -> str:
    """The rows (of :func:`compare`, or with ``keys`` ("target", "column") of
    :func:`relprecond.probe.compare_probes`) as a markdown table."""
    lines = [
        f"| {keys[0]} | {keys[1]} | {names[0]} | {names[1]} | {names[1]} minus {names[0]} [95 % CI] |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        mark = " **differs**" if r["significant"] else ""
        lines.append(
            f"| {r[keys[0]]} | {r[keys[1]]} | {r['first']:.3f} | {r['second']:.3f} | "
            f"{r['mean']:+.3f} [{r['low']:+.3f}, {r['high']:+.3f}]{mark} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("first", type=Path)
    parser.add_argument("second", type=Path)
    parser.add_argument("--names", nargs=2, default=("first", "second"))
    parser.add_argument("--out", type=Path, help="write the table here (.md) and its numbers beside (.json)")
    args = parser.parse_args()
    names = tuple(args.names)
    if args.first.is_file() and args.second.is_file():
        try:
            rows = compare_probes(*(json.loads(path.read_text()) for path in (args.first, args.second)))
        except (ValueError, KeyError) as error:
            parser.error(f"{args.first} and {args.second}: {error}")
        text = table(rows, names, keys=("target", "column"))
    else:
        for folder in (args.first, args.second):
            if not folder.is_dir():
                parser.error(f"{folder}: give two folders of benchmarks/relprecond_protocol.py or two probe results")
        rows = compare(args.first, args.second)
        text = table(rows, names)
    if not rows:
        parser.error(f"{args.first} and {args.second} have no row in common")
    print(text, end="")
    if args.out is not None:
        args.out.write_text(text)
        args.out.with_suffix(".json").write_text(json.dumps({"names": list(args.names), "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
