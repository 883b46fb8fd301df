"""relprecond evaluation results over their task dataset: every test scene, and whether each plugin got it right.

A result of ``relprecond eval --out`` or ``relprecond predict --out`` is shown only over the task file whose
SHA-256 it carries. Each predicted scene's objects are green where every seed was right, red where every
seed was wrong, amber where the seeds disagree, with the probabilities as scalars. Entities:
docs/design/viewer.md.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from relviz import colors
from relviz.layout import panels
from relviz.shapes import shape_archetypes, transform
from relviz.tasks import TASK_EYE, EntityTracker, object_entity, object_label, scene_views

APPLICATION = "relviz-predictions"


@dataclass(frozen=True)
class Prediction:
    """One seed's prediction for one scene."""

    seed: int
    truth: bool
    predicted: bool
    probability: float

    @property
    def right(self) -> bool:
        return self.truth == self.predicted


@dataclass
class EvalResult:
    """One ``relprecond eval`` result, checked against its task file.

    Attributes:
        path: the JSON file.
        plugin, task, split: what was evaluated; ``description`` the split's pools.
        applicable: False when the plugin does not apply to the task (then there are no predictions).
        scores: "F1 0.812 +- 0.031, wt-F1 ..." (or why there are none).
        seeds: the seeds, in the order of the probability series.
        by_scene: scene index -> the predictions of every seed, in ``seeds`` order.
    """

    path: Path
    plugin: str
    task: str
    split: str
    description: str = ""
    applicable: bool = True
    scores: str = ""
    seeds: list[int] = field(default_factory=list)
    by_scene: dict[int, list[Prediction]] = field(default_factory=dict)

    @property
    def entity(self) -> str:
        """``predictions/<plugin>/<split>`` (escaped entity path parts)."""
        return f"predictions/{rr.escape_entity_path_part(self.plugin)}/{rr.escape_entity_path_part(self.split)}"

    @property
    def name(self) -> str:
        return f"{self.plugin} / {self.split}"


def _result_formats() -> tuple[str, ...]:
    from relprecond.config import RESULT_FORMAT
    from relprecond.predict import PREDICT_FORMAT

    return RESULT_FORMAT, PREDICT_FORMAT


def _field(data: dict[str, Any], path: Path, *keys: str) -> Any:
    value: Any = data
    for number, key in enumerate(keys):
        if not isinstance(value, dict) or key not in value:
            raise ValueError(f"{path} is not a complete relprecond eval result: it lacks {'.'.join(keys[: number + 1])}")
        value = value[key]
    return value


def _scores(data: dict[str, Any]) -> str:
    if not data.get("applicable", True):
        return "not applicable to this task"
    parts = []
    for key, name in (("f1", "F1"), ("weighted_f1", "wt-F1")):
        value = data.get(key)
        if isinstance(value, dict) and isinstance(value.get("mean"), (int, float)):
            parts.append(f"{name} {value['mean']:.3f} +- {float(value.get('std', 0.0)):.3f}")
    return ", ".join(parts) or "no scores"


