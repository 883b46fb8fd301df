"""Training from relsim data: the loss falls, held-out triplets beat chance; checkpoints and resume; the CLI."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from relembed.checkpoint import load_checkpoint, new_run
from relembed.cli import build_parser, main, train_config
from relembed.config import PRESETS, TrainConfig
from relembed.data import load_scenes, split_rows
from relembed.evaluation import effect_rmse, knn_probe, triplet_counts
from relembed.inference import embed_table, head_predictions
from relembed.train import fit_head, train
from relembed.validation import evaluation_report
from relvox.options import read_config

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relembed-pairs")

#: Exact training grids: the learning thresholds below were measured without the sensor's errors.
TINY = dataclasses.replace(PRESETS["cpu-small"], grid=40, batch_size=24, epochs=2, validation_fraction=0.2, augment="none")
#: TINY for the 60 scenes of ``few_pairs``: half of them held out, so that every held-out metric has triplets;
#: with the sensor's errors, so that a resumed run must draw them again as the uninterrupted one did.
FEW = dataclasses.replace(TINY, validation_fraction=0.5, augment="sensor")


def test_scenes_decode_with_consistent_targets(pairs):
    table = load_scenes([pairs])
    assert len(table) == 240 and table.actions.shape == (240, 18, 5)
    np.testing.assert_allclose(np.linalg.norm(table.actions[..., :3], axis=-1) * 0.1, table.magnitudes, rtol=1e-5)
    ratio = np.linalg.norm(table.position_ratio(), axis=-1)
    assert ratio.min() >= 0 and np.median(ratio) == pytest.approx(1.0, abs=0.05)  # most actions move freely
    # The literal reading of the paper (desired = 1 for fixed actions): the raw displacement in metres.
    np.testing.assert_allclose(table.position_ratio("literal"), table.delta_position)
    assert np.all(table.kinds == 0) and 0.0 < table.contact.mean() < 1.0
    # Position-like targets in 1 cm voxels: free actions move by about the commanded voxels.
    free = ~table.contact
    assert np.median(np.abs(table.voxel_displacement - table.commanded_voxels)[free]) <= 1.0
    touching = table.contact_mean[table.contact]
    assert np.all(np.abs(touching) < 60) and np.abs(touching).max() > 2  # voxels of the 1 m grid, not metres
    assert np.all(table.surface_gap >= 0) and np.all(table.centre_distance > table.surface_gap)
    train_rows, held = split_rows(240, validation_fraction=0.2, seed=0)
    assert len(held) == 48 and not set(train_rows) & set(held)
    assert np.array_equal(split_rows(240, validation_fraction=0.2, seed=0)[1], held)


def test_a_pool_of_decoding_processes_gives_the_same_table(pairs, monkeypatch):
    """Five tasks of 50 scenes (the parent cuts the chunks; the two spawned workers only decode them)."""
    import pickle

    import relembed.data

    alone = load_scenes([pairs])
    monkeypatch.setattr(relembed.data, "LOAD_CHUNK", 50)
    pooled = load_scenes([pairs, pairs], workers=2)  # twice the file: chunks of both shards, in order
    assert len(pooled) == 480 and pooled.sources[240:] == alone.sources == pooled.sources[:240]
    for field in dataclasses.fields(alone):
        one, both = getattr(alone, field.name), getattr(pooled, field.name)
        if isinstance(one, np.ndarray):
            np.testing.assert_array_equal(both, np.concatenate([one, one]))
        else:  # scene objects: the same values (their pickles, object by object)
            assert [pickle.dumps(x) for x in both] == [pickle.dumps(x) for x in one] * 2
    with pytest.raises(ValueError, match="workers must be >= 1"):
        load_scenes([pairs], workers=0)


@pytest.mark.slow
def test_the_trained_encoder_beats_the_untrained_one_and_the_trivial_features_on_held_out_scenes(pairs, tmp_path):
    """A short run of the CPU preset on 192 scenes, judged on the 48 held-out ones by relembed eval's table."""
    config = dataclasses.replace(TINY, epochs=6)
    run = train([pairs], tmp_path / "run", config, progress=False)
    first, last = run.history[0], run.history[-1]
    assert last["position_prediction"] < first["position_prediction"]
    assert "position_triplet_mean_all" in first and not any(key.startswith("grad_") for key in first)  # cpu-small: off
    table = load_scenes([pairs])
    _, held = split_rows(len(table), validation_fraction=config.validation_fraction, seed=config.seed)
    report = evaluation_report(run, table.subset(held), device="cpu")
    knn, triplets = report.rows["k-NN contact F1"], report.rows["position triplets: all"]
    # Noise features of the same size must not pass the bounds below: the held-out set decides, not luck.
    noise = torch.randn(len(held), 256, generator=torch.Generator().manual_seed(0))
    held_table = table.subset(held)
    noise_knn = knn_probe(noise.double(), held_table.contact, held_table.position_ratio())["contact_f1"]
    noise_triplets = triplet_counts(held_table, run.config.loss_config, {"noise": noise})["position"]["noise"]["all"]
    assert knn["trained"] > max(knn["untrained"], knn["centre distance"], noise_knn) + 0.1, (knn, noise_knn)
    assert triplets["trained"] > max(triplets["untrained"], triplets["centre distance"], noise_triplets[0] / noise_triplets[1])


