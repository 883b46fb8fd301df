"""M models of one architecture trained together: the shared loop's recipe on stacked parameters.

Each model keeps its own initialisation, batch order, learning rate, training and validation rows and
patience, exactly as :meth:`relprecond.training.TorchEstimator._train` gives them one at a time; every
step runs one forward and backward pass for all M, on CUDA as the replay of one CUDA graph
(docs/design/preconditions.md, "The stacked trainer").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn
from torch.optim.adam import adam

from relprecond.graphed import warm_up_aside
from relprecond.inputs import SceneInputs
from relprecond.training import Collate, FoldCurves, TorchEstimator, TrainOptions, patience_spent, validation_score


class Stack(Protocol):
    """M models on a fixed list of scenes: ``parameters.flat`` (M, P) the leaf tensor of their weights."""

    parameters: Any

    def widths(self, index: np.ndarray, mask: np.ndarray | None) -> tuple[int, int]:
        """The packing widths of the batch ``index`` (M, B) (``mask`` its real scenes), sized on the host."""
        ...

    def widest(self, size: int) -> tuple[int, int]:
        """Packing widths that hold any batch of ``size`` distinct scenes."""
        ...

    def logits(self, index: torch.Tensor, mask: torch.Tensor | None = None, *, widths: tuple[int, int]) -> torch.Tensor:
        """(M, B) logits of the scenes ``index`` (M, B), model m's batch in row m (``mask`` (M, B) its real
        ones), packed at ``widths``."""
        ...


#: (modules, their collates, the scenes, device) -> the stack of the modules on those scenes.
StackBuilder = Callable[[Sequence[nn.Module], Sequence[Collate], Sequence[SceneInputs], str], Stack]


class StackedAdam:
    """torch.optim.Adam (betas 0.9, 0.999, eps 1e-8, no weight decay) on the rows of a (M, P) tensor, each
    row with its own learning rate and step count; a row left out of a step keeps its weights and moments.

    Each row steps by torch's fused Adam (one pass over the row, where the unfused formulas take about
    nine), the rows of one learning rate in one call.
    """

    BETAS = (0.9, 0.999)
    EPS = 1e-8

    def __init__(self, flat: torch.Tensor) -> None:
        self.flat = flat
        self.exp_avg, self.exp_avg_sq = torch.zeros_like(flat), torch.zeros_like(flat)
        self._step_counts = [torch.zeros((), dtype=torch.float32, device=flat.device) for _ in range(len(flat))]

    @property
    def steps(self) -> np.ndarray:
        """(M,) the steps each row has taken (the counts the fused Adam keeps)."""
        return np.array([int(count) for count in self._step_counts], np.int64)

    def step(self, rates: np.ndarray, active: np.ndarray) -> None:
        """One step of the rows ``active`` (M,) bool at learning rates ``rates`` (M,)."""
        grad = self.flat.grad
        assert grad is not None, "step after backward"
        weights = self.flat.detach()
        for rate in np.unique(rates[active]):
            rows = np.flatnonzero(active & (rates == rate))
            adam(
                [weights[m] for m in rows], [grad[m] for m in rows], [self.exp_avg[m] for m in rows],
                [self.exp_avg_sq[m] for m in rows], [], [self._step_counts[m] for m in rows], fused=True,
                amsgrad=False, beta1=self.BETAS[0], beta2=self.BETAS[1], lr=float(rate), weight_decay=0.0, eps=self.EPS,
                maximize=False,
            )  # fmt: skip


class MaskedAdam:
    """:class:`StackedAdam`'s arithmetic (torch's Adam formulas) in whole-tensor operations on device
    values: every row of the (M, P) ``flat`` steps at once, a row not ``active`` keeping its weights,
    moments and count. Nothing goes to the host or changes shape, so a CUDA graph can hold the step."""

    def __init__(self, flat: torch.Tensor) -> None:
        self.flat = flat
        self.exp_avg, self.exp_avg_sq = torch.zeros_like(flat), torch.zeros_like(flat)
        self.counts = torch.zeros(len(flat), dtype=torch.float32, device=flat.device)

    @property
    def steps(self) -> np.ndarray:
        """(M,) the steps each row has taken."""
        return self.counts.cpu().numpy().astype(np.int64)

    def step(self, grad: torch.Tensor, rates: torch.Tensor, active: torch.Tensor) -> None:
        """One step of the rows ``active`` (M,) bool at learning rates ``rates`` (M,), ``grad`` (M, P)."""
        beta1, beta2 = StackedAdam.BETAS
        with torch.no_grad():
            self.counts.add_(active.to(self.counts.dtype))
            rows = active[:, None]
            self.exp_avg.copy_(torch.where(rows, self.exp_avg.lerp(grad, 1 - beta1), self.exp_avg))
            self.exp_avg_sq.copy_(torch.where(rows, self.exp_avg_sq * beta2 + (1 - beta2) * grad * grad, self.exp_avg_sq))
            count = self.counts.clamp(min=1.0)[:, None]  # a row that never stepped: any finite value
            step_size = rates[:, None] / (1 - torch.pow(beta1, count))
            denom = self.exp_avg_sq.sqrt() / torch.sqrt(1 - torch.pow(beta2, count)) + StackedAdam.EPS
            self.flat.sub_(torch.where(rows, step_size * self.exp_avg / denom, 0.0))


def _padded_on_host(batches: Sequence[np.ndarray], width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(index (M, B), mask (M, B)) of M row lists (B ``width``, or the longest; padded with row 0, masked out)."""
    width = max(1, *(len(b) for b in batches)) if width is None else width
    index, mask = np.zeros((len(batches), width), np.int64), np.zeros((len(batches), width), bool)
    for m, rows in enumerate(batches):
        index[m, : len(rows)], mask[m, : len(rows)] = rows, True
    return index, mask


