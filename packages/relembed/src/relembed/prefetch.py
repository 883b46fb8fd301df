"""Batches made ahead of time: the next batch is voxelized while the GPU trains on this one.

On CUDA a background thread builds batch i + 1 (the host part of the voxelizer, then its kernels on a
side stream) while the main thread runs the training step of batch i; the main stream waits for the
side stream's event before it touches the batch, so the order of the batches and their contents are
exactly those of the sequential loop. On the CPU the batches are made in turn (both would compete for
the same cores).
"""

from __future__ import annotations

import concurrent.futures
from collections.abc import Callable, Generator, Sequence
from typing import Any

import torch


def _record_on(value: Any, stream: Any) -> None:
    """Tell the caching allocator that ``stream`` uses the tensors in ``value`` (a dataclass tree)."""
    if isinstance(value, torch.Tensor):
        value.record_stream(stream)
    elif hasattr(value, "__dataclass_fields__"):
        for name in value.__dataclass_fields__:
            _record_on(getattr(value, name), stream)


def prefetched(
    make: Callable[[Any], Any], items: Sequence[Any], *, device: str, ahead: bool = True
) -> Generator[Any, None, None]:
    """``make(item)`` for every item, in order; on CUDA (with ``ahead``) each is made while the previous one is used."""
    if not ahead or not device.startswith("cuda") or len(items) < 2:
        for item in items:
            yield make(item)
        return
    main = torch.cuda.current_stream(device)
    side = torch.cuda.Stream(device)

    def build(item: Any) -> tuple[Any, Any]:
        with torch.cuda.stream(side):
            made = make(item)
            event = torch.cuda.Event()
            event.record(side)
        return made, event

    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="relembed-prefetch") as pool:
        pending = pool.submit(build, items[0])
        for position in range(len(items)):
            made, event = pending.result()
            if position + 1 < len(items):
                pending = pool.submit(build, items[position + 1])
            main.wait_event(event)
            _record_on(made, main)
            yield made
