"""relprecond task datasets in Rerun: the ground truth beside the sensed voxels, the skill, the label and the outcome.

Lengths in m in the world frame (the table is z = 0): each ground-truth object beside its noisy sensed mask,
the workspace grid, the skill (the sweep's stick and travel, the knife's stroke volume, the removed block)
and the label and outcome as text. One timeline, ``scene``; what a scene does not log is cleared there.
The entity tree: docs/design/viewer.md.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from relviz import colors
from relviz.layout import panels
from relviz.selection import SceneSelection, dataset_text, iter_scenes
from relviz.shapes import shape_archetypes, shape_summary, transform
from relviz.voxels import VoxelStyle, voxel_archetype
from relvox import Cuboid, Cylinder, Grid, Knife, Pose, SceneObject, Sphere

APPLICATION = "relviz-tasks"
#: Looking at the table from the front right, from above: objects stand within about 0.3 m of the centre.
TASK_EYE = rrb.EyeControls3D(position=(0.32, -0.45, 0.32), look_target=(0.0, 0.0, 0.03), eye_up=(0.0, 0.0, 1.0))
#: What each task's precondition says.
PRECONDITIONS = {
    "sweep": "the sweep pushes every object ahead of the tool",
    "cut": "the knife can cut the food",
    "unstack": "the rest stands when the block is removed",
}
#: What a task's pool count counts.
COUNTS = {"sweep": "objects", "cut": "distractors", "unstack": "blocks"}


@dataclass(frozen=True)
class TaskViewConfig:
    """What the task view draws: ``voxels``, the sensed masks as "boxes", "points" or "off"."""

    voxels: VoxelStyle = "boxes"

    def __post_init__(self) -> None:
        if self.voxels not in ("boxes", "points", "off"):
            raise ValueError(f"voxels must be boxes, points or off, got {self.voxels!r}")


@dataclass
class TaskLogSummary:
    """What :func:`log_tasks` logged."""

    task: str = ""
    scenes: list[int] = field(default_factory=list)
    objects: int = 0
    voxels: int = 0
    positive: int = 0
    skipped: list[str] = field(default_factory=list)


def task_format() -> Any:
    """relprecond's task dataset format (importing relprecond.schema registers it with relsim)."""
    from relprecond.schema import TASK_FORMAT

    return TASK_FORMAT


def open_task_file(path: Path, *, allow_damaged: bool) -> Any:
    """A relsim DatasetReader of the task file ``path``; a damaged or unfinished file is refused unless
    ``allow_damaged`` (then its intact scenes are read, with a warning)."""
    from relsim.datasets.format import DatasetRecoveredWarning
    from relsim.datasets.shards import open_dataset

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DatasetRecoveredWarning)
        reader = open_dataset(path, format=task_format())
    if reader.recovered:
        message = next((str(w.message) for w in caught if issubclass(w.category, DatasetRecoveredWarning)), "")
        if not allow_damaged:
            reader.close()
            reason = message.split("(", 1)[-1].split(")")[0]
            raise ValueError(
                f"{path} is damaged or incomplete ({reason}); `relprecond make-task --resume` completes it; pass "
                f"--allow-damaged to show its {len(reader.indices)} intact scenes"
            )
        print(f"relviz: warning: {message}", flush=True)
    return reader


def object_entity(index: int, obj: SceneObject) -> str:
    """The entity name of a scene's ``index``-th object: ``<index>_<task label>`` (``object`` without one)."""
    return f"{index}_{rr.escape_entity_path_part(obj.label or 'object')}"


def object_label(index: int, obj: SceneObject) -> str:
    return f"{index} {obj.label or obj.name or 'object'}"


class EntityTracker:
    """Logs a scene's entities and clears, at the next scene, those that scene does not log again."""

    def __init__(self, stream: rr.RecordingStream) -> None:
        self.stream = stream
        self.previous: set[str] = set()
        self.current: set[str] = set()

    def log(self, path: str, *archetypes: Any) -> None:
        self.stream.log(path, *archetypes)
        self.current.add(path)

    def next_scene(self) -> None:
        """Clear what the previous scene logged and this one did not (call after logging a scene)."""
        for path in sorted(self.previous - self.current):
            self.stream.log(path, rr.Clear(recursive=False))
        self.previous, self.current = self.current, set()


