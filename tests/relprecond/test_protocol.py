"""The benchmark's protocol: bootstrap intervals, the one-feature rules and their audit, model selection
that never reads the test scenes, standardised inputs and a readout that ignores isolated objects."""

import dataclasses

import numpy as np
import pytest
import torch
from sklearn.metrics import f1_score

import relprecond.evaluate
from relprecond.config import EvalConfig
from relprecond.evaluate import evaluate_plugin, read_task_file
from relprecond.inputs import SceneInputs
from relprecond.plugins.relational import GraphCollate, GraphNetwork, GraphNetworkConfig, graph_batch
from relprecond.rules import Rule, best_rule, decided_share, exact_masks, scene_bits
from relprecond.schema import TaskScene
from relprecond.splits import Split
from relprecond.stats import bootstrap_interval, paired_difference, scene_draws
from relprecond.training import FoldCurves, TrainOptions, selection_folds
from relprecond.trivial import trivial_baselines
from relvox import Cuboid, Knife, Pose, SceneObject, voxelize
from relvox.sensor import workspace_grid

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relprecond-encoder")

CUSTOM = Split("3-3", "unstack", ((3, "standard"),), ((3, "standard"),), "a test split")


def test_the_bootstrap_interval_is_the_percentile_of_scores_on_resampled_scenes_and_seeds():
    rng = np.random.default_rng(4)
    truth = rng.random(23) < 0.4
    predictions = np.stack([np.where(rng.random(23) < 0.7, truth, ~truth) for _ in range(3)])
    interval = bootstrap_interval(truth, predictions, resamples=200, seed=9)
    # The same draws, scored one by one with scikit-learn's weighted F1 (a drawn scene counts as often as drawn).
    same_draws = np.random.default_rng(9)
    draws = scene_draws(23, 200, same_draws)
    seeds = same_draws.integers(0, 3, size=(200, 3))
    values = [
        np.mean([f1_score(truth, predictions[r], average="weighted", sample_weight=draws[b], zero_division=0) for r in seeds[b]])
        for b in range(200)
    ]
    per_seed = [f1_score(truth, p, average="weighted", zero_division=0) for p in predictions]
    assert interval.mean == pytest.approx(np.mean(per_seed)) and interval.std == pytest.approx(np.std(per_seed))
    assert (interval.low, interval.high) == pytest.approx(tuple(np.percentile(values, [2.5, 97.5])))
    assert interval.low < interval.mean < interval.high
    positive = bootstrap_interval(truth, predictions, metric="f1", resamples=50)
    assert positive.mean == pytest.approx(np.mean([f1_score(truth, p, zero_division=0) for p in predictions]))


def test_paired_differences_tell_a_real_gap_from_none():
    rng = np.random.default_rng(0)
    truth = rng.random(100) < 0.5
    perfect = truth[None]
    noisy = np.stack([np.where(rng.random(100) < 0.8, truth, ~truth) for _ in range(5)])
    gap = paired_difference(truth, perfect, noisy)
    assert gap.significant and gap.low > 0.1 and gap.mean == pytest.approx(1.0 - bootstrap_interval(truth, noisy).mean)
    same = paired_difference(truth, noisy, noisy.copy())
    assert same.mean == 0.0 and not same.significant and same.low <= 0.0 <= same.high
    with pytest.raises(ValueError, match="predictions must be"):
        paired_difference(truth, perfect, noisy[:, :50])


def unstack_scene(index, *, on_removed, label):
    """A base and a block on it (or beside it), the base to be removed; the masks are the exact objects'."""
    grid = workspace_grid()
    top = (0.0, 0.0, 0.06) if on_removed else (0.15, 0.0, 0.02)
    objects = (
        SceneObject(Cuboid((0.1, 0.05, 0.04)), Pose.from_xyz_yaw((0.0, 0.0, 0.02)), "remove"),
        SceneObject(Cuboid((0.06, 0.05, 0.04)), Pose.from_xyz_yaw(top), "block"),
    )
    masks = np.stack([voxelize(o, grid) for o in objects])
    return TaskScene(index, "unstack", objects, label, 2, "standard", "train", {}, {}, {}, grid, masks, masks.any(0)[None])


