"""relprecond probe: the pair targets on hand-built scenes, the probe where the answer is known, the CLI."""

import json
from pathlib import Path

import numpy as np
import pytest

import relprecond.probe
from relprecond.cli import main
from relprecond.config import ProbeConfig
from relprecond.inputs import Encoder
from relprecond.probe import FEATURES, PairTable, compare_probes, out_of_fold, probe_target, scene_folds
from relprecond.probe_targets import TARGETS, scene_pair_targets
from relprecond.schema import TaskScene
from relprecond.stats import bootstrap_interval, f1_scores, paired_difference
from relvox import Cuboid, Pose, SceneObject, voxelize
from relvox.options import config_to_dict, write_config
from relvox.sensor import workspace_grid

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relprecond-encoder")


def unstack_scene(objects, outcome):
    grid = workspace_grid()
    masks = np.stack([voxelize(o, grid) for o in objects])
    count = len(objects)
    return TaskScene(0, "unstack", tuple(objects), True, count, "standard", "test", {}, outcome, {}, grid, masks, masks[:0])


def targets_by_pair(scene):
    return {(row.anchor, row.referrant): row.targets for row in scene_pair_targets(scene, range(len(scene.objects)))}


def test_a_block_resting_squarely_on_another_rests_touches_and_is_above_it_and_a_block_5_cm_away_is_none():
    lower = SceneObject(Cuboid((0.1, 0.05, 0.04)), Pose.from_xyz_yaw((0.0, 0.0, 0.02)), "remove", "lower")
    upper = SceneObject(Cuboid((0.06, 0.05, 0.04)), Pose.from_xyz_yaw((0.01, 0.0, 0.06)), "block", "upper")
    far = SceneObject(Cuboid((0.05, 0.05, 0.04)), Pose.from_xyz_yaw((0.125, 0.0, 0.02)), "block", "far")  # 5 cm from lower
    moved = {"moved": {"upper": 0.03, "far": 0.001}, "stability_threshold": 0.005}
    targets = targets_by_pair(unstack_scene([lower, upper, far], moved))
    assert set(targets) == {(a, b) for a in range(3) for b in range(3) if a != b}
    geometric = ("rests_on", "touch", "above")
    assert all(targets[0, 1][name] is True for name in geometric)
    assert targets[1, 0]["rests_on"] is False and targets[1, 0]["above"] is False
    assert targets[1, 0]["touch"] is True  # a surface gap has no direction
    for pair in [(0, 2), (2, 0), (1, 2), (2, 1)]:
        assert all(targets[pair][name] is False for name in geometric), pair
    # taking the removed block away moves the one on it, not the one 5 cm away; no other pair has the target
    assert targets[0, 1]["removal_moves"] is True and targets[0, 2]["removal_moves"] is False
    assert all(targets[pair]["removal_moves"] is None for pair in targets if pair[0] != 0)
    assert all(targets[pair][name] is None for pair in targets for name in ("in_stroke", "in_path"))
    # lifted 1 cm: above it still, neither resting nor touching
    lifted = SceneObject(upper.shape, Pose.from_xyz_yaw((0.01, 0.0, 0.07)), "block", "upper")
    targets = targets_by_pair(unstack_scene([lower, lifted, far], moved))
    assert (targets[0, 1]["rests_on"], targets[0, 1]["touch"], targets[0, 1]["above"]) == (False, False, True)


def pair_table(truth, groups, feature):
    return PairTable(
        groups, {name: truth.astype(float) for name in TARGETS}, {(f, s): feature for f in FEATURES for s in ("sensed", "exact")}
    )


