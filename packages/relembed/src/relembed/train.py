"""Training, evaluation and embedding extraction of the relation encoder.

A run lives in a folder: ``config.json`` (its :class:`TrainConfig`, for ``relembed train --config``),
``checkpoint.pt`` (encoder, effect head, optimiser, config, data fingerprint,
epoch, step and the RNG state, as plain data and tensors sealed by a SHA-256 digest; written beside and
renamed over the old one after every epoch) and ``log.jsonl`` (one line per epoch, and a last one for a
head fit (``--head-epochs``, :func:`fit_head`), rewritten the same way). A non-finite loss stops
training before the step, keeping the last good checkpoint.
``resume=True`` continues the same run exactly: the batch order of epoch e is drawn from (seed, e), so
an interrupted run resumed at an epoch boundary repeats what the uninterrupted one did.

Under ``torchrun`` the same run is trained data-parallel (see :mod:`relembed.ddp`): the ranks share each
global batch and take the step one process would take; rank 0 evaluates and writes the checkpoint and log.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import pickle
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.profiler import record_function

from relembed.data import (
    POSITION_RATIOS,
    Batch,
    SceneTable,
    batch_targets,
    data_fingerprint,
    load_scenes,
    make_batch,
    split_rows,
)
from relembed.ddp import DataParallel, wrap
from relembed.evaluation import EvaluationTable, effect_rmse, evaluation_table, triplet_counts
from relembed.losses import LOSS_PRESETS, EffectTargets, LossConfig, loss_terms, weighted_total
from relembed.models import EMBEDDING_SIZE, ENCODERS, EffectHead, RelationEncoder, build_encoder, embed
from relembed.prefetch import prefetched
from relsim.batches import check_writable_folder, replace_when_complete
from relsim.distributed import Launch, rank_device, torchrun_launch
from relvox import Grid
from relvox.checks import positive, positive_int
from relvox.options import option, write_config

#: Layout of the state inside a checkpoint (what :func:`save_checkpoint` stores).
CHECKPOINT_FORMAT = "relembed-checkpoint-1"
#: A checkpoint file starts with this line and "sha256 <64 hex digits>\n", the digest of the rest: the
#: state as written by ``torch.save`` (plain data and tensors only). Older checkpoints are bare torch.save files.
CHECKPOINT_HEADER = b"relembed checkpoint 2\nsha256 "
_HEADER_BYTES = len(CHECKPOINT_HEADER) + 64 + 1
_STATE_KEYS = ("config", "encoder", "head", "optimizer", "epoch", "step", "fingerprint", "history", "torch_rng")


@dataclass(frozen=True)
class TrainConfig:
    """One training run; ``seed`` fixes initialisation, split and batch order.

    Attributes:
        model: "resnet18" (paper), "resnet10", "resnet34" or "small" (the authors' code).
        grid: voxels per axis of the pair grid; ``extent`` is its half width [m] (paper: 100, 0.5 -> 1 cm).
        voxel_samples, voxel_fill: supersampling of the voxelizer (coarse grids need it, or a 4 cm object can
            fall between voxel centres): a voxel is full when ``voxel_fill`` of its ``voxel_samples^3`` sub-points are.
        pool: adaptive average pooling cells of the ResNet trunk (features = 512 * prod(pool)); the paper's
            1536 features are ``(3, 1, 1)`` at 100^3 (its ``paper`` preset).
        losses: name of a loss preset (``relembed.losses.LOSS_PRESETS``).
        position_ratio: "commanded" (default) or "literal", the reading of the paper's position ratio
            (see :mod:`relembed.data`).
        residual: the effect head predicts the voxel displacement as a correction of the commanded one
            (see :class:`relembed.models.EffectHead`).
        bf16, channels_last: CUDA only.
        orientation_loss: norm of the orientation prediction loss, "l1" (the paper) or "l2" (see
            :class:`relembed.losses.LossConfig`).
        head_epochs: after the joint epochs, epochs of fitting the effect head alone on the trained
            encoder's frozen embeddings of the training scenes, L2 on every target (0, the paper: none;
            see :func:`fit_head`).
    """

    model: str = option("resnet18", help="the encoder", choices=ENCODERS)
    grid: int = option(100, help="voxels per axis (the grid spans +-extent)", minimum=8)
    extent: float = 0.5
    pool: tuple[int, int, int] = option(
        (1, 1, 1),
        help="ResNet trunk pooling cells (features = 512 x X x Y x Z; the paper preset's 3 1 1 gives its 1536)",
        minimum=1,
        metavar=("X", "Y", "Z"),
    )
    voxel_samples: int = 1
    voxel_fill: float = 0.5
    batch_size: int = option(256, help="scenes per batch", minimum=2)
    lr: float = option(3e-4, help="learning rate of Adam", minimum=0, exclusive_minimum=True)
    epochs: int = option(10, help="epochs of joint training", minimum=1)
    losses: str = option("paper", help="loss preset (ablations of the paper's Table 5)", choices=sorted(LOSS_PRESETS))
    validation_fraction: float = 0.1
    seed: int = option(0, help="seed of the initialisation, the split and the batch order", minimum=0)
    position_ratio: str = option(
        "commanded",
        help="reading of the paper's position ratio: commanded or literal (an ablation; see relembed.data)",
        choices=POSITION_RATIOS,
    )
    residual: bool = option(
        True, help="predict the voxel displacement as a correction of the commanded one (--no-residual: directly, the paper)"
    )
    bf16: bool = option(True, help="bfloat16 autocast on CUDA")
    channels_last: bool = option(True, help="channels-last memory layout of the encoder on CUDA")
    orientation_loss: str = option(
        "l1", help="norm of the orientation prediction loss: l1 (the paper) or l2 (predicts the mean turn)", choices=("l1", "l2")
    )
    head_epochs: int = option(
        0,
        help="after the epochs, fit the effect head alone for this many epochs on the frozen embeddings (L2 on every "
        "target; 0: the paper; with --resume also on a finished run, from its joint head)",
        minimum=0,
    )

    def __post_init__(self) -> None:
        if self.losses not in LOSS_PRESETS:
            raise ValueError(f"unknown loss preset {self.losses!r}; known: {', '.join(LOSS_PRESETS)}")
        if self.orientation_loss not in ("l1", "l2"):
            raise ValueError(f"orientation_loss must be 'l1' (the paper) or 'l2', got {self.orientation_loss!r}")
        if self.position_ratio not in POSITION_RATIOS:
            raise ValueError(f"position_ratio must be one of {', '.join(POSITION_RATIOS)}, got {self.position_ratio!r}")
        object.__setattr__(self, "pool", tuple(int(v) for v in self.pool))
        if len(self.pool) != 3 or min(self.pool) < 1:
            raise ValueError(f"pool must be three integers >= 1, got {self.pool!r}")
        for name in ("grid", "batch_size", "epochs", "voxel_samples"):
            positive_int(name, getattr(self, name))
        if isinstance(self.head_epochs, bool) or not isinstance(self.head_epochs, int) or self.head_epochs < 0:
            raise ValueError(f"head_epochs must be an integer >= 0, got {self.head_epochs!r}")
        if self.head_epochs and not any(
            getattr(LOSS_PRESETS[self.losses], f"{name}_prediction") for name in ("position", "orientation", "contact")
        ):
            raise ValueError(f"head_epochs needs a prediction loss, and the {self.losses!r} losses have none")
        if self.batch_size < 2:
            raise ValueError("batch_size must be >= 2: the triplet losses compare scenes within a batch")
        positive("lr", self.lr)
        positive("extent", self.extent)
        if self.model not in ENCODERS:
            raise ValueError(f"unknown model {self.model!r}; known: {', '.join(ENCODERS)}")
        # The ResNets take any grid (padding, adaptive pooling); the small model's convolutions need room.
        if self.model == "small" and not _grid_fits(self.model, self.grid):
            smallest = next(g for g in range(self.grid + 1, 10 * self.grid + 64) if _grid_fits(self.model, g))
            raise ValueError(
                f"grid {self.grid} is too small for the {self.model} model: its convolutions need grid >= {smallest}"
            )

    @property
    def voxel_grid(self) -> Grid:
        return Grid.centered(self.grid, 2 * self.extent / self.grid)

    @property
    def loss_config(self) -> LossConfig:
        return dataclasses.replace(LOSS_PRESETS[self.losses], orientation_norm=self.orientation_loss)


def _grid_fits(model: str, grid: int) -> bool:
    """Whether ``model`` can take grid^3 inputs: the small model measures its output on a zero input when
    built, which on PyTorch's meta device costs neither memory nor computation and fails if a kernel
    is larger than its input."""
    try:
        with torch.device("meta"):
            build_encoder(model, grid=grid)
    except RuntimeError:
        return False
    return True


#: Named starting points: the paper's setting, and one that trains in minutes on a laptop CPU.
PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(pool=(3, 1, 1)),
    "cpu-small": TrainConfig(
        model="small",
        grid=48,
        voxel_samples=2,
        voxel_fill=0.125,
        batch_size=32,
        lr=1e-3,
        epochs=15,
        bf16=False,
        channels_last=False,
    ),
}


@dataclass
class Run:
    encoder: RelationEncoder
    head: EffectHead
    optimizer: torch.optim.Optimizer
    config: TrainConfig
    epoch: int = 0
    step: int = 0
    fingerprint: str = ""
    history: list[dict[str, float]] = field(default_factory=list)
    #: After a head fit (:func:`fit_head`): the jointly trained head's state, which more joint epochs or
    #: another fit start from (``head`` holds the fitted one).
    joint_head: dict[str, torch.Tensor] | None = None


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def new_run(config: TrainConfig, *, fingerprint: str) -> Run:
    _seed_everything(config.seed)
    encoder = build_encoder(config.model, grid=config.grid, pool=config.pool)
    head = EffectHead(residual=config.residual)
    optimizer = torch.optim.Adam([*encoder.parameters(), *head.parameters()], lr=config.lr)
    return Run(encoder, head, optimizer, config, fingerprint=fingerprint)


def save_checkpoint(run: Run, path: Path) -> None:
    """Write the run to ``path``: plain data and tensors only (so that loading runs no pickled code),
    sealed by their SHA-256; written beside and renamed over ``path`` when complete, so a crash or a full
    disk leaves the previous checkpoint."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "config": dataclasses.asdict(run.config),
        "encoder": run.encoder.state_dict(),
        "head": run.head.state_dict(),
        "optimizer": run.optimizer.state_dict(),
        "epoch": run.epoch,
        "step": run.step,
        "fingerprint": run.fingerprint,
        "history": run.history,
        "torch_rng": torch.get_rng_state(),
        "joint_head": run.joint_head,
    }
    with replace_when_complete(Path(path)) as stream:
        stream.write(CHECKPOINT_HEADER + b"0" * 64 + b"\n")  # the digest goes here once the state is written
        sealed = _HashingWriter(stream)
        try:
            torch.save(state, sealed)
        except RuntimeError:
            if sealed.error is not None:  # torch's zip writer hides a failed write (a full disk) behind its own error
                raise sealed.error from None
            raise
        stream.seek(len(CHECKPOINT_HEADER))
        stream.write(sealed.digest.hexdigest().encode())