@dataclass(frozen=True)
class _Step:
    """The batches of M models at one step: ``index`` and ``mask`` (M, B) on the device and on the host
    (``host_index``, ``host_mask``)."""

    index: torch.Tensor
    mask: torch.Tensor
    host_index: np.ndarray
    host_mask: np.ndarray

    @property
    def active(self) -> np.ndarray:
        """(M,) the models with a batch at this step."""
        return np.asarray(self.host_mask.any(axis=1))

    def logits(self, stack: Stack) -> torch.Tensor:
        """(M, B) the stack's logits of these batches."""
        return stack.logits(self.index, self.mask, widths=stack.widths(self.host_index, self.host_mask))


def _steps(batches: Sequence[Sequence[np.ndarray]], device: str, *, width: int | None = None) -> list[_Step]:
    """Every step of an epoch whose model m takes the batches ``batches[m]``, each as
    :func:`_padded_on_host` pads it (to ``width`` scenes), all sent to the device in one copy (a copy
    from the host waits for the device, so one per step would leave it idle between steps)."""
    empty = np.zeros(0, np.int64)
    steps = max(len(b) for b in batches)
    hosts = [_padded_on_host([b[step] if step < len(b) else empty for b in batches], width) for step in range(steps)]
    indices = torch.as_tensor(np.concatenate([index.ravel() for index, _ in hosts]), device=device)
    masks = torch.as_tensor(np.concatenate([mask.ravel() for _, mask in hosts]), device=device)
    out: list[_Step] = []
    offset = 0
    for index, mask in hosts:
        size = index.size
        on_device = indices[offset : offset + size].view(index.shape), masks[offset : offset + size].view(mask.shape)
        out.append(_Step(*on_device, index, mask))
        offset += size
    return out


