"""A trained run applied to scenes as it was trained: embeddings and effect-head predictions.

Embeddings are (N, 256) float32; on CUDA the encoder runs under the run's bf16 and channels-last
settings, each batch voxelized while the one before is embedded.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import overload

import numpy as np
import torch

from relembed.checkpoint import Run
from relembed.config import encoder_autocast, uses_channels_last
from relembed.data import Batch, SceneTable, make_batch
from relembed.models import EMBEDDING_SIZE, EffectHead, RelationEncoder, embed
from relembed.prefetch import prefetched


@overload
def embed_table(
    run: Run,
    table: SceneTable,
    rows: np.ndarray,
    *,
    device: str,
    batch_size: int | None = None,
    encoders: None = None,
) -> torch.Tensor: ...


@overload
def embed_table(
    run: Run,
    table: SceneTable,
    rows: np.ndarray,
    *,
    device: str,
    batch_size: int | None = None,
    encoders: Sequence[RelationEncoder],
) -> list[torch.Tensor]: ...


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
    ``batch_size`` defaults to the run's training batch on CUDA (what training fitted; the rates at 256:
    docs/results.md) and to 64 on the CPU."""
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
            channels_last=uses_channels_last(config, device),
            samples=config.voxel_samples,
            fill_threshold=config.voxel_fill,
        )

    made = prefetched(batch_of, range(0, len(rows), batch_size), device=device)
    try:
        for batch in made:
            for part, encoder in zip(parts, chosen_encoders, strict=True):
                with encoder_autocast(config, device):  # around the encoder only, as in train_step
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
