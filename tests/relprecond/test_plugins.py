"""The plugin system and the built-in models: discovery, errors, invariances, metrics, learning."""

import importlib.metadata
import json
import types

import numpy as np
import pytest
import torch

import relprecond
from relprecond.cli import main
from relprecond.config import EvalConfig
from relprecond.evaluate import evaluate_plugin, read_task_file
from relprecond.inputs import Encoder, build_inputs, cached_relations, file_digest, relation_cache_path
from relprecond.plugins import load_registry
from relprecond.plugins.relational import SPARSE_DISTANCE, GraphNetwork, RelationNetwork, graph_batch
from relprecond.schema import TaskScene
from relprecond.splits import Split
from relprecond.stats import f1_scores
from relvox import Cuboid, Pose, SceneObject, scene_channels, voxelize
from relvox.sensor import workspace_grid

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relprecond-encoder")

CUSTOM = Split("3-3", "unstack", ((3, "standard"),), ((3, "standard"),), "a test split")
BUILTINS = {"rn", "gnn", "gnn_sparse", "discrete_rel", "centroid", "centroid_box", "resnet18", "resnet34", "vgg", "real2sim"}


def test_the_registry_holds_every_built_in_model_with_what_it_consumes():
    registry = load_registry(external=False)
    assert set(registry.models) == BUILTINS and not registry.failures
    assert registry.get("gnn_sparse").consumes == {"relations", "distances"}
    assert registry.get("real2sim").applies_to("unstack") and not registry.get("real2sim").applies_to("cut")
    assert registry.get("resnet18").distribution == "relprecond"
    with pytest.raises(ValueError, match="unknown plugin 'nope'; known: centroid, centroid_box"):
        registry.get("nope")


class FakeEntryPoint:
    def __init__(self, name, target, dist="tiny-plugin"):
        self.name, self.target = name, target
        self.dist = types.SimpleNamespace(name=dist, version="0.3")

    def load(self):
        if isinstance(self.target, Exception):
            raise self.target
        return self.target


class Majority:
    """The majority class of the training labels: the smallest real estimator."""

    def fit(self, train, labels, validation, validation_labels):
        self.value = float(np.mean(labels) >= 0.5)

    def predict(self, scenes):
        return np.full(len(scenes), self.value)


def make_plugin(name):
    module = types.ModuleType(f"tiny_plugin_{name}")

    @relprecond.hookimpl
    def register_models(register):
        register(name, lambda context: Majority(), consumes=("centroids",), description="the majority class")

    module.register_models = register_models
    return module


@pytest.fixture
def entry_points(monkeypatch):
    """Fake entry points of the group 'relprecond' (as installed distributions declare them)."""
    points = []
    real = importlib.metadata.entry_points

    def fake(**kwargs):
        return points if kwargs.get("group") == "relprecond" else real(**kwargs)

    monkeypatch.setattr(importlib.metadata, "entry_points", fake)
    return points


def test_external_plugins_come_from_entry_points_and_run_through_eval(entry_points, unstack_file, tmp_path, capsys):
    entry_points.append(FakeEntryPoint("tiny", make_plugin("always")))
    entry_points.append(FakeEntryPoint("broken", ImportError("no module named 'missing'"), dist="broken-dist"))
    registry = load_registry()
    model = registry.get("always")
    assert (model.distribution, model.version, model.source) == ("tiny-plugin", "0.3", "tiny")
    assert "broken" in registry.failures and "failed to import" in registry.failures["broken"]
    assert BUILTINS <= set(registry.models)  # the broken plugin takes nothing down
    result = evaluate_plugin(EvalConfig("always", unstack_file, CUSTOM, seeds=(0,)), registry=registry)
    assert result["plugin"]["distribution"] == "tiny-plugin" and len(result["predictions"]) == 16
    assert main(["plugins"]) == 0
    captured = capsys.readouterr()
    assert "always" in captured.out and "tiny-plugin" in captured.out and "broken" in captured.err
    assert load_registry(external=False).models.keys() == BUILTINS


