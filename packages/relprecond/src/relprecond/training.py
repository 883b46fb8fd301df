"""The training loop that torch-based precondition models share, and its model selection by k-fold CV.

:class:`TorchEstimator` runs the paper's recipe: Adam, the learning rate decayed by 0.995 after every
epoch, binary cross-entropy on the logit, a grid over learning rates and batch sizes (RN/GNN: {1e-3,
3e-4} x {8}; the 3-D CNN baselines: {1e-3, 1e-4} x {4, 8, 16}). Selection (:meth:`TorchEstimator.select`)
uses only the training split: the grid point and epoch count with the highest mean validation weighted F1
over its folds win (the lower mean loss breaks ties; ``select_by="loss"`` ranks by the loss alone), and
the model is then trained on the whole split for that many epochs. Each step, early stopping, epoch 0
never chosen, and why the score and not the loss: docs/design/benchmark.md ("Selection"). With
``graphs`` (the CNN baselines) each batch shape's step is replayed on CUDA as a CUDA graph
(:mod:`relprecond.graphed`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
import torch
from torch import nn

from relprecond.graphed import GraphedSteps, eager_step, graph_optimizer
from relprecond.inputs import SceneInputs
from relprecond.stats import per_seed_scores

#: What model selection can rank the epochs of the folds by.
SELECTION_CRITERIA = ("weighted_f1", "loss")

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
    #: What selection ranks epochs by: "weighted_f1" (the benchmark's score, the loss breaking ties) or "loss".
    select_by: str = "weighted_f1"

    def __post_init__(self) -> None:
        if self.select_by not in SELECTION_CRITERIA:
            raise ValueError(f"select_by must be one of {', '.join(SELECTION_CRITERIA)}, got {self.select_by!r}")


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


@dataclass(frozen=True)
class FoldCurves:
    """Every fold's validation curves of one grid point: (K, E) loss and weighted F1 after each epoch
    (inf and -inf past the epoch where a fold stopped)."""

    loss: np.ndarray
    weighted_f1: np.ndarray

    @classmethod
    def unreached(cls, folds: int, epochs: int) -> FoldCurves:
        """The curves of ``folds`` folds before any epoch ran."""
        return cls(np.full((folds, epochs), np.inf), np.full((folds, epochs), -np.inf))

    def record(self, fold: int, losses: Sequence[float], scores: Sequence[float]) -> None:
        """Fold ``fold``'s validation loss and weighted F1 after each epoch it ran."""
        self.loss[fold, : len(losses)] = losses
        self.weighted_f1[fold, : len(scores)] = scores

    def choose(self, select_by: str) -> tuple[int, float, float]:
        """(epochs, mean validation loss, mean validation weighted F1) of the epoch count ranked best over
        the folds (an epoch that some fold never reached cannot be chosen)."""
        loss, score = self.loss.mean(axis=0), self.weighted_f1.mean(axis=0)
        if select_by == "loss":
            epoch = int(np.argmin(loss))
        else:
            # Highest mean score; among equal ones the lowest loss, then the fewest epochs (lexsort's last key leads).
            epoch = int(np.lexsort((np.arange(len(loss)), loss, -score))[0])
        return epoch + 1, float(loss[epoch]), float(score[epoch])


def validation_score(truth: np.ndarray, logits: np.ndarray) -> float:
    """The weighted F1 of the (S,) ``logits`` against the (S,) bool ``truth``, thresholded at probability
    0.5 as evaluation thresholds."""
    return float(per_seed_scores(truth, (logits >= 0)[None], "weighted_f1")[0])