def test_the_probe_scores_a_feature_equal_to_the_target_1_and_noise_low_and_never_splits_a_scene():
    rng = np.random.default_rng(0)
    groups = np.repeat(np.arange(40), 6)
    truth = rng.random(len(groups)) < 0.3
    for train, test in scene_folds(groups, 5):
        assert not set(groups[train]) & set(groups[test])
    assert sorted(np.concatenate([test for _, test in scene_folds(groups, 5)])) == list(range(len(groups)))
    exact = out_of_fold(truth[:, None].astype(float), truth, groups, 5)
    assert (exact == truth).all()
    result = probe_target(pair_table(truth, groups, truth[:, None].astype(float)), "touch", 5)
    assert result["cells"]["learned/sensed"]["f1"] == 1.0 and result["positives"] == truth.sum()
    noise = rng.normal(size=(len(groups), 8))
    result = probe_target(pair_table(truth, groups, noise), "touch", 5)
    assert all(cell["f1"] < 0.6 and cell["low"] <= cell["f1"] <= cell["high"] for cell in result["cells"].values())
    # fewer positives than folds: no cell, and the counts say why
    few = np.zeros(len(groups), dtype=bool)
    few[:3] = True
    result = probe_target(pair_table(few, groups, noise), "touch", 5)
    assert result["cells"] == {} and result["reason"] == "3 positive pairs: fewer than 5 folds"


def test_the_bootstrap_over_groups_draws_whole_scenes():
    rng = np.random.default_rng(1)
    truth = rng.random(60) < 0.5
    predicted = np.where(rng.random(60) < 0.8, truth, ~truth)[None]
    alone = bootstrap_interval(truth, predicted, metric="f1", resamples=300, seed=3)
    assert bootstrap_interval(truth, predicted, metric="f1", resamples=300, seed=3, groups=np.arange(60)) == alone
    grouped = bootstrap_interval(truth, predicted, metric="f1", resamples=300, seed=3, groups=np.repeat(np.arange(6), 10))
    assert grouped.mean == alone.mean and grouped.low <= grouped.mean <= grouped.high
    with pytest.raises(ValueError, match=r"groups must be \(60,\)"):
        bootstrap_interval(truth, predicted, groups=np.arange(3))


def test_two_probes_on_the_same_pairs_are_compared_paired_by_scene_and_other_pairs_are_refused():
    rng = np.random.default_rng(2)
    groups = np.repeat(np.arange(30), 4)
    truth = rng.random(len(groups)) < 0.4
    noisy = np.where(rng.random(len(groups)) < 0.6, truth, ~truth)[:, None].astype(float)

    def result(feature, digest="d"):
        target = probe_target(pair_table(truth, groups, feature), "touch", 5)
        return {"task_files": [{"sha256": digest}], "columns": ["learned/sensed"], "targets": {"touch": target}}

    weak, exact = result(noisy), result(truth[:, None].astype(float))
    # each cell keeps its out-of-fold predictions, whose F1 is the cell's
    cell = weak["targets"]["touch"]["cells"]["learned/sensed"]
    predicted = np.array([c == "1" for c in cell["predicted"]])
    assert f1_scores(truth, predicted)[0] == pytest.approx(cell["f1"])
    rows = {(r["target"], r["column"]): r for r in compare_probes(weak, exact)}
    row = rows["touch", "learned/sensed"]
    assert row["second"] == 1.0 and row["mean"] == pytest.approx(1.0 - cell["f1"]) and row["significant"]
    # the same draws of whole scenes as the paired difference over groups
    expected = paired_difference(truth, truth[None], predicted[None], metric="f1", groups=groups)
    assert (row["low"], row["high"]) == (expected.low, expected.high)
    assert compare_probes(weak, weak)[0]["mean"] == 0.0
    with pytest.raises(ValueError, match="different task files"):
        compare_probes(weak, result(noisy, digest="other"))
    shuffled = result(noisy)
    shuffled["targets"]["touch"]["truth"] = shuffled["targets"]["touch"]["truth"][::-1]
    with pytest.raises(ValueError, match="pairs differ"):
        compare_probes(weak, shuffled)
    del shuffled["targets"]["touch"]["truth"]
    with pytest.raises(ValueError, match="no per-pair predictions"):
        compare_probes(shuffled, weak)