def _grown(shape: Any, margin: float) -> Any:
    """``shape`` larger by ``margin`` [m] on every side (for highlights around it)."""
    if isinstance(shape, Cuboid):
        size_x, size_y, size_z = (v + 2 * margin for v in shape.size)
        return Cuboid((size_x, size_y, size_z))
    if isinstance(shape, Cylinder):
        return Cylinder(radius=shape.radius + margin, height=shape.height + 2 * margin)
    if isinstance(shape, Sphere):
        return Sphere(radius=shape.radius + margin)
    return shape


def _vector(values: Sequence[float], digits: int = 3) -> str:
    return "(" + ", ".join(f"{float(v):.{digits}f}" for v in values) + ")"


def _index_of(scene: Any, key: str, label: str) -> int | None:
    value = scene.skill.get(key)
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < len(scene.objects):
        return value
    found = scene.labelled(label)
    return found[0] if found else None


def _log_sweep(tracker: EntityTracker, scene: Any) -> None:
    skill, outcome = scene.skill, scene.outcome
    if "tool_start" not in skill or "tool_size" not in skill:
        return
    start = np.asarray(skill["tool_start"], dtype=np.float64)
    size = np.asarray(skill["tool_size"], dtype=np.float64)
    travel = float(skill.get("travel", 0.0))
    tool = Cuboid(tuple(size))
    tracker.log("scene/skill/tool", transform(Pose(start)), *shape_archetypes(tool, colors.TOOL, label="tool"))
    tracker.log(
        "scene/skill/tool_end",
        transform(Pose(start + np.array([travel, 0.0, 0.0]))),
        *shape_archetypes(tool, colors.TOOL, fill_mode="wireframe"),
    )
    front = start + np.array([0.5 * size[0], 0.0, 0.0])
    tracker.log(
        "scene/skill/travel",
        rr.Arrows3D(
            origins=[front], vectors=[[travel, 0.0, 0.0]], colors=[colors.SKILL], radii=0.003, labels=[f"travel {travel:.3f} m"]
        ),
    )
    final = np.asarray(outcome.get("final_positions", []), dtype=np.float64).reshape(-1, 3)
    if len(final) == len(scene.objects):
        ahead = np.asarray(outcome.get("ahead_of_tool", [True] * len(final)), dtype=bool)
        point_colors = np.where(ahead[:, None], colors.RIGHT, colors.WRONG).astype(np.uint8)
        tracker.log(
            "scene/skill/final",
            rr.Points3D(final, colors=point_colors, radii=0.006),
        )
        strips = [np.stack([obj.pose.position, end]) for obj, end in zip(scene.objects, final, strict=True)]
        tracker.log("scene/skill/paths", rr.LineStrips3D(strips, colors=point_colors, radii=0.0015))


def _log_cut(tracker: EntityTracker, scene: Any) -> None:
    knife_index = _index_of(scene, "knife", "knife")
    if knife_index is None or not isinstance(scene.objects[knife_index].shape, Knife):
        return
    knife = scene.objects[knife_index]
    volume = stroke_volume(knife)
    lower, upper = volume.lower, volume.upper
    tracker.log(
        "scene/skill/stroke",
        transform(volume.frame),
        rr.Boxes3D(
            centers=[0.5 * (lower + upper)],
            half_sizes=[0.5 * (upper - lower)],
            colors=[colors.SKILL],
            fill_mode=rr.components.FillMode.MajorWireframe,
            labels=["stroke volume"],
        ),
    )
    edge = knife.pose.transform_points(knife.shape.cutting_edge())
    tracker.log("scene/skill/edge", rr.LineStrips3D([edge], colors=[colors.SKILL], radii=0.0015))
    obstacles = [i for i in scene.outcome.get("obstacles", []) if isinstance(i, int) and 0 <= i < len(scene.objects)]
    if obstacles:
        bounds = np.stack([scene.objects[i].world_bounds() for i in obstacles])
        tracker.log(
            "scene/skill/obstacles",
            rr.Boxes3D(
                mins=bounds[:, 0] - 0.003,
                sizes=bounds[:, 1] - bounds[:, 0] + 0.006,
                colors=[colors.OBSTACLE],
                fill_mode=rr.components.FillMode.MajorWireframe,
                labels=[f"{i} obstacle" for i in obstacles],
            ),
        )


