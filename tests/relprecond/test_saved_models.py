"""Saved models: train, save, load, predict; the library call on one's own masks; --test-task; refusals."""

import json

import numpy as np
import pytest

from relembed.checkpoint import load_checkpoint, save_checkpoint
from relprecond.cli import main
from relprecond.config import EvalConfig, read_eval_config
from relprecond.evaluate import evaluate_plugin, read_task_file
from relprecond.make import TaskDatasetConfig, make_task
from relprecond.plugins import RegisteredModel, load_registry
from relprecond.precondition import Precondition, check_task_file, train_precondition
from relprecond.splits import Split
from relprecond.tasks import GenerationConfig, Pool
from relprecond.tasks.showcase import relations_decide_specs, write_specs
from relvox import Grid
from relvox.options import write_config

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relprecond-encoder")

CUSTOM = Split("3-3", "unstack", ((3, "standard"),), ((3, "standard"),), "a test split")
SEEDS = (0, 1)


def config_of(plugin, unstack_file, encoder=None, **extra):
    return EvalConfig(plugin, unstack_file, CUSTOM, encoder, seeds=SEEDS, folds=2, scale="demo", **extra)


@pytest.fixture(scope="module")
def saved(unstack_file, encoder, tmp_path_factory):
    """The sparse GNN fitted on the unstacking file's training scenes (2 seeds), saved; and what eval gave."""
    path = tmp_path_factory.mktemp("model") / "gnn.relp"
    train_precondition(config_of("gnn_sparse", unstack_file, encoder)).save(path)
    return path, evaluate_plugin(config_of("gnn_sparse", unstack_file, encoder))


@pytest.fixture(scope="module")
def other_file(tmp_path_factory):
    """9 scenes of `make-task --scenes-from` drawn with another seed (3 of the training part, 6 of the test part)."""
    folder = tmp_path_factory.mktemp("other")
    specs = write_specs(folder / "specs.jsonl", relations_decide_specs(9, train=3, seed=5))
    config = TaskDatasetConfig("unstack", (Pool(3, "standard", "test", 1),), GenerationConfig(seed=5), batch_size=9)
    make_task(folder / "other.mcap", config, workers=1, specs=specs)
    return folder / "other.mcap"


def eval_probabilities(result, seed):
    return {p["scene"]: p["probability"] for p in result["predictions"] if p["seed"] == seed}


def test_a_saved_model_predicts_bit_for_bit_what_its_evaluation_did(saved, unstack_file, tmp_path, capsys):
    path, result = saved
    model = Precondition.load(path)
    assert set(model.models) == set(SEEDS) and model.seed in SEEDS
    card = model.card
    assert card["plugin"]["name"] == "gnn_sparse" and card["task"] == {"kind": "unstack", "label_names": ["remove", "block"]}
    assert card["training"]["scenes"] == 32 and len(card["training"]["scenes_sha256"]) == 64
    assert card["encoder"]["sha256"] == result["encoder"]["sha256"] and card["threshold"] == 0.5
    assert card["selection"]["choice"]["epochs"] == result["selection"]["choice"]["epochs"]
    losses = {entry["seed"]: entry["train_log_loss"] for entry in card["seeds"]}
    assert model.seed == min(losses, key=losses.get)
    out = tmp_path / "p.json"
    for seed in SEEDS:
        assert main(["predict", "--model", str(path), "--task", str(unstack_file), "--seed", str(seed), "--out", str(out)]) == 0
        predicted = {p["scene"]: p["probability"] for p in json.loads(out.read_text())["predictions"]}
        expected = eval_probabilities(result, seed)
        assert {k: predicted[k] for k in expected} == expected  # exactly, on the test scenes eval scored
        assert len(predicted) == 48  # and every other scene of the file
    printed = capsys.readouterr().out
    assert "probability" in printed and "48 scenes, seed 1: against the recorded labels F1" in printed


