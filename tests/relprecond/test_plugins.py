"""The plugin system and the built-in models: discovery, errors, invariances, metrics, learning."""

import dataclasses
import importlib.metadata
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from relprecond.cli import main
from relprecond.config import EvalConfig
from relprecond.evaluate import evaluate_plugin, read_task_file
from relprecond.inputs import (
    _STORED_EVERY,
    ENCODER_INPUTS,
    INPUTS,
    Encoder,
    build_inputs,
    cached_relations,
    compute_relations,
    embed_pairs,
    file_digest,
    relation_cache_path,
    visible_objects,
)
from relprecond.make import TaskDatasetConfig, task_metadata
from relprecond.plugins import BUILTIN_PLUGINS, DISABLE_EXTERNAL, load_registry
from relprecond.plugins.relational import SPARSE_DISTANCE, GraphNetwork, RelationNetwork, graph_batch
from relprecond.schema import TASK_FORMAT, TaskScene
from relprecond.splits import Split
from relprecond.stats import f1_scores
from relprecond.tasks import GenerationConfig, Pool
from relsim.datasets.writer import DatasetWriter
from relvox import Cuboid, Pose, SceneObject, pair_grids_from_masks, scene_channels, voxelize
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
    assert registry.plugin_origins() == dict.fromkeys(BUILTIN_PLUGINS)  # built-in: no distribution of their own
    with pytest.raises(ValueError, match="unknown plugin 'nope'; known: centroid, centroid_box"):
        registry.get("nope")


def test_a_source_checkout_that_is_not_installed_still_loads_its_models(monkeypatch):
    # Running from the packages' src folders on PYTHONPATH: no relprecond distribution metadata.
    installed = importlib.metadata.version

    def version(name):
        if name == "relprecond":
            raise importlib.metadata.PackageNotFoundError(name)
        return installed(name)

    monkeypatch.setattr(importlib.metadata, "version", version)
    registry = load_registry(external=False)
    assert set(registry.models) == BUILTINS and registry.get("gnn").version == "not installed"


EXTERNAL_PLUGIN = Path(__file__).parent / "external_plugin"  # a module and its dist-info: an installed distribution
EXAMPLE = ("relprecond-example-plugin", "0.2.0")


def install(monkeypatch, root, distribution, modules, entry_points):
    """Install the distribution ``distribution`` 1.0 under ``root``: its modules (name -> source) and a
    dist-info declaring ``entry_points`` (name -> module) of the group "relprecond"; put it on sys.path."""
    info = root / f"{distribution.replace('-', '_')}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {distribution}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text("[relprecond]\n" + "".join(f"{k} = {v}\n" for k, v in entry_points.items()))
    for name, source in modules.items():
        (root / f"{name}.py").write_text(source)
    monkeypatch.syspath_prepend(str(root))


@pytest.fixture
def external_plugin(monkeypatch):
    """The example plugin distribution of tests/relprecond/external_plugin, installed (on sys.path)."""
    monkeypatch.delenv(DISABLE_EXTERNAL, raising=False)
    monkeypatch.syspath_prepend(str(EXTERNAL_PLUGIN))
    assert importlib.metadata.version(EXAMPLE[0]) == EXAMPLE[1]


@pytest.fixture(scope="module")
def hand_task_file(tmp_path_factory):
    """A task file of 16 hand-made unstacking scenes (exact masks, no physics): 8 training, 8 test."""
    path = tmp_path_factory.mktemp("hand") / "unstack.mcap"
    config = TaskDatasetConfig("unstack", (Pool(3, "standard", "train", 8), Pool(3, "standard", "test", 8)), GenerationConfig())
    with DatasetWriter(path, metadata=task_metadata(config, scenes_from=None), format=TASK_FORMAT) as writer:
        for index in range(16):
            scene = hand_scene(0.01 * (index % 8), index)
            writer.write(dataclasses.replace(scene, label=index % 3 != 0, part="train" if index < 8 else "test"))
    return path


