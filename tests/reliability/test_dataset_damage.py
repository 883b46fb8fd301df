"""Damaged and unfinished dataset files: every change is detected or harmless, never silently wrong data;
what is lost is said everywhere with the same counts, and ``--resume`` restores the original bytes."""

import struct

import numpy as np
import pytest
from mcap.writer import Writer

from relsim.batches import _identity_mismatch
from relsim.cli import main
from relsim.datasets.check import check_dataset
from relsim.datasets.format import DIGEST_FIELD, PAIR_FORMAT, DatasetDamagedError, DatasetRecoveredWarning
from relsim.datasets.reader import DatasetReader
from relsim.datasets.scan import MAGIC

FLIPS = 160  # random bits over the whole file, besides one in each record's opcode and length


def record_starts(data: bytes) -> list[int]:
    """Offsets of the top-level records of an intact MCAP file (between the two magics)."""
    starts, position = [], len(MAGIC)
    while position < len(data) - len(MAGIC):
        starts.append(position)
        position += 9 + struct.unpack_from("<Q", data, position + 1)[0]
    return starts


def assert_never_silently_wrong(path, reference, quiet_reader) -> str:
    """ "refused", "detected" or "harmless"; fails if any scene or the metadata read differs from what
    was written, if a scene vanished without being listed as lost, or if the counts disagree."""
    try:
        reader = quiet_reader(path)
    except ValueError as error:
        assert str(error)
        return "refused"
    with reader:
        assert reader.metadata == {**reference.metadata, "schema_version": "2"}
        scenes = dict(reader.iter_raw())
        assert list(scenes) == reader.indices and len(scenes) == len(reader)
        assert all(data == reference.encoded[index] for index, data in scenes.items())
        lost = set(reference.encoded) - set(scenes)
        assert lost <= {index for part in reader.damaged for index in part.scenes}
        assert reader.recovered or not lost
        recovered = reader.recovered
    report = check_dataset(path)
    assert report.scenes == len(scenes) and report.ok == (not recovered)
    return "detected" if recovered else "harmless"


def test_every_bit_flip_is_detected_or_harmless_and_resume_repairs_it(tmp_path, reference, quiet_reader):
    data = reference.data
    rng = np.random.default_rng(2024)
    bits = list(rng.choice(len(data) * 8, size=FLIPS, replace=False))
    # The fields that steer parsing: each record's opcode and length, and the closing magic.
    bits += [8 * (start + int(rng.integers(0, 9))) + int(rng.integers(0, 8)) for start in record_starts(data)]
    bits += [8 * (len(data) - 1 - int(rng.integers(0, 8))) + int(rng.integers(0, 8))]
    path = tmp_path / "flipped.mcap"
    outcomes = {}
    for number, bit in enumerate(bits):
        flipped = bytearray(data)
        flipped[bit // 8] ^= 1 << (bit % 8)
        path.write_bytes(bytes(flipped))
        outcomes[bit] = assert_never_silently_wrong(path, reference, quiet_reader)
        if outcomes[bit] != "harmless" or number % 8 == 0:
            reference.write(path, resume=True)  # keeps the intact scenes, computes the lost ones again
            assert path.read_bytes() == data, f"bit {bit}"
    kinds = list(outcomes.values())
    print({kind: kinds.count(kind) for kind in set(kinds)})
    assert "refused" not in kinds  # three metadata copies, a damaged magic read on: no single flip makes a file unreadable
    assert kinds.count("detected") > len(kinds) / 2, kinds  # most bits are checked (chunk CRCs, digests, summary CRC)


def test_truncation_at_every_record_boundary_reads_a_prefix_and_resumes_to_the_same_bytes(tmp_path, reference, quiet_reader):
    data = reference.data
    path = tmp_path / "cut.mcap"
    cuts = sorted({0, 3, *record_starts(data), len(data) - 8, len(data) - 1, *(s + 20 for s in record_starts(data))})
    for cut in cuts:
        path.write_bytes(data[:cut])
        count = 0
        try:
            reader = quiet_reader(path)
        except ValueError as error:  # cut before the first metadata copy: nothing to read yet
            assert "not an MCAP file" in str(error) or "no 'relsim' metadata record" in str(error), cut
        else:
            with reader:
                count = len(reader)
                assert reader.indices == list(range(count))  # an intact prefix
                assert all(raw == reference.encoded[i] for i, raw in reader.iter_raw())
                assert reader.recovered and reader.damaged[-1].scenes == range(count, 12), cut
            report = check_dataset(path)
            assert not report.ok and report.scenes == count and report.intact_bytes <= cut
        result = reference.write(path, resume=True)
        assert path.read_bytes() == data and result.computed == 12 - count, cut


def test_damaged_metadata_copies_yield_to_an_intact_one_and_all_damaged_are_refused(tmp_path, reference, quiet_reader):
    data = bytearray(reference.data)
    copies = [i for i in range(len(data)) if data.startswith(DIGEST_FIELD.encode(), i)]
    assert len(copies) == 3 and copies[1] - copies[0] > 4096  # apart: behind the first chunk
    path = tmp_path / "meta.mcap"
    for spared in range(3):
        damaged = data.copy()
        for number, copy in enumerate(copies):
            if number != spared:
                damaged[copy + 40] ^= 0x01  # inside that copy's digest
        path.write_bytes(bytes(damaged))
        with pytest.warns(DatasetRecoveredWarning, match="metadata record is damaged"):
            reader = DatasetReader(path)
        with reader:
            assert len(reader) == 12 and reader.metadata["config"] == reference.metadata["config"]
            assert [p.scenes for p in reader.damaged] == [range(0), range(0)]
    for copy in copies:
        data[copy + 40] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetDamagedError, match="every copy of its 'relsim' metadata record is damaged"):
        DatasetReader(path)
    assert "every copy" in check_dataset(path).problems[0]