def test_the_unstacking_rule_reads_what_rests_on_the_removed_block_and_the_audit_counts_its_share():
    pool = [
        unstack_scene(0, on_removed=True, label=False),  # the rule is right
        unstack_scene(1, on_removed=True, label=True),  # the block stays up: the rule is wrong
        unstack_scene(2, on_removed=False, label=True),  # right
        unstack_scene(3, on_removed=False, label=False),  # wrong
        unstack_scene(4, on_removed=True, label=False),  # right
    ]
    assert [scene_bits(s)["nothing on the removed block"] for s in pool] == [False, False, True, True, False]
    assert scene_bits(pool[0], exact=True) == scene_bits(pool[0])  # the exact masks are these masks here
    assert decided_share(pool) == pytest.approx(3 / 5)
    labels = np.array([s.label for s in pool])
    assert best_rule("unstack", [scene_bits(s) for s in pool], labels) == Rule("nothing on the removed block")
    assert best_rule("unstack", [scene_bits(s) for s in pool], ~labels) == Rule("nothing on the removed block", False)
    baselines = {b.name: b for b in trivial_baselines(pool, pool, ("remove", "block"))}
    assert baselines["rule"].predicted.tolist() == [False, False, True, True, False]
    assert baselines["rule"].detail == "nothing on the removed block" and set(baselines) == {
        "majority class",
        "rule",
        "logistic regression",
    }


def cut_scene(*, knife_height, distractor_y):
    """A knife over a food item (its edge ``knife_height`` above the food's top), a distractor beside them."""
    grid = workspace_grid()
    edge = -0.5 * Knife().blade_size[2]  # the cutting edge's height in the knife's frame
    objects = (
        SceneObject(Knife(), Pose.from_xyz_yaw((0.0, 0.0, 0.05 + knife_height - edge)), "knife"),
        SceneObject(Cuboid((0.08, 0.08, 0.05)), Pose.from_xyz_yaw((0.0, 0.0, 0.025)), "food"),
        SceneObject(Cuboid((0.04, 0.04, 0.04)), Pose.from_xyz_yaw((0.0, distractor_y, 0.02)), "distractor"),
    )
    scene = TaskScene(0, "cut", objects, True, 1, "standard", "train", {}, {}, {}, grid, np.zeros((3, *grid.shape), bool), None)
    return dataclasses.replace(scene, masks=exact_masks(scene))


def test_the_cutting_bits_read_the_knife_over_the_food_and_a_distractor_in_its_stroke():
    resting = scene_bits(cut_scene(knife_height=0.005, distractor_y=0.2))
    assert resting == {"knife edge over the food": True, "stroke clear": True}
    lifted = scene_bits(cut_scene(knife_height=0.06, distractor_y=0.2))
    assert not lifted["knife edge over the food"] and lifted["stroke clear"]
    blocked = scene_bits(cut_scene(knife_height=0.005, distractor_y=0.07))  # within the stroke's 5 cm of the knife
    assert blocked == {"knife edge over the food": True, "stroke clear": False}


def test_the_sweeping_bit_reads_every_object_in_the_sticks_band():
    grid = workspace_grid()
    objects = tuple(
        SceneObject(Cuboid((0.04, 0.04, 0.05)), Pose.from_xyz_yaw((x, y, 0.025))) for x, y in ((0.0, 0.0), (0.1, 0.01))
    )
    skill = {"tool_start": [-0.2, 0.0, 0.025], "tool_size": [0.3, 0.04, 0.02]}

    def scene(objs):
        masks = np.stack([voxelize(o, grid) for o in objs])
        return TaskScene(0, "sweep", objs, True, len(objs), "standard", "train", skill, {}, {}, grid, masks, masks.any(0)[None])

    assert scene_bits(scene(objects))["every object in the stick's path"]
    off = (*objects, SceneObject(Cuboid((0.04, 0.04, 0.05)), Pose.from_xyz_yaw((0.2, 0.09, 0.025))))
    assert not scene_bits(scene(off))["every object in the stick's path"]


def test_selection_folds_are_stratified_disjoint_and_repeatable():
    labels = np.array([True] * 11 + [False] * 7)
    folds = selection_folds(labels, 5, seed=2)
    held = np.concatenate([v for _, v in folds])
    assert len(folds) == 5 and sorted(held.tolist()) == list(range(18))
    for rows, validation in folds:
        assert not set(rows) & set(validation) and len(rows) + len(validation) == 18
        assert 1 <= labels[validation].sum() <= 3 and 1 <= (~labels[validation]).sum() <= 2
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(folds, selection_folds(labels, 5, seed=2), strict=True))
    assert len(selection_folds(labels[:3], 5, seed=0)) == 3
    with pytest.raises(ValueError, match="at least 2"):
        selection_folds(labels[:1], 5, seed=0)


