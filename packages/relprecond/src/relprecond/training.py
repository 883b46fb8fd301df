"""The training loop that torch-based precondition models share: the plugin gives a module and a collate
function, the framework trains it.

:class:`TorchEstimator` runs the paper's recipe: Adam, the learning rate decayed by 0.995 after every
epoch, binary cross-entropy on the logit, a grid over learning rates and batch sizes (RN/GNN: {1e-3,
3e-4} x {8}; the 3-D CNN baselines: {1e-3, 1e-4} x {4, 8, 16}), early stopping on the validation part
of the training split (the epoch with the lowest validation loss is kept, patience ``patience`` epochs),
and the grid's best run by validation loss. Everything is seeded by the run's seed.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from relprecond.inputs import SceneInputs


@dataclass(frozen=True)
class TrainOptions:
    """The grid and the schedule (see the module docstring)."""

    learning_rates: tuple[float, ...] = (1e-3, 3e-4)
    batch_sizes: tuple[int, ...] = (8,)
    epochs: int = 200
    patience: int = 40
    lr_decay: float = 0.995


class TorchEstimator:
    """An :class:`relprecond.plugins.Estimator` of a torch module trained by the shared loop.

    Args:
        build: a fresh module (called once per grid point, under the run's seed); ``module(batch)``
            returns (B,) logits.
        collate: (scenes, device) -> the module's batch.
        options: the grid and the schedule.
        seed: the run's seed; device: torch device.
    """

    def __init__(
        self,
        build: Callable[[], nn.Module],
        collate: Callable[[Sequence[SceneInputs], str], Any],
        options: TrainOptions,
        *,
        seed: int,
        device: str = "cpu",
    ) -> None:
        self.build, self.collate, self.options, self.seed, self.device = build, collate, options, seed, device
        self.module: nn.Module | None = None
        #: (learning rate, batch size, best epoch, best validation loss) of every grid point.
        self.trials: list[tuple[float, int, int, float]] = []

    #: Scenes per forward pass when evaluating (bounds the memory of the grid models).
    CHUNK = 16

    def _logits(self, module: nn.Module, scenes: Sequence[SceneInputs]) -> torch.Tensor:
        module.eval()
        with torch.no_grad():
            parts = [
                module(self.collate(scenes[i : i + self.CHUNK], self.device)).float() for i in range(0, len(scenes), self.CHUNK)
            ]
        return torch.cat(parts)

    def _loss(self, module: nn.Module, scenes: Sequence[SceneInputs], labels: np.ndarray) -> float:
        logits = self._logits(module, scenes)
        target = torch.as_tensor(labels, dtype=torch.float32, device=logits.device)
        return float(nn.functional.binary_cross_entropy_with_logits(logits, target))

    def _train_one(
        self,
        rate: float,
        batch_size: int,
        train: Sequence[SceneInputs],
        labels: np.ndarray,
        validation: Sequence[SceneInputs],
        validation_labels: np.ndarray,
    ) -> tuple[nn.Module, int, float]:
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        module = self.build().to(self.device)
        optimizer = torch.optim.Adam(module.parameters(), lr=rate)
        schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=self.options.lr_decay)
        best = (
            copy.deepcopy(module.state_dict()),
            0,
            self._loss(module, validation, validation_labels) if validation else np.inf,
        )
        for epoch in range(1, self.options.epochs + 1):
            module.train()
            order = rng.permutation(len(train))
            for start in range(0, len(order), batch_size):
                chosen = order[start : start + batch_size]
                logits = module(self.collate([train[i] for i in chosen], self.device))
                target = torch.as_tensor(labels[chosen], dtype=torch.float32, device=logits.device)
                loss = nn.functional.binary_cross_entropy_with_logits(logits.float(), target)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
            schedule.step()
            if validation:
                current = self._loss(module, validation, validation_labels)
                if current < best[2]:
                    best = (copy.deepcopy(module.state_dict()), epoch, current)
                elif epoch - best[1] >= self.options.patience:
                    break
            else:
                best = (copy.deepcopy(module.state_dict()), epoch, np.inf)
        module.load_state_dict(best[0])
        return module, best[1], best[2]

    def fit(
        self, train: Sequence[SceneInputs], labels: np.ndarray, validation: Sequence[SceneInputs], validation_labels: np.ndarray
    ) -> None:
        labels, validation_labels = np.asarray(labels, bool), np.asarray(validation_labels, bool)
        best = None
        for rate in self.options.learning_rates:
            for batch_size in self.options.batch_sizes:
                module, epoch, loss = self._train_one(rate, batch_size, train, labels, validation, validation_labels)
                self.trials.append((rate, batch_size, epoch, loss))
                if best is None or loss < best[1]:
                    best = (module, loss)
        assert best is not None
        self.module = best[0]

    def report(self) -> dict[str, Any]:
        """The grid's runs (learning rate, batch size, best epoch, best validation loss) and the chosen one."""
        best = min(self.trials, key=lambda t: t[3]) if self.trials else None
        keys = ("learning_rate", "batch_size", "epoch", "validation_loss")
        return {
            "chosen": dict(zip(keys, best, strict=True)) if best else None,
            "trials": [dict(zip(keys, t, strict=True)) for t in self.trials],
        }

    def predict(self, scenes: Sequence[SceneInputs]) -> np.ndarray:
        if self.module is None:
            raise ValueError("predict before fit")
        return torch.sigmoid(self._logits(self.module, scenes)).cpu().numpy()