def test_a_zeroed_stretch_over_the_start_keeps_a_file_readable_and_resumable(tmp_path, reference, quiet_reader):
    """Once 4 KiB of zeros at byte 1024 took both metadata copies (then side by side) and the whole file."""
    path = tmp_path / "zeroed.mcap"
    for data in (reference.data, reference.data[: record_starts(reference.data)[-6]]):  # finished, unfinished
        zeroed = bytearray(data)
        zeroed[1024 : 1024 + 4096] = bytes(4096)
        path.write_bytes(bytes(zeroed))
        with quiet_reader(path) as reader:
            assert reader.metadata == {**reference.metadata, "schema_version": "2"}
            assert all(raw == reference.encoded[i] for i, raw in reader.iter_raw()) and len(reader) >= 6
        reference.write(path, resume=True)
        assert path.read_bytes() == reference.data


def test_garbage_appended_and_a_zeroed_chunk_start_agree_in_reader_info_and_check(tmp_path, reference, quiet_reader, capsys):
    path = tmp_path / "garbage.mcap"
    path.write_bytes(reference.data + b"\x00garbage" * 100)
    with quiet_reader(path) as reader:
        assert len(reader) == 12 and reader.recovered and "follow the end of the MCAP file" in reader.damaged[0].reason
    report = check_dataset(path)
    assert not report.ok and report.scenes == 12
    # 4 KiB zeroed from the start of the first chunk (it held scenes 0..2): said by every path, counts equal.
    first_chunk = next(s for s in record_starts(reference.data) if reference.data[s] == 0x06)
    zeroed = bytearray(reference.data)
    zeroed[first_chunk : first_chunk + 4096] = bytes(4096)
    path.write_bytes(bytes(zeroed))
    with quiet_reader(path) as reader:
        assert len(reader) == len(list(reader)) == len(reader.indices) < 12
        lost = sorted(set(range(12)) - set(reader.indices))
        assert [i for part in reader.damaged for i in part.scenes] == lost and lost[0] == 0
        with pytest.raises(DatasetDamagedError, match="lost in a damaged part"):
            reader.scene(0)
    report = check_dataset(path)
    assert not report.ok and report.scenes == 12 - len(lost)
    assert main(["info", str(path)]) == 0
    captured = capsys.readouterr()
    assert f"scenes: {12 - len(lost)} of 12 ({len(lost)} lost to damage)" in captured.out
    assert "relsim: warning:" in captured.err and "damaged" in captured.err
    assert main(["check", str(path)]) == 1
    assert f"{12 - len(lost)} of 12 scenes intact (intact up to byte {first_chunk:,}" in capsys.readouterr().out