def patience_spent(losses: Sequence[float], scores: Sequence[float], options: TrainOptions) -> bool:
    """Whether ``options.patience`` epochs have passed since the best one by the selection's criterion
    (the first of equals)."""
    best = int(np.argmin(losses)) if options.select_by == "loss" else int(np.argmax(scores))
    return len(losses) - 1 - best >= options.patience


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
            with the model (:meth:`state`), one with a ``release()`` method is told when the run's
            training ends (to drop what it kept for the run's batches).
        restore_collate: the arrays of a saved collate -> that collate (with ``prepare``).
        graphs: on CUDA, replay each batch shape's training step as a CUDA graph
            (:class:`relprecond.graphed.GraphedSteps`; for modules of one tensor input whose forward neither
            reads the host nor changes shape); otherwise each step runs as written, as on the CPU.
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
        graphs: bool = False,
    ) -> None:
        if collate is None and prepare is None:
            raise ValueError("a TorchEstimator needs collate or prepare")
        self.build, self.options, self.seed, self.device, self.graphs = build, options, seed, device, graphs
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
    ) -> tuple[nn.Module, Collate, tuple[list[float], list[float]]]:
        """Train for ``epochs`` (with a validation part: until ``patience`` epochs after its best epoch by
        the selection's criterion); returns the module, its collate and the validation loss and weighted F1
        after every epoch run."""
        torch.manual_seed(self.seed)
        rng = np.random.default_rng(self.seed)
        collate = self.prepare(train)
        assert collate is not None, "__init__ was given a collate or a prepare"
        module = self.build().to(self.device)
        if self.graphs and torch.device(self.device).type == "cuda":
            optimizer = graph_optimizer(module, rate)
            step: Callable[[Any, torch.Tensor], None] = GraphedSteps(module, optimizer)
        else:
            # Fused: one pass over each parameter (the CNNs' tens of millions of weights spent more time in the
            # unfused formulas than in their backward pass on a CPU); the stacked trainer steps the same way.
            optimizer = torch.optim.Adam(module.parameters(), lr=rate, fused=True)
            step = partial(eager_step, module, optimizer)
        schedule = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=self.options.lr_decay)
        target_of = torch.as_tensor(labels, dtype=torch.float32, device=self.device)
        if len(validation):
            validation_truth = np.asarray(validation_labels, bool)
            validation_target = torch.as_tensor(validation_truth, dtype=torch.float32, device=self.device)
        losses: list[float] = []
        scores: list[float] = []
        for _ in range(epochs):
            module.train()
            order = rng.permutation(len(train))
            for start in range(0, len(order), batch_size):
                chosen = order[start : start + batch_size]
                step(collate([train[i] for i in chosen], self.device), target_of[chosen])
            schedule.step()
            if len(validation):
                logits = self._logits(module, collate, validation)
                losses.append(float(nn.functional.binary_cross_entropy_with_logits(logits, validation_target)))
                scores.append(validation_score(validation_truth, logits.cpu().numpy()))
                if patience_spent(losses, scores, self.options):
                    break
        # No gradient kept: a replayed step's live in its graph's memory, which they would keep from the card.
        optimizer.zero_grad(set_to_none=True)
        release = getattr(collate, "release", None)
        if callable(release):
            release()
        return module, collate, (losses, scores)

    def _fold_curves(
        self, train: Sequence[SceneInputs], labels: np.ndarray, folds: Sequence[tuple[np.ndarray, np.ndarray]]
    ) -> list[tuple[float, int, FoldCurves]]:
        """(learning rate, batch size, every fold's validation curves) of every grid point."""
        points = []
        for rate in self.options.learning_rates:
            for batch_size in self.options.batch_sizes:
                curves = FoldCurves.unreached(len(folds), self.options.epochs)
                for k, (rows, held) in enumerate(folds):
                    _, _, (losses, scores) = self._train(
                        rate, batch_size, [train[i] for i in rows], labels[rows], self.options.epochs,
                        [train[i] for i in held], labels[held],
                    )  # fmt: skip
                    curves.record(k, losses, scores)
                points.append((rate, batch_size, curves))
        return points

    def select(
        self, train: Sequence[SceneInputs], labels: np.ndarray, folds: Sequence[tuple[np.ndarray, np.ndarray]]
    ) -> dict[str, Any]:
        """Choose the grid point and epoch count by cross-validation over ``folds`` (rows of ``train``);
        keeps and returns the choice (JSON-compatible)."""
        labels = np.asarray(labels, bool)
        trials = []
        for rate, batch_size, curves in self._fold_curves(train, labels, folds):
            epochs, loss, score = curves.choose(self.options.select_by)
            trials.append(
                {"learning_rate": rate, "batch_size": batch_size, "epochs": epochs, "cv_loss": loss, "cv_weighted_f1": score}
            )
        best = self.best_trial(trials)
        self.choice = {**best, "folds": len(folds), "trials": trials}
        return self.choice

    def best_trial(self, trials: Sequence[dict[str, Any]]) -> dict[str, Any]:
        """The grid point ranked best by the options' criterion (the first of equals)."""
        if self.options.select_by == "loss":
            return min(trials, key=lambda t: t["cv_loss"])
        return min(trials, key=lambda t: (-t["cv_weighted_f1"], t["cv_loss"]))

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
