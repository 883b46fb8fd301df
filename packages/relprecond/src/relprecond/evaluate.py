"""``relprecond eval``: train a plugin's model on a split's training scenes and score it on its test scenes.

Model selection reads the training split only: a model that selects (:class:`relprecond.plugins.SelectingEstimator`)
chooses once per cell by stratified k-fold cross-validation of it; then every seed's model is trained on
the whole training split with that choice, and its test predictions (probability >= 0.5) are scored
with F1 (positive class) and weighted F1. The result holds, per metric, the mean and standard deviation
over seeds and a 95 % bootstrap CI over test scenes and seeds (:mod:`relprecond.stats`), every
per-scene prediction, the config, the package versions and the task file's and encoder's fingerprints.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relprecond.inputs import RELATION_SOURCES, Encoder, build_inputs, cached_relations, file_digest
from relprecond.plugins import ModelContext, PluginRegistry, load_registry
from relprecond.schema import TASK_FORMAT, TaskScene
from relprecond.splits import Split, split_named
from relprecond.stats import METRICS, bootstrap_interval, f1_scores
from relprecond.tasks import task_generator
from relprecond.training import selection_folds
from relsim.provenance import package_versions, source_revision

RESULT_FORMAT = "relprecond-eval-1"
#: Where the encoder is looked for when none is given: this variable, then this path (from the working folder).
ENCODER_VARIABLE = "RELPRECOND_ENCODER"
DEFAULT_ENCODER = Path("runs/encoder/checkpoint.pt")


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation.

    Attributes:
        plugin: the model's registered name.
        task_file: the task dataset; split: the name of one of its task's splits (:data:`relprecond.SPLITS`),
            or a :class:`relprecond.Split` of one's own.
        encoder: the relembed checkpoint of the relation embeddings (see :func:`resolve_encoder`).
        seeds: one training run per seed.
        folds: the k of the k-fold cross-validation that selects the hyper-parameters (on the training split).
        scale: "paper", "quick" or "demo" (see :class:`relprecond.plugins.ModelContext`); grid_pool:
            max-pooling factor of the CNN baselines' scene grid.
        readout: the relational models' pooling, "mean" or "sum" (the paper's).
        relations: the pair grids of the relation embeddings, "sensed" (the sensor's masks) or "exact"
            (the exact objects: an oracle that tells the sensor's errors from the representation's).
        device: torch device.
    """

    plugin: str
    task_file: Path
    split: str | Split
    encoder: Path | None = None
    seeds: tuple[int, ...] = tuple(range(10))
    folds: int = 5
    scale: str = "paper"
    grid_pool: int = 1
    readout: str = "mean"
    relations: str = "sensed"
    device: str = "cpu"
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("seeds: give at least one seed")
        if isinstance(self.folds, bool) or not isinstance(self.folds, int) or self.folds < 2:
            raise ValueError(f"folds must be an integer >= 2, got {self.folds!r}")
        if self.relations not in RELATION_SOURCES:
            raise ValueError(f"relations must be one of {', '.join(RELATION_SOURCES)}, got {self.relations!r}")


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
    from relsim.dataset import DatasetReader, DatasetRecoveredWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetRecoveredWarning)
        try:
            with DatasetReader(path, format=TASK_FORMAT) as reader:
                return dict(reader.metadata), list(reader)
        except DatasetRecoveredWarning as warning:
            raise ValueError(f"{warning}; an evaluation needs every scene: repair it first") from None