def test_check_messages_for_unfinished_files_and_out_of_range_indices(tmp_path, reference, capsys):
    path = tmp_path / "unfinished.mcap"
    starts = record_starts(reference.data)
    path.write_bytes(reference.data[: starts[8]])  # a few chunks, no summary
    assert main(["check", str(path)]) == 1
    out = capsys.readouterr().out
    assert "first 0 of" not in out and "writer did not finish" in out
    outside = tmp_path / "outside.mcap"
    extra = {**reference.encoded, 12: reference.encoded[0]}  # one scene more than the config's 12
    from relsim.datasets.writer import DatasetWriter

    with DatasetWriter(outside, metadata=reference.metadata) as writer:
        for index, data in extra.items():
            writer.write_encoded(index, data)
    report = check_dataset(outside)
    assert not report.ok and any("outside the config's 0..11: 12" in p for p in report.problems)
    assert main(["check", str(outside)]) == 1 and "OK" not in capsys.readouterr().out


def test_an_unchunked_mcap_file_reads_all_its_scenes(tmp_path, reference):
    """A valid MCAP file of another writer without chunks (so without CRCs): read, not reported empty."""
    from mcap_protobuf.schema import build_file_descriptor_set

    from relsim.datasets.format import metadata_digest

    path = tmp_path / "unchunked.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, use_chunking=False)
        writer.start()
        descriptor = build_file_descriptor_set(PAIR_FORMAT.message_class).SerializeToString()
        schema = writer.register_schema(PAIR_FORMAT.message_name, "protobuf", descriptor)
        channel = writer.register_channel(PAIR_FORMAT.topic, "protobuf", schema)
        fields = {**reference.metadata, "schema_version": "2"}
        writer.add_metadata("relsim", {**fields, DIGEST_FIELD: metadata_digest("relsim", fields)})
        for index, data in reference.encoded.items():
            writer.add_message(channel, log_time=index * 10**9, data=data, publish_time=index * 10**9)
        writer.finish()
    with DatasetReader(path) as reader:
        assert len(reader) == 12 and dict(reader.iter_raw()) == reference.encoded
    assert check_dataset(path).ok


def test_the_resume_refusal_names_the_differing_settings():
    ours = {"config": '{"actions": {"magnitude_range": [0.05, 0.2]}, "seed": 1}', "scenes_from_sha256": ""}
    theirs = {"config": '{"actions": {"magnitude_range": [0.05, 0.2]}, "seed": 0}', "scenes_from_sha256": ""}
    message = _identity_mismatch("x.mcap", theirs, ours)
    assert "seed is 0 in the file, 1 now" in message and "actions" not in message
    assert _identity_mismatch("x.mcap", ours, dict(ours)) is None


def test_a_damaged_chunk_index_in_the_summary_loses_no_scene_and_is_reported(tmp_path, reference, quiet_reader):
    """Once a flipped start time in the summary's chunk index made len() 12 while reader[4] raised KeyError."""
    data = bytearray(reference.data)
    chunk_index = [s for s in record_starts(reference.data) if reference.data[s] == 0x08][1]  # the second chunk's
    data[chunk_index + 9 + 4] ^= 0x10  # its message_start_time
    path = tmp_path / "index.mcap"
    path.write_bytes(bytes(data))
    with quiet_reader(path) as reader:
        assert len(reader) == 12 and [r.scene.index for r in reader] == list(range(12)) and reader[4].scene.index == 4
        assert reader.recovered and "summary is damaged" in reader.damaged[0].reason
    assert not check_dataset(path).ok
    reference.write(path, resume=True)
    assert path.read_bytes() == reference.data
