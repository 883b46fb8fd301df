"""relsim pair datasets in Rerun: the objects, their pair voxels, every action and what it did.

Lengths in m, in the frame the dataset's poses are written in: the shapes, their pair voxels, every action's
commanded and observed displacement (red where the objects touched), contacts, paths, and the effects as
scalars [m, rad]. Timelines ``scene``, ``action`` and ``sample``. The entity tree: docs/design/viewer.md.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from relsim.datasets.format import DatasetRecoveredWarning, SceneRecord
from relsim.datasets.reader import DatasetReader
from relsim.datasets.shards import open_dataset
from relsim.physics import Effect
from relsim.scenes import PairScene
from relviz import colors
from relviz.layout import PAIR_EYE, VOXEL_EYE, panels
from relviz.selection import SceneSelection, choose_scenes, dataset_text, iter_scenes
from relviz.shapes import shape_archetypes, shape_summary, transform
from relviz.voxels import VoxelConfig, pair_masks, voxel_archetype
from relvox import Pose, pair_frame
from relvox.checks import positive
from relvox.options import option
from relvox.pose import rotation_from_quaternion

APPLICATION = "relviz-pairs"


@dataclass(frozen=True)
class PairViewConfig:
    """What the pair view draws.

    Attributes:
        voxels: the pair grid and its style.
        normal_length: drawn length of contact normals [m].
        trajectories: draw recorded trajectories (when the file has them).
    """

    voxels: VoxelConfig = field(default_factory=VoxelConfig)
    normal_length: float = 0.03
    trajectories: bool = option(True, help="draw recorded trajectories (when the file has them)")

    def __post_init__(self) -> None:
        positive("normal_length", self.normal_length)


@dataclass
class PairLogSummary:
    """What :func:`log_pairs` logged."""

    scenes: list[int] = field(default_factory=list)
    actions: int = 0
    samples: int = 0
    skipped: list[str] = field(default_factory=list)


def open_pairs(path: Path, *, allow_damaged: bool) -> DatasetReader:
    """A reader of the relsim dataset ``path``; a damaged or unfinished file is refused unless ``allow_damaged``
    (then its intact scenes are read, with a warning on stderr)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DatasetRecoveredWarning)
        reader = open_dataset(path)
    if reader.recovered:
        message = next((str(w.message) for w in caught if issubclass(w.category, DatasetRecoveredWarning)), "")
        if not allow_damaged:
            reader.close()
            raise ValueError(
                f"{path} is damaged or incomplete ({message.split('(', 1)[-1].split(')')[0]}); `relsim check {path}` tells "
                f"more; pass --allow-damaged to show its {len(reader.indices)} intact scenes"
            )
        print(f"relviz: warning: {message}", flush=True)
    return reader


