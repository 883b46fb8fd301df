"""Data-parallel training under torchrun (gloo, 2 CPU processes) takes the steps one process takes."""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from relembed.checkpoint import load_checkpoint, new_run
from relembed.config import PRESETS
from relembed.ddp import DataParallel
from relembed.train import train
from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig
from relsim.distributed import Launch
from relsim.record import record


def _flat(run):
    return torch.cat([p.detach().flatten() for p in [*run.encoder.parameters(), *run.head.parameters()]])


def test_rank_slices_cover_the_global_batch_in_order():
    rows = np.arange(10, 21)
    slices = [DataParallel(Launch(rank, 3, rank, 3), torch.nn.Identity()).rows(rows) for rank in range(3)]
    assert np.array_equal(np.concatenate(slices), rows)
    assert [len(s) for s in slices] == DataParallel(Launch(0, 3, 0, 3), torch.nn.Identity()).sizes(len(rows)) == [4, 4, 3]


@pytest.mark.slow
def test_two_ranks_train_the_parameters_of_one_process(tmp_path):
    data = tmp_path / "pairs.mcap"
    config = RecordConfig(
        scenes=20,
        seed=3,
        worlds=20,
        scene=SceneConfig(placement="near"),
        actions=ActionConfig(adaptive=False),
        physics=PhysicsConfig(move_time=0.2, hold_time=0.1),
    )
    record(data, config, workers=1)
    options = {"batch_size": 6, "epochs": 2, "seed": 1}
    one = train([data], tmp_path / "one", dataclasses.replace(PRESETS["cpu-small"], **options), progress=False)

    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2", "-m", "relembed", "train"]
    command += ["--data", str(data), "--out", str(tmp_path / "two"), "--preset", "cpu-small", "--no-progress"]
    command += ["--batch-size", "6", "--epochs", "2", "--seed", "1"]
    done = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("trained 2 epochs") == 1 and "on 2 ranks" in done.stdout  # rank 0 reports, once
    two = load_checkpoint(tmp_path / "two" / "checkpoint.pt")

    assert two.step == one.step == 2 * 3  # 18 training scenes in batches of 6, for 2 epochs
    for a, b in zip(one.history, two.history, strict=True):
        assert b["total"] == pytest.approx(a["total"], rel=1e-4)
    start = _flat(new_run(one.config, fingerprint=""))
    moved = (_flat(one) - start).abs().mean()
    difference = (_flat(one) - _flat(two)).abs()
    # Equal within float rounding. Adam's step is about lr per parameter whatever the gradient's size, so
    # where a gradient is near zero (a weight of the 5^3 convolution that few voxels reach) a difference
    # in its last bits flips the step's sign: a few parameters in a thousand move up to 2 lr apart (0.1 %
    # on torch 2.13's CPU kernels). A rank's own slice alone (batches of 3) moves 80 % of them by more
    # than 0.2 lr, and the mean difference is then 1.1 times the mean movement.
    assert float((difference > 0.2 * one.config.lr).float().mean()) < 0.01
    assert float(difference.mean()) < 0.01 * float(moved)
