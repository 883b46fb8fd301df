"""Confidence intervals of F1 scores: bootstrap over test scenes and seeds, and paired differences.

A cell's predictions are a (R, S) bool array: R seeds (training runs) by S test scenes. The bootstrap
draws S scenes with replacement and R seeds with replacement, and scores the mean over the drawn seeds
of each seed's score on the drawn scenes. Where the items are several per scene (a scene's object pairs),
``groups`` names each item's scene and the bootstrap draws scenes, each with all its items. A paired
comparison of two models draws the same scenes for both (seeds independently), so their difference keeps
only what the models disagree on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

#: Bootstrap resamples of every interval; the intervals' Monte Carlo error is about 0.002 wt-F1 here.
RESAMPLES = 2000
METRICS = ("f1", "weighted_f1")


def f1_scores(truth: Sequence[bool] | np.ndarray, predicted: Sequence[bool] | np.ndarray) -> tuple[float, float]:
    """(F1 of the positive class, weighted F1) as scikit-learn computes them (zero_division=0)."""
    from sklearn.metrics import f1_score

    truth_array, predicted_array = np.asarray(truth, bool), np.asarray(predicted, bool)
    return (
        float(f1_score(truth_array, predicted_array, zero_division=0)),
        float(f1_score(truth_array, predicted_array, average="weighted", zero_division=0)),
    )


@dataclass(frozen=True)
class Interval:
    """A score over seeds: its mean and standard deviation over the seeds, and a 95 % bootstrap CI."""

    mean: float
    std: float
    low: float
    high: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def _confusion(truth: np.ndarray, predictions: np.ndarray) -> np.ndarray:
    """(S, R, 4) indicators of (true positive, false positive, false negative, true negative) per scene and seed."""
    t = truth[:, None]
    p = predictions.T
    return np.stack([t & p, ~t & p, t & ~p, ~t & ~p], axis=-1).astype(np.float64)


def _scores(counts: np.ndarray, metric: str) -> np.ndarray:
    """F1 of the positive class, or weighted F1, from (..., 4) confusion counts (zero division gives 0)."""
    tp, fp, fn, tn = np.moveaxis(counts, -1, 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        positive = np.where(2 * tp + fp + fn > 0, 2 * tp / (2 * tp + fp + fn), 0.0)
        if metric == "f1":
            return positive
        if metric != "weighted_f1":
            raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
        negative = np.where(2 * tn + fn + fp > 0, 2 * tn / (2 * tn + fn + fp), 0.0)
        total = tp + fp + fn + tn
        support_positive, support_negative = tp + fn, tn + fp
        return np.where(total > 0, (support_positive * positive + support_negative * negative) / total, 0.0)


def per_seed_scores(truth: np.ndarray, predictions: np.ndarray, metric: str) -> np.ndarray:
    """(R,) each seed's score of (R, S) bool ``predictions`` on all the (S,) bool ``truth`` scenes."""
    return _scores(_confusion(truth, predictions).sum(axis=0), metric)


