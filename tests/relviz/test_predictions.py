"""relviz replay TASK.mcap --predictions: each result's verdict per test scene, and the refusal of foreign results."""

import json

import pytest

from relprecond.config import RESULT_FORMAT
from relprecond.inputs import file_digest
from relviz import colors
from relviz.readback import blueprint_views, read_recording
from relviz.screenshot import colour_pixels, vulkan_missing

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relviz-data")


def packed(color):
    r, g, b, a = color
    return (r << 24) | (g << 16) | (b << 8) | a


def write_result(path, task_file, plugin, predictions, *, split="01-2", digest=None, task="cut", **extra):
    """A result as `relprecond eval --out` writes it; ``predictions`` are (seed, scene, truth, predicted, probability)."""
    result = {
        "format": RESULT_FORMAT,
        "plugin": {"name": plugin, "source": "test", "distribution": "test", "version": "0"},
        "task": task,
        "split": {"name": split, "description": "train 0, 1 -> test 2", "table": "Table 1"},
        "task_file": {"path": str(task_file), "sha256": digest or file_digest(task_file), "scenes": 2},
        "applicable": True,
        "f1": {"mean": 0.5, "std": 0.25, "values": [0.25, 0.75]},
        "weighted_f1": {"mean": 0.625, "std": 0.125, "values": [0.5, 0.75]},
        "predictions": [
            {"seed": seed, "scene": scene, "truth": truth, "predicted": predicted, "probability": probability}
            for seed, scene, truth, predicted, probability in predictions
        ],
        **extra,
    }
    path.write_text(json.dumps(result, indent=2))
    return path


@pytest.fixture(scope="module")
def results(task_files, tmp_path_factory):
    """rn (2 seeds; scene 0 false, scene 1 true): scene 0 right in both seeds, scene 1 in one; centroid (1 seed):
    scene 0 only, wrong."""
    folder = tmp_path_factory.mktemp("results")
    cut = task_files["cut"]
    rn = write_result(
        folder / "rn.json",
        cut,
        "rn",
        [(0, 0, False, False, 0.1), (0, 1, True, True, 0.9), (1, 0, False, False, 0.2), (1, 1, True, False, 0.4)],
    )
    centroid = write_result(folder / "centroid.json", cut, "centroid", [(0, 0, False, True, 0.7)], split="012-3")
    return {"rn": rn, "centroid": centroid}


@pytest.fixture(scope="module")
def saved(task_files, results, tmp_path_factory):
    from relviz.cli import main

    out = tmp_path_factory.mktemp("predictions") / "predictions.rrd"
    argv = ["replay", str(task_files["cut"]), "--predictions", str(results["rn"]), str(results["centroid"])]
    assert main([*argv, "--save", str(out), "--no-progress"]) == 0
    return out


def test_objects_are_coloured_by_each_results_verdict(saved):
    contents = read_recording(saved)
    assert contents.application_id == "relviz-predictions" and contents.recording_id.startswith("predictions-")
    rn, centroid = "/predictions/rn/01-2", "/predictions/centroid/012-3"
    for base in (rn, centroid):
        assert {
            f"{base}/objects/0_knife",
            f"{base}/objects/1_food",
            f"{base}/verdict",
            f"{base}/probability",
        } <= contents.entities
    # rn: scene 0 right in both seeds (green), scene 1 right in one (amber); centroid: scene 0 wrong (red).
    assert contents.at(f"{rn}/objects/1_food", "Boxes3D:colors", "scene", 0) == [[packed(colors.RIGHT)]]
    assert contents.at(f"{rn}/objects/1_food", "Boxes3D:colors", "scene", 1) == [[packed(colors.MIXED)]]
    assert contents.at(f"{centroid}/objects/1_food", "Boxes3D:colors", "scene", 0) == [[packed(colors.WRONG)]]
    assert contents.at(f"{centroid}/objects/2_distractor", "Cylinders3D:colors", "scene", 0) == [[packed(colors.WRONG)]]
    # centroid did not predict scene 1: its objects are cleared there.
    cleared = [dict(p)["scene"] for p, _ in contents.rows(f"{centroid}/objects/0_knife", "Clear:is_recursive")]
    assert cleared == [1]
    assert contents.rows(f"{rn}/probability", "Scalars:scalars") == [((("scene", 0),), [0.1, 0.2]), ((("scene", 1),), [0.9, 0.4])]
    assert contents.values(f"{rn}/right", "Scalars:scalars") == [[1.0], [0.5]]
    assert contents.values(f"{centroid}/probability", "Scalars:scalars") == [[0.7]]
    assert contents.values("/predictions/truth", "Scalars:scalars") == [[0.0], [1.0]]
    assert contents.values(f"{centroid}/verdict", "Points3D:labels") == [["truth false, predicted true (p 0.70): WRONG"]]
    assert contents.values(f"{rn}/verdict", "Points3D:labels")[1] == ["truth true: 1 of 2 seeds right (mean p 0.65)"]
    texts = contents.values("/text/predictions", "TextDocument:text")
    assert len(texts) == 2 and "| centroid | 012-3 | 0 | does not hold | holds | 0.700 | **wrong** |" in texts[0][0]
    assert "centroid" not in texts[1][0] and "| rn | 01-2 | 1 | holds | does not hold | 0.400 | **wrong** |" in texts[1][0]
    summary = contents.values("/text/results", "TextDocument:text")[0][0]
    assert "F1 0.500 +- 0.250, wt-F1 0.625 +- 0.125" in summary


