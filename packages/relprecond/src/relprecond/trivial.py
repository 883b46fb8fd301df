"""Trivial baselines of a split: the majority class, the best one-feature rule and a logistic regression
on object centroids and sizes.

If one of them comes near F1 = 1 a task tests nothing. The regression sees the sensed masks through
permutation-invariant summaries of every object's centroid and voxel-box extent [m] (count, mean, std,
min, max, and means per task label); docs/design/preconditions.md lists them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from relprecond.rules import best_rule, scene_bits
from relprecond.schema import TaskScene
from relvox import centroid_box_features


def scene_features(scene: TaskScene, label_names: Sequence[str]) -> np.ndarray:
    """(1 + 24 + 6 x labels,) float features of one scene (see the module docstring)."""
    rows, labels = [], []
    for obj, mask in zip(scene.objects, scene.masks, strict=True):
        if mask.any():
            features = centroid_box_features(mask, scene.grid)
            rows.append(np.concatenate([features[:3], features[6:9] - features[3:6]]))
            labels.append(obj.label)
    table = np.array(rows).reshape(-1, 6)
    summary = [
        np.array([len(rows)], dtype=np.float64),
        *(f(table, axis=0) if len(rows) else np.zeros(6) for f in (np.mean, np.std, np.min, np.max)),
    ]
    for name in label_names:
        chosen = table[[label == name for label in labels]] if len(rows) else table
        summary.append(chosen.mean(axis=0) if len(chosen) else np.zeros(6))
    return np.concatenate(summary)


@dataclass(frozen=True)
class Baseline:
    """A trivial baseline's test predictions (S,) bool and what it chose on the training split."""

    name: str
    predicted: np.ndarray
    detail: str = ""


def trivial_baselines(
    train: Sequence[TaskScene], test: Sequence[TaskScene], label_names: Sequence[str], *, seed: int = 0
) -> list[Baseline]:
    """The majority class of ``train``, the best one-feature rule on it (:mod:`relprecond.rules`, read
    off the sensed masks) and the logistic regression, each predicting ``test``."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    if not train or not test:
        raise ValueError(f"a split needs training and test scenes, got {len(train)} and {len(test)}")
    y_train = np.array([s.label for s in train])
    majority = bool(y_train.mean() >= 0.5)
    rule = best_rule(train[0].task, [scene_bits(s) for s in train], y_train)
    baselines = [
        Baseline("majority class", np.full(len(test), majority), "success" if majority else "failure"),
        Baseline("rule", rule.predict([scene_bits(s) for s in test]), rule.describe()),
    ]
    if len(set(y_train.tolist())) < 2:  # one class only: nothing to fit
        return [*baselines, Baseline("logistic regression", baselines[0].predicted, "one class: the majority")]
    x_train = np.stack([scene_features(s, label_names) for s in train])
    x_test = np.stack([scene_features(s, label_names) for s in test])
    model = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, random_state=seed))
    model.fit(x_train, y_train)
    return [*baselines, Baseline("logistic regression", model.predict(x_test).astype(bool), "centroids and box sizes")]