def evaluate_plugin(config: EvalConfig, *, registry: PluginRegistry | None = None, progress: bool = False) -> dict[str, Any]:
    """Run one evaluation; returns the result (JSON-compatible, see the module docstring)."""
    start = time.perf_counter()
    registry = registry if registry is not None else load_registry()
    model = registry.get(config.plugin)
    metadata, scenes = read_task_file(config.task_file)
    task = json.loads(metadata["config"])["task"]
    split = config.split if isinstance(config.split, Split) else split_named(task, config.split)
    if split.task != task:
        raise ValueError(f"split {split.name} is a split of {split.task}, but {config.task_file} holds {task} scenes")
    train = [s for s in scenes if split.is_train(s)]
    test = [s for s in scenes if split.is_test(s)]
    if not train or not test:
        raise ValueError(
            f"{config.task_file} holds {len(train)} training and {len(test)} test scenes of split {split.name} "
            f"({split.describe()}); make it with `relprecond make-task --preset`"
        )
    task_digest = file_digest(config.task_file)
    result: dict[str, Any] = {
        "format": RESULT_FORMAT,
        "plugin": {"name": model.name, "source": model.source, "distribution": model.distribution, "version": model.version},
        "task": task,
        "split": {"name": split.name, "description": split.describe(), "table": split.table},
        "task_file": {"path": str(config.task_file), "sha256": task_digest, "scenes": len(scenes)},
        "train_scenes": len(train),
        "test_scenes": len(test),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items() if k != "split"},
        "versions": package_versions(("relprecond", "relembed", "relsim", "relvox", "torch", "numpy", "scikit-learn")),
        "source_revision": source_revision(),
    }
    if not model.applies_to(task):
        result.update({"applicable": False, "f1": None, "weighted_f1": None, "runs": [], "predictions": []})
        return result
    encoder = None
    relations = None
    if model.consumes & {"relations", "coverage"}:
        encoder = Encoder.load(resolve_encoder(config.encoder), device=config.device)
        relations = cached_relations(
            config.task_file, task_digest, scenes, encoder, device=config.device, progress=progress, source=config.relations
        )
        result["encoder"] = {
            "path": str(encoder.path),
            "sha256": encoder.digest,
            "epoch": encoder.run.epoch,
            "relations": config.relations,
        }
    label_names = task_generator(task).label_names
    train_inputs = build_inputs(train, model.consumes, label_names, relations=relations, grid_pool=config.grid_pool)
    test_inputs = build_inputs(test, model.consumes, label_names, relations=relations, grid_pool=config.grid_pool)
    labels = np.array([s.label for s in train])
    truth = np.array([s.label for s in test])
    grid_channels = train_inputs[0].grid.shape[0] if train_inputs[0].grid is not None else None
    runs, predictions, predicted_by_seed = [], [], []
    choice = None
    contexts = [
        ModelContext(
            task,
            label_names,
            encoder.embedding_size if encoder is not None else None,
            grid_channels,
            seed,
            config.device,
            config.scale,
            config.readout,
        )
        for seed in config.seeds
    ]
    first = model.factory(contexts[0])
    if callable(getattr(first, "select", None)):
        folds = selection_folds(labels, config.folds, config.seeds[0])
        choice = first.select(train_inputs, labels, folds)
        result["selection"] = {"folds": len(folds), "choice": choice}
    for context in contexts:
        estimator = first if context is contexts[0] else model.factory(context)
        if choice is not None:
            estimator.adopt(choice)
        estimator.fit(train_inputs, labels, [], np.zeros(0, dtype=bool))
        probability = np.asarray(estimator.predict(test_inputs), dtype=np.float64)
        predicted = probability >= 0.5
        predicted_by_seed.append(predicted)
        f1, weighted = f1_scores(truth, predicted)
        run: dict[str, Any] = {"seed": context.seed, "f1": f1, "weighted_f1": weighted}
        # What the model chose while training (its grid point, a threshold), where it says.
        if callable(getattr(estimator, "report", None)):
            run["model"] = estimator.report()
        runs.append(run)
        predictions += [
            {"seed": context.seed, "scene": s.index, "truth": bool(t), "predicted": bool(p), "probability": float(q)}
            for s, t, p, q in zip(test, truth, predicted, probability, strict=True)
        ]
    for key in METRICS:
        interval = bootstrap_interval(truth, np.stack(predicted_by_seed), metric=key)
        result[key] = {**interval.to_dict(), "values": [run[key] for run in runs]}
    result.update({"applicable": True, "runs": runs, "predictions": predictions, "seconds": time.perf_counter() - start})
    return result


def write_result(result: dict[str, Any], path: Path) -> None:
    """Write a result as JSON beside ``path`` and replace it when complete."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(temporary, path)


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
