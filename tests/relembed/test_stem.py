"""The ResNet stem computed pool first: the same values as the written order (conv -> ReLU -> pool)."""

from __future__ import annotations

import torch
from torch.nn import functional

from relembed.stem import ResNetStem


def test_bias_and_relu_commute_with_the_max_pool_bit_for_bit():
    """The identity the stem rests on, on the same convolution output, in float32 and bf16 (rounded sums are
    non-decreasing in each term), with ties and the pool's -inf padding."""
    generator = torch.Generator().manual_seed(0)
    for dtype in (torch.float32, torch.bfloat16):
        y = (torch.randn(2, 6, 9, 8, 7, generator=generator) * 4).round().to(dtype)  # many tied values
        y[0, 0] = torch.randn(9, 8, 7, generator=generator).to(dtype)
        bias = torch.randn(6, generator=generator).to(dtype).view(1, -1, 1, 1, 1)
        written = functional.max_pool3d(torch.relu(y + bias), 3, 2, 1)
        pooled_first = torch.relu(functional.max_pool3d(y, 3, 2, 1) + bias)
        assert torch.equal(written, pooled_first), dtype


def test_the_stem_equals_the_written_order_with_its_gradients():
    torch.manual_seed(1)
    stem = ResNetStem().double()
    stem[0].on_cpu = True  # the space-to-depth rewrite too, as on a GPU
    x = (torch.rand(2, 3, 21, 20, 19, dtype=torch.float64) < 0.3).double()
    results = []
    for pool_first in (True, False):
        stem.pool_first = pool_first
        stem.zero_grad()
        out = stem(x)
        out.square().sum().backward()
        results.append((out.detach(), stem[0].weight.grad.clone(), stem[0].bias.grad.clone()))
    (a, wa, ba), (b, wb, bb) = results
    assert a.shape == (2, 64, 6, 5, 5)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    torch.testing.assert_close(wa, wb, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(ba, bb, rtol=1e-10, atol=1e-10)


def test_the_stem_keeps_the_keys_of_the_sequential_it_replaced():
    stem = ResNetStem()
    plain = torch.nn.Sequential(torch.nn.Conv3d(3, 64, 7, stride=2, padding=3), torch.nn.ReLU(), torch.nn.MaxPool3d(3, 2, 1))
    assert stem.state_dict().keys() == plain.state_dict().keys() == {"0.weight", "0.bias"}
    stem.load_state_dict(plain.state_dict())
    x = (torch.rand(1, 3, 16, 16, 16) < 0.3).float()
    with torch.no_grad():
        torch.testing.assert_close(stem(x), plain(x), rtol=1e-5, atol=1e-6)  # the bias added after the pool: rounding
