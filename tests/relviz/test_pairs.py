"""relviz replay of a relsim pair dataset: entities, counts and values read back from the saved .rrd."""

import numpy as np
import pytest

from relsim.datasets.reader import DatasetReader
from relviz.readback import blueprint_views, read_recording
from relviz.voxels import VoxelConfig, pair_masks
from relvox import Cuboid, Cylinder, Sphere

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relviz-data")

SHAPE_ARCHETYPES = {
    Cuboid: "rerun.archetypes.Boxes3D",
    Cylinder: "rerun.archetypes.Cylinders3D",
    Sphere: "rerun.archetypes.Ellipsoids3D",
}


@pytest.fixture(scope="module")
def records(pairs):
    with DatasetReader(pairs) as reader:
        return list(reader)


@pytest.fixture(scope="module")
def saved(pairs, tmp_path_factory):
    from relviz.cli import main

    out = tmp_path_factory.mktemp("replay") / "pairs.rrd"
    assert main(["replay", str(pairs), "--save", str(out), "--no-progress"]) == 0
    return out


def test_objects_voxels_and_actions_of_every_scene(saved, records):
    contents = read_recording(saved)
    assert contents.application_id == "relviz-pairs" and contents.recording_id.startswith("pairs-")
    kinds = {SHAPE_ARCHETYPES[type(r.scene.anchor.shape)] for r in records}
    assert (
        kinds <= contents.archetypes["/scene/anchor"] and "rerun.archetypes.Transform3D" in contents.archetypes["/scene/anchor"]
    )
    translations = contents.rows("/scene/referrant", "Transform3D:translation")
    assert [dict(point)["scene"] for point, _ in translations] == [r.scene.index for r in records]
    for (_, value), record in zip(translations, records, strict=True):
        np.testing.assert_allclose(value, [record.scene.referrant.pose.position], atol=1e-6)
    commanded = contents.values("/scene/anchor_frame/actions/commanded", "Arrows3D:vectors")
    assert len(commanded) == len(records)
    for vectors, record in zip(commanded, records, strict=True):
        np.testing.assert_allclose(vectors, [a.displacement for a in record.scene.actions], atol=1e-6)
    # The voxel boxes are relvox's pair grid of the default 100^3 layout.
    centres = contents.values("/scene/voxels/referrant", "Boxes3D:centers")
    for boxes, record in zip(centres, records, strict=True):
        masks, note = pair_masks(record.scene.anchor, record.scene.referrant, VoxelConfig())
        assert note is None and len(boxes) == masks[2].sum() > 0
    # Each scene draws one shape kind per object and empties the others (or the previous scene's kind would stay).
    for entity, objects in (
        ("/scene/anchor", [r.scene.anchor for r in records]),
        ("/scene/referrant", [r.scene.referrant for r in records]),
    ):
        drawn = {
            name: [len(v) for v in contents.values(entity, component)]
            for name, component in (
                ("rerun.archetypes.Boxes3D", "Boxes3D:half_sizes"),
                ("rerun.archetypes.Cylinders3D", "Cylinders3D:lengths"),
                ("rerun.archetypes.Ellipsoids3D", "Ellipsoids3D:half_sizes"),
            )
        }
        for number, obj in enumerate(objects):
            assert {name: counts[number] for name, counts in drawn.items()} == {
                name: int(name == SHAPE_ARCHETYPES[type(obj.shape)]) for name in drawn
            }
    assert len(contents.values("/text/scene", "TextDocument:text")) == len(records)
    assert "relsim pair dataset" in contents.values("/text/dataset", "TextDocument:text")[0][0]


def test_the_default_blueprint(saved):
    assert blueprint_views(saved) == [
        ("action", "TextDocument"),
        ("contact, moved / commanded", "TimeSeries"),
        ("dataset", "TextDocument"),
        ("delta p [m]", "TimeSeries"),
        ("delta theta [rad]", "TimeSeries"),
        ("pair voxels", "3D"),
        ("scene", "3D"),
        ("scene", "TextDocument"),
    ]


def test_effects_per_action_as_scalars_and_contacts(saved, records):
    contents = read_recording(saved)
    effects = [e for r in records for e in r.effects]
    delta_p = contents.rows("/effects/delta_p", "Scalars:scalars")
    assert len(delta_p) == len(effects) == 6 * 37
    assert [dict(point)["action"] for point, _ in delta_p] == list(range(len(effects)))
    np.testing.assert_allclose([v for _, v in delta_p], [e.delta_position for e in effects], atol=1e-9)
    contact = contents.values("/effects/contact", "Scalars:scalars")
    assert [c[0] for c in contact] == [float(e.contact) for e in effects] and 0 < sum(e.contact for e in effects) < len(effects)
    points = contents.values("/scene/anchor_frame/action/contacts", "Points3D:positions")
    assert [len(p) for p in points] == [len(e.contact_points) for e in effects]
    touched = next(i for i, e in enumerate(effects) if e.contact)
    np.testing.assert_allclose(points[touched], effects[touched].contact_points, atol=1e-6)
    texts = contents.values("/text/action", "TextDocument:text")
    assert len(texts) == len(effects) and "contact: yes" in texts[touched][0]


