"""The CNN baselines' batches: grids sent to the device once a training run, the same batches as stacking them."""

import dataclasses

import numpy as np
import pytest
import torch

import relprecond.plugins.cnn as cnn
from relprecond.inputs import SceneInputs
from relprecond.plugins import ModelContext
from relprecond.plugins.cnn import GridCollate, VGGBaselineConfig, grid_batch
from relprecond.training import ScaledOptions, TorchEstimator, TrainOptions

CHANNELS = 3


def grid_scenes(count=10, seed=0):
    rng = np.random.default_rng(seed)
    return [
        SceneInputs(i, bool(i % 2), np.arange(2), np.eye(2, dtype=np.float32),
                    grid=(rng.random((CHANNELS, 8, 8, 6)) < 0.3).astype(np.float32))
        for i in range(count)
    ]  # fmt: skip


def tiny_vgg(options):
    """The vgg plugin's estimator (seed 3) with two small convolutions, trained by ``options``."""
    config = VGGBaselineConfig(kernels=(3, 3), widths=(4, 4), padding=1, pooled=1, head=(8,),
                               training=ScaledOptions(paper=options, quick=options, demo=options))  # fmt: skip
    return config.estimator(ModelContext("unstack", ("remove", "block"), None, CHANNELS, 3))


def test_grid_collate_sends_each_grid_once_and_batches_as_stacking_does(monkeypatch):
    scenes = grid_scenes()
    sent = []
    as_tensor = torch.as_tensor
    monkeypatch.setattr(cnn.torch, "as_tensor", lambda value, **kw: sent.append(value.shape) or as_tensor(value, **kw))
    collate = GridCollate()
    for batch in (scenes[:4], scenes[2:7], scenes[:4], scenes[::-1]):
        assert torch.equal(collate(batch, "cpu"), as_tensor(np.stack([s.grid for s in batch])))
    assert len(sent) == len(scenes) and all(shape == (CHANNELS, 8, 8, 6) for shape in sent)
    collate.release()  # the run's training ended: nothing kept, batches made as grid_batch makes them
    sent.clear()
    released = collate(scenes[:3], "cpu")
    assert sent == [(3, CHANNELS, 8, 8, 6)] and torch.equal(released, grid_batch(scenes[:3], "cpu"))
    with pytest.raises(ValueError, match="scene grid input"):
        GridCollate()([dataclasses.replace(scenes[0], grid=None)], "cpu")


def test_a_cnn_trained_on_kept_grids_is_the_cnn_trained_on_stacked_ones():
    scenes = grid_scenes(12)
    labels = np.array([s.label for s in scenes])
    options = TrainOptions(learning_rates=(1e-3,), batch_sizes=(4,), epochs=3, patience=2, lr_decay=1.0, folds=2)
    kept = tiny_vgg(options)
    stacked = TorchEstimator(kept.build, grid_batch, options, seed=3)
    for estimator in (kept, stacked):
        estimator.fit(scenes[:8], labels[:8], scenes[8:10], labels[8:10])
    assert kept.choice["trials"] == stacked.choice["trials"]
    np.testing.assert_array_equal(kept.predict(scenes[10:]), stacked.predict(scenes[10:]))


def test_the_kept_grids_are_let_go_when_training_ends_and_a_saved_model_keeps_none(monkeypatch):
    scenes = grid_scenes(8)
    labels = np.array([s.label for s in scenes])
    options = TrainOptions(learning_rates=(1e-3,), batch_sizes=(4,), epochs=1, patience=1, lr_decay=1.0, folds=2)
    fitted = tiny_vgg(options)
    fitted.adopt({"learning_rate": 1e-3, "batch_size": 4, "epochs": 1})
    fitted.fit(scenes[:6], labels[:6], [], np.zeros(0, bool))
    restored = tiny_vgg(options)
    restored.restore(*fitted.state())
    sent = []
    as_tensor = torch.as_tensor
    monkeypatch.setattr(cnn.torch, "as_tensor", lambda value, **kw: sent.append(1) or as_tensor(value, **kw))
    for estimator in (fitted, restored):
        sent.clear()
        first, again = estimator.predict(scenes[6:]), estimator.predict(scenes[6:])
        assert len(sent) == 4 and np.array_equal(first, again)  # each prediction sends its grid: none kept
