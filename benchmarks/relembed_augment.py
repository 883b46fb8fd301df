"""relembed benchmark: how close exact pair grids come to sensed ones, with and without ``--augment sensor``.

    python benchmarks/relembed_augment.py TASK.mcap [--grid 100] [--extent 0.5] [--draws 4] [--seed 0]

For every ordered pair of visible objects of a task file's scenes (``relprecond make-task``), the pair grid of
the exact objects and that of the sensed masks, on the paper's layout. Prints the sensor's error rates (what
relembed.augment's defaults are chosen from), then per channel the IoU with the sensed grid and the grids'
statistics for the exact grids, the augmented exact grids (``--draws`` draws each) and the sensed grids.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from relembed.augment import AugmentConfig, _dilated, _moved, augment_grids
from relprecond.cli import read_task_scenes
from relprecond.inputs import visible_objects
from relvox import Grid, pair_grid, pair_grids_from_masks

CHANNELS = ("anchor", "referrant")


def pair_grids(scene, layout: Grid) -> tuple[torch.Tensor, torch.Tensor]:
    """((P, 3, L, W, H) exact, (P, 3, L, W, H) sensed) bool pair grids of the scene's visible ordered pairs."""
    visible = visible_objects(scene)
    pairs = [(a, b) for a in range(len(visible)) for b in range(len(visible)) if a != b]
    sensed, _ = pair_grids_from_masks(scene.masks[visible], scene.grid, grid=layout)
    exact = []
    for a, b in pairs:
        anchor, referrant = scene.objects[visible[a]], scene.objects[visible[b]]
        try:
            exact.append(pair_grid(anchor, referrant, grid=layout))
        except ValueError:  # an anchor thinner than a voxel, supersampled as relprecond.inputs does
            exact.append(pair_grid(anchor, referrant, grid=layout, samples=4, fill_threshold=1 / 64))
    return torch.as_tensor(np.stack(exact)), torch.as_tensor(sensed)


def iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(P, 2) IoU of the anchor and referrant channels."""
    a, b = a[:, 1:].flatten(2), b[:, 1:].flatten(2)
    return (a & b).sum(-1) / (a | b).sum(-1).clamp(min=1)


def statistics(grids: torch.Tensor) -> dict[str, torch.Tensor]:
    """(P, 2) per channel: occupied voxels, the share of them on the surface, voxels within one voxel of the other object."""
    objects = grids[:, 1:]
    surface = objects & _dilated(~objects, cube=False)
    near = objects & _dilated(objects.flip(1))
    return {
        "voxels": objects.flatten(2).sum(-1).float(),
        "surface share": surface.flatten(2).sum(-1) / objects.flatten(2).sum(-1).clamp(min=1),
        "near the other": near.flatten(2).sum(-1).float(),
    }


def sensor_rates(exact: torch.Tensor, sensed: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per pair and channel: the sensor's hole, bleeding and offset behaviour against the exact grids, each
    exact channel first moved by the one-voxel axis step (or none) that fits its sensed channel best."""
    seen = sensed[:, 1:]
    flat, seen_flat = exact[:, 1:].flatten(0, 1), seen.flatten(0, 1)
    candidates = torch.stack([flat, *(_moved(flat, axis=axis, sign=sign) for axis in range(3) for sign in (-1, 1))])
    fits = (candidates & seen_flat).flatten(2).sum(-1) / (candidates | seen_flat).flatten(2).sum(-1).clamp(min=1)
    best = fits.argmax(0)
    objects = candidates[best, torch.arange(len(flat))].view(seen.shape)
    surface = objects & _dilated(~objects, cube=False)
    inside = objects & ~surface
    near = objects & _dilated(objects.flip(1))
    best = best.view(-1, 2)

    def share(part: torch.Tensor, whole: torch.Tensor) -> torch.Tensor:
        counts = whole.flatten(2).sum(-1)
        return torch.where(counts > 0, part.flatten(2).sum(-1) / counts.clamp(min=1), torch.nan)

    return {
        "surface voxels lost": share(surface & ~seen, surface),
        "inner voxels lost": share(inside & ~seen, inside),
        "sensed voxels not in the object (grown)": share(seen & ~objects, seen),
        "voxels near the other in its sensed mask": share(near & seen.flip(1), near),
        "voxels near the other lost from its own": share(near & ~seen, near),
        "a one-voxel shift fits better": (best > 0).float(),
        "the two channels' best shifts differ": (best[:, :1] != best[:, 1:]).float().expand(-1, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task", type=Path, help="a relprecond task file")
    parser.add_argument("--grid", type=int, default=100, help="voxels per axis of the pair grid (default 100)")
    parser.add_argument("--extent", type=float, default=0.5, help="half width of the pair grid [m] (default 0.5)")
    parser.add_argument("--draws", type=int, default=4, help="augmented draws of every pair (default 4)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    layout = Grid.centered(args.grid, 2 * args.extent / args.grid)
    _, scenes = read_task_scenes(args.task)
    settings = {"exact": None, "augmented": AugmentConfig(), "sensed": None}
    rates: dict[str, list[torch.Tensor]] = {}
    ious: dict[str, list[torch.Tensor]] = {name: [] for name in settings if name != "sensed"}
    stats: dict[str, dict[str, list[torch.Tensor]]] = {name: {} for name in settings}
    generator = torch.Generator().manual_seed(args.seed)
    pairs = 0
    for scene in scenes:
        exact, sensed = pair_grids(scene, layout)
        if not len(exact):
            continue
        pairs += len(exact)
        for name, value in sensor_rates(exact, sensed).items():
            rates.setdefault(name, []).append(value)
        for name, config in settings.items():
            draws = [sensed] if name == "sensed" else [exact] if config is None else []
            if config is not None:
                draws = [augment_grids(exact, config=config, generator=generator).bool() for _ in range(args.draws)]
            for grids in draws:
                if name != "sensed":
                    ious[name].append(iou(grids, sensed))
                for key, value in statistics(grids).items():
                    stats[name].setdefault(key, []).append(value)
    print(
        f"{args.task}: {len(scenes)} scenes, {pairs} ordered pairs, pair grid {args.grid}^3 at {2 * args.extent / args.grid:g} m"
    )
    print("\nthe sensor against the exact grids (median over pairs; mean in brackets)")
    print(f"{'':<44}" + "".join(f"{c:>22}" for c in CHANNELS))
    for name, values in rates.items():
        both = torch.cat(values)
        cells = [f"{np.nanmedian(both[:, c].numpy()):.3f} ({np.nanmean(both[:, c].numpy()):.3f})" for c in range(2)]
        print(f"{name:<44}" + "".join(f"{cell:>22}" for cell in cells))
    print("\nIoU with the sensed grid (median; mean in brackets)")
    for name, values in ious.items():
        both = torch.cat(values)
        cells = [f"{both[:, c].median():.3f} ({both[:, c].mean():.3f})" for c in range(2)]
        print(f"{name:<44}" + "".join(f"{cell:>22}" for cell in cells))
    print("\nthe grids' statistics (mean over pairs)")
    for key in stats["exact"]:
        for name in settings:
            both = torch.cat(stats[name][key])
            print(f"{key + ', ' + name:<44}" + "".join(f"{both[:, c].mean():>22.3f}" for c in range(2)))


if __name__ == "__main__":
    main()