def test_the_library_call_answers_for_ones_own_masks(saved, unstack_file):
    path, result = saved
    model = Precondition.load(path)
    _, scenes = read_task_file(unstack_file)
    scene = scenes[40]
    labels = [o.label for o in scene.objects]
    verdict = model.predict(scene.masks, labels, scene.grid)
    expected = eval_probabilities(result, model.seed)[scene.index]
    # Relations embedded in another batch than the cached file's round differently: close, not equal.
    assert verdict.probability == pytest.approx(expected, abs=1e-5)
    predicted = {p["scene"]: p["predicted"] for p in result["predictions"] if p["seed"] == model.seed}
    assert verdict.holds == predicted[scene.index]
    # A loaded model keeps none of the scenes it answers for (a robot asks it again and again).
    model.predict(scene.masks, labels, scene.grid)
    assert not model.fitted().collate.graphs._graphs
    # Objects the sensor missed are left out, as they are for a task file's scene.
    with_empty = np.concatenate([scene.masks, np.zeros_like(scene.masks[:1])])
    assert model.predict(with_empty, [*labels, "block"], scene.grid).probability == pytest.approx(verdict.probability, abs=1e-5)


def test_the_library_call_refuses_what_the_model_cannot_answer(saved, unstack_file):
    model = Precondition.load(saved[0])
    _, scenes = read_task_file(unstack_file)
    scene = scenes[40]
    labels = [o.label for o in scene.objects]
    other = Grid(scene.grid.shape, scene.grid.voxel_size * 2, scene.grid.lower)
    with pytest.raises(ValueError, match="masks are on the grid .* the model was trained on"):
        model.predict(scene.masks, labels, other)
    with pytest.raises(ValueError, match="are not on the grid"):
        model.predict(scene.masks[:, :-1], labels, scene.grid)
    with pytest.raises(ValueError, match="1 object seen .* at least 2"):
        model.predict(scene.masks[:1], labels[:1], scene.grid)
    with pytest.raises(ValueError, match="labels knife are not the model's"):
        model.predict(scene.masks, ["knife", *labels[1:]], scene.grid)
    with pytest.raises(ValueError, match="one label per mask"):
        model.predict(scene.masks, labels[:2], scene.grid)
    with pytest.raises(ValueError, match="no seed 7"):
        model.predict(scene.masks, labels, scene.grid, seed=7)
    with pytest.raises(ValueError, match="holds cut scenes, but the model answers for unstack"):
        check_task_file(model, {"config": json.dumps({"task": "cut"})}, unstack_file)


