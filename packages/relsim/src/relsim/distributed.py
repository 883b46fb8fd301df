"""Runs under ``torchrun``: which process this is, and the torch.distributed calls the commands share.

torchrun starts one process per rank and tells each who it is in environment variables (``RANK``,
``WORLD_SIZE``, ``LOCAL_RANK``, ``LOCAL_WORLD_SIZE``) and where to meet (``MASTER_ADDR``/``MASTER_PORT``
or its rendezvous). ``relsim record`` and ``relembed train`` read them here; without them (a plain
command) nothing distributed happens and torch is not imported.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Launch:
    """This process's place in a torchrun job.

    Attributes:
        rank, ranks: global rank and number of processes.
        local_rank, local_ranks: the same on this host (the GPU a rank uses is ``cuda:<local_rank>``).
    """

    rank: int
    ranks: int
    local_rank: int
    local_ranks: int

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that writes what all ranks share (manifests, checkpoints, logs) and reports."""
        return self.rank == 0


def _env_int(name: str, default: int | None = None) -> int:
    value = os.environ.get(name)
    if value is None:
        if default is None:
            raise ValueError(f"torchrun's environment is incomplete: {name} is not set")
        return default
    try:
        number = int(value)
    except ValueError:
        raise ValueError(f"torchrun's environment variable {name}={value!r} is not an integer") from None
    if number < 0:
        raise ValueError(f"torchrun's environment variable {name}={value!r} is negative")
    return number


def torchrun_launch() -> Launch | None:
    """This process's :class:`Launch` when started by torchrun with more than one process, else None."""
    if "WORLD_SIZE" not in os.environ:
        return None
    ranks = _env_int("WORLD_SIZE")
    if ranks <= 1:
        return None
    launch = Launch(
        rank=_env_int("RANK"),
        ranks=ranks,
        local_rank=_env_int("LOCAL_RANK", 0),
        local_ranks=max(1, _env_int("LOCAL_WORLD_SIZE", 1)),
    )
    if not launch.rank < launch.ranks or not launch.local_rank < launch.local_ranks:
        raise ValueError(f"torchrun's environment is inconsistent: {launch}")
    return launch


def cores_per_rank(launch: Launch | None) -> int:
    """This host's cores shared among the ranks on it (all of them without a launch): worker processes per rank."""
    return max(1, (os.cpu_count() or 1) // (launch.local_ranks if launch is not None else 1))


def rank_device(device: str, launch: Launch | None) -> str:
    """The device of this rank: ``cuda`` means this host's GPU ``cuda:<local_rank>``; others are kept."""
    if launch is not None and device == "cuda":
        return f"cuda:{launch.local_rank}"
    return device


def process_group(backend: str) -> Any:
    """torch.distributed, with this job's default process group started (once) on ``backend``
    ("gloo" for CPUs and for coordination only, "nccl" for CUDA tensors)."""
    try:
        import torch.distributed as dist
    except ImportError:  # pragma: no cover - torch comes with relsim[distributed]
        raise ImportError("running under torchrun needs torch: pip install 'relsim[distributed]'") from None
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return dist


def sum_over_ranks(values: list[int]) -> list[int]:
    """Each value summed over all ranks (every rank gets the sums); a barrier as well."""
    import torch

    dist = process_group("gloo")
    totals = torch.tensor(values, dtype=torch.int64)
    # A gloo group carries CPU tensors; a job that started NCCL for training gets a gloo group beside it.
    group = None if dist.get_backend() == "gloo" else _gloo_group(dist)
    dist.all_reduce(totals, group=group)
    return [int(v) for v in totals]


_GLOO: Any = None


def _gloo_group(dist: Any) -> Any:
    global _GLOO
    if _GLOO is None:
        _GLOO = dist.new_group(backend="gloo")
    return _GLOO


def shutdown() -> None:
    """End this process's part in the process group, if one was started."""
    try:
        import torch.distributed as dist
    except ImportError:  # pragma: no cover
        return
    if dist.is_initialized():
        dist.destroy_process_group()
