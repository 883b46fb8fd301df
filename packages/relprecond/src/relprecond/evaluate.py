"""``relprecond eval``: train a plugin's model on a split's training scenes and score it on its test scenes.

Selection reads the training split only (stratified k-fold, once per cell); every seed then trains on the
whole training split and is scored with F1 and weighted F1 (mean, std over seeds, 95 % bootstrap CI). The
result keeps every prediction, the config, the versions and the fingerprints of the task file, the
encoder and the model's settings;
``--test-task`` tests on another task file. The protocol: docs/design/benchmark.md.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable, Hashable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from relprecond.config import DEFAULT_ENCODER, ENCODER_VARIABLE, RESULT_FORMAT, EvalConfig
from relprecond.inputs import ENCODER_INPUTS, Encoder, SceneInputs, build_inputs, cached_relations, file_digest
from relprecond.plugins import JointEstimator, ModelContext, PluginRegistry, RegisteredModel, SelectingEstimator, load_registry
from relprecond.schema import TASK_FORMAT, TaskScene
from relprecond.splits import Split, split_named
from relprecond.stats import METRICS, bootstrap_interval, f1_scores
from relprecond.tasks import task_generator
from relprecond.training import selection_folds
from relsim.files import replace_when_complete
from relsim.provenance import package_versions, source_revision

#: A scene is predicted to satisfy the precondition where the model's probability is at least this.
THRESHOLD = 0.5
#: The fields of an :class:`EvalConfig` that choose the scenes a cell tests on, not how it trains.
_TEST_FIELDS = frozenset({"split", "test_task", "test_part"})


def resolve_encoder(path: Path | None) -> Path:
    """The encoder checkpoint: ``path``, else $RELPRECOND_ENCODER, else runs/encoder/checkpoint.pt."""
    candidates = [path] if path is not None else [Path(p) for p in [os.environ.get(ENCODER_VARIABLE)] if p] + [DEFAULT_ENCODER]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    tried = ", ".join(str(c) for c in candidates)
    raise ValueError(
        f"no encoder checkpoint: tried {tried}; pass --encoder, set {ENCODER_VARIABLE}, or train one with "
        f"`relembed train --out {DEFAULT_ENCODER.parent}`"
    )


def read_task_file(path: Path) -> tuple[dict[str, str], list[TaskScene]]:
    """(metadata, scenes) of a task dataset; a damaged file is refused (an evaluation needs every scene)."""
    from relsim.datasets.format import DatasetRecoveredWarning
    from relsim.datasets.shards import open_dataset

    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetRecoveredWarning)
        try:
            with open_dataset(path, format=TASK_FORMAT) as reader:
                return dict(reader.metadata), list(reader)
        except DatasetRecoveredWarning as warning:
            raise ValueError(f"{warning}; an evaluation needs every scene: repair it first") from None


@dataclass
class Cell:
    """What one evaluation (or ``relprecond train``) reads: the model, the task file's split, the encoder.

    Attributes:
        model: the registered model; task: the task kind; split: the split; label_names: the task's labels.
        metadata: the task file's metadata; scenes: all its scenes; train, test: the split's scenes.
        task_digest: the task file's SHA-256; encoder: the relation encoder (None if the model reads no relations).
        relations: the relations of the task file's scenes (:func:`relprecond.inputs.cached_relations`), or None.
        test_file: with a test task, (its scenes, the scenes to test, its SHA-256).
    """

    model: RegisteredModel
    task: str
    split: Split
    label_names: tuple[str, ...]
    metadata: dict[str, str]
    scenes: list[TaskScene]
    train: list[TaskScene]
    test: list[TaskScene]
    task_digest: str
    encoder: Encoder | None = None
    relations: dict[int, tuple[np.ndarray, np.ndarray]] | None = None
    test_file: tuple[list[TaskScene], list[TaskScene], str] | None = None

    def inputs(self, scenes: Sequence[TaskScene], config: EvalConfig, relations: dict | None = None) -> list[SceneInputs]:
        """The model's inputs of ``scenes`` (relations: ``relations``, else the cell's own)."""
        relations = relations if relations is not None else self.relations
        return build_inputs(scenes, self.model.consumes, self.label_names, relations=relations, grid_pool=config.grid_pool)

    def contexts(self, config: EvalConfig, grid_channels: int | None) -> list[ModelContext]:
        """The model context of every seed."""
        size = self.encoder.embedding_size if self.encoder is not None else None
        return [
            ModelContext(self.task, self.label_names, size, grid_channels, seed, config.device, config.scale, config.readout)
            for seed in config.seeds
        ]


def task_of(metadata: dict[str, str], path: Path) -> str:
    """The task kind of a task file's metadata."""
    try:
        return str(json.loads(metadata["config"])["task"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path} is a relprecond task file without its task in the metadata: make it again") from None


def open_cell(
    config: EvalConfig,
    *,
    registry: PluginRegistry | None = None,
    progress: bool = False,
    needs_test: bool = True,
    check: Callable[[Cell], None] | None = None,
) -> Cell:
    """Read the task file and the split of ``config`` (and the test task's scenes), load the encoder and
    the relations the model reads (``needs_test``: refuse a file without test scenes of the split, unless
    ``config.test_task`` has them; ``check``: called with the cell before any relation is computed).
    Every refusal comes before anything is computed or written."""
    registry = registry if registry is not None else load_registry()
    model = registry.get(config.plugin)
    metadata, scenes = read_task_file(config.task_file)
    task = task_of(metadata, config.task_file)
    split = config.split if isinstance(config.split, Split) else split_named(task, config.split)
    if split.task != task:
        raise ValueError(f"split {split.name} is a split of {split.task}, but {config.task_file} holds {task} scenes")
    train = [s for s in scenes if split.is_train(s)]
    test = [s for s in scenes if split.is_test(s)]
    if not train or (needs_test and not test and config.test_task is None):
        raise ValueError(
            f"{config.task_file} holds {len(train)} training and {len(test)} test scenes of split {split.name} "
            f"({split.describe()}); make it with `relprecond make-task --preset`"
        )
    label_names = tuple(task_generator(task).label_names)
    cell = Cell(model, task, split, label_names, metadata, scenes, train, test, file_digest(config.task_file))
    if config.test_task is not None:
        cell.test_file = _read_test_task(config, task, split)
    applies = model.applies_to(task)
    if applies and model.consumes & ENCODER_INPUTS:
        cell.encoder = Encoder.load(resolve_encoder(config.encoder), device=config.device)
    if check is not None:
        check(cell)
    if cell.encoder is not None:
        cell.relations = cached_relations(
            config.task_file, cell.task_digest, scenes, cell.encoder, device=config.device, progress=progress,
            source=config.relations,
        )  # fmt: skip
    return cell


def _read_test_task(config: EvalConfig, task: str, split: Split) -> tuple[list[TaskScene], list[TaskScene], str]:
    """(all scenes, the scenes to test, digest) of the test task; refused unless it is a task file of
    ``task`` with scenes to test."""
    path = config.test_task
    assert path is not None, "read only for a --test-task"
    metadata, scenes = read_task_file(path)
    kind = task_of(metadata, path)
    if kind != task:
        raise ValueError(f"--test-task {path} holds {kind} scenes, but the model is trained on {task}")
    chosen = [s for s in scenes if config.test_part == "all" or split.is_test(s)]
    if not chosen:
        raise ValueError(
            f"--test-task {path} holds no test scenes of split {split.name} ({split.describe()}); "
            "give --test-part all to test on every scene"
        )
    return scenes, chosen, file_digest(path)


def fit_models(
    cell: Cell, config: EvalConfig, train_inputs: Sequence[SceneInputs], *, progress: bool = False
) -> tuple[list[Any], dict[str, Any] | None]:
    """Every seed's model trained on the training split, and the selection (None for a model that does not
    select): a selecting model chooses once, by stratified k-fold CV of the training split, and every seed
    adopts that choice; a model with ``fit_together`` (:class:`relprecond.plugins.JointEstimator`) fits its
    seeds at once (``progress``: a bar over the selection and the seeds)."""
    labels = np.array([s.label for s in cell.train])
    grid_channels = train_inputs[0].grid.shape[0] if train_inputs[0].grid is not None else None
    contexts = cell.contexts(config, grid_channels)
    first = cell.model.factory(contexts[0])
    selects = callable(getattr(first, "select", None))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(contexts) + selects, unit="run", desc=f"{cell.model.name} {cell.split.name}", leave=False)
    choice, selection = None, None
    if selects:
        folds = selection_folds(labels, config.folds, config.seeds[0])
        choice = cast(SelectingEstimator, first).select(train_inputs, labels, folds)
        selection = {"folds": len(folds), "choice": choice}
        if bar is not None:
            bar.update()
    estimators = [first, *(cell.model.factory(context) for context in contexts[1:])]
    if choice is not None:  # a selecting model's factory made them
        for estimator in estimators:
            cast(SelectingEstimator, estimator).adopt(choice)
    if callable(getattr(first, "fit_together", None)):
        cast(JointEstimator, first).fit_together(estimators, train_inputs, labels)
        if bar is not None:
            bar.update(len(estimators))
    else:
        for estimator in estimators:
            estimator.fit(train_inputs, labels, [], np.zeros(0, dtype=bool))
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    return estimators, selection


