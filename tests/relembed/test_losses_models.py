"""Losses against brute force, known geometries and gradients; model shapes and parameter counts."""

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from relembed.config import TrainConfig
from relembed.data import _scene_row
from relembed.losses import (
    LOSS_PRESETS,
    EffectTargets,
    LossConfig,
    batch_all_triplet_loss,
    relation_losses,
    similarity_masks,
    support_masks,
)
from relembed.models import EFFECT_SIZE, EffectHead, build_encoder, count_parameters, embed
from relsim import ActionConfig
from relsim.physics import RELEASE_OUTCOMES, Effect
from relsim.scenes import scene_from_spec
from relsim.schema import encode_scene


def random_effects(rng, batch=9, actions=4):
    """Effects clustered so that similar and different pairs both occur."""
    centres = rng.normal(size=(3, actions, 3)) * 0.3
    labels = rng.integers(0, 3, batch)
    values = centres[labels] + rng.normal(size=(batch, actions, 3)) * 0.03
    kinds = np.tile(np.array([0] * (actions // 2) + [1] * (actions - actions // 2)), (batch, 1))
    magnitudes = np.where(kinds == 0, rng.choice([0.05, 0.07, 0.15], size=(batch, 1)), rng.uniform(0.1, 0.4, (batch, actions)))
    return torch.tensor(values), torch.tensor(kinds), torch.tensor(magnitudes)


def brute_force_masks(values, kinds, magnitudes, similar, different, tolerance):
    batch, actions = kinds.shape
    same, other = np.zeros((batch, batch), bool), np.zeros((batch, batch), bool)
    for m, n in itertools.product(range(batch), repeat=2):
        if m == n:
            continue
        compared = []
        for i in range(actions):
            if kinds[m, i] != kinds[n, i]:
                continue
            if kinds[m, i] == 0 and abs(magnitudes[m, i] - magnitudes[n, i]) >= tolerance:
                continue
            compared.append(float(np.linalg.norm(values[m, i] - values[n, i])))
        if compared:
            same[m, n] = all(d < similar for d in compared)
            other[m, n] = any(d > different for d in compared)
    return same, other


@pytest.mark.parametrize("seed", range(5))
def test_triplet_masks_and_loss_match_a_brute_force_loop(seed):
    rng = np.random.default_rng(seed)
    values, kinds, magnitudes = random_effects(rng)
    same, other = similarity_masks(values, kinds, magnitudes, similar=0.2, different=0.21, tolerance=0.04)
    want_same, want_other = brute_force_masks(values.numpy(), kinds.numpy(), magnitudes.numpy(), 0.2, 0.21, 0.04)
    assert np.array_equal(same.numpy(), want_same) and np.array_equal(other.numpy(), want_other)
    assert same.any() and other.any()
    # Against another set of scenes (the chunked evaluation), with the self pairs given explicitly.
    rows = torch.arange(2, 6)
    part_same, part_other = similarity_masks(
        values[rows],
        kinds[rows],
        magnitudes[rows],
        similar=0.2,
        different=0.21,
        tolerance=0.04,
        others=(values, kinds, magnitudes),
        self_pairs=rows[:, None] == torch.arange(len(values))[None, :],
    )
    assert np.array_equal(part_same.numpy(), want_same[2:6]) and np.array_equal(part_other.numpy(), want_other[2:6])

    embeddings = torch.tensor(rng.normal(size=(len(kinds), 5)))
    for average in ("positive", "all"):
        loss, info = batch_all_triplet_loss(embeddings, same, other, margin=2.0, average=average)
        terms = []
        for a, p, n in itertools.product(range(len(kinds)), repeat=3):
            if want_same[a, p] and want_other[a, n]:
                d_ap = float(((embeddings[a] - embeddings[p]) ** 2).sum())
                d_an = float(((embeddings[a] - embeddings[n]) ** 2).sum())
                terms.append(max(d_ap - d_an + 2.0, 0.0))
        positive = [t for t in terms if t > 0]
        expected = sum(terms) / (len(positive) if average == "positive" else len(terms))
        assert float(loss) == pytest.approx(expected, rel=1e-6)  # the loss works in float32
        assert info["triplets"] == len(terms) and info["active_fraction"] == pytest.approx(len(positive) / len(terms))


@pytest.mark.parametrize("seed", range(3))
def test_masks_match_brute_force_when_actions_differ_from_scene_to_scene(seed):
    # Kinds and magnitudes that change between actions and scenes, some runs of equal columns: the groups
    # whose comparable pairs are shared must end wherever any scene's column changes.
    rng = np.random.default_rng(seed)
    values, _, _ = random_effects(rng, batch=10, actions=7)
    kinds = torch.tensor(rng.integers(0, 2, (10, 7)))
    kinds[:, 2:4] = kinds[:, 2:3]  # actions 2 and 3 alike in every scene
    magnitudes = torch.tensor(rng.choice([0.05, 0.07, 0.15], size=(10, 7)))
    magnitudes[:, 3] = magnitudes[:, 2]
    kinds[4, 5], kinds[4, 6] = 0, 0  # one scene alone differs between actions 5 and 6
    magnitudes[:, 6] = magnitudes[:, 5]
    kinds[:, 5] = kinds[:, 6]
    kinds[4, 6] = 1
    want_same, want_other = brute_force_masks(values.numpy(), kinds.numpy(), magnitudes.numpy(), 0.2, 0.21, 0.04)
    for chunk_elements in (1, 3 * 10 * 10, 1 << 22):  # one action, three, all seven at a time
        same, other = similarity_masks(
            values, kinds, magnitudes, similar=0.2, different=0.21, tolerance=0.04, chunk_elements=chunk_elements
        )
        assert np.array_equal(same.numpy(), want_same) and np.array_equal(other.numpy(), want_other)
    assert other.any()


def test_a_known_embedding_geometry_gives_a_known_loss():
    similar = torch.tensor([[False, True, False], [True, False, False], [False, False, False]])
    different = torch.tensor([[False, False, True], [False, False, False], [False, False, False]])
    for negative, expected in ((3.0, 0.0), (1.5, 0.75)):  # d(a,p) = 1; d(a,n) = 9 or 2.25; margin 2
        embeddings = torch.tensor([[0.0], [1.0], [negative]])
        loss, info = batch_all_triplet_loss(embeddings, similar, different, margin=2.0, average="all")
        assert float(loss) == pytest.approx(expected) and info["triplets"] == 1
    loss, info = batch_all_triplet_loss(torch.zeros(3, 1), torch.zeros(3, 3, dtype=bool), different, margin=2.0)
    assert float(loss) == 0.0 and info["triplets"] == 0


def synthetic_targets(rng, batch, actions=4):
    values, kinds, magnitudes = random_effects(rng, batch, actions)
    rotation = values * 0.02
    return EffectTargets(
        position_ratio=values.float(),
        rotation=rotation.float(),
        voxel_displacement=(values * 10).float(),
        contact_mean=torch.tensor(rng.normal(size=(batch, actions, 3)) * 0.05).float(),
        contact=torch.tensor(rng.random((batch, actions)) < 0.5),
        kinds=kinds,
        magnitudes=magnitudes.float(),
    )


def test_gradients_flow_through_every_loss_term():
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    encoder, head = build_encoder("small", grid=40), EffectHead()
    grids = (torch.rand(9, 3, 40, 40, 40) < 0.1).float()
    targets = synthetic_targets(rng, 9)
    actions = torch.tensor(rng.normal(size=(9, 4, 5))).float()
    names = ("position_triplet", "orientation_triplet", "position_prediction", "orientation_prediction", "contact_prediction")
    for name in names:
        config = LossConfig(**{n: (1.0 if n == name else 0.0) for n in names})
        encoder.zero_grad()
        head.zero_grad()
        embeddings = encoder(grids)
        loss, stats = relation_losses(embeddings, head(embeddings, actions), targets, config)
        loss.backward()
        grad = sum(float(p.grad.abs().sum()) for p in encoder.parameters() if p.grad is not None)
        assert stats[name] > 0 and grad > 0, name


def test_loss_presets_are_the_paper_and_its_ablations():
    assert LOSS_PRESETS["paper"] == LossConfig()
    assert (LOSS_PRESETS["contrastive-only"].position_triplet, LOSS_PRESETS["contrastive-only"].position_prediction) == (1.0, 0)
    assert LOSS_PRESETS["predictive-only"].position_triplet == 0 and LOSS_PRESETS["no-contact-predictive"].contact_prediction == 0
    with pytest.raises(ValueError, match="average"):
        LossConfig(average="max")


@pytest.mark.parametrize("seed", range(4))
def test_support_triplet_loss_matches_a_loop_over_all_triplets(seed):
    rng = np.random.default_rng(seed)
    support = torch.tensor(rng.integers(-1, len(RELEASE_OUTCOMES), 11))
    support[:3] = torch.tensor([0, 0, 1])  # similar and different pairs both occur
    embeddings = torch.tensor(rng.normal(size=(11, 4)))
    similar, different = support_masks(support)
    for average in ("positive", "all"):
        loss, info = batch_all_triplet_loss(embeddings, similar, different, margin=2.0, average=average)
        terms = []
        for a, p, n in itertools.product(range(11), repeat=3):
            if min(support[a], support[p], support[n]) < 0 or a == p:
                continue
            if support[a] == support[p] and support[a] != support[n]:
                d_ap = float(((embeddings[a] - embeddings[p]) ** 2).sum())
                d_an = float(((embeddings[a] - embeddings[n]) ** 2).sum())
                terms.append(max(d_ap - d_an + 2.0, 0.0))
        positive = [t for t in terms if t > 0]
        expected = sum(terms) / (len(positive) if average == "positive" else len(terms))
        assert info["triplets"] == len(terms) > 0
        assert float(loss) == pytest.approx(expected, rel=1e-6)


def test_a_batch_without_releases_gives_the_papers_loss_bit_for_bit():
    rng = np.random.default_rng(3)
    targets = synthetic_targets(rng, 9)
    embeddings = torch.tensor(rng.normal(size=(9, 6))).float()
    predictions = torch.tensor(rng.normal(size=(9, 4, 9))).float()
    paper, paper_stats = relation_losses(embeddings, predictions, targets, dataclasses.replace(LossConfig(), support_triplet=0))
    for support in (None, torch.full((9,), -1)):
        total, stats = relation_losses(embeddings, predictions, dataclasses.replace(targets, support=support), LossConfig())
        assert torch.equal(total, paper) and stats == paper_stats
    # With releases the term is there, weighted as configured, and the other terms are unchanged.
    support = torch.tensor([0, 0, 3, 3, 1, -1, 0, 3, -1])
    total, stats = relation_losses(embeddings, predictions, dataclasses.replace(targets, support=support), LossConfig())
    assert stats["support_triplet"] > 0
    assert float(total) == pytest.approx(paper_stats["total"] + LossConfig().support_triplet * stats["support_triplet"], rel=1e-6)
    assert all(stats[k] == v for k, v in paper_stats.items() if k != "total")


def test_support_weight_presets_and_the_train_flag():
    assert LOSS_PRESETS["paper"].support_triplet == 1.0 and LOSS_PRESETS["predictive-only"].support_triplet == 0
    assert TrainConfig().loss_config == LOSS_PRESETS["paper"]
    assert TrainConfig(support_triplet=0).loss_config == dataclasses.replace(LOSS_PRESETS["paper"], support_triplet=0.0)
    assert TrainConfig(losses="contrastive-only", support_triplet=0.5).loss_config.position_triplet == 1.0
    with pytest.raises(ValueError, match="support_triplet"):
        TrainConfig(support_triplet=-1.0)
    with pytest.raises(ValueError, match="loss.support_triplet"):
        LossConfig(support_triplet=-1.0)


def test_release_effects_stay_out_of_the_action_inputs_and_targets():
    spec = {
        "anchor": {"shape": {"kind": "cuboid", "size": [0.2, 0.2, 0.1]}},
        "referrant": {"shape": {"kind": "cuboid", "size": [0.06, 0.06, 0.06]}, "position": [0.0, 0.0, 0.08]},
        "fixed_magnitude": 0.1,
    }

    def effect(dz, outcome=""):
        zero = np.zeros(3)
        return Effect(
            np.array([0, 0, dz]), np.array([0, 0, dz]), zero, np.array([0, 0, int(dz * 100)]), False,
            np.zeros((0, 3)), np.zeros((0, 3)), zero, np.zeros((3, 3)), 0, 0.0, np.zeros((0, 7)), outcome,
        )  # fmt: skip

    rows = {}
    for release in (False, True):
        scene = scene_from_spec(0, spec, actions=ActionConfig(adaptive=False, release=release))
        effects = [effect(-4.9, "falls") if a.is_release else effect(0.01) for a in scene.actions]
        rows[release] = _scene_row(encode_scene(scene, effects))
    without, with_release = rows[False], rows[True]
    assert without[-1] == -1 and with_release[-1] == RELEASE_OUTCOMES.index("falls")
    for index, (a, b) in enumerate(zip(without[2:-1], with_release[2:-1], strict=True)):
        assert np.array_equal(a, b), index  # 18 pushes, the same arrays: no trace of the release
    assert with_release[2].shape == (18, 5)


def conv(cin, cout, k):
    return k**3 * cin * cout + cout


def expected_resnet_parameters(layers):
    """Parameters of the no-BatchNorm 3D ResNet + FC 512 + FC 256, counted from the architecture alone."""
    total, channels = conv(3, 64, 7), 64
    for index, (count, width) in enumerate(zip(layers, (64, 128, 256, 512), strict=True)):
        for block in range(count):
            stride = 1 if index == 0 or block > 0 else 2
            cin = channels if block == 0 else width
            total += conv(cin, width, 3) + conv(width, width, 3)
            if block == 0 and (stride != 1 or cin != width):
                total += conv(cin, width, 1)
        channels = width
    return total + (512 * 512 + 512) + (512 * 256 + 256)


@pytest.mark.parametrize(("name", "layers"), [("resnet10", (1, 1, 1, 1)), ("resnet18", (2, 2, 2, 2)), ("resnet34", (3, 4, 6, 3))])
def test_resnet_parameter_counts_shapes_and_no_batchnorm(name, layers):
    encoder = build_encoder(name, grid=32)
    assert count_parameters(encoder) == expected_resnet_parameters(layers)
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in encoder.modules())
    assert encoder.trunk.stem[0].stride == (2, 2, 2)
    if name == "resnet10":
        for grid in (24, 32, 50):
            assert encoder(torch.zeros(2, 3, grid, grid, grid)).shape == (2, 256)
        pooled = build_encoder(name, grid=32, pool=(3, 1, 1))
        assert pooled.trunk.features == 1536 and pooled(torch.zeros(1, 3, 32, 32, 32)).shape == (1, 256)


def test_small_encoder_and_effect_head_shapes():
    small = build_encoder("small", grid=50)
    assert small.trunk.features == 16 * 2**3
    embedding = small(torch.zeros(3, 3, 50, 50, 50))
    assert embedding.shape == (3, 256)
    assert EffectHead()(embedding, torch.zeros(3, 36, 5)).shape == (3, 36, EFFECT_SIZE)
    with pytest.raises(ValueError, match="unknown encoder 'vgg'; known: resnet10, resnet18, resnet34, small"):
        build_encoder("vgg", grid=50)


def test_embed_is_batched_in_eval_mode_and_matches_one_pass():
    torch.manual_seed(3)
    encoder = build_encoder("resnet10", grid=24)
    grids = torch.rand(7, 3, 24, 24, 24) < 0.2
    encoder.train()
    out = embed(encoder, grids, batch_size=3)
    assert out.shape == (7, 256) and out.dtype == torch.float32 and encoder.training  # mode restored
    with torch.no_grad():
        np.testing.assert_allclose(out.numpy(), encoder.eval()(grids.float()).numpy(), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match=r"pair_grids must have shape \(N, 3, L, W, H\)"):
        embed(encoder, torch.zeros(2, 24, 24, 24))
