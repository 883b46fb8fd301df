"""Bad input: a clear one-line message and exit code 2, and no output file left behind."""

import json
from pathlib import Path

import pytest
from mcap.writer import Writer

from relsim.datasets.reader import DatasetReader
from relsim.datasets.writer import DatasetWriter
from relviz.detect import detect
from relviz.selection import parse_selection
from relvox.options import config_flags

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relviz-data")


def _error(result):
    code, _, err = result
    assert code == 2 and err.startswith("relviz: error: ") and err.count("\n") == 1, err
    return err


def _mcap_with_metadata(path, name):
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="test")
        writer.add_metadata(name, {"schema_version": "1"})
        writer.finish()
    return path


@pytest.fixture(scope="module")
def chunked(pairs, tmp_path_factory):
    """The fixture's scenes rewritten one chunk per scene (so that a truncation keeps a prefix)."""
    path = tmp_path_factory.mktemp("chunked") / "chunked.mcap"
    with DatasetReader(pairs) as reader:
        metadata = {k: v for k, v in reader.metadata.items() if k != "schema_version"}
        records = list(reader.iter_raw())
    with DatasetWriter(path, metadata=metadata) as writer:
        for index, data in records:
            writer.write_encoded(index, data)
            writer.sync()
    return path


def test_missing_empty_and_unknown_files(tmp_path, relviz):
    out = tmp_path / "out.rrd"
    assert "does not exist" in _error(relviz("replay", tmp_path / "nothing.mcap", "--save", out))
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert "is empty" in _error(relviz("replay", tmp_path / "empty.mcap", "--save", out))
    (tmp_path / "noise.bin").write_bytes(b"\x01\x02 not a known file")
    assert "not a file relviz knows" in _error(relviz("replay", tmp_path / "noise.bin", "--save", out))
    foreign = _mcap_with_metadata(tmp_path / "foreign.mcap", "somebody-else")
    assert "not one of this workspace's" in _error(relviz("replay", foreign, "--save", out))
    (tmp_path / "plain.json").write_text(json.dumps({"hello": 1}))
    assert "JSON but not a file relviz knows" in _error(relviz("replay", tmp_path / "plain.json", "--save", out))
    (tmp_path / "specs.jsonl").write_text(json.dumps({"anchor": {}, "referrant": {}}) + "\n")
    assert "scene specs" in _error(relviz("replay", tmp_path / "specs.jsonl", "--save", out))
    assert not out.exists() and not list(tmp_path.glob("*.tmp"))


def test_damaged_datasets_are_refused_unless_asked(chunked, tmp_path, relviz):
    damaged = tmp_path / "damaged.mcap"
    data = chunked.read_bytes()
    damaged.write_bytes(data[: int(len(data) * 0.8)])  # cut in a chunk near the end: no summary, a prefix intact
    out = tmp_path / "out.rrd"
    err = _error(relviz("replay", damaged, "--save", out, "--no-progress"))
    assert "damaged or incomplete" in err and "--allow-damaged" in err and "relsim check" in err
    assert not out.exists()
    code, text, _ = relviz("replay", damaged, "--allow-damaged", "--save", out, "--no-progress")
    assert code == 0 and out.exists() and "warning" in text
    with pytest.warns(UserWarning), DatasetReader(damaged) as reader:
        intact = len(reader)
    assert 0 < intact < 6 and f"{intact} scenes" in text


