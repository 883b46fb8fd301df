"""The paper's losses: batch-all triplet losses on position and orientation effects, and prediction losses.

Similarity of two scenes m, n is decided action by action (action i of both scenes; fixed actions only
where the fixed magnitudes differ by less than ``magnitude_tolerance``, adaptive only with adaptive):

- position: the ratio dp_r = observed / desired change (desired = the commanded magnitude, which for
  adaptive actions is the centre distance; see relembed.data on this reading of the paper). Similar if |dp_r,m - dp_r,n| <
  ``position_similar`` for every compared action, different if it exceeds ``position_different`` for
  some compared action (|.| is the Euclidean norm of the 3-vector difference);
- orientation: the same with the rotation vectors [rad] and ``orientation_similar / _different``.

Scenes with no comparable action are neither. The triplet loss is batch-all on squared L2 distances:
every (a, p, n) with a != p similar and a, n different contributes relu(d(a, p) - d(a, n) + margin);
``average="positive"`` (default) averages over the triplets with a positive loss (as Schroff et al.'s
batch-all implementations do), ``"all"`` over every valid triplet.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch


@dataclass(frozen=True)
class LossConfig:
    """Switches, weights and thresholds of the losses (defaults: the paper; see ``presets``).

    Attributes:
        position_triplet, orientation_triplet: weights of the two triplet losses (0 switches off).
        position_prediction, orientation_prediction, contact_prediction: weights of the prediction losses.
    """

    position_triplet: float = 2.0
    orientation_triplet: float = 2.0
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

    def __post_init__(self) -> None:
        for name in (
            "position_triplet",
            "orientation_triplet",
            "position_prediction",
            "orientation_prediction",
            "contact_prediction",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"loss.{name} must be >= 0, got {getattr(self, name)}")
        if self.position_different < self.position_similar or self.orientation_different < self.orientation_similar:
            raise ValueError("loss: the 'different' thresholds must not be below the 'similar' ones")
        if self.average not in ("positive", "all"):
            raise ValueError(f"loss.average must be 'positive' or 'all', got {self.average!r}")


#: The paper's configurations (Table 5 ablations are presets, not code copies).
LOSS_PRESETS: dict[str, LossConfig] = {
    "paper": LossConfig(),
    "contrastive-only": LossConfig(
        position_triplet=1.0, orientation_triplet=1.0, position_prediction=0, orientation_prediction=0, contact_prediction=0
    ),
    "predictive-only": LossConfig(position_triplet=0, orientation_triplet=0),
    "no-contact-predictive": LossConfig(position_triplet=0, orientation_triplet=0, contact_prediction=0),
    "position-only": LossConfig(orientation_triplet=0, orientation_prediction=0, contact_prediction=0),
}


def comparable_actions(kinds: torch.Tensor, magnitudes: torch.Tensor, *, tolerance: float) -> torch.Tensor:
    """(B, B, A) bool: whether action i of scenes m and n may be compared.

    Args:
        kinds: (B, A) 0 for fixed, 1 for adaptive actions.
        magnitudes: (B, A) commanded magnitudes [m].
    """
    same_kind = kinds[:, None, :] == kinds[None, :, :]
    close = (magnitudes[:, None, :] - magnitudes[None, :, :]).abs() < tolerance
    return same_kind & ((kinds[:, None, :] == 1) | close)


def similarity_masks(
    values: torch.Tensor, comparable: torch.Tensor, *, similar: float, different: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, B) bool similar and different masks from per-action effect vectors ``values`` (B, A, 3)."""
    distance = torch.linalg.vector_norm(values[:, None] - values[None, :], dim=-1)  # (B, B, A)
    any_compared = comparable.any(dim=-1)
    all_close = torch.where(comparable, distance < similar, torch.ones_like(comparable)).all(dim=-1) & any_compared
    some_far = (comparable & (distance > different)).any(dim=-1)
    eye = torch.eye(len(values), dtype=torch.bool, device=values.device)
    return all_close & ~eye, some_far & ~eye


def batch_all_triplet_loss(
    embeddings: torch.Tensor, similar: torch.Tensor, different: torch.Tensor, *, margin: float, average: str = "positive"
) -> tuple[torch.Tensor, dict[str, float]]:
    """Batch-all triplet loss on squared L2 distances; returns (loss, {"triplets", "active_fraction"})."""
    distances = torch.cdist(embeddings.float(), embeddings.float()).pow(2)
    valid = similar[:, :, None] & different[:, None, :]  # (a, p, n)
    losses = torch.relu(distances[:, :, None] - distances[:, None, :] + margin) * valid
    count = int(valid.sum())
    active = int((losses > 1e-16).sum())
    if count == 0:
        return embeddings.sum() * 0.0, {"triplets": 0, "active_fraction": 0.0}
    denominator = max(active, 1) if average == "positive" else count
    return losses.sum() / denominator, {"triplets": count, "active_fraction": active / count}


@dataclass(frozen=True)
class EffectTargets:
    """Per scene and action (B, A, ...): what the losses compare.

    Attributes:
        position_ratio: dp_r (observed voxels / desired), (B, A, 3).
        rotation: rotation vectors [rad], (B, A, 3).
        voxel_displacement: (B, A, 3) float voxels.
        contact_mean: (B, A, 3) [m]; contact: (B, A) bool.
        kinds: (B, A) 0 fixed / 1 adaptive; magnitudes (B, A) [m].
    """

    position_ratio: torch.Tensor
    rotation: torch.Tensor
    voxel_displacement: torch.Tensor
    contact_mean: torch.Tensor
    contact: torch.Tensor
    kinds: torch.Tensor
    magnitudes: torch.Tensor


def relation_losses(
    embeddings: torch.Tensor, predictions: torch.Tensor | None, targets: EffectTargets, config: LossConfig
) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted total and each term (for logging). ``predictions`` (B, A, 9) may be None when no
    prediction loss is on."""
    terms: dict[str, torch.Tensor] = {}
    stats: dict[str, float] = {}
    comparable = comparable_actions(targets.kinds, targets.magnitudes, tolerance=config.magnitude_tolerance)
    for name, values, similar_below, different_above in (
        ("position", targets.position_ratio, config.position_similar, config.position_different),
        ("orientation", targets.rotation, config.orientation_similar, config.orientation_different),
    ):
        if getattr(config, f"{name}_triplet") > 0:
            similar, different = similarity_masks(values, comparable, similar=similar_below, different=different_above)
            terms[f"{name}_triplet"], info = batch_all_triplet_loss(
                embeddings, similar, different, margin=config.margin, average=config.average
            )
            stats[f"{name}_active"] = info["active_fraction"]
    if predictions is not None:
        predictions = predictions.float()
        if config.position_prediction > 0:
            terms["position_prediction"] = (predictions[..., 0:3] - targets.voxel_displacement).pow(2).sum(-1).mean()
        if config.orientation_prediction > 0:
            terms["orientation_prediction"] = (predictions[..., 3:6] - targets.rotation).abs().sum(-1).mean()
        if config.contact_prediction > 0:
            mask = targets.contact
            error = (predictions[..., 6:9] - targets.contact_mean).pow(2).sum(-1)
            terms["contact_prediction"] = (error * mask).sum() / mask.sum().clamp(min=1)
    total = sum((getattr(config, name) * value for name, value in terms.items()), embeddings.sum() * 0.0)
    stats.update({name: float(value.detach()) for name, value in terms.items()})
    stats["total"] = float(total.detach())
    return total, stats
