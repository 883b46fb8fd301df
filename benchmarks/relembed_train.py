"""relembed benchmark: training and embedding samples per second, data wait, FLOPs, and what each speed-up buys.

    python benchmarks/relembed_train.py --device cuda:0 [--model resnet18 --grid 100 --batch-size 256]
    python benchmarks/relembed_train.py --device cuda:0 --variants baseline,cudnn,fused,compile --data pairs.mcap
    python benchmarks/relembed_train.py --device cpu --batch-size 4 --steps 3 --variants baseline

The scenes come from ``--data`` (a relsim dataset) or a small dataset recorded first on the same device.
Every step voxelizes its batch on the training device (the data pipeline, timed apart as "data") and
runs forward, backward and Adam (bf16 autocast and channels-last on CUDA). The variants add one change
each to the one before (same seed, same batches): ``cudnn`` cudnn.benchmark mode, ``fused`` the fused
Adam, ``prefetch`` the next batch voxelized while this one trains (``relembed.prefetch``, as ``relembed
train`` does), ``stem8`` the ResNet's first convolution fed 8 input channels (the pair grid's 3 and 5 of
zeros, with zero weights that get no gradient: the same function; cuDNN's tensor-core kernels want channel
counts that are multiples of 8), ``s2d`` instead that convolution as a stride-1 one on 2^3 blocks of the
input turned into 24 channels (space to depth; the same function), ``s2d32`` those channels zero-padded
to 32, ``s2d2d`` the 24-channel stride-1 convolution computed as a 2D one (its 4 depth taps unfolded into 96
channels: ``relembed.conv.space_to_depth_conv3d(as_2d=True)``), ``gather`` the stem's input put into
its blocks (and their stack) by one pass of a Triton kernel instead of torch's copies
(``relembed.kernels``), ``poolfirst`` the stem's max pool before its bias and ReLU
(``relembed.stem.ResNetStem``: the same values), ``poolkernel`` those three in one Triton kernel, forward
and backward (``relembed.kernels.pool_bias_relu``), ``compile`` torch.compile of the encoder.
``--profile N`` profiles N more steps of the last variant (prefetching as timed) and prints the operators
that took the most device time and where a step's time goes: each phase of ``relembed.train.train_step``
with its host time and the time the device ran nothing (``--trace`` also writes a Chrome trace).
FLOPs per sample count the convolutions and linear layers of the forward pass, times 3 for training. ``embed`` rows time
``relembed.models.embed`` (eval mode) on pre-voxelized grids, in float32 and under bf16 autocast (float32
for the plain stem only: the model's layer rewrites the convolution only in 16 bit), for the plain stem
and the stem as every stem variant and option among the variants trains it (and, with ``compile``,
compiled). Prints one table (and writes it as JSON with ``--json``).
"""

from __future__ import annotations

import argparse
import bisect
import dataclasses
import json
import platform
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from relembed.checkpoint import new_run
from relembed.config import PRESETS
from relembed.data import load_scenes, make_batch
from relembed.models import conv_flops, embed
from relembed.prefetch import prefetched
from relembed.train import train_step
from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
from relsim.record import record

#: Each variant adds one change to the previous one.
VARIANTS = (
    "baseline",
    "cudnn",
    "fused",
    "prefetch",
    "stem8",
    "s2d",
    "s2d32",
    "s2d2d",
    "gather",
    "poolfirst",
    "poolkernel",
    "compile",
)
#: The variants after the stem variants that each switch on one way of computing the stem (the same values).
STEM_OPTIONS = ("gather", "poolfirst", "poolkernel")