class _HashingWriter:
    """A write-only stream that hashes what it passes on (torch.save only writes)."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream
        self.digest = hashlib.sha256()
        self.error: OSError | None = None

    def write(self, data: Any) -> int:
        self.digest.update(data)
        try:
            return self._stream.write(data)
        except OSError as error:
            self.error = error
            raise

    def flush(self) -> None:
        self._stream.flush()


class _Window(io.RawIOBase):
    """The bytes of a file from ``start`` on, as a file of their own (torch.load seeks in it)."""

    def __init__(self, file: Any, start: int) -> None:
        self._file, self._start = file, start
        file.seek(start)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return self._file.seek(offset + (self._start if whence == io.SEEK_SET else 0), whence) - self._start

    def tell(self) -> int:
        return self._file.tell() - self._start

    def readinto(self, buffer: Any) -> int:
        data = self._file.read(len(buffer))
        buffer[: len(data)] = data
        return len(data)


def _read_state(path: Path, device: str) -> dict[str, Any]:
    """The state dict of a checkpoint, after checking its digest; only plain data and tensors are loaded
    (``weights_only``), so a crafted file cannot run code."""
    with open(path, "rb") as file:
        head = file.read(_HEADER_BYTES)
        if head.startswith(b"PK\x03\x04"):
            start = 0  # a checkpoint of before the digest (a bare torch.save zip file): loaded unchecked
        elif head.startswith(CHECKPOINT_HEADER) and len(head) == _HEADER_BYTES and head.endswith(b"\n"):
            if hashlib.file_digest(file, "sha256").hexdigest().encode() != head[len(CHECKPOINT_HEADER) : -1]:
                raise ValueError(
                    f"{path} is damaged: its SHA-256 digest does not match its content (a changed bit, or a cut-off copy); "
                    "use another checkpoint, or train again"
                )
            start = _HEADER_BYTES
        else:
            raise ValueError(f"{path} is not a relembed checkpoint")
        try:
            state = torch.load(_Window(file, start), map_location=device, weights_only=True)
        except pickle.UnpicklingError:
            # torch's own message advises weights_only=False, which would run the file's code: never.
            raise ValueError(
                f"{path} is not a relembed checkpoint: it holds Python objects other than tensors and plain data, "
                "which relembed never unpickles (they can run code)"
            ) from None
        except Exception as error:  # torch raises many kinds for damaged or foreign files
            reason = str(error).strip().splitlines()[0] if str(error).strip() else ""
            raise ValueError(f"{path} is not a readable relembed checkpoint ({type(error).__name__}: {reason:.200})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a relembed checkpoint")
    missing = [key for key in _STATE_KEYS if key not in state]
    if missing:
        raise ValueError(f"{path} is not a complete relembed checkpoint: it lacks {', '.join(missing)}")
    return state


def _config_of(data: Any, path: Path) -> TrainConfig:
    if not isinstance(data, dict):
        raise ValueError(f"{path}: its config is not a mapping")
    try:
        return TrainConfig(**data)
    except TypeError as error:
        raise ValueError(f"{path}: its config does not fit this version of relembed ({error})") from None
    except ValueError as error:
        raise ValueError(f"{path}: its config is invalid: {error}") from None


def load_checkpoint(path: Path, *, device: str = "cpu") -> Run:
    """A run from ``save_checkpoint``; loads on any device (CUDA-trained checkpoints load on the CPU).

    Raises:
        ValueError: a missing, damaged (digest), foreign, incomplete or unsafe (pickled code) file.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    state = _read_state(path, device)
    config = _config_of(state["config"], path)
    run = new_run(config, fingerprint=str(state["fingerprint"]))
    try:
        run.encoder.load_state_dict(state["encoder"])
        run.head.load_state_dict(state["head"])
        run.encoder.to(device)
        run.head.to(device)
        run.optimizer = torch.optim.Adam([*run.encoder.parameters(), *run.head.parameters()], lr=config.lr)
        run.optimizer.load_state_dict(state["optimizer"])
        run.epoch, run.step, run.history = int(state["epoch"]), int(state["step"]), list(state["history"])
        if state.get("joint_head") is not None:  # absent from checkpoints of before the head fit
            EffectHead(residual=config.residual).load_state_dict(state["joint_head"])  # it fits the head
            run.joint_head = {k: v.to(device) for k, v in state["joint_head"].items()}
        torch.set_rng_state(state["torch_rng"].cpu())
    except (RuntimeError, ValueError, TypeError, KeyError, AttributeError, IndexError) as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ValueError(f"{path}: its state does not fit the {config.model} model of its own config ({reason:.200})") from None
    return run