def test_checkpoint_round_trip_and_resume_continue_the_same_run(few_pairs, tmp_path):
    straight = train([few_pairs], tmp_path / "straight", FEW, progress=False)
    once = train([few_pairs], tmp_path / "split", dataclasses.replace(FEW, epochs=1), progress=False)
    assert once.epoch == 1
    with pytest.raises(ValueError, match="another config"):
        train([few_pairs], tmp_path / "split", dataclasses.replace(FEW, lr=1.0), resume=True, progress=False)
    # Resuming with more epochs continues the 1-epoch run where it stopped.
    resumed = train([few_pairs], tmp_path / "split", FEW, resume=True, progress=False)
    assert resumed.epoch == 2 and resumed.step == straight.step
    for a, b in zip(straight.encoder.state_dict().values(), resumed.encoder.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    loaded = load_checkpoint(tmp_path / "straight" / "checkpoint.pt")
    # A metric without triplets in a batch is NaN, which equals nothing: compare the histories as written.
    assert loaded.config == FEW and json.dumps(loaded.history) == json.dumps(straight.history)
    for a, b in zip(straight.encoder.state_dict().values(), loaded.encoder.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="exists; pass --resume"):
        train([few_pairs], tmp_path / "straight", FEW, progress=False)


def test_a_compiled_run_compiles_its_encoder_and_writes_the_same_checkpoint_keys(few_pairs, tmp_path, monkeypatch):
    """--compile reaches train(), which compiles the encoder in place (nn.Module.compile: here with the eager
    backend, so that the test does not spend minutes compiling on the CPU); the checkpoint loads into a plain run."""
    compiled = []
    original = torch.nn.Module.compile

    def compile_eagerly(module, **options):
        compiled.append(type(module).__name__)
        original(module, backend="eager")

    monkeypatch.setattr(torch.nn.Module, "compile", compile_eagerly)
    out = tmp_path / "compiled"
    common = ["--preset", "cpu-small", "--grid", "40", "--epochs", "1", "--batch-size", "24", "--no-progress"]
    assert main(["train", "--data", str(few_pairs), "--out", str(out), "--compile", *common]) == 0
    assert compiled == ["RelationEncoder"]
    loaded = load_checkpoint(out / "checkpoint.pt")
    assert loaded.encoder.state_dict().keys() == new_run(loaded.config, fingerprint="").encoder.state_dict().keys()


def test_workers_is_the_decoding_flag_of_every_command_and_decode_workers_still_works(tmp_path, monkeypatch, capsys):
    import importlib

    import relembed.checkpoint
    import relembed.data

    training = importlib.import_module("relembed.train")  # the module: the package exports its function train
    asked = []

    def load_scenes(data, *, workers, **_):
        asked.append(workers)
        raise ValueError("decoding stops here")

    def train(data, out, config, *, decode_workers, **_):
        asked.append(decode_workers)
        raise ValueError("training stops here")

    monkeypatch.setattr(relembed.checkpoint, "load_checkpoint", lambda *_, **__: None)
    monkeypatch.setattr(relembed.data, "load_scenes", load_scenes)
    monkeypatch.setattr(training, "train", train)
    data = ["--data", str(tmp_path / "pairs.mcap")]
    commands = (
        ["train", *data, "--out", str(tmp_path / "run"), "--preset", "cpu-small", "--no-progress"],
        ["eval", *data, "--checkpoint", "c.pt"],
        ["embed", *data, "--checkpoint", "c.pt", "--out", str(tmp_path / "e.npz")],
    )
    for command in commands:
        for flag, value in (("--workers", 3), ("--decode-workers", 2)):
            assert main([*command, flag, str(value)]) == 2
            assert asked.pop() == value and "stops here" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*commands[1], "--workers", "0"])
    assert "argument --workers/--decode-workers: must be >= 1, got 0" in capsys.readouterr().err


