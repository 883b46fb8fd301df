"""Training the relation encoder: the epoch loop, the optimiser step and the effect-head fit.

A run lives in a folder: ``config.json`` (for ``relembed train --config``), ``checkpoint.pt``
(:mod:`relembed.checkpoint`) and ``log.jsonl`` (one line per epoch, and a last one for a head fit,
``--head-epochs``), both rewritten after every epoch. A non-finite
loss stops training before the step, keeping the last good checkpoint. ``resume=True`` continues the
same run exactly: the batch order of epoch e is drawn from (seed, e). Under ``torchrun`` the run is
trained data-parallel (:mod:`relembed.ddp`); rank 0 evaluates and writes the checkpoint and log.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.profiler import record_function

from relembed.checkpoint import Run, new_run, resume_run, save_checkpoint
from relembed.config import TrainConfig, encoder_autocast, uses_channels_last
from relembed.data import Batch, SceneTable, batch_targets, data_fingerprint, load_scenes, make_batch, split_rows
from relembed.ddp import DataParallel, wrap
from relembed.inference import embed_table
from relembed.losses import loss_terms, weighted_total
from relembed.prefetch import prefetched
from relembed.validation import evaluate
from relsim.distributed import Launch, rank_device, torchrun_launch
from relsim.files import check_writable_folder, replace_when_complete
from relvox import Grid
from relvox.options import write_config


def train(
    data: Sequence[Path],
    out: Path,
    config: TrainConfig,
    *,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    on_epoch: Callable[[dict[str, float]], None] | None = None,
    launch: Launch | None = None,
    decode_workers: int = 1,
    compiled: bool = False,
) -> Run:
    """Train on the datasets ``data`` (files, shard manifests or folders); the run folder ``out`` holds
    the checkpoint and the log. ``decode_workers``: processes decoding the scenes (:func:`load_scenes`).
    ``compiled``: run the encoder through torch.compile (``nn.Module.compile``: in place, so the checkpoint
    keeps its keys; not part of the run's config, so a run may be resumed with or without it).

    ``launch``: this process's place in a torchrun job (default: from the environment); with several
    ranks the run is trained data-parallel, ``device="cuda"`` meaning each rank's own GPU, and only rank 0
    evaluates, writes and calls ``on_epoch``.
    """
    launch = launch if launch is not None else torchrun_launch()
    device = rank_device(device, launch)
    main_rank = launch is None or launch.is_main
    progress = progress and main_rank
    out = Path(out)
    check_writable_folder(out, flag="--out")  # before any data is read
    checkpoint = out / "checkpoint.pt"
    fingerprint = data_fingerprint(data)
    if resume:
        fingerprints = (fingerprint, data_fingerprint(data, legacy=True))
        run = resume_run(checkpoint, config, fingerprints=fingerprints, device=device)
    else:
        if checkpoint.exists():
            raise ValueError(f"{checkpoint} exists; pass --resume to continue that run or choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        run = new_run(config, fingerprint=fingerprint)
    if main_rank:
        write_config(config, out / "config.json")
    fitted = run.history[-1].get("head_epochs") if run.history else None
    fit_needed = bool(config.head_epochs) and (run.epoch < config.epochs or fitted != config.head_epochs)
    if run.joint_head is not None and (run.epoch < config.epochs or fit_needed):
        # More joint epochs, or another fit: both start from the jointly trained head (whose moments the
        # optimiser holds), as if the earlier fit had not been made.
        run.head.load_state_dict(run.joint_head)
        run.joint_head = None
    run.encoder.to(device)
    run.head.to(device)
    if uses_channels_last(config, device):
        run.encoder.to(memory_format=torch.channels_last_3d)  # type: ignore[call-overload]  # torch's stubs lack memory_format
    if compiled:
        run.encoder.compile()
    table = load_scenes(data, progress=progress, workers=decode_workers)
    train_rows, validation_rows = split_rows(len(table), validation_fraction=config.validation_fraction, seed=config.seed)
    if len(train_rows) < 2:
        raise ValueError(f"need at least 2 training scenes, got {len(train_rows)}")
    parallel = wrap(run.encoder, run.head, launch, device=device) if launch is not None else None
    grid = config.voxel_grid
    while run.epoch < config.epochs:
        metrics = _train_epoch(run, table, train_rows, grid, device, progress, parallel)
        run.epoch += 1
        if main_rank:
            _record_step(run, metrics, table, validation_rows, out, device=device, on_epoch=on_epoch)
        if parallel is not None:
            parallel.barrier()
    # The head fit is one step of the run after its last epoch (the history's last line says it was made,
    # and for how many epochs: another --head-epochs on --resume fits again, from the joint head).
    if main_rank and fit_needed:
        joint = {k: v.detach().clone() for k, v in run.head.state_dict().items()}
        metrics = fit_head(run, table, train_rows, device=device, progress=progress)
        run.joint_head = joint
        _record_step(run, metrics, table, validation_rows, out, device=device, on_epoch=on_epoch)
    return run


def _record_step(
    run: Run,
    metrics: dict[str, float],
    table: SceneTable,
    validation_rows: np.ndarray,
    out: Path,
    *,
    device: str,
    on_epoch: Callable[[dict[str, float]], None] | None,
) -> None:
    """After an epoch or the head fit: the validation metrics, a history line, the checkpoint and the log."""
    if len(validation_rows) >= 2:
        metrics.update({f"val_{k}": v for k, v in evaluate(run, table, validation_rows, device=device).items()})
    metrics["epoch"] = run.epoch
    run.history.append(metrics)
    save_checkpoint(run, out / "checkpoint.pt")
    with replace_when_complete(out / "log.jsonl") as log:  # the whole history: it matches the checkpoint
        log.write("".join(json.dumps(line) + "\n" for line in run.history).encode())
    if on_epoch is not None:
        on_epoch(metrics)


def fit_head(run: Run, table: SceneTable, rows: np.ndarray, *, device: str, progress: bool = False) -> dict[str, float]:
    """Fit the effect head alone, ``run.config.head_epochs`` epochs, on the frozen embeddings of the scenes
    ``rows`` (voxelized as in training, embedded once in eval mode), with the run's prediction-loss weights
    and L2 on every target (no triplet loss: the encoder does not change); a fresh Adam at the run's
    learning rate, batches of ``batch_size`` scenes in an order drawn from (seed, epoch). Returns the last
    epoch's mean of every term (``head_<term>``), ``head_epochs`` and ``head_seconds``.

    Why: the paper trains the head jointly, as a way to shape the embedding, and with an L1 orientation
    loss, whose best answer is the median turn: zero for most actions. Its orientation output stays at
    "no turn" (tied with zero on held-out scenes) while the embedding holds the turns (its neighbours
    predict them). This fit reads the effects out of the finished embedding as their mean, which is what
    the held-out RMSE measures; the joint L1 term has done its part, shaping the embedding, by then."""
    config = run.config
    started = time.perf_counter()
    loss_config = dataclasses.replace(
        config.loss_config, position_triplet=0.0, orientation_triplet=0.0, support_triplet=0.0, orientation_norm="l2"
    )
    embeddings = embed_table(run, table, rows, device=device)
    targets = batch_targets(table, rows, device=device, position_ratio=config.position_ratio)
    actions = torch.as_tensor(table.actions[rows], device=device)
    optimizer = torch.optim.Adam(run.head.parameters(), lr=config.lr)
    run.head.train()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.head_epochs, desc="fitting the effect head", unit="epoch", leave=False)
    for epoch in range(config.head_epochs):
        order = np.random.default_rng(np.random.SeedSequence([config.seed, run.epoch, epoch, 1])).permutation(len(rows))
        sums: dict[str, float] = {}
        batches = 0
        for start in range(0, len(order), config.batch_size):
            pick = torch.as_tensor(order[start : start + config.batch_size], device=device)
            chosen = targets.take(pick)
            predictions = run.head(embeddings[pick], actions[pick]).float()
            terms, _ = loss_terms(embeddings[pick], predictions, chosen, loss_config)
            loss = weighted_total(terms, loss_config, predictions)
            if not math.isfinite(float(loss.detach())):
                raise ValueError(f"fitting the effect head stopped: the loss is {float(loss)}; lower --lr")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            for name, value in terms.items():
                sums[name] = sums.get(name, 0.0) + float(value.detach())
            batches += 1
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    metrics = {f"head_{name}": value / max(batches, 1) for name, value in sums.items()}
    metrics["head_epochs"] = float(config.head_epochs)
    metrics["head_seconds"] = time.perf_counter() - started
    return metrics


def train_step(
    run: Run, batch: Any, *, device: str, gradient_norms: bool = False, parallel: DataParallel | None = None
) -> dict[str, float]:
    """One optimiser step on a batch (forward in bf16 on CUDA when configured, losses in float32).

    With ``gradient_norms`` the statistics also hold ``grad_<term>``: the L2 norm, over all parameters,
    of the gradient of each weighted loss term alone (one extra backward pass per term), which shows
    whether the terms pull on a comparable scale (not under ``parallel``, where they would be one rank's).

    ``parallel``: under torchrun, ``batch`` holds this rank's grids and actions and the targets of the
    whole global batch (see :mod:`relembed.ddp`).
    """
    config = run.config.loss_config
    # The phases are named for profilers (benchmarks/relembed_train.py --profile tells where the step's time
    # goes); a range costs about a microsecond when no profiler runs.
    with record_function("relembed.forward"), encoder_autocast(run.config, device):
        if parallel is None:
            embeddings = run.encoder(batch.grids)
            predictions = run.head(embeddings, batch.actions)
        else:
            embeddings, predictions = parallel.model(batch.grids, batch.actions)
    with record_function("relembed.losses"):
        embeddings, predictions = embeddings.float(), predictions.float()
        if parallel is not None:
            sizes = parallel.sizes(len(batch.targets.kinds))
            embeddings, predictions = parallel.gather(embeddings, sizes), parallel.gather(predictions, sizes)
            gradient_norms = False
        terms, stats = loss_terms(embeddings, predictions, batch.targets, config)
        loss = weighted_total(terms, config, embeddings)
        stats["total"] = float(loss.detach())
    if not math.isfinite(stats["total"]):  # stop before the step spreads it into every weight
        terms_shown = ", ".join(f"{k} {v:.4g}" for k, v in stats.items() if k in terms)
        kept = f"the checkpoint of epoch {run.epoch} is kept" if run.epoch else "no checkpoint was written"
        raise ValueError(
            f"training stopped: the loss is {stats['total']} at epoch {run.epoch + 1}, step {run.step + 1} ({terms_shown}); "
            f"{kept}. Lower --lr, or check the data"
        )
    parameters = [p for p in (*run.encoder.parameters(), *run.head.parameters()) if p.requires_grad]
    if gradient_norms:
        for name, term in terms.items():
            if term.requires_grad:
                grads = torch.autograd.grad(getattr(config, name) * term, parameters, retain_graph=True, allow_unused=True)
                stats[f"grad_{name}"] = float(
                    torch.sqrt(sum((g.float().pow(2).sum() for g in grads if g is not None), torch.zeros(())))
                )
    with record_function("relembed.backward"):
        run.optimizer.zero_grad(set_to_none=True)
        (loss * parallel.loss_scale if parallel is not None else loss).backward()
    with record_function("relembed.optimizer"):
        run.optimizer.step()
    return stats


def _train_epoch(
    run: Run, table: SceneTable, rows: np.ndarray, grid: Grid, device: str, progress: bool, parallel: DataParallel | None
) -> dict[str, float]:
    config = run.config
    run.encoder.train()
    run.head.train()
    order = np.random.default_rng(np.random.SeedSequence([config.seed, run.epoch])).permutation(rows)
    batches = [order[i : i + config.batch_size] for i in range(0, len(order), config.batch_size)]
    # Under torchrun a last batch smaller than the number of ranks is skipped (a rank would get no rows).
    batches = [b for b in batches if len(b) >= max(2, parallel.launch.ranks if parallel is not None else 1)]
    totals: dict[str, float] = {}
    wait = compute = 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(batches), desc=f"epoch {run.epoch + 1}/{config.epochs}", unit="batch", leave=False)
    sums: dict[str, float] = {}

    def batch_of(position: int, batch_rows: np.ndarray) -> Batch:
        rows = parallel.rows(batch_rows) if parallel is not None else batch_rows
        batch = make_batch(
            table,
            rows,
            grid,
            device=device,
            channels_last=uses_channels_last(config, device),
            samples=config.voxel_samples,
            fill_threshold=config.voxel_fill,
            position_ratio=config.position_ratio,
            sensor_errors=_sensor_errors(config, run.epoch, position, first_scene=_first_row(parallel, batch_rows)),
        )
        if parallel is not None:  # the losses see the whole global batch
            targets = batch_targets(table, batch_rows, device=device, position_ratio=config.position_ratio)
            batch = Batch(batch.grids, batch.actions, targets)
        return batch

    # On CUDA the next batch is voxelized while this one trains (relembed.prefetch).
    made = prefetched(lambda numbered: batch_of(*numbered), list(enumerate(batches)), device=device)
    try:
        for position in range(len(batches)):
            started = time.perf_counter()
            batch = next(made)
            if device != "cpu":
                torch.cuda.synchronize()
            ready = time.perf_counter()
            # The gradient norm of each term, on the first batch of every epoch (they cost a backward pass each)
            # where the config asks for them.
            stats = train_step(
                run, batch, device=device, gradient_norms=config.gradient_norms and position == 0, parallel=parallel
            )
            if device != "cpu":
                torch.cuda.synchronize()
            wait += ready - started
            compute += time.perf_counter() - ready
            if bar is not None:
                bar.update()
            run.step += 1
            for key, value in stats.items():
                totals[key] = totals.get(key, 0.0) + value
                sums[key] = sums.get(key, 0) + 1
            if bar is not None:
                bar.set_postfix(
                    {k: f"{v:.3g}" for k, v in stats.items() if k in ("total", "position_triplet", "position_prediction")}
                )
    finally:
        made.close()  # stops the prefetching thread when a step raises
    if bar is not None:
        bar.close()
    metrics = {k: v / sums[k] for k, v in totals.items()}
    metrics["data_wait_fraction"] = wait / max(wait + compute, 1e-9)
    metrics["samples_per_second"] = len(rows) / max(wait + compute, 1e-9)
    return metrics


#: Stream id of the augmentation's generator under (seed, epoch, batch) (the batch order uses (seed, epoch)).
_AUGMENT_STREAM = 2


def _sensor_errors(
    config: TrainConfig, epoch: int, position: int, *, first_scene: int
) -> tuple[Any, torch.Generator, int] | None:
    """The augmentation of training batch ``position`` of ``epoch`` (:func:`relembed.data.make_batch`), or None:
    a generator seeded from (seed, epoch, batch), so that a resumed run draws the same errors."""
    if config.augment == "none":
        return None
    seed = int(np.random.SeedSequence([config.seed, epoch, position, _AUGMENT_STREAM]).generate_state(1, np.uint64)[0] >> 1)
    return config.sensor_errors, torch.Generator().manual_seed(seed), first_scene


def _first_row(parallel: DataParallel | None, batch_rows: np.ndarray) -> int:
    """The index of this rank's first row in the global batch ``batch_rows`` (0 in one process)."""
    if parallel is None:
        return 0
    return sum(parallel.sizes(len(batch_rows))[: parallel.launch.rank])
