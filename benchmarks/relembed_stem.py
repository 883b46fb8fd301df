"""The ResNet stem's first convolution alone (7^3, stride 2, 3 -> 64 channels): forward and weight gradient, per way.

    python benchmarks/relembed_stem.py --device cuda:0 [--grid 100 --batch-size 256]
    python benchmarks/relembed_stem.py --device cpu --grid 32 --batch-size 2

Ways (all the same function; the table's "max |diff|" is against ``plain`` in float32 on two 33^3 samples):
``plain`` F.conv3d as the layer runs it; ``s2d`` :func:`relembed.conv.space_to_depth_conv3d` (stride 1,
4^3 kernel, 24 channels); ``s2d32`` / ``s2d64`` the same with the 24 channels zero-padded to 32 / 64
(tensor-core kernels may want them); ``s2d-ncdhw`` s2d on a contiguous (not channels-last) input;
``s2d-2d`` / ``s2d32-2d`` the stride-1 convolution as a 2D one, its 4 depth taps unfolded into 96 / 128
channels (``space_to_depth_conv3d(as_2d=True)``: cuDNN's 2D kernels). On CUDA every s2d way puts its input
into blocks (and stacks) by one pass of a Triton kernel (``relembed.kernels``); ``s2d32-copies`` /
``s2d-2d-copies`` do it by torch's copies instead, as before (pad, blocks, stack). ``s2d32-inductor``
(only when named) s2d32's convolution compiled in max-autotune mode (Inductor's Triton templates against
cuDNN). On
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

from relembed.conv import gathered_blocks, space_to_depth_conv3d

WAYS = ("plain", "s2d", "s2d32", "s2d64", "s2d-ncdhw", "s2d-2d", "s2d32-2d", "s2d32-copies", "s2d-2d-copies", "s2d32-inductor")
#: Not run unless named: compiling takes minutes.
SLOW_WAYS = ("s2d32-inductor",)


def _way(name: str):
    if name == "plain":
        return lambda x, w, b: functional.conv3d(x, w, b, stride=2, padding=3)
    multiple = {"s2d32": 32, "s2d64": 64}.get(name.split("-")[0], 1)
    if name == "s2d32-inductor":
        return _autotuned(multiple)
    as_2d = "-2d" in name
    return functools.partial(_s2d, multiple=multiple, as_2d=as_2d, triton=not name.endswith("-copies"))


def _s2d(x, w, b, *, multiple, as_2d=False, triton=True):
    return space_to_depth_conv3d(x, w, b, stride=2, padding=3, channel_multiple=multiple, as_2d=as_2d, triton=triton)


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


def _check_gather(batch: int, grid: int, device: str) -> None:
    """Print whether the Triton kernel's blocks equal torch's copies, bit for bit, on this device: uniform random
    float32 inputs (not only 0 and 1, so the rounding to bf16 is checked), of the benchmark's full size (offsets
    past 2^31), channels-last and contiguous, for the 3D form (1 tap) and the 2D form (4)."""
    x = torch.rand(batch, 3, grid, grid, grid, device=device)
    for layout in (torch.channels_last_3d, torch.contiguous_format):
        for taps in (1, 4):
            options = {"kernel_size": 7, "stride": 2, "padding": 3, "taps": taps, "channels": 24, "dtype": torch.bfloat16}
            with torch.no_grad():
                same = torch.equal(
                    gathered_blocks(x.contiguous(memory_format=layout), triton=True, **options),
                    gathered_blocks(x.contiguous(memory_format=layout), triton=False, **options),
                )
            print(
                f"gather check ({'channels-last' if layout != torch.contiguous_format else 'NCDHW'}, {taps} taps, "
                f"float32 -> bf16, batch {batch}): Triton kernel == torch's copies: {same}",
                flush=True,
            )
            torch.cuda.empty_cache()


def _gather_configs(configs: str, batch: int, grid: int, device: str, repeats: int) -> None:
    """Time the Triton gather alone (bf16 out of a float32 channels-last input) per BLOCKxWARPS configuration,
    reading runs of values and value by value."""
    from relembed import kernels

    x = (torch.rand(batch, 3, grid, grid, grid, device=device) < 0.1).float().contiguous(memory_format=torch.channels_last_3d)
    for taps in (1, 4):
        options = {"kernel_size": 7, "stride": 2, "padding": 3, "taps": taps, "channels": 24, "dtype": torch.bfloat16}
        shape = gathered_blocks(x[:1], **options).shape  # (Z, taps C', Hb, Wb) of one input
        out = torch.empty(batch * shape[0], shape[2], shape[3], shape[1], dtype=torch.bfloat16, device=device)
        for config in configs.split(","):
            block, warps = (int(v) for v in config.split("x"))
            for runs in (True, False):

                def run(block=block, warps=warps, taps=taps, out=out, runs=runs):
                    kernels.gather_blocks(
                        x, out, stride=2, padding=3, taps=taps, block_channels=24, block=block, warps=warps, runs=runs
                    )

                ms = 1e3 * _time(run, repeats, device)
                rate = out.numel() * 2 / ms / 1e9
                how = "runs" if runs else "values"
                print(f"gather {taps} taps, {how}, block {block}, {warps} warps: {ms:.2f} ms ({rate:.2f} TB/s written)")


def _pool_rows(configs: str, batch: int, grid: int, device: str, repeats: int) -> None:
    """The stem's pool, bias and ReLU on its bf16 convolution output (channels-last), by torch's ops (pooled
    first, as relembed.stem.ResNetStem does without its kernel) and by relembed.kernels.pool_bias_relu per
    BLOCKxWARPS of ``configs``: the forward compared bit for bit, the input gradients by their largest
    difference, and all timed (forward without grad; forward with grad and backward)."""

    size = (grid + 6 - 7) // 2 + 1
    shape = (batch, 64, size, size, size)
    x = torch.randn(shape, device=device, dtype=torch.bfloat16).contiguous(memory_format=torch.channels_last_3d)
    bias = torch.randn(64, device=device)
    ways = {"torch ops": lambda x, b: torch.relu(functional.max_pool3d(x, 3, 2, 1) + b.to(x.dtype).view(1, -1, 1, 1, 1))}
    for config in configs.split(","):
        block, warps = (int(v) for v in config.split("x"))
        ways[f"kernel {config}"] = functools.partial(_pool_kernel, block=block, warps=warps)
    results = {}
    for name, way in ways.items():
        xg, bg = x.detach().requires_grad_(), bias.detach().requires_grad_()
        out = way(xg, bg)
        grad = torch.ones_like(out)
        out.backward(grad)
        results[name] = (out.detach(), xg.grad)

        def forward(way=way):
            with torch.no_grad():
                way(x, bias)

        def both(way=way, xg=xg, bg=bg, grad=grad):
            way(xg, bg).backward(grad)

        print(
            f"pool + bias + ReLU, {name}: forward {1e3 * _time(forward, repeats, device):.1f} ms, "
            f"forward + backward {1e3 * _time(both, repeats, device):.1f} ms",
            flush=True,
        )
        del xg, bg
        torch.cuda.empty_cache()
    a, ga = results.pop("torch ops")
    for name, (b, gb) in results.items():
        worst = float((ga.float() - gb.float()).abs().max())
        print(f"pool check, {name}: forward equal to torch's {torch.equal(a, b)}, input gradients max |diff| {worst:.3g}")


def _pool_kernel(x, b, *, block, warps):
    from relembed import kernels

    return kernels.pool_bias_relu(x, b, kernel_size=3, stride=2, padding=1, block=block, warps=warps)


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
    parser.add_argument("--gather-configs", help="on CUDA: time the Triton gather per BLOCKxWARPS, e.g. 1024x4,2048x8")
    parser.add_argument("--pool-configs", help="on CUDA: the stem's pool by torch and the kernel per BLOCKxWARPS, e.g. 16x4")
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
    if cuda:
        _check_gather(args.batch_size, args.grid, args.device)
        if args.gather_configs:
            _gather_configs(args.gather_configs, args.batch_size, args.grid, args.device, args.repeats)
        if args.pool_configs:
            _pool_rows(args.pool_configs, args.batch_size, args.grid, args.device, args.repeats)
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