def test_a_paired_difference_over_groups_of_one_item_is_the_ungrouped_one():
    rng = np.random.default_rng(5)
    truth = rng.random(50) < 0.5
    a, b = (np.where(rng.random((2, 50)) < q, truth, ~truth) for q in (0.9, 0.6))
    alone = paired_difference(truth, a, b, metric="f1", resamples=300, seed=1)
    assert paired_difference(truth, a, b, metric="f1", resamples=300, seed=1, groups=np.arange(50)) == alone


def test_the_probe_command_writes_its_table_and_caches_no_untrained_relations_beside_the_task(
    unstack_file, encoder, tmp_path, capsys
):
    out = tmp_path / "probe.json"
    args = ["probe", "--task", str(unstack_file), "--encoder", str(encoder), "--folds", "3", "--no-progress"]
    assert main([*args, "--out", str(out)]) == 0
    printed = capsys.readouterr()
    result = json.loads(out.read_text())
    assert result["format"] == "relprecond-probe-1" and len(result["columns"]) == 8
    for name in ("rests_on", "touch", "above", "removal_moves"):
        target = result["targets"][name]
        assert target["pairs"] > 0 and set(target["cells"]) == set(result["columns"]), name
        assert f"| {name} | {target['pairs']} | {target['positives']} |" in printed.out
    assert "in_stroke is n/a (0 positive pairs, 0 negative pairs, 0 scenes" in printed.err
    assert (tmp_path / "probe.md").read_text().count("| rests_on |") == 1
    trained = Encoder.load(encoder).digest[:16]
    caches = [p.name for p in unstack_file.parent.glob("*.relations-*")]
    assert caches and all(f".relations-{trained}" in name for name in caches)
    # refusals: one line, nothing written
    for wrong in (["--encoder", str(unstack_file)], ["--task", str(tmp_path / "missing.mcap")]):
        refused = tmp_path / "refused.json"
        assert main([*args, *wrong, "--out", str(refused)]) == 2
        error = capsys.readouterr().err.strip()
        assert error.startswith("relprecond: error: ") and "\n" not in error and not refused.exists()


def test_a_probe_reruns_from_its_result_or_a_saved_config_with_the_flags_given_in_place(tmp_path, monkeypatch, capsys):
    probed = []

    def probe_task_files(config, **_):
        probed.append(config)
        raise ValueError("probing stops here")

    monkeypatch.setattr(relprecond.probe, "probe_task_files", probe_task_files)
    saved = ProbeConfig(task_files=(tmp_path / "u.mcap",), encoder=tmp_path / "e.pt", folds=4, untrained_seed=2)
    result = tmp_path / "probe.json"  # what `probe --out` writes holds its config among the results
    result.write_text(json.dumps({"format": "relprecond-probe-1", "config": config_to_dict(saved), "targets": {}}))
    write_config(saved, tmp_path / "saved.json")
    for path in (result, tmp_path / "saved.json"):
        assert main(["probe", "--config", str(path), "--folds", "3", "--no-progress"]) == 2
        assert "probing stops here" in capsys.readouterr().err
        assert probed.pop() == ProbeConfig(
            task_files=(tmp_path / "u.mcap",), encoder=tmp_path / "e.pt", folds=3, untrained_seed=2
        )
    assert main(["probe", "--config", str(tmp_path / "saved.json"), "--task", str(tmp_path / "v.mcap")]) == 2
    assert probed.pop().task_files == (Path(tmp_path / "v.mcap"),)
    capsys.readouterr()
    (tmp_path / "other.json").write_text(json.dumps({"format": "relprecond-probe-1", "targets": {}}))
    assert main(["probe", "--config", str(tmp_path / "other.json")]) == 2
    error = capsys.readouterr().err
    assert error == f"relprecond: error: --config {tmp_path / 'other.json'}: a relprecond-probe-1 result without its config\n"
