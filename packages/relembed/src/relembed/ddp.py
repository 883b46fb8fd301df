"""Data-parallel training under ``torchrun`` (DistributedDataParallel).

Each rank voxelizes and encodes its contiguous slice of every global batch, gathers all ranks' embeddings and
predictions (its own slice keeps its graph) and computes the one-process loss of the global batch, scaled by
the number of ranks, so DDP's averaged gradient is the one-process gradient within float rounding
(docs/design/encoder.md gives the argument).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from relsim.distributed import Launch, process_group


class JointModel(nn.Module):
    """The encoder and the effect head as one module, the unit DDP synchronises."""

    def __init__(self, encoder: nn.Module, head: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = head

    def forward(self, grids: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        embeddings = self.encoder(grids)
        return embeddings, self.head(embeddings, actions)


@dataclass
class DataParallel:
    """What a training step needs under torchrun: this rank, and the DDP wrapper of the joint model."""

    launch: Launch
    model: nn.Module

    def rows(self, batch_rows: np.ndarray) -> np.ndarray:
        """This rank's contiguous slice of a global batch (slices differ in size by at most one)."""
        return np.array_split(batch_rows, self.launch.ranks)[self.launch.rank]

    def sizes(self, count: int) -> list[int]:
        """Every rank's slice size for a global batch of ``count`` rows."""
        return [len(part) for part in np.array_split(np.arange(count), self.launch.ranks)]

    def gather(self, local: torch.Tensor, sizes: list[int]) -> torch.Tensor:
        """(sum(sizes), ...) the ranks' ``local`` tensors in rank order; only this rank's part keeps its graph."""
        dist = process_group(backend_for(str(local.device)))
        width = max(sizes)
        padded = torch.zeros((width, *local.shape[1:]), dtype=local.dtype, device=local.device)
        padded[: len(local)] = local.detach()
        parts = [torch.empty_like(padded) for _ in sizes]
        dist.all_gather(parts, padded)
        pieces = [part[:size] for part, size in zip(parts, sizes, strict=True)]
        pieces[self.launch.rank] = local
        return torch.cat(pieces)

    @property
    def loss_scale(self) -> float:
        """The factor that turns DDP's average of the ranks' gradients into the global batch's gradient."""
        return float(self.launch.ranks)

    def barrier(self) -> None:
        """Wait for every rank (the others wait while rank 0 evaluates and writes the checkpoint)."""
        torch.distributed.barrier()


def backend_for(device: str) -> str:
    """The torch.distributed backend for tensors on ``device``."""
    return "nccl" if device.startswith("cuda") else "gloo"


def wrap(encoder: nn.Module, head: nn.Module, launch: Launch, *, device: str) -> DataParallel:
    """Start the process group for ``device`` and wrap the model in DDP (which broadcasts rank 0's
    parameters, so every rank starts from the same ones)."""
    process_group(backend_for(device))
    joint = JointModel(encoder, head)
    options: dict[str, Any] = {}
    if device.startswith("cuda"):
        index = torch.device(device).index or 0
        torch.cuda.set_device(index)
        options["device_ids"] = [index]
    return DataParallel(launch, nn.parallel.DistributedDataParallel(joint, **options))
