"""How long a saved precondition model takes to answer for one 7-object scene (42 ordered pairs, the
encoder included), and whether ``predict`` gives exactly what ``eval`` computed.

For each encoder preset (untrained weights of its architecture: the time does not depend on them) a
sparse GNN is fitted on a small unstacking task, saved and loaded; then ``Precondition.predict`` is
timed on a hand-built scene of 7 blocks (median and 90th percentile over ``--repeats`` after a warm-up),
beside its parts: the 42 pair grids from the masks, and embedding them. Writes one Markdown table and,
beside it (the same stem, ``.json``), the same numbers.

    python benchmarks/relprecond_predict.py --device cpu --encoders cpu-small paper \\
        --out benchmarks/results/relprecond_predict-cpu.md
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from relembed.checkpoint import new_run, save_checkpoint
from relembed.config import PRESETS
from relprecond.config import EvalConfig
from relprecond.evaluate import evaluate_plugin
from relprecond.inputs import Encoder, SensedScene, compute_relations, embed_pairs
from relprecond.precondition import Precondition, train_precondition
from relprecond.predict import predict_task_file
from relprecond.splits import Split
from relvox import Cuboid, Pose, SceneObject, pair_grids_from_masks, voxelize
from relvox.mask_batch import mask_pair_grids
from relvox.sensor import workspace_grid

SPLIT = Split("3-3", "unstack", ((3, "standard"),), ((3, "standard"),), "the benchmark's small task")
#: The issue's targets [ms] by (encoder preset, device kind).
TARGETS = {("paper", "cuda"): 30.0, ("paper", "cpu"): 1000.0, ("cpu-small", "cpu"): 150.0}


def small_task(folder: Path) -> Path:
    """12 scenes of 3 blocks (8 training, 4 test) from ``make-task --scenes-from`` (needs warp)."""
    from relprecond.make import TaskDatasetConfig, make_task
    from relprecond.tasks import GenerationConfig, Pool
    from relprecond.tasks.showcase import relations_decide_specs, write_specs

    specs = write_specs(folder / "specs.jsonl", relations_decide_specs(12, train=8))
    config = TaskDatasetConfig("unstack", (Pool(3, "standard", "test", 1),), GenerationConfig(), batch_size=12)
    make_task(folder / "task.mcap", config, workers=1, specs=specs)
    return folder / "task.mcap"


def seven_blocks() -> tuple[np.ndarray, list[str], object]:
    """A tower of three, a bridge over two pillars, a block alone; the tower's base is to be removed."""
    grid = workspace_grid()
    h = 0.04
    objects = [
        SceneObject(Cuboid((0.08, 0.05, h)), Pose.from_xyz_yaw((-0.15, 0.0, h / 2)), "remove"),
        SceneObject(Cuboid((0.07, 0.05, h)), Pose.from_xyz_yaw((-0.15, 0.0, 1.5 * h)), "block"),
        SceneObject(Cuboid((0.06, 0.05, h)), Pose.from_xyz_yaw((-0.14, 0.0, 2.5 * h)), "block"),
        SceneObject(Cuboid((0.04, 0.05, h)), Pose.from_xyz_yaw((0.0, 0.0, h / 2)), "block"),
        SceneObject(Cuboid((0.04, 0.05, h)), Pose.from_xyz_yaw((0.1, 0.0, h / 2)), "block"),
        SceneObject(Cuboid((0.16, 0.05, h)), Pose.from_xyz_yaw((0.05, 0.0, 1.5 * h)), "block"),
        SceneObject(Cuboid((0.05, 0.05, h)), Pose.from_xyz_yaw((0.05, 0.15, h / 2)), "block"),
    ]
    return np.stack([voxelize(o, grid) for o in objects]), [o.label for o in objects], grid


