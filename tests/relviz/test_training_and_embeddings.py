"""relviz replay of relembed runs, and the embedding projection (from a checkpoint and from `relembed embed`)."""

import json

import numpy as np
import pytest

from relembed.checkpoint import load_checkpoint
from relembed.cli import main as relembed_main
from relembed.data import load_scenes
from relviz.colors import colormap
from relviz.embeddings import display_scale, project
from relviz.readback import read_recording
from relviz.training import group_of

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relviz-data")


def test_checkpoint_history_as_scalars(run_folder, tmp_path, relviz):
    out = tmp_path / "run.rrd"
    code, text, _ = relviz("replay", run_folder, "--save", out)  # the run folder: its checkpoint.pt
    assert code == 0 and "1 epochs" in text
    history = load_checkpoint(run_folder / "checkpoint.pt").history
    contents = read_recording(out)
    assert contents.application_id == "relviz-training"
    for name, value in history[0].items():
        if name == "epoch":
            continue
        rows = contents.rows(f"/training/{group_of(name)}/{name}", "Scalars:scalars")
        assert rows == [((("epoch", 1),), [pytest.approx(value, nan_ok=True)])], name
    assert group_of("total") == "loss" and group_of("val_position_triplet_accuracy") == "accuracy"
    assert contents.entities >= {"/training/loss/total", "/training/accuracy/val_position_triplet_accuracy"}
    assert '"model": "small"' in contents.values("/text/run", "TextDocument:text")[0][0]


def test_log_jsonl_and_an_empty_log(run_folder, tmp_path, relviz):
    out = tmp_path / "log.rrd"
    code, _, _ = relviz("replay", run_folder / "log.jsonl", "--save", out)
    assert code == 0
    total = json.loads((run_folder / "log.jsonl").read_text().splitlines()[0])["total"]
    assert read_recording(out).values("/training/loss/total", "Scalars:scalars") == [[pytest.approx(total)]]
    (tmp_path / "empty").mkdir()
    code, _, err = relviz("replay", tmp_path / "empty", "--save", out)
    assert code == 2 and "without a checkpoint.pt" in err
    # A head fit's line (relembed train --head-epochs) is no epoch: it goes into the run's text.
    fitted = tmp_path / "fitted.jsonl"
    head = {"head_position_prediction": 3.5, "head_epochs": 4, "val_voxel_displacement_rmse": 2.0, "epoch": 1}
    fitted.write_text((run_folder / "log.jsonl").read_text() + json.dumps(head) + "\n")
    code, _, _ = relviz("replay", fitted, "--save", out)
    contents = read_recording(out)
    assert code == 0 and contents.values("/training/loss/total", "Scalars:scalars") == [[pytest.approx(total)]]
    assert "/training/loss/head_position_prediction" not in contents.entities
    assert "effect head fitted alone: head_position_prediction 3.5" in contents.values("/text/run", "TextDocument:text")[0][0]


@pytest.fixture(scope="module")
def from_checkpoint(pairs, run_folder, tmp_path_factory):
    from relviz.cli import main

    out = tmp_path_factory.mktemp("embeddings") / "emb.rrd"
    argv = ["embeddings", "--checkpoint", str(run_folder / "checkpoint.pt"), "--data", str(pairs), "--save", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    return read_recording(out)


def test_embeddings_from_a_checkpoint(from_checkpoint, pairs):
    contents = from_checkpoint
    table = load_scenes([pairs])
    points = contents.values("/embedding/by_contact", "Points3D:positions")[0]
    assert len(points) == len(table) == 6
    contact = table.contact.mean(axis=1)
    colours = contents.values("/embedding/by_contact", "Points3D:colors")[0]
    expected = colormap(contact)
    assert colours == [int.from_bytes(bytes(c), "big") for c in expected]
    assert contents.values("/embedding/by_contact", "Points3D:labels")[0] == [f"scene {i}" for _, i in table.sources]
    # The linked scenes: one per row, on the row timeline.
    assert [dict(p)["row"] for p, _ in contents.rows("/scene/referrant", "Transform3D:translation")] == list(range(6))
    assert len(contents.values("/embedding/current", "Points3D:positions")) == 6


def test_embed_output_gives_the_same_projection(from_checkpoint, pairs, run_folder, tmp_path, relviz):
    npz = tmp_path / "emb.npz"
    assert (
        relembed_main(["embed", "--checkpoint", str(run_folder / "checkpoint.pt"), "--data", str(pairs), "--out", str(npz)]) == 0
    )
    out = tmp_path / "npz.rrd"
    code, text, _ = relviz("replay", npz, "--save", out, "--no-progress")
    assert code == 0 and "6 embeddings" in text
    with np.load(npz) as archive:
        coords, explained = project(archive["embeddings"])
    from_npz = read_recording(out).values("/embedding/by_position_ratio", "Points3D:positions")[0]
    np.testing.assert_allclose(from_npz, coords * display_scale(coords), rtol=1e-4, atol=1e-4)
    assert 0.0 < explained.sum() <= 1.0 + 1e-9
    # A checkpoint's embeddings equal relembed embed's: the same points either way.
    drawn = from_checkpoint.values("/embedding/by_contact", "Points3D:positions")[0]
    np.testing.assert_allclose(drawn, coords * display_scale(coords), rtol=1e-3, atol=1e-3)
    code, _, err = relviz("embeddings", "--embeddings", npz, "--scenes", "3", "--save", out)
    assert code == 2 and "at least 2" in err


def test_embeddings_need_their_data(pairs, run_folder, tmp_path, relviz):
    out = tmp_path / "x.rrd"
    code, _, err = relviz("embeddings", "--checkpoint", run_folder / "checkpoint.pt", "--save", out)
    assert code == 2 and "needs --data" in err
    npz = tmp_path / "moved.npz"
    np.savez(npz, embeddings=np.zeros((3, 4)), shards=np.array(["/nowhere/pairs.mcap"] * 3), indices=np.arange(3))
    code, _, err = relviz("replay", npz, "--save", out)
    assert code == 2 and "pass them with --data" in err
    np.savez(npz, embeddings=np.zeros((3, 4)), shards=np.array(["pairs.mcap"] * 3), indices=np.array([0, 1, 99]))
    code, _, err = relviz("replay", npz, "--data", pairs, "--save", out)
    assert code == 2 and "scene 99 of pairs.mcap" in err
    assert not out.exists()
