"""A training run's state (:class:`Run`) and its checkpoint file: made new, saved, loaded, resumed.

``checkpoint.pt`` holds the encoder, effect head, optimiser, config, data fingerprint, epoch, step and
the RNG state, as plain data and tensors sealed by a SHA-256 digest; it is written beside and renamed
over the old one, so a crash or a full disk leaves the previous checkpoint.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from relembed.config import TrainConfig
from relembed.models import EffectHead, RelationEncoder, build_encoder
from relsim.files import replace_when_complete

#: Layout of the state inside a checkpoint (what :func:`save_checkpoint` stores).
CHECKPOINT_FORMAT = "relembed-checkpoint-1"
#: A checkpoint file starts with this line and "sha256 <64 hex digits>\n", the digest of the rest: the
#: state as written by ``torch.save`` (plain data and tensors only). Older checkpoints are bare torch.save files.
CHECKPOINT_HEADER = b"relembed checkpoint 2\nsha256 "
_HEADER_BYTES = len(CHECKPOINT_HEADER) + 64 + 1
_STATE_KEYS = ("config", "encoder", "head", "optimizer", "epoch", "step", "fingerprint", "history", "torch_rng")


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
    #: After a head fit (:func:`relembed.train.fit_head`): the jointly trained head's state, which more joint epochs or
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
            torch.save(state, sealed)  # type: ignore[arg-type]  # torch takes any object with write(); its stubs say IO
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
            # torch reads any readable, seekable object; its stubs say IO.
            state = torch.load(_Window(file, start), map_location=device, weights_only=True)  # type: ignore[arg-type]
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
    if "augment" not in data:  # a run of before the augmentation trained on the exact grids
        data = {**data, "augment": "none"}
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


def resume_run(path: Path, config: TrainConfig, *, fingerprints: tuple[str, str], device: str) -> Run:
    """The run of the checkpoint ``path``, to continue with ``config``: it must have been trained on the
    same data (``fingerprints``: the data's fingerprint now, and its legacy one) with the same config
    but for ``epochs`` (which may grow) and ``head_epochs``; raises ``ValueError`` (for --resume) if not."""
    run = load_checkpoint(path, device=device)
    fingerprint = fingerprints[0]
    if run.fingerprint not in fingerprints:
        raise ValueError(f"--resume: {path} was trained on other data (fingerprint {run.fingerprint}, now {fingerprint})")
    run.fingerprint = fingerprint
    if dataclasses.replace(run.config, epochs=config.epochs, head_epochs=config.head_epochs) != config:
        raise ValueError(
            f"--resume: {path} was trained with another config; resume with the same options"
            " (only --epochs may grow, and --head-epochs change)"
        )
    run.config = config
    return run