def _rotation_matrix(vector: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a rotation vector [rad] (Rodrigues)."""
    angle = float(np.linalg.norm(vector))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(vector) / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def _vector(values: np.ndarray, digits: int = 3) -> str:
    return "(" + ", ".join(f"{v:.{digits}f}" for v in values) + ")"


def _scene_text(
    scene: PairScene, effects: Sequence[Effect], voxel_counts: tuple[int, int], voxel_note: str | None, config: VoxelConfig
) -> str:
    rows = []
    for name, obj in (("anchor", scene.anchor), ("referrant", scene.referrant)):
        rows.append(f"| {name} | {shape_summary(obj.shape)} | {_vector(obj.pose.position)} | {np.degrees(obj.pose.yaw):.1f} |")
    kinds = [a.kind for a in scene.actions]
    fixed = [a.magnitude for a in scene.actions if a.kind == "fixed"]
    adaptive = [a.magnitude for a in scene.actions if a.kind == "adaptive"]
    parts = []
    if fixed:
        parts.append(f"{len(fixed)} fixed at {fixed[0]:.3f} m")
    if adaptive:
        parts.append(f"{len(adaptive)} adaptive at {adaptive[0]:.3f} m")
    touched = sum(e.contact for e in effects)
    voxel_line = (
        f"pair voxels ({config.grid}^3, {100 * 2 * config.extent / config.grid:.2f} cm): "
        f"{voxel_counts[0]} anchor, {voxel_counts[1]} referrant"
    )
    if voxel_note:
        voxel_line += f"; not voxelized: {voxel_note}"
    return "\n".join(
        [
            f"### Scene {scene.index}",
            "",
            "| object | shape | position [m] | yaw [deg] |",
            "|---|---|---|---|",
            *rows,
            "",
            f"centre distance {scene.centre_distance:.3f} m; {len(kinds)} actions ({', '.join(parts)}); "
            f"contact in {touched} of {len(effects)}",
            "",
            voxel_line,
        ]
    )


def _action_text(scene: PairScene, number: int, effect: Effect) -> str:
    action = scene.actions[number]
    moved = float(np.linalg.norm(effect.delta_position))
    if action.is_release:
        commanded = [f"- released: the robot lets go; the referrant {effect.outcome}"]
        commanded.append(f"- delta p: {_vector(effect.delta_position)} m (anchor frame), |delta p| {moved:.3f} m")
    else:
        commanded = [
            f"- commanded: direction {_vector(action.direction, 2)}, {action.magnitude:.3f} m",
            f"- delta p: {_vector(effect.delta_position)} m (anchor frame), |delta p| {moved:.3f} m = "
            f"{moved / action.magnitude:.2f} of the commanded",
        ]
    lines = [
        f"### Scene {scene.index}, action {number + 1} of {len(scene.actions)} ({action.kind})",
        "",
        *commanded,
        f"- delta theta: {_vector(effect.delta_rotation, 4)} rad, |delta theta| {np.linalg.norm(effect.delta_rotation):.4f} rad",
        f"- voxel displacement: {tuple(int(v) for v in effect.voxel_displacement)}",
    ]
    if effect.contact:
        lines.append(
            f"- contact: yes, {effect.contact_samples} samples, {len(effect.contact_points)} points kept, mean "
            f"{_vector(effect.contact_mean)} m, peak penetration {1000 * effect.peak_penetration:.2f} mm"
        )
    else:
        lines.append("- contact: no")
    if len(effect.trajectory):
        lines.append(f"- trajectory: {len(effect.trajectory)} samples")
    return "\n".join(lines)


class _Clock:
    """The three timelines' counters."""

    def __init__(self) -> None:
        self.action = 0
        self.sample = 0

    def set(self, stream: rr.RecordingStream, scene: int) -> None:
        stream.set_time("scene", sequence=scene)
        stream.set_time("action", sequence=self.action)
        stream.set_time("sample", sequence=self.sample)


_SCALARS = {
    "effects/delta_p": ["x", "y", "z"],
    "effects/delta_p_norm": ["|delta p|"],
    "effects/delta_theta": ["x", "y", "z"],
    "effects/delta_theta_norm": ["|delta theta|"],
    "effects/contact": ["contact"],
    "effects/moved_fraction": ["moved / commanded"],
}


def _log_static(stream: rr.RecordingStream) -> None:
    stream.log("scene", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for path, names in _SCALARS.items():
        stream.log(path, rr.SeriesPoints(names=names, marker_sizes=[2.0] * len(names)), static=True)


def _log_scene(
    stream: rr.RecordingStream, record: SceneRecord, clock: _Clock, config: PairViewConfig, columns: dict[str, list]
) -> tuple[int, int]:
    """Log one scene; returns (actions, samples) logged."""
    scene, effects = record.scene, record.effects
    clock.set(stream, scene.index)
    anchor_pose = scene.anchor.pose
    to_anchor = anchor_pose.rotation.T
    stream.log("scene/anchor", transform(anchor_pose), *shape_archetypes(scene.anchor.shape, colors.ANCHOR, label="anchor"))
    stream.log(
        "scene/referrant",
        transform(scene.referrant.pose),
        *shape_archetypes(scene.referrant.shape, colors.REFERRANT, label="referrant"),
    )
    stream.log("scene/anchor_frame", transform(anchor_pose))
    voxels = config.voxels
    counts, note = (0, 0), None
    if voxels.style != "off":
        masks, note = pair_masks(scene.anchor, scene.referrant, voxels)
        layout = voxels.layout
        stream.log("scene/voxels", transform(pair_frame(scene.anchor)))
        bounds = rr.Boxes3D(
            centers=[0.5 * (layout.lower + layout.upper)],
            half_sizes=[0.5 * (layout.upper - layout.lower)],
            colors=[colors.GRID],
            fill_mode=rr.components.FillMode.MajorWireframe,
        )
        stream.log("scene/voxels/bounds", bounds)
        stream.log("scene/voxels/anchor", voxel_archetype(masks[1], layout, voxels.style, colors.ANCHOR))
        stream.log("scene/voxels/referrant", voxel_archetype(masks[2], layout, voxels.style, colors.REFERRANT))
        counts = (int(masks[1].sum()), int(masks[2].sum()))
    stream.log("text/scene", rr.TextDocument(_scene_text(scene, effects, counts, note, voxels), media_type=rr.MediaType.MARKDOWN))

    # Every action at once, in the anchor frame.
    start = to_anchor @ (scene.referrant.pose.position - anchor_pose.position)
    start_rotation = to_anchor @ scene.referrant.pose.rotation
    commanded = np.array([a.displacement for a in scene.actions]).reshape(-1, 3)
    observed = np.array([e.delta_position for e in effects]).reshape(-1, 3)
    touched = np.array([e.contact for e in effects], dtype=bool)
    action_colors = np.where(touched[:, None], colors.CONTACT_ACTION, colors.FREE_ACTION).astype(np.uint8)
    origins = np.repeat(start[None], len(effects), axis=0)
    radii = [0.002 if a.kind == "fixed" else 0.001 for a in scene.actions]
    stream.log(
        "scene/anchor_frame/actions/commanded", rr.Arrows3D(origins=origins, vectors=commanded, colors=action_colors, radii=radii)
    )
    stream.log(
        "scene/anchor_frame/actions/observed", rr.Arrows3D(origins=origins, vectors=observed, colors=colors.OBSERVED, radii=0.001)
    )
    points = [e.contact_points for e in effects if len(e.contact_points)]
    stream.log(
        "scene/anchor_frame/actions/contacts",
        rr.Points3D(np.concatenate(points) if points else np.zeros((0, 3)), colors=colors.CONTACT_POINT, radii=0.002),
    )
    with_paths = config.trajectories and any(len(e.trajectory) for e in effects)
    if with_paths:
        strips = [np.vstack([start, e.trajectory[:, :3]]) for e in effects if len(e.trajectory)]
        stream.log("scene/anchor_frame/actions/paths", rr.LineStrips3D(strips, colors=colors.PATH, radii=0.0008))
    else:
        stream.log("scene/anchor_frame/actions/paths", rr.LineStrips3D([]))

    # The moved referrant's shape once per scene; its pose per action (or trajectory sample) below.
    stream.log(
        "scene/anchor_frame/action/referrant",
        *shape_archetypes(scene.referrant.shape, colors.MOVED_REFERRANT, fill_mode="wireframe"),
    )
    samples = 0
    for number, (action, effect) in enumerate(zip(scene.actions, effects, strict=True)):
        clock.set(stream, scene.index)
        base = "scene/anchor_frame/action"
        color = colors.CONTACT_ACTION if effect.contact else colors.FREE_ACTION
        label = [f"action {number + 1}"]
        stream.log(
            f"{base}/commanded",
            rr.Arrows3D(origins=[start], vectors=[action.displacement], colors=[color], radii=0.004, labels=label),
        )
        stream.log(
            f"{base}/observed",
            rr.Arrows3D(origins=[start], vectors=[effect.delta_position], colors=[colors.OBSERVED], radii=0.003),
        )
        stream.log(
            f"{base}/contacts", rr.Points3D(effect.contact_points.reshape(-1, 3), colors=colors.CONTACT_POINT, radii=0.004)
        )
        stream.log(
            f"{base}/normals",
            rr.Arrows3D(
                origins=effect.contact_points.reshape(-1, 3),
                vectors=effect.contact_normals.reshape(-1, 3) * config.normal_length,
                colors=colors.NORMAL,
                radii=0.001,
            ),
        )
        stream.log(
            f"{base}/contact_mean",
            rr.Points3D(
                effect.contact_mean[None] if effect.contact else np.zeros((0, 3)), colors=colors.CONTACT_ACTION, radii=0.006
            ),
        )
        trajectory = effect.trajectory if with_paths else np.zeros((0, 7))
        stream.log(
            f"{base}/path",
            rr.LineStrips3D([np.vstack([start, trajectory[:, :3]])] if len(trajectory) else [], colors=colors.PATH, radii=0.002),
        )
        stream.log("text/action", rr.TextDocument(_action_text(scene, number, effect), media_type=rr.MediaType.MARKDOWN))
        row = [clock.action, clock.sample, scene.index]
        if len(trajectory):
            for pose in trajectory:
                stream.set_time("sample", sequence=clock.sample)
                # relsim writes trajectory poses in the anchor frame (position and orientation).
                stream.log(f"{base}/referrant", transform(Pose(pose[:3], rotation_from_quaternion(pose[3:]))))
                clock.sample += 1
                samples += 1
        else:
            end = Pose(start + effect.delta_position, _rotation_matrix(effect.delta_rotation) @ start_rotation)
            stream.log(f"{base}/referrant", transform(end))
            clock.sample += 1
        moved = float(np.linalg.norm(effect.delta_position))
        columns["time"].append(row)
        columns["effects/delta_p"].append(effect.delta_position)
        columns["effects/delta_p_norm"].append([moved])
        columns["effects/delta_theta"].append(effect.delta_rotation)
        columns["effects/delta_theta_norm"].append([float(np.linalg.norm(effect.delta_rotation))])
        columns["effects/contact"].append([float(effect.contact)])
        columns["effects/moved_fraction"].append([np.nan if action.is_release else moved / action.magnitude])
        clock.action += 1
    return len(effects), samples


def _send_scalars(stream: rr.RecordingStream, columns: dict[str, list]) -> None:
    if not columns["time"]:
        return
    time = np.array(columns["time"], dtype=np.int64)
    for path in _SCALARS:
        values = np.array(columns[path], dtype=np.float64)
        rows = ~np.isnan(values).any(axis=1)  # a release has no moved fraction: nothing was commanded
        indexes = [
            rr.TimeColumn("action", sequence=time[rows, 0]),
            rr.TimeColumn("sample", sequence=time[rows, 1]),
            rr.TimeColumn("scene", sequence=time[rows, 2]),
        ]
        stream.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=values[rows]))


