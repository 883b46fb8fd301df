"""Recording: determinism, crash safety and resume, explicit scene specs, the command line."""

import dataclasses
import json
import subprocess
import sys
import time
import warnings

import pytest

from relsim import ActionConfig, PhysicsConfig, RecordConfig, SceneConfig, sample_scene
from relsim.cli import main
from relsim.datasets.check import check_dataset
from relsim.datasets.format import DatasetRecoveredWarning
from relsim.datasets.reader import DatasetReader
from relsim.record import record
from relsim.scenes import scene_to_spec

# Short episodes keep these tests quick; the physics tests use the paper's settings.
FAST = PhysicsConfig(move_time=0.1, hold_time=0.1)
FAST_FLAGS = ["--no-adaptive", "--move-time", "0.1", "--hold-time", "0.1", "--no-progress"]


def fast_config(scenes, worlds, seed=0):
    return RecordConfig(scenes=scenes, seed=seed, worlds=worlds, actions=ActionConfig(adaptive=False), physics=FAST)


def raw_scenes(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetRecoveredWarning)
        with DatasetReader(path) as reader:
            return dict(reader.iter_raw())


def test_same_seed_same_file_and_resume_of_a_complete_file(tmp_path):
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    result = record(first, fast_config(3, 2), workers=1)
    record(second, fast_config(3, 2), workers=1)
    assert first.read_bytes() == second.read_bytes()
    assert result.scenes == result.simulated == 3 and result.actions == 3 * (18 + 1)  # 18 pushes and the release
    resume_result = record(first, fast_config(3, 2), workers=1, resume=True)
    assert resume_result.simulated == 0 and raw_scenes(first) == raw_scenes(second)
    other = tmp_path / "c.mcap"
    record(other, fast_config(3, 2, seed=1), workers=1)
    assert raw_scenes(other) != raw_scenes(first)
    with pytest.raises(ValueError, match="different settings"):
        record(first, fast_config(3, 2, seed=1), workers=1, resume=True)
    assert check_dataset(first).ok


def test_kill_9_then_resume_gives_the_uninterrupted_dataset(tmp_path):
    out, reference = tmp_path / "killed.mcap", tmp_path / "reference.mcap"
    # One scene a batch, and enough of them that the kill lands mid-file: a fast machine writes a
    # scene in a few tens of milliseconds, several of them between two polls.
    scenes = 20
    command = [
        sys.executable,
        "-m",
        "relsim",
        "record",
        str(out),
        "--scenes",
        str(scenes),
        "--worlds",
        "1",
        "--workers",
        "1",
        *FAST_FLAGS,
    ]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None:
        try:
            if len(raw_scenes(out)) >= 2:
                break
        except ValueError:  # not created yet
            pass
        time.sleep(0.05)
    assert process.poll() is None, process.stderr.read().decode()
    process.kill()  # SIGKILL: no cleanup runs
    process.wait()
    process.stderr.close()
    intact = raw_scenes(out)
    assert 2 <= len(intact) < scenes
    assert not check_dataset(out).ok
    resumed = subprocess.run([*command, "--resume"], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert f"{scenes - len(intact)} simulated, {len(intact)} kept" in resumed.stdout
    with DatasetReader(out) as reader:
        config = RecordConfig.from_dict(reader.config)
    record(reference, config, workers=1)
    assert raw_scenes(out) == raw_scenes(reference)
    assert check_dataset(out).ok and not list(tmp_path.glob("*.resume*"))


def test_parallel_workers_write_the_same_dataset(tmp_path):
    one, two = tmp_path / "one.mcap", tmp_path / "two.mcap"
    record(one, fast_config(4, 1), workers=1)
    record(two, fast_config(4, 1), workers=2)
    assert one.read_bytes() == two.read_bytes()


def test_the_gpu_pipeline_writes_the_bytes_of_the_plain_recording(tmp_path):
    """The pipeline (this process steps, workers sample, compute the effects of batches cut into parts and
    encode) is what CUDA runs; on the CPU it must write the plain path's bytes, sampled or explicit."""
    config = dataclasses.replace(fast_config(5, 3), trajectories=True)  # batches of 3 and 2 worlds, cut in 2
    plain, piped = tmp_path / "plain.mcap", tmp_path / "piped.mcap"
    record(plain, config, workers=1, pipeline=False)
    result = record(piped, config, workers=2, pipeline=True)
    assert piped.read_bytes() == plain.read_bytes()
    assert result.phases["step"] > 0 and result.phases["sample"] > 0 and result.phases["encode"] > 0
    explicit = [sample_scene(i, seed=4, scene=SceneConfig(), actions=config.actions) for i in range(3)]
    config = dataclasses.replace(config, scenes=3)
    record(plain, config, workers=1, pipeline=False, scenes=explicit, scenes_from="x", force=True)
    record(piped, config, workers=3, pipeline=True, scenes=explicit, scenes_from="x", force=True)
    assert piped.read_bytes() == plain.read_bytes()


def test_the_gpu_pipeline_with_padded_batches_writes_the_same_bytes(tmp_path, monkeypatch):
    """On CUDA the pipeline steps the last, smaller batch in the kept model (padding); forced on the CPU,
    the file must still be the plain path's, byte for byte, and the run must build one model only."""
    import relsim.record

    built = []

    class Padding(relsim.record.PairSimulator):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **{**kwargs, "pad": True})
            built.append(self)

    config = fast_config(5, 3)  # batches of 3 and 2 worlds
    plain, piped = tmp_path / "plain.mcap", tmp_path / "piped.mcap"
    record(plain, config, workers=1, pipeline=False)
    monkeypatch.setattr(relsim.record, "PairSimulator", Padding)
    record(piped, config, workers=2, pipeline=True)
    assert piped.read_bytes() == plain.read_bytes()
    assert [list(simulator._reusable) for simulator in built] == [[3]]


