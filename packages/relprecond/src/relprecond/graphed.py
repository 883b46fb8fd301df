"""The shared training loop's step (forward, loss, backward, Adam) replayed as a CUDA graph.

On a GPU a 3-D CNN baseline's step at the paper's batch sizes (4 to 16 scene grids) spends more time in
Python launching its few hundred kernels than the card spends running them. :class:`GraphedSteps` runs
the first ``WARMUP`` steps of each batch shape as they are, then records that shape's step once and
replays it: the same kernels on the same buffers. Measurements: docs/design/preconditions.md.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import nn


def warm_up_aside(side: torch.cuda.Stream, work: Callable[[], None]) -> None:
    """``work()`` on the stream ``side``, after what the current stream of its device has queued and before
    what it queues next: the warm-up that torch.cuda.graphs asks for before a recording."""
    current = torch.cuda.current_stream(side.device)
    side.wait_stream(current)
    with torch.cuda.stream(side):
        work()
    current.wait_stream(side)


def _loss(module: nn.Module, batch: Any, target: torch.Tensor) -> torch.Tensor:
    """The mean binary cross-entropy of the module's (B,) logits of ``batch`` against the (B,) ``target``."""
    return nn.functional.binary_cross_entropy_with_logits(module(batch).float(), target)


def eager_step(module: nn.Module, optimizer: torch.optim.Optimizer, batch: Any, target: torch.Tensor) -> None:
    """One training step as it is written: forward, loss, backward, optimizer step."""
    loss = _loss(module, batch, target)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def graph_optimizer(module: nn.Module, rate: float) -> torch.optim.Adam:
    """The fused Adam that a recorded step can hold: its learning rate a device tensor (a schedule fills it
    in place, which a replay reads) and its step counts on the device (``capturable``)."""
    device = next(module.parameters()).device
    return torch.optim.Adam(
        module.parameters(), lr=torch.tensor(rate, dtype=torch.float32, device=device), fused=True, capturable=True
    )


class GraphedSteps:
    """:func:`eager_step` of ``module`` and ``optimizer`` (from :func:`graph_optimizer`), each batch shape's
    step recorded as a CUDA graph after its first ``WARMUP`` steps and replayed from then on. A batch that is
    not one CUDA tensor always steps as it is (a graph holds one shape)."""

    #: Steps of a shape run as they are before its recording (on a side stream, as torch.cuda.graphs asks).
    WARMUP = 2

    def __init__(self, module: nn.Module, optimizer: torch.optim.Optimizer) -> None:
        self.module, self.optimizer = module, optimizer
        self._seen: dict[tuple[tuple[int, ...], torch.dtype], int] = {}
        #: Per shape: the batch and target buffers the graph reads, and the graph.
        self._graphs: dict[tuple[tuple[int, ...], torch.dtype], tuple[torch.Tensor, torch.Tensor, torch.cuda.CUDAGraph]] = {}
        self._side: torch.cuda.Stream | None = None

    @property
    def recorded(self) -> int:
        """How many batch shapes have a recorded step."""
        return len(self._graphs)

    def __call__(self, batch: Any, target: torch.Tensor) -> None:
        """One training step on ``batch`` (the module's input) and its (B,) float ``target``."""
        if not (isinstance(batch, torch.Tensor) and batch.is_cuda):
            eager_step(self.module, self.optimizer, batch, target)
            return
        key = (tuple(batch.shape), batch.dtype)
        recorded = self._graphs.get(key)
        if recorded is None:
            self._seen[key] = self._seen.get(key, 0) + 1
            if self._seen[key] <= self.WARMUP:
                self._warm_up(batch, target)
                return
            recorded = self._graphs[key] = self._record(batch, target)
        static_batch, static_target, graph = recorded
        static_batch.copy_(batch)
        static_target.copy_(target)
        graph.replay()

    def _warm_up(self, batch: torch.Tensor, target: torch.Tensor) -> None:
        if self._side is None:
            self._side = torch.cuda.Stream(batch.device)
        warm_up_aside(self._side, lambda: eager_step(self.module, self.optimizer, batch, target))

    def _record(self, batch: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.cuda.CUDAGraph]:
        """The buffers and graph of ``batch``'s shape; the step is recorded, not run (the caller replays it)."""
        static_batch, static_target = batch.clone(), target.clone()
        # No gradient before the recording: its backward writes the gradients into buffers of its own, afresh
        # at each replay, where an existing one would be added to.
        self.optimizer.zero_grad(set_to_none=True)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            _loss(self.module, static_batch, static_target).backward()
            self.optimizer.step()
        return static_batch, static_target, graph