def test_empty_and_malformed_selections(pairs, tmp_path, relviz):
    out = tmp_path / "out.rrd"
    assert "selects none of the scenes" in _error(relviz("replay", pairs, "--scenes", "100:200", "--save", out))
    assert "is not a scene index" in _error(relviz("replay", pairs, "--scenes", "a:b", "--save", out))
    assert "scene indices are >= 0" in _error(relviz("replay", pairs, "--scenes", "-3", "--save", out))
    assert "step must be >= 1" in _error(relviz("replay", pairs, "--scenes", "0:5:0", "--save", out))
    assert "must end in .rrd" in _error(relviz("replay", pairs, "--save", tmp_path / "out.png"))
    (tmp_path / "blocker").write_text("a file where a folder is asked for")
    assert "cannot make the folder" in _error(relviz("replay", pairs, "--save", tmp_path / "blocker" / "out.rrd"))
    assert not out.exists()
    # A missing folder is made, as for every other output of the workspace.
    made = tmp_path / "no" / "such" / "out.rrd"
    code, text, _ = relviz("replay", pairs, "--scenes", "0", "--save", made, "--no-progress")
    assert code == 0 and [p.name for p in made.parent.iterdir()] == ["out.rrd"], text


def test_selection_semantics():
    selection = parse_selection("0:4, 10, 20:30:5, 40:")
    assert selection.pick(range(100)) == [0, 1, 2, 3, 10, 20, 25, *range(40, 100)]
    assert parse_selection(":2").pick([5, 1, 0, 1]) == [0, 1]


def test_task_files_and_results_are_recognised_by_their_contents(pairs, tmp_path, relviz):
    out = tmp_path / "out.rrd"
    task = _mcap_with_metadata(tmp_path / "task.bin", "relprecond")  # no scenes; the name does not matter
    assert detect(task).kind == "task"
    assert "selects none of the scenes" in _error(relviz("replay", task, "--save", out))
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"format": "relprecond-eval-1", "predictions": []}))
    assert detect(results).kind == "predictions"
    assert "give the task file it was evaluated on" in _error(relviz("replay", results, "--save", out))
    assert "--predictions goes with the relprecond task dataset" in _error(
        relviz("replay", pairs, "--predictions", results, "--save", out)
    )
    assert "does not exist" in _error(relviz("replay", task, "--predictions", tmp_path / "none.json", "--save", out))
    (tmp_path / "specs.jsonl").write_text(json.dumps({"objects": [], "remove": 0}) + "\n")
    assert "task scene specs" in _error(relviz("replay", tmp_path / "specs.jsonl", "--save", out))
    assert not out.exists()


def test_spawn_without_a_display(pairs, tmp_path, relviz, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert "needs a display" in _error(relviz("replay", pairs, "--spawn", "--scenes", "0"))


def test_one_output_is_required(pairs, relviz):
    with pytest.raises(SystemExit) as exit_:
        relviz("replay", pairs)
    assert exit_.value.code == 2


def test_the_flags_of_screenshot_and_of_the_output_are_their_configs(flags_follow_config, capsys):
    from relviz.cli import _output, build_parser
    from relviz.recording import Output
    from relviz.screenshot import ScreenshotConfig

    parser = build_parser()
    assert flags_follow_config(parser, ["screenshot", "a.rrd", "b.png"], ScreenshotConfig) == [
        "--size",
        "1600x1000",
        "--timeout",
        "120.0",
    ]
    chosen = ["replay", "a.mcap", "--save", "a.rrd"]
    assert _output(parser.parse_args(chosen)) == Output(save=Path("a.rrd"))
    words = ["--web-port", "9090", "--grpc-port", "9876"]
    assert config_flags(Output(save=Path("a.rrd"))) == words
    assert _output(parser.parse_args([*chosen, "--web-port", "8080"])) == Output(save=Path("a.rrd"), web_port=8080)
    for argv, message in (
        (["screenshot", "a.rrd", "b.png", "--size", "10x10"], "argument --size: must be at least 64x64, got 10x10"),
        (["screenshot", "a.rrd", "b.png", "--at", "action"], "argument --at: must be TIMELINE=INTEGER"),
        (["screenshot", "a.rrd", "b.png", "--timeout", "0"], "argument --timeout: must be >= 1"),
        ([*chosen, "--grpc-port", "70000"], "argument --grpc-port: must be <= 65535"),
    ):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
        assert message in capsys.readouterr().err.splitlines()[-1], argv