def test_scenes_from_a_spec_file(tmp_path, capsys):
    actions = ActionConfig(adaptive=False)
    scenes = [sample_scene(i, seed=9, scene=SceneConfig(), actions=actions) for i in range(2)]
    specs = tmp_path / "specs.jsonl"
    specs.write_text("\n".join(json.dumps(scene_to_spec(s)) for s in scenes))
    out = tmp_path / "specs.mcap"
    assert main(["record", str(out), "--scenes-from", str(specs), "--worlds", "2", *FAST_FLAGS]) == 0
    assert "2 scenes" in capsys.readouterr().out
    with DatasetReader(out) as reader:
        assert len(reader) == 2
        for record_, scene in zip(reader, scenes, strict=True):
            assert record_.scene.referrant.shape.to_spec() == scene.referrant.shape.to_spec()
            assert [a.magnitude for a in record_.scene.actions] == [a.magnitude for a in scene.actions]
        assert reader.metadata["scenes_from_sha256"]


def test_a_saved_config_records_the_same_file(tmp_path, capsys):
    first, second, third = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    assert main(["record", str(first), "--scenes", "2", "--seed", "4", "--trajectories", "--workers", "1", *FAST_FLAGS]) == 0
    saved = tmp_path / "saved" / "config.json"
    assert main(["info", str(first), "--config-out", str(saved)]) == 0 and saved.is_file()
    capsys.readouterr()
    assert main(["record", str(second), "--config", str(saved), "--workers", "1", "--no-progress"]) == 0
    assert second.read_bytes() == first.read_bytes()
    assert (
        main(["record", str(third), "--config", str(saved), "--seed", "5", "--workers", "1", "--no-progress"]) == 0
    )  # a flag overrides it
    with DatasetReader(first) as a, DatasetReader(third) as c:
        assert c.config == {**a.config, "seed": 5}
    capsys.readouterr()
    data = json.loads(saved.read_text())
    for edit, message in (
        (lambda d: d.pop("worlds"), "missing key worlds"),
        (lambda d: d["physics"].update(spring=1), "unknown key physics.spring"),
        (lambda d: d.update(scenes="2"), "scenes must be an integer"),
        (lambda d: d["physics"].update(dt=2.0), "physics.dt (2.0 s) is too large"),
    ):
        bad = json.loads(json.dumps(data))
        edit(bad)
        saved.write_text(json.dumps(bad))
        assert main(["record", str(tmp_path / "d.mcap"), "--config", str(saved), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"relsim: error: --config {saved}: ") and message in err and err.count("\n") == 1, err
    saved.write_text("{not json")
    assert main(["record", str(tmp_path / "d.mcap"), "--config", str(saved)]) == 2
    assert "not a JSON file" in capsys.readouterr().err
    assert not (tmp_path / "d.mcap").exists()


def test_command_line_errors_are_clear(tmp_path, capsys):
    out = tmp_path / "x.mcap"
    record(out, fast_config(1, 1), workers=1)
    assert main(["record", str(out), "--scenes", "1", *FAST_FLAGS]) == 2
    assert "exists; pass --resume" in capsys.readouterr().err
    assert main(["record", str(tmp_path / "no" / "x.mcap"), "--scenes", "1", *FAST_FLAGS]) == 0  # the folder is made
    assert (tmp_path / "no" / "x.mcap").is_file()
    capsys.readouterr()
    assert main(["record", str(tmp_path / "y.mcap"), "--device", "cuda:0", *FAST_FLAGS]) == 2
    assert "CUDA is not available" in capsys.readouterr().err
    assert main(["record", str(tmp_path / "y.mcap"), "--scenes-from", str(tmp_path / "none.jsonl")]) == 2
    assert "cannot read scene specs" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["record", str(tmp_path / "y.mcap"), "--scenes", "0"])
    assert exit_info.value.code == 2 and "must be >= 1" in capsys.readouterr().err
    assert main(["info", str(tmp_path / "missing.mcap")]) == 2
    notes = tmp_path / "notes.mcap"
    notes.write_text("not mcap")
    assert main(["info", str(notes)]) == 2 and "not an MCAP file" in capsys.readouterr().err
    # check refuses a file that is not MCAP at all as info does, in the same one line: it is not damage.
    for foreign in (notes, tmp_path / "empty.mcap"):
        foreign.touch()
        assert main(["info", str(foreign)]) == 2
        refused = capsys.readouterr().err
        assert main(["check", str(foreign)]) == 2
        printed, err = capsys.readouterr()
        assert err == refused == f"relsim: error: {foreign} is not an MCAP file (bad magic)\n" and printed == ""
    assert main(["check", str(out)]) == 0 and "OK, 1 of 1" in capsys.readouterr().out
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "schema: relsim.v2.PairScene (version 2)" in text and "contact" in text
    result = subprocess.run([sys.executable, "-m", "relsim", "record", str(out), "--seed", "-3"], capture_output=True, text=True)
    assert result.returncode == 2 and "Traceback" not in result.stderr
