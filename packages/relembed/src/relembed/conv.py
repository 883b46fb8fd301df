"""The ResNet stem's strided convolution as a stride-1 one on space-to-depth blocks: the same function, faster kernels.

A 7^3 convolution of stride 2 over the pair grid's 3 channels becomes, on 2^3 blocks of the input turned into
24 channels (and the kernel zero-padded to 8^3, then 4^3 over 24 channels), a stride-1 convolution with enough
input channels for the tensor cores; the 2D form stacks its 4 depth taps into 96 channels. The result equals
the plain convolution up to the order of the sums, and the parameters keep their shapes and names, so
checkpoints load unchanged. Derivation and measurements: docs/design/stem.md.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional

from relembed import kernels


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


def block_sizes(sizes: Sequence[int], *, kernel_size: int, stride: int, padding: int) -> tuple[list[int], int]:
    """The output sizes (D', H', W') of a cubic convolution over inputs of ``sizes`` (D, H, W), and its taps K a
    side as a stride-1 convolution on blocks of ``stride``^3: K = ceil(kernel_size / stride)."""
    return [(n + 2 * padding - kernel_size) // stride + 1 for n in sizes], -(-kernel_size // stride)


def gathered_blocks(
    x: torch.Tensor,
    *,
    kernel_size: int,
    stride: int,
    padding: int,
    taps: int,
    channels: int,
    dtype: torch.dtype | None = None,
    triton: bool = True,
) -> torch.Tensor:
    """(N, C, D, H, W) -> (N Z, taps C', Hb, Wb), channels-last: the zero-padded input cut into space-to-depth
    blocks (:func:`space_to_depth`, ``channels`` C' a block), image (n, z) holding block slices z .. z + taps - 1
    along depth, their channels ordered (tap, block channel).

    With the output sizes D', H', W' and K taps of :func:`block_sizes`, Hb = H' + K - 1 blocks (likewise Wb),
    Z = D' + K - ``taps``: with taps = K each image is what a 2D convolution needs for one output slice; with
    taps = 1 the images are the block slices themselves (the 3D form's input, as a view). ``dtype``: cast to
    it (default: ``x``'s). ``triton``: on a GPU, where Triton is installed and no gradient is asked of ``x``,
    one pass of :func:`relembed.kernels.gather_blocks`; otherwise torch's copies (pad, blocks, stack), the
    same values.
    """
    n, _, *sizes = x.shape
    outputs, blocks = block_sizes(sizes, kernel_size=kernel_size, stride=stride, padding=padding)
    if not 1 <= taps <= blocks:
        raise ValueError(f"taps must be between 1 and {blocks}, got {taps}")
    if channels < x.shape[1] * stride**3:
        raise ValueError(f"{channels} channels cannot hold the {x.shape[1] * stride**3} values of a block")
    dtype = x.dtype if dtype is None else dtype
    slices, rows, cols = outputs[0] + blocks - taps, outputs[1] + blocks - 1, outputs[2] + blocks - 1
    if triton and x.is_cuda and not (x.requires_grad and torch.is_grad_enabled()) and kernels.available():
        out = torch.empty(n * slices, rows, cols, taps * channels, dtype=dtype, device=x.device)
        kernels.gather_blocks(x, out, stride=stride, padding=padding, taps=taps, block_channels=channels)
        return out.permute(0, 3, 1, 2)
    cut = _padded_blocks(x, stride=stride, padding=padding, outputs=outputs, blocks=blocks, channels=channels, dtype=dtype)
    if taps == 1:
        return cut.transpose(1, 2).flatten(0, 1)  # (N, C', Z, Hb, Wb) channels-last -> (N Z, C', Hb, Wb), a view
    images = torch.empty(n * slices, taps * channels, rows, cols, dtype=dtype, device=x.device, memory_format=torch.channels_last)
    # (N, C', Z, Hb, Wb, taps) windows -> (N, Z, taps, C', Hb, Wb): image (n, z) holds block slices z .. z + taps - 1.
    images.unflatten(0, (n, slices)).unflatten(2, (taps, channels)).copy_(cut.unfold(2, taps, 1).permute(0, 2, 5, 1, 3, 4))
    return images


def space_to_depth_conv3d(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    *,
    stride: int,
    padding: int,
    channel_multiple: int = 1,
    as_2d: bool = False,
    triton: bool = True,
) -> torch.Tensor:
    """``conv3d(x, weight, bias, stride, padding)`` for a cubic kernel, computed as a stride-1 convolution.

    The padded input is copied once into its blocks (:func:`gathered_blocks`), in the layout the
    convolution reads; under autocast it is cast first (or on the way), so the copies move 16-bit values.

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
            one image of K C' channels, and the kernel's depth taps likewise. Why: cuDNN runs 3D convolutions
            through older (sm80) kernels, 2D ones through the card's own. The stack takes about K times the
            block tensor's memory (kept for the weight gradient in training).
        triton: gather the blocks (and the stack) in one pass of a Triton kernel where :func:`gathered_blocks`
            can; False: torch's copies (for comparison).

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
    outputs, blocks = block_sizes(x.shape[2:], kernel_size=k, stride=stride, padding=padding)
    block_channels = x.shape[1] * stride**3
    channels = block_channels + (-block_channels % channel_multiple)
    dtype = x.dtype
    if (low := _autocast_dtype(x)) is not None and x.dtype == torch.float32:
        # Cast before the convolution (the copies cast), not in it: half the bytes moved, the same values.
        dtype, weight = low, weight.to(low)
        bias = None if bias is None else bias.to(low)
    channels_last = as_2d or x.is_contiguous(memory_format=torch.channels_last_3d)
    layout = torch.channels_last_3d if channels_last else torch.contiguous_format
    kernel = space_to_depth(functional.pad(weight, [0, blocks * stride - k] * 3), stride, channels=channels, memory_format=layout)
    gather = functools.partial(
        gathered_blocks, x, kernel_size=k, stride=stride, padding=padding, channels=channels, dtype=dtype, triton=triton
    )
    if as_2d:
        images = gather(taps=blocks)  # (N D', K C', Hb, Wb)
        kernel = kernel.transpose(1, 2).reshape(weight.shape[0], blocks * channels, blocks, blocks)  # (O, K C', K, K), same order
        out = functional.conv2d(images, kernel.contiguous(memory_format=torch.channels_last), bias)  # (N D', O, H', W')
        return out.unflatten(0, (x.shape[0], outputs[0])).transpose(1, 2)
    if channels_last:
        cut = gather(taps=1).unflatten(0, (x.shape[0], -1)).transpose(1, 2)  # (N, C', Db, Hb, Wb)
    else:
        cut = _padded_blocks(
            x,
            stride=stride,
            padding=padding,
            outputs=outputs,
            blocks=blocks,
            channels=channels,
            dtype=dtype,
            memory_format=layout,
        )
    return functional.conv3d(cut, kernel, bias)


def _padded_blocks(
    x: torch.Tensor,
    *,
    stride: int,
    padding: int,
    outputs: Sequence[int],
    blocks: int,
    channels: int,
    dtype: torch.dtype,
    memory_format: torch.memory_format = torch.channels_last_3d,
) -> torch.Tensor:
    """(N, C, D, H, W) -> (N, C', Db, Hb, Wb) by torch's copies: ``x`` cast, zero-padded (or cropped) to the
    Db = D' + K - 1 blocks a side that the outputs read, then cut into its blocks (:func:`space_to_depth`)."""
    pads: list[int] = []
    for size, o in zip(reversed(x.shape[2:]), reversed(outputs), strict=True):  # F.pad lists the last axis first
        pads += [padding, stride * (o + blocks - 1) - size - padding]  # a negative pad crops what no output reads
    return space_to_depth(functional.pad(x.to(dtype), pads), stride, channels=channels, memory_format=memory_format)


class SpaceToDepthConv3d(nn.Conv3d):
    """An ``nn.Conv3d`` (cubic kernel, the same stride and padding on every axis) whose forward pass on a GPU in
    bf16/fp16 is :func:`space_to_depth_conv3d`, its block channels zero-padded to a multiple of ``channel_multiple``.

    Same parameters and state-dict keys as the plain layer, so checkpoints move between the two. On the
    CPU it runs the plain convolution unless ``on_cpu``: there the rewrite measured slower, for the stem
    alone and with no gain for a whole ResNet-18 training step (``benchmarks/relembed_stem.py``). The
    default of 32 channels is for the 3D form, whose ResNet-18 training step trained faster with 32 than
    with the bare 24 (``benchmarks/relembed_train.py``, variants s2d32, s2d). ``as_2d`` computes it as a 2D
    convolution (see :func:`space_to_depth_conv3d`; use 24 channels, i.e. ``channel_multiple=1``), which the
    ResNet stem (:class:`relembed.stem.ResNetStem`) uses: with its pool kernel it trains faster than the 3D
    form. The measured rates: docs/results.md and CHANGELOG.md.
    ``triton``: on a GPU the input's blocks are gathered by a Triton kernel (:func:`gathered_blocks`).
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
        triton: bool = True,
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
        self.triton = triton
        self.on_cpu = on_cpu

    def forward(self, x: torch.Tensor, *, bias: bool = True) -> torch.Tensor:
        """The convolution of ``x``; without adding the bias if not ``bias`` (for a caller that adds it later,
        where it costs less: :class:`relembed.stem.ResNetStem` adds it after the max pool)."""
        with_bias = self.bias if bias else None
        assert not isinstance(self.padding, str), "__init__ takes one int"
        if not self._rewrite_pays(x):
            return self._conv_forward(x, self.weight, with_bias)
        return space_to_depth_conv3d(
            x,
            self.weight,
            with_bias,
            stride=self.stride[0],
            padding=self.padding[0],
            channel_multiple=self.channel_multiple,
            as_2d=self.as_2d,
            triton=self.triton,
        )

    def _rewrite_pays(self, x: torch.Tensor) -> bool:
        """Whether to compute by space to depth: on the CPU only with ``on_cpu``; on a GPU only in 16-bit
        (bf16/fp16 inputs, or autocast to them), where it measured faster. In float32 (TF32) cuDNN's own
        kernels embedded faster (the rates: CHANGELOG.md, 2026-12-13)."""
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