def stroke_volume(knife: SceneObject) -> Grid:
    """The knife's stroke volume of the cutting rules (a relvox Grid: its frame, lower and upper give the box)."""
    from relprecond.tasks.cutting_rules import stroke_volume as volume

    return volume(knife)


def _log_unstack(tracker: EntityTracker, scene: Any) -> None:
    removed = _index_of(scene, "remove", "remove")
    if removed is None:
        return
    block = scene.objects[removed]
    tracker.log(
        "scene/skill/removed",
        transform(block.pose),
        *shape_archetypes(_grown(block.shape, 0.004), colors.HIGHLIGHT, fill_mode="wireframe", label=f"{removed} removed"),
    )
    top = block.world_bounds()[1]
    tracker.log(
        "scene/skill/lift",
        rr.Arrows3D(
            origins=[[block.pose.position[0], block.pose.position[1], top[2]]],
            vectors=[[0.0, 0.0, 0.08]],
            colors=[colors.HIGHLIGHT],
            radii=0.003,
        ),
    )
    moved = scene.outcome.get("moved", {})
    threshold = float(scene.outcome.get("stability_threshold", math.inf))
    names = {obj.name: i for i, obj in enumerate(scene.objects)}
    rows = [(names[name], float(value)) for name, value in moved.items() if name in names] if isinstance(moved, dict) else []
    if rows:
        positions = []
        for i, _ in rows:  # on top of each block
            x, y, _ = scene.objects[i].pose.position
            positions.append((x, y, scene.objects[i].world_bounds()[1, 2]))
        tracker.log(
            "scene/skill/moved",
            rr.Points3D(
                positions,
                colors=[colors.WRONG if value > threshold else colors.RIGHT for _, value in rows],
                radii=0.004,
                labels=[f"{i}: moved {1000 * value:.1f} mm" for i, value in rows],
            ),
        )


_SKILLS: dict[str, Callable[[EntityTracker, Any], None]] = {"sweep": _log_sweep, "cut": _log_cut, "unstack": _log_unstack}


def _json_block(data: Any) -> list[str]:
    return ["```json", json.dumps(data, sort_keys=True), "```"]


def _outcome_lines(scene: Any) -> list[str]:
    outcome, task = scene.outcome, scene.task

    def flag(key: str) -> str:
        value = outcome.get(key)
        return "?" if value is None else ("yes" if value else "**no**")

    def number(key: str, scale: float = 1.0) -> str:
        value = outcome.get(key)
        return f"{scale * float(value):.1f}" if isinstance(value, (int, float)) else "?"

    if task == "cut" and "edge_contact" in outcome:
        obstacles = outcome.get("obstacles", [])
        blocked = f" (obstacles: objects {', '.join(map(str, obstacles))})" if obstacles else ""
        degrees = 180 / math.pi
        return [
            f"- edge contact: {flag('edge_contact')} (edge {number('edge_distance', 1000)} mm from the food's surface, "
            f"{number('edge_depth', 1000)} mm deep)",
            f"- passes through: {flag('passes_through')} (blade tilt {number('blade_tilt', degrees)} deg, edge slope "
            f"{number('edge_slope', degrees)} deg)",
            f"- stroke clear: {flag('stroke_clear')}{blocked}",
        ]
    if task == "unstack" and isinstance(outcome.get("moved"), dict):
        threshold = float(outcome.get("stability_threshold", math.nan))
        names = {obj.name: i for i, obj in enumerate(scene.objects)}
        lines = [
            f"- largest displacement of the rest {1000 * float(outcome.get('largest_move', math.nan)):.2f} mm "
            f"(stable below {1000 * threshold:.2f} mm)",
            "",
            "| # | block | moved [mm] |",
            "|---|---|---|",
        ]
        for name, value in outcome["moved"].items():
            mark = " **(above the threshold)**" if float(value) > threshold else ""
            lines.append(f"| {names.get(name, '?')} | {name} | {1000 * float(value):.2f}{mark} |")
        return lines
    if task == "sweep" and "ahead_of_tool" in outcome:
        lines = [f"- the tool's front ended at x = {float(outcome.get('tool_front_end', math.nan)):.3f} m", ""]
        lines += ["| # | ahead of the tool | end position [m] | moved [m] |", "|---|---|---|---|"]
        final = outcome.get("final_positions", [])
        moved = outcome.get("moved", [])
        for i, ahead in enumerate(outcome["ahead_of_tool"]):
            end = _vector(final[i]) if i < len(final) else "?"
            distance = f"{float(moved[i]):.3f}" if i < len(moved) else "?"
            lines.append(f"| {i} | {'yes' if ahead else '**no**'} | {end} | {distance} |")
        return lines
    return []