def test_a_duplicate_name_is_an_error_that_names_both(entry_points):
    entry_points.append(FakeEntryPoint("first", make_plugin("same"), dist="one"))
    entry_points.append(FakeEntryPoint("second", make_plugin("same"), dist="two"))
    entry_points.append(FakeEntryPoint("shadow", make_plugin("gnn"), dist="three"))
    registry = load_registry()
    for name, sources in (
        ("same", ("first (one)", "second (two)")),
        ("gnn", ("relprecond.plugins.relational", "shadow (three)")),
    ):
        with pytest.raises(ValueError, match="registered twice") as caught:
            registry.get(name)
        assert all(source in str(caught.value) for source in sources)


def test_eval_refuses_unknown_plugins_and_splits(unstack_file, capsys):
    assert main(["eval", "--plugin", "nope", "--task", str(unstack_file), "--split", "345-7"]) == 2
    assert "known: centroid" in capsys.readouterr().err
    assert main(["eval", "--plugin", "centroid", "--task", str(unstack_file), "--split", "01-2"]) == 2
    assert "unknown split '01-2' of unstack; known splits: 345-7" in capsys.readouterr().err
    assert main(["eval", "--plugin", "centroid", "--task", str(unstack_file), "--split", "345-7"]) == 2
    assert "32 training and 0 test scenes of split 345-7" in capsys.readouterr().err


def graph_inputs(unstack_file, encoder_path, consumes):
    _, scenes = read_task_file(unstack_file)
    encoder = Encoder.load(encoder_path)
    relations = cached_relations(unstack_file, file_digest(unstack_file), scenes, encoder) if "relations" in consumes else None
    return scenes, build_inputs(scenes, consumes, ("remove", "block"), relations=relations), encoder


def test_relational_models_do_not_depend_on_the_order_of_the_objects(unstack_file, encoder):
    _, inputs, model_encoder = graph_inputs(unstack_file, encoder, {"relations", "distances"})
    assert relation_cache_path(unstack_file, model_encoder).is_file()  # computed once, kept beside the task file
    torch.manual_seed(0)
    size = model_encoder.embedding_size
    networks = [RelationNetwork(size, 2), GraphNetwork(size, 2)]
    scene = inputs[0]
    order = np.array([2, 0, 1])
    permuted = type(scene)(scene.index, scene.label, scene.visible[order], scene.node_labels[order])
    permuted.relations = scene.relations[np.ix_(order, order)]
    permuted.distances = scene.distances[np.ix_(order, order)]
    for network in networks:
        network.eval()
        with torch.no_grad():
            for sparse in (False, True):
                a = network(graph_batch([scene], "cpu", edges="relations", sparse=sparse))
                b = network(graph_batch([permuted], "cpu", edges="relations", sparse=sparse))
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_the_sparse_graph_keeps_the_edges_between_close_objects(unstack_file, encoder):
    _, inputs, _ = graph_inputs(unstack_file, encoder, {"relations", "distances"})
    scene = inputs[0]  # a tower of two and a block 15 to 25 cm away
    assert scene.distances[0, 1] == pytest.approx(0.01, abs=1e-6)  # stacked: neighbouring voxels
    assert scene.distances[0, 2] > SPARSE_DISTANCE and scene.distances[1, 2] > SPARSE_DISTANCE
    batch = graph_batch([scene], "cpu", edges="relations", sparse=True)
    assert sorted(zip(batch.senders.tolist(), batch.receivers.tolist(), strict=True)) == [(0, 1), (1, 0)]
    assert batch.reverse.tolist() == [1, 0]
    assert len(graph_batch([scene], "cpu", edges="relations").senders) == 6


def hand_scene(offset, index):
    """A base, a block on it shifted by ``offset`` along x, one beside it; the base is to be removed."""
    grid = workspace_grid()
    objects = [
        SceneObject(Cuboid((0.1, 0.05, 0.04)), Pose.from_xyz_yaw((0.0, 0.0, 0.02)), "remove"),
        SceneObject(Cuboid((0.06, 0.05, 0.04)), Pose.from_xyz_yaw((offset, 0.0, 0.06)), "block"),
        SceneObject(Cuboid((0.05, 0.05, 0.04)), Pose.from_xyz_yaw((0.2, 0.0, 0.02)), "block"),
    ]
    masks = np.stack([voxelize(o, grid) for o in objects])
    channels = scene_channels(masks, labels=[o.label for o in objects], ids=True, label_names=("remove", "block"))
    return TaskScene(
        index,
        "unstack",
        tuple(objects),
        False,
        3,
        "standard",
        "test",
        {},
        {},
        {},
        grid,
        masks,
        channels,
        ("occupancy", "ids", "remove", "block"),
    )


