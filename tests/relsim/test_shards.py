"""Sharded recordings: torchrun ranks write shards equal to one process's recording; the manifest and a
folder of shards read as one dataset; damage, foreign and mixed shards are reported or refused."""

import json
import os
import subprocess
import sys
import warnings

import pytest

from relsim import RecordConfig
from relsim.datasets.check import check_dataset
from relsim.datasets.format import SHARD_FIELD, DatasetDamagedError, DatasetFormatError, DatasetRecoveredWarning, SceneRecord
from relsim.datasets.manifest import (
    Manifest,
    ShardEntry,
    dataset_files,
    manifest_path,
    read_manifest,
    shard_field,
    shard_path,
    split_batches,
    write_manifest,
)
from relsim.datasets.reader import DatasetReader
from relsim.datasets.shards import ShardedReader, open_dataset
from relsim.datasets.writer import DatasetWriter
from relsim.record import record, record_metadata

FAST_FLAGS = ["--no-adaptive", "--move-time", "0.1", "--hold-time", "0.1", "--no-progress"]


def raw_scenes(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetRecoveredWarning)
        with open_dataset(path) as reader:
            return dict(reader.iter_raw())


def torchrun(*args, cwd, ranks=2):
    """``relsim`` under torchrun on this CPU (a gloo group; each rank one worker process)."""
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={ranks}", "-m", "relsim", *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, env=env, timeout=600)


def test_split_batches_is_contiguous_and_even():
    batches = [range(i, min(i + 4, 18)) for i in range(0, 18, 4)]  # 5 batches
    groups = split_batches(batches, 3)
    assert [len(g) for g in groups] == [2, 2, 1]
    assert [b for g in groups for b in g] == batches
    assert split_batches(batches, 7)[5:] == [[], []]
    assert json.loads(shard_field(1, 3, groups[1])) == {"rank": 1, "ranks": 3, "first": 8, "stop": 16}
    assert shard_path(__import__("pathlib").Path("/d/out.mcap"), 3, 8).name == "out-00003-of-00008.mcap"


