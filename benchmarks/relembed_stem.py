"""The ResNet stem's first convolution alone (7^3, stride 2, 3 -> 64 channels): forward and weight gradient, per way.

    python benchmarks/relembed_stem.py --device cuda:0 [--grid 100 --batch-size 256]
    python benchmarks/relembed_stem.py --device cpu --grid 32 --batch-size 2

Ways (all the same function; the table's "max |diff|" is against ``plain`` in float32 on two 33^3 samples):
``plain`` F.conv3d as the layer runs it; ``s2d`` :func:`relembed.conv.space_to_depth_conv3d` (stride 1,
4^3 kernel, 24 channels); ``s2d32`` / ``s2d64`` the same with the 24 channels zero-padded to 32 / 64
(tensor-core kernels may want them); ``s2d-ncdhw`` s2d on a contiguous (not channels-last) input;
``s2d-2d`` / ``s2d32-2d`` the stride-1 convolution as a 2D one, its 4 depth taps unfolded into 96 / 128
channels (``space_to_depth_conv3d(as_2d=True)``: cuDNN's 2D kernels); ``s2d32-triton`` (only when
named) s2d32's convolution compiled in max-autotune mode (Inductor's Triton templates against cuDNN). On
CUDA under bf16 autocast with cudnn.benchmark, channels-last unless said; the input is a random binary
grid, the incoming gradient random. TFLOP/s count the plain convolution's multiply-adds (forward) and
twice them (forward + weight gradient), so every way is scored on the same work. With ``--kernels`` the
three device kernels that took the most time in each way are printed, with their times.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import torch
from torch.nn import functional

from relembed.conv import space_to_depth_conv3d

WAYS = ("plain", "s2d", "s2d32", "s2d64", "s2d-ncdhw", "s2d-2d", "s2d32-2d", "s2d32-triton")
#: Not run unless named: compiling takes minutes.
SLOW_WAYS = ("s2d32-triton",)


def _way(name: str):
    if name == "plain":
        return lambda x, w, b: functional.conv3d(x, w, b, stride=2, padding=3)
    multiple = {"s2d32": 32, "s2d64": 64}.get(name.split("-")[0], 1)
    if name == "s2d32-triton":
        return _autotuned(multiple)
    return functools.partial(_s2d, multiple=multiple, as_2d=name.endswith("-2d"))


def _s2d(x, w, b, *, multiple, as_2d=False):
    return space_to_depth_conv3d(x, w, b, stride=2, padding=3, channel_multiple=multiple, as_2d=as_2d)


def _autotuned(multiple: int):
    """s2d compiled in max-autotune mode: Inductor fuses the padding and block copies and times its Triton
    convolution templates against cuDNN, keeping the faster (forward; the weight gradient of a 3D
    convolution stays with cuDNN)."""

    def way(x, w, b):
        return _s2d(x, w, b, multiple=multiple)

    compiled = torch.compile(way, mode="max-autotune-no-cudagraphs", dynamic=False)
    return lambda x, w, b: (way if x.device.type == "cpu" else compiled)(x, w, b)


def _sync(device: str) -> None:
    if device != "cpu":
        torch.cuda.synchronize()


def _time(fn, repeats: int, device: str) -> float:
    fn()  # warm-up (cudnn.benchmark picks its kernels here)
    _sync(device)
    started = time.perf_counter()
    for _ in range(repeats):
        fn()
    _sync(device)
    return (time.perf_counter() - started) / repeats


def _top_kernels(fn, device: str) -> str:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CUDA]) as profiler:
        fn()
        _sync(device)
    events = sorted(profiler.key_averages(), key=lambda e: e.self_device_time_total, reverse=True)
    return " + ".join(f"{event.key[:60]} ({event.self_device_time_total / 1e3:.1f} ms)" for event in events[:3]) or "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--grid", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    default = [w for w in WAYS if w not in SLOW_WAYS]
    parser.add_argument("--ways", default=",".join(default), help=f"comma-separated, of {', '.join(WAYS)}")
    parser.add_argument("--kernels", action="store_true", help="on CUDA: name each way's costliest kernel")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    ways = [w.strip() for w in args.ways.split(",") if w.strip()]
    if unknown := [w for w in ways if w not in WAYS]:
        parser.error(f"unknown ways {unknown}; known: {', '.join(WAYS)}")
    cuda = args.device != "cpu"
    torch.backends.cudnn.benchmark = True
    generator = torch.Generator().manual_seed(0)
    conv = torch.nn.Conv3d(3, 64, 7, stride=2, padding=3)
    check = min(args.grid, 33)  # an odd size: the far end is cropped, not padded
    small = (torch.rand(2, 3, check, check, check, generator=generator) < 0.1).float()
    reference = functional.conv3d(small, conv.weight, conv.bias, stride=2, padding=3)
    torch.manual_seed(0)  # the big tensors are drawn where they are used (drawing 8 GB on the host took minutes)
    grid = torch.rand(args.batch_size, 3, args.grid, args.grid, args.grid, device=args.device) < 0.1
    out_size = (args.grid + 6 - 7) // 2 + 1
    gradient = torch.randn(args.batch_size, 64, out_size, out_size, out_size, device=args.device)
    macs = args.batch_size * 64 * out_size**3 * 3 * 7**3
    device_name = torch.cuda.get_device_name(0) if cuda else f"cpu ({torch.get_num_threads()} threads)"
    rows = {}
    for name in ways:
        way = _way(name)
        with torch.no_grad():
            diff = float((way(small, conv.weight, conv.bias) - reference).abs().max())
        layout = torch.channels_last_3d if cuda and name != "s2d-ncdhw" else torch.contiguous_format
        x = grid.float().contiguous(memory_format=layout)
        weight = conv.weight.detach().to(args.device).contiguous(memory_format=layout).requires_grad_()
        bias = conv.bias.detach().to(args.device).requires_grad_()
        grad = gradient.contiguous(memory_format=layout)
        autocast = torch.autocast("cuda", dtype=torch.bfloat16) if cuda else torch.autocast("cpu", enabled=False)

        def forward(way=way, x=x, weight=weight, bias=bias, autocast=autocast):
            with torch.no_grad(), autocast:
                return way(x, weight, bias)

        def both(way=way, x=x, weight=weight, bias=bias, grad=grad, autocast=autocast):
            with autocast:
                out = way(x, weight, bias)
            out.backward(grad.to(out.dtype))

        seconds_forward = _time(forward, args.repeats, args.device)
        seconds_both = _time(both, args.repeats, args.device)
        rows[name] = {
            "forward_ms": 1e3 * seconds_forward,
            "forward_and_wgrad_ms": 1e3 * seconds_both,
            "forward_tflops": 2 * macs / seconds_forward / 1e12,
            "training_tflops": 4 * macs / seconds_both / 1e12,
            "max_abs_diff": diff,
        }
        if cuda and args.kernels:
            rows[name]["forward_kernels"] = _top_kernels(forward, args.device)
            rows[name]["training_kernels"] = _top_kernels(both, args.device)
        print(f"{name}: {json.dumps(rows[name])}", flush=True)
        if args.json is not None:  # after every way, in case a time limit ends the run
            args.json.write_text(json.dumps({"device": device_name, "ways": rows}, indent=1))
    print(f"\nstem convolution 7^3 / 2, 3 -> 64, {args.grid}^3, batch {args.batch_size}", end=" ")
    print(f"on {device_name}, torch {torch.__version__}")
    print("| way | forward ms | forward + weight grad ms | TFLOP/s forward | TFLOP/s training | max abs diff (fp32) |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(
            f"| {name} | {r['forward_ms']:.1f} | {r['forward_and_wgrad_ms']:.1f} | {r['forward_tflops']:.1f} | "
            f"{r['training_tflops']:.1f} | {r['max_abs_diff']:.1e} |"
        )


if __name__ == "__main__":
    main()
