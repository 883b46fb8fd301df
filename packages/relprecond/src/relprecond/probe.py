"""``relprecond probe``: linear probes of relation features on the ordered object pairs of task scenes.

Every ordered pair of the objects the sensor saw gets the targets of :mod:`relprecond.probe_targets` and,
per feature (the learned encoder, the same architecture untrained, DiscreteRel, centroid and box offsets)
and source (the sensed masks, the exact objects), a feature vector. A standardised logistic regression is
cross-validated by scene (GroupKFold) and scored by the F1 of its out-of-fold predictions, with a 95 %
bootstrap CI over scenes. docs/design/probe.md.
"""

from __future__ import annotations

import dataclasses
import hashlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relprecond.config import PROBE_FORMAT, ProbeConfig
from relprecond.evaluate import read_task_file, resolve_encoder, task_of, write_result
from relprecond.inputs import (
    RELATION_SOURCES,
    Encoder,
    SensedScene,
    cached_relations,
    compute_relations,
    file_digest,
    visible_objects,
)
from relprecond.probe_targets import TARGETS, scene_pair_targets, stick_of
from relprecond.rules import exact_masks
from relprecond.schema import TaskScene
from relprecond.stats import bootstrap_interval
from relsim.files import replace_when_complete
from relsim.provenance import package_versions, source_revision
from relvox import centroid_box_features, discrete_relation, voxelize

FEATURES = ("learned", "untrained", "discrete", "centroid_box")
#: The probe's inverse regularisation strength, fixed: tuning it on the folds would tune on the measure itself.
PROBE_C = 1.0
#: Iterations of the regression's solver (standardised inputs converge in far fewer).
PROBE_ITERATIONS = 5000


@dataclass(frozen=True)
class TaskFile:
    """A task file read for the probe: its path, SHA-256, task and scenes."""

    path: Path
    digest: str
    task: str
    scenes: list[TaskScene]


@dataclass
class PairTable:
    """The probe's pairs: (P,) scene ids ``groups``, (P,) float ``targets`` (1, 0, NaN where undefined) and
    (P, F) ``features`` per (feature, source)."""

    groups: np.ndarray
    targets: dict[str, np.ndarray]
    features: dict[tuple[str, str], np.ndarray]


def read_task_files(paths: Sequence[Path]) -> list[TaskFile]:
    """Every task file, refused (in one line) where missing, damaged or not a task file."""
    files = []
    for path in paths:
        metadata, scenes = read_task_file(Path(path))
        files.append(TaskFile(Path(path), file_digest(path), task_of(metadata, Path(path)), scenes))
    return files


def untrained_encoder(encoder: Encoder, seed: int, *, device: str = "cpu") -> Encoder:
    """The encoder's architecture freshly initialised with ``seed`` (as ``relembed eval`` makes its untrained
    column); its digest names the seed and the trained encoder, so that nothing mistakes one for the other."""
    from relembed.checkpoint import new_run

    run = new_run(dataclasses.replace(encoder.run.config, seed=seed), fingerprint=encoder.run.fingerprint)
    run.encoder.to(device)
    digest = hashlib.sha256(f"untrained, seed {seed}, of {encoder.digest}".encode()).hexdigest()
    return Encoder(encoder.path, digest, run)


def _stick_mask(scene: TaskScene, stick: Any) -> np.ndarray:
    mask = voxelize(stick, scene.grid, allow_empty=True)
    return mask if mask.any() else voxelize(stick, scene.grid, allow_empty=True, samples=4, fill_threshold=1 / 64)


def _stick_scenes(scenes: Sequence[TaskScene]) -> tuple[list[SensedScene], dict[tuple[int, int], int]]:
    """Two-object scenes (stick, b) of every visible object b of sweeping scenes whose stick lies in the grid,
    and their ids by (scene index, b); the stick's exact voxels stand in for its sensed ones in both columns."""
    made: list[SensedScene] = []
    ids: dict[tuple[int, int], int] = {}
    for scene in scenes:
        stick = stick_of(scene)
        stick_mask = _stick_mask(scene, stick)
        if not stick_mask.any():
            continue
        for b in visible_objects(scene):
            masks = np.stack([stick_mask, scene.masks[b]])
            key = len(made)
            pair = dataclasses.replace(scene, index=key, objects=(stick, scene.objects[b]), masks=masks)
            made.append(SensedScene(key, masks, (None, None), scene.grid, task_scene=pair))
            ids[scene.index, int(b)] = key
    return made, ids


