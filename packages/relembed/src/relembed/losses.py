"""The paper's losses: batch-all triplet losses on position and orientation effects, and prediction losses;
and a support triplet loss on what a release did.

Two scenes are similar or different action by action: by the position ratio dp_r (dimensionless) against
``position_similar`` / ``position_different``, and by the rotation vectors [rad] against
``orientation_similar`` / ``orientation_different``; by support when their release outcomes are equal or not.
Triplets are batch-all on squared L2 distances with a margin, averaged over the positive ones
(``average="positive"``) or all. docs/design/encoder.md has the rules.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import torch

from relembed.models import ROTATION_UNIT


@dataclass(frozen=True)
class LossConfig:
    """Switches, weights and thresholds of the losses (defaults: the paper; see ``presets``).

    Attributes:
        position_triplet, orientation_triplet: weights of the two triplet losses (0 switches off).
        support_triplet: weight of the support triplet loss on the release outcomes (0 switches it off, the
            ablation); scenes without a release take no part in it.
        position_prediction, orientation_prediction, contact_prediction: weights of the prediction losses.
        orientation_norm: "l1" (the paper) or "l2" for the orientation prediction loss.
    """

    position_triplet: float = 2.0
    orientation_triplet: float = 2.0
    # Half the paper's triplet weights: one label per scene, where the others compare every action.
    support_triplet: float = 1.0
    position_prediction: float = 1.0
    orientation_prediction: float = 10.0
    contact_prediction: float = 1.0
    margin: float = 2.0
    position_similar: float = 0.2
    position_different: float = 0.21
    orientation_similar: float = 0.004
    orientation_different: float = 0.008
    magnitude_tolerance: float = 0.04
    average: Literal["positive", "all"] = "positive"
    orientation_norm: Literal["l1", "l2"] = "l1"

    def __post_init__(self) -> None:
        for name in (
            "position_triplet",
            "orientation_triplet",
            "support_triplet",
            "position_prediction",
            "orientation_prediction",
            "contact_prediction",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"loss.{name} must be >= 0, got {getattr(self, name)}")
        if self.position_different < self.position_similar or self.orientation_different < self.orientation_similar:
            raise ValueError("loss: the 'different' thresholds must not be below the 'similar' ones")
        if self.orientation_norm not in ("l1", "l2"):
            raise ValueError(f"loss.orientation_norm must be 'l1' or 'l2', got {self.orientation_norm!r}")
        if self.average not in ("positive", "all"):
            raise ValueError(f"loss.average must be 'positive' or 'all', got {self.average!r}")


#: The paper's configurations (Table 5 ablations are presets, not code copies). The support triplet is on in
#: all with a triplet loss, off in the predictive ones (they have no contrastive loss).
LOSS_PRESETS: dict[str, LossConfig] = {
    "paper": LossConfig(),
    "contrastive-only": LossConfig(
        position_triplet=1.0, orientation_triplet=1.0, position_prediction=0, orientation_prediction=0, contact_prediction=0
    ),
    "predictive-only": LossConfig(position_triplet=0, orientation_triplet=0, support_triplet=0),
    "no-contact-predictive": LossConfig(position_triplet=0, orientation_triplet=0, support_triplet=0, contact_prediction=0),
    "position-only": LossConfig(orientation_triplet=0, orientation_prediction=0, contact_prediction=0),
}


def comparable_actions(
    kinds: torch.Tensor,
    magnitudes: torch.Tensor,
    *,
    tolerance: float,
    other_kinds: torch.Tensor | None = None,
    other_magnitudes: torch.Tensor | None = None,
) -> torch.Tensor:
    """(B, B', A) bool: whether action i of scene m (of ``kinds``) and of scene n (of ``other_kinds``,
    default the same scenes) may be compared.

    Args:
        kinds: (B, A) 0 for fixed, 1 for adaptive actions.
        magnitudes: (B, A) commanded magnitudes [m].
        other_kinds, other_magnitudes: (B', A), the scenes compared against.
    """
    other_kinds = kinds if other_kinds is None else other_kinds
    other_magnitudes = magnitudes if other_magnitudes is None else other_magnitudes
    same_kind = kinds[:, None, :] == other_kinds[None, :, :]
    close = (magnitudes[:, None, :] - other_magnitudes[None, :, :]).abs() < tolerance
    return same_kind & ((kinds[:, None, :] == 1) | close)


def similarity_masks(
    values: torch.Tensor,
    kinds: torch.Tensor,
    magnitudes: torch.Tensor,
    *,
    similar: float,
    different: float,
    tolerance: float,
    others: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    self_pairs: torch.Tensor | None = None,
    chunk_elements: int = 1 << 22,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, B') bool similar and different masks of scenes by their per-action effects.

    Two scenes are similar when every comparable action's effects differ by less than ``similar`` and
    different when some comparable action's differ by more than ``different``: both follow from the
    largest difference over the comparable actions. It is built a chunk of actions at a time, each of
    about ``chunk_elements`` (B, B', actions) values, so that memory stays bounded (the evaluation compares
    thousands of scenes with thousands) while a training batch takes one chunk: a few dozen kernels, where
    one action at a time took hundreds, each a launch the GPU waited for.

    Args:
        values: (B, A, 3) effect vectors; kinds, magnitudes: (B, A), see :func:`comparable_actions`.
        others: (values, kinds, magnitudes) of the B' scenes compared against (default: the same B).
        self_pairs: (B, B') the pairs of a scene with itself, which are neither (default: the diagonal).
        chunk_elements: the most (B, B', actions) values a chunk holds (at least one action).
    """
    other_values, other_kinds, other_magnitudes = (values, kinds, magnitudes) if others is None else others
    # Squared distances against squared thresholds (no square roots); -1 where no action is comparable.
    largest = torch.full((len(values), len(other_values)), -1.0, dtype=values.dtype, device=values.device)
    count = values.shape[1]
    step = max(1, chunk_elements // max(largest.numel(), 1))
    for first in range(0, count, step):
        actions = slice(first, min(first + step, count))
        squared = torch.zeros((*largest.shape, actions.stop - first), dtype=values.dtype, device=values.device)
        for axis in range(3):  # the direct formula, written out, so that rounding cannot move a threshold
            difference = values[:, None, actions, axis] - other_values[None, :, actions, axis]
            squared.addcmul_(difference, difference)
        comparable = comparable_actions(
            kinds[:, actions],
            magnitudes[:, actions],
            tolerance=tolerance,
            other_kinds=other_kinds[:, actions],
            other_magnitudes=other_magnitudes[:, actions],
        )
        torch.maximum(largest, squared.masked_fill_(~comparable, -1.0).amax(dim=2), out=largest)
    if self_pairs is None:
        self_pairs = torch.eye(len(values), len(other_values), dtype=torch.bool, device=values.device)
    return (largest >= 0) & (largest < similar**2) & ~self_pairs, (largest > different**2) & ~self_pairs


#: Support outcomes as one comparable "action" of one value per scene, so that :func:`similarity_masks`
#: (and the evaluation's triplet accuracy) compare them: equal outcomes differ by 0, others by at least 1.
SUPPORT_THRESHOLD = 0.5


def support_values(support: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(values (B, 1, 3), kinds (B, 1), magnitudes (B, 1)) of the release outcomes ``support`` (B,) (indices
    into ``relsim.physics.RELEASE_OUTCOMES``) for :func:`similarity_masks` with similar = different =
    ``SUPPORT_THRESHOLD`` and any magnitude tolerance > 0 (the magnitudes are all zero): two scenes are
    similar when their outcomes are equal and different otherwise."""
    values = torch.zeros((len(support), 1, 3), dtype=torch.float32, device=support.device)
    values[:, 0, 0] = support.float()
    zeros = torch.zeros((len(support), 1), dtype=torch.long, device=support.device)
    return values, zeros, zeros.float()


def support_masks(support: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, B) bool similar and different masks by release outcome; ``support`` (B,) holds -1 for a scene
    without a release, which is neither similar nor different to any."""
    values, kinds, magnitudes = support_values(support)
    released = support >= 0
    neither = ~(released[:, None] & released[None, :]) | torch.eye(len(support), dtype=torch.bool, device=support.device)
    return similarity_masks(
        values, kinds, magnitudes, similar=SUPPORT_THRESHOLD, different=SUPPORT_THRESHOLD, tolerance=1.0, self_pairs=neither
    )


def batch_all_triplet_loss(
    embeddings: torch.Tensor, similar: torch.Tensor, different: torch.Tensor, *, margin: float, average: str = "positive"
) -> tuple[torch.Tensor, dict[str, float]]:
    """Batch-all triplet loss on squared L2 distances.

    Returns (loss, info) with info "triplets" (valid ones), "active_fraction" (share with a positive
    loss), and the loss averaged both ways, "mean_active" and "mean_all", whichever ``average`` uses.
    """
    distances = torch.cdist(embeddings.float(), embeddings.float()).pow(2)
    valid = similar[:, :, None] & different[:, None, :]  # (a, p, n)
    losses = torch.relu(distances[:, :, None] - distances[:, None, :] + margin) * valid
    total = losses.sum()
    # One read from the device for the three numbers (float64 holds the counts exactly).
    counts = torch.stack([valid.sum().double(), (losses > 1e-16).sum().double(), total.detach().double()]).tolist()
    count, active, summed = int(counts[0]), int(counts[1]), counts[2]
    if count == 0:
        return embeddings.sum() * 0.0, {"triplets": 0, "active_fraction": 0.0, "mean_active": 0.0, "mean_all": 0.0}
    info = {
        "triplets": count,
        "active_fraction": active / count,
        "mean_active": summed / max(active, 1),
        "mean_all": summed / count,
    }
    return total / (max(active, 1) if average == "positive" else count), info


@dataclass(frozen=True)
class EffectTargets:
    """Per scene and action (B, A, ...): what the losses compare.

    Attributes:
        position_ratio: dp_r (observed / desired change, see relembed.data), (B, A, 3).
        rotation: rotation vectors [rad], (B, A, 3).
        voxel_displacement: (B, A, 3) float voxels (1 cm).
        contact_mean: (B, A, 3) voxels (1 cm) from the anchor's centre; contact: (B, A) bool.
        kinds: (B, A) 0 fixed / 1 adaptive; magnitudes (B, A) [m].
        support: (B,) release outcome of each scene (index into ``relsim.physics.RELEASE_OUTCOMES``), -1
            for a scene without a release; None: no scene has one. The A actions are the pushes only.
    """

    position_ratio: torch.Tensor
    rotation: torch.Tensor
    voxel_displacement: torch.Tensor
    contact_mean: torch.Tensor
    contact: torch.Tensor
    kinds: torch.Tensor
    magnitudes: torch.Tensor
    support: torch.Tensor | None = None

    def take(self, rows: torch.Tensor) -> EffectTargets:
        """The targets of the scenes ``rows`` (a (k,) index tensor on their device)."""
        return dataclasses.replace(
            self,
            **{f.name: value[rows] for f in dataclasses.fields(self) if (value := getattr(self, f.name)) is not None},
        )


def loss_terms(
    embeddings: torch.Tensor, predictions: torch.Tensor | None, targets: EffectTargets, config: LossConfig
) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """Each switched-on term, unweighted, and statistics for logging (active triplet fractions, the
    triplet losses averaged over all valid and over the active triplets). ``predictions`` (B, A, 9) may
    be None when no prediction loss is on."""
    terms: dict[str, torch.Tensor] = {}
    stats: dict[str, float] = {}
    for name, values, similar_below, different_above in (
        ("position", targets.position_ratio, config.position_similar, config.position_different),
        ("orientation", targets.rotation, config.orientation_similar, config.orientation_different),
    ):
        if getattr(config, f"{name}_triplet") > 0:
            similar, different = similarity_masks(
                values,
                targets.kinds,
                targets.magnitudes,
                similar=similar_below,
                different=different_above,
                tolerance=config.magnitude_tolerance,
            )
            terms[f"{name}_triplet"], info = batch_all_triplet_loss(
                embeddings, similar, different, margin=config.margin, average=config.average
            )
            stats[f"{name}_active"] = info["active_fraction"]
            stats[f"{name}_triplet_mean_all"] = info["mean_all"]
            stats[f"{name}_triplet_mean_active"] = info["mean_active"]
    # Only batches with a release take part: without one the loss is the paper's, term for term.
    if config.support_triplet > 0 and targets.support is not None and bool((targets.support >= 0).any()):
        similar, different = support_masks(targets.support)
        terms["support_triplet"], info = batch_all_triplet_loss(
            embeddings, similar, different, margin=config.margin, average=config.average
        )
        stats["support_active"] = info["active_fraction"]
        stats["support_triplet_mean_all"] = info["mean_all"]
        stats["support_triplet_mean_active"] = info["mean_active"]
    if predictions is not None:
        predictions = predictions.float()
        if config.position_prediction > 0:
            terms["position_prediction"] = (predictions[..., 0:3] - targets.voxel_displacement).pow(2).sum(-1).mean()
        if config.orientation_prediction > 0:
            # Predicted in ROTATION_UNIT (0.01 rad), like the positions in voxels (see EffectHead). The paper's
            # L1 makes the head predict the median turn, which is about zero for most actions (they turn the
            # referrant by less than the 4 mrad similarity threshold); L2 predicts the mean (an option).
            error = predictions[..., 3:6] - targets.rotation / ROTATION_UNIT
            norm = error.abs() if config.orientation_norm == "l1" else error.pow(2)
            terms["orientation_prediction"] = norm.sum(-1).mean()
        if config.contact_prediction > 0:
            mask = targets.contact
            error = (predictions[..., 6:9] - targets.contact_mean).pow(2).sum(-1)
            terms["contact_prediction"] = (error * mask).sum() / mask.sum().clamp(min=1)
    if terms:  # one read from the device for all of them
        stats.update(zip(terms, torch.stack([value.detach().float() for value in terms.values()]).tolist(), strict=True))
    return terms, stats


def weighted_total(terms: dict[str, torch.Tensor], config: LossConfig, like: torch.Tensor) -> torch.Tensor:
    """The loss: each term times its weight in ``config`` (zero, on ``like``'s graph, when there is none)."""
    return sum((getattr(config, name) * value for name, value in terms.items()), like.sum() * 0.0)


def relation_losses(
    embeddings: torch.Tensor, predictions: torch.Tensor | None, targets: EffectTargets, config: LossConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted total of :func:`loss_terms` and its statistics (each term, and "total")."""
    terms, stats = loss_terms(embeddings, predictions, targets, config)
    total = weighted_total(terms, config, embeddings)
    stats["total"] = float(total.detach())
    return total, stats