class ChannelPaddedConv3d(torch.nn.Module):
    """``conv`` with its input channels zero-padded to a multiple of 8, and its weights to match (zeros, whose
    gradient is not kept): the same function as ``conv``, through other kernels."""

    def __init__(self, conv: torch.nn.Conv3d) -> None:
        super().__init__()
        self.conv = _plain(conv)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        extra = -x.shape[1] % 8
        layout = torch.channels_last_3d if x.is_contiguous(memory_format=torch.channels_last_3d) else torch.contiguous_format
        padded = torch.nn.functional.pad(x, (0, 0, 0, 0, 0, 0, 0, extra)).contiguous(memory_format=layout)
        weight = torch.nn.functional.pad(self.conv.weight, (0, 0, 0, 0, 0, 0, 0, extra)).contiguous(memory_format=layout)
        return torch.nn.functional.conv3d(padded, weight, self.conv.bias, self.conv.stride, self.conv.padding)


def _scenes(args: argparse.Namespace):
    if args.data is not None:
        return load_scenes([args.data])
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "pairs.mcap"
        config = RecordConfig(
            scenes=args.scenes,
            seed=0,
            worlds=args.scenes,
            scene=SceneConfig(placement="near"),
            actions=ActionConfig(),
            physics=PhysicsConfig(move_time=0.3, hold_time=0.2),
        )
        record(path, config, device=args.device, workers=1)
        return load_scenes([path])


def _sync(device: str) -> None:
    if device != "cpu":
        torch.cuda.synchronize()


#: The variants that change how the stem's first convolution is computed; each replaces the one before.
STEMS = ("stem8", "s2d", "s2d32", "s2d2d")


def _stem_for(name: str, given: Sequence[str]) -> str | None:
    """The stem variant that variant ``name``'s row trains with, ``given`` the variants asked for: its own if it
    is one; "" (the plain convolution) for the variants before the stem variants; after them, the last stem
    variant asked for, or None (the model's own layer as built) when none was."""
    if name in STEMS:
        return name
    earlier = VARIANTS[: VARIANTS.index(name)]
    if not any(v in STEMS for v in earlier):
        return ""
    asked = [v for v in given if v in STEMS and v in earlier]
    return asked[-1] if asked else None


def _set_stem(encoder: torch.nn.Module, name: str, given: Sequence[str]) -> None:
    """Compute ``encoder``'s stem as variant ``name``'s row does (``given``: the variants asked for): its first
    convolution as :func:`_stem_for` says ("": the plain nn.Conv3d, None: the model's own
    ``relembed.conv.SpaceToDepthConv3d`` as built), with its parameters, and the options of
    :data:`STEM_OPTIONS` on where they are among the variants up to ``name``, off otherwise. So the variants
    before the stem variants get the plain convolution, and each variant's table row adds one change."""
    stem = _stem_for(name, given)
    if not hasattr(encoder.trunk, "stem"):
        if stem or name in STEM_OPTIONS:
            raise SystemExit(f"the {name} variant needs a ResNet encoder")
        return
    chosen = VARIANTS[: VARIANTS.index(name) + 1]
    module, layer = encoder.trunk.stem, encoder.trunk.stem[0]
    module.pool_first, module.fused = "poolfirst" in chosen, "poolkernel" in chosen
    layer.triton = "gather" in chosen
    layer.on_cpu = True  # CPU rows measure the rewrite too
    if stem is None:
        return
    if stem in ("s2d", "s2d32", "s2d2d"):
        layer.channel_multiple = 32 if stem == "s2d32" else 1
        layer.as_2d = stem == "s2d2d"
        return
    plain = torch.nn.Conv3d(layer.in_channels, layer.out_channels, layer.kernel_size, stride=layer.stride, padding=layer.padding)
    plain.weight, plain.bias = layer.weight, layer.bias
    encoder.trunk.stem[0] = ChannelPaddedConv3d(plain) if stem == "stem8" else plain


def _plain(conv: torch.nn.Conv3d) -> torch.nn.Conv3d:
    """``conv``, after checking it is what the channel padding assumes: no dilation or groups, zero padding."""
    if conv.dilation != (1, 1, 1) or conv.groups != 1 or conv.padding_mode != "zeros" or isinstance(conv.padding, str):
        raise ValueError(f"{conv}: only undilated, ungrouped, zero-padded convolutions can be rewritten")
    return conv


