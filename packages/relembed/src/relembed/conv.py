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


def space_to_depth(
    x: torch.Tensor, block: int, *, channels: int | None = None, memory_format: torch.memory_format = torch.contiguous_format
) -> torch.Tensor:
    """(N, C, b D, b H, b W) -> (N, C', D, H, W): every b^3 block's values become channels, ordered (i, j, k, c)
    (the offsets in the block, then the input channel), zero-padded to ``channels`` (default C b^3).

    One copy into a tensor of ``memory_format``. Why that order: in a channels-last input the last offset
    and the channel are neighbours in memory, so the copy reads runs of b C values, not single ones.
    """
    n, c, d, h, w = x.shape
    count = c * block**3
    channels = count if channels is None else channels
    if channels < count:
        raise ValueError(f"{channels} channels cannot hold the {count} values of a block")
    out = torch.empty(
        n, channels, d // block, h // block, w // block, dtype=x.dtype, device=x.device, memory_format=memory_format
    )
    cut = x.unflatten(4, (w // block, block)).unflatten(3, (h // block, block)).unflatten(2, (d // block, block))
    # (N, C, D, i, H, j, W, k) -> (N, i, j, k, C, D, H, W): the dims of the channels kept, unflattened.
    out[:, :count].unflatten(1, (block, block, block, c)).copy_(cut.permute(0, 3, 5, 7, 1, 2, 4, 6))
    out[:, count:].zero_()
    return out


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

    The padded input is copied once into its blocks (:func:`space_to_depth`), in the layout the
    convolution reads; under autocast it is cast first, so the copies move 16-bit values.

    Args:
        x: (N, C, D, H, W) input, any sizes (the far ends are padded or cropped to whole blocks: a crop
            removes only values no output reads).
        weight: (O, C, k, k, k) kernel; it is zero-padded to a multiple of ``stride`` and cut into blocks too.
        bias: (O,) or None.
        stride: the convolution's stride s on every axis (the block size).
        padding: its zero padding p on every axis.
        channel_multiple: pad the C s^3 block channels with zeros (input and kernel) to a multiple of this.
        as_2d: compute the stride-1 convolution (K = ceil(k / s) taps a side) as a 2D one over the output's
            depth slices: every output slice z reads the block slices z .. z + K - 1, so those are stacked into
            one image of K C' channels (a second copy, of runs of C' values), and the kernel's depth taps
            likewise. Why: cuDNN runs 3D convolutions through older (sm80) kernels, 2D ones through the card's
            own. The stack takes about K times the block tensor's memory (kept for the weight gradient in
            training).

    Returns:
        (N, O, D', H', W') with D' = (D + 2p - k) // s + 1, as the convolution returns it for a block tensor
        in ``x``'s memory format (channels-last in, channels-last out on a GPU in bf16/fp16 and float32), or
        for a channels-last one with ``as_2d``.
    """
    k = weight.shape[2]
    if weight.shape[2:] != (k, k, k):
        raise ValueError(f"space to depth needs a cubic kernel, got {tuple(weight.shape[2:])}")
    if x.dim() != 5:
        raise ValueError(f"space to depth needs an (N, C, D, H, W) input, got shape {tuple(x.shape)}")
    blocks = -(-k // stride)
    sizes = x.shape[2:]
    outputs = [(n + 2 * padding - k) // stride + 1 for n in sizes]
    pads: list[int] = []
    for n, o in zip(reversed(sizes), reversed(outputs), strict=True):  # F.pad lists the last axis first
        pads += [padding, stride * (o + blocks - 1) - n - padding]  # a negative pad crops what no output reads
    block_channels = x.shape[1] * stride**3
    channels = block_channels + (-block_channels % channel_multiple)
    if (low := _autocast_dtype(x)) is not None and x.dtype == torch.float32:
        # Cast before the copies below rather than in the convolution: half the bytes moved, the same values.
        x, weight = x.to(low), weight.to(low)
        bias = None if bias is None else bias.to(low)
    layout = torch.channels_last_3d if as_2d or x.is_contiguous(memory_format=torch.channels_last_3d) else torch.contiguous_format
    cut = space_to_depth(functional.pad(x, pads), stride, channels=channels, memory_format=layout)
    kernel = space_to_depth(functional.pad(weight, [0, blocks * stride - k] * 3), stride, channels=channels, memory_format=layout)
    if not as_2d:
        return functional.conv3d(cut, kernel, bias)
    n, depth, out_channels = x.shape[0], outputs[0], weight.shape[0]
    images = torch.empty(
        n * depth, blocks * channels, *cut.shape[3:], dtype=cut.dtype, device=cut.device, memory_format=torch.channels_last
    )
    # (N, C', D', H, W, K) windows -> (N, D', K, C', H, W): image (n, z) holds block slices z .. z + K - 1.
    images.unflatten(0, (n, depth)).unflatten(2, (blocks, channels)).copy_(cut.unfold(2, blocks, 1).permute(0, 2, 5, 1, 3, 4))
    kernel = kernel.transpose(1, 2).reshape(out_channels, blocks * channels, blocks, blocks)  # (O, K C', K, K), same order
    out = functional.conv2d(images, kernel.contiguous(memory_format=torch.channels_last), bias)  # (N D', O, H', W')
    return out.unflatten(0, (n, depth)).transpose(1, 2)


class SpaceToDepthConv3d(nn.Conv3d):
    """An ``nn.Conv3d`` (cubic kernel, the same stride and padding on every axis) whose forward pass on a GPU in
    bf16/fp16 is :func:`space_to_depth_conv3d`, its block channels zero-padded to a multiple of ``channel_multiple``.

    Same parameters and state-dict keys as the plain layer, so checkpoints move between the two. On the
    CPU it runs the plain convolution unless ``on_cpu``: there the rewrite measured slower (about 2 x for the
    stem alone at 64^3, and no gain for a whole ResNet-18 training step; ``benchmarks/relembed_stem.py``).
    The default of 32 channels: on an H100 the ResNet-18 training step at 100^3 and batch 256 ran 1,246
    samples/s with 32 against 1,129 with the bare 24 (``benchmarks/relembed_train.py``, variants s2d32, s2d).
    ``as_2d`` computes it as a 2D convolution (see :func:`space_to_depth_conv3d`; use 24 channels, i.e.
    ``channel_multiple=1``): on an H200 the stem alone took 52.3 ms a step (forward and weight gradient)
    against 73.6, but the whole training step was slower (H100: 1,263.6 samples/s against 1,316.9), so it
    is off by default.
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
