"""The ResNet stem's strided convolution as a stride-1 one on space-to-depth blocks: the same function, faster kernels.

A 7^3 convolution of stride 2 over the pair grid's 3 channels is what cuDNN runs worst in the ResNet: on an
H200 at 100^3 and batch 256 it took 40 % of a training step's device time (forward) and 23 % (weight
gradient) through its "indexed" implicit-GEMM kernels (fed 8 channels), and on an H100 it ran at 34
TFLOP/s forward while the 3^3 convolutions of 64 channels ran at about 440. Cutting the input into 2^3
blocks whose values become channels (3 -> 24) and the kernel likewise (7^3 zero-padded to 8^3, then 4^3
over 24 channels) turns it into a stride-1 convolution with enough input channels for the tensor cores.
The result is the same convolution up to the order of the sums (within 1e-11 in float64, forward and
every gradient: the tests' bound); the parameters keep their shapes and names, so checkpoints of the
plain convolution load unchanged.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional


def to_depth(x: torch.Tensor, block: int) -> torch.Tensor:
    """(N, C, b D, b H, b W) -> (N, C b^3, D, H, W): every b^3 block's values become channels, ordered (c, i, j, k)."""
    n, c, d, h, w = x.shape
    x = x.reshape(n, c, d // block, block, h // block, block, w // block, block)
    return x.permute(0, 1, 3, 5, 7, 2, 4, 6).reshape(n, c * block**3, d // block, h // block, w // block)


def space_to_depth_conv3d(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    *,
    stride: int,
    padding: int,
    channel_multiple: int = 1,
    as_2d: bool = False,
) -> torch.Tensor:
    """``conv3d(x, weight, bias, stride, padding)`` for a cubic kernel, computed as a stride-1 convolution.

    Args:
        x: (N, C, D, H, W) input, any sizes (the far ends are padded or cropped to whole blocks: a crop
            removes only values no output reads).
        weight: (O, C, k, k, k) kernel; it is zero-padded to a multiple of ``stride`` and cut into blocks too.
        bias: (O,) or None.
        stride: the convolution's stride s on every axis (the block size).
        padding: its zero padding p on every axis.
        channel_multiple: pad the C s^3 block channels with zeros (input and kernel) to a multiple of this.
        as_2d: compute the stride-1 convolution as a 2D one (:func:`depth_unfolded_conv3d`).

    Returns:
        (N, O, D', H', W') with D' = (D + 2p - k) // s + 1, in ``x``'s memory format (channels-last or not;
        always channels-last with ``as_2d``).
    """
    k = weight.shape[2]
    if weight.shape[2:] != (k, k, k):
        raise ValueError(f"space to depth needs a cubic kernel, got {tuple(weight.shape[2:])}")
    blocks = -(-k // stride)
    sizes = x.shape[2:]
    outputs = [(n + 2 * padding - k) // stride + 1 for n in sizes]
    pads: list[int] = []
    for n, o in zip(reversed(sizes), reversed(outputs), strict=True):  # F.pad lists the last axis first
        pads += [padding, stride * (o + blocks - 1) - n - padding]  # a negative pad crops what no output reads
    extra = -(x.shape[1] * stride**3) % channel_multiple
    if (low := _autocast_dtype(x)) is not None and x.dtype == torch.float32:
        # Cast before the copies below rather than in the convolution: half the bytes moved, the same values.
        x, weight = x.to(low), weight.to(low)
        bias = None if bias is None else bias.to(low)
    layout = torch.channels_last_3d if x.dim() == 5 and x.is_contiguous(memory_format=torch.channels_last_3d) else None
    x = to_depth(functional.pad(x, pads), stride)
    weight = to_depth(functional.pad(weight, [0, blocks * stride - k] * 3), stride)
    if extra:
        x = functional.pad(x, (0, 0, 0, 0, 0, 0, 0, extra))
        weight = functional.pad(weight, (0, 0, 0, 0, 0, 0, 0, extra))
    if as_2d:
        return depth_unfolded_conv3d(x, weight, bias)
    if layout is not None:
        x, weight = x.contiguous(memory_format=layout), weight.contiguous(memory_format=layout)
    return functional.conv3d(x, weight, bias)


def depth_unfolded_conv3d(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``conv3d(x, weight, bias)`` (stride 1, no padding) as one 2D convolution over the output's depth slices.

    The kernel's k depth taps become channels: every output slice z reads the input slices z .. z + k - 1,
    so those are stacked into one image of k C channels, and the kernel's (k, C) likewise. Why: cuDNN runs
    3D convolutions through older (sm80) kernels, 2D ones through the card's own. The stacked input takes
    k times the memory of ``x`` (kept for the weight gradient in training).

    Args:
        x: (N, C, D, H, W) input.
        weight: (O, C, k, kh, kw) kernel.
        bias: (O,) or None.

    Returns:
        (N, O, D - k + 1, H - kh + 1, W - kw + 1), channels-last (the 2D convolution's NHWC output viewed as NDHWC).
    """
    n, c, d, h, w = x.shape
    out_channels, _, k, kh, kw = weight.shape
    depth = d - k + 1
    # (N, C, D', H, W, k) view -> (N, D', H, W, k, C) copy: N D' channels-last images of k C channels.
    images = x.unfold(2, k, 1).permute(0, 2, 3, 4, 5, 1).reshape(n * depth, h, w, k * c).permute(0, 3, 1, 2)
    kernel = weight.permute(0, 2, 1, 3, 4).reshape(out_channels, k * c, kh, kw).contiguous(memory_format=torch.channels_last)
    out = functional.conv2d(images, kernel, bias)  # (N D', O, H', W')
    return out.reshape(n, depth, out_channels, h - kh + 1, w - kw + 1).transpose(1, 2)


class SpaceToDepthConv3d(nn.Conv3d):
    """An ``nn.Conv3d`` (cubic kernel, the same stride and padding on every axis) whose forward pass on a GPU in
    bf16/fp16 is :func:`space_to_depth_conv3d`, its block channels zero-padded to a multiple of ``channel_multiple``.

    Same parameters and state-dict keys as the plain layer, so checkpoints move between the two. On the
    CPU it runs the plain convolution unless ``on_cpu``: there the rewrite measured slower (about 2 x for the
    stem alone at 64^3, and no gain for a whole ResNet-18 training step; ``benchmarks/relembed_stem.py``).
    The default of 32 channels: on an H100 the ResNet-18 training step at 100^3 and batch 256 ran 1,246
    samples/s with 32 against 1,129 with the bare 24 (``benchmarks/relembed_train.py``, variants s2d32, s2d).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        *,
        stride: int,
        padding: int,
        channel_multiple: int = 32,
        as_2d: bool = False,
        on_cpu: bool = False,
    ) -> None:
        for name, value in (("kernel_size", kernel_size), ("stride", stride), ("padding", padding)):
            if not isinstance(value, int) or isinstance(value, bool):
                raise TypeError(f"{name} must be one int (the same on every axis), got {value!r}")
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=padding)
        if channel_multiple < 1:
            raise ValueError(f"channel_multiple must be >= 1, got {channel_multiple}")
        self.channel_multiple = channel_multiple
        self.as_2d = as_2d
        self.on_cpu = on_cpu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self._rewrite_pays(x):
            return super().forward(x)
        return space_to_depth_conv3d(
            x,
            self.weight,
            self.bias,
            stride=self.stride[0],
            padding=self.padding[0],
            channel_multiple=self.channel_multiple,
            as_2d=self.as_2d,
        )

    def _rewrite_pays(self, x: torch.Tensor) -> bool:
        """Whether to compute by space to depth: on the CPU only with ``on_cpu``; on a GPU only in 16-bit
        (bf16/fp16 inputs, or autocast to them), where it measured faster. In float32 (TF32) cuDNN's own
        kernels were faster: 1,735 against 1,573 ResNet-18 embeddings/s on an H100 (benchmark, batch 256)."""
        plain = self.dilation != (1, 1, 1) or self.groups != 1 or self.padding_mode != "zeros" or x.dim() != 5
        if plain or len({*self.kernel_size}) > 1 or len({*self.stride}) > 1 or len({*self.padding}) > 1:
            return False  # what the rewrite does not cover (attributes changed after construction, unbatched input)
        if x.device.type == "cpu":
            return self.on_cpu
        return x.dtype in (torch.bfloat16, torch.float16) or _autocast_dtype(x) in (torch.bfloat16, torch.float16)


def _autocast_dtype(x: torch.Tensor) -> torch.dtype | None:
    """The dtype autocast gives convolutions on ``x``'s device, or None where autocast is off."""
    kind = x.device.type
    if not torch.amp.is_autocast_available(kind) or not torch.is_autocast_enabled(kind):
        return None
    return torch.get_autocast_dtype(kind)