def test_trajectories_on_the_sample_timeline(saved, records):
    contents = read_recording(saved)
    effects = [e for r in records for e in r.effects]
    poses = contents.rows("/scene/anchor_frame/action/referrant", "Transform3D:translation")
    assert len(poses) == sum(len(e.trajectory) for e in effects) == 6 * 37 * 10
    assert [dict(point)["sample"] for point, _ in poses] == list(range(len(poses)))
    np.testing.assert_allclose([v[0] for _, v in poses[:10]], effects[0].trajectory[:, :3], atol=1e-6)
    paths = contents.values("/scene/anchor_frame/actions/paths", "LineStrips3D:strips")
    assert len(paths) == len(records) and all(len(strips) == 37 for strips in paths)


def test_two_runs_give_the_same_recording(pairs, saved, tmp_path, relviz):
    replayed = tmp_path / "replayed.rrd"
    code, out, _ = relviz("replay", pairs, "--save", replayed, "--no-progress")
    assert code == 0 and "6 scenes, 222 actions, 2220 trajectory samples" in out
    first, second = read_recording(saved), read_recording(replayed)
    assert first.recording_id == second.recording_id
    assert first.comparable() == second.comparable()
    assert not list(tmp_path.glob("*.tmp"))


def test_a_selection_points_and_no_trajectories(pairs, records, tmp_path, relviz):
    out = tmp_path / "two.rrd"
    code, out_text, _ = relviz(
        "replay",
        pairs,
        "--scenes",
        "2,4",
        "--voxels",
        "points",
        "--grid",
        "50",
        "--no-trajectories",
        "--save",
        out,
        "--no-progress",
    )
    assert code == 0 and "2 scenes, 74 actions, 0 trajectory samples" in out_text
    contents = read_recording(out)
    assert [dict(p)["scene"] for p, _ in contents.rows("/scene/anchor", "Transform3D:translation")] == [2, 4]
    assert "rerun.archetypes.Points3D" in contents.archetypes["/scene/voxels/anchor"]
    masks, _ = pair_masks(records[2].scene.anchor, records[2].scene.referrant, VoxelConfig(grid=50))
    assert len(contents.values("/scene/voxels/anchor", "Points3D:positions")[0]) == masks[1].sum()
    # Without trajectories the moved referrant sits where the action left it: start + delta p.
    ends = contents.values("/scene/anchor_frame/action/referrant", "Transform3D:translation")
    assert len(ends) == 74
    start = records[2].scene.referrant.pose.position
    np.testing.assert_allclose(ends[0], [start + records[2].effects[0].delta_position], atol=1e-6)
    assert contents.values("/scene/anchor_frame/actions/paths", "LineStrips3D:strips") == [[], []]


def test_a_sharded_recording_replays_as_the_one_file(pairs, saved, tmp_path, relviz):
    """The manifest of a torchrun recording (its shards hold the same scenes) replays as the one file does."""
    import json

    from relsim.datasets.format import SHARD_FIELD
    from relsim.datasets.manifest import Manifest, ShardEntry, manifest_path, shard_path, write_manifest
    from relsim.datasets.writer import DatasetWriter

    with DatasetReader(pairs) as reader:
        metadata, scenes = reader.metadata, dict(reader.iter_raw())
    entries = []
    for rank, (first, stop) in enumerate([(0, 4), (4, 6)]):
        shard = shard_path(tmp_path / "pairs.mcap", rank, 2)
        fields = {**metadata, SHARD_FIELD: json.dumps({"rank": rank, "ranks": 2, "first": first, "stop": stop})}
        with DatasetWriter(shard, metadata=fields) as writer:
            for index in range(first, stop):
                writer.write_encoded(index, scenes[index])
        entries.append(ShardEntry(shard.name, first, stop))
    manifest = manifest_path(tmp_path / "pairs.mcap")
    write_manifest(manifest, Manifest("relsim pair dataset", 6, tuple(entries)))
    replayed = tmp_path / "sharded.rrd"
    code, out, err = relviz("replay", manifest, "--save", replayed, "--no-progress")
    assert code == 0, err
    assert "6 scenes, 222 actions, 2220 trajectory samples" in out
    one, sharded = read_recording(saved).comparable(), read_recording(replayed).comparable()
    panel = ("/text/dataset", "TextDocument:text")
    assert "### pairs.shards.json" in sharded.pop(panel)[0][1][0] and "### pairs.mcap" in one.pop(panel)[0][1][0]
    assert one == sharded  # everything but the dataset's name
