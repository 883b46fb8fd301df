"""``relvox`` command line: ``relvox demo`` voxelizes a sampled table-top scene through the noisy sensor."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from relvox.argtypes import device, folders_removed_if_refused, output_file
from relvox.codec import pack_voxels
from relvox.features import DISCRETE_REGIONS, discrete_relation, region_name
from relvox.options import add_options, option, parse_config
from relvox.tabletop import sample_tabletop
from relvox.voxelize import pair_grid, voxelize


@dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """One ``relvox demo``: a scene of ``objects`` objects (seed ``seed``) seen by ``cameras`` depth cameras
    at noise level ``noise`` on warp ``device``; the masks saved to ``out`` (.npz) if given."""

    objects: int = option(6, help="objects on the table", minimum=1)
    seed: int = option(0, help="seed of the scene and the noise", minimum=0)
    noise: float = option(1.0, help="noise level: 0 perfect, 1 default", minimum=0)
    cameras: int = option(5, help="depth cameras around the table", minimum=1)
    device: str = option("cpu", help="warp device of the ray casting: cpu or cuda:N", parse=device)
    out: Path | None = option(None, help="write the ground-truth and sensed masks to this .npz file (folders made)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="relvox", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser(
        "demo", help="sample a table-top scene, sense it with 5 noisy depth cameras, compare with ground truth"
    )
    add_options(demo, DemoConfig, config_file=False)
    return parser


def run_demo(config: DemoConfig) -> int:
    from relvox.sensor import DepthNoise, Sensor, SensorConfig, default_rig, workspace_grid

    rng = np.random.default_rng(config.seed)
    objects = sample_tabletop(rng, config.objects)
    grid = workspace_grid()
    print(f"scene: {len(objects)} objects on the table, seed {config.seed}; grid {grid.shape} at {grid.voxel_size} m")
    start = time.perf_counter()
    truth = np.stack([voxelize(obj, grid, name=obj.name or "object") for obj in objects])
    truth_seconds = time.perf_counter() - start
    sensor = SensorConfig(
        cameras=tuple(default_rig(config.cameras)),
        noise=DepthNoise.at_level(config.noise),
        seed=config.seed,
        device=config.device,
    )
    observation = Sensor(sensor).observe(objects, grid)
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
    if config.out is not None:
        np.savez_compressed(config.out, truth=truth, sensed=sensed, origin=grid.lower, voxel_size=grid.voxel_size)
        print(f"wrote {config.out}")
    return 0


def _region(anchor_mask: np.ndarray, referrant_mask: np.ndarray) -> str:
    one_hot = discrete_relation(anchor_mask, referrant_mask)
    return region_name(DISCRETE_REGIONS[int(np.argmax(one_hot))]) if one_hot.any() else "inside"


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "demo":
            config = parse_config(DemoConfig, args)
            with folders_removed_if_refused():
                if config.out is not None:
                    output_file(config.out, flag="--out")
                return run_demo(config)
    except ValueError as error:
        print(f"relvox: error: {error}", file=sys.stderr)
        return 2
    return 1  # pragma: no cover - argparse rejects unknown commands


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