def test_command_line(few_pairs, tmp_path, capsys):
    out = tmp_path / "cli"
    common = ["--preset", "cpu-small", "--grid", "40", "--epochs", "1", "--batch-size", "24", "--no-progress"]
    assert main(["train", "--data", str(few_pairs), "--out", str(out), *common]) == 0
    assert "trained 1 epochs" in capsys.readouterr().out
    checkpoint = out / "checkpoint.pt"
    assert main(["embed", "--checkpoint", str(checkpoint), "--data", str(few_pairs), "--out", str(tmp_path / "e.npz")]) == 0
    saved = np.load(tmp_path / "e.npz")
    assert saved["embeddings"].shape == (60, 256) and np.all(np.isfinite(saved["embeddings"]))
    assert main(["eval", "--checkpoint", str(checkpoint), "--data", str(few_pairs)]) == 0
    table = capsys.readouterr().out
    assert "position triplets: all" in table and "k-NN contact F1" in table and "margin" in table
    assert main(["train", "--data", str(few_pairs), "--out", str(out), "--device", "cuda:0", *common]) == 2
    assert "CUDA is not available" in capsys.readouterr().err or torch.cuda.is_available()
    assert main(["eval", "--checkpoint", str(tmp_path / "none.pt"), "--data", str(few_pairs)]) == 2
    with pytest.raises(SystemExit):
        main(["train", "--data", str(few_pairs), "--out", str(out), "--model", "vgg"])
    with pytest.raises(ValueError, match="batch_size must be >= 2"):
        TrainConfig(batch_size=1)


def test_a_run_saves_its_config_and_trains_from_it(few_pairs, tmp_path, capsys):
    out = tmp_path / "made" / "run"  # the folders are made
    flags = ["--preset", "cpu-small", "--grid", "40", "--epochs", "1", "--batch-size", "24", "--no-residual", "--gradient-norms"]
    assert main(["train", "--data", str(few_pairs), "--out", str(out), *flags, "--no-progress"]) == 0
    saved = out / "config.json"
    run = load_checkpoint(out / "checkpoint.pt")
    config = run.config
    assert read_config(TrainConfig, saved) == config and not config.residual and config.grid == 40
    expected = dataclasses.replace(PRESETS["cpu-small"], grid=40, epochs=1, batch_size=24, residual=False, gradient_norms=True)
    assert config == expected
    # Each weighted term's gradient norm, measured on the epoch's first batch.
    assert {"grad_position_triplet", "grad_orientation_prediction", "grad_position_prediction"} <= set(run.history[0])

    def parsed(*argv):
        return train_config(build_parser().parse_args(["train", "--data", str(few_pairs), "--out", str(tmp_path / "b"), *argv]))

    assert parsed("--config", str(saved)) == config
    assert parsed("--config", str(saved), "--epochs", "3", "--residual") == dataclasses.replace(config, epochs=3, residual=True)
    assert parsed("--preset", "cpu-small", "--lr", "0.01", "--direct-displacement") == dataclasses.replace(
        PRESETS["cpu-small"], lr=0.01, residual=False
    )
    assert parsed() == PRESETS["paper"]
    capsys.readouterr()
    for text, message in (("[]", "must be a JSON object"), ('{"grid": 40}', "missing keys model"), ("{", "not a JSON file")):
        (tmp_path / "bad.json").write_text(text)
        assert (
            main(["train", "--data", str(few_pairs), "--out", str(tmp_path / "c"), "--config", str(tmp_path / "bad.json")]) == 2
        )
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert (
        main(["train", "--data", str(few_pairs), "--out", str(tmp_path / "c"), "--config", str(saved), "--preset", "paper"]) == 2
    )
    assert "leave out --preset" in capsys.readouterr().err and not (tmp_path / "c").exists()


