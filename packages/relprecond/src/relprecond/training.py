"""The training loop that torch-based precondition models share, and its model selection by k-fold CV.

:class:`TorchEstimator` runs the paper's recipe: Adam, the learning rate decayed by 0.995 after every
epoch, binary cross-entropy on the logit, a grid over learning rates and batch sizes (RN/GNN: {1e-3,
3e-4} x {8}; the 3-D CNN baselines: {1e-3, 1e-4} x {4, 8, 16}). Selection (:meth:`TorchEstimator.select`)
uses only the training split: every grid point is trained on each fold's training rows, its validation
loss read after every epoch (a fold stops ``patience`` epochs after its best), and the grid point and
epoch count with the lowest mean validation loss over the folds win (never epoch 0, the untrained
model). The model is then trained on the whole training split for that many epochs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from relprecond.inputs import SceneInputs

#: A batch function: (scenes, device) -> the module's batch.
Collate = Callable[[Sequence[SceneInputs], str], Any]


@dataclass(frozen=True)
class TrainOptions:
    """The grid and the schedule (see the module docstring)."""

    learning_rates: tuple[float, ...] = (1e-3, 3e-4)
    batch_sizes: tuple[int, ...] = (8,)
    epochs: int = 200
    patience: int = 40
    lr_decay: float = 0.995
    folds: int = 5


@dataclass(frozen=True, kw_only=True)
class ScaledOptions:
    """A model's training options at each scale of :class:`relprecond.plugins.ModelContext`: "paper" (the
    paper's), "quick" (fewer epochs, for CPUs) and "demo" (a few epochs: shows the pipeline)."""

    paper: TrainOptions
    quick: TrainOptions
    demo: TrainOptions

    def at(self, scale: str) -> TrainOptions:
        """The options at ``scale`` (any other than "paper" or "quick" is "demo")."""
        return {"paper": self.paper, "quick": self.quick}.get(scale, self.demo)


