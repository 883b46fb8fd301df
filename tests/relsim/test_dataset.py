"""The MCAP dataset: round trip, random access, truncation recovery, damage reports, foreign files."""

from dataclasses import replace

import numpy as np
import pytest
from foxglove_schemas_protobuf import Pose_pb2, Vector3_pb2
from mcap.writer import Writer

from relsim import ActionConfig, RecordConfig
from relsim.batches import _recover
from relsim.datasets.check import check_dataset
from relsim.datasets.format import PAIR_FORMAT, DatasetDamagedError, DatasetFormatError, DatasetRecoveredWarning, SceneRecord
from relsim.datasets.reader import DatasetReader, detect_format
from relsim.datasets.writer import DatasetWriter
from relsim.record import record_metadata
from relsim.schema import encode_scene


def write(path, records, *, sync_every=10, finish=True, metadata=None):
    config = RecordConfig(scenes=len(records), worlds=sync_every)
    writer = DatasetWriter(path, metadata=metadata or record_metadata(config, scenes_from=None, device="cpu"))
    for number, (scene, effects) in enumerate(records, start=1):
        writer.write(SceneRecord(scene, effects))
        if number % sync_every == 0:
            writer.sync()
    if finish:
        writer.close()
    return writer


def assert_same(record, scene, effects):
    assert record.scene.index == scene.index
    np.testing.assert_allclose(record.scene.referrant.pose.position, scene.referrant.pose.position, rtol=0, atol=0)
    np.testing.assert_allclose(record.scene.referrant.pose.rotation, scene.referrant.pose.rotation, atol=1e-15)
    assert record.scene.referrant.shape.to_spec() == scene.referrant.shape.to_spec()
    assert [a.kind for a in record.scene.actions] == [a.kind for a in scene.actions]
    for got, want in zip(record.effects, effects, strict=True):
        for name in (
            "delta_position",
            "delta_position_world",
            "delta_rotation",
            "voxel_displacement",
            "contact_points",
            "contact_normals",
            "contact_mean",
            "contact_covariance",
            "trajectory",
        ):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        assert (got.contact, got.contact_samples, got.peak_penetration, got.outcome) == (
            want.contact,
            want.contact_samples,
            want.peak_penetration,
            want.outcome,
        )
    assert record.scene.placement == scene.placement


def test_round_trip_random_access_and_batches(tmp_path, synthetic_records):
    path = tmp_path / "pairs.mcap"
    write(path, synthetic_records)
    with DatasetReader(path) as reader:
        assert len(reader) == 40 and reader.indices == list(range(40)) and not reader.recovered
        assert reader.config["scenes"] == 40 and reader.metadata["schema_version"] == "2"
        for position in (0, 17, 39, -1):
            scene, effects = synthetic_records[position]
            assert_same(reader[position], scene, effects)
        batches = list(reader.iter_batches(16))
        assert [len(b) for b in batches] == [16, 16, 8]
        for record, (scene, effects) in zip((r for b in batches for r in b), synthetic_records, strict=True):
            assert_same(record, scene, effects)
        assert [len(b) for b in reader.iter_batches(5, start=10, stop=20)] == [5, 5]
        topics = {topic for topic, _, _ in reader.messages(topics=["/relsim/scenes"])}
        assert topics == {"/relsim/scenes"} and list(reader.messages(topics=["/other"])) == []
        with pytest.raises(IndexError):
            reader[40]
        with pytest.raises(KeyError, match="scene 99 is not in"):
            reader.scene(99)
        assert reader.position_of(17) == 17
        with pytest.raises(KeyError, match="scene 99 is not in"):
            reader.position_of(99)
    assert check_dataset(path).ok