_KINDS = {
    "seed": ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "scene": ("an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)),
    "truth": ("true or false", lambda v: isinstance(v, bool)),
    "predicted": ("true or false", lambda v: isinstance(v, bool)),
    "probability": ("a number in [0, 1]", lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1),
}


def _prediction(item: Any, path: Path, number: int) -> tuple[int, Prediction]:
    where = f"--predictions {path}: predictions[{number}]"
    if not isinstance(item, dict):
        raise ValueError(f"{where} is not an object")
    for key, (what, check) in _KINDS.items():
        if not check(item.get(key)):
            raise ValueError(f"{where}: field {key!r} must be {what}, got {item.get(key)!r}")
    return item["scene"], Prediction(item["seed"], item["truth"], item["predicted"], float(item["probability"]))


def load_result(path: Path, task_file: Path, task_digest: str, task: str, indices: Sequence[int]) -> EvalResult:
    """Read and check one result against the task file (digest ``task_digest``, task ``task``, scene ``indices``).

    Raises:
        ValueError: not a relprecond eval result, made from another task file, or naming scenes it lacks.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"--predictions {path} is not a readable JSON file ({error})") from None
    expected = _result_formats()
    if not isinstance(data, dict) or data.get("format") not in expected:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        formats = " or ".join(expected)
        raise ValueError(
            f"--predictions {path} is not a relprecond eval or predict result of format {formats} (format: {found!r})"
        )
    digest = _field(data, path, "task_file", "sha256")
    if digest != task_digest:
        made_from = data["task_file"].get("path", "?")
        raise ValueError(
            f"--predictions {path} was evaluated on another task file ({made_from}, sha256 {str(digest)[:12]}...), not on "
            f"{task_file} (sha256 {task_digest[:12]}...): give the task file it was made from"
        )
    result = EvalResult(
        path=path,
        plugin=str(_field(data, path, "plugin", "name")),
        task=str(_field(data, path, "task")),
        split=str(_field(data, path, "split", "name")),
        description=str(data["split"].get("description", "")),
        applicable=bool(data.get("applicable", True)),
        scores=_scores(data),
    )
    if result.task != task:
        raise ValueError(f"--predictions {path} is a result of task {result.task}, but {task_file} is a {task} dataset")
    items = _field(data, path, "predictions")
    if not isinstance(items, list):
        raise ValueError(f"{path}: 'predictions' must be a list")
    known = set(indices)
    seeds: dict[int, None] = {}
    rows: dict[int, dict[int, Prediction]] = {}
    for number, item in enumerate(items):
        scene, prediction = _prediction(item, path, number)
        if scene not in known:
            raise ValueError(f"--predictions {path} predicts scene {scene}, which {task_file} does not hold")
        if prediction.seed in rows.setdefault(scene, {}):
            raise ValueError(f"{path}: scene {scene} is predicted twice with seed {prediction.seed}")
        rows[scene][prediction.seed] = prediction
        seeds.setdefault(prediction.seed)
    result.seeds = sorted(seeds)
    for scene, by_seed in rows.items():
        if len({p.truth for p in by_seed.values()}) > 1:
            raise ValueError(f"{path}: the seeds disagree on the truth of scene {scene}")
        result.by_scene[scene] = [by_seed[s] for s in result.seeds if s in by_seed]
    return result


def load_results(paths: Sequence[Path], task_file: Path, reader: Any) -> list[EvalResult]:
    """Every result of ``paths``, checked against the open task file ``reader``; one per (plugin, split)."""
    from relprecond.inputs import file_digest

    digest = file_digest(task_file)
    task = str(reader.metadata.get("task") or reader.config.get("task", ""))
    results: list[EvalResult] = []
    seen: dict[tuple[str, str], Path] = {}
    for path in paths:
        result = load_result(path, task_file, digest, task, reader.indices)
        key = (result.plugin, result.split)
        if key in seen:
            raise ValueError(
                f"--predictions {seen[key]} and {path} are both results of plugin {result.plugin} on split {result.split}: "
                "give one of them"
            )
        seen[key] = path
        results.append(result)
    return results


def predicted_scenes(results: Sequence[EvalResult]) -> list[int]:
    """The scenes any of the results predicted, sorted."""
    return sorted({scene for result in results for scene in result.by_scene})


def _verdict_color(predictions: Sequence[Prediction]) -> tuple[int, int, int, int]:
    right = sum(p.right for p in predictions)
    if right == len(predictions):
        return colors.RIGHT
    return colors.WRONG if right == 0 else colors.MIXED


def holds(value: bool) -> str:
    return "holds" if value else "does not hold"


def verdict_text(predictions: Sequence[Prediction]) -> str:
    """One short line (a label in the 3-D view): the truth, the prediction(s) and the probability."""
    truth = str(predictions[0].truth).lower()
    if len(predictions) == 1:
        p = predictions[0]
        return f"truth {truth}, predicted {str(p.predicted).lower()} (p {p.probability:.2f}): {'right' if p.right else 'WRONG'}"
    right = sum(p.right for p in predictions)
    mean = float(np.mean([p.probability for p in predictions]))
    return f"truth {truth}: {right} of {len(predictions)} seeds right (mean p {mean:.2f})"


class PredictionOverlay:
    """Logs every result's view of each scene (an ``overlay`` of :func:`relviz.tasks.log_tasks`)."""

    def __init__(self, results: Sequence[EvalResult]) -> None:
        self.results = list(results)
        self.shown: dict[str, int] = {result.name: 0 for result in self.results}
        self.right: dict[str, int] = {result.name: 0 for result in self.results}

    def log_static(self, stream: rr.RecordingStream) -> None:
        stream.log("predictions", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        truth = rr.SeriesPoints(names=["truth"], marker_sizes=[4.0], colors=[colors.HIGHLIGHT])
        stream.log("predictions/truth", truth, static=True)
        for result in self.results:
            stream.log(result.entity, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            names = [f"{result.name}, seed {seed}" for seed in result.seeds] or [result.name]
            stream.log(f"{result.entity}/probability", rr.SeriesPoints(names=names, marker_sizes=[2.5] * len(names)), static=True)
            stream.log(f"{result.entity}/right", rr.SeriesPoints(names=[result.name], marker_sizes=[2.5]), static=True)
        lines = ["### Results", "", "| plugin | split | pools | scores | seeds | test scenes | file |", "|" + "---|" * 7]
        for r in self.results:
            lines.append(
                f"| {r.plugin} | {r.split} | {r.description} | {r.scores} | {len(r.seeds)} | {len(r.by_scene)} | {r.path.name} |"
            )
        lines += ["", "Objects: green = right in every seed, red = wrong in every seed, amber = the seeds disagree."]
        stream.log("text/results", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)

    def __call__(self, tracker: EntityTracker, scene: Any) -> None:
        stream = tracker.stream
        rows = []
        any_predicted = False
        for result in self.results:
            predictions = result.by_scene.get(scene.index)
            if not predictions:
                continue
            if predictions[0].truth != scene.label:
                raise ValueError(
                    f"--predictions {result.path}: its truth for scene {scene.index} ({predictions[0].truth}) is not the "
                    f"task file's label ({scene.label})"
                )
            any_predicted = True
            color = _verdict_color(predictions)
            for i, obj in enumerate(scene.objects):
                tracker.log(
                    f"{result.entity}/objects/{object_entity(i, obj)}",
                    transform(obj.pose),
                    *shape_archetypes(obj.shape, color, label=object_label(i, obj)),
                )
            tops = np.stack([obj.world_bounds()[1] for obj in scene.objects])
            centre = np.array([*np.mean([obj.pose.position[:2] for obj in scene.objects], axis=0), tops[:, 2].max() + 0.08])
            tracker.log(
                f"{result.entity}/verdict",
                rr.Points3D([centre], colors=[color], radii=0.008, labels=[verdict_text(predictions)]),
            )
            stream.log(f"{result.entity}/probability", rr.Scalars([p.probability for p in predictions]))
            right = sum(p.right for p in predictions)
            stream.log(f"{result.entity}/right", rr.Scalars([right / len(predictions)]))
            self.shown[result.name] += 1
            self.right[result.name] += int(right == len(predictions))
            for p in predictions:
                rows.append(
                    f"| {result.plugin} | {result.split} | {p.seed} | {holds(p.truth)} | {holds(p.predicted)} | "
                    f"{p.probability:.3f} | {'right' if p.right else '**wrong**'} |"
                )
        if any_predicted:
            stream.log("predictions/truth", rr.Scalars([float(scene.label)]))
            lines = [
                f"### Scene {scene.index}: precondition {holds(scene.label)}",
                "",
                "| plugin | split | seed | truth | predicted | probability | |",
                "|---|---|---|---|---|---|---|",
                *rows,
            ]
        else:
            lines = [f"### Scene {scene.index}", "", "No result predicted this scene (it is no test scene of their splits)."]
        tracker.log("text/predictions", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))


def predictions_blueprint(results: Sequence[EvalResult]) -> rrb.Blueprint:
    """Ground truth and sensed voxels, one 3-D view per result, the probabilities, and the texts."""
    per_result = [
        rrb.Spatial3DView(
            name=result.name,
            origin=f"/{result.entity}",
            contents=[f"+ /{result.entity}/objects/**", f"+ /{result.entity}/verdict"],
            eye_controls=TASK_EYE,
        )
        for result in results
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Horizontal(*scene_views()),
                rrb.Tabs(
                    rrb.TextDocumentView(name="predictions", origin="/text/predictions"),
                    rrb.TextDocumentView(name="scene", origin="/text/scene"),
                    rrb.TextDocumentView(name="results", origin="/text/results"),
                    rrb.TextDocumentView(name="dataset", origin="/text/dataset"),
                ),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.Grid(*per_result),
                rrb.Horizontal(
                    rrb.TimeSeriesView(
                        name="probability (white: truth)",
                        origin="/predictions",
                        contents=["+ /predictions/truth", *(f"+ /{r.entity}/probability" for r in results)],
                    ),
                    rrb.TimeSeriesView(
                        name="share of seeds right", origin="/predictions", contents=[f"+ /{r.entity}/right" for r in results]
                    ),
                ),
                row_shares=[3, 1],
            ),
            column_shares=[1, 1],
        ),
        *panels("scene"),
    )
