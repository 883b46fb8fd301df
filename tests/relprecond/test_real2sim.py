"""The Real2Sim plugin: the exact box cover, unstacking and sweeping on small hand-built voxel scenes."""

from __future__ import annotations

import numpy as np
import pytest

from relprecond.inputs import build_inputs
from relprecond.plugins import ModelContext, load_registry
from relprecond.plugins import real2sim as r2s
from relprecond.schema import TaskScene
from relvox import Cuboid, Cylinder, Pose, SceneObject, scene_channels, voxelize
from relvox.sensor import workspace_grid

GRID = workspace_grid()
UNSTACK_LABELS = ("remove", "block")


def _task_scene(index: int, objects: list[SceneObject], label: bool, task: str, label_names: tuple[str, ...]) -> TaskScene:
    masks = np.stack([voxelize(obj, GRID) for obj in objects])
    return TaskScene(
        index=index,
        task=task,
        objects=tuple(objects),
        label=label,
        count=len(objects),
        family="standard",
        part="train",
        skill={},
        outcome={},
        sensor={},
        grid=GRID,
        masks=masks,
        scene_grid=scene_channels(masks, labels=[o.label for o in objects], ids=True, label_names=label_names),
        channels=("occupancy", "ids", *label_names),
    )


def _tower(index: int, *, remove_top: bool) -> TaskScene:
    """Two 8 x 4 x 3 cm blocks, the upper one 3 cm off the lower one's centre (it stands on it, and falls
    without it); the one marked for removal is the top (stable) or the bottom (unstable)."""
    bottom = SceneObject(Cuboid((0.08, 0.04, 0.03)), Pose.from_xyz_yaw((0.0, 0.0, 0.015)), "block" if remove_top else "remove")
    top = SceneObject(Cuboid((0.08, 0.04, 0.03)), Pose.from_xyz_yaw((0.03, 0.0, 0.045)), "remove" if remove_top else "block")
    return _task_scene(index, [bottom, top], remove_top, "unstack", UNSTACK_LABELS)


def _row(index: int, *, off_line: float) -> TaskScene:
    """Three objects in a row along x on the table; the middle one ``off_line`` metres beside the line."""
    objects = [
        SceneObject(Cuboid((0.04, 0.04, 0.05)), Pose.from_xyz_yaw((-0.08, 0.0, 0.025)), name="a"),
        SceneObject(Cylinder(radius=0.02, height=0.05), Pose.from_xyz_yaw((0.0, off_line, 0.025)), name="b"),
        SceneObject(Cuboid((0.04, 0.04, 0.05)), Pose.from_xyz_yaw((0.08, 0.0, 0.025)), name="c"),
    ]
    return _task_scene(index, objects, off_line == 0.0, "sweep", ())


