"""Impossible or malformed input is refused with one line naming the file, line and field (or the flag),
before anything is computed; no command leaves a traceback or a changed file."""

import json

import pytest

from relembed.cli import main as relembed
from relembed.config import TrainConfig
from relsim.cli import main as relsim
from relsim.datasets.writer import DatasetWriter

FAST_FLAGS = ["--no-adaptive", "--move-time", "0.1", "--hold-time", "0.1", "--no-progress"]
GOOD = {
    "anchor": {"shape": {"kind": "cuboid", "size": [0.1, 0.1, 0.1]}},
    "referrant": {"shape": {"kind": "sphere", "radius": 0.03}, "position": [0.2, 0, 0]},
    "fixed_magnitude": 0.1,
}
SPECS = {
    "nan magnitude": ({**GOOD, "fixed_magnitude": float("nan")}, "fixed_magnitude must be finite"),
    "infinite magnitude": ({**GOOD, "actions": [{"direction": [1, 0, 0], "magnitude": float("inf")}]}, "action 0: magnitude"),
    "huge magnitude": ({**GOOD, "fixed_magnitude": 1e6}, "<= 1.0 m"),
    "huge anchor": ({**GOOD, "anchor": {"shape": {"kind": "cuboid", "size": [1e6, 0.1, 0.1]}}}, "anchor.shape"),
    "tiny referrant": ({**GOOD, "referrant": {**GOOD["referrant"], "shape": {"kind": "sphere", "radius": 1e-4}}}, "0.01..1.0 m"),
    "far anchor": ({**GOOD, "anchor": {**GOOD["anchor"], "position": [1e6, 0, 0]}}, "anchor.position"),
    "far referrant": ({**GOOD, "referrant": {**GOOD["referrant"], "position": [0.9, 0, 0]}}, "beyond the pair grid's 0.5 m"),
    "overlap": ({**GOOD, "referrant": {**GOOD["referrant"], "position": [0.05, 0, 0]}}, "overlaps the anchor"),
    "turned overlap": (
        {
            **GOOD,
            "anchor": {**GOOD["anchor"], "rotation": [[1, 0, 0], [0, 0, -1], [0, 1, 0]]},
            "referrant": {**GOOD["referrant"], "position": [0.06, 0, 0]},
        },
        "overlaps the anchor",
    ),
    "a list": ([1, 2, 3], "must be a JSON object, got list"),
    "a number": (42, "must be a JSON object, got int"),
    "bad actions": ({**GOOD, "actions": 5}, "actions must be a non-empty list"),
    "bad yaw": ({**GOOD, "referrant": {**GOOD["referrant"], "yaw": "north"}}, "referrant: yaw must be a finite number"),
}


@pytest.mark.parametrize("case", sorted(SPECS))
def test_impossible_scene_specs_are_refused_naming_line_and_field(tmp_path, capsys, case):
    spec, expected = SPECS[case]
    path = tmp_path / "specs.jsonl"
    path.write_text(json.dumps(GOOD) + "\n" + json.dumps(spec) + "\n")  # json writes NaN and Infinity, as users do
    out = tmp_path / "out.mcap"
    assert relsim(["record", str(out), "--scenes-from", str(path), *FAST_FLAGS]) == 2
    error = capsys.readouterr().err
    assert f"{path}:2: " in error and expected in error and "Traceback" not in error
    assert not out.exists()


def test_impossible_record_flags_are_refused(tmp_path, capsys):
    out = tmp_path / "out.mcap"
    assert relsim(["record", str(out), "--dt", "2", *FAST_FLAGS]) == 2  # no step at all in a 0.1 s motion
    error = capsys.readouterr().err
    assert "physics.dt (2.0 s) is too large" in error and "--dt" in error
    assert relsim(["record", str(out), "--dt", "1e-7", *FAST_FLAGS]) == 2
    assert "too small" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        relsim(["record", str(out), "--scenes", str(10**15)])  # was a MemoryError
    assert "must be <= 1000000000" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        relsim(["record", str(out), "--worlds", str(10**9)])
    assert "must be <=" in capsys.readouterr().err
    assert not out.exists()


def test_metadata_without_its_fields_is_a_message(tmp_path, capsys):
    path = tmp_path / "bare.mcap"
    DatasetWriter(path, metadata={"writer": "someone"}).close()
    assert relsim(["info", str(path)]) == 2
    assert "its metadata record lacks the field 'config'" in capsys.readouterr().err
    assert relsim(["check", str(path)]) == 1


@pytest.mark.parametrize("grid", [8, 32])
def test_a_grid_too_small_for_the_model_is_refused_at_once(grid, capsys, tmp_path):
    with pytest.raises(ValueError, match=f"grid {grid} is too small for the small model: .* grid >= 35"):
        TrainConfig(model="small", grid=grid)
    command = ["train", "--data", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "run"), "--preset", "cpu-small"]
    assert relembed([*command, "--grid", str(grid)]) == 2
    assert "too small for the small model" in capsys.readouterr().err
    TrainConfig(model="resnet10", grid=grid)  # padding and adaptive pooling: any grid


def test_output_paths_are_checked_before_anything_is_computed(tmp_path, capsys):
    missing = tmp_path / "no" / "such"
    checkpoint = tmp_path / "none.pt"  # never read: the output is refused first
    data = tmp_path / "none.mcap"
    a_file = tmp_path / "run"
    a_file.write_text("not a folder")
    assert relembed(["embed", "--checkpoint", str(checkpoint), "--data", str(data), "--out", str(a_file / "e.npz")]) == 2
    assert "--out: " in (error := capsys.readouterr().err) and "is a file" in error
    # A missing folder is made when the embeddings are written: not for a run refused before.
    assert relembed(["embed", "--checkpoint", str(checkpoint), "--data", str(data), "--out", str(missing / "e.npz")]) == 2
    assert "none.pt does not exist" in capsys.readouterr().err and not missing.parent.exists()
    # So for eval's --json (made in test_checkpoints), which is refused, like --out, where it cannot be.
    assert relembed(["eval", "--checkpoint", str(checkpoint), "--data", str(data), "--json", str(missing / "e.json")]) == 2
    assert "none.pt does not exist" in capsys.readouterr().err and not missing.parent.exists()
    assert relembed(["eval", "--checkpoint", str(checkpoint), "--data", str(data), "--json", str(a_file / "e.json")]) == 2
    assert f"--json: {a_file} is a file, not a folder" in capsys.readouterr().err
    assert relembed(["eval", "--checkpoint", str(checkpoint), "--data", str(data), "--json", str(tmp_path)]) == 2
    assert f"--json: {tmp_path} is a folder; give a file" in capsys.readouterr().err
    assert relembed(["train", "--data", str(data), "--out", str(a_file), "--preset", "cpu-small"]) == 2
    assert "--out: " in (error := capsys.readouterr().err) and "is a file, not a folder" in error
    assert relembed(["train", "--data", str(data), "--out", str(a_file / "sub"), "--preset", "cpu-small"]) == 2
    assert "is a file" in capsys.readouterr().err
    assert a_file.read_text() == "not a folder"
