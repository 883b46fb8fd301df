"""relviz replay of relprecond task datasets: objects, sensed masks, skills and outcomes read back from the .rrd."""

import warnings

import numpy as np
import pytest

from relprecond.schema import TASK_FORMAT
from relprecond.tasks.cutting_rules import stroke_volume
from relsim.datasets.reader import DatasetReader, detect_format
from relviz import colors
from relviz.detect import detect
from relviz.readback import blueprint_views, read_recording
from relviz.tasks import object_entity

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relviz-data")


def scenes_of(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with DatasetReader(path, format=TASK_FORMAT) as reader:
            return list(reader)


def packed(color):
    """A colour as Rerun stores it (0xRRGGBBAA)."""
    r, g, b, a = color
    return (r << 24) | (g << 16) | (b << 8) | a


@pytest.fixture(scope="module")
def saved(task_files, tmp_path_factory):
    """{task: .rrd of `relviz replay TASK.mcap --save`}."""
    from relviz.cli import main

    folder = tmp_path_factory.mktemp("tasks-replay")
    out = {}
    for task, path in task_files.items():
        out[task] = folder / f"{task}.rrd"
        assert main(["replay", str(path), "--save", str(out[task]), "--no-progress"]) == 0
    return out


def test_task_files_are_recognised(task_files):
    for path in task_files.values():
        assert detect(path).kind == "task" and detect_format(path) is TASK_FORMAT


def test_cut_objects_masks_stroke_and_obstacles(saved, task_files):
    scenes = scenes_of(task_files["cut"])
    assert [len(s.objects) for s in scenes] == [3, 2] and [s.label for s in scenes] == [False, True]
    contents = read_recording(saved["cut"])
    assert contents.application_id == "relviz-tasks" and contents.recording_id.startswith("tasks-")
    assert {"/scene/truth/0_knife", "/scene/truth/1_food", "/scene/truth/2_distractor"} <= contents.entities
    assert {"/scene/sensed/0_knife", "/scene/sensed/1_food", "/scene/sensed/2_distractor"} <= contents.entities
    for scene in scenes:
        at = scene.index
        for i, obj in enumerate(scene.objects):
            truth = f"/scene/truth/{object_entity(i, obj)}"
            np.testing.assert_allclose(
                contents.at(truth, "Transform3D:translation", "scene", at), [[obj.pose.position]], atol=1e-6
            )
            # The sensed mask, voxel by voxel, in the object's colour.
            sensed = f"/scene/sensed/{object_entity(i, obj)}"
            (centres,) = contents.at(sensed, "Boxes3D:centers", "scene", at)
            expected = scene.grid.index_to_points(np.argwhere(scene.masks[i]))
            assert len(centres) == scene.masks[i].sum() > 0
            np.testing.assert_allclose(centres, expected, atol=1e-6)
            assert contents.at(sensed, "Boxes3D:colors", "scene", at) == [[packed(colors.object_color(i))]]
        # The knife is its two boxes: handle and blade.
        knife = scene.objects[0].shape
        (boxes,) = contents.at("/scene/truth/0_knife", "Boxes3D:half_sizes", "scene", at)
        np.testing.assert_allclose(boxes, [0.5 * np.array(box.size) for _, box in knife.boxes()], atol=1e-6)
        (centres,) = contents.at("/scene/truth/0_knife", "Boxes3D:centers", "scene", at)
        np.testing.assert_allclose(centres, [centre for centre, _ in knife.boxes()], atol=1e-6)
        # The stroke volume is relprecond's, an oriented box.
        volume = stroke_volume(scene.objects[0])
        np.testing.assert_allclose(
            contents.at("/scene/skill/stroke", "Transform3D:translation", "scene", at), [[volume.frame.position]], atol=1e-6
        )
        np.testing.assert_allclose(
            contents.at("/scene/skill/stroke", "Boxes3D:half_sizes", "scene", at),
            [[0.5 * (volume.upper - volume.lower)]],
            atol=1e-6,
        )
    # Scene 0's cup stands in the stroke: an obstacle. Scene 1 has no cup: its entities are cleared there.
    assert contents.at("/scene/skill/obstacles", "Boxes3D:labels", "scene", 0) == [["2 obstacle"]]
    for entity in ("/scene/truth/2_distractor", "/scene/sensed/2_distractor", "/scene/skill/obstacles"):
        assert [dict(point)["scene"] for point, _ in contents.rows(entity, "Clear:is_recursive")] == [1]
    texts = contents.values("/text/scene", "TextDocument:text")
    assert len(texts) == 2
    assert (
        "Scene 0: cut, precondition **does not hold**" in texts[0][0]
        and "stroke clear: **no** (obstacles: objects 2)" in texts[0][0]
    )
    assert "Scene 1: cut, precondition **holds**" in texts[1][0] and "edge contact: yes" in texts[1][0]
    assert "relprecond task dataset" in contents.values("/text/dataset", "TextDocument:text")[0][0]


def test_the_default_blueprint(saved):
    assert blueprint_views(saved["cut"]) == [
        ("dataset", "TextDocument"),
        ("ground truth", "3D"),
        ("scene", "TextDocument"),
        ("sensed voxels", "3D"),
    ]


def test_unstack_highlights_the_removed_block_and_the_displacements(saved, task_files):
    scenes = scenes_of(task_files["unstack"])
    assert [s.label for s in scenes] == [False, True]
    contents = read_recording(saved["unstack"])
    # Scene 0 removes block 0 (the base), scene 1 block 1: the labels move, the stale entities are cleared.
    assert {"/scene/truth/0_remove", "/scene/truth/1_block", "/scene/truth/0_block", "/scene/truth/1_remove"} <= contents.entities
    assert [dict(p)["scene"] for p, _ in contents.rows("/scene/truth/0_remove", "Clear:is_recursive")] == [1]
    for scene in scenes:
        removed = scene.skill["remove"]
        np.testing.assert_allclose(
            contents.at("/scene/skill/removed", "Transform3D:translation", "scene", scene.index),
            [[scene.objects[removed].pose.position]],
            atol=1e-6,
        )
        (labels,) = contents.at("/scene/skill/moved", "Points3D:labels", "scene", scene.index)
        (moved,) = scene.outcome["moved"].values()
        assert labels == [f"{1 - removed}: moved {1000 * moved:.1f} mm"]
        (point_colors,) = contents.at("/scene/skill/moved", "Points3D:colors", "scene", scene.index)
        unstable = moved > scene.outcome["stability_threshold"]
        assert point_colors == [packed(colors.WRONG if unstable else colors.RIGHT)] and unstable == (not scene.label)
    text = contents.values("/text/scene", "TextDocument:text")[0][0]
    assert "remove object 0" in text and "| 1 | top |" in text and "above the threshold" in text


def test_sweep_shows_the_stick_its_travel_and_where_the_objects_ended(saved, task_files):
    (scene,) = scenes_of(task_files["sweep"])
    contents = read_recording(saved["sweep"])
    assert {"/scene/truth/0_object", "/scene/truth/1_object", "/scene/sensed/0_object"} <= contents.entities
    skill = scene.skill
    np.testing.assert_allclose(
        contents.values("/scene/skill/tool", "Transform3D:translation"), [[skill["tool_start"]]], atol=1e-6
    )
    np.testing.assert_allclose(contents.values("/scene/skill/tool", "Boxes3D:half_sizes"), [[0.5 * np.array(skill["tool_size"])]])
    np.testing.assert_allclose(contents.values("/scene/skill/travel", "Arrows3D:vectors"), [[[skill["travel"], 0, 0]]], atol=1e-6)
    np.testing.assert_allclose(
        contents.values("/scene/skill/final", "Points3D:positions"), [scene.outcome["final_positions"]], atol=1e-6
    )
    ahead = scene.outcome["ahead_of_tool"]
    assert contents.values("/scene/skill/final", "Points3D:colors") == [
        [packed(colors.RIGHT if a else colors.WRONG) for a in ahead]
    ]
    assert "precondition **holds**" in contents.values("/text/scene", "TextDocument:text")[0][0]


def test_the_recording_is_reproducible(task_files, saved, tmp_path, relviz):
    replayed = tmp_path / "replayed.rrd"
    assert relviz("replay", task_files["cut"], "--save", replayed, "--no-progress")[0] == 0
    first, second = read_recording(saved["cut"]), read_recording(replayed)
    assert first.recording_id == second.recording_id and first.comparable() == second.comparable()
    other = tmp_path / "other.rrd"
    code, text, _ = relviz("replay", task_files["cut"], "--scenes", "1", "--voxels", "points", "--save", other, "--no-progress")
    assert code == 0 and "1 cut scenes (1 with the precondition), 2 objects" in text
    contents = read_recording(other)
    assert contents.recording_id != first.recording_id
    assert "rerun.archetypes.Points3D" in contents.archetypes["/scene/sensed/1_food"]


def test_empty_selection_and_damage_are_refused(task_files, tmp_path, relviz):
    out = tmp_path / "out.rrd"
    code, _, err = relviz("replay", task_files["cut"], "--scenes", "100:200", "--save", out)
    assert code == 2 and err.startswith("relviz: error: --scenes 100:200 selects none of the scenes") and err.count("\n") == 1
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(task_files["cut"].read_bytes()[:-300])
    code, _, err = relviz("replay", damaged, "--save", out)
    assert code == 2 and "damaged or incomplete" in err and "--allow-damaged" in err
    assert not out.exists() and not list(tmp_path.glob("*.tmp"))