def _channels_last(config: TrainConfig, device: str) -> bool:
    return device != "cpu" and config.channels_last


def _autocast(config: TrainConfig, device: str) -> Any:
    if device != "cpu" and config.bf16:
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return torch.autocast("cpu", enabled=False)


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
        run = load_checkpoint(checkpoint, device=device)
        if run.fingerprint not in (fingerprint, data_fingerprint(data, legacy=True)):
            raise ValueError(
                f"--resume: {checkpoint} was trained on other data (fingerprint {run.fingerprint}, now {fingerprint})"
            )
        run.fingerprint = fingerprint
        if dataclasses.replace(run.config, epochs=config.epochs, head_epochs=config.head_epochs) != config:
            raise ValueError(
                f"--resume: {checkpoint} was trained with another config; resume with the same options"
                " (only --epochs may grow, and --head-epochs change)"
            )
        run.config = config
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
    if _channels_last(config, device):
        run.encoder.to(memory_format=torch.channels_last_3d)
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
    loss_config = dataclasses.replace(config.loss_config, position_triplet=0.0, orientation_triplet=0.0, orientation_norm="l2")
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
            chosen = EffectTargets(**{f.name: getattr(targets, f.name)[pick] for f in dataclasses.fields(targets)})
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
    with record_function("relembed.forward"), _autocast(run.config, device):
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

    def batch_of(batch_rows: np.ndarray) -> Batch:
        batch = make_batch(
            table,
            parallel.rows(batch_rows) if parallel is not None else batch_rows,
            grid,
            device=device,
            channels_last=_channels_last(config, device),
            samples=config.voxel_samples,
            fill_threshold=config.voxel_fill,
            position_ratio=config.position_ratio,
        )
        if parallel is not None:  # the losses see the whole global batch
            targets = batch_targets(table, batch_rows, device=device, position_ratio=config.position_ratio)
            batch = Batch(batch.grids, batch.actions, targets)
        return batch

    # On CUDA the next batch is voxelized while this one trains (relembed.prefetch).
    made = prefetched(batch_of, batches, device=device)
    try:
        for position in range(len(batches)):
            started = time.perf_counter()
            batch = next(made)
            if device != "cpu":
                torch.cuda.synchronize()
            ready = time.perf_counter()
            # The gradient norm of each term, on the first batch of every epoch (they cost a backward pass each).
            stats = train_step(run, batch, device=device, gradient_norms=position == 0, parallel=parallel)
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


