"""``relvox`` command line: ``relvox demo`` voxelizes a sampled table-top scene through the noisy sensor."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from relvox.argtypes import bounded, device, output_file
from relvox.codec import pack_voxels
from relvox.features import DISCRETE_REGIONS, discrete_relation, region_name
from relvox.tabletop import sample_tabletop
from relvox.voxelize import pair_grid, voxelize

_non_negative_float = bounded(float, minimum=0)
_positive_int = bounded(int, minimum=1)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="relvox", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser(
        "demo", help="sample a table-top scene, sense it with 5 noisy depth cameras, compare with ground truth"
    )
    demo.add_argument("--objects", type=_positive_int, default=6, help="objects on the table (default 6)")
    demo.add_argument("--seed", type=int, default=0, help="seed of the scene and the noise (default 0)")
    demo.add_argument("--noise", type=_non_negative_float, default=1.0, help="noise level: 0 perfect, 1 default (default 1)")
    demo.add_argument("--cameras", type=_positive_int, default=5, help="depth cameras around the table (default 5)")
    demo.add_argument("--device", type=device, default="cpu", help="warp device of the ray casting: cpu or cuda:N (default cpu)")
    demo.add_argument("--out", type=Path, help="write the ground-truth and sensed masks to this .npz file (folders made)")
    return parser


def run_demo(args: argparse.Namespace) -> int:
    from relvox.sensor import DepthNoise, Sensor, SensorConfig, default_rig, workspace_grid

    rng = np.random.default_rng(args.seed)
    objects = sample_tabletop(rng, args.objects)
    grid = workspace_grid()
    print(f"scene: {len(objects)} objects on the table, seed {args.seed}; grid {grid.shape} at {grid.voxel_size} m")
    start = time.perf_counter()
    truth = np.stack([voxelize(obj, grid, name=obj.name or "object") for obj in objects])
    truth_seconds = time.perf_counter() - start
    config = SensorConfig(
        cameras=tuple(default_rig(args.cameras)), noise=DepthNoise.at_level(args.noise), seed=args.seed, device=args.device
    )
    observation = Sensor(config).observe(objects, grid)
    sensed = observation.masks
    print(f"\n{'object':<12}{'size [m]':<22}{'position [m]':<24}{'true vox':>9}{'sensed':>8}{'IoU':>7}{'in others':>10}")
    for i, obj in enumerate(objects):
        size = np.diff(obj.shape.local_bounds(), axis=0)[0]
        others = np.delete(truth, i, axis=0).any(axis=0)
        iou = (sensed[i] & truth[i]).sum() / max((sensed[i] | truth[i]).sum(), 1)
        print(
            f"{obj.name:<12}{np.array2string(size, precision=3):<22}{np.array2string(obj.pose.position, precision=3):<24}"
            f"{int(truth[i].sum()):>9}{int(sensed[i].sum()):>8}{iou:>7.3f}{int((sensed[i] & others).sum()):>10}"
        )
    differing, pairs = [], 0
    for i in range(len(objects)):
        for j in range(len(objects)):
            if i != j:
                pairs += 1
                true_region = _region(truth[i], truth[j])
                sensed_region = _region(sensed[i], sensed[j]) if sensed[i].any() and sensed[j].any() else "missing"
                if sensed_region != true_region:
                    differing.append(f"{objects[i].name} -> {objects[j].name}: {true_region} (true) vs {sensed_region} (sensed)")
    print(f"\nDiscreteRel from the sensed masks agrees with ground truth on {pairs - len(differing)} of {pairs} ordered pairs")
    for line in differing:
        print(f"  {line}")
    blob = pack_voxels(pair_grid(objects[0], objects[1]))
    seconds = observation.seconds
    print(
        f"\ntimes: ground truth {truth_seconds * 1e3:.1f} ms for {len(objects)} objects; "
        f"sensor render {seconds['render']:.2f} s, "
        f"noise {seconds['noise']:.2f} s, fuse {seconds['fuse']:.2f} s"
    )
    print(f"one 3x100^3 pair grid packs to {len(blob)} bytes (dense bool: {3 * 100**3} bytes)")
    if args.out is not None:
        np.savez_compressed(args.out, truth=truth, sensed=sensed, origin=grid.lower, voxel_size=grid.voxel_size)
        print(f"wrote {args.out}")
    return 0


def _region(anchor_mask: np.ndarray, referrant_mask: np.ndarray) -> str:
    one_hot = discrete_relation(anchor_mask, referrant_mask)
    return region_name(DISCRETE_REGIONS[int(np.argmax(one_hot))]) if one_hot.any() else "inside"


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "demo":
            if args.out is not None:
                output_file(args.out, flag="--out")
            return run_demo(args)
    except ValueError as error:
        print(f"relvox: error: {error}", file=sys.stderr)
        return 2
    return 1  # pragma: no cover - argparse rejects unknown commands


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
