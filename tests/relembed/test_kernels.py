"""The stem's Triton kernels against torch's ops: run on the CPU by Triton's interpreter (a dev dependency), and on
a GPU where there is one. The interpreter rounds float32 to bf16 by truncation (a GPU rounds to nearest, as
torch does), so the exact comparisons here use values that every format holds (or no 16-bit output)."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional

from relembed import kernels
from relembed.conv import block_sizes, gathered_blocks
from relembed.stem import ResNetStem

pytest.importorskip("triton")

CHANNELS_LAST = torch.channels_last_3d


@pytest.fixture
def interpret(monkeypatch):
    """Triton's interpreter for the kernels built in this test (they are cached per interpreter flag)."""
    monkeypatch.setenv("TRITON_INTERPRET", "1")


def _reference_blocks(x, *, kernel_size, stride, padding, taps, channels, dtype):
    return gathered_blocks(
        x, kernel_size=kernel_size, stride=stride, padding=padding, taps=taps, channels=channels, dtype=dtype, triton=False
    )


@pytest.mark.parametrize(
    ("shape", "kernel_size", "stride", "padding", "multiple", "layout", "dtype"),
    [
        ((2, 3, 8, 8, 8), 7, 2, 3, 1, CHANNELS_LAST, torch.float32),  # the ResNet stem's geometry
        ((1, 3, 9, 7, 5), 7, 2, 3, 1, CHANNELS_LAST, torch.float64),  # odd sizes: the far ends cropped
        ((1, 3, 10, 9, 8), 7, 2, 3, 32, CHANNELS_LAST, torch.float32),  # zero padding channels
        ((1, 2, 9, 8, 7), 5, 2, 2, 1, torch.contiguous_format, torch.float64),  # NCDHW
        ((1, 1, 9, 9, 9), 3, 3, 1, 1, CHANNELS_LAST, torch.float32),  # stride 3, one tap
    ],
)
@pytest.mark.parametrize("runs", [True, False])
def test_the_gather_kernel_equals_torchs_copies(interpret, shape, kernel_size, stride, padding, multiple, layout, dtype, runs):
    torch.manual_seed(0)
    x = torch.randn(shape, dtype=dtype).contiguous(memory_format=layout)
    _, blocks = block_sizes(shape[2:], kernel_size=kernel_size, stride=stride, padding=padding)
    block_channels = shape[1] * stride**3
    channels = block_channels + (-block_channels % multiple)
    for taps in sorted({1, blocks}):
        expected = _reference_blocks(
            x, kernel_size=kernel_size, stride=stride, padding=padding, taps=taps, channels=channels, dtype=dtype
        )
        images, channels_out, rows, cols = expected.shape
        out = torch.full((images, rows, cols, channels_out), float("nan"), dtype=dtype)  # every value must be written
        kernels.gather_blocks(x, out, stride=stride, padding=padding, taps=taps, block_channels=channels, block=256, runs=runs)
        assert torch.equal(out.permute(0, 3, 1, 2), expected), f"{taps} taps"


def test_the_gather_kernel_casts_binary_grids_to_bf16_exactly(interpret):
    x = (torch.rand(2, 3, 12, 12, 12, generator=torch.Generator().manual_seed(1)) < 0.3).float()
    x = x.contiguous(memory_format=CHANNELS_LAST)
    expected = _reference_blocks(x, kernel_size=7, stride=2, padding=3, taps=4, channels=24, dtype=torch.bfloat16)
    out = torch.empty(expected.shape[0], *expected.shape[2:], 96, dtype=torch.bfloat16)
    kernels.gather_blocks(x, out, stride=2, padding=3, taps=4, block_channels=24)
    assert torch.equal(out.permute(0, 3, 1, 2), expected)


def test_the_gather_refuses_an_output_of_the_wrong_shape():
    x = torch.zeros(2, 3, 12, 12, 12)
    with pytest.raises(ValueError, match="does not hold 4 taps of 24 channels"):
        kernels.gather_blocks(x, torch.empty(12, 9, 9, 95), stride=2, padding=3, taps=4, block_channels=24)


def _torch_pool(x, bias):
    return torch.relu(functional.max_pool3d(x, 3, 2, 1) + bias.to(x.dtype).view(1, -1, 1, 1, 1))