def test_selection_ranks_epochs_by_the_mean_fold_score_and_breaks_ties_by_the_loss():
    # Two folds over 5 epochs: the loss rises from epoch 1 (overconfident) while the score climbs to epoch 4.
    loss = np.array([[0.69, 0.70, 0.9, 1.5, 2.0], [0.69, 0.71, 0.8, 1.2, 1.9]])
    score = np.array([[0.4, 0.5, 0.6, 0.7, 0.7], [0.4, 0.5, 0.6, 0.7, 0.7]])
    assert FoldCurves(loss, score).choose("weighted_f1") == (4, pytest.approx(1.35), pytest.approx(0.7))
    assert FoldCurves(loss, score).choose("loss")[0] == 1
    # Equal scores: the lower loss wins, then the fewer epochs.
    assert FoldCurves(np.ones((2, 5)), np.full((2, 5), 0.5)).choose("weighted_f1")[0] == 1
    lower_late = np.array([[1.0, 1.0, 1.0, 0.5, 1.0]] * 2)
    assert FoldCurves(lower_late, np.full((2, 5), 0.5)).choose("weighted_f1")[0] == 4
    # An epoch one fold never reached (it stopped at epoch 2) cannot be chosen.
    stopped = score.copy()
    stopped[1, 2:] = -np.inf
    assert FoldCurves(np.where(np.isinf(stopped), np.inf, loss), stopped).choose("weighted_f1")[0] == 2
    with pytest.raises(ValueError, match="select_by"):
        TrainOptions(select_by="accuracy")


def test_model_selection_never_reads_the_test_scenes(unstack_file, monkeypatch):
    config = EvalConfig("centroid", unstack_file, CUSTOM, seeds=(0, 1), folds=2, scale="demo")
    honest = evaluate_plugin(config)
    metadata, scenes = read_task_file(unstack_file)
    poisoned = [dataclasses.replace(s, label=not s.label) if s.part == "test" else s for s in scenes]
    monkeypatch.setattr(relprecond.evaluate, "read_task_file", lambda path: (metadata, poisoned))
    cheated = evaluate_plugin(config)
    assert cheated["selection"] == honest["selection"] and honest["selection"]["choice"]["epochs"] >= 1
    assert [p["probability"] for p in cheated["predictions"]] == [p["probability"] for p in honest["predictions"]]
    assert cheated["weighted_f1"]["mean"] != honest["weighted_f1"]["mean"]  # the scores did see the poisoned labels
    assert honest["weighted_f1"]["low"] <= honest["weighted_f1"]["mean"] <= honest["weighted_f1"]["high"]


def graph_scene(relations, distances, labels, index=0):
    count = len(labels)
    return SceneInputs(index, True, np.arange(count), np.asarray(labels, np.float32), relations=relations, distances=distances)


def test_isolated_far_away_objects_leave_the_mean_readout_unchanged_but_not_the_sum():
    rng = np.random.default_rng(1)
    relations = rng.normal(size=(4, 4, 8)).astype(np.float32)
    distances = np.full((4, 4), 0.5)
    distances[:3, :3] = 0.02  # three objects close together, the fourth far from all
    labels = [[1, 0], [0, 1], [0, 1], [0, 1]]
    full = graph_scene(relations, distances, labels)
    near = graph_scene(relations[:3, :3], distances[:3, :3], labels[:3])
    torch.manual_seed(0)
    for readout, unchanged in (("mean", True), ("sum", False)):
        network = GraphNetwork(8, 2, GraphNetworkConfig(readout=readout)).eval()
        with torch.no_grad():
            a = network(graph_batch([full], "cpu", edges="relations", sparse=True))
            b = network(graph_batch([near], "cpu", edges="relations", sparse=True))
        assert torch.allclose(a, b, atol=1e-6) == unchanged, readout


def test_inputs_are_standardised_on_the_training_scenes_only():
    rng = np.random.default_rng(3)
    scenes = [graph_scene(rng.normal(5.0, 0.01, size=(3, 3, 4)), np.zeros((3, 3)), [[1, 0], [0, 1], [0, 1]], i) for i in range(6)]
    collate = GraphCollate(edges="relations").fitted(scenes[:4])
    edges = collate(scenes[:4], "cpu").edges
    torch.testing.assert_close(edges.mean(0), torch.zeros(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(edges.std(0, unbiased=False), torch.ones(4), atol=1e-4, rtol=0)
    constant = [graph_scene(np.zeros((2, 2, 3)), np.zeros((2, 2)), [[1, 0], [0, 1]], i) for i in range(3)]
    odd = graph_scene(np.ones((2, 2, 3)), np.zeros((2, 2)), [[1, 0], [0, 1]], 3)  # a one-hot column never set in training
    torch.testing.assert_close(GraphCollate(edges="relations").fitted(constant)([odd], "cpu").edges, torch.ones(2, 3))
    raw = graph_batch(scenes[4:], "cpu", edges="relations").edges
    assert raw.mean() > 4.9 and collate(scenes[4:], "cpu").edges.abs().mean() < 5  # test scenes scaled by the training moments