def test_an_installed_plugin_distribution_is_listed_and_evaluated_as_the_built_ins_are(external_plugin, hand_task_file, capsys):
    registry = load_registry()
    model = registry.get("example_majority")
    assert (model.source, model.distribution, model.version) == ("example", *EXAMPLE)
    assert model.consumes == {"centroids"} and set(registry.models) == BUILTINS | {"example_majority"}
    assert registry.plugin_origins() == {**dict.fromkeys(BUILTIN_PLUGINS), "example": EXAMPLE} and not registry.failures
    result = evaluate_plugin(EvalConfig("example_majority", hand_task_file, CUSTOM, seeds=(0,)), registry=registry)
    assert result["plugin"] == {"name": "example_majority", "source": "example", "distribution": EXAMPLE[0], "version": "0.2.0",
                                "settings_sha256": None}  # its factory holds no settings that can be read  # fmt: skip
    assert [p["probability"] for p in result["predictions"]] == [1.0] * 8  # 5 of the 8 training scenes succeed
    assert main(["plugins"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert ["example", "relprecond-example-plugin", "0.2.0"] in [line.split() for line in lines]
    assert ["relprecond.plugins.cnn", "built-in"] in [line.split() for line in lines]
    assert ["example_majority", "example", "centroids", "all"] in [line.split()[:4] for line in lines]
    assert load_registry(external=False).models.keys() == BUILTINS


def plugin_source(answer):
    """A plugin module whose hook returns (or raises) the expression ``answer``."""
    return f"from relprecond import ModelSpec, hookimpl\n\n@hookimpl\ndef relprecond_models():\n    return {answer}\n"


def test_a_model_name_given_by_two_plugins_is_refused_naming_both(external_plugin, tmp_path, monkeypatch, capsys):
    names = ("example_majority", "gnn", "solo")
    source = plugin_source(f"[ModelSpec(name=name, factory=print, consumes=()) for name in {names}]")
    install(monkeypatch, tmp_path, "twice-plugin", {"relprecond_twice_plugin": source}, {"twice": "relprecond_twice_plugin"})
    registry = load_registry()
    for name, first in (
        ("example_majority", "example (relprecond-example-plugin 0.2.0)"),
        ("gnn", "relprecond.plugins.relational (built-in)"),
    ):
        with pytest.raises(ValueError) as caught:
            registry.get(name)
        message = str(caught.value)
        pair = message.removeprefix(f"model name {name!r} is given by two plugins, ").removesuffix(": neither is used")
        assert sorted(pair.split(" and ")) == sorted([first, "twice (twice-plugin 1.0)"]), message
    assert registry.get("solo").distribution == "twice-plugin" and registry.get("rn").source == "relprecond.plugins.relational"
    assert main(["eval", "--plugin", "gnn", "--task", str(tmp_path / "none.mcap"), "--split", "345-7"]) == 2
    assert "'gnn' is given by two plugins" in capsys.readouterr().err


def test_a_failing_or_malformed_plugin_is_reported_and_takes_no_other_down(external_plugin, tmp_path, monkeypatch, capsys):
    modules = {
        "relprecond_bad_import": "import relprecond_missing_module\n",
        "relprecond_bad_hook": plugin_source("1 / 0"),
        "relprecond_bad_inputs": plugin_source("[ModelSpec(name='x', factory=print, consumes=('colour',))]"),
        "relprecond_bad_string": plugin_source("[ModelSpec(name='y', factory=print, consumes='grid')]"),
        "relprecond_bad_answer": plugin_source("ModelSpec(name='z', factory=print, consumes=())"),
    }
    install(monkeypatch, tmp_path, "bad-plugins", modules, {name.removeprefix("relprecond_"): name for name in modules})
    registry = load_registry()
    known = ", ".join(INPUTS)
    assert registry.failures == {
        "bad_import": "plugin bad_import (bad-plugins 1.0) failed to import: "
        "ModuleNotFoundError: No module named 'relprecond_missing_module'",
        "bad_hook": "plugin bad_hook (bad-plugins 1.0) its relprecond_models hook failed: ZeroDivisionError: division by zero",
        "bad_inputs": "plugin bad_inputs (bad-plugins 1.0) returned model 'x' whose consumes holds unknown names "
        f"['colour']; known: {known}",
        "bad_string": "plugin bad_string (bad-plugins 1.0) returned model 'y' whose consumes is 'grid', not a tuple of names",
        "bad_answer": "plugin bad_answer (bad-plugins 1.0) returned ModelSpec from relprecond_models, "
        "not a list of relprecond.ModelSpec",
    }
    assert set(registry.models) == BUILTINS | {"example_majority"} and not registry.conflicts
    assert set(registry.plugin_origins()) == {*BUILTIN_PLUGINS, "example"}  # the failed ones are unregistered
    with pytest.raises(ValueError, match="unknown plugin 'x'; known: .*; plugins that failed to load: bad_import, bad_hook"):
        registry.get("x")
    assert main(["plugins"]) == 0
    err = capsys.readouterr().err
    assert all(f"relprecond: warning: {message}" in err for message in registry.failures.values())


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


def test_relations_are_the_embeddings_of_each_pairs_grid_whatever_the_batching(unstack_file, encoder):
    """Batches of one pair (read back every _STORED_EVERY batches, then the rest) and one batch give the
    same relations: each pair's embedding alone, in its slot."""
    _, scenes = read_task_file(unstack_file)
    scenes, model_encoder = scenes[:12], Encoder.load(encoder)
    pairs = sum(len(v) * (len(v) - 1) for v in map(visible_objects, scenes))
    assert pairs > 2 * _STORED_EVERY and pairs % _STORED_EVERY  # stores mid-way and a partial last one
    one_by_one = compute_relations(scenes, model_encoder, batch_size=1)
    together = compute_relations(scenes, model_encoder, batch_size=pairs)
    config = model_encoder.run.config
    for scene in scenes[:2]:
        (relations, coverage), (same, same_coverage) = one_by_one[scene.index], together[scene.index]
        np.testing.assert_allclose(relations, same, atol=1e-5, rtol=0)
        assert np.array_equal(coverage, same_coverage)
        masks = scene.masks[visible_objects(scene)]
        grids, _ = pair_grids_from_masks(masks, scene.grid, pairs=[(1, 0)], grid=config.voxel_grid,
                                         samples=config.voxel_samples, fill_threshold=config.voxel_fill)  # fmt: skip
        alone = embed_pairs(model_encoder, torch.as_tensor(grids)).numpy()[0]
        np.testing.assert_allclose(relations[1, 0], alone, atol=1e-5, rtol=0)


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


def test_the_exact_objects_pair_grids_come_batched_as_the_cpu_path_makes_them_one_by_one():
    from types import SimpleNamespace

    from relprecond.inputs import _exact_pair_grid, _exact_pair_grids
    from relvox import Grid

    config = SimpleNamespace(voxel_grid=Grid.centered(32, 0.01), voxel_samples=1, voxel_fill=0.5)
    table = [
        SceneObject(Cuboid((0.06, 0.05, 0.04)), Pose.from_xyz_yaw((0.0, 0.0, 0.02), 0.4)),
        SceneObject(Cuboid((0.05, 0.05, 0.05)), Pose.from_xyz_yaw((0.02, 0.01, 0.065))),
        SceneObject(Cuboid((0.04, 0.04, 0.04)), Pose.from_xyz_yaw((0.16, 0.0, 0.02))),  # partly past the grid
    ]
    # A plate thinner than a voxel between sample points occupies none: the pair-by-pair supersampling.
    thin = [*table[:2], SceneObject(Cuboid((0.05, 0.05, 0.003)), Pose.from_xyz_yaw((0.0, 0.08, 0.0035)))]
    for objects in (table, thin):
        visible = np.arange(len(objects))
        pairs = [(a, b) for a in visible for b in visible if a != b]
        grids, coverage = _exact_pair_grids(objects, visible, pairs, config, device="cpu")
        for (a, b), grid, covered in zip(pairs, grids, coverage, strict=True):
            expected, expected_coverage = _exact_pair_grid(objects[a], objects[b], config)
            assert np.array_equal(grid.numpy(), expected) and covered == expected_coverage
    assert 0 < _exact_pair_grids(table, np.arange(3), [(0, 2)], config, device="cpu")[1][0] < 1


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


#: The plugins that read no relation embeddings need no encoder: their tests may run beside the encoder's group.
WITHOUT_ENCODER = {m.name for m in load_registry(external=False).models.values() if not m.consumes & ENCODER_INPUTS}


@pytest.mark.slow
@pytest.mark.parametrize(
    "plugin",
    [
        pytest.param(name, marks=pytest.mark.xdist_group("relprecond-task")) if name in WITHOUT_ENCODER else name
        for name in sorted(BUILTINS)
    ],
)
def test_every_built_in_plugin_fits_and_predicts_on_a_tiny_task(plugin, unstack_file, request):
    encoder = None if plugin in WITHOUT_ENCODER else request.getfixturevalue("encoder")
    config = EvalConfig(plugin, unstack_file, CUSTOM, encoder, seeds=(0,), folds=2, scale="demo", grid_pool=8)
    result = evaluate_plugin(config)
    assert result["applicable"] and result["train_scenes"] == 32 and result["test_scenes"] == 16
    assert len(result["predictions"]) == 16 and 0.0 <= result["weighted_f1"]["mean"] <= 1.0
    assert all(0.0 <= p["probability"] <= 1.0 for p in result["predictions"])
    if plugin in ("gnn", "centroid"):  # seeds make runs repeatable
        second_run = evaluate_plugin(config)
        assert [p["probability"] for p in second_run["predictions"]] == [p["probability"] for p in result["predictions"]]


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