def log_pairs(
    stream: rr.RecordingStream,
    reader: DatasetReader,
    selection: SceneSelection,
    config: PairViewConfig,
    *,
    skip_damaged: bool = False,
    progress: bool = False,
) -> PairLogSummary:
    """Log the selected scenes of a relsim dataset (see the module docstring for the entities).

    Raises:
        ValueError: the selection names none of the file's scenes, or a selected scene is damaged (with
            ``skip_damaged`` such scenes are left out and listed in the summary instead).
    """
    chosen = choose_scenes(reader, selection)
    summary = PairLogSummary()
    _log_static(stream)
    stream.log(
        "text/dataset",
        rr.TextDocument(
            dataset_text(
                reader,
                chosen,
                selection,
                kind=f"relsim pair dataset, schema version {reader.metadata.get('schema_version')}",
                config=reader.config,
                hidden=("config", "packages"),
            ),
            media_type=rr.MediaType.MARKDOWN,
        ),
        static=True,
    )
    columns: dict[str, list] = {"time": [], **{path: [] for path in _SCALARS}}
    clock = _Clock()
    for record in iter_scenes(reader, chosen, skip_damaged=skip_damaged, skipped=summary.skipped, progress=progress):
        actions, samples = _log_scene(stream, record, clock, config, columns)
        _send_scalars(stream, columns)  # per scene, so that a viewer streaming it in plots as it goes
        columns = {key: [] for key in columns}
        summary.scenes.append(record.scene.index)
        summary.actions += actions
        summary.samples += samples
    if not summary.scenes:
        raise ValueError(f"none of the selected scenes of {reader.path} could be read: {'; '.join(summary.skipped[:3])}")
    return summary