def test_check_gives_the_same_report_with_worker_processes(tmp_path, synthetic_records, monkeypatch):
    """``relsim check`` decodes in a process pool: records that pass their CRC but do not decode, a
    damaged chunk and missing scenes must be reported exactly as one process reports them."""
    import relsim.datasets.check

    path = tmp_path / "pairs.mcap"
    config = RecordConfig(scenes=44, worlds=10)
    writer = DatasetWriter(path, metadata=record_metadata(config, scenes_from=None, device="cpu"))
    for number, (scene, effects) in enumerate(synthetic_records, start=1):
        if scene.index in (3, 31):
            writer.write_encoded(scene.index, b"\x0a\xff not a scene")  # intact bytes, no valid message
        else:
            writer.write(SceneRecord(scene, effects))
        if number % 10 == 0:
            writer.sync()
    writer.close()
    data = bytearray(path.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    path.write_bytes(bytes(data))
    monkeypatch.setattr(relsim.datasets.check, "CHECK_CHUNK", 3)  # many pieces of work, out of step with the chunks
    one, pool = check_dataset(path, workers=1), check_dataset(path, workers=2)
    assert not one.ok and one.problems == pool.problems and one.scenes == pool.scenes
    assert [p.split(":")[0] for p in one.problems if p.startswith("scene ")] == ["scene 3", "scene 31"]
    assert any("is damaged" in p for p in one.problems) and any("missing" in p for p in one.problems)


def test_a_truncated_file_is_read_up_to_the_damage(tmp_path, synthetic_records):
    path = tmp_path / "pairs.mcap"
    write(path, synthetic_records, sync_every=10)
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 50):
        damaged = tmp_path / f"cut{cut}.mcap"
        damaged.write_bytes(data[:cut])
        with pytest.warns(DatasetRecoveredWarning, match="incomplete or damaged"):
            reader = DatasetReader(damaged)
        with reader:
            assert reader.recovered and 0 < len(reader) <= 40
            assert reader.indices == list(range(len(reader)))  # an intact prefix
            for position in (0, len(reader) - 1):
                assert_same(reader[position], *synthetic_records[position])
        report = check_dataset(damaged)
        assert not report.ok and report.scenes == len(reader) and report.expected == 40
        assert any("missing" in p for p in report.problems) or any("truncated" in p or "damaged" in p for p in report.problems)


def test_an_unfinished_recording_keeps_its_synced_batches(tmp_path, synthetic_records):
    path = tmp_path / "crash.mcap"
    writer = write(path, synthetic_records[:25], sync_every=10, finish=False)
    # As after kill -9: the unsynced chunk in the writer's memory never reaches the file.
    writer._stream.close()
    with pytest.warns(DatasetRecoveredWarning):
        reader = DatasetReader(path)
    assert len(reader) >= 20  # the two synced batches; the batch in flight may be lost
    report = check_dataset(path)
    assert not report.ok and any("did not finish" in p or "truncated" in p for p in report.problems)
    reader.close()


def test_a_damaged_chunk_is_reported(tmp_path, synthetic_records):
    path = tmp_path / "pairs.mcap"
    write(path, synthetic_records, sync_every=10)
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)
    path.write_bytes(bytes(data))
    report = check_dataset(path)
    assert not report.ok and any("is damaged" in p for p in report.problems)
    assert 20 <= report.scenes < 40  # only the damaged chunk's scenes are lost
    # Every chunk is checked when the file is opened: the loss is known (and warned about) before any read.
    with pytest.warns(DatasetRecoveredWarning, match="is damaged"):
        reader = DatasetReader(path)
    with reader:
        intact = list(reader)
        assert len(intact) == len(reader) == report.scenes
        for record in intact:
            assert_same(record, *synthetic_records[record.scene.index])
        lost = sorted(set(range(40)) - {r.scene.index for r in intact})
        with pytest.raises(DatasetDamagedError, match=f"scenes {lost[0]}..{lost[-1]}"):
            reader.scene(lost[0])


def test_other_schema_versions_and_foreign_files_are_refused(tmp_path, synthetic_records):
    config = RecordConfig(scenes=2, worlds=2)
    future = tmp_path / "future.mcap"
    # Written by a later version (a metadata record edited by hand would fail its digest instead).
    DatasetWriter(
        future, metadata=record_metadata(config, scenes_from=None, device="cpu"), format=replace(PAIR_FORMAT, schema_version=3)
    ).close()
    with pytest.raises(DatasetFormatError, match="schema version 3; this version reads 1, 2"):
        DatasetReader(future)
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as stream:
        other = Writer(stream)
        other.start()
        schema = other.register_schema("std_msgs/String", "ros2msg", b"string data")
        channel = other.register_channel("/chatter", "cdr", schema)
        other.add_message(channel, log_time=0, data=b"hi", publish_time=0)
        other.finish()
    with pytest.raises(DatasetFormatError, match="not a relsim pair dataset"):
        DatasetReader(foreign)
    with pytest.raises(DatasetFormatError, match="no known dataset format"):
        detect_format(foreign)
    assert detect_format(future) is PAIR_FORMAT
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    with pytest.raises(ValueError, match="not an MCAP file"):
        DatasetReader(text)
    with pytest.raises(ValueError, match="does not exist"):
        DatasetReader(tmp_path / "missing.mcap")
    assert not check_dataset(text).ok