def test_damaged_cut_off_and_foreign_model_files_are_refused_in_one_line(saved, unstack_file, encoder, tmp_path, capsys):
    data = saved[0].read_bytes()
    damaged, cut, empty = tmp_path / "damaged.relp", tmp_path / "cut.relp", tmp_path / "empty.relp"
    damaged.write_bytes(data[:-100] + bytes([data[-100] ^ 1]) + data[-99:])
    cut.write_bytes(data[: len(data) // 2])
    empty.write_bytes(b"")
    cases = {
        damaged: "is damaged: its SHA-256 digest does not match",
        cut: "is damaged",
        tmp_path / "header.relp": "cut-off relprecond model",
        empty: "not a relprecond model: it is an empty file",
        unstack_file: "not a relprecond model: it is an MCAP file",
        encoder: "not a relprecond model: it is a relembed encoder checkpoint",
        tmp_path / "missing.relp": "does not exist",
    }
    (tmp_path / "header.relp").write_bytes(data[:10])
    out = tmp_path / "p.json"
    for path, message in cases.items():
        assert main(["predict", "--model", str(path), "--task", str(unstack_file), "--out", str(out)]) == 2
        error = capsys.readouterr().err
        assert message in error and error.count("\n") == 1, error
    assert not out.exists()


def test_predict_refuses_a_wrong_encoder_and_a_pair_dataset_and_writes_nothing(saved, unstack_file, encoder, tmp_path, capsys):
    path = saved[0]
    run = load_checkpoint(encoder)
    run.epoch += 1  # another checkpoint: other bytes, another digest
    other = tmp_path / "other.pt"
    save_checkpoint(run, other)
    out = tmp_path / "p.json"
    args = ["predict", "--model", str(path), "--task", str(unstack_file), "--out", str(out)]
    assert main([*args, "--encoder", str(other)]) == 2
    assert "is not the encoder" in capsys.readouterr().err
    pairs = encoder.parent.parent / "pairs.mcap"  # the encoder's training pairs (conftest)
    assert main(["predict", "--model", str(path), "--task", str(pairs), "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert "relsim pair dataset" in error and "not a relprecond task dataset" in error, error
    assert not out.exists() and not list(pairs.parent.glob("pairs.mcap.relations-*"))


def test_predict_on_scenes_from_another_file_and_the_viewer_reads_it(saved, other_file, tmp_path):
    from relprecond.inputs import file_digest
    from relviz.predictions import load_result

    out = tmp_path / "p.json"
    assert main(["predict", "--model", str(saved[0]), "--task", str(other_file), "--out", str(out), "--no-progress"]) == 0
    result = json.loads(out.read_text())
    assert result["format"] == "relprecond-predict-1" and len(result["predictions"]) == 9
    assert result["task_file"]["sha256"] == file_digest(other_file)
    shown = load_result(out, other_file, file_digest(other_file), "unstack", list(range(9)))
    assert set(shown.by_scene) == set(range(9)) and shown.split == "3-3"


def test_eval_tests_on_another_file(unstack_file, other_file, encoder):
    tested = evaluate_plugin(config_of("centroid", unstack_file, test_task=other_file))
    assert tested["test_scenes"] == 6 and tested["train_file"]["path"] == str(unstack_file)
    assert {p["scene"] for p in tested["predictions"]} == set(range(3, 9))
    everything = evaluate_plugin(config_of("centroid", unstack_file, test_task=other_file, test_part="all"))
    assert everything["test_scenes"] == 9
    # Trained on the same scenes with the same seeds: the same models, so the same answers where both test.
    shared = {(p["seed"], p["scene"]): p["probability"] for p in everything["predictions"]}
    assert all(shared[(p["seed"], p["scene"])] == p["probability"] for p in tested["predictions"])


class Plain:
    """An estimator without state() and restore(): it can be evaluated, not saved."""

    def fit(self, train, labels, validation, validation_labels):
        self.value = float(np.mean(labels))

    def predict(self, scenes):
        return np.full(len(scenes), self.value)


def test_train_on_the_command_line_and_what_it_refuses(unstack_file, tmp_path, capsys):
    out = tmp_path / "centroid.relp"
    args = ["train", "--plugin", "centroid", "--task", str(unstack_file), "--split", "345-7", "--out"]
    options = ["--seeds", "2", "--folds", "2", "--scale", "demo", "--no-progress"]
    assert main([*args, str(out), *options]) == 0  # the file has no test scenes of 345-7: training needs none
    assert "wrote" in capsys.readouterr().out
    model = Precondition.load(out)
    assert model.encoder is None and model.card["training"]["split"]["name"] == "345-7"
    assert main([*args, str(tmp_path), *options]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main([*args, str(tmp_path / "missing" / "m.relp"), *options]) == 0  # a missing folder is made
    assert Precondition.load(tmp_path / "missing" / "m.relp").card["training"]["split"]["name"] == "345-7"
    capsys.readouterr()
    registry = load_registry(external=False)
    registry.models["plain"] = RegisteredModel("plain", lambda context: Plain(), frozenset(), "", "tests", "tests", "0")
    with pytest.raises(ValueError, match="plugin plain cannot be saved: its model has no state"):
        train_precondition(config_of("plain", unstack_file), registry=registry)


def test_a_task_file_and_a_pair_dataset_opened_as_the_other_are_named_not_called_damaged(unstack_file, encoder, capsys):
    from relsim.cli import main as relsim

    pairs = encoder.parent.parent / "pairs.mcap"
    for command in ("check", "info"):
        assert relsim([command, str(unstack_file)]) == 2
        error = capsys.readouterr()
        assert "not a relsim pair dataset" in error.err and "relprecond task dataset" in error.err
        assert "DAMAGED" not in error.out + error.err
    assert main(["info", str(pairs)]) == 2
    assert (
        "not a relprecond task dataset (no 'relprecond' metadata record): it is a relsim pair dataset" in capsys.readouterr().err
    )


def test_predict_refuses_a_model_of_another_task_and_a_scene_with_one_object(saved, unstack_file, tmp_path, capsys):
    from relprecond.modelfile import read_model, write_model

    card, arrays = read_model(saved[0])
    forged = tmp_path / "cut.relp"
    out = tmp_path / "p.json"
    write_model(forged, {**card, "task": {"kind": "cut", "label_names": ["knife", "food", "distractor"]}}, arrays)
    assert main(["predict", "--model", str(forged), "--task", str(unstack_file), "--out", str(out)]) == 2
    assert "the saved weights do not fit the model: size mismatch" in capsys.readouterr().err  # 3 labels, not 2
    write_model(forged, {**card, "task": {**card["task"], "kind": "cut"}}, arrays)
    assert main(["predict", "--model", str(forged), "--task", str(unstack_file), "--out", str(out)]) == 2
    assert "holds unstack scenes, but the model answers for cut" in capsys.readouterr().err
    block = {"shape": {"kind": "cuboid", "size": [0.08, 0.05, 0.04]}, "position": [0, 0, 0.02]}
    far = {**block, "position": [0.9, 0, 0.02]}  # beyond the workspace: the sensor sees only the first block
    spec = {"objects": [block, far], "remove": 0}
    specs = tmp_path / "lonely.jsonl"
    specs.write_text(json.dumps(spec) + "\n")
    lonely = tmp_path / "lonely.mcap"
    make_task(lonely, TaskDatasetConfig("unstack", (Pool(2, "standard", "test", 1),)), workers=1, specs=specs)
    assert main(["predict", "--model", str(saved[0]), "--task", str(lonely), "--out", str(out)]) == 2
    assert "scene 0: 1 object seen (a non-empty mask); a precondition needs at least 2" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob("lonely.mcap.relations-*"))


def test_eval_refuses_a_bad_test_task_before_it_computes_or_writes_anything(unstack_file, encoder, tmp_path, capsys):
    copy = tmp_path / "unstack.mcap"
    copy.write_bytes(unstack_file.read_bytes())
    pairs = encoder.parent.parent / "pairs.mcap"
    args = ["eval", "--plugin", "gnn_sparse", "--task", str(copy), "--split", "345-7", "--encoder", str(encoder)]
    assert main([*args, "--test-task", str(pairs), "--out", str(tmp_path / "r.json")]) == 2
    assert "it is a relsim pair dataset" in capsys.readouterr().err
    assert main([*args, "--test-task", str(copy)]) == 2  # its scenes of 345-7's test pools: none
    assert "holds no test scenes of split 345-7" in capsys.readouterr().err
    assert main([*args, "--test-part", "all"]) == 2
    assert "--test-part goes with --test-task" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["unstack.mcap"]  # no relations cache, no result


def test_eval_and_train_start_from_a_saved_config_or_an_eval_result(unstack_file, tmp_path, capsys):
    first = tmp_path / "r.json"
    args = ["--plugin", "centroid", "--task", str(unstack_file), "--split", "345-7", "--test-task", str(unstack_file)]
    options = ["--test-part", "all", "--seeds", "2", "--folds", "2", "--scale", "demo", "--no-progress"]
    assert main(["eval", *args, *options, "--out", str(first)]) == 0
    result = json.loads(first.read_text())
    wanted = EvalConfig(
        "centroid", unstack_file, "345-7", seeds=SEEDS, folds=2, scale="demo", test_task=unstack_file, test_part="all"
    )
    assert read_eval_config(first) == wanted
    rerun = tmp_path / "new" / "r.json"
    assert main(["eval", "--config", str(first), "--seeds", "1", "--out", str(rerun), "--no-progress"]) == 0
    assert json.loads(rerun.read_text())["config"] == {**result["config"], "seeds": [0]}
    saved = tmp_path / "config.json"
    write_config(wanted, saved)
    model = tmp_path / "m.relp"
    assert main(["train", "--config", str(saved), "--out", str(model), "--no-progress"]) == 0  # its test task is not read
    assert Precondition.load(model).card["training"]["split"]["name"] == "345-7"
    capsys.readouterr()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**result, "config": {**result["config"], "folds": 1}}))
    assert main(["eval", "--config", str(bad)]) == 2
    assert f"--config {bad}: folds must be an integer >= 2, got 1" in capsys.readouterr().err
    assert main(["eval", "--task", str(unstack_file)]) == 2
    assert "give --plugin, --split (or --config FILE)" in capsys.readouterr().err
