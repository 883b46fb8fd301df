"""The settings of a training run (:class:`TrainConfig`) and its named presets (:data:`PRESETS`).

Sizes are in voxels, ``extent`` in metres; :func:`encoder_autocast` and :func:`uses_channels_last` say
how a config runs the encoder on a device (bf16 and channels-last on CUDA only).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import torch

from relembed.augment import AUGMENTATIONS, AugmentConfig
from relembed.data import POSITION_RATIOS
from relembed.losses import LOSS_PRESETS, LossConfig
from relembed.models import ENCODERS, build_encoder
from relvox import Grid
from relvox.checks import non_negative_int, positive, positive_int
from relvox.options import option


@dataclass(frozen=True)
class TrainConfig:
    """One training run; ``seed`` fixes initialisation, split and batch order.

    Attributes:
        model: "resnet18" (paper), "resnet10", "resnet34" or "small" (the authors' code).
        grid: voxels per axis of the pair grid; ``extent`` is its half width [m] (paper: 100, 0.5 -> 1 cm).
        voxel_samples, voxel_fill: supersampling of the voxelizer (coarse grids need it, or a 4 cm object can
            fall between voxel centres): a voxel is full when ``voxel_fill`` of its ``voxel_samples^3`` sub-points are.
        pool: adaptive average pooling cells of the ResNet trunk (features = 512 * prod(pool)); the paper's
            1536 features are ``(3, 1, 1)`` at 100^3 (its ``paper`` preset).
        losses: name of a loss preset (``relembed.losses.LOSS_PRESETS``).
        support_triplet: weight of the support triplet loss on the release outcomes, in place of the
            preset's (None: the preset's; 0: off, the ablation).
        position_ratio: "commanded" (default) or "literal", the reading of the paper's position ratio
            (see :mod:`relembed.data`).
        residual: the effect head predicts the voxel displacement as a correction of the commanded one
            (see :class:`relembed.models.EffectHead`).
        bf16, channels_last: CUDA only.
        orientation_loss: norm of the orientation prediction loss, "l1" (the paper) or "l2" (see
            :class:`relembed.losses.LossConfig`).
        head_epochs: after the joint epochs, epochs of fitting the effect head alone on the trained
            encoder's frozen embeddings of the training scenes, L2 on every target (0, the paper: none;
            see :func:`relembed.train.fit_head`).
        augment: "sensor" (default) trains on grids with the sensor's errors (:mod:`relembed.augment`,
            probabilities ``sensor_errors``), "none" on the exact grids (the paper, and runs of before).
        gradient_norms: each epoch's first batch also records every loss term's gradient norm
            (``grad_<term>`` in the history), at one extra backward pass a term: about a quarter of a small
            CPU run's time (8 batches an epoch), so the ``cpu-small`` preset leaves it off.
    """

    model: str = option("resnet18", help="the encoder", choices=ENCODERS)
    grid: int = option(100, help="voxels per axis (the grid spans +-extent)", minimum=8)
    extent: float = 0.5
    pool: tuple[int, int, int] = option(
        (1, 1, 1),
        help="ResNet trunk pooling cells (features = 512 x X x Y x Z; the paper preset's 3 1 1 gives its 1536)",
        minimum=1,
        metavar=("X", "Y", "Z"),
    )
    voxel_samples: int = 1
    voxel_fill: float = 0.5
    batch_size: int = option(256, help="scenes per batch", minimum=2)
    lr: float = option(3e-4, help="learning rate of Adam", minimum=0, exclusive_minimum=True)
    epochs: int = option(10, help="epochs of joint training", minimum=1)
    losses: str = option("paper", help="loss preset (ablations of the paper's Table 5)", choices=sorted(LOSS_PRESETS))
    support_triplet: float | None = option(
        None,
        help="weight of the support triplet loss on the release outcomes (0: off, the ablation)",
        minimum=0,
        default_text="the loss preset's",
    )
    validation_fraction: float = 0.1
    seed: int = option(0, help="seed of the initialisation, the split and the batch order", minimum=0)
    position_ratio: str = option(
        "commanded",
        help="reading of the paper's position ratio: commanded or literal (an ablation; see relembed.data)",
        choices=POSITION_RATIOS,
    )
    residual: bool = option(
        True, help="predict the voxel displacement as a correction of the commanded one (--no-residual: directly, the paper)"
    )
    bf16: bool = option(True, help="bfloat16 autocast on CUDA")
    channels_last: bool = option(True, help="channels-last memory layout of the encoder on CUDA")
    orientation_loss: str = option(
        "l1", help="norm of the orientation prediction loss: l1 (the paper) or l2 (predicts the mean turn)", choices=("l1", "l2")
    )
    head_epochs: int = option(
        0,
        help="after the epochs, fit the effect head alone for this many epochs on the frozen embeddings (L2 on every "
        "target; 0: the paper; with --resume also on a finished run, from its joint head)",
        minimum=0,
    )
    augment: str = option(
        "sensor",
        help="training grids: sensor (with the sensor's holes, bleeding and calibration offsets) or none (exact, the paper)",
        choices=AUGMENTATIONS,
    )
    sensor_errors: AugmentConfig = field(default_factory=AugmentConfig)
    gradient_norms: bool = option(
        True, help="record each loss term's gradient norm on every epoch's first batch (one backward pass a term)"
    )

    def __post_init__(self) -> None:
        if self.losses not in LOSS_PRESETS:
            raise ValueError(f"unknown loss preset {self.losses!r}; known: {', '.join(LOSS_PRESETS)}")
        if self.support_triplet is not None and not (
            isinstance(self.support_triplet, (int, float))
            and not isinstance(self.support_triplet, bool)
            and self.support_triplet >= 0
        ):
            raise ValueError(f"support_triplet must be a number >= 0, got {self.support_triplet!r}")
        if self.orientation_loss not in ("l1", "l2"):
            raise ValueError(f"orientation_loss must be 'l1' (the paper) or 'l2', got {self.orientation_loss!r}")
        if self.position_ratio not in POSITION_RATIOS:
            raise ValueError(f"position_ratio must be one of {', '.join(POSITION_RATIOS)}, got {self.position_ratio!r}")
        if self.augment not in AUGMENTATIONS:
            raise ValueError(f"augment must be one of {', '.join(AUGMENTATIONS)}, got {self.augment!r}")
        if isinstance(self.sensor_errors, dict):  # as a checkpoint stores it
            object.__setattr__(self, "sensor_errors", AugmentConfig(**self.sensor_errors))
        object.__setattr__(self, "pool", tuple(int(v) for v in self.pool))
        if len(self.pool) != 3 or min(self.pool) < 1:
            raise ValueError(f"pool must be three integers >= 1, got {self.pool!r}")
        for name in ("grid", "batch_size", "epochs", "voxel_samples"):
            positive_int(name, getattr(self, name))
        non_negative_int("head_epochs", self.head_epochs)
        if self.head_epochs and not any(
            getattr(LOSS_PRESETS[self.losses], f"{name}_prediction") for name in ("position", "orientation", "contact")
        ):
            raise ValueError(f"head_epochs needs a prediction loss, and the {self.losses!r} losses have none")
        if self.batch_size < 2:
            raise ValueError("batch_size must be >= 2: the triplet losses compare scenes within a batch")
        positive("lr", self.lr)
        positive("extent", self.extent)
        if self.model not in ENCODERS:
            raise ValueError(f"unknown model {self.model!r}; known: {', '.join(ENCODERS)}")
        # The ResNets take any grid (padding, adaptive pooling); the small model's convolutions need room.
        if self.model == "small" and not _grid_fits(self.model, self.grid):
            smallest = next(g for g in range(self.grid + 1, 10 * self.grid + 64) if _grid_fits(self.model, g))
            raise ValueError(
                f"grid {self.grid} is too small for the {self.model} model: its convolutions need grid >= {smallest}"
            )

    @property
    def voxel_grid(self) -> Grid:
        return Grid.centered(self.grid, 2 * self.extent / self.grid)

    @property
    def loss_config(self) -> LossConfig:
        norm = cast(Literal["l1", "l2"], self.orientation_loss)  # __post_init__ checked it
        preset = LOSS_PRESETS[self.losses]
        support = preset.support_triplet if self.support_triplet is None else float(self.support_triplet)
        return dataclasses.replace(preset, orientation_norm=norm, support_triplet=support)


def _grid_fits(model: str, grid: int) -> bool:
    """Whether ``model`` can take grid^3 inputs: the small model measures its output on a zero input when
    built, which on PyTorch's meta device costs neither memory nor computation and fails if a kernel
    is larger than its input."""
    try:
        with torch.device("meta"):
            build_encoder(model, grid=grid)
    except RuntimeError:
        return False
    return True


#: Named starting points: the paper's setting, and one that trains in minutes on a laptop CPU.
PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(pool=(3, 1, 1)),
    "cpu-small": TrainConfig(
        model="small",
        grid=48,
        voxel_samples=2,
        voxel_fill=0.125,
        batch_size=32,
        lr=1e-3,
        epochs=15,
        bf16=False,
        channels_last=False,
        gradient_norms=False,
    ),
}


def uses_channels_last(config: TrainConfig, device: str) -> bool:
    """Whether the encoder takes channels-last grids on ``device`` (CUDA only)."""
    return device != "cpu" and config.channels_last


def encoder_autocast(config: TrainConfig, device: str) -> Any:
    """The autocast context the encoder runs in on ``device``: bf16 on CUDA when configured, else none."""
    if device != "cpu" and config.bf16:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return torch.autocast("cpu", enabled=False)