@pytest.mark.slow
def test_two_ranks_record_what_one_process_records_and_resume_per_shard(tmp_path):
    common = [
        "--preset",
        "paper",
        "--scenes",
        "12",
        "--worlds",
        "3",
        "--seed",
        "4",
        *FAST_FLAGS,
    ]  # small scenes: a cut keeps a chunk
    done = torchrun("record", "out.mcap", *common, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "wrote out.shards.json: 12 scenes (12 simulated" in done.stdout
    manifest = manifest_path(tmp_path / "out.mcap")
    shards = [tmp_path / "out-00000-of-00002.mcap", tmp_path / "out-00001-of-00002.mcap"]
    assert dataset_files(manifest) == shards
    with open_dataset(shards[1]) as reader:
        assert json.loads(reader.metadata[SHARD_FIELD]) == {"rank": 1, "ranks": 2, "first": 6, "stop": 12}
        config = RecordConfig.from_dict(reader.config)
    one = tmp_path / "one" / "one.mcap"
    one.parent.mkdir()
    record(one, config, workers=1)
    assert raw_scenes(manifest) == raw_scenes(one)  # scene for scene, byte for byte
    assert raw_scenes(tmp_path) == raw_scenes(one)  # the folder reads as the same dataset
    assert check_dataset(manifest).ok and check_dataset(tmp_path).ok

    # A shard cut off mid-write (as a killed rank leaves it) is recovered and --resume completes only it.
    data = shards[1].read_bytes()
    shards[1].write_bytes(data[: len(data) // 2])
    assert not check_dataset(manifest).ok
    second_launch = torchrun("record", "out.mcap", *common, cwd=tmp_path)
    assert second_launch.returncode != 0 and "exists; pass --resume" in second_launch.stderr
    resumed = torchrun("record", "out.mcap", *common, "--resume", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    kept = len(raw_scenes(one)) - int(resumed.stdout.split("(")[1].split(" simulated")[0])
    assert kept > 6  # shard 0 whole, and the intact part of shard 1
    assert raw_scenes(manifest) == raw_scenes(one) and check_dataset(manifest).ok


def _write_shard(path, records, config, *, rank, ranks, first, stop):
    metadata = record_metadata(config, scenes_from=None, device="cpu")
    metadata[SHARD_FIELD] = json.dumps({"rank": rank, "ranks": ranks, "first": first, "stop": stop})
    with DatasetWriter(path, metadata=metadata) as writer:
        for scene, effects in records[first:stop]:
            writer.write(SceneRecord(scene, effects))


@pytest.fixture
def sharded(tmp_path, synthetic_records):
    """A 40-scene synthetic dataset in 3 shards with its manifest."""
    config = RecordConfig(scenes=40, worlds=10)
    bounds = [(0, 20), (20, 30), (30, 40)]
    entries = []
    for rank, (first, stop) in enumerate(bounds):
        path = shard_path(tmp_path / "data.mcap", rank, 3)
        _write_shard(path, synthetic_records, config, rank=rank, ranks=3, first=first, stop=stop)
        entries.append(ShardEntry(path.name, first, stop))
    manifest = manifest_path(tmp_path / "data.mcap")
    write_manifest(manifest, Manifest("relsim pair dataset", 40, tuple(entries)))
    return manifest, config


def test_manifest_reads_as_one_dataset(sharded, synthetic_records):
    manifest, _ = sharded
    with open_dataset(manifest) as reader:
        assert len(reader) == 40 and reader.indices == list(range(40)) and reader.expected == 40
        assert SHARD_FIELD not in reader.metadata and not reader.recovered
        assert reader[25].scene.index == 25 and reader.scene(39).scene.index == 39
        assert [i for i, _ in reader.iter_raw(18, 33)] == list(range(18, 33))
        assert [len(b) for b in reader.iter_batches(16)] == [16, 16, 8]
    assert check_dataset(manifest).ok


def test_open_dataset_opens_shards_only_where_asked(sharded):
    """``open_dataset`` opens a manifest or a folder as one dataset and a file as itself; the file reader
    refuses what is not one file."""
    manifest, _ = sharded
    shard = manifest.parent / "data-00001-of-00003.mcap"
    for path in (manifest, manifest.parent):
        with open_dataset(path) as reader:
            assert isinstance(reader, ShardedReader) and len(reader) == 40
    with open_dataset(shard) as reader:
        assert type(reader) is DatasetReader and reader.indices == list(range(20, 30))
    with pytest.raises(ValueError, match="not an MCAP file"):
        DatasetReader(manifest)
    with pytest.raises(ValueError, match="is not a file"):
        DatasetReader(manifest.parent)


def test_missing_or_damaged_shard_loses_only_its_scenes(sharded):
    manifest, _ = sharded
    (manifest.parent / "data-00001-of-00003.mcap").unlink()
    with pytest.warns(DatasetRecoveredWarning, match="10 scenes lost"):
        reader = open_dataset(manifest)
    with reader:
        assert reader.indices == [*range(20), *range(30, 40)]
        assert reader.damaged[0].scenes == range(20, 30) and "data-00001-of-00003.mcap" in reader.damaged[0].describe()
        with pytest.raises(DatasetDamagedError, match="scene 25 was lost"):
            reader.raw(25)
    report = check_dataset(manifest)
    assert not report.ok and report.scenes == 30 and any("10 of 40 scenes are missing" in p for p in report.problems)


def test_damaged_foreign_and_mixed_manifests_are_refused(sharded, synthetic_records, tmp_path):
    manifest, _ = sharded
    text = manifest.read_text()
    manifest.write_text(text.replace('"stop": 30', '"stop": 31'))
    with pytest.raises(DatasetDamagedError, match="digest does not match.*open the folder"):
        open_dataset(manifest)
    manifest.write_text(text)
    with open_dataset(manifest.parent) as reader:  # the folder: its one manifest
        assert len(reader) == 40
    foreign = tmp_path / "other.shards.json"
    foreign.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(ValueError, match="several shard manifests"):
        open_dataset(tmp_path)
    with pytest.raises(DatasetFormatError, match="not a relsim shard manifest"):
        open_dataset(foreign)
    foreign.unlink()
    # A manifest may not point outside its folder.
    shards = [ShardEntry(s["file"], s["first"], s["stop"]) for s in json.loads(text)["shards"]]
    shards[0] = ShardEntry("../elsewhere.mcap", 0, 20)
    write_manifest(manifest, Manifest("relsim pair dataset", 40, tuple(shards)))
    with pytest.raises(DatasetFormatError, match="not a plain file name"):
        read_manifest(manifest)
    manifest.write_text(text)
    # A shard of another recording in the folder.
    stray = tmp_path / "stray"
    stray.mkdir()
    for name in ("data-00000-of-00003.mcap", "data-00001-of-00003.mcap"):
        (stray / name).write_bytes((tmp_path / name).read_bytes())
    other = RecordConfig(scenes=40, worlds=10, seed=1)
    _write_shard(stray / "data-00002-of-00003.mcap", synthetic_records, other, rank=2, ranks=3, first=30, stop=40)
    with pytest.raises(DatasetFormatError, match="not shards of one recording"):
        open_dataset(stray)


def test_a_shard_alone_checks_against_its_own_scenes(sharded):
    manifest, _ = sharded
    shard = manifest.parent / "data-00002-of-00003.mcap"
    report = check_dataset(shard)
    assert report.ok and report.scenes == 10 and report.expected == 10


def test_resuming_with_another_number_of_processes_is_refused(sharded):
    from relsim.record import _check_manifest

    manifest, _ = sharded  # 3 shards
    _check_manifest(manifest, resume=True, force=False, ranks=3)
    _check_manifest(manifest, resume=False, force=True, ranks=2)
    with pytest.raises(ValueError, match="recorded by 3 processes, this run has 2; resume with --nproc-per-node 3"):
        _check_manifest(manifest, resume=True, force=False, ranks=2)
    with pytest.raises(ValueError, match="exists; pass --resume"):
        _check_manifest(manifest, resume=False, force=False, ranks=3)