def _skill_line(scene: Any) -> str:
    skill = scene.skill
    if scene.task == "sweep" and "tool_start" in skill:
        return (
            f"- stick {_vector(skill.get('tool_size', []))} m from {_vector(skill['tool_start'])} along +x by "
            f"{float(skill.get('travel', math.nan)):.3f} m in {skill.get('move_time', '?')} s"
        )
    if scene.task == "cut":
        perturbations = ", ".join(skill.get("perturbations", [])) or "none"
        return f"- knife: object {skill.get('knife')}, food: object {skill.get('food')}; perturbations: {perturbations}"
    if scene.task == "unstack":
        return f"- remove object {skill.get('remove')}; structure {skill.get('structure', '?')}"
    return ""


def scene_text(scene: Any) -> str:
    """The scene as Markdown: label, pool, objects, skill, outcome, sensor."""
    verdict = "**holds**" if scene.label else "**does not hold**"
    rows = []
    for i, obj in enumerate(scene.objects):
        voxels = int(scene.masks[i].sum()) if i < len(scene.masks) else 0
        rows.append(
            f"| {i} | {obj.label or '-'} | {obj.name or '-'} | {shape_summary(obj.shape)} | {_vector(obj.pose.position)} | "
            f"{math.degrees(obj.pose.yaw):.1f} | {voxels} |"
        )
    sensor = scene.sensor
    lines = [
        f"### Scene {scene.index}: {scene.task}, precondition {verdict}",
        "",
        f"({PRECONDITIONS.get(scene.task, scene.task)}) pool: {scene.count} {COUNTS.get(scene.task, 'objects')}, "
        f"family {scene.family}, part {scene.part}",
        "",
        "| # | label | name | shape | position [m] | yaw [deg] | sensed voxels |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
        "#### Skill",
        "",
        _skill_line(scene),
        "",
        "#### Outcome",
        "",
        *_outcome_lines(scene),
        "",
        f"settle displacement {1000 * float(scene.outcome.get('settle_displacement', math.nan)):.3f} mm",
        "",
        "#### Sensor",
        "",
        f"noise level {sensor.get('noise_level', '?')}, {sensor.get('cameras', '?')} cameras, "
        f"fusion {sensor.get('fusion', '?')}, voxel {100 * float(scene.grid.voxel_size):.1f} cm, "
        f"grid {'x'.join(map(str, scene.grid.shape))}",
        "",
        "#### Skill and outcome as stored",
        "",
        *_json_block({"skill": scene.skill, "outcome": scene.outcome}),
    ]
    return "\n".join(lines)


def _dataset_text(reader: Any, chosen: Sequence[int], selection: SceneSelection) -> str:
    try:
        config = reader.config
    except ValueError:
        config = None
    kind = (
        f"relprecond task dataset, schema version {reader.metadata.get('schema_version')}, "
        f"task {reader.metadata.get('task', '?')}"
    )
    return dataset_text(reader, chosen, selection, kind=kind, config=config, hidden=("config", "packages", "schema"))