@pytest.mark.parametrize(
    ("shape", "dtype", "ties"),
    [
        ((2, 3, 5, 4, 3), torch.float64, False),
        ((1, 2, 4, 5, 6), torch.float32, True),  # small integers: windows with tied maxima
        ((1, 3, 3, 3, 3), torch.float64, True),
    ],
)
def test_the_pool_kernel_equals_torchs_pool_bias_and_relu_forward_and_backward(interpret, shape, dtype, ties):
    torch.manual_seed(2)
    x = (torch.randint(-3, 4, shape) if ties else torch.randn(shape)).to(dtype).contiguous(memory_format=CHANNELS_LAST)
    bias = torch.randn(shape[1], dtype=dtype)
    grad = torch.randn(shape[0], shape[1], *[(n + 1) // 2 for n in shape[2:]], dtype=dtype)
    x1, b1 = x.clone().requires_grad_(), bias.clone().requires_grad_()
    x2, b2 = x.clone().requires_grad_(), bias.clone().requires_grad_()
    out = kernels.pool_bias_relu(x1, b1, kernel_size=3, stride=2, padding=1, block=4)
    expected = _torch_pool(x2, b2)
    assert torch.equal(out, expected)
    assert out.is_contiguous(memory_format=CHANNELS_LAST)
    out.backward(grad)
    expected.backward(grad)
    # The same input receives each gradient (ties go to the window's first maximum, as in torch); only the order
    # of the sums of windows sharing a maximum may differ.
    torch.testing.assert_close(x1.grad, x2.grad, rtol=0, atol=1e-12 if dtype == torch.float64 else 1e-6)
    torch.testing.assert_close(b1.grad, b2.grad, rtol=1e-12 if dtype == torch.float64 else 1e-5, atol=0)
    with torch.no_grad():  # without grad no offsets are kept; the values are the same
        assert torch.equal(kernels.pool_bias_relu(x, bias, kernel_size=3, stride=2, padding=1), expected.detach())


def test_the_pool_kernel_follows_torch_at_the_edges(interpret, monkeypatch):
    """A strided bias; a NaN input (its window's output is NaN and passes the gradient, as torch's ReLU does);
    a second derivative raises instead of missing a term; no offsets are kept where no gradient can be asked."""
    torch.manual_seed(4)
    x = torch.randn(1, 2, 3, 4, 3, dtype=torch.float64).contiguous(memory_format=CHANNELS_LAST)
    strided = torch.arange(4.0, dtype=torch.float64)[::2]
    assert torch.equal(kernels.pool_bias_relu(x, strided, kernel_size=3, stride=2, padding=1), _torch_pool(x, strided))
    x[0, 1, 1, 2, 1] = float("nan")
    zero = torch.zeros(2, dtype=torch.float64)
    x1, x2 = x.clone().requires_grad_(), x.clone().requires_grad_()
    out, expected = kernels.pool_bias_relu(x1, zero, kernel_size=3, stride=2, padding=1), _torch_pool(x2, zero)
    assert torch.equal(out.isnan(), expected.isnan()) and out.isnan().any()
    out.sum().backward()
    expected.sum().backward()
    assert torch.equal(x1.grad, x2.grad)
    clean = x.nan_to_num().requires_grad_()
    squares = kernels.pool_bias_relu(clean, zero, kernel_size=3, stride=2, padding=1).square().sum()
    (gradient,) = torch.autograd.grad(squares, clean, create_graph=True)  # 2 f routed back: depends on x
    with pytest.raises(RuntimeError, match="once_differentiable"):
        gradient.square().sum().backward()  # a gradient penalty: torch's pool would differentiate it
    kept = []
    apply = kernels._PoolBiasReLU.apply
    monkeypatch.setattr(kernels._PoolBiasReLU, "apply", lambda *args: kept.append(args[-1]) or apply(*args))
    bias = torch.nn.Parameter(zero.clone())
    with torch.no_grad():
        kernels.pool_bias_relu(x, bias, kernel_size=3, stride=2, padding=1)
    kernels.pool_bias_relu(x, bias, kernel_size=3, stride=2, padding=1)
    assert kept == [False, True]


def test_the_pool_kernel_refuses_what_it_does_not_cover():
    with pytest.raises(ValueError, match="takes"):
        kernels.pool_bias_relu(torch.zeros(1, 4, 5, 5, 5), torch.zeros(3), kernel_size=3, stride=2, padding=1)
    with pytest.raises(ValueError, match="takes"):
        kernels.pool_bias_relu(torch.zeros(1, 200, 5, 5, 5), torch.zeros(200), kernel_size=3, stride=2, padding=1)
    with pytest.raises(ValueError, match="padding <= kernel_size // 2"):
        kernels.pool_bias_relu(torch.zeros(1, 4, 5, 5, 5), torch.zeros(4), kernel_size=2, stride=1, padding=2)
    with pytest.raises(ValueError, match="at most 127"):
        kernels.pool_bias_relu(torch.zeros(1, 4, 9, 9, 9), torch.zeros(4), kernel_size=6, stride=1, padding=0)
    with pytest.raises(TypeError, match="one int kernel_size"):
        kernels.pool_bias_relu(torch.zeros(1, 4, 5, 5, 5), torch.zeros(4), kernel_size=(3, 3, 3), stride=2, padding=1)
    with pytest.raises(ValueError, match="too small"):
        kernels.pool_bias_relu(torch.zeros(1, 4, 2, 5, 5), torch.zeros(4), kernel_size=5, stride=1, padding=1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_on_a_gpu_the_stem_with_its_kernels_equals_the_stem_without():
    """bf16 under autocast, the model's case: the kernels' values bit for bit (rounding to nearest here), the
    gradients to bf16 rounding."""
    torch.manual_seed(3)
    stem = ResNetStem().cuda().to(memory_format=CHANNELS_LAST)
    x = (torch.rand(4, 3, 40, 40, 40, device="cuda") < 0.2).float().contiguous(memory_format=CHANNELS_LAST)
    results = []
    for fast in (True, False):
        stem.fused, stem[0].triton = fast, fast
        stem.zero_grad()
        with torch.autocast("cuda", dtype=torch.bfloat16):
            out = stem(x)
        out.float().square().sum().backward()
        results.append((out.detach(), stem[0].weight.grad.clone(), stem[0].bias.grad.clone()))
    (a, wa, ba), (b, wb, bb) = results
    assert torch.equal(a, b)
    torch.testing.assert_close(wa, wb, rtol=2e-2, atol=1e-2)
    torch.testing.assert_close(ba, bb, rtol=2e-2, atol=1e-2)
