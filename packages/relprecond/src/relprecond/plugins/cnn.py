"""Built-in plugin: the paper's visual baselines, 3-D CNNs on the whole scene grid.

``resnet18`` and ``resnet34`` (the encoder's 3-D ResNets, pooled to 512, FC 64, FC 1) and ``vgg`` (VGG*: six
3-D convolutions, flattened to 512, FC 256, 64, 1) read the scene grid with its occupancy and task-label
channels. On CUDA they run in the channels-last layout under bf16 autocast (``precision``; fp32 on the
CPU). Architectures, our reading of VGG*'s 512, the training grids and the precision's measurements:
docs/design/preconditions.md.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from torch import nn

from relembed.models import RESNET_LAYERS, ResNet3D
from relprecond import ModelSpec, hookimpl
from relprecond.inputs import SceneInputs
from relprecond.plugins import ModelContext
from relprecond.training import ScaledOptions, TorchEstimator, TrainOptions

#: The CNNs' training at each scale: the paper's grid of learning rates {1e-3, 1e-4} and batch sizes
#: {4, 8, 16}; one learning rate and one batch size at the quick and demo scales; no decay. At the quick
#: scale the folds stop 2 epochs after their best: with 12 epochs and a patience of 4, selection chose
#: none later than the fifth on its 12 to 32 training scenes, and the CNNs took half its plugin time.
CNN_TRAINING = ScaledOptions(
    paper=TrainOptions(learning_rates=(1e-3, 1e-4), batch_sizes=(4, 8, 16), epochs=60, patience=15, lr_decay=1.0, folds=5),
    quick=TrainOptions(learning_rates=(1e-3,), batch_sizes=(8,), epochs=8, patience=2, lr_decay=1.0, folds=3),
    demo=TrainOptions(learning_rates=(1e-3,), batch_sizes=(8,), epochs=6, patience=3, lr_decay=1.0, folds=3),
)


#: What the CNNs compute in on CUDA: "bf16" (autocast; the weights, Adam and the loss stay float32) or "fp32".
CUDA_PRECISIONS = ("bf16", "fp32")


def _grid(scene: SceneInputs) -> np.ndarray:
    if scene.grid is None:
        raise ValueError("a CNN baseline needs the scene grid input (consumes 'grid')")
    return scene.grid


def grid_batch(scenes: Sequence[SceneInputs], device: str) -> torch.Tensor:
    """(B, C, L, W, H) float32 scene grids."""
    return torch.as_tensor(np.stack([_grid(s) for s in scenes]), device=device)


class GridCollate:
    """The collate function of one training run: (B, C, L, W, H) float32 scene grids, as
    :func:`grid_batch`, each scene's grid sent to the device once and kept until the run's training ends
    (:meth:`release`), so that a batch is stacked on the device: on a GPU the host's stack and copy of a
    batch cost more than a ResNet-18's training step (docs/design/preconditions.md)."""

    def __init__(self) -> None:
        self._kept: dict[tuple[int, str], tuple[SceneInputs, torch.Tensor]] | None = {}

    def __call__(self, scenes: Sequence[SceneInputs], device: str) -> torch.Tensor:
        if self._kept is None:
            return grid_batch(scenes, device)
        rows = []
        for scene in scenes:
            key = (id(scene), device)  # the scene is kept with its grid, so that its id stays its own
            if key not in self._kept:
                self._kept[key] = (scene, torch.as_tensor(_grid(scene), device=device))
            rows.append(self._kept[key][1])
        return torch.stack(rows)

    def release(self) -> None:
        """Drop the kept grids; from now on every batch is made as :func:`grid_batch` makes it."""
        self._kept = None


def _grid_collate(_scenes: Sequence[SceneInputs]) -> GridCollate:
    """A fresh :class:`GridCollate` for a run (``prepare``: the grids need no standardisation)."""
    return GridCollate()


def _released_collate(_arrays: dict[str, np.ndarray]) -> GridCollate:
    """The collate of a saved model (``restore_collate``): it keeps no grid."""
    collate = GridCollate()
    collate.release()
    return collate


def _built_on(build: Callable[[], nn.Module], device: str) -> nn.Module:
    """``build()`` on CUDA: built on the card (on one host thread a ResNet-18's initialisation takes a good
    part of a second, and a cell builds 40), its convolutions' weights channels-last (cuDNN's 3-D kernels
    are: contiguous tensors are converted at each convolution); on the CPU as it is."""
    if torch.device(device).type != "cuda":
        return build()
    with torch.device(device):
        module = build()
    return module.to(memory_format=torch.channels_last_3d)  # type: ignore[call-overload]  # torch's stubs lack it


def _estimator(build: Callable[[], nn.Module], training: ScaledOptions, context: ModelContext) -> TorchEstimator:
    return TorchEstimator(partial(_built_on, build, context.device), None, training.at(context.scale), seed=context.seed,
                          device=context.device, prepare=_grid_collate, restore_collate=_released_collate,
                          graphs=True)  # fmt: skip


def _check_precision(precision: str) -> None:
    if precision not in CUDA_PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(CUDA_PRECISIONS)}, got {precision!r}")


