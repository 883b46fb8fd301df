"""Evaluation of a run during and after training: held-out errors, triplet accuracy, and the comparison.

:func:`evaluate` gives the validation metrics logged after every epoch; :func:`evaluation_report` the
held-out comparison of :mod:`relembed.evaluation` (trained, untrained, trivial features, oracle).
"""

from __future__ import annotations

import numpy as np
import torch

from relembed.checkpoint import Run, new_run
from relembed.data import SceneTable
from relembed.evaluation import EvaluationTable, effect_rmse, evaluation_table, triplet_counts
from relembed.inference import embed_table, head_predictions


@torch.no_grad()
def evaluate(run: Run, table: SceneTable, rows: np.ndarray, *, device: str, batch_size: int | None = None) -> dict[str, float]:
    """Held-out effect-prediction errors and triplet accuracy: the share of valid (a, p, n) triplets, on
    the position and on the orientation criteria, with d(a, p) < d(a, n) (chance: 0.5). Memory grows
    as O(N) per anchor (see :func:`relembed.evaluation.triplet_accuracy`), so the paper's 10,000-scene
    validation split fits."""
    run.encoder.eval()
    run.head.eval()
    held = table.subset(rows)
    embeddings = embed_table(run, held, np.arange(len(held)), device=device, batch_size=batch_size)
    predictions = head_predictions(run.head, embeddings, held.actions)
    counts = triplet_counts(held, run.config.loss_config, {"trained": embeddings}, position_ratio=run.config.position_ratio)
    result: dict[str, float] = {}
    for criterion, by_feature in counts.items():
        correct, valid = by_feature["trained"]["all"]
        result[f"{criterion}_triplet_accuracy"] = correct / valid if valid else float("nan")
        result[f"{criterion}_triplets"] = float(valid)
    errors = effect_rmse(predictions, held)
    result["voxel_displacement_rmse"] = errors["voxel_displacement"]
    result["orientation_rmse"] = errors["orientation"]
    result["contact_mean_rmse"] = errors["contact_mean"]
    return result


def evaluation_report(run: Run, table: SceneTable, *, device: str, batch_size: int | None = None) -> EvaluationTable:
    """The held-out comparison of :mod:`relembed.evaluation` for a run: its trained encoder and head, the
    same architecture at its initialisation (same seed), the trivial features and the oracle."""
    untrained = new_run(run.config, fingerprint=run.fingerprint)
    untrained.encoder.to(device)
    untrained.head.to(device)
    candidates = {"trained": run, "untrained": untrained}
    vectors = embed_table(
        run, table, np.arange(len(table)), device=device, batch_size=batch_size, encoders=[c.encoder for c in candidates.values()]
    )
    embeddings = dict(zip(candidates, vectors, strict=True))
    predictions = {name: head_predictions(c.head, embeddings[name], table.actions) for name, c in candidates.items()}
    return evaluation_table(
        table,
        {name: e.cpu() for name, e in embeddings.items()},
        predictions,
        run.config.loss_config,
        position_ratio=run.config.position_ratio,
    )