def test_the_effect_head_fitted_alone_learns_and_leaves_the_encoder(pairs, few_pairs, tmp_path):
    """fit_head: the head's errors on its scenes fall, the encoder is untouched, the same seed gives the
    same head; in train() it is the run's last history line, made once (again only for another count)."""
    table = load_scenes([pairs])
    rows, _ = split_rows(len(table), validation_fraction=0.2, seed=0)
    scenes = table.subset(rows)
    config = dataclasses.replace(TINY, head_epochs=30)

    def errors(run):
        embeddings = embed_table(run, table, rows, device="cpu")
        return effect_rmse(head_predictions(run.head, embeddings, scenes.actions), scenes)

    run = new_run(config, fingerprint="")
    encoder = {k: v.clone() for k, v in run.encoder.state_dict().items()}
    before = errors(run)
    metrics = fit_head(run, table, rows, device="cpu")
    after = errors(run)
    assert all(torch.equal(v, run.encoder.state_dict()[k]) for k, v in encoder.items())
    assert after["voxel_displacement"] < 0.98 * before["voxel_displacement"], (before, after)
    assert after["contact_mean"] < 0.98 * before["contact_mean"], (before, after)
    assert after["orientation"] < before["orientation"], (before, after)
    assert metrics["head_epochs"] == 30 and {"head_position_prediction", "head_orientation_prediction"} <= set(metrics)
    refitted = new_run(config, fingerprint="")
    fit_head(refitted, table, rows, device="cpu")
    assert all(torch.equal(v, refitted.head.state_dict()[k]) for k, v in run.head.state_dict().items())

    one = dataclasses.replace(config, epochs=1, head_epochs=2, validation_fraction=FEW.validation_fraction)
    trained = train([few_pairs], tmp_path / "run", one, progress=False)
    assert len(trained.history) == 2 and trained.history[-1]["head_epochs"] == 2 and "head_epochs" not in trained.history[0]
    # A metric without triplets in a batch is NaN, which equals nothing: compare the histories as written.
    assert json.dumps(load_checkpoint(tmp_path / "run" / "checkpoint.pt").history) == json.dumps(trained.history)
    same = train([few_pairs], tmp_path / "run", one, resume=True, progress=False)
    assert len(same.history) == 2  # nothing left to do
    # Another count fits again from the jointly trained head: as a run fitted with that count at once.
    more = train([few_pairs], tmp_path / "run", dataclasses.replace(one, head_epochs=3), resume=True, progress=False)
    at_once = train([few_pairs], tmp_path / "once", dataclasses.replace(one, head_epochs=3), progress=False)
    assert len(more.history) == 3 and more.history[-1]["head_epochs"] == 3
    assert all(torch.equal(v, at_once.head.state_dict()[k]) for k, v in more.head.state_dict().items())
    # More joint epochs start from the joint head too: a 2-epoch run without a fit, exactly.
    longer = train([few_pairs], tmp_path / "run", dataclasses.replace(one, epochs=2, head_epochs=0), resume=True, progress=False)
    straight = train([few_pairs], tmp_path / "straight", dataclasses.replace(one, epochs=2, head_epochs=0), progress=False)
    assert all(torch.equal(v, straight.head.state_dict()[k]) for k, v in longer.head.state_dict().items())
    assert all(torch.equal(v, straight.encoder.state_dict()[k]) for k, v in longer.encoder.state_dict().items())
    with pytest.raises(ValueError, match="needs a prediction loss"):
        dataclasses.replace(one, losses="contrastive-only")


def test_embed_table_gives_each_row_its_own_embedding_in_any_batching(pairs):
    """Batches of 3 over 7 rows (the last one short) give the rows of one batch of 7, in order; no rows, no embeddings."""
    table = load_scenes([pairs])
    run = new_run(TINY, fingerprint="")
    rows = np.array([5, 0, 3, 3, 9, 1, 2])
    whole = embed_table(run, table, rows, device="cpu", batch_size=7)
    batched = embed_table(run, table, rows, device="cpu", batch_size=3)
    torch.testing.assert_close(batched, whole, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(whole[2], whole[3], rtol=0, atol=0)  # the same scene twice
    assert embed_table(run, table, rows[:0], device="cpu").shape == (0, 256)
