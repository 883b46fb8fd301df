"""The held-out evaluation: chunked triplet accuracy and k-NN probes against brute force, at scale."""

import itertools
import math

import numpy as np
import pytest
import torch

from relembed.evaluation import BANDS, EvaluationTable, band_of, f1_score, knn_probe, nearest_neighbours, triplet_accuracy
from relembed.losses import similarity_masks


def clustered_effects(rng, scenes, actions=6, *, adaptive_per_scene=False):
    """Effects in a few clusters, fixed and adaptive actions, so that similar and different pairs occur.
    Adaptive magnitudes vary per action, or (as in sampled scenes: the centre distance) per scene."""
    centres = rng.normal(size=(4, actions, 3)) * 0.3
    values = centres[rng.integers(0, 4, scenes)] + rng.normal(size=(scenes, actions, 3)) * 0.05
    kinds = np.tile(np.array([0] * (actions // 2) + [1] * (actions - actions // 2)), (scenes, 1))
    adaptive = rng.uniform(0.1, 0.4, (scenes, 1 if adaptive_per_scene else actions))
    magnitudes = np.where(kinds == 0, rng.choice([0.05, 0.07, 0.15], size=(scenes, 1)), adaptive)
    return torch.tensor(values, dtype=torch.float32), torch.tensor(kinds), torch.tensor(magnitudes, dtype=torch.float32)


@pytest.mark.parametrize("seed", range(3))
def test_chunked_triplet_accuracy_equals_a_direct_count(seed):
    rng = np.random.default_rng(seed)
    values, kinds, magnitudes = clustered_effects(rng, 40)
    features = torch.tensor(rng.normal(size=(40, 3)), dtype=torch.float32)
    features[:, 0] += values[:, 0, 0] * 3  # some signal, so that the accuracy is not a coin toss
    bands = band_of(rng.choice([0.002, 0.03, 0.3, np.nan], size=40))
    counts = triplet_accuracy(features, values, kinds, magnitudes, bands, similar=0.2, different=0.21, tolerance=0.04)
    same, other = similarity_masks(values, kinds, magnitudes, similar=0.2, different=0.21, tolerance=0.04)
    distances = ((features[:, None] - features[None]) ** 2).sum(-1).numpy()
    expected = {name: [0, 0] for name, _ in BANDS}
    for a, p, n in itertools.product(range(40), repeat=3):
        if same[a, p] and other[a, n]:
            band = BANDS[bands[a]][0]
            expected[band][1] += 1
            expected[band][0] += int(distances[a, p] < distances[a, n])
    assert {k: v for k, v in counts.items() if k != "all"} == {k: tuple(v) for k, v in expected.items()}
    assert counts["all"] == tuple(np.sum(list(expected.values()), axis=0))
    assert counts["all"][1] > 100 and 0.5 < counts["all"][0] / counts["all"][1] < 1.0


def test_bands_of_surface_gaps():
    assert band_of(np.array([0.0, 0.005, 0.0051, 0.05, 0.2, np.nan])).tolist() == [0, 0, 1, 1, 2, 2]


@pytest.mark.slow
def test_triplet_accuracy_counts_billions_of_triplets_in_bounded_memory():
    """3,000 scenes of 36 actions: 5e9 valid triplets, where a direct count would need 2.7e10 masks. The chunks
    hold (chunk, N) arrays of 2^21 entries whatever N, so the paper's 10,000-scene split needs no more memory."""
    rng = np.random.default_rng(0)
    values, kinds, magnitudes = clustered_effects(rng, 3_000, actions=36, adaptive_per_scene=True)
    values = values * 0.3  # tighter clusters: many similar pairs
    features = torch.tensor(rng.normal(size=(3_000, 256)), dtype=torch.float32)
    bands = band_of(rng.uniform(0, 0.2, 3_000))
    correct, valid = triplet_accuracy(features, values, kinds, magnitudes, bands, similar=0.2, different=0.21, tolerance=0.04)[
        "all"
    ]
    assert valid > 10**9
    assert correct / valid == pytest.approx(0.5, abs=0.01)  # random embeddings: chance


def test_nearest_neighbours_and_the_knn_probe_against_brute_force():
    rng = np.random.default_rng(3)
    features = torch.tensor(rng.normal(size=(30, 4)))
    neighbours = nearest_neighbours(features, 5).numpy()
    distances = ((features[:, None] - features[None]) ** 2).sum(-1).numpy()
    np.fill_diagonal(distances, np.inf)
    assert np.array_equal(np.sort(neighbours, axis=1), np.sort(np.argsort(distances, axis=1)[:, :5], axis=1))
    contact = rng.random((30, 4)) < 0.4
    ratio = rng.normal(size=(30, 4, 3))
    rotation = rng.normal(size=(30, 4, 3)) * 0.01
    probe = knn_probe(features, contact, ratio, k=5, rotation=rotation)
    assert probe["rotation_rmse"] == pytest.approx(
        math.sqrt(sum(((rotation[neighbours[i]].mean(0) - rotation[i]) ** 2).sum() for i in range(30)) / (30 * 4))
    )
    votes = contact[neighbours].mean(axis=1) >= 0.5
    assert probe["contact_f1"] == pytest.approx(f1_score(contact, votes))
    assert probe["ratio_rmse"] == pytest.approx(math.sqrt(((ratio[neighbours].mean(1) - ratio) ** 2).sum(-1).mean()))
    with pytest.raises(ValueError, match="needs more than 5 scenes"):
        nearest_neighbours(features[:5], 5)


def test_f1_by_hand():
    truth = np.array([1, 1, 1, 0, 0, 0, 0, 1], bool)
    predicted = np.array([1, 1, 0, 1, 0, 0, 0, 0], bool)  # tp 2, fp 1, fn 2: F1 = 4 / 7
    assert f1_score(truth, predicted) == pytest.approx(4 / 7)
    assert math.isnan(f1_score(np.zeros(3, bool), np.zeros(3, bool)))


def test_the_table_margin_is_against_the_best_trivial_column():
    table = EvaluationTable(["trained", "untrained", "centre distance", "oracle"])
    table.add("accuracy", {"trained": 0.9, "untrained": 0.7, "centre distance": 0.8, "oracle": 0.99}, higher_better=True)
    table.add("rmse", {"trained": 1.0, "untrained": 3.0, "centre distance": 2.0, "oracle": 0.1}, higher_better=False)
    assert table.margin("accuracy") == pytest.approx(0.1) and table.margin("rmse") == pytest.approx(1.0)
    text = table.render()
    assert "+0.100" in text and "oracle" in text.splitlines()[0]


def test_effect_errors_against_a_direct_computation():
    """RMSE per target and the orientation's mean L1 (the paper's loss), by loops over actions."""
    from types import SimpleNamespace

    from relembed.evaluation import effect_rmse
    from relembed.models import ROTATION_UNIT

    rng = np.random.default_rng(3)
    n, a = 5, 4
    table = SimpleNamespace(
        voxel_displacement=rng.normal(size=(n, a, 3)),
        rotation=rng.normal(size=(n, a, 3)) * 0.01,
        contact_mean=rng.normal(size=(n, a, 3)),
        contact=rng.random((n, a)) < 0.5,
    )
    predictions = rng.normal(size=(n, a, 9))
    errors = effect_rmse(predictions, table)
    cells = [(i, j) for i in range(n) for j in range(a)]
    squared = [sum((predictions[i, j, k] - table.voxel_displacement[i, j, k]) ** 2 for k in range(3)) for i, j in cells]
    assert errors["voxel_displacement"] == pytest.approx(math.sqrt(sum(squared) / len(cells)))
    turns = [[predictions[i, j, 3 + k] * ROTATION_UNIT - table.rotation[i, j, k] for k in range(3)] for i, j in cells]
    assert errors["orientation"] == pytest.approx(math.sqrt(sum(sum(e * e for e in t) for t in turns) / len(cells)))
    assert errors["orientation_l1"] == pytest.approx(sum(sum(abs(e) for e in t) for t in turns) / len(cells))
    touching = [(i, j) for i, j in cells if table.contact[i, j]]
    means = [sum((predictions[i, j, 6 + k] - table.contact_mean[i, j, k]) ** 2 for k in range(3)) for i, j in touching]
    assert errors["contact_mean"] == pytest.approx(math.sqrt(sum(means) / len(touching)))
