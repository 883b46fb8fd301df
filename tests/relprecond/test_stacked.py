"""The stacked trainer of the relational models against the ragged networks and the per-seed loop."""

import dataclasses

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from relprecond.inputs import SceneInputs
from relprecond.plugins import ModelContext
from relprecond.plugins.dense import DenseStack, StackedGraphNetwork, StackedRelationNetwork, dense_graphs
from relprecond.plugins.relational import (
    GraphCollate,
    GraphModelConfig,
    GraphNetwork,
    GraphNetworkConfig,
    RelationNetwork,
    RelationNetworkConfig,
)
from relprecond.stacked import MaskedAdam, StackedAdam, StackedRun, train_stacked
from relprecond.training import ScaledOptions, TorchEstimator, TrainOptions, selection_folds

EMBEDDING = 6


def random_scene(rng, index, objects, *, isolated=False):
    """A scene of ``objects`` objects with relations and centroids; distances asymmetric (so that some
    sparse edges lack their reverse), ``isolated``: no pair is near."""
    distances = rng.uniform(0.0, 0.2, size=(objects, objects))
    if isolated:
        distances[:] = 0.5
    labels = np.eye(2, dtype=np.float32)[rng.integers(0, 2, objects)]
    return SceneInputs(
        index,
        bool(rng.integers(0, 2)),
        np.arange(objects),
        labels,
        relations=rng.normal(size=(objects, objects, EMBEDDING)).astype(np.float32),
        centroids=rng.normal(size=(objects, 3)),
        distances=distances,
    )


def random_scenes(seed, count=12):
    rng = np.random.default_rng(seed)
    scenes = [random_scene(rng, i, int(rng.integers(1, 6))) for i in range(count - 1)]
    return [*scenes, random_scene(rng, count - 1, 3, isolated=True)]


def built(network, readout, seed, edge_size):
    torch.manual_seed(seed)
    if network == "rn":
        return RelationNetwork(edge_size, 2, RelationNetworkConfig(pair_hidden=12, pair_out=5, head_hidden=4, readout=readout))
    return GraphNetwork(
        edge_size, 2 + (3 if edge_size == 10 else 0), GraphNetworkConfig(hidden=10, head_hidden=6, readout=readout)
    )


def every_scene_logits(stack, models, scenes):
    """(models, scenes) the stack's logits with every model's batch all the scenes."""
    index = np.tile(np.arange(scenes), (models, 1))
    return stack.logits(torch.as_tensor(index), widths=stack.widths(index, None))


def assert_slots_are_their_networks(stack, modules, collates, scenes):
    """Slot m of the dense stack gives module m's logits on ``scenes`` (its own collate) to 1e-5."""
    with torch.no_grad():
        dense = every_scene_logits(stack, len(modules), len(scenes))
        for m, (module, collate) in enumerate(zip(modules, collates, strict=True)):
            torch.testing.assert_close(dense[m], module(collate(scenes, "cpu")), atol=1e-5, rtol=0)


@pytest.mark.parametrize(
    ("network", "edges", "sparse", "readout"),
    [
        ("gnn", "relations", True, "mean"),
        ("gnn", "relations", True, "sum"),
        ("gnn", "relations", False, "mean"),
        ("gnn", "nodes", True, "mean"),
        ("rn", "relations", True, "mean"),
        ("rn", "relations", False, "sum"),
    ],
)
def test_the_dense_stack_computes_every_slot_as_its_ragged_network(network, edges, sparse, readout):
    scenes = random_scenes(0)
    graphs = GraphCollate(edges=edges, nodes="centroids" if edges == "nodes" else "labels", sparse=sparse)
    assert any((graphs.graph(s).reverse < 0).any() for s in scenes) == sparse  # some edges lack their reverse
    assert len(graphs.graph(scenes[-1]).senders) == 0 or not sparse  # and one scene has no edge
    edge_size = 10 if edges == "nodes" else EMBEDDING
    modules = [built(network, readout, seed, edge_size) for seed in range(3)]
    collates = [graphs.fitted(scenes[m : m + 6]) for m in range(3)]  # each its own training rows and scale
    stacked = StackedRelationNetwork if network == "rn" else StackedGraphNetwork
    stack = graphs.stacked(stacked, modules, collates, scenes, "cpu")
    assert_slots_are_their_networks(stack, modules, collates, scenes)
    for m, module in enumerate(modules):  # and slot m is module m's state_dict, both ways
        state = stack.parameters.state_dict(m)
        assert all(torch.equal(state[k], v) for k, v in module.state_dict().items())