def timed(function, repeats: int, device: str) -> np.ndarray:
    function()  # warm-up: kernels, caches
    times = []
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        function()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return np.array(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--encoders", nargs="+", default=["cpu-small", "paper"], choices=sorted(PRESETS))
    parser.add_argument("--task", type=Path, help="the small unstacking task (default: made here, which needs warp)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument(
        "--throughput-scenes",
        type=int,
        default=0,
        help="also time the relations of this many copies of the scene, as a task file's cache computes them (pairs/s)",
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    kind = "cuda" if args.device.startswith("cuda") else "cpu"
    card = torch.cuda.get_device_name(args.device) if kind == "cuda" else f"{torch.get_num_threads()} CPU threads"
    masks, labels, grid = seven_blocks()
    rows, rates = [], []
    record = {
        "card": card,
        "device": args.device,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "repeats": args.repeats,
        "unit": "ms",
        "encoders": [],
        "relation_caches": [],
    }
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        task = args.task if args.task is not None else small_task(work)
        for preset in args.encoders:
            config = PRESETS[preset]
            checkpoint = work / f"{preset}.pt"
            save_checkpoint(new_run(config, fingerprint="benchmark"), checkpoint)
            cell = EvalConfig("gnn_sparse", task, SPLIT, checkpoint, seeds=(0,), folds=2, scale="demo", device=args.device)
            model_path = work / f"{preset}.relp"
            train_precondition(cell).save(model_path)
            model = Precondition.load(model_path, encoder=checkpoint, device=args.device)
            encoder: Encoder = model.encoder
            layout = encoder.run.config

            options = {"grid": layout.voxel_grid, "samples": layout.voxel_samples, "fill_threshold": layout.voxel_fill}
            reference = pair_grids_from_masks(masks, grid, **options)[0]
            if kind == "cuda":  # what predict does on a GPU: the pair grids on the device

                def pair_grids(options=options) -> torch.Tensor:
                    return mask_pair_grids(masks, grid, device=args.device, **options)[0]

                same = bool(np.array_equal(pair_grids().cpu().numpy(), reference))
            else:

                def pair_grids(options=options) -> np.ndarray:
                    return pair_grids_from_masks(masks, grid, **options)[0]

                same = True
            grids = torch.as_tensor(reference, device=args.device)
            total = timed(lambda model=model: model.predict(masks, labels, grid), args.repeats, args.device)
            voxels = timed(pair_grids, args.repeats, args.device)
            embedding = timed(
                lambda encoder=encoder, grids=grids: embed_pairs(encoder, grids, device=args.device),
                args.repeats,
                args.device,
            )
            # predict of the saved model against eval's probabilities on the same scenes and seed
            evaluated = evaluate_plugin(cell)
            predicted = predict_task_file(model_path, task, encoder=checkpoint, seed=0, device=args.device)
            ours = {p["scene"]: p["probability"] for p in predicted["predictions"]}
            difference = max(abs(ours[p["scene"]] - p["probability"]) for p in evaluated["predictions"])
            target = TARGETS.get((preset, kind))
            goal = "-" if target is None else f"<= {target:.0f}"
            cells = [f"{preset} ({layout.model}, {layout.grid}^3)", str(len(grids)), f"{np.median(voxels):.1f}"]
            cells += [f"{np.median(embedding):.1f}", f"{np.median(total):.1f}", f"{np.percentile(total, 90):.1f}", goal]
            rows.append("| " + " | ".join([*cells, f"{difference:.1e}", "yes" if same else "NO"]) + " |")
            record["encoders"].append(
                {
                    "encoder": preset,
                    "model": layout.model,
                    "grid": layout.grid,
                    "pairs": len(grids),
                    "pair_grids_median": float(np.median(voxels)),
                    "embedding_median": float(np.median(embedding)),
                    "predict_median": float(np.median(total)),
                    "predict_p90": float(np.percentile(total, 90)),
                    "target": target,
                    "predict_minus_eval": difference,
                    "grids_equal_cpu": same,
                }
            )
            print(rows[-1], flush=True)
            if args.throughput_scenes:
                copies = [SensedScene(k, masks, tuple(labels), grid) for k in range(args.throughput_scenes)]
                compute_relations(copies[:2], encoder, device=args.device)  # warm-up
                if kind == "cuda":
                    torch.cuda.synchronize()
                start = time.perf_counter()
                compute_relations(copies, encoder, device=args.device)
                seconds = time.perf_counter() - start
                pairs = 42 * len(copies)
                rates.append(f"| {preset} | {pairs} | {seconds:.2f} | {pairs / seconds:,.0f} |")
                record["relation_caches"].append(
                    {"encoder": preset, "pairs": pairs, "seconds": seconds, "pairs_per_second": pairs / seconds}
                )
                print(rates[-1], flush=True)
    header = [
        f"# Predicting one 7-object scene with a saved sparse GNN, {card} ({args.device}, torch {torch.__version__}, "
        f"{platform.python_version()})",
        "",
        f"Times in ms, {args.repeats} repeats after a warm-up; the encoders' weights are untrained (the time does not",
        "depend on them).",
        "predict - eval: the largest difference between `predict` of the saved model and `eval`'s probabilities on the same",
        "scenes and seed. grids = CPU's: the pair grids made on the device equal the CPU reference's bit for bit.",
        "",
        "| encoder | pairs | pair grids (median) | embedding (median) | predict (median) | predict (p90) | target "
        "| predict - eval | grids = CPU's |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    if rates:
        rows += [
            "",
            "Relation caches: `relprecond.inputs.compute_relations` of copies of the scene (pair grids and embeddings in",
            "batches of 64, as `eval` caches a task file's relations).",
            "",
            "| encoder | pairs | seconds | pairs/s |",
            "|---|---|---|---|",
            *rates,
        ]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(header + rows) + "\n")
    args.out.with_suffix(".json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {args.out} and {args.out.with_suffix('.json').name}")


if __name__ == "__main__":
    main()
