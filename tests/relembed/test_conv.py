"""The space-to-depth convolution against torch's own conv3d, and the ResNet stem that uses it."""

from __future__ import annotations

import itertools

import pytest
import torch
from torch.nn import functional

from relembed.conv import SpaceToDepthConv3d, space_to_depth, space_to_depth_conv3d
from relembed.models import ResNet3D

CASES = [  # kernel, stride, padding, input sizes (odd and even, so the far ends are both padded and cropped)
    (7, 2, 3, (11, 13, 10)),
    (3, 2, 1, (8, 9, 10)),
    (5, 3, 2, (10, 7, 12)),
    (4, 2, 0, (9, 9, 9)),
    (3, 1, 1, (5, 6, 7)),
]


@pytest.mark.parametrize("kernel, stride, padding, sizes", CASES)
@pytest.mark.parametrize("channel_multiple, as_2d", [(1, False), (32, False), (1, True), (32, True)])
def test_space_to_depth_conv3d_is_conv3d_forward_and_backward(kernel, stride, padding, sizes, channel_multiple, as_2d):
    generator = torch.Generator().manual_seed(kernel * 10 + stride)
    x = torch.randn(2, 3, *sizes, generator=generator, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(5, 3, kernel, kernel, kernel, generator=generator, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(5, generator=generator, dtype=torch.float64, requires_grad=True)
    upstream = None
    results = []
    for fn in (
        lambda: functional.conv3d(x, weight, bias, stride=stride, padding=padding),
        lambda: space_to_depth_conv3d(
            x, weight, bias, stride=stride, padding=padding, channel_multiple=channel_multiple, as_2d=as_2d
        ),
    ):
        out = fn()
        if upstream is None:
            upstream = torch.randn(out.shape, generator=generator, dtype=torch.float64)
        grads = torch.autograd.grad(out, (x, weight, bias), upstream)
        results.append((out, *grads))
    for plain, rewritten in zip(*results, strict=True):
        assert plain.shape == rewritten.shape
        torch.testing.assert_close(rewritten, plain, rtol=0, atol=1e-11)


def test_space_to_depth_puts_each_blocks_values_in_its_channels():
    x = torch.arange(2 * 3 * 4 * 6 * 2, dtype=torch.float64).reshape(2, 3, 4, 6, 2)
    for layout in (torch.contiguous_format, torch.channels_last_3d):
        cut = space_to_depth(x.contiguous(memory_format=layout), 2, channels=26, memory_format=layout)
        assert cut.shape == (2, 26, 2, 3, 1) and cut.is_contiguous(memory_format=layout)
        for i, j, k, c in itertools.product(range(2), range(2), range(2), range(3)):
            torch.testing.assert_close(cut[:, ((i * 2 + j) * 2 + k) * 3 + c], x[:, c, i::2, j::2, k::2], rtol=0, atol=0)
        assert not cut[:, 24:].any()
    with pytest.raises(ValueError, match="cannot hold"):
        space_to_depth(x, 2, channels=23)


@pytest.mark.parametrize("as_2d", [False, True])
def test_under_autocast_the_rewrite_casts_first_and_gives_the_autocast_result(as_2d):
    """Cast to bf16 before the block copies, not in the convolution: the same bf16 values go into the same sums."""
    generator = torch.Generator().manual_seed(5)
    x = (torch.rand(2, 3, 14, 13, 12, generator=generator) < 0.3).float()
    weight = torch.randn(8, 3, 7, 7, 7, generator=generator)
    bias = torch.randn(8, generator=generator)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        plain = functional.conv3d(x, weight, bias, stride=2, padding=3)
        rewritten = space_to_depth_conv3d(x, weight, bias, stride=2, padding=3, channel_multiple=32, as_2d=as_2d)
    assert rewritten.dtype == plain.dtype == torch.bfloat16
    # Both sum the same bf16 products in float32 (in another order) and round to bf16: one bf16 step at most.
    torch.testing.assert_close(rewritten.float(), plain.float(), rtol=2**-7, atol=2**-7)


def test_space_to_depth_conv3d_keeps_channels_last_and_refuses_other_kernels():
    x = torch.randn(1, 3, 12, 12, 12).contiguous(memory_format=torch.channels_last_3d)
    weight = torch.randn(4, 3, 7, 7, 7)
    out = space_to_depth_conv3d(x, weight, None, stride=2, padding=3)
    assert out.is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(out, functional.conv3d(x, weight, stride=2, padding=3), rtol=0, atol=1e-4)  # float32 sums
    with pytest.raises(ValueError, match="cubic kernel"):
        space_to_depth_conv3d(x, torch.randn(4, 3, 7, 5, 7), None, stride=2, padding=3)
    with pytest.raises(ValueError, match="channel_multiple"):
        SpaceToDepthConv3d(3, 4, 7, stride=2, padding=3, channel_multiple=0)


def test_stem_layer_has_the_plain_layers_parameters_and_both_paths_agree():
    torch.manual_seed(0)
    plain = torch.nn.Conv3d(3, 8, 7, stride=2, padding=3)
    layer = SpaceToDepthConv3d(3, 8, 7, stride=2, padding=3)
    assert {k: v.shape for k, v in layer.state_dict().items()} == {k: v.shape for k, v in plain.state_dict().items()}
    layer.load_state_dict(plain.state_dict())
    x = (torch.rand(2, 3, 21, 20, 19) < 0.2).float()
    expected = plain(x)
    torch.testing.assert_close(layer(x), expected, rtol=0, atol=0)  # on the CPU: the plain convolution itself
    layer.on_cpu = True
    torch.testing.assert_close(layer(x), expected, rtol=1e-5, atol=1e-5)  # the rewrite, forced


def test_resnet_loads_a_state_dict_of_the_plain_stem():
    """Checkpoints written before the stem was rewritten (an nn.Conv3d there) load strictly and give the same embedding."""
    torch.manual_seed(1)
    old = ResNet3D((1, 1, 1, 1))
    old.stem[0] = torch.nn.Conv3d(3, 64, 7, stride=2, padding=3)
    new = ResNet3D((1, 1, 1, 1))
    assert isinstance(new.stem[0], SpaceToDepthConv3d)
    new.load_state_dict(old.state_dict(), strict=True)
    new.stem[0].on_cpu = True
    x = (torch.rand(1, 3, 24, 24, 24) < 0.2).float()
    with torch.no_grad():
        torch.testing.assert_close(new(x), old(x), rtol=1e-4, atol=1e-5)


def test_off_the_cpu_the_rewrite_runs_in_16_bit_only(monkeypatch):
    """The dispatch by dtype, on the meta device (it stands for a GPU here: not the CPU, and shapes only)."""
    import relembed.conv

    calls = []
    monkeypatch.setattr(relembed.conv, "space_to_depth_conv3d", lambda *args, **options: calls.append(options) or "rewritten")
    layer = SpaceToDepthConv3d(3, 8, 7, stride=2, padding=3).to("meta")
    assert layer(torch.empty(1, 3, 20, 20, 20, device="meta", dtype=torch.bfloat16)) == "rewritten"
    assert calls == [{"stride": 2, "padding": 3, "channel_multiple": 32, "as_2d": False, "triton": True}]
    plain = layer(torch.empty(1, 3, 20, 20, 20, device="meta"))  # float32 (TF32 on a GPU): cuDNN's own kernels
    assert plain.shape == (1, 8, 10, 10, 10) and len(calls) == 1


def test_the_layer_takes_one_int_per_option_and_leaves_what_the_rewrite_does_not_cover_to_conv3d():
    for options in ({"stride": (2, 2, 1), "padding": 3}, {"stride": 2, "padding": "same"}):
        with pytest.raises(TypeError, match="must be one int"):
            SpaceToDepthConv3d(3, 4, 7, **options)
    layer = SpaceToDepthConv3d(3, 4, 5, stride=2, padding=2, on_cpu=True)
    x = torch.randn(3, 11, 12, 13)  # unbatched: conv3d takes it, the rewrite would not
    torch.testing.assert_close(layer(x), functional.conv3d(x, layer.weight, layer.bias, stride=2, padding=2))
    layer.dilation = (2, 2, 2)  # changed after construction: the plain convolution honours it
    batched = x[None]
    expected = functional.conv3d(batched, layer.weight, layer.bias, stride=2, padding=2, dilation=2)
    torch.testing.assert_close(layer(batched), expected)