def _mean_losses(logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(M,) each model's mean binary cross-entropy over its real scenes (mask (M, B))."""
    losses = nn.functional.binary_cross_entropy_with_logits(logits.float(), targets, reduction="none")
    return torch.where(mask, losses, 0.0).sum(dim=1) / mask.sum(dim=1).clamp(min=1)


class TightStep:
    """One training step of a stack's M models packed as tight as the step's batches allow (on the CPU no
    arithmetic is spent on padding), stepped by :class:`StackedAdam`."""

    #: Steps are padded to their longest batch, not to a fixed number of scenes.
    width = None

    def __init__(self, stack: Stack, targets: torch.Tensor) -> None:
        self.stack, self.targets = stack, targets
        self.optimizer = StackedAdam(stack.parameters.flat)
        self.rates = np.zeros(0)

    def set_rates(self, rates: np.ndarray) -> None:
        """The M models' learning rates from the next step on."""
        self.rates = rates

    def __call__(self, step: _Step) -> None:
        """One step on ``step``'s batches."""
        losses = _mean_losses(step.logits(self.stack), self.targets[step.index], step.mask)
        flat = self.stack.parameters.flat
        flat.grad = None
        losses.sum().backward()  # the models share no weight: each gets its own loss's gradient
        self.optimizer.step(self.rates, step.active)


class StaticStep:
    """One training step of a stack's M models on inputs of one shape: (M, ``size``) scenes packed at the
    stack's widest widths, stepped by :class:`MaskedAdam`. With ``graph`` (CUDA) the step is recorded once
    as a CUDA graph and replayed: it is some 500 small kernels, whose launches, not their arithmetic, set
    a cell's time on a GPU. Without, it runs as it is (the same arithmetic, which the tests check on the CPU).
    """

    #: Runs before the recording, as torch.cuda.graphs asks (they leave everything as it is: see _recorded).
    WARMUP = 3

    def __init__(self, stack: Stack, targets: torch.Tensor, size: int, *, graph: bool) -> None:
        flat = stack.parameters.flat
        self.stack, self.targets, self.width, self.widths = stack, targets, size, stack.widest(size)
        self.optimizer = MaskedAdam(flat)
        self.index = torch.zeros((len(flat), size), dtype=torch.int64, device=flat.device)
        self.mask = torch.zeros((len(flat), size), dtype=torch.bool, device=flat.device)
        self.rates = torch.zeros(len(flat), dtype=torch.float32, device=flat.device)
        self.graph = self._recorded() if graph else None

    def _run(self) -> None:
        logits = self.stack.logits(self.index, self.mask, widths=self.widths)
        losses = _mean_losses(logits, self.targets[self.index], self.mask)
        (grad,) = torch.autograd.grad(losses.sum(), self.stack.parameters.flat)
        self.optimizer.step(grad, self.rates, self.mask.any(dim=1))

    def _warm_up(self) -> None:
        for _ in range(self.WARMUP):
            self._run()

    def _recorded(self) -> torch.cuda.CUDAGraph:
        # Every batch masked out, so that the warm-up's steps leave weights, moments and counts alone.
        self.mask.zero_()
        warm_up_aside(torch.cuda.Stream(self.index.device), self._warm_up)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            self._run()
        return graph

    def set_rates(self, rates: np.ndarray) -> None:
        """The M models' learning rates from the next step on."""
        self.rates.copy_(torch.as_tensor(rates, dtype=torch.float32))

    def __call__(self, step: _Step) -> None:
        """One step on ``step``'s batches (padded to ``size`` scenes, each batch of distinct scenes)."""
        # Checked on the host: a batch wider than the widths would fail as a device-side assert in the replay.
        if not np.less_equal(self.stack.widths(step.host_index, step.host_mask), self.widths).all():
            raise ValueError(f"a batch needs more than the static step's widths {self.widths}: are its scenes distinct?")
        self.index.copy_(step.index)
        self.mask.copy_(step.mask)
        if self.graph is None:
            self._run()
        else:
            self.graph.replay()


@dataclass(frozen=True, kw_only=True)
class StackedRun:
    """What each of M models trains on: ``rows`` and ``validation`` (row indices into the stack's scenes),
    ``seeds`` (its batch order), ``rates`` (initial learning rates), ``batch_sizes``, ``epochs`` (M,)."""

    rows: Sequence[np.ndarray]
    validation: Sequence[np.ndarray] | None
    seeds: Sequence[int]
    rates: Sequence[float]
    batch_sizes: Sequence[int]
    epochs: Sequence[int]


def train_stacked(
    stack: Stack, labels: np.ndarray, run: StackedRun, options: TrainOptions, device: str, *, static: bool | None = None
) -> list[tuple[list[float], list[float]]]:
    """Train the stack's M models (``labels`` (S,) of its scenes); returns every model's validation loss
    and weighted F1 after each of its epochs (empty without validation rows), as ``TorchEstimator._train``
    does (its patience counted from the best of the selection's criterion). ``static`` (default: on CUDA)
    steps by :class:`StaticStep`, a CUDA graph on CUDA; otherwise each step is packed as tight as its
    batches allow and stepped by :class:`StackedAdam`."""
    count = len(run.rows)
    static = device.startswith("cuda") if static is None else static
    generators = [np.random.default_rng(seed) for seed in run.seeds]
    rates = np.array(run.rates, np.float64)
    targets = torch.as_tensor(labels, dtype=torch.float32, device=device)
    stepper: TightStep | StaticStep = (
        StaticStep(stack, targets, max(run.batch_sizes), graph=device.startswith("cuda")) if static else TightStep(stack, targets)
    )
    truth = np.asarray(labels, bool)
    training = np.ones(count, bool)
    curves: list[tuple[list[float], list[float]]] = [([], []) for _ in range(count)]
    if run.validation is not None:
        (validation,) = _steps([[np.asarray(rows)] for rows in run.validation], device)
    for epoch in range(max(run.epochs)):
        training &= epoch < np.asarray(run.epochs)
        if not training.any():
            break
        batches: list[list[np.ndarray]] = [[] for _ in range(count)]
        for m in np.flatnonzero(training).tolist():
            order = run.rows[m][generators[m].permutation(len(run.rows[m]))]
            batches[m] = [order[i : i + run.batch_sizes[m]] for i in range(0, len(order), run.batch_sizes[m])]
        stepper.set_rates(rates)
        for step in _steps(batches, device, width=stepper.width):
            stepper(step)
        rates = np.where(training, rates * options.lr_decay, rates)
        if run.validation is None:
            continue
        with torch.no_grad():
            logits = validation.logits(stack)
            held_losses = _mean_losses(logits, targets[validation.index], validation.mask).cpu().numpy()
        scores = logits.float().cpu().numpy()
        for m in np.flatnonzero(training).tolist():
            held = run.validation[m]
            curves[m][0].append(float(held_losses[m]))
            curves[m][1].append(validation_score(truth[held], scores[m, : len(held)]))
            if patience_spent(*curves[m], options):
                training[m] = False
    return curves


class StackedEstimator(TorchEstimator):
    """A :class:`TorchEstimator` whose selection trains every (grid point, fold) model as one stack and
    whose seeds train together (:meth:`fit_together`); its fitted modules, ``predict``, ``state`` and
    ``restore`` are the shared loop's.

    Args:
        stack: (modules, their collates, scenes, device) -> the stack of those modules on the scenes.
        (the others): as :class:`TorchEstimator` (``prepare`` required).
    """

    def __init__(self, build: Callable[[], nn.Module], options: TrainOptions, *, stack: StackBuilder, seed: int,
                 device: str = "cpu", prepare: Callable[[Sequence[SceneInputs]], Collate],
                 restore_collate: Callable[[dict[str, np.ndarray]], Collate]) -> None:  # fmt: skip
        super().__init__(build, None, options, seed=seed, device=device, prepare=prepare, restore_collate=restore_collate)
        self.stack = stack

    def _prepared(self, scenes: Sequence[SceneInputs]) -> Collate:
        """The collate function of a run that trains on ``scenes``."""
        collate = self.prepare(scenes)
        assert collate is not None, "a StackedEstimator is given a prepare"
        return collate

    def _built(self) -> nn.Module:
        torch.manual_seed(self.seed)
        return self.build().to(self.device)

    def _fold_curves(
        self, train: Sequence[SceneInputs], labels: np.ndarray, folds: Sequence[tuple[np.ndarray, np.ndarray]]
    ) -> list[tuple[float, int, FoldCurves]]:
        points = [(rate, size) for rate in self.options.learning_rates for size in self.options.batch_sizes]
        models = [(rate, size, rows, held) for rate, size in points for rows, held in folds]
        modules = [self._built() for _ in models]
        collates = [self._prepared([train[i] for i in rows]) for _, _, rows, _ in models]
        run = StackedRun(
            rows=[np.asarray(rows) for *_, rows, _ in models],
            validation=[np.asarray(held) for *_, held in models],
            seeds=[self.seed] * len(models),
            rates=[rate for rate, *_ in models],
            batch_sizes=[size for _, size, *_ in models],
            epochs=[self.options.epochs] * len(models),
        )
        stack = self.stack(modules, collates, train, self.device)
        curves = iter(train_stacked(stack, labels, run, self.options, self.device))
        result = []
        for rate, size in points:
            point = FoldCurves.unreached(len(folds), self.options.epochs)
            for k in range(len(folds)):
                point.record(k, *next(curves))
            result.append((rate, size, point))
        return result

    def fit_together(self, estimators: Sequence[StackedEstimator], train: Sequence[SceneInputs], labels: np.ndarray) -> None:
        """Fit ``estimators`` (of this factory, each with its seed and choice: selected here by k-fold CV
        of ``train`` where none was adopted) on ``train`` at once."""
        labels = np.asarray(labels, bool)
        choices = [estimator.chosen(train, labels) for estimator in estimators]
        modules = [estimator._built() for estimator in estimators]
        collate = self._prepared(train)
        everything = np.arange(len(train))
        run = StackedRun(
            rows=[everything] * len(estimators),
            validation=None,
            seeds=[estimator.seed for estimator in estimators],
            rates=[choice["learning_rate"] for choice in choices],
            batch_sizes=[choice["batch_size"] for choice in choices],
            epochs=[choice["epochs"] for choice in choices],
        )
        stack = self.stack(modules, [collate] * len(estimators), train, self.device)
        train_stacked(stack, labels, run, self.options, self.device)
        for slot, (estimator, module) in enumerate(zip(estimators, modules, strict=True)):
            module.load_state_dict(stack.parameters.state_dict(slot))
            estimator.module, estimator.collate = module, collate

    def fit(
        self, train: Sequence[SceneInputs], labels: np.ndarray, validation: Sequence[SceneInputs], validation_labels: np.ndarray
    ) -> None:
        """Train on ``train`` and ``validation`` together, as one stack of one model."""
        self.fit_together(
            [self], [*train, *validation], np.concatenate([np.asarray(labels, bool), np.asarray(validation_labels, bool)])
        )