def _check(truth: np.ndarray, predictions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    truth = np.asarray(truth, dtype=bool)
    predictions = np.atleast_2d(np.asarray(predictions, dtype=bool))
    if truth.ndim != 1 or len(truth) == 0:
        raise ValueError(f"truth must be a non-empty (S,) array, got shape {truth.shape}")
    if predictions.shape[1] != len(truth):
        raise ValueError(f"predictions must be (R, {len(truth)}), got shape {predictions.shape}")
    return truth, predictions


def scene_draws(scenes: int, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(B, S) how often each of S scenes is drawn in each of B bootstrap samples."""
    return rng.multinomial(scenes, np.full(scenes, 1.0 / scenes), size=resamples).astype(np.float64)


def _grouped(confusion: np.ndarray, groups: np.ndarray | None) -> np.ndarray:
    """(G, R, 4) the (S, R, 4) confusion indicators summed over the items of each of the G groups (None:
    every item its own group)."""
    if groups is None:
        return confusion
    groups = np.asarray(groups)
    if groups.shape != confusion.shape[:1]:
        raise ValueError(f"groups must be ({len(confusion)},), got shape {groups.shape}")
    _, inverse = np.unique(groups, return_inverse=True)
    summed = np.zeros((int(inverse.max()) + 1, *confusion.shape[1:]))
    np.add.at(summed, inverse, confusion)
    return summed


def _resampled(confusion: np.ndarray, draws: np.ndarray, seeds: np.ndarray, metric: str) -> np.ndarray:
    """(B,) the mean over the drawn seeds ``seeds`` (B, R) of each seed's score on the drawn scenes ``draws``
    (B, G) of (G, R, 4) confusion counts per scene."""
    counts = np.einsum("bs,srk->brk", draws, confusion)  # (B, R, 4)
    scores = _scores(counts, metric)  # (B, R)
    return np.take_along_axis(scores, seeds, axis=1).mean(axis=1)


def bootstrap_interval(
    truth: np.ndarray,
    predictions: np.ndarray,
    *,
    metric: str = "weighted_f1",
    resamples: int = RESAMPLES,
    seed: int = 0,
    groups: np.ndarray | None = None,
) -> Interval:
    """The score of (R, S) ``predictions`` of (S,) ``truth``: mean and std over the R seeds, and the
    2.5 and 97.5 percentiles of the bootstrap over scenes and seeds (see the module docstring; ``groups``:
    (S,) each item's scene, drawn together)."""
    truth, predictions = _check(truth, predictions)
    rng = np.random.default_rng(seed)
    per_seed = per_seed_scores(truth, predictions, metric)
    confusion = _grouped(_confusion(truth, predictions), groups)
    draws = scene_draws(len(confusion), resamples, rng)
    seeds = rng.integers(0, len(predictions), size=(resamples, len(predictions)))
    values = _resampled(confusion, draws, seeds, metric)
    low, high = np.percentile(values, [2.5, 97.5])
    return Interval(float(per_seed.mean()), float(per_seed.std()), float(low), float(high))


@dataclass(frozen=True)
class Difference:
    """Model a minus model b on the same test scenes: the mean difference and its paired 95 % bootstrap CI."""

    mean: float
    low: float
    high: float

    @property
    def significant(self) -> bool:
        """The CI excludes 0: the two models really differ on these scenes."""
        return self.low > 0 or self.high < 0

    def to_dict(self) -> dict[str, float | bool]:
        return {**asdict(self), "significant": self.significant}


def paired_difference(
    truth: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    *,
    metric: str = "weighted_f1",
    resamples: int = RESAMPLES,
    seed: int = 0,
    groups: np.ndarray | None = None,
) -> Difference:
    """Score of (Ra, S) predictions ``a`` minus that of (Rb, S) ``b``, both of (S,) ``truth``: every
    bootstrap sample draws one set of scenes for both models and each model's seeds on its own (``groups``:
    (S,) each item's scene, drawn together)."""
    truth, a = _check(truth, a)
    _, b = _check(truth, b)
    rng = np.random.default_rng(seed)
    confusion_a, confusion_b = _grouped(_confusion(truth, a), groups), _grouped(_confusion(truth, b), groups)
    draws = scene_draws(len(confusion_a), resamples, rng)
    seeds_a = rng.integers(0, len(a), size=(resamples, len(a)))
    seeds_b = rng.integers(0, len(b), size=(resamples, len(b)))
    values = _resampled(confusion_a, draws, seeds_a, metric) - _resampled(confusion_b, draws, seeds_b, metric)
    mean = per_seed_scores(truth, a, metric).mean() - per_seed_scores(truth, b, metric).mean()
    low, high = np.percentile(values, [2.5, 97.5])
    return Difference(float(mean), float(low), float(high))


def predictions_by_seed(result: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(scene indices (S,), truth (S,), predictions (R, S)) of an evaluation result, scenes in index order."""
    rows = result["predictions"]
    seeds = sorted({row["seed"] for row in rows})
    scenes = sorted({row["scene"] for row in rows})
    column = {scene: k for k, scene in enumerate(scenes)}
    truth = np.zeros(len(scenes), dtype=bool)
    predicted = np.zeros((len(seeds), len(scenes)), dtype=bool)
    for row in rows:
        truth[column[row["scene"]]] = row["truth"]
        predicted[seeds.index(row["seed"]), column[row["scene"]]] = row["predicted"]
    return np.array(scenes), truth, predicted
