"""The 3D ResNet's stem (7^3 convolution of stride 2, ReLU, 3^3 max pool of stride 2), pooled before its bias
and ReLU: the same values, an eighth of the traffic on its largest tensor.

Adding a channel's bias and the ReLU are non-decreasing, so they commute with the max, also after rounding;
the values are the written order's wherever the convolution rounds its sum before the bias is added (cuDNN
on a GPU). On a GPU the three run as one Triton kernel (:func:`relembed.kernels.pool_bias_relu`). The proof
and where the orders differ by an ulp: docs/design/stem.md.
"""

from __future__ import annotations

import torch
from torch import nn

from relembed import kernels
from relembed.conv import SpaceToDepthConv3d


class ResNetStem(nn.Sequential):
    """conv1 -> ReLU -> max pool, as ``nn.Sequential`` holds them (so checkpoints keep their keys), computed as
    conv1 without its bias -> max pool -> + bias -> ReLU (see the module's docstring).

    (N, C, L, W, H) -> (N, 64, L', W', H') with L' = ceil(ceil(L / 2) / 2) (100 -> 50 -> 25).

    Attributes that choose how (the same values; for comparisons):
        pool_first: pool before the bias and ReLU (default True); False computes in the written order, as does
            a stem whose conv1 was replaced by another layer than a ``SpaceToDepthConv3d`` (a plain ``nn.Conv3d``).
        fused: with ``pool_first``, on a GPU with Triton and a channels-last convolution output, the pool, bias and
            ReLU in one kernel (:func:`relembed.kernels.pool_bias_relu`); False: torch's ops.
    """

    def __init__(self, in_channels: int = 3, *, pool_first: bool = True, fused: bool = True) -> None:
        super().__init__(
            # The same convolution as nn.Conv3d(in_channels, 64, 7, stride=2, padding=3), faster on a GPU in bf16: its
            # 2D form on 24 block channels, which trains the ResNet-18 faster than the 3D form on 32
            # (benchmarks/relembed_train.py, with this stem's pool kernel; the rates: docs/results.md, CHANGELOG.md).
            SpaceToDepthConv3d(in_channels, 64, 7, stride=2, padding=3, channel_multiple=1, as_2d=True),
            nn.ReLU(inplace=True),
            nn.MaxPool3d(3, stride=2, padding=1),
        )
        self.pool_first = pool_first
        self.fused = fused

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        conv, relu, pool = self[0], self[1], self[2]
        if not self.pool_first or not isinstance(conv, SpaceToDepthConv3d):
            return pool(relu(conv(x)))  # also where another layer was put in conv1's place (comparisons)
        out = conv(x, bias=False)
        fusable = self.fused and out.is_cuda and out.is_contiguous(memory_format=torch.channels_last_3d)
        if fusable and (options := _plain_pool_options(pool)) is not None:
            kernel_size, stride, padding = options
            bias = conv.bias if conv.bias is not None else out.new_zeros(out.shape[1])
            return kernels.pool_bias_relu(out, bias, kernel_size=kernel_size, stride=stride, padding=padding)
        out = pool(out)
        if conv.bias is not None:
            out = out + conv.bias.to(out.dtype).view(1, -1, 1, 1, 1)  # in the convolution's dtype, as it would add it
        return relu(out)


def _plain_pool_options(pool: nn.Module) -> tuple[int, int, int] | None:
    """``pool``'s (kernel size, stride, padding) where the Triton kernel computes it (a max pool of one int per
    option, no dilation or ceil mode) and can run, else None."""
    if not isinstance(pool, nn.MaxPool3d):
        return None
    kernel_size, stride, padding = pool.kernel_size, pool.stride, pool.padding
    if not (isinstance(kernel_size, int) and isinstance(stride, int) and isinstance(padding, int)):
        return None  # a tuple per axis
    if any(isinstance(v, bool) for v in (kernel_size, stride, padding)):
        return None
    plain = pool.dilation in (1, (1, 1, 1)) and not pool.ceil_mode and not pool.return_indices and kernels.available()
    return (kernel_size, stride, padding) if plain else None