def pairs_blueprint() -> rrb.Blueprint:
    """The default layout: the scene in 3-D, the pair voxels, the effect plots and the texts."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(
                    name="scene", origin="/scene", contents=["+ /scene/**", "- /scene/voxels/**"], eye_controls=PAIR_EYE
                ),
                rrb.Horizontal(
                    rrb.TimeSeriesView(
                        name="delta p [m]", origin="/effects", contents=["+ /effects/delta_p", "+ /effects/delta_p_norm"]
                    ),
                    rrb.TimeSeriesView(
                        name="delta theta [rad]",
                        origin="/effects",
                        contents=["+ /effects/delta_theta", "+ /effects/delta_theta_norm"],
                    ),
                    rrb.TimeSeriesView(
                        name="contact, moved / commanded",
                        origin="/effects",
                        contents=["+ /effects/contact", "+ /effects/moved_fraction"],
                    ),
                ),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.Spatial3DView(
                    name="pair voxels",
                    origin="/scene",
                    eye_controls=VOXEL_EYE,
                    contents=[
                        "+ /scene/voxels/**",
                        "+ /scene/anchor_frame/action/commanded",
                        "+ /scene/anchor_frame/action/contacts",
                    ],
                ),
                rrb.Tabs(
                    rrb.TextDocumentView(name="action", origin="/text/action"),
                    rrb.TextDocumentView(name="scene", origin="/text/scene"),
                    rrb.TextDocumentView(name="dataset", origin="/text/dataset"),
                ),
                row_shares=[3, 2],
            ),
            column_shares=[3, 2],
        ),
        *panels("action"),
    )