def embed_table(
    run: Run,
    table: SceneTable,
    rows: np.ndarray,
    *,
    device: str,
    batch_size: int | None = None,
    encoders: Sequence[RelationEncoder] | None = None,
) -> torch.Tensor | list[torch.Tensor]:
    """(len(rows), 256) float32 embeddings of a run's encoder, voxelized as in training; with ``encoders``,
    one such tensor per encoder, from one voxelization of each batch.

    On CUDA the encoders run as they were trained: under bf16 autocast when the run's config says ``bf16``,
    on channels-last grids when it says ``channels_last`` (embeddings then differ from float32 ones by
    bf16's rounding, about 1e-2 relative), and each batch is voxelized while the one before is embedded.
    ``batch_size`` defaults to the run's training batch on CUDA (what training fitted; on an H100 ResNet-18
    embedded 3,481 pairs/s at 256) and to 64 on the CPU."""
    config = run.config
    if batch_size is None:
        batch_size = config.batch_size if device != "cpu" else 64
    chosen_encoders = [run.encoder] if encoders is None else list(encoders)
    parts: list[list[torch.Tensor]] = [[] for _ in chosen_encoders]

    def batch_of(start: int) -> Batch:
        return make_batch(
            table,
            rows[start : start + batch_size],
            config.voxel_grid,
            device=device,
            channels_last=_channels_last(config, device),
            samples=config.voxel_samples,
            fill_threshold=config.voxel_fill,
        )

    made = prefetched(batch_of, range(0, len(rows), batch_size), device=device)
    try:
        for batch in made:
            for part, encoder in zip(parts, chosen_encoders, strict=True):
                with _autocast(config, device):  # around the encoder only, as in train_step
                    part.append(embed(encoder, batch.grids, batch_size=batch_size, device=device))
    finally:
        made.close()
    embeddings = [torch.cat(part) if part else torch.zeros(0, EMBEDDING_SIZE, device=device) for part in parts]
    return embeddings[0] if encoders is None else embeddings


