"""Relation encoders (3D ResNet-10/18/34 without BatchNorm, the authors' small conv model) and the effect head.

The ResNets follow Hara et al. (2018) with the paper's changes (no BatchNorm, first-conv stride 2), end in an
adaptive average pool to ``pool`` cells (512 * prod(pool) features; (3, 1, 1) gives the paper's 1536), then
FC 512, ReLU, FC 256 = the relation embedding. Grids are in voxels; docs/design/encoder.md lists the spatial
sizes per grid.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from relembed.stem import ResNetStem
from relsim.physics import VOXEL_GRID

#: Blocks per stage of each ResNet depth.
RESNET_LAYERS: dict[str, tuple[int, int, int, int]] = {
    "resnet10": (1, 1, 1, 1),
    "resnet18": (2, 2, 2, 2),
    "resnet34": (3, 4, 6, 3),
}
#: The encoder names :func:`build_encoder` knows.
ENCODERS: tuple[str, ...] = (*RESNET_LAYERS, "small")
EMBEDDING_SIZE = 256
#: Action input of the effect head: displacement (direction x magnitude, in ACTION_SCALE) (3) and one-hot fixed / adaptive (2).
ACTION_SIZE = 5
#: Unit of the action displacement fed to the effect head [m]: 10 cm, so that inputs are of order one.
ACTION_SCALE = 0.1
#: Voxel [m] of the position-like targets (voxel displacement, contact mean): relsim's 1 cm pair grid.
TARGET_VOXEL = VOXEL_GRID.voxel_size
#: Unit [rad] of the predicted orientation change: 0.01 rad, so that it is of order one like the voxels.
ROTATION_UNIT = 0.01
#: Effect head output: voxel displacement (3), orientation change (3), contact mean (3).
EFFECT_SIZE = 9


class BasicBlock(nn.Module):
    """Two 3x3x3 convolutions with a residual connection (no BatchNorm)."""

    def __init__(self, channels_in: int, channels_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv3d(channels_in, channels_out, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv3d(channels_out, channels_out, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = (
            nn.Conv3d(channels_in, channels_out, 1, stride=stride)
            if stride != 1 or channels_in != channels_out
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.conv1(x))
        return self.relu(self.conv2(out) + self.shortcut(x))


class ResNet3D(nn.Module):
    """The 3D ResNet trunk: (N, C, L, W, H) -> (N, 512 * prod(pool))."""

    def __init__(self, layers: Sequence[int], *, in_channels: int = 3, pool: Sequence[int] = (1, 1, 1)) -> None:
        super().__init__()
        self.stem = ResNetStem(in_channels)  # conv1 7^3 / 2, ReLU, max pool 3^3 / 2: the same values, computed faster
        stages, channels = [], 64
        for index, (count, width) in enumerate(zip(layers, (64, 128, 256, 512), strict=True)):
            blocks = [BasicBlock(channels, width, 1 if index == 0 else 2)]
            blocks += [BasicBlock(width, width, 1) for _ in range(count - 1)]
            stages.append(nn.Sequential(*blocks))
            channels = width
        self.stages = nn.Sequential(*stages)
        self.pool = nn.AdaptiveAvgPool3d(tuple(pool))
        self.features = 512 * int(torch.tensor(pool).prod())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.pool(self.stages(self.stem(x))), 1)


class SmallConv3D(nn.Module):
    """The authors' own small encoder: Conv3d 3->64 k3 s2, 64->64 k5 s2, 64->32 k3 s2, 32->16 k3 s1, ReLUs."""

    def __init__(self, *, grid: int, in_channels: int = 3) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv3d(in_channels, 64, 3, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv3d(64, 64, 5, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv3d(64, 32, 3, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv3d(32, 16, 3, stride=1),
            nn.ReLU(inplace=True),
        )
        with torch.no_grad():
            self.features = int(self.body(torch.zeros(1, in_channels, grid, grid, grid)).numel())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.flatten(self.body(x), 1)


class RelationEncoder(nn.Module):
    """f_rel: a (N, 3, L, W, H) pair grid -> (N, 256) relation embedding (trunk, FC 512, ReLU, FC 256)."""

    def __init__(self, trunk: ResNet3D | SmallConv3D) -> None:
        super().__init__()
        self.trunk = trunk
        self.head = nn.Sequential(nn.Linear(trunk.features, 512), nn.ReLU(inplace=True), nn.Linear(512, EMBEDDING_SIZE))

    def forward(self, grids: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(grids))


class EffectHead(nn.Module):
    """[embedding (256), action (5)] -> 128 -> 64 -> 9 effects: voxel displacement (voxels), orientation
    change (in ROTATION_UNIT = 0.01 rad), contact mean (voxels, relative to the anchor's centre).

    The orientation change is predicted in centiradians for the reason the positions are in voxels:
    rotations of a few milliradians put the L1 term far below the others and below the output jitter of
    an Adam step (a head predicting radians stayed 4 times worse than predicting no turn at all).

    With ``residual`` (the default) the network predicts the voxel displacement as a correction of the
    commanded displacement (the action's own vector in voxels), so that an untrained head already says
    "the referrant moves as commanded" and training spends its capacity on what the anchor changes. The
    paper predicts the displacement directly (``residual=False``). The last layer starts near zero
    (weights of standard deviation 1e-3, zero bias): an untrained head predicts about the trivial answer
    (no turn, no contact offset, and with ``residual`` the commanded motion), from which training leads
    away only by learning, instead of starting from random outputs whose L1 orientation error alone was
    ten times that of predicting zero (0.143 against 0.012 rad on held-out scenes).
    """

    def __init__(self, *, residual: bool = True) -> None:
        super().__init__()
        self.residual = residual
        self.net = nn.Sequential(
            nn.Linear(EMBEDDING_SIZE + ACTION_SIZE, 128),
            nn.ReLU(inplace=True),
            nn.Linear(128, 64),
            nn.ReLU(inplace=True),
            nn.Linear(64, EFFECT_SIZE),
        )
        last = self.net[-1]
        assert isinstance(last, nn.Linear)
        nn.init.normal_(last.weight, std=1e-3)
        nn.init.zeros_(last.bias)

    def forward(self, embedding: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """embedding (N, 256) and actions (N, A, 5) -> (N, A, 9)."""
        expanded = embedding[:, None, :].expand(-1, actions.shape[1], -1)
        out = self.net(torch.cat([expanded, actions], dim=-1))
        if not self.residual:
            return out
        commanded = actions[..., :3].to(out.dtype) * (ACTION_SCALE / TARGET_VOXEL)
        return torch.cat([out[..., :3] + commanded, out[..., 3:]], dim=-1)


def build_encoder(name: str, *, grid: int, pool: Sequence[int] = (1, 1, 1)) -> RelationEncoder:
    """The relation encoder ``name`` (see :data:`ENCODERS`) for ``grid``^3 inputs; unknown names list the known ones."""
    if name in RESNET_LAYERS:
        return RelationEncoder(ResNet3D(RESNET_LAYERS[name], pool=pool))
    if name == "small":
        return RelationEncoder(SmallConv3D(grid=grid))
    raise ValueError(f"unknown encoder {name!r}; known: {', '.join(ENCODERS)}")


@torch.no_grad()
def embed(encoder: RelationEncoder, pair_grids: torch.Tensor, *, batch_size: int = 64, device: str | None = None) -> torch.Tensor:
    """(N, 256) float32 relation embeddings of (N, 3, L, W, H) pair grids (bool or float), in eval mode, in
    batches of ``batch_size``, on ``device`` (default: where the encoder is); returned on that device."""
    if pair_grids.ndim != 5 or pair_grids.shape[1] != 3:
        raise ValueError(f"pair_grids must have shape (N, 3, L, W, H), got {tuple(pair_grids.shape)}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    device = device or str(next(encoder.parameters()).device)
    was_training = encoder.training
    encoder.eval()
    try:
        parts = [
            encoder(pair_grids[i : i + batch_size].to(device).float()).float() for i in range(0, len(pair_grids), batch_size)
        ]
    finally:
        encoder.train(was_training)
    return torch.cat(parts) if parts else torch.zeros(0, EMBEDDING_SIZE, device=device)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def conv_flops(module: nn.Module, grid: int, channels: int = 3) -> int:
    """Multiply-accumulates x 2 of one forward pass of ``module`` on a (1, channels, grid^3) input (convs + linears)."""
    total = 0

    def conv_hook(layer: nn.Conv3d, _: Any, output: torch.Tensor) -> None:
        nonlocal total
        kernel = layer.kernel_size[0] * layer.kernel_size[1] * layer.kernel_size[2] * layer.in_channels // layer.groups
        total += 2 * kernel * output.numel()

    def linear_hook(layer: nn.Linear, _: Any, output: torch.Tensor) -> None:
        nonlocal total
        total += 2 * layer.in_features * output.numel()

    hooks = [m.register_forward_hook(conv_hook) for m in module.modules() if isinstance(m, nn.Conv3d)]
    hooks += [m.register_forward_hook(linear_hook) for m in module.modules() if isinstance(m, nn.Linear)]
    with torch.no_grad():
        module(torch.zeros(1, channels, grid, grid, grid))
    for hook in hooks:
        hook.remove()
    return total
