"""relembed training runs in Rerun: every metric of every epoch as a scalar on the ``epoch`` timeline.

The history comes from a checkpoint or the run's ``log.jsonl`` (the same per-epoch dicts); metrics are
grouped by name into ``/training/<group>/<metric>`` (loss, active, gradients, accuracy, validation, triplets,
throughput, other; docs/design/viewer.md), and ``/text/run`` holds the run's config and fingerprint.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from relviz.layout import panels

APPLICATION = "relviz-training"
GROUPS = ("loss", "accuracy", "validation", "active", "gradients", "triplets", "throughput", "other")
_TITLES = {
    "loss": "training losses",
    "accuracy": "held-out triplet accuracy",
    "validation": "held-out errors",
    "active": "active triplet fraction",
    "gradients": "gradients",
    "triplets": "held-out triplets",
    "throughput": "throughput",
    "other": "other metrics",
}


@dataclass
class TrainingRun:
    """A run's history and what is known about it.

    Attributes:
        history: one dict of metric name -> value per epoch, in order.
        source: the file it came from.
        config: the training config (empty when read from log.jsonl).
        info: epochs, steps, data fingerprint where known.
    """

    history: list[dict[str, float]]
    source: Path
    config: dict[str, Any]
    info: dict[str, Any]


def group_of(name: str) -> str:
    """The group (see the module docstring) of a metric name."""
    if name in ("samples_per_second", "data_wait_fraction"):
        return "throughput"
    if name.startswith("grad"):
        return "gradients"
    if name.endswith("_triplet_accuracy"):
        return "accuracy"
    if name.endswith("_triplets"):
        return "triplets"
    if name.endswith("_active"):
        return "active"
    if name.startswith("val_"):
        return "validation"
    if name == "total" or name.endswith(("_triplet", "_prediction", "_loss")):
        return "loss"
    return "other"


def _without_head_fit(history: list[dict[str, Any]], info: dict[str, Any]) -> list[dict[str, Any]]:
    """The epochs of a history; the line of relembed's head fit (``head_epochs``, after the last epoch)
    goes into ``info`` instead of being plotted as a second point of that epoch."""
    epochs = [m for m in history if "head_epochs" not in m]
    for line in history:
        if "head_epochs" in line:
            shown = ", ".join(f"{k} {v:.4g}" for k, v in line.items() if k != "epoch" and _numeric(v))
            info["effect head fitted alone"] = shown
    return epochs


def load_checkpoint_run(path: Path) -> TrainingRun:
    """The history of a relembed checkpoint (through relembed's public loader)."""
    from relembed.checkpoint import load_checkpoint

    run = load_checkpoint(Path(path))
    config = dataclasses.asdict(run.config)
    info = {"epochs": run.epoch, "steps": run.step, "fingerprint": run.fingerprint}
    history = _without_head_fit([dict(m) for m in run.history], info)
    return TrainingRun(history, Path(path), config, info)


def load_log(path: Path) -> TrainingRun:
    """The history in a run's ``log.jsonl``."""
    history = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            metrics = json.loads(line)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}, line {number}: not JSON ({error.msg})") from None
        if not isinstance(metrics, dict) or "epoch" not in metrics:
            raise ValueError(f"{path}, line {number}: not a relembed epoch record (no 'epoch' field)")
        history.append(metrics)
    info: dict[str, Any] = {}
    history = _without_head_fit(history, info)
    return TrainingRun(history, Path(path), {}, {"epochs": len(history), **info})


def _numeric(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def metric_names(history: Sequence[dict[str, Any]]) -> list[str]:
    """Every numeric metric of the history (the ``epoch`` counter excluded), in first-seen order."""
    names: dict[str, None] = {}
    for metrics in history:
        for name, value in metrics.items():
            if name != "epoch" and _numeric(value):
                names.setdefault(name)
    return list(names)


def metric_groups(run: TrainingRun) -> dict[str, list[str]]:
    """The metrics of the run per group; raises ValueError for an empty history."""
    if not run.history:
        raise ValueError(f"{run.source} has no finished epoch yet: nothing to plot")
    groups: dict[str, list[str]] = {}
    for name in metric_names(run.history):
        groups.setdefault(group_of(name), []).append(name)
    return groups


def log_training(stream: rr.RecordingStream, run: TrainingRun) -> dict[str, list[str]]:
    """Log the run; returns the metrics logged per group. Raises ValueError for an empty history."""
    groups = metric_groups(run)
    epochs = np.array([int(m.get("epoch", i + 1)) for i, m in enumerate(run.history)], dtype=np.int64)
    for group, name in ((g, n) for g, names in groups.items() for n in names):
        values = np.array([float(m[name]) if _numeric(m.get(name)) else math.nan for m in run.history])
        path = f"training/{group}/{name}"
        stream.log(path, rr.SeriesLines(names=[name]), rr.SeriesPoints(names=[name], marker_sizes=[3.0]), static=True)
        stream.send_columns(path, indexes=[rr.TimeColumn("epoch", sequence=epochs)], columns=rr.Scalars.columns(scalars=values))
    lines = [f"### {run.source.name}", "", *(f"- {k}: {v}" for k, v in run.info.items())]
    if run.config:
        lines += ["", "```json", json.dumps(run.config, indent=1, sort_keys=True), "```"]
    else:
        lines += ["", "(log.jsonl holds no config: open the run's checkpoint.pt for it)"]
    final = run.history[-1]
    lines += ["", "last epoch:", "", "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {v:.4g} |" for k, v in final.items() if _numeric(v) and k != "epoch"]
    stream.log("text/run", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
    return groups


def training_blueprint(groups: dict[str, list[str]]) -> rrb.Blueprint:
    """One time-series view per metric group, and the run's text."""
    views = [rrb.TimeSeriesView(name=_TITLES[group], origin=f"/training/{group}") for group in GROUPS if group in groups]
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Grid(*views), rrb.TextDocumentView(name="run", origin="/text/run"), column_shares=[3, 1]),
        *panels("epoch"),
    )