def version_1_format():
    """The pair format as version 1 wrote it: its message table without the fields version 2 added."""
    from relsim.schema import _FIELDS, build_messages

    def older(name):
        return name.replace("relsim.v2", "relsim.v1") if name else name

    added = {("Effect", "outcome"), ("PairScene", "placement")}
    fields = {
        message: [(f, n, t, older(m), r) for f, n, t, m, r in rows if (message, f) not in added]
        for message, rows in _FIELDS.items()
    }
    classes = build_messages("relsim/v1/pair_scene.proto", "relsim.v1", fields, (Pose_pb2, Vector3_pb2))

    def encode(record):  # a version 2 message without its new fields is a version 1 message, byte for byte
        data = classes["PairScene"].FromString(encode_scene(replace(record.scene, placement=""), record.effects))
        return record.scene.index, data.SerializeToString(deterministic=True)

    return replace(PAIR_FORMAT, schema_version=1, message_class=classes["PairScene"], encode=encode)


def test_version_1_files_still_read_but_do_not_resume(tmp_path, push_records):
    path = tmp_path / "old.mcap"
    config = RecordConfig(scenes=4, worlds=4, actions=ActionConfig(release=False))  # version 1 knew pushes only
    synthetic_records = push_records
    writer = DatasetWriter(path, metadata=record_metadata(config, scenes_from=None, device="cpu"), format=version_1_format())
    for scene, effects in synthetic_records[:4]:
        writer.write(SceneRecord(scene, effects))
    writer.close()
    with DatasetReader(path) as reader:
        assert reader.schema_version == 1 and len(reader) == 4
        for index, (scene, effects) in enumerate(synthetic_records[:4]):
            record = reader[index]
            assert record.scene.placement == "" and all(e.outcome == "" for e in record.effects)
            assert_same(record, replace(scene, placement=""), effects)
    assert check_dataset(path).ok
    with pytest.raises(ValueError, match="written with schema version 1, and this version writes 2"):
        _recover(path, PAIR_FORMAT, record_metadata(config, scenes_from=None, device="cpu"))


def test_the_writer_refuses_to_overwrite(tmp_path, synthetic_records):
    path = tmp_path / "pairs.mcap"
    write(path, synthetic_records[:2])
    with pytest.raises(ValueError, match="exists"):
        write(path, synthetic_records[:2])
    with pytest.raises(ValueError, match="cannot write"):
        write(tmp_path / "no" / "such" / "dir.mcap", synthetic_records[:2])


def _batch_output(batch):
    """A batch's stand-in output: its scene indices encoded, and one counter."""
    return [(i, bytes([i])) for i in batch], {"batches": 1}


def test_batches_in_a_shared_pool_run_a_window_at_a_time_and_a_stopped_run_drops_its_queue():
    import concurrent.futures
    import threading
    import time

    from relsim.batches import run_batches

    todo = [range(i, i + 1) for i in range(12)]
    gate, calls = threading.Event(), []

    def held_briefly(batch):
        time.sleep(0.01)
        return _batch_output(batch)

    def held(batch):
        calls.append(batch.start)
        if batch.start:  # all but the first wait until the run has been stopped
            gate.wait(30)
        return _batch_output(batch)

    class Counted(concurrent.futures.ThreadPoolExecutor):
        """Records the most batches submitted and not yet done at once."""

        outstanding, most = 0, 0

        def submit(self, *args, **kwargs):
            future = super().submit(*args, **kwargs)
            with lock:
                Counted.outstanding += 1
                Counted.most = max(Counted.most, Counted.outstanding)
            future.add_done_callback(lambda _: done())
            return future

    lock = threading.Lock()

    def done():
        with lock:
            Counted.outstanding -= 1

    with Counted(2) as pool:
        outputs = list(run_batches(held_briefly, todo, workers=2, pool=pool))
        assert sorted(o[0][0][0] for o in outputs) == list(range(12)) and Counted.most == 4  # 2 x workers
        with pytest.raises(ValueError, match="pool or an initializer"):
            next(run_batches(_batch_output, todo, workers=2, pool=pool, initializer=print))
        results = run_batches(held, todo, workers=2, pool=pool)  # a window of 4 submitted: batches 0 to 3
        assert next(results)[0] == [(0, bytes([0]))]
        results.close()  # stopped: what still waits in the queue (batch 3 at least) is cancelled
        gate.set()
        assert len(list(run_batches(_batch_output, todo[:3], workers=2, pool=pool))) == 3  # the pool goes on
    assert 3 not in calls and len(calls) <= 3