def _pair_vector(masks: np.ndarray, a: int, b: int, grid: Any) -> tuple[np.ndarray, np.ndarray]:
    """(DiscreteRel (26,), centroid and box offsets (18,)) of masks ``a`` and ``b``."""
    first, second = centroid_box_features(masks[a], grid), centroid_box_features(masks[b], grid)
    return discrete_relation(masks[a], masks[b]), np.concatenate([first, second - first])


def pair_table(
    files: Sequence[TaskFile], encoder: Encoder, untrained: Encoder, *, device: str = "cpu", progress: bool = False
) -> PairTable:
    """Targets and features of every probed pair of every scene of ``files`` (refused in one line where no
    pair has any target, before any relation is computed or cached)."""
    targets_of = []
    for number, file in enumerate(files):
        for scene in file.scenes:
            visible = visible_objects(scene)
            exact = exact_masks(scene)
            shown = [int(i) for i in visible if exact[i].any()]  # the exact column needs every object's voxels
            targets_of.append((number, scene, visible, exact, scene_pair_targets(scene, shown, masks=exact)))
    if not any(value is not None for *_, rows in targets_of for row in rows for value in row.targets.values()):
        raise ValueError(f"no pair of {', '.join(str(f.path) for f in files)} has any target: no objects seen, or one each")
    Relations = dict[int, tuple[np.ndarray, np.ndarray]]
    learned: dict[tuple[int, str], Relations] = {}
    blank: dict[tuple[int, str], Relations] = {}
    sticks: dict[tuple[str, int, str], Relations] = {}
    stick_ids: dict[int, dict[tuple[int, int], int]] = {}

    def computed(scenes: Sequence[TaskScene | SensedScene], chosen: Encoder, source: str) -> Relations:
        return compute_relations(scenes, chosen, device=device, progress=progress, source=source)

    for number, file in enumerate(files):
        for source in RELATION_SOURCES:
            learned[number, source] = cached_relations(
                file.path, file.digest, file.scenes, encoder, device=device, progress=progress, source=source
            )
            blank[number, source] = computed(file.scenes, untrained, source)
        if file.task == "sweep":
            made, stick_ids[number] = _stick_scenes(file.scenes)
            for source in RELATION_SOURCES:
                sticks["learned", number, source] = computed(made, encoder, source)
                sticks["untrained", number, source] = computed(made, untrained, source)
    groups: list[int] = []
    values: dict[str, list[float]] = {name: [] for name in TARGETS}
    columns: dict[tuple[str, str], list[np.ndarray]] = {(f, s): [] for f in FEATURES for s in RELATION_SOURCES}
    for group, (number, scene, visible, exact, rows) in enumerate(targets_of):
        position = {int(obj): k for k, obj in enumerate(visible)}
        stick = len(scene.objects)
        stick_mask = _stick_mask(scene, stick_of(scene)) if scene.task == "sweep" else None
        for row in rows:
            if row.anchor == stick and (scene.index, row.referrant) not in stick_ids[number]:
                continue  # the stick lies outside the grid
            groups.append(group)
            for name in TARGETS:
                value = row.targets[name]
                values[name].append(np.nan if value is None else float(value))
            for source, masks in (("sensed", scene.masks), ("exact", exact)):
                if row.anchor == stick:
                    assert stick_mask is not None  # a sweeping scene's
                    pair_masks, a, b = np.stack([stick_mask, masks[row.referrant]]), 0, 1
                    key = stick_ids[number][scene.index, row.referrant]
                    for feature in ("learned", "untrained"):
                        columns[feature, source].append(sticks[feature, number, source][key][0][0, 1])
                else:
                    pair_masks, a, b = masks, row.anchor, row.referrant
                    ia, ib = position[row.anchor], position[row.referrant]
                    columns["learned", source].append(learned[number, source][scene.index][0][ia, ib])
                    columns["untrained", source].append(blank[number, source][scene.index][0][ia, ib])
                discrete, boxes = _pair_vector(pair_masks, a, b, scene.grid)
                columns["discrete", source].append(discrete)
                columns["centroid_box", source].append(boxes)
    return PairTable(
        np.array(groups, dtype=np.int64),
        {name: np.array(v, dtype=np.float64) for name, v in values.items()},
        {key: np.stack(v).astype(np.float64) for key, v in columns.items()},
    )