def selection_folds(labels: np.ndarray, folds: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Stratified k-fold (training rows, validation rows) of ``labels``: each class's rows shuffled and
    dealt in turn to the folds (``folds`` is lowered to the number of rows when there are fewer)."""
    labels = np.asarray(labels, bool)
    if len(labels) < 2:
        raise ValueError(f"model selection needs at least 2 training scenes, got {len(labels)}")
    folds = max(2, min(folds, len(labels)))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    fold_of = np.zeros(len(labels), dtype=np.int64)
    start = 0
    for value in (False, True):
        rows = rng.permutation(np.flatnonzero(labels == value))
        fold_of[rows] = (start + np.arange(len(rows))) % folds
        start += len(rows)
    everything = np.arange(len(labels))
    return [(everything[fold_of != k], everything[fold_of == k]) for k in range(folds) if (fold_of == k).any()]


class TorchEstimator:
    """An :class:`relprecond.plugins.Estimator` of a torch module trained by the shared loop.

    Args:
        build: a fresh module (called once per training run, under the run's seed); ``module(batch)``
            returns (B,) logits.
        collate: (scenes, device) -> the module's batch; or, with ``prepare``, made by it.
        options: the grid and the schedule.
        seed: the run's seed; device: torch device.
        prepare: training scenes -> the collate function of a run that trains on them (to standardise
            inputs on the training scenes only); a collate with an ``arrays()`` method has them saved
            with the model (:meth:`state`).
        restore_collate: the arrays of a saved collate -> that collate (with ``prepare``).
    """

    def __init__(
        self,
        build: Callable[[], nn.Module],
        collate: Collate | None,
        options: TrainOptions,
        *,
        seed: int,
        device: str = "cpu",
        prepare: Callable[[Sequence[SceneInputs]], Collate] | None = None,
        restore_collate: Callable[[dict[str, np.ndarray]], Collate] | None = None,
    ) -> None:
        if collate is None and prepare is None:
            raise ValueError("a TorchEstimator needs collate or prepare")
        self.build, self.options, self.seed, self.device = build, options, seed, device
        self.prepare = prepare if prepare is not None else (lambda scenes: collate)
        self.restore_collate = restore_collate if restore_collate is not None else (lambda arrays: collate)
        self.module: nn.Module | None = None
        self.collate: Collate | None = None
        #: The selection's choice (learning rate, batch size, epochs, cross-validated loss, every trial).
        self.choice: dict[str, Any] | None = None

    #: Scenes per forward pass when evaluating (bounds the memory of the grid models).
    CHUNK = 16

    def _logits(self, module: nn.Module, collate: Collate, scenes: Sequence[SceneInputs], chunk: int = CHUNK) -> torch.Tensor:
        module.eval()
        with torch.no_grad():
            parts = [module(collate(scenes[i : i + chunk], self.device)).float() for i in range(0, len(scenes), chunk)]
        return torch.cat(parts)

    def _train(
        self,
        rate: float,
        batch_size: int,
        train: Sequence[SceneInputs],
        labels: np.ndarray,
        epochs: int,
        validation: Sequence[SceneInputs] = (),
        validation_labels: np.ndarray | None = None,
    ) -> tuple[nn.Module, Collate, list[float]]:
        """Train for ``epochs`` (with a validation part: until ``patience`` epochs after its best loss);
        returns the module, its collate and the validation loss after every epoch run."""
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        collate = self.prepare(train)
        assert collate is not None, "__init__ was given a collate or a prepare"
        module = self.build().to(self.device)
        optimizer = torch.optim.Adam(module.parameters(), lr=rate)
        schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=self.options.lr_decay)
        target_of = torch.as_tensor(labels, dtype=torch.float32, device=self.device)
        if len(validation):
            validation_target = torch.as_tensor(validation_labels, dtype=torch.float32, device=self.device)
        curve: list[float] = []
        for _ in range(epochs):
            module.train()
            order = rng.permutation(len(train))
            for start in range(0, len(order), batch_size):
                chosen = order[start : start + batch_size]
                logits = module(collate([train[i] for i in chosen], self.device))
                loss = nn.functional.binary_cross_entropy_with_logits(logits.float(), target_of[chosen])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
            schedule.step()
            if len(validation):
                logits = self._logits(module, collate, validation)
                curve.append(float(nn.functional.binary_cross_entropy_with_logits(logits, validation_target)))
                if len(curve) - 1 - int(np.argmin(curve)) >= self.options.patience:
                    break
        return module, collate, curve

    def _fold_curves(
        self, train: Sequence[SceneInputs], labels: np.ndarray, folds: Sequence[tuple[np.ndarray, np.ndarray]]
    ) -> list[tuple[float, int, list[list[float]]]]:
        """(learning rate, batch size, every fold's validation curve) of every grid point."""
        points = []
        for rate in self.options.learning_rates:
            for batch_size in self.options.batch_sizes:
                curves = []
                for rows, held in folds:
                    _, _, curve = self._train(
                        rate, batch_size, [train[i] for i in rows], labels[rows], self.options.epochs,
                        [train[i] for i in held], labels[held],
                    )  # fmt: skip
                    curves.append(curve)
                points.append((rate, batch_size, curves))
        return points

    def select(
        self, train: Sequence[SceneInputs], labels: np.ndarray, folds: Sequence[tuple[np.ndarray, np.ndarray]]
    ) -> dict[str, Any]:
        """Choose the grid point and epoch count by cross-validation over ``folds`` (rows of ``train``);
        keeps and returns the choice (JSON-compatible)."""
        labels = np.asarray(labels, bool)
        trials = []
        for rate, batch_size, fold_curves in self._fold_curves(train, labels, folds):
            curves = np.full((len(folds), self.options.epochs), np.inf)
            for k, curve in enumerate(fold_curves):
                curves[k, : len(curve)] = curve
            # An epoch that some fold never reached (it stopped earlier) cannot be chosen.
            mean = curves.mean(axis=0)
            epoch = int(np.argmin(mean))
            trials.append({"learning_rate": rate, "batch_size": batch_size, "epochs": epoch + 1, "cv_loss": float(mean[epoch])})
        best = min(trials, key=lambda t: t["cv_loss"])
        self.choice = {**best, "folds": len(folds), "trials": trials}
        return self.choice

    def adopt(self, choice: dict[str, Any]) -> None:
        """Use a choice made by :meth:`select` (of another seed's estimator of the same model)."""
        self.choice = choice

    def chosen(self, train: Sequence[SceneInputs], labels: np.ndarray) -> dict[str, Any]:
        """The adopted choice, else the one :meth:`select` makes by k-fold CV of ``train`` under this seed."""
        if self.choice is None:
            self.select(train, labels, selection_folds(labels, self.options.folds, self.seed))
        assert self.choice is not None
        return self.choice

    def fit(
        self, train: Sequence[SceneInputs], labels: np.ndarray, validation: Sequence[SceneInputs], validation_labels: np.ndarray
    ) -> None:
        """Train on ``train`` and ``validation`` together with the choice (selected here by k-fold CV of
        them when none was adopted)."""
        scenes = [*train, *validation]
        labels = np.concatenate([np.asarray(labels, bool), np.asarray(validation_labels, bool)])
        choice = self.chosen(scenes, labels)
        self.module, self.collate, _ = self._train(
            choice["learning_rate"], choice["batch_size"], scenes, labels, choice["epochs"]
        )

    def report(self) -> dict[str, Any]:
        """The selection's choice and every grid point's cross-validated loss."""
        return {"chosen": self.choice}

    def state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """({"choice": the selection's choice}, the module's weights as ``module.<name>`` and the
        collate's arrays as ``inputs.<name>``)."""
        if self.module is None or self.collate is None:
            raise ValueError("state before fit")
        arrays = {f"module.{k}": v.detach().cpu().numpy() for k, v in self.module.state_dict().items()}
        saved_inputs = getattr(self.collate, "arrays", None)
        if callable(saved_inputs):
            arrays.update({f"inputs.{k}": v for k, v in saved_inputs().items()})
        return {"choice": self.choice}, arrays

    def restore(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        """The fitted model of a :meth:`state`; raises ``ValueError`` if its weights do not fit the module."""
        self.choice = meta.get("choice")
        module = self.build()
        weights = {k.removeprefix("module."): torch.from_numpy(v) for k, v in arrays.items() if k.startswith("module.")}
        try:
            module.load_state_dict(weights, strict=True)
        except RuntimeError as error:
            # torch's first line only names the module; the next ones say what does not fit.
            reason = " ".join(line.strip() for line in str(error).splitlines()[1:]) or str(error)
            raise ValueError(f"the saved weights do not fit the model: {reason[:200]}") from None
        self.module = module.to(self.device)
        self.collate = self.restore_collate({k.removeprefix("inputs."): v for k, v in arrays.items() if k.startswith("inputs.")})

    def predict(self, scenes: Sequence[SceneInputs]) -> np.ndarray:
        """(N,) probabilities, each scene in a batch of its own: a scene's probability does not depend on
        the scenes predicted with it (batched matrix products round differently), so that a saved model
        predicts a scene bit for bit as its evaluation did."""
        if self.module is None or self.collate is None:
            raise ValueError("predict before fit")
        if not scenes:
            return np.zeros(0)
        return torch.sigmoid(self._logits(self.module, self.collate, scenes, chunk=1)).cpu().numpy()
