"""The CNN baselines' batches (grids sent to the device once a training run, the same batches as stacking
them) and their steps replayed as CUDA graphs (the same training as stepping as written)."""

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

import relprecond.plugins.cnn as cnn
from relprecond.graphed import GraphedSteps, eager_step
from relprecond.inputs import SceneInputs
from relprecond.plugins import ModelContext
from relprecond.plugins.cnn import GridCollate, ResNetBaselineConfig, VGGBaselineConfig, grid_batch
from relprecond.training import ScaledOptions, TorchEstimator, TrainOptions

CHANNELS = 3


def grid_scenes(count=10, seed=0):
    rng = np.random.default_rng(seed)
    return [
        SceneInputs(i, bool(i % 2), np.arange(2), np.eye(2, dtype=np.float32),
                    grid=(rng.random((CHANNELS, 8, 8, 6)) < 0.3).astype(np.float32))
        for i in range(count)
    ]  # fmt: skip


def tiny_cnn(network, options, device="cpu", precision="bf16"):
    """``tiny_vgg``, or (``network`` "resnet10") the resnet plugins' estimator with a ResNet-10 trunk."""
    if network == "vgg":
        return tiny_vgg(options, device=device, precision=precision)
    config = ResNetBaselineConfig(depth="resnet10", head_hidden=8, precision=precision,
                                  training=ScaledOptions(paper=options, quick=options, demo=options))  # fmt: skip
    return config.estimator(ModelContext("unstack", ("remove", "block"), None, CHANNELS, 3, device=device))


def tiny_vgg(options, device="cpu", precision="bf16"):
    """The vgg plugin's estimator (seed 3) with two small convolutions, trained by ``options``."""
    config = VGGBaselineConfig(kernels=(3, 3), widths=(4, 4), padding=1, pooled=1, head=(8,), precision=precision,
                               training=ScaledOptions(paper=options, quick=options, demo=options))  # fmt: skip
    return config.estimator(ModelContext("unstack", ("remove", "block"), None, CHANNELS, 3, device=device))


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


def test_graphed_steps_step_a_batch_that_is_not_on_cuda_as_written():
    torch.manual_seed(0)
    modules = [nn.Sequential(nn.Linear(3, 1), nn.Flatten(0)) for _ in range(2)]
    modules[1].load_state_dict(modules[0].state_dict())
    optimizers = [torch.optim.Adam(m.parameters(), lr=1e-2) for m in modules]
    steps = GraphedSteps(modules[0], optimizers[0])
    for batch in range(4):
        x, y = torch.randn(5, 3, generator=torch.Generator().manual_seed(batch)), torch.tensor([0.0, 1, 1, 0, 1])
        steps(x, y)
        eager_step(modules[1], optimizers[1], x, y)
    assert steps.recorded == 0
    for mine, written in zip(modules[0].parameters(), modules[1].parameters(), strict=True):
        assert torch.equal(mine, written) and not torch.equal(mine, torch.zeros_like(mine))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("network", ["vgg", "resnet10"])
def test_a_cnn_trained_by_replayed_cuda_graphs_is_the_cnn_trained_step_by_step(monkeypatch, network, precision):
    scenes = grid_scenes(14)
    labels = np.array([s.label for s in scenes])
    # 10 training scenes in batches of 4: two shapes (4 and 2), each recorded after its warm-up; a decaying rate,
    # which a replay must read from the schedule.
    options = TrainOptions(learning_rates=(1e-2,), batch_sizes=(4,), epochs=6, patience=6, lr_decay=0.8, folds=2)
    recorded = []
    record = GraphedSteps._record
    monkeypatch.setattr(GraphedSteps, "_record", lambda self, b, t: recorded.append(tuple(b.shape)) or record(self, b, t))
    trained = {}
    for graphs in (True, False):
        estimator = tiny_cnn(network, options, device="cuda:0", precision=precision)
        assert estimator.graphs  # the plugins' estimators replay their steps
        estimator.graphs = graphs
        module, _, curves = estimator._train(1e-2, 4, scenes[:10], labels[:10], 6, scenes[10:], labels[10:])
        trained[graphs] = curves, torch.cat([p.detach().flatten() for p in module.parameters()]).cpu()
    assert sorted(recorded) == [(2, CHANNELS, 8, 8, 6), (4, CHANNELS, 8, 8, 6)]
    # The same kernels either way; only the order of cuDNN's atomic sums may differ, more visibly in bf16.
    atol = 1e-5 if precision == "fp32" else 1e-3
    np.testing.assert_allclose(trained[True][0][0], trained[False][0][0], atol=atol, rtol=0)
    torch.testing.assert_close(trained[True][1], trained[False][1], atol=atol, rtol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("network", ["vgg", "resnet10"])
def test_a_cnn_fitted_on_cuda_and_restored_there_predicts_as_it_did(network):
    scenes = grid_scenes(10)
    labels = np.array([s.label for s in scenes])
    options = TrainOptions(learning_rates=(1e-3,), batch_sizes=(4,), epochs=4, patience=4, lr_decay=1.0, folds=2)
    fitted = tiny_cnn(network, options, device="cuda:0")
    fitted.adopt({"learning_rate": 1e-3, "batch_size": 4, "epochs": 4})
    fitted.fit(scenes[:8], labels[:8], [], np.zeros(0, bool))
    assert all(p.grad is None for p in fitted.module.parameters())  # nothing kept of the last replay's memory
    restored = tiny_cnn(network, options, device="cuda:0")
    restored.restore(*fitted.state())
    np.testing.assert_allclose(restored.predict(scenes[8:]), fitted.predict(scenes[8:]), atol=1e-6, rtol=0)


def test_a_cnn_precision_other_than_bf16_or_fp32_is_refused():
    for config in (VGGBaselineConfig, lambda **kw: ResNetBaselineConfig(depth="resnet18", **kw)):
        with pytest.raises(ValueError, match="precision must be one of bf16, fp32, got 'fp16'"):
            config(precision="fp16")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_on_cuda_a_cnn_convolves_channels_last_in_bf16_and_its_logits_are_the_fp32_ones_within_bf16():
    options = TrainOptions(learning_rates=(1e-3,), batch_sizes=(4,), epochs=1, patience=1, lr_decay=1.0, folds=2)
    scenes = grid_scenes(6)
    modules = {p: tiny_vgg(options, device="cuda:0", precision=p).build().cuda() for p in ("bf16", "fp32")}
    modules["fp32"].load_state_dict(modules["bf16"].state_dict())
    seen = []
    modules["bf16"].body[0].register_forward_hook(lambda m, inputs, out: seen.append(out))
    grids = grid_batch(scenes, "cuda:0")
    with torch.no_grad():
        logits = {p: m(grids).float() for p, m in modules.items()}
    assert modules["bf16"].body[0].weight.is_contiguous(memory_format=torch.channels_last_3d)
    assert seen[0].dtype == torch.bfloat16 and seen[0].is_contiguous(memory_format=torch.channels_last_3d)
    torch.testing.assert_close(logits["bf16"], logits["fp32"], atol=2e-2, rtol=2e-2)