def _train_variant(
    name: str, table, args: argparse.Namespace, train_config, flops: int, *, given: Sequence[str]
) -> dict[str, float]:
    cuda = args.device != "cpu"
    channels_last = cuda and not args.contiguous
    chosen = VARIANTS[: VARIANTS.index(name) + 1]
    if cuda:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(args.device)
    torch.backends.cudnn.benchmark = "cudnn" in chosen
    run = new_run(train_config, fingerprint="benchmark")
    run.encoder.to(args.device)
    run.head.to(args.device)
    if channels_last:
        run.encoder.to(memory_format=torch.channels_last_3d)
    if "fused" in chosen:
        run.optimizer = torch.optim.Adam([*run.encoder.parameters(), *run.head.parameters()], lr=train_config.lr, fused=True)
    setup = 0.0
    _set_stem(run.encoder, name, given)
    if "compile" in chosen:
        run.encoder = torch.compile(run.encoder)
    rng = np.random.default_rng(0)
    wait = compute = 0.0
    warm = 3
    chosen_rows = [
        rng.choice(len(table), size=args.batch_size, replace=len(table) < args.batch_size)
        for _ in range(args.steps + warm + args.profile)
    ]

    def batch_of(rows: np.ndarray):
        return make_batch(table, rows, train_config.voxel_grid, device=args.device, channels_last=channels_last)

    made = prefetched(batch_of, chosen_rows, device=args.device, ahead="prefetch" in chosen)

    def step_once() -> tuple[float, float]:
        """One step as relembed train runs it: (seconds waiting for the batch, seconds of the step)."""
        started = time.perf_counter()
        batch = next(made)
        _sync(args.device)
        ready = time.perf_counter()
        train_step(run, batch, device=args.device)
        _sync(args.device)
        return ready - started, time.perf_counter() - ready

    for step in range(args.steps + warm):
        waited, took = step_once()
        if step >= warm:
            wait += waited
            compute += took
        else:
            setup += took
    if args.profile and name == given[-1]:
        _profile(step_once, args.profile, args.device, trace=args.trace)
    samples = args.steps * args.batch_size
    return {
        "samples_per_second": samples / (wait + compute),
        "compute_samples_per_second": samples / compute,
        "data_wait_fraction": wait / (wait + compute),
        "tflops": samples / compute * flops / 1e12,
        "warmup_seconds": setup,
        "peak_gib": torch.cuda.max_memory_allocated(args.device) / 2**30 if cuda else None,
    }


def _profile(step_once, steps: int, device: str, *, trace: Path | None) -> None:
    """Run ``steps`` more steps (with prefetching, as timed) under torch.profiler; print the operators by
    device time and where each step's time goes (:func:`_step_breakdown`)."""
    from torch.profiler import ProfilerActivity, profile, record_function

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device != "cpu" else [])
    with profile(activities=activities, record_shapes=True) as profiler:
        for _ in range(steps):
            with record_function("relembed.step"):
                step_once()
    key = "self_cuda_time_total" if device != "cpu" else "self_cpu_time_total"
    print(f"\nprofile of {steps} training steps, by {key}:")
    print(profiler.key_averages(group_by_input_shape=True).table(sort_by=key, row_limit=16, max_name_column_width=48))
    print(_step_breakdown(profiler.events(), steps=steps))
    if trace is not None:
        profiler.export_chrome_trace(str(trace))


