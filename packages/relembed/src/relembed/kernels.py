"""Triton kernels of the ResNet stem on a GPU: the space-to-depth gather of its input, and its max pool fused
with the bias and the ReLU, each one pass over what torch's ops read several times.

:func:`gather_blocks` computes :func:`relembed.conv.gathered_blocks`; :func:`pool_bias_relu` computes
relu(max_pool3d(x) + bias) forward and backward, keeping an int8 offset per output and no atomics
(deterministic). Triton comes with torch's GPU builds; the kernels are built on first use, and the tests run
them through Triton's interpreter (TRITON_INTERPRET=1). Details: docs/design/stem.md.
"""

from __future__ import annotations

import functools
import importlib.util
import os

import torch

#: Output values per program of the gather, and its warps: the fastest for the 2D form (benchmarks/relembed_stem.py).
GATHER_BLOCK = 1024
GATHER_WARPS = 4
#: Output positions (along the last axis) per program of the pool (all channels go into one program), and its warps.
POOL_BLOCK = 16
POOL_WARPS = 4


@functools.cache
def available() -> bool:
    """Whether Triton can be imported (torch's GPU builds bring it; its CPU builds do not)."""
    return importlib.util.find_spec("triton") is not None


def _interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


@functools.cache
def _gather_kernel(interpret: bool):
    """The jitted gather (``interpret`` keys the cache on TRITON_INTERPRET, read by Triton when it jits)."""
    import triton
    import triton.language as tl

    @triton.jit
    def gather(
        x_ptr,
        out_ptr,
        stride_n,
        stride_c,
        stride_d,
        stride_h,
        stride_w,
        depth,
        height,
        width,
        slices,
        block_rows,
        row_length,
        padding,
        CHANNELS: tl.constexpr,
        STRIDE: tl.constexpr,
        TAPS: tl.constexpr,
        BLOCK_CHANNELS: tl.constexpr,
        DOWNCAST: tl.constexpr,
        BLOCK: tl.constexpr,
    ):
        # One program: BLOCK values of output row (n, z, hb), i.e. of out[n * slices + z, hb] flattened.
        row = tl.program_id(0)
        hb = row % block_rows
        z = (row // block_rows) % slices
        n = row // (block_rows * slices)
        e = tl.program_id(1) * BLOCK + tl.arange(0, BLOCK)
        inside = e < row_length
        wb = e // (TAPS * BLOCK_CHANNELS)
        tap = (e // BLOCK_CHANNELS) % TAPS
        channel = e % BLOCK_CHANNELS  # (i, j, k, c) in the block, then zero padding channels
        c = channel % CHANNELS
        k = (channel // CHANNELS) % STRIDE
        j = (channel // (CHANNELS * STRIDE)) % STRIDE
        i = channel // (CHANNELS * STRIDE * STRIDE)
        d = STRIDE * (z + tap) + i - padding
        h = STRIDE * hb + j - padding
        w = STRIDE * wb + k - padding
        valid = inside & (channel < CHANNELS * STRIDE * STRIDE * STRIDE)
        valid = valid & (d >= 0) & (d < depth) & (h >= 0) & (h < height) & (w >= 0) & (w < width)
        source = n.to(tl.int64) * stride_n + c * stride_c + d.to(tl.int64) * stride_d + h * stride_h + w * stride_w
        value = tl.load(x_ptr + source, mask=valid, other=0)
        if DOWNCAST:  # rounded to nearest, ties to even, as torch casts
            value = value.to(out_ptr.dtype.element_ty, fp_downcast_rounding="rtne")
        else:
            value = value.to(out_ptr.dtype.element_ty)
        tl.store(out_ptr + row.to(tl.int64) * row_length + e, value, mask=inside)

    return gather


@functools.cache
def _gather_runs_kernel(interpret: bool):
    """The gather for a channels-last input without padding channels, reading whole runs: the S C values of
    (k, c) at one depth and row are neighbours in such an input (k C + c), so a program loads, for every
    (tap, i, j), the runs of BLOCK_COLS blocks in a row, as coalesced loads, and stores them transposed into
    the output's (block, tap, i, j, k, c) order (Triton moves them through shared memory between the two)."""
    import triton
    import triton.language as tl

    @triton.jit
    def gather_runs(
        x_ptr,
        out_ptr,
        stride_n,
        stride_d,
        stride_h,
        depth,
        height,
        width,
        slices,
        block_rows,
        block_cols,
        padding,
        CHANNELS: tl.constexpr,
        STRIDE: tl.constexpr,
        TAPS: tl.constexpr,
        ROWS_POW2: tl.constexpr,
        RUN_POW2: tl.constexpr,
        DOWNCAST: tl.constexpr,
        BLOCK_COLS: tl.constexpr,
    ):
        RUN: tl.constexpr = STRIDE * CHANNELS  # the (k, c) values of a block in one depth and row
        ROWS: tl.constexpr = TAPS * STRIDE * STRIDE  # (tap, i, j): the depth and row each run comes from
        row = tl.program_id(0)
        hb = row % block_rows
        z = (row // block_rows) % slices
        n = row // (block_rows * slices)
        q = tl.arange(0, ROWS_POW2)
        tap = q // (STRIDE * STRIDE)
        d = STRIDE * (z + tap) + (q // STRIDE) % STRIDE - padding
        h = STRIDE * hb + q % STRIDE - padding
        row_ok = (q < ROWS) & (d >= 0) & (d < depth) & (h >= 0) & (h < height)
        wb = tl.program_id(1) * BLOCK_COLS + tl.arange(0, BLOCK_COLS)
        kc = tl.arange(0, RUN_POW2)
        w = STRIDE * wb[:, None] - padding + kc[None, :] // CHANNELS
        col_ok = (wb < block_cols)[:, None] & (kc < RUN)[None, :] & (w >= 0) & (w < width)
        base = n.to(tl.int64) * stride_n + d.to(tl.int64) * stride_d + h * stride_h  # (ROWS,)
        start = (STRIDE * wb - padding) * CHANNELS  # (BLOCK_COLS,): where a block's run starts in its row
        source = base[:, None, None] + start[None, :, None] + kc[None, None, :]  # (ROWS, BLOCK_COLS, RUN)
        value = tl.load(x_ptr + source, mask=row_ok[:, None, None] & col_ok[None, :, :], other=0)
        if DOWNCAST:  # rounded to nearest, ties to even, as torch casts
            value = value.to(out_ptr.dtype.element_ty, fp_downcast_rounding="rtne")
        else:
            value = value.to(out_ptr.dtype.element_ty)
        value = tl.permute(value, (1, 0, 2))  # (BLOCK_COLS, ROWS, RUN): the output's order
        target = (row.to(tl.int64) * block_cols + wb[:, None, None]) * (ROWS * RUN) + q[None, :, None] * RUN + kc[None, None, :]
        inside = (wb < block_cols)[:, None, None] & (q < ROWS)[None, :, None] & (kc < RUN)[None, None, :]
        tl.store(out_ptr + target, value, mask=inside)

    return gather_runs


def gather_blocks(
    x: torch.Tensor,
    out: torch.Tensor,
    *,
    stride: int,
    padding: int,
    taps: int,
    block_channels: int,
    block: int = GATHER_BLOCK,
    warps: int = GATHER_WARPS,
    runs: bool = True,
) -> torch.Tensor:
    """Fill ``out``, (N Z, Hb, Wb, taps C') contiguous, as :func:`relembed.conv.gathered_blocks` defines it, from
    ``x``, (N, C, D, H, W) in any layout and dtype (cast to ``out``'s). Returns ``out``.

    ``block`` values per program (about), on ``warps`` warps. With ``runs`` a channels-last input without padding
    channels is read a run of (k, c) values at a time (:func:`_gather_runs_kernel`); otherwise, and for every
    other input, value by value."""
    n, channels, depth, height, width = x.shape
    rows, block_rows, block_cols, row_channels = out.shape
    slices = rows // n
    row_length = block_cols * row_channels
    if row_channels != taps * block_channels or rows != n * slices or not out.is_contiguous():
        raise ValueError(f"out {tuple(out.shape)} does not hold {taps} taps of {block_channels} channels for {n} inputs")
    if runs and x.stride(1) == 1 and x.stride(4) == channels and block_channels == channels * stride**3:
        cols = 1 << (max(1, block // (taps * stride * stride * _pow2(stride * channels))).bit_length() - 1)  # a power of 2
        _gather_runs_kernel(_interpreting())[(rows * block_rows, -(-block_cols // cols))](
            x,
            out,
            x.stride(0),
            x.stride(2),
            x.stride(3),
            depth,
            height,
            width,
            slices,
            block_rows,
            block_cols,
            padding,
            CHANNELS=channels,
            STRIDE=stride,
            TAPS=taps,
            ROWS_POW2=_pow2(taps * stride * stride),
            RUN_POW2=_pow2(stride * channels),
            DOWNCAST=_downcast(x.dtype, out.dtype),
            BLOCK_COLS=cols,
            num_warps=warps,
        )
        return out
    grid = (rows * block_rows, -(-row_length // block))
    _gather_kernel(_interpreting())[grid](
        x,
        out,
        *x.stride(),
        depth,
        height,
        width,
        slices,
        block_rows,
        row_length,
        padding,
        CHANNELS=channels,
        STRIDE=stride,
        TAPS=taps,
        BLOCK_CHANNELS=block_channels,
        DOWNCAST=_downcast(x.dtype, out.dtype),
        BLOCK=block,
        num_warps=warps,
    )
    return out


def _pow2(n: int) -> int:
    """The least power of 2 >= n (Triton's blocks have power-of-2 sizes)."""
    return 1 << (n - 1).bit_length()


def _downcast(source: torch.dtype, target: torch.dtype) -> bool:
    return source.is_floating_point and target.is_floating_point and target.itemsize < source.itemsize


@functools.cache
def _pool_kernels(interpret: bool):
    """The jitted pool forward and backward (``interpret`` as for :func:`_gather_kernel`)."""
    import triton
    import triton.language as tl

    @triton.jit
    def pool_forward(
        x_ptr,
        bias_ptr,
        out_ptr,
        offsets_ptr,
        depth,
        height,
        width,
        depth_out,
        height_out,
        width_out,
        padding,
        CHANNELS: tl.constexpr,
        CHANNELS_POW2: tl.constexpr,
        KERNEL: tl.constexpr,
        STRIDE: tl.constexpr,
        OFFSETS: tl.constexpr,
        WIDE: tl.constexpr,
        DOWNCAST: tl.constexpr,
        BLOCK: tl.constexpr,
    ):
        # One program: outputs (n, od, oh, ow .. ow + BLOCK - 1), every channel; tensors channels-last (N, D, H, W, C).
        row = tl.program_id(0)
        oh = row % height_out
        od = (row // height_out) % depth_out
        n = row // (height_out * depth_out)
        ow = tl.program_id(1) * BLOCK + tl.arange(0, BLOCK)
        c = tl.arange(0, CHANNELS_POW2)
        lanes = (ow < width_out)[:, None] & (c < CHANNELS)[None, :]
        best = tl.full((BLOCK, CHANNELS_POW2), float("-inf"), tl.float64 if WIDE else tl.float32)  # widened: exact
        # As torch starts: the window's first position inside the input, then the first maximum in (d, h, w) order.
        d0 = tl.maximum(od * STRIDE - padding, 0) - (od * STRIDE - padding)
        h0 = tl.maximum(oh * STRIDE - padding, 0) - (oh * STRIDE - padding)
        w0 = tl.maximum(ow * STRIDE - padding, 0) - (ow * STRIDE - padding)
        where = tl.full((BLOCK, CHANNELS_POW2), 0, tl.int32) + ((d0 * KERNEL + h0) * KERNEL + w0)[:, None]
        for kd in tl.static_range(KERNEL):
            for kh in tl.static_range(KERNEL):
                for kw in tl.static_range(KERNEL):
                    d = od * STRIDE - padding + kd
                    h = oh * STRIDE - padding + kh
                    w = ow * STRIDE - padding + kw
                    inside = (d >= 0) & (d < depth) & (h >= 0) & (h < height) & (w >= 0) & (w < width)
                    position = (((n.to(tl.int64) * depth + d) * height + h) * width + w) * CHANNELS
                    mask = lanes & inside[:, None]
                    value = tl.load(x_ptr + position[:, None] + c[None, :], mask=mask, other=float("-inf")).to(best.dtype)
                    better = mask & ((value > best) | (value != value))  # NaN wins, as in torch
                    best = tl.where(better, value, best)
                    where = tl.where(better, (kd * KERNEL + kh) * KERNEL + kw, where)
        bias = tl.load(bias_ptr + c, mask=c < CHANNELS, other=0)
        value = best + bias[None, :].to(best.dtype)  # 16-bit values added in float32 and rounded, as torch adds them
        if DOWNCAST:
            value = value.to(out_ptr.dtype.element_ty, fp_downcast_rounding="rtne")
        else:
            value = value.to(out_ptr.dtype.element_ty)
        value = tl.where(value < 0, 0, value)  # ReLU; NaN stays NaN
        target = ((((n.to(tl.int64) * depth_out + od) * height_out + oh) * width_out + ow) * CHANNELS)[:, None] + c[None, :]
        tl.store(out_ptr + target, value, mask=lanes)
        if OFFSETS:
            tl.store(offsets_ptr + target, where.to(tl.int8), mask=lanes)

    @triton.jit
    def pool_backward(
        grad_ptr,
        offsets_ptr,
        grad_in_ptr,
        depth,
        height,
        width,
        depth_out,
        height_out,
        width_out,
        padding,
        CHANNELS: tl.constexpr,
        CHANNELS_POW2: tl.constexpr,
        KERNEL: tl.constexpr,
        STRIDE: tl.constexpr,
        REACH: tl.constexpr,
        WIDE: tl.constexpr,
        DOWNCAST: tl.constexpr,
        BLOCK: tl.constexpr,
    ):
        # One program: inputs (n, d, h, w .. w + BLOCK - 1), every channel. Each sums the gradients of the (at
        # most REACH^3) windows that hold it and whose maximum it was: a gather, so no atomics.
        row = tl.program_id(0)
        h = row % height
        d = (row // height) % depth
        n = row // (height * depth)
        w = tl.program_id(1) * BLOCK + tl.arange(0, BLOCK)
        c = tl.arange(0, CHANNELS_POW2)
        lanes = (w < width)[:, None] & (c < CHANNELS)[None, :]
        total = tl.full((BLOCK, CHANNELS_POW2), 0, tl.float64 if WIDE else tl.float32)
        for a in tl.static_range(REACH):
            od = (d + padding) // STRIDE - a
            kd = d + padding - od * STRIDE
            for b in tl.static_range(REACH):
                oh = (h + padding) // STRIDE - b
                kh = h + padding - oh * STRIDE
                for e in tl.static_range(REACH):
                    ow = (w + padding) // STRIDE - e
                    kw = w + padding - ow * STRIDE
                    holds = (od >= 0) & (od < depth_out) & (kd < KERNEL) & (oh >= 0) & (oh < height_out) & (kh < KERNEL)
                    holds = holds & (ow >= 0) & (ow < width_out) & (kw < KERNEL)
                    source = ((((n.to(tl.int64) * depth_out + od) * height_out + oh) * width_out + ow) * CHANNELS)[:, None]
                    mask = lanes & holds[:, None]
                    chosen = tl.load(offsets_ptr + source + c[None, :], mask=mask, other=-1)
                    mine = mask & (chosen == ((kd * KERNEL + kh) * KERNEL + kw)[:, None])
                    total += tl.load(grad_ptr + source + c[None, :], mask=mine, other=0).to(total.dtype)
        target = ((((n.to(tl.int64) * depth + d) * height + h) * width + w) * CHANNELS)[:, None] + c[None, :]
        if DOWNCAST:
            total = total.to(grad_in_ptr.dtype.element_ty, fp_downcast_rounding="rtne")
        else:
            total = total.to(grad_in_ptr.dtype.element_ty)
        tl.store(grad_in_ptr + target, total, mask=lanes)

    return pool_forward, pool_backward


def _pool_grid(rows: int, width: int, block: int) -> tuple[int, int]:
    return rows, -(-width // block)


def _pool_options(dtype: torch.dtype, channels: int, kernel_size: int, stride: int, block: int, warps: int) -> dict:
    """The compile-time options both pool kernels take, for values of ``dtype`` (summed in float64 for
    float64, else in float32 and rounded to nearest where stored in 16 bits)."""
    return {
        "CHANNELS": channels,
        "CHANNELS_POW2": _pow2(channels),
        "KERNEL": kernel_size,
        "STRIDE": stride,
        "WIDE": dtype == torch.float64,
        "DOWNCAST": dtype.itemsize < 4,
        "BLOCK": block,
        "num_warps": warps,
    }


def _pool_sizes(x: torch.Tensor, kernel_size: int, stride: int, padding: int) -> list[int]:
    return [(n + 2 * padding - kernel_size) // stride + 1 for n in x.shape[2:]]


def _channels_last(x: torch.Tensor) -> torch.Tensor:
    """``x`` as the kernels index it, (N, D, H, W, C) contiguous (a view of a channels-last tensor)."""
    return x.permute(0, 2, 3, 4, 1).contiguous()


class _PoolBiasReLU(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx,
        x: torch.Tensor,
        bias: torch.Tensor,
        kernel_size: int,
        stride: int,
        padding: int,
        block: int,
        warps: int,
        keep: bool,
    ) -> torch.Tensor:
        n, channels = x.shape[:2]
        sizes = _pool_sizes(x, kernel_size, stride, padding)
        source = _channels_last(x)
        out = torch.empty(n, *sizes, channels, dtype=x.dtype, device=x.device)
        offsets = torch.empty(out.shape if keep else (1,), dtype=torch.int8, device=x.device)
        forward, _ = _pool_kernels(_interpreting())
        forward[_pool_grid(n * sizes[0] * sizes[1], sizes[2], block)](
            source,
            bias.to(x.dtype).contiguous(),  # added in the input's dtype, as the bias of a convolution in it would be
            out,
            offsets,
            *x.shape[2:],
            *sizes,
            padding,
            OFFSETS=keep,
            **_pool_options(x.dtype, channels, kernel_size, stride, block, warps),
        )
        ctx.save_for_backward(out, offsets)
        ctx.geometry = (tuple(x.shape), kernel_size, stride, padding, block, warps)
        ctx.bias_dtype = bias.dtype
        return out.permute(0, 4, 1, 2, 3)

    @staticmethod
    @torch.autograd.function.once_differentiable  # a second derivative raises rather than being silently wrong
    def backward(ctx, grad: torch.Tensor):
        out, offsets = ctx.saved_tensors
        shape, kernel_size, stride, padding, block, warps = ctx.geometry
        grad_max = _channels_last(grad).masked_fill(out <= 0, 0)  # through the ReLU, as torch's (a NaN passes)
        grad_bias = grad_max.sum((0, 1, 2, 3), dtype=torch.promote_types(grad.dtype, torch.float32)).to(ctx.bias_dtype)
        n, channels, depth, height, width = shape
        grad_in = torch.empty(n, depth, height, width, channels, dtype=grad.dtype, device=grad.device)
        _, backward = _pool_kernels(_interpreting())
        backward[_pool_grid(n * depth * height, width, block)](
            grad_max,
            offsets,
            grad_in,
            depth,
            height,
            width,
            *out.shape[1:4],
            padding,
            REACH=-(-kernel_size // stride),
            **_pool_options(grad.dtype, channels, kernel_size, stride, block, warps),
        )
        return grad_in.permute(0, 4, 1, 2, 3), grad_bias, None, None, None, None, None, None


def pool_bias_relu(
    x: torch.Tensor,
    bias: torch.Tensor,
    *,
    kernel_size: int,
    stride: int,
    padding: int,
    block: int = POOL_BLOCK,
    warps: int = POOL_WARPS,
) -> torch.Tensor:
    """relu(max_pool3d(x, kernel_size, stride, padding) + bias[c]) of an (N, C, D, H, W) ``x``, channels-last
    (C <= 128 and a window of at most 127 values), in one kernel; differentiable in ``x`` and ``bias``.

    The same values as those torch ops: the bias is added in ``x``'s dtype and the sum rounded to it, as
    torch adds. The gradient goes to the first maximum of each window in (d, h, w) order, as torch's does
    (the gradients of several windows that share a maximum are summed in float32). Returns a channels-last
    (N, C, D', H', W') tensor of ``x``'s dtype. ``block``: output positions along W per program, on ``warps`` warps.
    """
    if x.dim() != 5 or bias.shape != (x.shape[1],) or x.shape[1] > 128:
        raise ValueError(f"pool_bias_relu takes (N, C <= 128, D, H, W) and (C,), got {tuple(x.shape)} and {tuple(bias.shape)}")
    for name, value in (("kernel_size", kernel_size), ("stride", stride), ("padding", padding)):
        if not isinstance(value, int) or isinstance(value, bool):
            raise TypeError(f"pool_bias_relu takes one int {name} (the same on every axis), got {value!r}")
    if kernel_size < 1 or stride < 1 or not 0 <= padding <= kernel_size // 2 or kernel_size**3 > 127:
        raise ValueError(
            f"pool_bias_relu needs 1 <= kernel_size (a window of at most 127 values), stride >= 1 and "
            f"0 <= padding <= kernel_size // 2 (as max_pool3d), got {kernel_size}, {stride}, {padding}"
        )
    if min(_pool_sizes(x, kernel_size, stride, padding)) < 1:
        raise ValueError(f"pool_bias_relu: input {tuple(x.shape)} is too small for a {kernel_size}^3 window")
    # Offsets only where a gradient can be asked for (Function.forward itself runs without grad mode).
    keep = torch.is_grad_enabled() and (x.requires_grad or bias.requires_grad)
    return _PoolBiasReLU.apply(x, bias, kernel_size, stride, padding, block, warps, keep)
