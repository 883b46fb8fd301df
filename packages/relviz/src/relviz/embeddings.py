"""Relation embeddings in Rerun: a 3-D PCA of the embeddings, coloured by effects, linked to the scenes.

The embeddings come from ``relembed embed`` (an .npz) or a checkpoint and relsim datasets; each scene is
coloured by its contact share (0..1) and its mean position ratio (dimensionless, clipped to [0, 1]). The
``row`` timeline walks the scenes and highlights each one's point. Entities: docs/design/viewer.md.
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from relviz import colors
from relviz.layout import PAIR_EYE, panels
from relviz.selection import SceneSelection
from relviz.shapes import shape_archetypes, shape_summary, transform
from relvox import SceneObject

if TYPE_CHECKING:
    from relembed.data import SceneTable

APPLICATION = "relviz-embeddings"
#: The projected points lie within about +-1 (see :func:`display_scale`).
PCA_EYE = rrb.EyeControls3D(position=(1.0, -1.4, 0.8), look_target=(0.0, 0.0, 0.0), eye_up=(0.0, 0.0, 1.0))


@dataclass
class EmbeddingTable:
    """Embeddings and what is known about their scenes, one row per scene.

    Attributes:
        embeddings: (N, D) float32 relation embeddings.
        sources: (shard path, scene index) per row.
        contact: (N,) fraction of the scene's actions with contact.
        position_ratio: (N,) mean |dp_r| over the scene's actions.
        anchors, referrants: the scene objects per row.
        origin: one line on where the embeddings came from.
        files: the input files (for the recording id).
    """

    embeddings: np.ndarray
    sources: list[tuple[str, int]]
    contact: np.ndarray
    position_ratio: np.ndarray
    anchors: list[SceneObject]
    referrants: list[SceneObject]
    origin: str
    files: list[Path]


def _selected_rows(sources: Sequence[tuple[str, int]], selection: SceneSelection, what: str) -> np.ndarray:
    wanted = set(selection.pick([index for _, index in sources]))
    rows = np.array([row for row, (_, index) in enumerate(sources) if index in wanted], dtype=np.int64)
    if len(rows) < 2:
        raise ValueError(f"--scenes {selection.text} selects {len(rows)} scene(s) of {what}: a projection needs at least 2")
    return rows


def _effects(table: SceneTable, rows: np.ndarray, reading: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(contact fraction, mean |dp_r|) per row; ``reading`` is the run's position-ratio reading, if it has one."""
    contact = np.asarray(table.contact)[rows].astype(np.float64).mean(axis=1)
    ratios = table.position_ratio(reading) if reading else table.position_ratio()  # (N, A, 3)
    ratio = np.linalg.norm(np.asarray(ratios)[rows], axis=-1).mean(axis=1)
    return contact, ratio


def from_checkpoint(checkpoint: Path, data: Sequence[Path], selection: SceneSelection, *, device: str = "cpu") -> EmbeddingTable:
    """Embed the selected scenes of ``data`` with the encoder of a relembed checkpoint."""
    import torch

    from relembed.checkpoint import load_checkpoint
    from relembed.data import load_scenes
    from relembed.inference import embed_table

    run = load_checkpoint(Path(checkpoint), device=device)
    table = load_scenes([Path(p) for p in data])
    rows = _selected_rows(table.sources, selection, ", ".join(str(p) for p in data))
    with torch.inference_mode():
        embeddings = embed_table(run, table, rows, device=device).float().cpu().numpy()
    contact, ratio = _effects(table, rows, getattr(run.config, "position_ratio", None))
    model, grid = getattr(run.config, "model", "?"), getattr(run.config, "grid", "?")
    return EmbeddingTable(
        embeddings,
        [table.sources[r] for r in rows],
        contact,
        ratio,
        [table.anchors[r] for r in rows],
        [table.referrants[r] for r in rows],
        f"{Path(checkpoint).name} (epoch {run.epoch}, {model}, grid {grid}) on {', '.join(Path(p).name for p in data)}",
        [Path(checkpoint), *(Path(p) for p in data)],
    )