def training_settings(config: EvalConfig) -> str:
    """What a cell's trained models depend on besides its training scenes: its config without the fields that
    choose the test scenes (JSON)."""
    kept = {key: value for key, value in asdict(config).items() if key not in _TEST_FIELDS}
    return json.dumps(kept, sort_keys=True, default=str)


class TrainedModels:
    """The models of the last training, for the next cell that trains on the same scenes the same way.

    The cells of splits that train on the same pools (sweeping's three splits, cutting's 012-3 and 012-4,
    unstacking's 345-7 and 345-diff) and a split's cells on other test files then train once: each seed's
    model and the selection are the ones that cell would have trained, as selection and training read the
    training split only, and a model's ``predict`` leaves it as it was (the plugin contract,
    :class:`relprecond.plugins.Estimator`). One training is kept, released before the next (or by
    :meth:`clear`), so that a CNN's seeds do not pile up on a card. A cell that takes a kept training says
    so (``training_reused``); its ``seconds`` hold no training.
    """

    def __init__(self) -> None:
        self._key: Hashable | None = None
        self._models: tuple[list[Any], dict[str, Any] | None] | None = None

    def fit(
        self, key: Hashable, train: Callable[[], tuple[list[Any], dict[str, Any] | None]]
    ) -> tuple[tuple[list[Any], dict[str, Any] | None], bool]:
        """(the models of ``key``, whether they were kept): the kept ones, else ``train()``'s, then kept."""
        if self._models is not None and key == self._key:
            return self._models, True
        self.clear()
        models = train()
        self._key, self._models = key, models
        return models, False

    def clear(self) -> None:
        """Let the kept training go."""
        self._key, self._models = None, None