def _merged(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Sorted, disjoint intervals covering the same time as ``intervals``."""
    merged: list[tuple[float, float]] = []
    for start, end in sorted(intervals):
        if merged and start <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(merged[-1][1], end))
        else:
            merged.append((start, end))
    return merged


def _overlap(intervals: list[tuple[float, float]], disjoint: list[tuple[float, float]]) -> float:
    """Total time [same unit] that ``intervals`` share with the sorted, disjoint ``disjoint``."""
    starts = [start for start, _ in disjoint]
    total = 0.0
    for start, end in intervals:
        index = max(bisect.bisect_right(starts, start) - 1, 0)
        while index < len(disjoint) and disjoint[index][0] < end:
            total += max(0.0, min(end, disjoint[index][1]) - max(start, disjoint[index][0]))
            index += 1
    return total


#: The ranges relembed.train.train_step names, in the order it runs them.
PHASES = ("relembed.forward", "relembed.losses", "relembed.backward", "relembed.optimizer")


def _step_breakdown(events, *, steps: int) -> str:
    """A table of where a profiled step's time goes: for each phase of train_step (and the rest of the step:
    waiting for the batch, the syncs, the statistics), its host time and the time in it during which the
    device ran nothing (no kernel, copy or set on any stream), per step [ms]."""
    from torch.autograd import DeviceType

    device_busy = _merged(
        [(e.time_range.start, e.time_range.end) for e in events if e.device_type != DeviceType.CPU and not e.is_user_annotation]
    )
    host = {
        name: [(e.time_range.start, e.time_range.end) for e in events if e.device_type == DeviceType.CPU and e.name == name]
        for name in ("relembed.step", *PHASES)
    }
    step_time = sum(end - start for start, end in host["relembed.step"])
    busy = _overlap(host["relembed.step"], device_busy)
    rows = ["| phase | host ms / step | device idle ms / step |", "|---|---|---|"]
    covered = idle_in_phases = 0.0
    for name in PHASES:
        spent = sum(end - start for start, end in host[name])
        # The idle time is the phase's time minus the busy time inside it.
        idle = spent - _overlap(host[name], device_busy)
        covered += spent
        idle_in_phases += idle
        rows.append(f"| {name.removeprefix('relembed.')} | {spent / steps / 1e3:.1f} | {idle / steps / 1e3:.1f} |")
    rest = step_time - covered
    rest_idle = step_time - busy - idle_in_phases
    rows.append(f"| rest of the step (batch, syncs) | {rest / steps / 1e3:.1f} | {rest_idle / steps / 1e3:.1f} |")
    rows.append(f"| **the step** | {step_time / steps / 1e3:.1f} | {(step_time - busy) / steps / 1e3:.1f} |")
    return "\nwhere a profiled step's time goes (device idle: no kernel, copy or set running on any stream):\n" + "\n".join(rows)


def _embed_rates(table, args: argparse.Namespace, train_config, *, name: str, given: Sequence[str]) -> dict[str, float]:
    """Embedding rates of the encoder as variant ``name``'s row trains it: in float32 (for the plain stem only)
    and under bf16 autocast on CUDA."""
    cuda = args.device != "cpu"
    run = new_run(train_config, fingerprint="benchmark")
    run.encoder.to(args.device)
    if cuda:
        run.encoder.to(memory_format=torch.channels_last_3d)
    _set_stem(run.encoder, name, given)
    stem = _stem_for(name, given)
    label_stem = name if name in STEMS or name in STEM_OPTIONS else "the model's stem" if stem is None else stem
    if name == "compile":
        run.encoder = torch.compile(run.encoder)
        label_stem += ", compiled"
    rows = np.arange(min(len(table), args.embed_batch))
    grids = make_batch(table, rows, train_config.voxel_grid, device=args.device, channels_last=cuda).grids
    rates = {}
    modes = [] if label_stem and cuda else [("float32", torch.autocast("cpu", enabled=False))]  # 16 bit where rewritten
    if cuda:
        modes.append(("bf16", torch.autocast("cuda", dtype=torch.bfloat16)))
    for label, context in modes:
        with context:
            embed(run.encoder, grids, batch_size=args.embed_batch)  # warm-up
            _sync(args.device)
            started = time.perf_counter()
            for _ in range(args.embed_repeats):
                embed(run.encoder, grids, batch_size=args.embed_batch)
            _sync(args.device)
        key = label + (f", {label_stem}" if label_stem else "")
        rates[key] = args.embed_repeats * len(rows) / (time.perf_counter() - started)
        print(f"embed ({key}): {rates[key]:,.0f} pairs/s", flush=True)  # now, in case a time limit ends the run
    return rates


def _gib(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} GiB"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--model", default="resnet18")
    parser.add_argument("--grid", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--scenes", type=int, default=512, help="scenes of the recorded dataset (without --data)")
    parser.add_argument("--data", type=Path, help="a relsim dataset to take the scenes from instead of recording")
    parser.add_argument("--variants", default="baseline,cudnn", help=f"comma-separated, of {', '.join(VARIANTS)}")
    parser.add_argument("--embed-batch", type=int, default=256, help="pairs per embed call (0: no embed rows)")
    parser.add_argument("--embed-repeats", type=int, default=5)
    parser.add_argument("--peak-tflops", type=float, default=989.0, help="the card's dense bf16 rate (H100/H200 SXM: 989)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--contiguous", action="store_true", help="on CUDA: NCDHW tensors instead of channels-last")
    parser.add_argument("--profile", type=int, default=0, help="profile this many more steps of the last variant")
    parser.add_argument("--trace", type=Path, help="with --profile: also write the profile here as a Chrome trace (JSON)")
    args = parser.parse_args()
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if args.trace is not None and not args.profile:
        parser.error("--trace writes the profile's trace: give --profile N too")
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")

    table = _scenes(args)
    train_config = dataclasses.replace(PRESETS["paper"], model=args.model, grid=args.grid, batch_size=args.batch_size)
    flops = 3 * conv_flops(new_run(train_config, fingerprint="").encoder, min(args.grid, 100))
    cuda = args.device != "cpu"
    device_name = torch.cuda.get_device_name(0) if cuda else f"{platform.machine()} cpu ({torch.get_num_threads()} threads)"
    results: dict[str, dict[str, float]] = {}
    for name in variants:
        results[name] = _train_variant(name, table, args, train_config, flops, given=variants)
        print(f"{name}: {json.dumps({k: v if v is None else round(v, 3) for k, v in results[name].items()})}", flush=True)
    embedded = ["baseline"] + [v for v in variants if v in (*STEMS, *STEM_OPTIONS, "compile")]
    embed_rates: dict[str, float] = {}
    for name in embedded if args.embed_batch > 0 else []:
        embed_rates |= _embed_rates(table, args, train_config, name=name, given=variants)

    precision = (" / bf16, NCDHW" if args.contiguous else " / bf16, channels-last") if cuda else " / fp32"
    print(f"\nrelembed training benchmark on {device_name}, torch {torch.__version__}")
    print(f"{args.model} / {args.grid}^3 / batch {args.batch_size}{precision}; {flops / 1e9:.1f} GFLOP per training sample")
    print(
        "| variant (each adds one) | samples/s | compute only | data wait | TFLOP/s (compute) | 100k-scene epoch | warm-up "
        "| peak memory |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        share = f" ({100 * r['tflops'] / args.peak_tflops:.1f} % of {args.peak_tflops:.0f})" if cuda else ""
        print(
            f"| {name} | {r['samples_per_second']:,.1f} | {r['compute_samples_per_second']:,.1f} | "
            f"{100 * r['data_wait_fraction']:.1f} % | {r['tflops']:.1f}{share} | "
            f"{100_000 / r['samples_per_second'] / 60:.1f} min | {r['warmup_seconds']:.1f} s | {_gib(r['peak_gib'])} |"
        )
    for label, rate in embed_rates.items():
        print(f"embed ({label}, batch {args.embed_batch}, grids ready on the device): {rate:,.0f} pairs/s")
    if args.json is not None:
        args.json.write_text(json.dumps({"device": device_name, "train": results, "embed": embed_rates}, indent=1))


if __name__ == "__main__":
    main()