def test_the_blueprint_has_a_view_per_result(saved):
    views = blueprint_views(saved)
    assert ("rn / 01-2", "3D") in views and ("centroid / 012-3", "3D") in views
    assert ("ground truth", "3D") in views and ("sensed voxels", "3D") in views
    assert ("probability (white: truth)", "TimeSeries") in views and ("predictions", "TextDocument") in views


def test_a_result_file_opens_the_task_file_it_names(results, tmp_path, relviz):
    out = tmp_path / "from_result.rrd"
    code, text, _ = relviz("replay", results["centroid"], "--save", out, "--no-progress")
    assert code == 0 and "1 cut scenes" in text and "centroid / 012-3 right in 0 of 1" in text
    # Only the predicted scenes by default; --scenes shows others too, without predictions.
    code, text, _ = relviz("replay", results["centroid"], "--scenes", "1", "--save", out, "--no-progress")
    assert code == 0 and "warning: --scenes 1 selects none of the predicted (test) scenes" in text


def _error(result):
    code, _, err = result
    assert code == 2 and err.startswith("relviz: error: ") and err.count("\n") == 1, err
    return err


def test_results_of_another_dataset_are_refused(task_files, results, tmp_path, relviz):
    cut, out = task_files["cut"], tmp_path / "out.rrd"
    foreign = write_result(tmp_path / "foreign.json", cut, "gnn", [(0, 0, False, False, 0.1)], digest="0" * 64)
    err = _error(relviz("replay", cut, "--predictions", results["rn"], foreign, "--save", out))
    assert "evaluated on another task file" in err and "sha256 000000000000" in err and file_digest(cut)[:12] in err
    # The right digest but another task file: the unstacking dataset.
    err = _error(relviz("replay", task_files["unstack"], "--predictions", results["rn"], "--save", out))
    assert "evaluated on another task file" in err
    same = write_result(tmp_path / "rn-again.json", cut, "rn", [(0, 0, False, False, 0.1)])
    assert "both results of plugin rn on split 01-2" in _error(
        relviz("replay", cut, "--predictions", results["rn"], same, "--save", out)
    )
    missing = write_result(tmp_path / "missing.json", cut, "mlp", [(0, 7, False, False, 0.1)])
    assert "predicts scene 7" in _error(relviz("replay", cut, "--predictions", missing, "--save", out))
    lying = write_result(tmp_path / "lying.json", cut, "mlp", [(0, 0, True, True, 0.9)])
    assert "is not the task file's label" in _error(relviz("replay", cut, "--predictions", lying, "--save", out, "--no-progress"))
    bad = write_result(tmp_path / "bad.json", cut, "mlp", [(0, 0, False, False, 1.5)])
    assert "'probability' must be a number in [0, 1]" in _error(relviz("replay", cut, "--predictions", bad, "--save", out))
    other_format = tmp_path / "old.json"
    other_format.write_text(json.dumps({"format": "relprecond-eval-0", "predictions": []}))
    refused = _error(relviz("replay", cut, "--predictions", other_format, "--save", out))
    assert "not a relprecond eval or predict result of format" in refused
    assert "not a relprecond evaluation result" in _error(
        relviz("replay", cut, "--predictions", task_files["sweep"], "--save", out)
    )
    assert not out.exists() and not list(tmp_path.glob("*.tmp"))


def test_predictions_need_a_task_dataset(pairs, results, tmp_path, relviz):
    out = tmp_path / "out.rrd"
    err = _error(relviz("replay", pairs, "--predictions", results["rn"], "--save", out))
    assert "--predictions goes with the relprecond task dataset" in err
    orphan = write_result(tmp_path / "orphan.json", pairs, "rn", [], digest="1" * 64)
    orphan.write_text(orphan.read_text().replace(str(pairs), str(tmp_path / "gone.mcap")))
    err = _error(relviz("replay", orphan, "--save", out))
    assert "give the task file it was evaluated on" in err and "relviz replay TASK.mcap --predictions" in err
    assert not out.exists()


@pytest.mark.skipif(vulkan_missing() is not None, reason=f"the headless Rerun viewer needs Vulkan: {vulkan_missing()}")
def test_a_screenshot_shows_the_verdicts(saved, tmp_path, relviz):
    png = tmp_path / "predictions.png"
    code, text, _ = relviz("screenshot", saved, png, "--size", "1600x1000", "--at", "scene=0")
    assert code == 0 and "at scene=0: 10 views" in text and "warning" not in text
    # rn was right on scene 0 (green), centroid wrong (red); the ground truth keeps the objects' own colours.
    assert colour_pixels(png, colors.RIGHT[:3], tolerance=40) > 1500
    assert colour_pixels(png, colors.WRONG[:3], tolerance=40) > 1500
    assert colour_pixels(png, colors.object_color(1)[:3], tolerance=40) > 500