def _covered(boxes: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    count = np.zeros(shape, dtype=np.int64)
    for low, high in boxes:
        count[low[0] : high[0], low[1] : high[1], low[2] : high[2]] += 1
    return count


@pytest.mark.parametrize("fill", [0.1, 0.5, 0.9, 1.0])
def test_box_cover_is_exact_and_disjoint(fill: float) -> None:
    rng = np.random.default_rng(int(fill * 10))
    for _ in range(5):
        shape = tuple(int(n) for n in rng.integers(1, 9, size=3))
        mask = rng.random(shape) < fill
        boxes = r2s.box_cover(mask)
        assert boxes.shape[1:] == (2, 3) and (boxes[:, 1] > boxes[:, 0]).all()
        count = _covered(boxes, shape)
        assert count.max(initial=0) <= 1  # disjoint
        assert np.array_equal(count == 1, mask)  # the union is the mask


def test_box_cover_merges_solids() -> None:
    mask = np.zeros((20, 20, 20), dtype=bool)
    mask[3:11, 5:9, 0:3] = True
    assert r2s.box_cover(mask).tolist() == [[[3, 5, 0], [11, 9, 3]]]
    mask[3:5, 5:7, 3] = True  # a bump on top: two boxes at most
    assert len(r2s.box_cover(mask)) == 2
    assert r2s.box_cover(np.zeros((4, 4, 4), dtype=bool)).shape == (0, 2, 3)


def test_voxel_body_has_the_voxels_volume_and_place() -> None:
    obj = SceneObject(Cylinder(radius=0.03, height=0.04), Pose.from_xyz_yaw((0.1, -0.05, 0.02)))
    mask = voxelize(obj, GRID)
    body = r2s.voxel_body(mask, GRID, name="c")
    volume = sum(part.shape.volume() for part in body.parts)
    assert volume == pytest.approx(mask.sum() * GRID.voxel_size**3)
    assert len(body.parts) < mask.sum() / 4
    bounds = body.world_bounds()
    assert np.allclose(bounds[0], [0.07, -0.08, 0.0], atol=1e-9) and np.allclose(bounds[1], [0.13, -0.02, 0.04], atol=1e-9)


def test_unstack_tower_and_threshold_choice() -> None:
    r2s.clear_cache()
    scenes = [_tower(0, remove_top=False), _tower(1, remove_top=True)]
    inputs = build_inputs(scenes, {"scene"}, UNSTACK_LABELS)
    model = load_registry(external=False).get("real2sim").factory(ModelContext("unstack", UNSTACK_LABELS, None, None, 0))
    model.fit(inputs[:1], np.array([False]), inputs[1:], np.array([True]))
    moves = model.simulation.unstack_moves(inputs)  # cached: no second simulation
    assert r2s.STATS["simulated"] == 2 and r2s.STATS["cached"] == 2
    assert moves[0] > 0.02  # the top block falls off
    assert moves[1] < 0.0005  # the bottom block stays
    assert model.threshold == r2s.THRESHOLDS[0]  # every threshold separates them: the smallest
    assert model.train_f1[model.threshold] == 1.0
    assert model.predict(inputs).tolist() == [0.0, 1.0]


def test_threshold_choice_best_f1_smallest_on_ties() -> None:
    class Moves:
        def __init__(self, moves: list[float]) -> None:
            self.moves = np.array(moves)

        def unstack_moves(self, scenes: list[int]) -> np.ndarray:
            return self.moves[scenes]

    # stable scenes move 0.8 and 1.8 mm, unstable ones 3.5 and 10 mm: 2 and 3 mm separate them (the smaller wins).
    model = r2s.Real2SimUnstack(Moves([0.0008, 0.0018, 0.0035, 0.01]))
    model.fit([0, 1], np.array([True, True]), [2, 3], np.array([False, False]))
    assert model.threshold == 0.002
    assert model.train_f1[0.002] == model.train_f1[0.003] == 1.0 > model.train_f1[0.0015]
    assert model.predict([3, 0, 1]).tolist() == [0.0, 1.0, 1.0]
    with pytest.raises(RuntimeError):
        r2s.Real2SimUnstack(Moves([0.0])).predict([0])


def test_sweep_line_succeeds_and_off_line_fails() -> None:
    r2s.clear_cache()
    scenes = [_row(0, off_line=0.0), _row(1, off_line=0.1)]
    inputs = build_inputs(scenes, {"scene"}, ())
    model = load_registry(external=False).get("real2sim").factory(ModelContext("sweep", (), None, None, 0))
    model.fit(inputs, np.array([True, False]), [], np.zeros(0, bool))  # nothing to choose
    assert model.predict(inputs).tolist() == [1.0, 0.0]
    assert r2s.STATS["simulated"] == 2
    assert model.predict(inputs[::-1]).tolist() == [0.0, 1.0] and r2s.STATS["simulated"] == 2  # cached


def test_sweep_tool_follows_the_sensed_objects() -> None:
    scene = _row(0, off_line=0.0)
    tool, displacement, _ = r2s.tool_for(r2s.sensed_objects(list(scene.masks), GRID), r2s.SweepConfig())
    front = tool.pose.position[0] + 0.5 * tool.shape.size[0]
    assert front == pytest.approx(-0.10 - 0.02)  # smallest x of the voxels minus the start gap
    assert tool.pose.position[1] == pytest.approx(0.0, abs=1e-9)
    assert tool.pose.position[2] == pytest.approx(0.025)  # the median centroid height
    assert displacement[0] == pytest.approx(0.10 + 0.05 + 0.12)


def test_registered_for_sweep_and_unstack_only() -> None:
    model = load_registry(external=False).get("real2sim")
    assert model.consumes == frozenset({"scene"})
    assert model.applies_to("sweep") and model.applies_to("unstack") and not model.applies_to("cut")
    assert model.description
    with pytest.raises(ValueError, match="cut"):
        model.factory(ModelContext("cut", ("knife", "food", "distractor"), None, None, 0))