def test_discrete_relations_are_the_same_input_for_scenes_whose_regions_agree():
    """Two scenes whose top block sits 0 or 1.5 cm off centre: one DiscreteRel input, two geometries."""
    scenes = [hand_scene(0.0, 0), hand_scene(0.015, 1), hand_scene(0.09, 2)]
    discrete = build_inputs(scenes, {"discrete"}, ("remove", "block"))
    same = [graph_batch([d], "cpu", edges="discrete") for d in discrete]
    assert torch.equal(same[0].edges, same[1].edges) and torch.equal(same[0].nodes, same[1].nodes)
    assert same[0].edges.sum(dim=1).tolist() == [1.0] * 6  # one region each
    assert not torch.equal(same[0].edges, same[2].edges)  # 9 cm off: the top block now reaches past the base
    boxes = build_inputs(scenes[:2], {"boxes"}, ("remove", "block"))
    assert not np.array_equal(boxes[0].boxes, boxes[1].boxes)  # the geometry itself differs


def test_f1_and_weighted_f1_against_hand_computed_values():
    truth = [True, True, True, False, False, False, False, True]
    predicted = [True, True, False, True, False, False, False, False]
    f1, weighted = f1_scores(truth, predicted)
    positive = 2 * 2 / (2 * 2 + 1 + 2)  # tp 2, fp 1, fn 2
    negative = 2 * 3 / (2 * 3 + 2 + 1)  # tp 3 (negatives right), fp 2, fn 1
    assert f1 == pytest.approx(positive) and weighted == pytest.approx(0.5 * positive + 0.5 * negative)


@pytest.mark.slow
@pytest.mark.parametrize("plugin", sorted(BUILTINS))
def test_every_built_in_plugin_fits_and_predicts_on_a_tiny_task(plugin, unstack_file, encoder, tmp_path):
    config = EvalConfig(plugin, unstack_file, CUSTOM, encoder, seeds=(0,), folds=2, scale="demo", grid_pool=4)
    result = evaluate_plugin(config)
    assert result["applicable"] and result["train_scenes"] == 32 and result["test_scenes"] == 16
    assert len(result["predictions"]) == 16 and 0.0 <= result["weighted_f1"]["mean"] <= 1.0
    assert all(0.0 <= p["probability"] <= 1.0 for p in result["predictions"])
    if plugin in ("gnn", "centroid"):  # seeds make runs repeatable
        again = evaluate_plugin(config)
        assert [p["probability"] for p in again["predictions"]] == [p["probability"] for p in result["predictions"]]


@pytest.mark.slow
def test_the_gnn_on_a_trained_encoder_beats_the_majority_class_where_relations_decide(unstack_file, encoder, tmp_path):
    """Which block is removed (the base of a tower, its top, or one beside it) decides; the relation of
    the removed block to the others says which. The majority class scores weighted F1 0.50 here."""
    result = evaluate_plugin(EvalConfig("gnn_sparse", unstack_file, CUSTOM, encoder, seeds=(0, 1), scale="quick"))
    truth = np.array([p["truth"] for p in result["predictions"] if p["seed"] == 0])
    majority = f1_scores(truth, np.full(len(truth), True))[1]
    assert result["weighted_f1"]["mean"] > majority + 0.25, (result["weighted_f1"], majority)
    out = tmp_path / "gnn.json"
    assert main(["eval", "--plugin", "centroid", "--task", str(unstack_file), "--split", "345-7", "--out", str(out)]) == 2
    assert not out.exists()  # nothing is written for a split the file does not hold
    assert json.loads(json.dumps(result, allow_nan=False))["format"] == "relprecond-eval-1"  # plain JSON, no NaN or inf