def scenes_to_test(
    cell: Cell, config: EvalConfig, *, progress: bool = False
) -> tuple[list[TaskScene], dict[str, Any] | None, dict | None]:
    """(test scenes, their file's description, their relations): the split's test pools of the task file
    (no description: the task file's own), or with ``config.test_task`` that file's test pools
    (``test_part`` "test") or all its scenes ("all")."""
    if cell.test_file is None:
        return cell.test, None, cell.relations
    scenes, chosen, digest = cell.test_file
    assert config.test_task is not None, "a cell has a test file only for a --test-task"
    relations = None
    if cell.encoder is not None:
        relations = cached_relations(
            config.test_task, digest, scenes, cell.encoder, device=config.device, progress=progress, source=config.relations
        )
    return chosen, {"path": str(config.test_task), "sha256": digest, "scenes": len(scenes), "part": config.test_part}, relations


def evaluate_plugin(
    config: EvalConfig,
    *,
    registry: PluginRegistry | None = None,
    progress: bool = False,
    trained: TrainedModels | None = None,
) -> dict[str, Any]:
    """Run one evaluation; returns the result (JSON-compatible, see the module docstring). ``trained``: take
    its models where the last cell trained the same way (:class:`TrainedModels`), and keep this cell's."""
    start = time.perf_counter()
    cell = open_cell(config, registry=registry, progress=progress)
    model, split = cell.model, cell.split
    test, test_file, test_relations = (
        scenes_to_test(cell, config, progress=progress) if model.applies_to(cell.task) else (cell.test, None, None)
    )
    trained_on = {"path": str(config.task_file), "sha256": cell.task_digest, "scenes": len(cell.scenes)}
    result: dict[str, Any] = {
        "format": RESULT_FORMAT,
        "plugin": {
            "name": model.name,
            "source": model.source,
            "distribution": model.distribution,
            "version": model.version,
            "settings_sha256": model.settings_digest(),
        },
        "task": cell.task,
        "split": {"name": split.name, "description": split.describe(), "table": split.table},
        # The file whose scenes were predicted (relviz shows the predictions over it).
        "task_file": test_file or trained_on,
        "train_scenes": len(cell.train),
        "test_scenes": len(test),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items() if k != "split"},
        "versions": package_versions(("relprecond", "relembed", "relsim", "relvox", "torch", "numpy", "scikit-learn")),
        "source_revision": source_revision(),
    }
    if config.test_task is not None:
        result["train_file"] = trained_on
    if not model.applies_to(cell.task):
        result.update({"applicable": False, "f1": None, "weighted_f1": None, "runs": [], "predictions": []})
        return result
    if cell.encoder is not None:
        result["encoder"] = {
            "path": str(cell.encoder.path),
            "sha256": cell.encoder.digest,
            "epoch": cell.encoder.run.epoch,
            "relations": config.relations,
        }
    test_inputs = cell.inputs(test, config, test_relations)
    truth = np.array([s.label for s in test])
    (estimators, selection), reused = (trained or TrainedModels()).fit(
        (training_settings(config), cell.task_digest, tuple(s.index for s in cell.train), model.settings_digest(),
         cell.encoder.digest if cell.encoder is not None else None),
        lambda: fit_models(cell, config, cell.inputs(cell.train, config), progress=progress),
    )  # fmt: skip
    result["training_reused"] = reused
    if selection is not None:
        result["selection"] = selection
    runs, predictions, predicted_by_seed = [], [], []
    for seed, estimator in zip(config.seeds, estimators, strict=True):
        probability = np.asarray(estimator.predict(test_inputs), dtype=np.float64)
        predicted = probability >= THRESHOLD
        predicted_by_seed.append(predicted)
        f1, weighted = f1_scores(truth, predicted)
        run: dict[str, Any] = {"seed": seed, "f1": f1, "weighted_f1": weighted}
        # What the model chose while training (its grid point, a threshold), where it says.
        if callable(getattr(estimator, "report", None)):
            run["model"] = estimator.report()
        runs.append(run)
        predictions += [
            {"seed": seed, "scene": s.index, "truth": bool(t), "predicted": bool(p), "probability": float(q)}
            for s, t, p, q in zip(test, truth, predicted, probability, strict=True)
        ]
    for key in METRICS:
        interval = bootstrap_interval(truth, np.stack(predicted_by_seed), metric=key)
        result[key] = {**interval.to_dict(), "values": [run[key] for run in runs]}
    result.update({"applicable": True, "runs": runs, "predictions": predictions, "seconds": time.perf_counter() - start})
    return result