def test_the_host_sizes_a_packed_batch_as_its_masks_on_the_device_do():
    scenes = random_scenes(2)
    graphs = GraphCollate(edges="relations", sparse=True)
    modules = [built("gnn", "mean", seed, EMBEDDING) for seed in range(3)]
    stack = graphs.stacked(StackedGraphNetwork, modules, [graphs.fitted(scenes)] * 3, scenes, "cpu")
    rng = np.random.default_rng(0)
    index, mask = rng.integers(0, len(scenes), (3, 5)), rng.random((3, 5)) < 0.7
    dense = stack.graphs
    real = torch.as_tensor(mask)[..., None]
    nodes = (dense.node_mask[torch.as_tensor(index)] & real).reshape(3, -1).sum(dim=1).max()
    edges = (dense.edge_mask[torch.as_tensor(index)] & real).reshape(3, -1).sum(dim=1).max()
    assert stack.widths(index, mask) == (int(nodes) + 1, int(edges) + 1)
    assert stack.widths(index, None)[0] == int(dense.node_mask[torch.as_tensor(index)].reshape(3, -1).sum(dim=1).max()) + 1
    # The widest widths of 5 scenes hold the 5 largest scenes, and so any batch of 5.
    widest = stack.widest(5)
    largest = np.argsort(-stack.edge_counts, kind="stable")[:5], np.argsort(-stack.node_counts, kind="stable")[:5]
    assert widest == (stack.widths(largest[1][None], None)[0], stack.widths(largest[0][None], None)[1])
    # Batches of distinct scenes, as an epoch deals them.
    batches = [np.stack([rng.permutation(len(scenes))[:5] for _ in range(3)]) for _ in range(20)]
    assert all(np.less_equal(stack.widths(batch, None), widest).all() for batch in batches)


class ScalarReads(TorchDispatchMode):
    """Counts the reads of a tensor's value by the host (``int(t)``, ``t.item()``): each waits for a GPU."""

    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += func is torch.ops.aten._local_scalar_dense.default
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("static", [False, True])
@pytest.mark.parametrize("network", [StackedGraphNetwork, StackedRelationNetwork])
def test_training_a_stack_reads_no_value_back_from_the_device_within_an_epoch(network, static):
    scenes = random_scenes(2)
    graphs = GraphCollate(edges="relations", sparse=True)
    modules = [built("rn" if network is StackedRelationNetwork else "gnn", "mean", seed, EMBEDDING) for seed in range(3)]
    stack = graphs.stacked(network, modules, [graphs.fitted(scenes)] * 3, scenes, "cpu")
    run = StackedRun(rows=[np.arange(8)] * 3, validation=[np.arange(8, 12)] * 3, seeds=[0, 1, 2],
                     rates=[1e-3, 1e-3, 3e-4], batch_sizes=[3, 3, 2], epochs=[4, 4, 3])  # fmt: skip
    reads = ScalarReads()
    with reads:
        curves = train_stacked(stack, np.arange(len(scenes)) % 2 == 0, run, TrainOptions(epochs=4), "cpu", static=static)
    assert [len(losses) for losses, _ in curves] == [4, 4, 3] and reads.count == 0