def _on_device(grids: torch.Tensor, precision: str) -> tuple[torch.Tensor, torch.autocast]:
    """``grids`` and the autocast a CNN's convolutions run them under: on CUDA channels-last, and bf16 with
    "bf16"; on the CPU as they are, in float32. The FC head runs in float32 (:func:`_head`)."""
    cuda = grids.is_cuda
    laid = grids.contiguous(memory_format=torch.channels_last_3d) if cuda else grids
    return laid, torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda and precision == "bf16")


def _grid_channels(context: ModelContext) -> int:
    if context.grid_channels is None:
        raise ValueError("a CNN baseline needs the scene grid input (consumes 'grid')")
    return context.grid_channels


def _head(head: nn.Module, features: torch.Tensor) -> torch.Tensor:
    """The (B,) logits of the FC ``head`` on (B, F) ``features``, in float32 also under autocast (bf16 logits
    would round the loss that selection ranks ties by)."""
    with torch.autocast("cuda", enabled=False):
        return head(features.float())[:, 0]


@dataclass(frozen=True, kw_only=True)
class ResNetBaselineConfig:
    """A 3-D ResNet baseline: the trunk's depth ("resnet18" or "resnet34", :data:`relembed.models.RESNET_LAYERS`),
    the head FC ``head_hidden``, ReLU, FC 1, the training at each scale, and the ``precision`` on CUDA
    (:data:`CUDA_PRECISIONS`)."""

    depth: str
    head_hidden: int = 64
    training: ScaledOptions = CNN_TRAINING
    precision: str = "bf16"

    def __post_init__(self) -> None:
        _check_precision(self.precision)

    def estimator(self, context: ModelContext) -> TorchEstimator:
        build = partial(ResNetBaseline, self, _grid_channels(context))
        return _estimator(build, self.training, context)


@dataclass(frozen=True, kw_only=True)
class VGGBaselineConfig:
    """VGG*: 3-D convolutions of ``kernels`` and ``widths`` (padding ``padding``, stride 1), each followed
    by ReLU and a 2^3 max-pool but the last, which is averaged down to ``pooled``^3; then an FC layer of
    each width of ``head`` with ReLU, and FC 1; the training at each scale, and the ``precision`` on CUDA
    (:data:`CUDA_PRECISIONS`)."""

    kernels: tuple[int, ...] = (5, 5, 3, 3, 3, 3)
    widths: tuple[int, ...] = (16, 32, 32, 64, 64, 64)
    padding: int = 2
    pooled: int = 2
    head: tuple[int, ...] = (256, 64)
    training: ScaledOptions = CNN_TRAINING
    precision: str = "bf16"

    def __post_init__(self) -> None:
        _check_precision(self.precision)

    def estimator(self, context: ModelContext) -> TorchEstimator:
        build = partial(VGGBaseline, self, _grid_channels(context))
        return _estimator(build, self.training, context)


class ResNetBaseline(nn.Module):
    """A 3-D ResNet trunk, FC ``head_hidden``, ReLU, FC 1."""

    def __init__(self, config: ResNetBaselineConfig, channels: int) -> None:
        super().__init__()
        self.precision = config.precision
        self.trunk = ResNet3D(RESNET_LAYERS[config.depth], in_channels=channels)
        self.head = nn.Sequential(
            nn.Linear(self.trunk.features, config.head_hidden), nn.ReLU(inplace=True), nn.Linear(config.head_hidden, 1)
        )

    def forward(self, grids: torch.Tensor) -> torch.Tensor:
        grids, autocast = _on_device(grids, self.precision)
        with autocast:
            features = self.trunk(grids)
        return _head(self.head, features)


class VGGBaseline(nn.Module):
    """VGG*: convolutions with ReLU and 2^3 max-pools, the last averaged to ``pooled``^3 features, the FC head."""

    def __init__(self, config: VGGBaselineConfig, channels: int) -> None:
        super().__init__()
        self.precision = config.precision
        layers: list[nn.Module] = []
        for kernel, width in zip(config.kernels, config.widths, strict=True):
            layers += [
                nn.Conv3d(channels, width, kernel, padding=config.padding),
                nn.ReLU(inplace=True),
                nn.MaxPool3d(2, ceil_mode=True),
            ]
            channels = width
        self.body = nn.Sequential(*layers[:-1], nn.AdaptiveAvgPool3d(config.pooled))  # the last pool averages
        head: list[nn.Module] = []
        features = channels * config.pooled**3
        for width in config.head:
            head += [nn.Linear(features, width), nn.ReLU(inplace=True)]
            features = width
        self.head = nn.Sequential(*head, nn.Linear(features, 1))

    def forward(self, grids: torch.Tensor) -> torch.Tensor:
        grids, autocast = _on_device(grids, self.precision)
        with autocast:
            features = torch.flatten(self.body(grids), 1)
        return _head(self.head, features)


@hookimpl
def relprecond_models() -> list[ModelSpec]:
    resnets = [
        ModelSpec(
            name=depth,
            factory=ResNetBaselineConfig(depth=depth).estimator,
            consumes=("grid",),
            description=f"3-D {depth[:6].capitalize()}-{depth[6:]} on the scene grid with task labels (paper: visual baseline)",
        )
        for depth in ("resnet18", "resnet34")
    ]
    vgg = ModelSpec(
        name="vgg",
        factory=VGGBaselineConfig().estimator,
        consumes=("grid",),
        description="VGG*: six 3-D convolutions on the scene grid with task labels (paper: VGG*)",
    )
    return [*resnets, vgg]