@torch.no_grad()
def head_predictions(head: EffectHead, embeddings: torch.Tensor, actions: np.ndarray, *, batch_size: int = 256) -> np.ndarray:
    """(N, A, 9) effect predictions of ``head`` for (N, 256) embeddings and (N, A, 5) actions, in eval mode."""
    was_training = head.training
    head.eval()
    try:
        device = embeddings.device
        parts = [
            head(embeddings[i : i + batch_size], torch.as_tensor(actions[i : i + batch_size], device=device)).float().cpu()
            for i in range(0, len(embeddings), batch_size)
        ]
    finally:
        head.train(was_training)
    return torch.cat(parts).numpy()


@torch.no_grad()
def evaluate(run: Run, table: SceneTable, rows: np.ndarray, *, device: str, batch_size: int | None = None) -> dict[str, float]:
    """Held-out effect-prediction errors and triplet accuracy: the share of valid (a, p, n) triplets, on
    the position and on the orientation criteria, with d(a, p) < d(a, n) (chance: 0.5). Memory grows
    as O(N) per anchor (see :func:`relembed.evaluation.triplet_accuracy`), so the paper's 10,000-scene
    validation split fits."""
    run.encoder.eval()
    run.head.eval()
    held = table.subset(rows)
    embeddings = embed_table(run, held, np.arange(len(held)), device=device, batch_size=batch_size)
    predictions = head_predictions(run.head, embeddings, held.actions)
    counts = triplet_counts(held, run.config.loss_config, {"trained": embeddings}, position_ratio=run.config.position_ratio)
    result: dict[str, float] = {}
    for criterion, by_feature in counts.items():
        correct, valid = by_feature["trained"]["all"]
        result[f"{criterion}_triplet_accuracy"] = correct / valid if valid else float("nan")
        result[f"{criterion}_triplets"] = float(valid)
    errors = effect_rmse(predictions, held)
    result["voxel_displacement_rmse"] = errors["voxel_displacement"]
    result["orientation_rmse"] = errors["orientation"]
    result["contact_mean_rmse"] = errors["contact_mean"]
    return result


def evaluation_report(run: Run, table: SceneTable, *, device: str, batch_size: int | None = None) -> EvaluationTable:
    """The held-out comparison of :mod:`relembed.evaluation` for a run: its trained encoder and head, the
    same architecture at its initialisation (same seed), the trivial features and the oracle."""
    untrained = new_run(run.config, fingerprint=run.fingerprint)
    untrained.encoder.to(device)
    untrained.head.to(device)
    candidates = {"trained": run, "untrained": untrained}
    vectors = embed_table(
        run, table, np.arange(len(table)), device=device, batch_size=batch_size, encoders=[c.encoder for c in candidates.values()]
    )
    embeddings = dict(zip(candidates, vectors, strict=True))
    predictions = {name: head_predictions(c.head, embeddings[name], table.actions) for name, c in candidates.items()}
    return evaluation_table(
        table,
        {name: e.cpu() for name, e in embeddings.items()},
        predictions,
        run.config.loss_config,
        position_ratio=run.config.position_ratio,
    )