def test_a_static_step_refuses_a_batch_wider_than_its_widths():
    scenes = random_scenes(2)
    graphs = GraphCollate(edges="relations", sparse=False)
    modules = [built("gnn", "mean", seed, EMBEDDING) for seed in range(2)]
    stack = graphs.stacked(StackedGraphNetwork, modules, [graphs.fitted(scenes)] * 2, scenes, "cpu")
    largest = int(np.argmax(stack.edge_counts))
    run = StackedRun(rows=[np.array([largest] * 4)] * 2, validation=None, seeds=[0, 1], rates=[1e-3, 1e-3],
                     batch_sizes=[4, 4], epochs=[1, 1])  # fmt: skip
    with pytest.raises(ValueError, match="are its scenes distinct"):
        train_stacked(stack, np.arange(len(scenes)) % 2 == 0, run, TrainOptions(epochs=1), "cpu", static=True)


@pytest.mark.parametrize("network", ["gnn", "rn"])
def test_the_dense_stack_takes_objects_without_node_features(network):
    """Sweeping's objects carry no task label: node rows of width 0, which the stack sizes in full."""
    scenes = [dataclasses.replace(s, node_labels=np.zeros((len(s.visible), 0), np.float32)) for s in random_scenes(1)]
    graphs = GraphCollate(edges="relations", sparse=True)
    torch.manual_seed(0)
    if network == "rn":
        modules = [
            RelationNetwork(EMBEDDING, 0, RelationNetworkConfig(pair_hidden=12, pair_out=5, head_hidden=4)) for _ in range(2)
        ]
    else:
        modules = [GraphNetwork(EMBEDDING, 0, GraphNetworkConfig(hidden=10, head_hidden=6)) for _ in range(2)]
    collates = [graphs.fitted(scenes)] * 2
    stacked = StackedRelationNetwork if network == "rn" else StackedGraphNetwork
    assert_slots_are_their_networks(graphs.stacked(stacked, modules, collates, scenes, "cpu"), modules, collates, scenes)


def test_padding_and_far_away_isolated_objects_change_nothing_under_the_mean_readout():
    rng = np.random.default_rng(4)
    scenes = [random_scene(rng, i, 3) for i in range(4)]
    far = scenes[1]
    grown = np.full((4, 4), 0.5)
    grown[:3, :3] = far.distances
    relations = rng.normal(size=(4, 4, EMBEDDING)).astype(np.float32)
    relations[:3, :3] = far.relations
    crowded = SceneInputs(1, far.label, np.arange(4), np.vstack([far.node_labels, [[0, 1]]]).astype(np.float32),
                          relations=relations, distances=grown)  # fmt: skip
    graphs = GraphCollate(edges="relations", sparse=True)
    modules = [built("gnn", "mean", seed, EMBEDDING) for seed in range(2)]
    collates = [graphs.fitted(scenes)] * 2
    network = StackedGraphNetwork(modules, "cpu")
    scales = [c.scale for c in collates]

    def logits(scene_list, **padding):
        stack = DenseStack(
            network, dense_graphs([graphs.graph(s) for s in scene_list], "cpu", **padding), scales, node_edges=False
        )
        with torch.no_grad():
            return every_scene_logits(stack, 2, len(scene_list))

    plain = logits(scenes)
    torch.testing.assert_close(logits([scenes[0], crowded, *scenes[2:]]), plain, atol=1e-6, rtol=0)
    torch.testing.assert_close(logits(scenes, nodes=9, edges=40), plain, atol=1e-6, rtol=0)


@pytest.mark.parametrize("kind", [StackedAdam, MaskedAdam])
def test_stacked_adam_is_torchs_adam_and_leaves_a_model_that_sits_out_a_step_alone(kind):
    torch.manual_seed(0)
    start = torch.randn(2, 7)
    grads = [torch.randn(2, 7) for _ in range(4)]
    rates = np.array([1e-2, 3e-3])
    flat = start.clone().requires_grad_(True)
    optimizer = kind(flat)
    sits_out = [True, False, True, True]  # model 1 has no batch at the second step
    for grad, both in zip(grads, sits_out, strict=True):
        before = flat.detach()[1].clone()
        if kind is StackedAdam:
            flat.grad = grad.clone()
            optimizer.step(rates, np.array([True, both]))
        else:  # its gradient, rates and rows given as device tensors
            optimizer.step(grad.clone(), torch.as_tensor(rates, dtype=torch.float32), torch.tensor([True, both]))
        if not both:
            assert torch.equal(flat.detach()[1], before)
    for row, steps in ((0, [0, 1, 2, 3]), (1, [0, 2, 3])):
        reference = start[row].clone().requires_grad_(True)
        adam = torch.optim.Adam([reference], lr=float(rates[row]))
        for s in steps:
            reference.grad = grads[s][row].clone()
            adam.step()
        # MaskedAdam takes its rates and bias corrections in float32, torch's Adam in float64.
        torch.testing.assert_close(flat.detach()[row], reference.detach(), atol=1e-7 if kind is StackedAdam else 1e-6, rtol=0)
    assert optimizer.steps.tolist() == [4, 3]


