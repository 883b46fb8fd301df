"""``relprecond predict``: a saved model's probability and answer for every scene of a task file.

The result (format ``relprecond-predict-1``, JSON) names the model (its file's SHA-256, plugin, training
split) and the task file (its SHA-256), and holds one prediction per scene, with the scene's recorded
label as ``truth``: the same fields as an evaluation's predictions, so that ``relviz replay TASK
--predictions`` shows it. Every check (the model, the task kind and labels, the grid, at least two
objects seen in each scene) runs before anything is computed or written.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from relprecond.evaluate import read_task_file
from relprecond.inputs import SensedScene, cached_relations, file_digest
from relprecond.precondition import Precondition, check_task_file
from relprecond.stats import METRICS, bootstrap_interval

PREDICT_FORMAT = "relprecond-predict-1"


def predict_task_file(
    model: Path,
    task_file: Path,
    *,
    encoder: Path | None = None,
    seed: int | None = None,
    device: str = "cpu",
    progress: bool = False,
) -> dict[str, Any]:
    """Predict every scene of ``task_file`` with the saved ``model``; returns the result (module docstring)."""
    start = time.perf_counter()
    precondition = Precondition.load(model, encoder=encoder, device=device)
    metadata, scenes = read_task_file(task_file)
    check_task_file(precondition, metadata, task_file)
    if not scenes:
        raise ValueError(f"{task_file} holds no scenes")
    for scene in scenes:
        precondition.check_scene(SensedScene.of(scene))
    seed = precondition.seed if seed is None else seed
    precondition.fitted(seed)  # an unknown seed is refused before the relations are computed
    digest = file_digest(task_file)
    relations = None
    if precondition.encoder is not None:
        source = precondition.card["inputs"]["relations"]
        relations = cached_relations(
            task_file, digest, scenes, precondition.encoder, device=device, progress=progress, source=source
        )
    probability = precondition.probabilities(scenes, seed=seed, relations=relations)
    predicted = probability >= precondition.threshold
    truth = np.array([s.label for s in scenes])
    card = precondition.card
    result: dict[str, Any] = {
        "format": PREDICT_FORMAT,
        "model": {"path": str(model), "sha256": file_digest(model), "seed": seed, "threshold": precondition.threshold},
        "plugin": card["plugin"],
        "task": precondition.task,
        "split": {"name": card["training"]["split"]["name"], "description": card["training"]["split"]["description"]},
        "task_file": {"path": str(task_file), "sha256": digest, "scenes": len(scenes)},
        "applicable": True,
        "predictions": [
            {"seed": seed, "scene": s.index, "truth": bool(t), "predicted": bool(p), "probability": float(q)}
            for s, t, p, q in zip(scenes, truth, predicted, probability, strict=True)
        ],
        "seconds": time.perf_counter() - start,
    }
    for key in METRICS:  # against the labels the task file records
        result[key] = bootstrap_interval(truth, predicted[None], metric=key).to_dict()
    return result


def prediction_lines(result: dict[str, Any]) -> list[str]:
    """A table of the predictions and a line of scores against the file's labels."""
    lines = [f"{'scene':>6}  {'probability':>11}  {'holds':>5}  {'recorded':>8}"]
    for item in result["predictions"]:
        holds = "yes" if item["predicted"] else "no"
        truth = "yes" if item["truth"] else "no"
        lines.append(f"{item['scene']:>6}  {item['probability']:>11.4f}  {holds:>5}  {truth:>8}")
    f1, weighted = result["f1"], result["weighted_f1"]
    lines.append(
        f"{len(result['predictions'])} scenes, seed {result['model']['seed']}: against the recorded labels F1 {f1['mean']:.3f} "
        f"[{f1['low']:.3f}, {f1['high']:.3f}], wt-F1 {weighted['mean']:.3f} [{weighted['low']:.3f}, {weighted['high']:.3f}]"
    )
    return lines
