"""Built-in plugin: the paper's visual baselines, 3-D CNNs on the whole scene grid.

- ``resnet18``, ``resnet34``: the 3-D ResNets of Hara et al. as in the relation encoder (no BatchNorm, a
  stride-2 first convolution; :class:`relembed.models.ResNet3D`), globally pooled to 512 features, then
  FC 64, ReLU, FC 1 (appendix, "Architecture Details: Baselines").
- ``vgg``: VGG*: six 3-D convolutions with kernels 5, 5, 3, 3, 3, 3, padding 2, stride 1, each followed by
  ReLU, flattened to 512, then FC 256, 64 and 1. The paper's stride-1 convolutions alone would flatten a
  100^3 grid to millions of features, not 512; here each convolution is followed by a 2 x 2 x 2 max-pool
  and the last one averaged down to 64 channels x 2^3 = 512 (our reading of "flattened to a 512
  dimensional vector").

The input is the scene grid with its occupancy channel and the task's label channels (knife / food /
distractor; remove / block), the paper's second input format without object ids, which the paper
found to generalise worse for unstacking. Training: the shared loop with the paper's grid of learning
rates {1e-3, 1e-4} and batch sizes {4, 8, 16}; ``quick`` runs one learning rate (1e-3) and one batch
size (8) for at most 12 epochs (the CPU pipeline), ``demo`` six epochs (to show the pipeline, not to
measure it).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from relembed.models import RESNET_LAYERS, ResNet3D
from relprecond.hookspecs import hookimpl
from relprecond.inputs import SceneInputs
from relprecond.plugins import ModelContext
from relprecond.training import TorchEstimator, TrainOptions


def grid_batch(scenes: Sequence[SceneInputs], device: str) -> torch.Tensor:
    """(B, C, L, W, H) float32 scene grids."""
    return torch.as_tensor(np.stack([s.grid for s in scenes]), device=device)


class ResNetBaseline(nn.Module):
    """A 3-D ResNet trunk, FC 64, ReLU, FC 1."""

    def __init__(self, depth: str, channels: int) -> None:
        super().__init__()
        self.trunk = ResNet3D(RESNET_LAYERS[depth], in_channels=channels)
        self.head = nn.Sequential(nn.Linear(self.trunk.features, 64), nn.ReLU(inplace=True), nn.Linear(64, 1))

    def forward(self, grids: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(grids))[:, 0]


class VGGBaseline(nn.Module):
    """VGG*: six convolutions (k 5, 5, 3, 3, 3, 3; padding 2) with ReLU and 2^3 max-pools, 512 features,
    FC 256, 64, 1."""

    KERNELS = (5, 5, 3, 3, 3, 3)
    WIDTHS = (16, 32, 32, 64, 64, 64)

    def __init__(self, channels: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for kernel, width in zip(self.KERNELS, self.WIDTHS, strict=True):
            layers += [nn.Conv3d(channels, width, kernel, padding=2), nn.ReLU(inplace=True), nn.MaxPool3d(2, ceil_mode=True)]
            channels = width
        self.body = nn.Sequential(*layers[:-1], nn.AdaptiveAvgPool3d(2))  # the last pool averages down to 2^3
        self.head = nn.Sequential(
            nn.Linear(64 * 8, 256), nn.ReLU(inplace=True), nn.Linear(256, 64), nn.ReLU(inplace=True), nn.Linear(64, 1)
        )

    def forward(self, grids: torch.Tensor) -> torch.Tensor:
        return self.head(torch.flatten(self.body(grids), 1))[:, 0]


def _options(context: ModelContext) -> TrainOptions:
    if context.scale == "paper":
        return TrainOptions(learning_rates=(1e-3, 1e-4), batch_sizes=(4, 8, 16), epochs=60, patience=15, lr_decay=1.0, folds=5)
    if context.scale == "quick":
        return TrainOptions(learning_rates=(1e-3,), batch_sizes=(8,), epochs=12, patience=4, lr_decay=1.0, folds=3)
    return TrainOptions(learning_rates=(1e-3,), batch_sizes=(8,), epochs=6, patience=3, lr_decay=1.0, folds=3)


def _estimator(context: ModelContext, build) -> TorchEstimator:
    return TorchEstimator(build, grid_batch, _options(context), seed=context.seed, device=context.device)


@hookimpl
def register_models(register) -> None:
    for depth in ("resnet18", "resnet34"):
        register(
            depth,
            lambda c, depth=depth: _estimator(c, lambda: ResNetBaseline(depth, c.grid_channels)),
            consumes=("grid",),
            description=f"3-D {depth[:6].capitalize()}-{depth[6:]} on the scene grid with task labels (paper: visual baseline)",
        )
    register(
        "vgg",
        lambda c: _estimator(c, lambda: VGGBaseline(c.grid_channels)),
        consumes=("grid",),
        description="VGG*: six 3-D convolutions on the scene grid with task labels (paper: VGG*)",
    )