@pytest.mark.parametrize(("select_by", "static"), [("weighted_f1", False), ("loss", False), ("weighted_f1", True)])
def test_a_stack_trains_each_model_as_the_per_seed_loop_does(select_by, static):
    """Packed tight (the CPU's way) or static (every step (M, largest batch) scenes at the widest widths,
    by MaskedAdam: CUDA's, here run without a graph)."""
    scenes = random_scenes(1, count=40)
    labels = np.array([s.label for s in scenes])
    options = TrainOptions(epochs=10, patience=2, learning_rates=(1e-2,), batch_sizes=(4,), select_by=select_by)
    config = GraphModelConfig(
        network="gnn", edges="relations", sparse=True, graph_network=GraphNetworkConfig(hidden=10, head_hidden=6),
        training=ScaledOptions(paper=options, quick=options, demo=options),
    )  # fmt: skip
    seeds, rates, sizes = (3, 4, 5), (1e-2, 3e-2, 3e-3), (4, 5, 4)
    everything = np.arange(len(scenes))
    rows = [everything[:20], everything[2:17], everything[5:26:2]]  # 5, 3 and 3 batches an epoch
    held = [np.setdiff1d(everything, r) for r in rows]
    estimators = [config.estimator(ModelContext("unstack", ("remove", "block"), EMBEDDING, None, seed)) for seed in seeds]
    reference = [
        e._train(rate, size, [scenes[i] for i in r], labels[r], options.epochs, [scenes[i] for i in h], labels[h])
        for e, rate, size, r, h in zip(estimators, rates, sizes, rows, held, strict=True)
    ]
    modules = [e._built() for e in estimators]
    collates = [estimators[0].prepare([scenes[i] for i in r]) for r in rows]
    stack = estimators[0].stack(modules, collates, scenes, "cpu")
    run = StackedRun(rows=rows, validation=held, seeds=seeds, rates=rates, batch_sizes=sizes, epochs=[options.epochs] * 3)
    curves = train_stacked(stack, labels, run, options, "cpu", static=static)
    for m, (module, _, (losses, scores)) in enumerate(reference):
        assert len(curves[m][0]) == len(losses) == len(curves[m][1])
        np.testing.assert_allclose(curves[m][0], losses, atol=1e-4, rtol=0)
        np.testing.assert_allclose(curves[m][1], scores, atol=1e-9, rtol=0)
        for name, value in module.state_dict().items():
            torch.testing.assert_close(stack.parameters.state_dict(m)[name], value, atol=1e-4, rtol=0)
    lengths = [len(losses) for _, _, (losses, _) in reference]
    assert max(lengths) < options.epochs and len(set(lengths)) > 1  # patience stopped each at its own epoch


