"""relembed: relation encoders trained on simulated pair interactions with triplet and prediction losses."""

from relembed.checkpoint import load_checkpoint
from relembed.config import PRESETS, TrainConfig
from relembed.losses import LOSS_PRESETS, LossConfig, batch_all_triplet_loss, relation_losses, similarity_masks
from relembed.models import ENCODERS, EffectHead, RelationEncoder, build_encoder, embed
from relembed.train import train
from relembed.validation import evaluate

__version__ = "0.1.0"

__all__ = [
    "ENCODERS",
    "LOSS_PRESETS",
    "PRESETS",
    "EffectHead",
    "LossConfig",
    "RelationEncoder",
    "TrainConfig",
    "batch_all_triplet_loss",
    "build_encoder",
    "embed",
    "evaluate",
    "load_checkpoint",
    "relation_losses",
    "similarity_masks",
    "train",
]