def read_npz(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(embeddings (N, D), shards (N,) str, indices (N,) int) of a ``relembed embed`` file."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            missing = {"embeddings", "shards", "indices"} - set(archive.files)
            if missing:
                raise ValueError(f"{path} is an .npz but not `relembed embed` output (it lacks {', '.join(sorted(missing))})")
            embeddings, shards, indices = archive["embeddings"], archive["shards"], archive["indices"]
    except (OSError, zipfile.BadZipFile, EOFError) as error:
        raise ValueError(f"{path} is not a readable .npz file ({error})") from None
    if embeddings.ndim != 2 or len(shards) != len(embeddings) or len(indices) != len(embeddings):
        raise ValueError(
            f"{path}: embeddings {embeddings.shape}, shards {shards.shape} and indices {indices.shape} do not match "
            "((N, D), (N,), (N,))"
        )
    return embeddings.astype(np.float32), shards.astype(str), indices.astype(np.int64)


def from_npz(path: Path, data: Sequence[Path] | None, selection: SceneSelection) -> EmbeddingTable:
    """The embeddings of a ``relembed embed`` file; their scenes are read from ``data`` or, by default, from the
    shards the file names (matched by file name and scene index)."""
    from relembed.data import load_scenes

    embeddings, shards, indices = read_npz(Path(path))
    if data:
        paths = [Path(p) for p in data]
    else:
        paths = [Path(s) for s in dict.fromkeys(shards.tolist())]
        absent = [str(p) for p in paths if not p.is_file()]
        if absent:
            raise ValueError(f"{path} names datasets that are not here ({', '.join(absent[:3])}): pass them with --data")
    table = load_scenes(paths)
    position = {(Path(shard).name, index): row for row, (shard, index) in enumerate(table.sources)}
    if len(position) != len(table.sources):
        raise ValueError("the datasets share file names and scene indices: pass datasets with distinct file names")
    keys = [(Path(shard).name, int(index)) for shard, index in zip(shards, indices, strict=True)]
    lacking = [key for key in keys if key not in position]
    if lacking:
        name, index = lacking[0]
        raise ValueError(
            f"{path} holds embeddings of {len(lacking)} scenes that the datasets lack (e.g. scene {index} of {name}): "
            "pass the datasets it was made from with --data"
        )
    rows_here = _selected_rows([(shard, int(index)) for shard, index in zip(shards, indices, strict=True)], selection, str(path))
    table_rows = np.array([position[keys[r]] for r in rows_here], dtype=np.int64)
    contact, ratio = _effects(table, table_rows)
    return EmbeddingTable(
        embeddings[rows_here],
        [table.sources[r] for r in table_rows],
        contact,
        ratio,
        [table.anchors[r] for r in table_rows],
        [table.referrants[r] for r in table_rows],
        f"{Path(path).name} ({len(embeddings)} embeddings of size {embeddings.shape[1]})",
        [Path(path), *paths],
    )


def project(embeddings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N, 3) PCA coordinates, (3,) explained variance ratios) of (N, D) embeddings (scikit-learn's PCA,
    exact SVD; fewer than 3 components, when N or D allow no more, are padded with zeros)."""
    from sklearn.decomposition import PCA

    data = np.asarray(embeddings, dtype=np.float64)
    if len(data) < 2:
        raise ValueError(f"a projection needs at least 2 embeddings, got {len(data)}")
    if not np.all(np.isfinite(data)):
        raise ValueError("the embeddings hold NaN or inf values (a diverged encoder?)")
    components = min(3, len(data), data.shape[1])
    pca = PCA(n_components=components, svd_solver="full")
    coords = np.zeros((len(data), 3))
    coords[:, :components] = pca.fit_transform(data)
    explained = np.zeros(3)
    explained[:components] = pca.explained_variance_ratio_
    return coords, explained


def display_scale(coords: np.ndarray) -> float:
    """The factor that makes the largest extent of the projected points 1 (the viewer's camera clips tiny scenes)."""
    span = float(np.ptp(coords, axis=0).max()) if len(coords) else 0.0
    return 1.0 / span if span > 0 else 1.0


def log_embeddings(
    stream: rr.RecordingStream, table: EmbeddingTable, coords: np.ndarray, explained: np.ndarray, *, progress: bool = False
) -> None:
    """Log the projection, the colourings and the linked scenes (see the module docstring)."""
    from tqdm import tqdm

    labels = [f"scene {index}" for _, index in table.sources]
    scale = display_scale(coords)
    shown = coords * scale
    radius = 0.015
    stream.log("scene", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    stream.log(
        "embedding/by_contact",
        rr.Points3D(shown, colors=colors.colormap(table.contact), radii=radius, labels=labels),
        static=True,
    )
    stream.log(
        "embedding/by_position_ratio",
        rr.Points3D(shown, colors=colors.colormap(table.position_ratio), radii=radius, labels=labels),
        static=True,
    )
    summary = [
        f"### Relation embeddings: {len(coords)} scenes",
        "",
        f"- source: {table.origin}",
        f"- PCA to 3-D; explained variance {', '.join(f'{v:.3f}' for v in explained)} (sum {explained.sum():.3f}); "
        f"drawn x {scale:.4g} (the largest extent is 1)",
        "- colours: viridis, dark = 0, yellow = 1; contact = share of a scene's actions with contact; position ratio = "
        "mean |dp_r| over its actions (relembed's definition), clipped to [0, 1]",
        "- scrub the `row` timeline to walk through the scenes: the white point is the current one",
    ]
    stream.log("text/embedding", rr.TextDocument("\n".join(summary), media_type=rr.MediaType.MARKDOWN), static=True)
    for row in tqdm(range(len(coords)), desc="logging scenes", unit="scene", disable=not progress, leave=False):
        stream.set_time("row", sequence=row)
        shard, index = table.sources[row]
        anchor, referrant = table.anchors[row], table.referrants[row]
        stream.log(
            "embedding/current",
            rr.Points3D(shown[row : row + 1], colors=[colors.HIGHLIGHT], radii=3 * radius, labels=[labels[row]]),
        )
        stream.log("scene/anchor", transform(anchor.pose), *shape_archetypes(anchor.shape, colors.ANCHOR, label="anchor"))
        stream.log(
            "scene/referrant", transform(referrant.pose), *shape_archetypes(referrant.shape, colors.REFERRANT, label="referrant")
        )
        text = [
            f"### Row {row}: scene {index} of {Path(shard).name}",
            "",
            f"- anchor: {shape_summary(anchor.shape)}; referrant: {shape_summary(referrant.shape)} at "
            f"{np.linalg.norm(referrant.pose.position - anchor.pose.position):.3f} m",
            f"- contact in {table.contact[row]:.2f} of the actions; mean |dp_r| {table.position_ratio[row]:.3f}",
            f"- PCA coordinates ({', '.join(f'{v:.3f}' for v in coords[row])})",
            f"- replay it: `relviz replay {shard} --scenes {index} --save scene_{index}.rrd`",
        ]
        stream.log("text/row", rr.TextDocument("\n".join(text), media_type=rr.MediaType.MARKDOWN))


def embeddings_blueprint() -> rrb.Blueprint:
    """Two PCA views (by contact, by position ratio), the current scene and the texts."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                name="PCA, coloured by contact",
                origin="/embedding",
                contents=["+ /embedding/by_contact", "+ /embedding/current"],
                eye_controls=PCA_EYE,
                line_grid=rrb.LineGrid3D(visible=False),
            ),
            rrb.Spatial3DView(
                name="PCA, coloured by position ratio",
                origin="/embedding",
                contents=["+ /embedding/by_position_ratio", "+ /embedding/current"],
                eye_controls=PCA_EYE,
                line_grid=rrb.LineGrid3D(visible=False),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(name="scene", origin="/scene", eye_controls=PAIR_EYE),
                rrb.Tabs(
                    rrb.TextDocumentView(name="row", origin="/text/row"),
                    rrb.TextDocumentView(name="embedding", origin="/text/embedding"),
                ),
            ),
        ),
        *panels("row"),
    )