@pytest.mark.parametrize("select_by", ["weighted_f1", "loss"])
def test_stacked_selection_chooses_as_the_per_seed_loop(select_by):
    scenes = random_scenes(3, count=30)
    labels = np.array([s.label for s in scenes])
    options = TrainOptions(epochs=10, patience=3, learning_rates=(1e-2, 3e-3), batch_sizes=(4, 6), folds=3, select_by=select_by)
    config = GraphModelConfig(
        network="rn", edges="relations", sparse=True,
        relation_network=RelationNetworkConfig(pair_hidden=12, pair_out=5, head_hidden=4),
        training=ScaledOptions(paper=options, quick=options, demo=options),
    )  # fmt: skip
    stacked = config.estimator(ModelContext("unstack", ("remove", "block"), EMBEDDING, None, 7))
    folds = selection_folds(labels, options.folds, 7)
    choice = stacked.select(scenes, labels, folds)
    expected = TorchEstimator.select(stacked, scenes, labels, folds)  # the per-seed loop on the same estimator
    for trial, reference in zip(choice["trials"], expected["trials"], strict=True):
        assert trial.keys() == reference.keys()
        assert trial["epochs"] == reference["epochs"] and trial["cv_weighted_f1"] == pytest.approx(reference["cv_weighted_f1"])
        assert trial["cv_loss"] == pytest.approx(reference["cv_loss"], abs=1e-5)
    assert {k: v for k, v in choice.items() if k != "trials"} == pytest.approx(
        {k: v for k, v in expected.items() if k != "trials"}, abs=1e-5
    )


def test_fit_together_fits_each_seed_as_its_own_fit():
    scenes = random_scenes(2, count=14)
    labels = np.array([s.label for s in scenes])
    options = TrainOptions(epochs=3, patience=2, learning_rates=(1e-2,), batch_sizes=(4,), folds=2)
    config = GraphModelConfig(
        network="rn", edges="relations", relation_network=RelationNetworkConfig(pair_hidden=12, pair_out=5, head_hidden=4),
        training=ScaledOptions(paper=options, quick=options, demo=options),
    )  # fmt: skip
    make = [config.estimator(ModelContext("unstack", ("remove", "block"), EMBEDDING, None, seed)) for seed in (0, 1)]
    choice = make[0].select(scenes, labels, [(np.arange(7), np.arange(7, 14)), (np.arange(7, 14), np.arange(7))])
    for e in make:
        e.adopt(choice)
    make[0].fit_together(make, scenes, labels)
    for e in make:
        module, _, _ = e._train(choice["learning_rate"], choice["batch_size"], scenes, labels, choice["epochs"])
        expected = torch.sigmoid(e._logits(module, e.prepare(scenes), scenes, chunk=1)).numpy()
        np.testing.assert_allclose(e.predict(scenes), expected, atol=1e-5, rtol=0)
    assert not np.allclose(make[0].predict(scenes), make[1].predict(scenes))  # each seed its own model


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("network", ["gnn", "rn"])
def test_the_cuda_graph_of_a_step_trains_as_the_same_step_run_on_the_cpu(network):
    scenes = random_scenes(1, count=40)
    labels = np.array([s.label for s in scenes])
    options = TrainOptions(epochs=8, patience=3)
    everything = np.arange(len(scenes))
    rows = [everything[:20], everything[2:17], everything[5:26:2]]
    run = StackedRun(rows=rows, validation=[np.setdiff1d(everything, r) for r in rows], seeds=[3, 4, 5],
                     rates=[1e-2, 3e-2, 3e-3], batch_sizes=[4, 5, 4], epochs=[8, 8, 6])  # fmt: skip
    graphs = GraphCollate(edges="relations", sparse=True)
    stacked = StackedRelationNetwork if network == "rn" else StackedGraphNetwork

    def trained(device):
        modules = [built(network, "mean", seed, EMBEDDING) for seed in run.seeds]
        stack = graphs.stacked(stacked, modules, [graphs.fitted([scenes[i] for i in r]) for r in rows], scenes, device)
        curves = train_stacked(stack, labels, run, options, device, static=True)
        return curves, stack.parameters.flat.detach().cpu()

    (cpu_curves, cpu_weights), (cuda_curves, cuda_weights) = trained("cpu"), trained("cuda:0")
    for (cpu_losses, _), (cuda_losses, _) in zip(cpu_curves, cuda_curves, strict=True):
        np.testing.assert_allclose(cuda_losses, cpu_losses, atol=1e-4, rtol=0)
    torch.testing.assert_close(cuda_weights, cpu_weights, atol=1e-4, rtol=0)
