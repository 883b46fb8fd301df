"""Does an encoder know relations? Held-out metrics of its embeddings, side by side with trivial features.

Features (the trained encoder, the same architecture untrained, the centre distance, the surface gap clipped
at ``GAP_CLIP`` [m], the oracle's effects) are scored alike on the same held-out scenes: triplet accuracy by
band of surface gap (``BANDS``), leave-one-out k-NN of contact (F1) and position ratio (RMSE), and the effect
head's RMSE per target (voxels, rad) against "as commanded" and zero. docs/design/encoder.md defines each.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch

from relembed.data import SceneTable
from relembed.losses import SUPPORT_THRESHOLD, LossConfig, similarity_masks, support_values
from relembed.models import ROTATION_UNIT

#: Surface-gap bands of the anchor scene: (name, upper bound of the gap [m]).
BANDS: tuple[tuple[str, float], ...] = (("touching", 0.005), ("near", 0.05), ("far", math.inf))
#: The surface gap feature is clipped here [m]: beyond it no action of the paper's magnitudes interacts.
GAP_CLIP = 0.2
#: Neighbours of the k-NN probes.
NEIGHBOURS = 10


def band_of(gaps: np.ndarray) -> np.ndarray:
    """(N,) index into :data:`BANDS` of each surface gap [m] (NaN gaps go to the last band)."""
    bounds = np.array([upper for _, upper in BANDS[:-1]])
    return np.searchsorted(bounds, np.nan_to_num(np.asarray(gaps, dtype=np.float64), nan=math.inf), side="left")


@torch.no_grad()
def triplet_accuracy(
    features: torch.Tensor,
    values: torch.Tensor,
    kinds: torch.Tensor,
    magnitudes: torch.Tensor,
    bands: np.ndarray,
    *,
    similar: float,
    different: float,
    tolerance: float,
) -> dict[str, tuple[int, int]]:
    """(correct, valid) triplet counts overall ("all") and per band name.

    Args:
        features: (N, D) one vector per scene (distances are squared L2).
        values: (N, A, 3) the effect the criterion compares (position ratio or rotation vector).
        kinds, magnitudes: (N, A) of the actions, as the losses compare them.
        bands: (N,) band index of each scene (see :func:`band_of`).
        similar, different, tolerance: the criterion's thresholds (see :class:`relembed.losses.LossConfig`).
    """
    count = len(features)
    features = features.float()
    totals = np.zeros((len(BANDS), 2), dtype=np.int64)
    chunk = max(1, (1 << 21) // count)  # (chunk, N) arrays of about 8 MB
    for start in range(0, count, chunk):
        rows = torch.arange(start, min(start + chunk, count))
        self_pairs = rows[:, None] == torch.arange(count)[None, :]
        same, other = similarity_masks(
            values[rows],
            kinds[rows],
            magnitudes[rows],
            similar=similar,
            different=different,
            tolerance=tolerance,
            others=(values, kinds, magnitudes),
            self_pairs=self_pairs,
        )
        distances = torch.cdist(features[rows], features).pow(2)  # (chunk, N)
        # Per anchor: the negatives' distances sorted, non-negatives pushed to -inf at the front; then for each
        # positive p, the negatives farther than d(a, p) number N - (entries <= d(a, p)).
        negatives = torch.where(other, distances, torch.full_like(distances, -math.inf)).sort(dim=1).values
        beyond = count - torch.searchsorted(negatives, distances.contiguous(), right=True)
        correct = (beyond * same).sum(dim=1)
        valid = same.sum(dim=1) * other.sum(dim=1)
        np.add.at(totals, (bands[rows.numpy()], 0), correct.numpy())
        np.add.at(totals, (bands[rows.numpy()], 1), valid.numpy())
    result = {name: (int(totals[i, 0]), int(totals[i, 1])) for i, (name, _) in enumerate(BANDS)}
    result["all"] = (int(totals[:, 0].sum()), int(totals[:, 1].sum()))
    return result


@torch.no_grad()
def nearest_neighbours(features: torch.Tensor, k: int = NEIGHBOURS) -> torch.Tensor:
    """(N, k) indices of each scene's k nearest other scenes (squared L2; the scene itself excluded)."""
    count = len(features)
    if count <= k:
        raise ValueError(f"k-NN with k = {k} needs more than {k} scenes, got {count}")
    features = features.double()
    chunk = max(1, (1 << 22) // count)
    parts = []
    for start in range(0, count, chunk):
        rows = torch.arange(start, min(start + chunk, count))
        distances = torch.cdist(features[rows], features).pow(2)
        distances[torch.arange(len(rows)), rows] = math.inf
        parts.append(distances.topk(k, dim=1, largest=False).indices)
    return torch.cat(parts)


def f1_score(truth: np.ndarray, predicted: np.ndarray) -> float:
    """F1 of the positive class (NaN when there is no positive in truth or prediction)."""
    truth, predicted = np.asarray(truth, bool).ravel(), np.asarray(predicted, bool).ravel()
    tp = int((truth & predicted).sum())
    denominator = 2 * tp + int((truth ^ predicted).sum())
    return 2 * tp / denominator if denominator else float("nan")


def knn_probe(
    features: torch.Tensor,
    contact: np.ndarray,
    ratio: np.ndarray,
    k: int = NEIGHBOURS,
    *,
    rotation: np.ndarray | None = None,
) -> dict[str, float]:
    """Leave-one-out k-NN predictions of each action's contact flag (F1) and position ratio (RMSE), and
    with ``rotation`` ((N, A, 3) [rad]) of its orientation change (RMSE [rad], the neighbours' mean)."""
    neighbours = nearest_neighbours(features, k).numpy()
    votes = contact[neighbours].mean(axis=1)  # (N, A)
    predicted_ratio = ratio[neighbours].mean(axis=1)  # (N, A, 3)
    probe = {
        "contact_f1": f1_score(contact, votes >= 0.5),
        "ratio_rmse": float(np.sqrt(((predicted_ratio - ratio) ** 2).sum(-1).mean())),
    }
    if rotation is not None:
        probe["rotation_rmse"] = float(np.sqrt(((rotation[neighbours].mean(axis=1) - rotation) ** 2).sum(-1).mean()))
    return probe


def effect_rmse(predictions: np.ndarray, table: SceneTable) -> dict[str, float]:
    """RMSE per target of (N, A, 9) effect-head outputs: voxel displacement [voxels], orientation [rad]
    (the head predicts it in ROTATION_UNIT), contact mean [voxels] over contact actions; and
    ``orientation_l1``, the mean L1 norm of the orientation error [rad]: the paper's orientation loss,
    whose best constant is the median (zero for most actions), where RMSE rewards the mean."""
    contact = table.contact
    mean_error = ((predictions[..., 6:9] - table.contact_mean) ** 2).sum(-1)
    rotation = predictions[..., 3:6] * ROTATION_UNIT
    return {
        "voxel_displacement": float(np.sqrt(((predictions[..., :3] - table.voxel_displacement) ** 2).sum(-1).mean())),
        "orientation": float(np.sqrt(((rotation - table.rotation) ** 2).sum(-1).mean())),
        "orientation_l1": float(np.abs(rotation - table.rotation).sum(-1).mean()),
        "contact_mean": float(np.sqrt(mean_error[contact].mean())) if contact.any() else float("nan"),
    }


def trivial_effect_predictions(table: SceneTable) -> dict[str, np.ndarray]:
    """(N, A, 9) effect predictions that know no relation: the commanded displacement, and zero."""
    commanded = np.zeros((*table.kinds.shape, 9), dtype=np.float32)
    commanded[..., :3] = table.commanded_voxels
    return {"commanded": commanded, "zero": np.zeros_like(commanded)}


@dataclass
class EvaluationTable:
    """Rows of metrics by column (feature); ``higher_better[row]`` says which way a row counts.

    ``competitors`` are the columns a learned encoder must beat (the trivial ones); the oracle and the
    encoder itself are not among them.
    """

    columns: list[str]
    rows: dict[str, dict[str, float]] = field(default_factory=dict)
    higher_better: dict[str, bool] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    competitors: tuple[str, ...] = ("untrained", "centre distance", "surface gap", "commanded", "zero")

    def add(self, row: str, values: Mapping[str, float], *, higher_better: bool) -> None:
        self.rows.setdefault(row, {}).update(values)
        self.higher_better[row] = higher_better

    def margin(self, row: str, column: str = "trained") -> float:
        """How far ``column`` is ahead of the best competitor on ``row`` (positive: ahead)."""
        values = self.rows[row]
        others = [v for name, v in values.items() if name in self.competitors and name != column and not math.isnan(v)]
        if column not in values or math.isnan(values[column]) or not others:
            return float("nan")
        if self.higher_better[row]:
            return values[column] - max(others)
        return min(others) - values[column]

    def render(self) -> str:
        """The table as aligned text, with a last column "margin" (trained vs the best trivial column)."""
        header = ["metric", *self.columns, "margin"]
        lines = []
        for row, values in self.rows.items():
            cells = [row]
            # Rows of small numbers (orientations in rad) get more places, so that their margins show.
            finite = [abs(v) for v in values.values() if not math.isnan(v)]
            places = 5 if finite and max(finite) < 0.1 else 3
            for column in self.columns:
                value = values.get(column)
                cells.append("-" if value is None or math.isnan(value) else f"{value:.{places}f}")
            margin = self.margin(row)
            cells.append("-" if math.isnan(margin) else f"{margin:+.{places}f}")
            lines.append(cells)
        widths = [max(len(line[i]) for line in [header, *lines]) for i in range(len(header))]
        text = [
            "  ".join(cell.ljust(widths[i]) if i == 0 else cell.rjust(widths[i]) for i, cell in enumerate(line))
            for line in [header, *lines]
        ]
        text.insert(1, "-" * len(text[0]))
        return "\n".join(text + [f"  {note}" for note in self.notes])

    def to_dict(self) -> dict[str, object]:
        return {
            "columns": self.columns,
            "rows": self.rows,
            "higher_better": self.higher_better,
            "margins": {row: self.margin(row) for row in self.rows},
            "notes": self.notes,
        }


def _fraction(correct: int, valid: int) -> float:
    return correct / valid if valid else float("nan")


def triplet_counts(
    table: SceneTable,
    loss_config: LossConfig,
    features: Mapping[str, torch.Tensor],
    *,
    position_ratio: str = "commanded",
    oracle: bool = False,
) -> dict[str, dict[str, dict[str, tuple[int, int]]]]:
    """(correct, valid) counts of :func:`triplet_accuracy` by criterion ("position", "orientation", and
    "support" where some scenes have a release: among those scenes, by equal release outcome), then
    feature name, then band ("all" and each of :data:`BANDS`). ``oracle`` adds the feature "oracle": each
    criterion's own effect values."""
    bands = band_of(table.surface_gap)
    kinds, magnitudes = torch.as_tensor(table.kinds), torch.as_tensor(table.magnitudes)
    criteria = (
        ("position", table.position_ratio(position_ratio), loss_config.position_similar, loss_config.position_different),
        ("orientation", table.rotation, loss_config.orientation_similar, loss_config.orientation_different),
    )
    counts: dict[str, dict[str, dict[str, tuple[int, int]]]] = {}
    for criterion, values, similar, different in criteria:
        values_tensor = torch.as_tensor(values, dtype=torch.float32)
        scored = {**features, **({"oracle": values_tensor.reshape(len(table), -1)} if oracle else {})}
        counts[criterion] = {
            name: triplet_accuracy(
                vectors.cpu(),
                values_tensor,
                kinds,
                magnitudes,
                bands,
                similar=similar,
                different=different,
                tolerance=loss_config.magnitude_tolerance,
            )
            for name, vectors in scored.items()
        }
    released = support_rows(table)
    if len(released):
        outcome_values, outcome_kinds, outcome_magnitudes = support_values(torch.as_tensor(table.support[released]))
        # The oracle feature of the support criterion: the outcome index itself.
        scored = {**features, **({"oracle": torch.as_tensor(table.support, dtype=torch.float32)[:, None]} if oracle else {})}
        counts["support"] = {
            name: triplet_accuracy(
                vectors.cpu()[released],
                outcome_values,
                outcome_kinds,
                outcome_magnitudes,
                bands[released],
                similar=SUPPORT_THRESHOLD,
                different=SUPPORT_THRESHOLD,
                tolerance=1.0,
            )
            for name, vectors in scored.items()
        }
    return counts


def support_rows(table: SceneTable) -> np.ndarray:
    """The rows of the scenes with a release (the support criterion's scenes)."""
    return np.flatnonzero(table.support >= 0)


def scene_features(table: SceneTable) -> dict[str, torch.Tensor]:
    """The trivial per-scene features: centre distance and clipped surface gap, (N, 1) each [m]."""
    gap = np.nan_to_num(table.surface_gap, nan=GAP_CLIP)
    return {
        "centre distance": torch.as_tensor(table.centre_distance[:, None], dtype=torch.float64),
        "surface gap": torch.as_tensor(np.minimum(gap, GAP_CLIP)[:, None], dtype=torch.float64),
    }


def evaluation_table(
    table: SceneTable,
    embeddings: Mapping[str, torch.Tensor],
    effect_predictions: Mapping[str, np.ndarray],
    loss_config: LossConfig,
    *,
    position_ratio: str = "commanded",
) -> EvaluationTable:
    """The whole comparison on ``table``'s scenes.

    Args:
        embeddings: (N, D) per named encoder column, e.g. {"trained": ..., "untrained": ...}.
        effect_predictions: (N, A, 9) per named encoder column (its effect head).
        loss_config: the triplet criteria (thresholds, magnitude tolerance).
        position_ratio: the reading of the position ratio (see :mod:`relembed.data`).
    """
    ratio = table.position_ratio(position_ratio)
    trivial = scene_features(table)
    columns = [*embeddings, *trivial, "oracle", "commanded", "zero"]
    result = EvaluationTable(columns)
    bands = band_of(table.surface_gap)
    counts = triplet_counts(table, loss_config, {**embeddings, **trivial}, position_ratio=position_ratio, oracle=True)
    for criterion, by_feature in counts.items():
        scene_bands = bands[support_rows(table)] if criterion == "support" else bands
        for band in ["all", *(name for name, _ in BANDS)]:
            valid = by_feature["oracle"][band][1]
            anchors = int((scene_bands == [n for n, _ in BANDS].index(band)).sum()) if band != "all" else len(scene_bands)
            result.add(
                f"{criterion} triplets: {band}",
                {name: _fraction(*per_band[band]) for name, per_band in by_feature.items()},
                higher_better=True,
            )
            result.notes.append(f"{criterion} triplets, {band}: {valid:,} valid triplets from {anchors:,} anchor scenes")
    knn_features = {**embeddings, **trivial, "oracle": torch.as_tensor(ratio.reshape(len(table), -1), dtype=torch.float64)}
    probes = {
        name: knn_probe(features.cpu(), table.contact, ratio, rotation=table.rotation) for name, features in knn_features.items()
    }
    result.add("k-NN contact F1", {n: p["contact_f1"] for n, p in probes.items()}, higher_better=True)
    result.add("k-NN position ratio RMSE", {n: p["ratio_rmse"] for n, p in probes.items()}, higher_better=False)
    # Whether the embedding holds the orientation change, which the head's L1 output (a median) hides.
    no_turn = float(np.sqrt((table.rotation.astype(np.float64) ** 2).sum(-1).mean()))
    result.add(
        "k-NN orientation RMSE [rad]",
        {**{n: p["rotation_rmse"] for n, p in probes.items() if n != "oracle"}, "zero": no_turn},
        higher_better=False,
    )
    errors = {name: effect_rmse(p, table) for name, p in {**effect_predictions, **trivial_effect_predictions(table)}.items()}
    for target, unit in (("voxel_displacement", "voxels"), ("orientation", "rad"), ("contact_mean", "voxels")):
        result.add(f"head {target} RMSE [{unit}]", {n: e[target] for n, e in errors.items()}, higher_better=False)
    result.add("head orientation mean L1 [rad]", {n: e["orientation_l1"] for n, e in errors.items()}, higher_better=False)
    contact_share = float(table.contact.mean())
    result.notes.append(
        f"{len(table):,} held-out scenes, {table.contact.size:,} actions, contact in {100 * contact_share:.1f} %; "
        f"k-NN: k = {NEIGHBOURS}, leave-one-out; oracle: the effects themselves (not a competitor)"
    )
    result.notes.append(
        "head orientation mean L1: the paper's loss, whose best answer is the median turn (zero for most actions); "
        "a head trained or fitted with L2 (relembed train --head-epochs) predicts the mean, which RMSE measures"
    )
    return result
