"""``relprecond eval``: train a plugin's model on a split's training scenes and score it on its test scenes.

For every seed: a stratified validation part of the training scenes is held out (model selection and
early stopping), the model is built by its plugin's factory and trained on the rest, and its
predictions on the test scenes (probability >= 0.5) are scored with scikit-learn's F1 (positive class)
and weighted F1. The result holds the mean and standard deviation over seeds, every per-scene
prediction (for the viewer), the config, the package versions and the fingerprints of the task file
and the encoder checkpoint.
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

from relprecond.inputs import Encoder, build_inputs, cached_relations, file_digest
from relprecond.plugins import ModelContext, PluginRegistry, load_registry
from relprecond.schema import TASK_FORMAT, TaskScene
from relprecond.splits import Split, split_named
from relprecond.tasks import task_generator
from relprecond.trivial import f1_scores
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
        validation_fraction: share of the training scenes held out for model selection.
        scale: "paper" or "quick" (see :class:`relprecond.plugins.ModelContext`); grid_pool: max-pooling
            factor of the CNN baselines' scene grid.
        device: torch device.
    """

    plugin: str
    task_file: Path
    split: str | Split
    encoder: Path | None = None
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    validation_fraction: float = 0.2
    scale: str = "paper"
    grid_pool: int = 1
    device: str = "cpu"
    extra: dict[str, Any] = field(default_factory=dict)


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


def validation_rows(labels: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """A stratified random share ``fraction`` of the rows, at least one of each class present twice."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    chosen = []
    for value in (False, True):
        rows = np.flatnonzero(labels == value)
        if len(rows) >= 2:
            count = min(len(rows) - 1, max(1, round(fraction * len(rows))))
            chosen.append(rng.choice(rows, size=count, replace=False))
    return np.sort(np.concatenate(chosen)) if chosen else np.zeros(0, dtype=np.int64)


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
        relations = cached_relations(config.task_file, task_digest, scenes, encoder, device=config.device, progress=progress)
        result["encoder"] = {"path": str(encoder.path), "sha256": encoder.digest, "epoch": encoder.run.epoch}
    label_names = task_generator(task).label_names
    train_inputs = build_inputs(train, model.consumes, label_names, relations=relations, grid_pool=config.grid_pool)
    test_inputs = build_inputs(test, model.consumes, label_names, relations=relations, grid_pool=config.grid_pool)
    labels = np.array([s.label for s in train])
    truth = np.array([s.label for s in test])
    grid_channels = train_inputs[0].grid.shape[0] if train_inputs[0].grid is not None else None
    runs, predictions = [], []
    for seed in config.seeds:
        held = validation_rows(labels, config.validation_fraction, seed)
        kept = np.setdiff1d(np.arange(len(train)), held)
        context = ModelContext(
            task,
            label_names,
            encoder.embedding_size if encoder is not None else None,
            grid_channels,
            seed,
            config.device,
            config.scale,
        )
        estimator = model.factory(context)
        estimator.fit([train_inputs[i] for i in kept], labels[kept], [train_inputs[i] for i in held], labels[held])
        probability = np.asarray(estimator.predict(test_inputs), dtype=np.float64)
        predicted = probability >= 0.5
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
    for key in ("f1", "weighted_f1"):
        values = np.array([run[key] for run in runs])
        result[key] = {"mean": float(values.mean()), "std": float(values.std()), "values": values.tolist()}
    result.update({"applicable": True, "runs": runs, "predictions": predictions, "seconds": time.perf_counter() - start})
    return result


def write_result(result: dict[str, Any], path: Path) -> None:
    """Write a result as JSON beside ``path`` and replace it when complete."""
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(temporary, path)


def result_line(result: dict[str, Any]) -> str:
    """One table row: plugin, task, split, F1 and weighted F1 (mean +- std over seeds)."""
    if not result.get("applicable", True):
        scores = "N/A (not applicable to this task)"
    else:
        f1, weighted = result["f1"], result["weighted_f1"]
        scores = f"F1 {f1['mean']:.3f} +- {f1['std']:.3f}   wt-F1 {weighted['mean']:.3f} +- {weighted['std']:.3f}"
    return f"{result['plugin']['name']:<14} {result['task']:<8} {result['split']['name']:<9} {scores}"


def format_table(results: Sequence[dict[str, Any]]) -> str:
    header = f"{'plugin':<14} {'task':<8} {'split':<9} scores (test, {len(results[0]['runs']) if results else 0} seeds)"
    return "\n".join([header, "-" * len(header), *(result_line(r) for r in results)])
