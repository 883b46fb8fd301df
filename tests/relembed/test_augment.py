"""The sensor's errors on exact pair grids: channels keep their meaning, each error at its rate, reproducible."""

import dataclasses

import pytest
import torch

from relembed.augment import AugmentConfig, _dilated, _moved, augment_grids
from relembed.checkpoint import load_checkpoint
from relembed.cli import main

OFF = AugmentConfig(hole_probability=0, bleed_probability=0, offset_probability=0)


def touching_boxes(count: int, size: int = 16, seed: int = 0) -> torch.Tensor:
    """(count, 3, size, size, size) float pair grids: two boxes of 3-6 voxels a side, the referrant's face on the anchor's."""
    rng = torch.Generator().manual_seed(seed)
    grids = torch.zeros((count, 3, size, size, size))
    for b in range(count):
        lo = torch.randint(1, 4, (3,), generator=rng)
        extent = torch.randint(3, 7, (3,), generator=rng)
        axis = int(torch.randint(0, 3, (1,), generator=rng))
        other_lo, other_extent = lo.clone(), torch.randint(3, 7, (3,), generator=rng)
        other_lo[axis] = lo[axis] + extent[axis]  # touching: no empty voxel between them
        for channel, (start, span) in ((1, (lo, extent)), (2, (other_lo, other_extent))):
            x, y, z = (slice(int(s), int(s + e)) for s, e in zip(start, span, strict=True))
            grids[b, channel, x, y, z] = 1
    grids[:, 0] = grids[:, 1:].amax(1)
    return grids


def test_the_channels_keep_their_meaning():
    grids = touching_boxes(32)
    strong = AugmentConfig(hole_probability=0.5, bleed_probability=1.0, offset_probability=1.0)
    out = augment_grids(grids, config=strong, generator=torch.Generator().manual_seed(1))
    objects, changed = grids[:, 1:].bool(), out[:, 1:].bool()
    # Each channel lies within one voxel of its own object, never of the other one alone.
    assert not (changed & ~_dilated(objects)).any()
    assert not (changed.any(1) & ~_dilated(objects.any(1, keepdim=True))[:, 0]).any()
    assert torch.equal(out[:, 0].bool(), changed.any(1))
    assert changed.flatten(2).any(-1).all()  # no channel emptied
    assert torch.equal(grids, touching_boxes(32))  # the input is left as it was


def test_zero_probabilities_give_the_identity():
    grids = touching_boxes(8)
    assert torch.equal(augment_grids(grids, config=OFF, generator=torch.Generator().manual_seed(0)), grids)
    as_bool = grids.bool()
    assert torch.equal(augment_grids(as_bool, config=OFF, generator=torch.Generator().manual_seed(0)), as_bool)


def test_each_error_happens_at_its_probability():
    grids = touching_boxes(400, seed=3)
    objects = grids[:, 1:].bool()
    surface = objects & _dilated(~objects, cube=False)
    near = objects & _dilated(objects.flip(1))

    holes = augment_grids(
        grids, config=dataclasses.replace(OFF, hole_probability=0.3), generator=torch.Generator().manual_seed(0)
    )
    dropped = objects & ~holes[:, 1:].bool()
    assert not (dropped & ~surface).any() and not (holes[:, 1:].bool() & ~objects).any()
    assert float(dropped.sum() / surface.sum()) == pytest.approx(0.3, abs=0.01)

    bleed = augment_grids(
        grids, config=dataclasses.replace(OFF, bleed_probability=0.25), generator=torch.Generator().manual_seed(0)
    )
    added = bleed[:, 1:].bool() & ~objects
    assert torch.equal(bleed[:, 1:].bool() & objects, objects)  # bleeding adds, and only next to the other object
    assert torch.equal(added | near.flip(1), near.flip(1))
    assert float(added.sum() / near.sum()) == pytest.approx(0.25, abs=0.01)

    offset = augment_grids(
        grids, config=dataclasses.replace(OFF, offset_probability=0.45), generator=torch.Generator().manual_seed(0)
    )
    moved = (offset[:, 1:].bool() != objects).flatten(2).any(-1)  # (B, 2)
    assert not moved.all(1).any()  # one channel at most
    assert float(moved.any(1).float().mean()) == pytest.approx(0.45, abs=0.06)
    for b, channel in torch.nonzero(moved).tolist():
        steps = [_moved(objects[b : b + 1, channel], axis=a, sign=s) for a in range(3) for s in (-1, 1)]
        assert any(torch.equal(offset[b : b + 1, 1 + channel].bool(), step) for step in steps)


def test_the_generator_makes_it_reproducible_on_any_split_of_the_batch():
    grids = touching_boxes(12)
    config = AugmentConfig()

    def made(seed, part=slice(None), first=0):
        return augment_grids(grids[part], config=config, generator=torch.Generator().manual_seed(seed), first_scene=first)

    whole = made(4)
    assert torch.equal(whole, made(4)) and not torch.equal(whole, made(5))
    assert torch.equal(torch.cat([made(4, slice(0, 5)), made(4, slice(5, None), 5)]), whole)  # as ranks split a batch


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="pair grids"):
        augment_grids(torch.zeros((2, 2, 4, 4, 4)), config=OFF, generator=torch.Generator())
    with pytest.raises(ValueError, match="hole_probability"):
        AugmentConfig(hole_probability=1.5)
    with pytest.raises(TypeError):
        AugmentConfig(0.1)  # keyword-only


def test_training_with_augment_sensor_augments_the_training_batches_only(few_pairs, tmp_path, monkeypatch):
    import relembed.data

    calls = []
    original = relembed.data.augment_grids

    def counted(grids, **options):
        calls.append(len(grids))
        return original(grids, **options)

    monkeypatch.setattr(relembed.data, "augment_grids", counted)
    out = tmp_path / "run"
    argv = ["train", "--data", str(few_pairs), "--out", str(out), "--preset", "cpu-small", "--grid", "40", "--no-progress"]
    argv += ["--epochs", "1", "--batch-size", "24", "--augment", "sensor", "--hole-probability", "0.2"]
    assert main(argv) == 0
    config = load_checkpoint(out / "checkpoint.pt").config
    assert config.augment == "sensor" and config.sensor_errors.hole_probability == 0.2
    assert calls == [24, 24, 6]  # the 54 training scenes; none of the 6 held out
    calls.clear()
    assert main([*argv[:4], str(tmp_path / "plain"), *argv[5:-4], "--augment", "none"]) == 0 and calls == []