def scene_folds(groups: np.ndarray, folds: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(training, test) pair indices of ``folds`` folds that never split a scene (GroupKFold over ``groups``)."""
    from sklearn.model_selection import GroupKFold

    return list(GroupKFold(n_splits=folds).split(np.zeros(len(groups)), groups=groups))


def out_of_fold(features: np.ndarray, truth: np.ndarray, groups: np.ndarray, folds: int) -> np.ndarray:
    """(P,) bool predictions of the standardised logistic regression (C = :data:`PROBE_C`, balanced class
    weights), each made by the fold that did not train on its scene."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    truth = np.asarray(truth, dtype=bool)
    predicted = np.zeros(len(truth), dtype=bool)
    for train, test in scene_folds(groups, folds):
        if len(set(truth[train].tolist())) < 2:  # one class to learn from: that class
            predicted[test] = truth[train][0]
            continue
        model = make_pipeline(StandardScaler(), LogisticRegression(C=PROBE_C, class_weight="balanced", max_iter=PROBE_ITERATIONS))
        model.fit(features[train], truth[train])
        predicted[test] = model.predict(features[test]).astype(bool)
    return predicted


def probe_target(table: PairTable, name: str, folds: int) -> dict[str, Any]:
    """The counts of one target and, where it has at least ``folds`` positive and negative pairs and scenes,
    every column's F1 with its 95 % bootstrap CI over scenes (else ``reason`` says why not)."""
    defined = ~np.isnan(table.targets[name])
    truth, groups = table.targets[name][defined] > 0.5, table.groups[defined]
    counts = {"pairs": int(defined.sum()), "positives": int(truth.sum()), "scenes": len(set(groups.tolist()))}
    negatives = counts["pairs"] - counts["positives"]
    sizes = ((counts["positives"], "positive pairs"), (negatives, "negative pairs"), (counts["scenes"], "scenes"))
    short = [f"{count} {what}" for count, what in sizes if count < folds]
    if short:
        return {**counts, "reason": f"{', '.join(short)}: fewer than {folds} folds", "cells": {}}
    cells = {}
    for (feature, source), features in table.features.items():
        predicted = out_of_fold(features[defined], truth, groups, folds)
        interval = bootstrap_interval(truth, predicted[None], metric="f1", groups=groups)
        cells[f"{feature}/{source}"] = {
            "f1": interval.mean,
            "low": interval.low,
            "high": interval.high,
            "predicted": _bits(predicted),
        }
    # The pairs' truth and scenes, and each cell's out-of-fold predictions: what a paired comparison of two
    # probes on the same task files needs (compare_probes).
    return {**counts, "truth": _bits(truth), "groups": groups.astype(int).tolist(), "cells": cells}


def _bits(values: np.ndarray) -> str:
    """(P,) bool as a string of "0" and "1"."""
    return "".join("1" if v else "0" for v in np.asarray(values, bool).tolist())


def _unbits(text: str) -> np.ndarray:
    return np.frombuffer(text.encode(), dtype=np.uint8) == ord("1")


def compare_probes(first: dict[str, Any], second: dict[str, Any]) -> list[dict[str, Any]]:
    """Per target and column of two probe results on the same task files: both F1s and the second's minus
    the first's with its paired 95 % bootstrap CI over scenes (both probes' predictions on the same draws).

    Raises:
        ValueError: the probes read other task files or pairs, or one keeps no predictions (made before
            they were kept).
    """
    from relprecond.stats import paired_difference

    digests = [[f["sha256"] for f in result["task_files"]] for result in (first, second)]
    if digests[0] != digests[1]:
        raise ValueError("the two probes read different task files: there is nothing to pair")
    rows = []
    for name, a in first["targets"].items():
        b = second["targets"].get(name)
        if b is None or "reason" in a or "reason" in b:
            continue
        if "truth" not in a or "truth" not in b:
            raise ValueError(f"target {name}: a probe result keeps no per-pair predictions; run the probe again")
        if a["truth"] != b["truth"] or a["groups"] != b["groups"]:
            raise ValueError(f"target {name}: the two probes' pairs differ")
        truth, groups = _unbits(a["truth"]), np.array(a["groups"])
        for column in (c for c in first["columns"] if c in a["cells"] and c in b["cells"]):
            ca, cb = a["cells"][column], b["cells"][column]
            difference = paired_difference(
                truth, _unbits(cb["predicted"])[None], _unbits(ca["predicted"])[None], metric="f1", groups=groups
            )
            rows.append({"target": name, "column": column, "first": ca["f1"], "second": cb["f1"], **difference.to_dict()})
    return rows


def probe_task_files(config: ProbeConfig, *, progress: bool = False) -> dict[str, Any]:
    """The probe's result: every target's counts and cells, the inputs' fingerprints, the config."""
    files = read_task_files(config.task_files)
    encoder = Encoder.load(resolve_encoder(config.encoder), device=config.device)
    untrained = untrained_encoder(encoder, config.untrained_seed, device=config.device)
    table = pair_table(files, encoder, untrained, device=config.device, progress=progress)
    targets = {}
    for name in TARGETS:
        targets[name] = probe_target(table, name, config.folds)
        if "reason" in targets[name]:
            print(f"relprecond: probe: {name} is n/a ({targets[name]['reason']})", file=sys.stderr)
    return {
        "format": PROBE_FORMAT,
        "config": {**dataclasses.asdict(config), "task_files": [str(p) for p in config.task_files], "encoder": str(encoder.path)},
        "task_files": [{"path": str(f.path), "sha256": f.digest, "task": f.task, "scenes": len(f.scenes)} for f in files],
        "encoder": {"path": str(encoder.path), "sha256": encoder.digest},
        "columns": [f"{feature}/{source}" for feature in FEATURES for source in RELATION_SOURCES],
        "targets": targets,
        "versions": package_versions(("relprecond", "relembed", "relsim", "relvox", "torch", "numpy", "scikit-learn")),
        "source_revision": source_revision(),
    }


def probe_markdown(result: dict[str, Any]) -> str:
    """The result as one table: a row per target (pairs, positives), a column per feature and source (F1 and
    its 95 % CI, or n/a)."""
    columns = result["columns"]
    lines = [
        "| target | pairs | positives | " + " | ".join(columns) + " |",
        "|---|---:|---:|" + "---|" * len(columns),
    ]
    for name, target in result["targets"].items():
        if "reason" in target:
            cells = [f"n/a ({target['reason']})"] + [""] * (len(columns) - 1)
        else:
            cells = [f"{c['f1']:.3f} [{c['low']:.2f}, {c['high']:.2f}]" for c in (target["cells"][k] for k in columns)]
        lines.append(f"| {name} | {target['pairs']} | {target['positives']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_probe(result: dict[str, Any], path: Path) -> Path:
    """Write the result as JSON to ``path`` and its table as Markdown beside it (``.md``), each written beside
    and replaced when complete; returns the Markdown's path."""
    markdown = Path(path).with_suffix(".md")
    files = ", ".join(f"{f['path']} ({f['task']}, {f['scenes']} scenes)" for f in result["task_files"])
    text = (
        f"# Linear probes of relation features\n\nTask files: {files}.\n\nEncoder: {result['encoder']['path']} "
        f"(SHA-256 {result['encoder']['sha256'][:16]}); untrained seed {result['config']['untrained_seed']}; "
        f"{result['config']['folds']} folds by scene. F1 of the positive class of the out-of-fold predictions, "
        f"95 % bootstrap CI over scenes.\n\n{probe_markdown(result)}\n"
    )
    write_result(result, Path(path))
    with replace_when_complete(markdown) as stream:
        stream.write(text.encode())
    return markdown