def write_result(result: dict[str, Any], path: Path) -> None:
    """Write a result as JSON beside ``path`` and replace it when complete."""
    with replace_when_complete(path) as stream:
        stream.write((json.dumps(result, indent=2) + "\n").encode())


def result_line(result: dict[str, Any]) -> str:
    """One table row: plugin, task, split, F1 and weighted F1 (mean +- std over seeds, and the 95 % CI)."""
    if not result.get("applicable", True):
        scores = "N/A (not applicable to this task)"
    else:
        scores = "   ".join(f"{name} {score_text(result[key])}" for name, key in (("F1", "f1"), ("wt-F1", "weighted_f1")))
    return f"{result['plugin']['name']:<14} {result['task']:<8} {result['split']['name']:<9} {scores}"


def score_text(score: dict[str, Any]) -> str:
    """ "0.812 +- 0.031 [0.750, 0.868]": mean +- std over seeds, and the 95 % bootstrap CI where known."""
    text = f"{score['mean']:.3f} +- {score['std']:.3f}"
    return text + (f" [{score['low']:.3f}, {score['high']:.3f}]" if "low" in score else "")


def format_table(results: Sequence[dict[str, Any]]) -> str:
    header = f"{'plugin':<14} {'task':<8} {'split':<9} scores (test, {len(results[0]['runs']) if results else 0} seeds)"
    return "\n".join([header, "-" * len(header), *(result_line(r) for r in results)])
