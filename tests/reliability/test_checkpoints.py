"""Checkpoints: no pickled code runs, a changed bit is refused, incomplete ones are named, and a
non-finite loss stops training before it can reach a checkpoint."""

import dataclasses
import hashlib
import io
import json
import os

import numpy as np
import pytest
import torch

from relembed.checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_HEADER, load_checkpoint, new_run, save_checkpoint
from relembed.cli import main as relembed
from relembed.config import PRESETS
from relembed.train import train
from relsim import ActionConfig, RecordConfig, SceneConfig, sample_scene
from relsim.datasets.writer import DatasetWriter
from relsim.physics import Effect
from relsim.record import record_metadata
from relsim.schema import encode_scene

#: The smallest grid the small model takes: a checkpoint of about 7 MB.
TINY = dataclasses.replace(PRESETS["cpu-small"], grid=35, batch_size=4, epochs=1, validation_fraction=0.2)


class Payload:
    """Unpickling this creates ``marker``: a stand-in for any code a crafted checkpoint could run."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


def sealed(payload: bytes) -> bytes:
    """A checkpoint container around torch.save bytes, with the right digest."""
    return CHECKPOINT_HEADER + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload


def saved(state) -> bytes:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def checkpoint_state(run, *, epoch: int, step: int, history: list) -> dict:
    """The plain-data state a relembed checkpoint holds, of ``run`` (TINY, fingerprint "0123")."""
    return {
        "format": CHECKPOINT_FORMAT,
        "config": dataclasses.asdict(TINY),
        "encoder": run.encoder.state_dict(),
        "head": run.head.state_dict(),
        "optimizer": run.optimizer.state_dict(),
        "epoch": epoch,
        "step": step,
        "fingerprint": "0123",
        "history": history,
        "torch_rng": torch.get_rng_state(),
    }


def test_pickled_code_in_a_checkpoint_never_runs(tmp_path):
    marker = tmp_path / "ran"
    crafted = saved({"format": CHECKPOINT_FORMAT, "config": Payload(marker)})
    torch.load(io.BytesIO(crafted), weights_only=False)  # the payload works: the unsafe load runs it
    assert marker.exists()
    marker.rmdir()
    for name, data in (("legacy.pt", crafted), ("sealed.pt", sealed(crafted))):  # bare torch.save, and a valid digest
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ValueError, match="never unpickles") as refused:
            load_checkpoint(tmp_path / name)
        assert "weights_only=False" not in str(refused.value)  # torch's advice to do the unsafe thing is not passed on
        assert not marker.exists()


def test_every_changed_bit_of_a_checkpoint_is_refused(tmp_path):
    run = new_run(TINY, fingerprint="0123")
    path = tmp_path / "checkpoint.pt"
    save_checkpoint(run, path)
    loaded = load_checkpoint(path)
    assert all(
        torch.equal(a, b) for a, b in zip(run.encoder.state_dict().values(), loaded.encoder.state_dict().values(), strict=True)
    )
    data = path.read_bytes()
    rng = np.random.default_rng(7)
    for bit in [*rng.choice(len(data) * 8, size=12, replace=False), 8 * 3, 8 * (len(CHECKPOINT_HEADER) + 5)]:
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        path.write_bytes(bytes(flipped))
        with pytest.raises(ValueError, match="damaged: its SHA-256 digest does not match|not a relembed checkpoint"):
            load_checkpoint(path)
    path.write_bytes(data[: len(data) // 2])  # a cut-off copy
    with pytest.raises(ValueError, match="damaged"):
        load_checkpoint(path)


def test_incomplete_and_mismatched_checkpoints_are_named(tmp_path):
    run = new_run(TINY, fingerprint="0123")
    state = checkpoint_state(run, epoch=1, step=2, history=[])
    del state["optimizer"]
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(sealed(saved(state)))
    with pytest.raises(ValueError, match="not a complete relembed checkpoint: it lacks optimizer"):
        load_checkpoint(path)
    state["optimizer"] = run.optimizer.state_dict()
    path.write_bytes(sealed(saved({**state, "config": {**state["config"], "colour": "red"}})))
    with pytest.raises(ValueError, match="its config does not fit this version"):
        load_checkpoint(path)
    path.write_bytes(sealed(saved({**state, "config": {**state["config"], "grid": 48}})))  # weights of grid 35
    with pytest.raises(ValueError, match="its state does not fit the small model"):
        load_checkpoint(path)


def synthetic_dataset(path, value: float, scenes: int = 12) -> None:
    """Scenes whose effects are all ``value`` (no physics)."""
    config = RecordConfig(scenes=scenes, worlds=scenes, actions=ActionConfig(adaptive=False, release=False))
    with DatasetWriter(path, metadata=record_metadata(config, scenes_from=None, device="cpu")) as writer:
        for index in range(scenes):
            scene = sample_scene(index, seed=0, scene=SceneConfig(), actions=config.actions)
            nan = np.full(3, value)
            effect = Effect(
                nan,
                nan,
                nan,
                np.zeros(3, np.int32),
                False,
                *(np.zeros((0, 3)),) * 2,
                np.zeros(3),
                np.zeros((3, 3)),
                0,
                0.0,
                np.zeros((0, 7)),
            )
            writer.write_encoded(index, encode_scene(scene, [effect] * len(scene.actions)))


def test_a_non_finite_loss_stops_training_before_any_checkpoint(tmp_path):
    path = tmp_path / "nan.mcap"
    synthetic_dataset(path, np.nan)
    with pytest.raises(ValueError, match=r"training stopped: the loss is nan at epoch 1, step 1"):
        train([path], tmp_path / "run", TINY, progress=False)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_the_data_fingerprint_follows_the_bytes_not_the_file_name(tmp_path, reference):
    from relembed.data import data_fingerprint

    first, renamed, changed = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    first.write_bytes(reference.data)
    renamed.write_bytes(reference.data)
    changed.write_bytes(reference.data[:-9] + bytes([reference.data[-9] ^ 1]) + reference.data[-8:])
    assert data_fingerprint([first]) == data_fingerprint([renamed]) != data_fingerprint([changed])
    assert data_fingerprint([first, renamed]) != data_fingerprint([first])
    assert data_fingerprint([first], legacy=True) != data_fingerprint([renamed], legacy=True)  # the old one had the name


def test_checkpoints_of_before_the_digest_still_load(tmp_path):
    """The earlier format (a bare torch.save of the same state) loads, with weights_only like any other."""
    run = new_run(TINY, fingerprint="0123")
    state = checkpoint_state(run, epoch=3, step=9, history=[{"epoch": 1.0, "total": float("nan")}])
    torch.save(state, tmp_path / "old.pt")
    loaded = load_checkpoint(tmp_path / "old.pt")
    assert (loaded.epoch, loaded.step, loaded.config) == (3, 9, TINY) and loaded.history[0]["epoch"] == 1.0


def test_outputs_are_replaced_whole_and_leave_nothing_beside(tmp_path, capsys):
    data = tmp_path / "pairs.mcap"
    synthetic_dataset(data, 0.01)
    run = tmp_path / "run"
    common = ["--preset", "cpu-small", "--grid", "35", "--epochs", "1", "--batch-size", "4", "--no-progress"]
    assert relembed(["train", "--data", str(data), "--out", str(run), *common]) == 0
    checkpoint = run / "checkpoint.pt"
    assert checkpoint.read_bytes().startswith(CHECKPOINT_HEADER) and len((run / "log.jsonl").read_text().splitlines()) == 1
    out, report = tmp_path / "e.npz", tmp_path / "reports" / "report.json"  # a missing folder is made
    out.write_bytes(b"old")
    assert relembed(["embed", "--checkpoint", str(checkpoint), "--data", str(data), "--out", str(out)]) == 0
    assert np.load(out)["embeddings"].shape == (12, 256)
    assert relembed(["eval", "--checkpoint", str(checkpoint), "--data", str(data), "--json", str(report)]) == 0
    assert "rows" in json.loads(report.read_text())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.npz", "pairs.mcap", "reports", "run"]
    assert [p.name for p in report.parent.iterdir()] == ["report.json"]
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.pt", "config.json", "log.jsonl"]
    capsys.readouterr()