def log_task_scene(tracker: EntityTracker, scene: Any, config: TaskViewConfig) -> int:
    """Log one scene at the current time (see the module docstring); returns its sensed voxels."""
    voxels = 0
    grid = scene.grid
    tracker.log("scene/sensed", transform(grid.frame))
    tracker.log(
        "scene/workspace",
        transform(grid.frame),
        rr.Boxes3D(
            centers=[0.5 * (grid.lower + grid.upper)],
            half_sizes=[0.5 * (grid.upper - grid.lower)],
            colors=[colors.GRID],
            fill_mode=rr.components.FillMode.MajorWireframe,
        ),
    )
    for i, obj in enumerate(scene.objects):
        name, color = object_entity(i, obj), colors.object_color(i)
        tracker.log(f"scene/truth/{name}", transform(obj.pose), *shape_archetypes(obj.shape, color, label=object_label(i, obj)))
        if config.voxels != "off" and i < len(scene.masks):
            tracker.log(f"scene/sensed/{name}", voxel_archetype(scene.masks[i], grid, config.voxels, color))
        voxels += int(scene.masks[i].sum()) if i < len(scene.masks) else 0
    skill = _SKILLS.get(scene.task)
    if skill is not None:
        skill(tracker, scene)
    tracker.log("text/scene", rr.TextDocument(scene_text(scene), media_type=rr.MediaType.MARKDOWN))
    return voxels


def log_tasks(
    stream: rr.RecordingStream,
    reader: Any,
    chosen: Sequence[int],
    selection: SceneSelection,
    config: TaskViewConfig,
    *,
    overlay: Callable[[EntityTracker, Any], None] | None = None,
    skip_damaged: bool = False,
    progress: bool = False,
) -> TaskLogSummary:
    """Log the scenes ``chosen`` of a task file (``overlay`` adds to each scene, e.g. the predictions).

    Raises:
        ValueError: a chosen scene is damaged (with ``skip_damaged`` it is left out and listed instead), or none
            could be read.
    """

    summary = TaskLogSummary(task=str(reader.metadata.get("task", "")))
    stream.log("scene", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    stream.log(
        "text/dataset", rr.TextDocument(_dataset_text(reader, chosen, selection), media_type=rr.MediaType.MARKDOWN), static=True
    )
    tracker = EntityTracker(stream)
    for scene in iter_scenes(reader, chosen, skip_damaged=skip_damaged, skipped=summary.skipped, progress=progress):
        stream.set_time("scene", sequence=scene.index)
        summary.voxels += log_task_scene(tracker, scene, config)
        if overlay is not None:
            overlay(tracker, scene)
        tracker.next_scene()
        summary.task = summary.task or scene.task
        summary.scenes.append(scene.index)
        summary.objects += len(scene.objects)
        summary.positive += int(scene.label)
    if not summary.scenes:
        raise ValueError(f"none of the selected scenes of {reader.path} could be read: {'; '.join(summary.skipped[:3])}")
    return summary


def scene_views() -> list[rrb.Spatial3DView]:
    """The ground truth (objects and skill) and the sensed voxels (masks and skill), side by side."""
    return [
        rrb.Spatial3DView(
            name="ground truth",
            origin="/scene",
            contents=["+ /scene/**", "- /scene/sensed/**", "- /scene/workspace"],
            eye_controls=TASK_EYE,
        ),
        rrb.Spatial3DView(
            name="sensed voxels",
            origin="/scene",
            contents=["+ /scene/sensed/**", "+ /scene/skill/**", "+ /scene/workspace"],
            eye_controls=TASK_EYE,
        ),
    ]


def tasks_blueprint() -> rrb.Blueprint:
    """The default layout: ground truth and sensed voxels above, the scene's and the dataset's text below."""
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(*scene_views()),
            rrb.Tabs(
                rrb.TextDocumentView(name="scene", origin="/text/scene"),
                rrb.TextDocumentView(name="dataset", origin="/text/dataset"),
            ),
            row_shares=[3, 2],
        ),
        *panels("scene"),
    )
