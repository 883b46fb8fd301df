"""make-task: determinism whatever the batching, the format's round trip and damage, noise, specs, the CLI."""

import dataclasses
import json
import warnings
from types import SimpleNamespace

import numpy as np
import pytest

import relprecond.make
from relprecond.cli import build_parser, main
from relprecond.config import MakeTaskConfig
from relprecond.make import CUDA_WORKERS, PHASES, TaskDatasetConfig, default_workers, make_task, task_pool
from relprecond.schema import TASK_FORMAT, decode_task_scene, encode_task_scene
from relprecond.tasks import GenerationConfig, Pool, SensingConfig
from relprecond.tasks.common import CUDA_ROUND_CANDIDATES
from relsim.batches import phase_seconds
from relsim.datasets.check import check_dataset
from relsim.datasets.format import DatasetDamagedError, DatasetRecoveredWarning
from relsim.datasets.reader import DatasetReader, detect_format
from relvox import voxelize
from relvox.options import write_config

CONFIG = TaskDatasetConfig(
    "cut",
    (Pool(0, "standard", "train", 3), Pool(1, "standard", "test", 2)),
    GenerationConfig(seed=4, max_attempts=12),
    batch_size=1,
)


@pytest.fixture(scope="module")
def cut_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("tasks") / "cut.mcap"
    make_task(path, CONFIG, workers=1)
    return path


def scenes_of(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetRecoveredWarning)
        with DatasetReader(path, format=TASK_FORMAT) as reader:
            return list(reader)


def test_a_task_file_holds_every_scene_with_its_pool_labels_masks_and_grid(cut_file):
    scenes = scenes_of(cut_file)
    assert [s.index for s in scenes] == list(range(5)) and detect_format(cut_file) is TASK_FORMAT
    assert [(s.count, s.part) for s in scenes] == [(0, "train")] * 3 + [(1, "test")] * 2
    assert sum(s.label for s in scenes[:3]) in (1, 2) and sum(s.label for s in scenes[3:]) == 1  # balanced pools
    for scene in scenes:
        assert [o.label for o in scene.objects][:2] == ["knife", "food"] and len(scene.objects) == 2 + scene.count
        assert scene.masks.shape == (len(scene.objects), 100, 100, 50) and scene.masks[1].any()
        assert scene.channels == ("occupancy", "ids", "knife", "food", "distractor")
        assert scene.scene_grid.shape == (5, 100, 100, 50)
        assert np.array_equal(scene.scene_grid[0].astype(bool), scene.masks.any(axis=0))
        assert np.array_equal(scene.scene_grid[3].astype(bool), scene.masks[1])
        rules = (scene.outcome["edge_contact"], scene.outcome["passes_through"], scene.outcome["stroke_clear"])
        assert scene.label == all(rules) and scene.outcome["settle_displacement"] <= 0.002
        assert scene.sensor["noise_level"] == 1.0 and "stroke" in scene.skill
    assert check_dataset(cut_file, format=TASK_FORMAT).ok


def raw_messages(path):
    with DatasetReader(path, format=TASK_FORMAT) as reader:
        return dict(reader.iter_raw())


def test_a_round_shares_its_candidates_among_the_pending_scenes_and_no_scene_changes(cut_file, tmp_path):
    cuda = GenerationConfig(sensing=SensingConfig(device="cuda:0"))
    assert [cuda.round_width(n) for n in (1, 16, 32, 64)] == [CUDA_ROUND_CANDIDATES, CUDA_ROUND_CANDIDATES // 16, 4, 4]
    assert GenerationConfig().round_width(1) == 1  # none on the CPU unless asked
    assert dataclasses.replace(cuda, round_candidates=0).round_width(1) == 4
    with pytest.raises(ValueError, match="round_candidates"):
        GenerationConfig(round_candidates=-1)
    shared = dataclasses.replace(CONFIG, batch_size=3, generation=dataclasses.replace(CONFIG.generation, round_candidates=20))
    assert "round_candidates" not in shared.identity()["generation"]
    path = tmp_path / "shared.mcap"
    result = make_task(path, shared, workers=2)  # two batches in two processes: the schedule reaches them
    assert raw_messages(path) == raw_messages(cut_file)  # (the chunks differ: one per batch)
    # The first rounds drew 6 attempts of each of the first batch's 3 scenes and 10 of the second's 2,
    # more than one a round draws in all (11 here).
    assert result.counters["candidates"] >= 38
    # Scenes that run out of attempts keep their last settled candidate, whatever the rounds were.
    short = dataclasses.replace(CONFIG, generation=dataclasses.replace(CONFIG.generation, max_attempts=2))
    one, both = tmp_path / "one.mcap", tmp_path / "both.mcap"
    missed = make_task(one, short, workers=1).counters["label_misses"]
    wide = dataclasses.replace(short, generation=dataclasses.replace(short.generation, round_candidates=10))
    assert make_task(both, wide, workers=1).counters["label_misses"] == missed > 0
    assert raw_messages(both) == raw_messages(one)


def test_the_same_seed_gives_the_same_scenes_whatever_the_batch_size(cut_file, tmp_path):
    rebatched = tmp_path / "rebatched.mcap"
    result = make_task(rebatched, dataclasses.replace(CONFIG, batch_size=3), workers=1)
    assert raw_messages(rebatched) == raw_messages(cut_file)  # (the chunks differ: one per batch)
    phases = phase_seconds(result.counters, PHASES)  # where the time went, in this process
    assert all(phases[p] > 0 for p in ("build", "step", "render", "fuse", "encode", "write"))
    assert sum(v for p, v in phases.items() if p != "write") <= result.seconds
    other = tmp_path / "other.mcap"
    seed = dataclasses.replace(CONFIG.generation, seed=5)
    make_task(other, dataclasses.replace(CONFIG, pools=(Pool(0, "standard", "train", 1),), generation=seed), workers=1)
    assert raw_messages(other)[0] != raw_messages(cut_file)[0]


def test_candidates_per_round_change_no_scene_and_files_that_record_them_resume(cut_file, tmp_path, monkeypatch):
    assert CONFIG.generation.candidates_per_round == 1  # the CPU's default
    assert GenerationConfig(sensing=SensingConfig(device="cuda:0")).candidates_per_round == 4
    assert "per_round" not in CONFIG.identity()["generation"]  # not the file's identity, as batch_size
    one = make_task(tmp_path / "one.mcap", CONFIG, workers=1)
    four = dataclasses.replace(CONFIG, generation=dataclasses.replace(CONFIG.generation, per_round=4))
    whole = tmp_path / "four.mcap"
    result = make_task(whole, four, workers=1)
    assert raw_messages(whole) == raw_messages(cut_file) and whole.read_bytes() == cut_file.read_bytes()
    # The batches did run four a round: more candidates drawn (every scene's first round draws four).
    assert result.counters["candidates"] >= 4 * CONFIG.scenes > one.counters["candidates"]
    # A file made before 2026-12-25 records per_round 4 in its config; a resume under today's default
    # continues it (its config kept), and one of other settings is still refused.
    with DatasetReader(cut_file, format=TASK_FORMAT) as reader:
        metadata = dict(reader.metadata)
    config = json.loads(metadata["config"])
    config["generation"]["per_round"] = 4
    recorded = {**metadata, "config": json.dumps(config, sort_keys=True)}
    monkeypatch.setattr(relprecond.make, "task_metadata", lambda *a, **k: recorded)
    old = tmp_path / "old.mcap"
    make_task(old, CONFIG, workers=1)
    monkeypatch.undo()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(old.read_bytes()[: int(0.6 * old.stat().st_size)])
    make_task(cut, CONFIG, workers=1, resume=True)
    assert cut.read_bytes() == old.read_bytes()
    cut.write_bytes(old.read_bytes()[: int(0.6 * old.stat().st_size)])
    other = dataclasses.replace(CONFIG, generation=dataclasses.replace(CONFIG.generation, seed=5))
    with pytest.raises(ValueError, match="different settings"):
        make_task(cut, other, workers=1, resume=True)


def test_round_trip_and_damage(cut_file, tmp_path):
    scene = scenes_of(cut_file)[3]
    index, data = encode_task_scene(scene)
    back = decode_task_scene(data)
    assert index == 3 and encode_task_scene(back)[1] == data
    assert back.objects[0].shape == scene.objects[0].shape and np.array_equal(back.masks, scene.masks)
    with pytest.raises(ValueError, match="damaged task scene record"):
        decode_task_scene(data[: len(data) // 2])
    # A truncated file is read up to the damage, and --resume completes it to the same bytes.
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(cut_file.read_bytes()[: int(0.6 * cut_file.stat().st_size)])
    assert 0 < len(scenes_of(cut)) < 5 and not check_dataset(cut, format=TASK_FORMAT).ok
    result = make_task(cut, CONFIG, workers=1, resume=True)
    assert result.computed < 5 and cut.read_bytes() == cut_file.read_bytes()
    with pytest.raises(ValueError, match="exists; pass --resume"):
        make_task(cut, CONFIG, workers=1)


def test_a_damaged_task_files_warning_names_the_checker_of_task_files(cut_file, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(cut_file.read_bytes()[: int(0.6 * cut_file.stat().st_size)])
    with pytest.warns(DatasetRecoveredWarning, match=f"`relprecond info {cut}` tells more") as caught:
        reader = DatasetReader(cut, format=TASK_FORMAT)
    assert "relsim check" not in str(caught[0].message)
    with reader:
        lost = reader.damaged[0].scenes.start
        with pytest.raises(DatasetDamagedError, match=f"`relprecond info {cut}` lists every damaged part"):
            reader.raw(lost)
    # The command it names reads the file and lists each damaged part; relsim check refuses a task file.
    assert main(["info", str(cut)]) == 0
    out, err = capsys.readouterr()
    assert "[recovered: incomplete or damaged]" in out and f"  damaged: {reader.damaged[0].describe()}" in out
    assert f"`relprecond info {cut}` tells more" in err
    assert check_dataset(cut).foreign is not None  # what the old hint named refuses a task file


def test_the_sensor_is_noisy_at_the_default_level_and_exact_at_level_zero(cut_file):
    scene = scenes_of(cut_file)[0]
    truth = np.stack([voxelize(o, scene.grid) for o in scene.objects])
    quiet = GenerationConfig(sensing=SensingConfig(noise=0.0)).sensing
    noisy = GenerationConfig().sensing
    exact = [quiet.sensor(seed).observe(scene.objects, scene.grid).masks for seed in (1, 2)]
    assert np.array_equal(exact[0], exact[1])  # no noise: the seed changes nothing
    rough = [noisy.sensor(seed).observe(scene.objects, scene.grid).masks for seed in (1, 2)]
    assert not np.array_equal(rough[0], rough[1])
    food = 1

    def iou(a, b):
        return (a & b).sum() / (a | b).sum()

    assert iou(exact[0][food], truth[food]) > iou(rough[0][food], truth[food]) and iou(exact[0][food], truth[food]) > 0.85
    assert not np.array_equal(scene.masks[food], truth[food])  # the stored masks are the noisy ones


def test_explicit_scenes_are_judged_and_bad_specs_name_the_line(tmp_path, capsys):
    specs = tmp_path / "stack.jsonl"
    blocks = [
        {"shape": {"kind": "cuboid", "size": [0.1, 0.05, 0.04]}, "position": [0, 0, 0.02]},
        {"shape": {"kind": "cuboid", "size": [0.08, 0.05, 0.04]}, "position": [0.01, 0, 0.06]},
    ]
    specs.write_text(
        "# a tower of two\n" + json.dumps({"objects": blocks, "remove": 0}) + "\n" + json.dumps({"objects": blocks, "remove": 1})
    )
    out = tmp_path / "stack.mcap"
    assert main(["make-task", "unstack", "--scenes-from", str(specs), "--out", str(out), "--no-progress", "--noise", "0"]) == 0
    scenes = scenes_of(out)
    assert [s.label for s in scenes] == [False, True] and [s.objects[0].label for s in scenes] == ["remove", "block"]
    bad = tmp_path / "bad.jsonl"
    for line, message in (
        ("[1, 2]", "must be a JSON object"),
        (json.dumps({"objects": blocks, "remove": 5}), "line 1: field 'remove' must be an object index in 0..1"),
        (json.dumps({"objects": [], "remove": 0}), "line 1: field 'objects' must be a non-empty list"),
        (json.dumps({"objects": [{**blocks[0], "position": [0, 0, -0.1]}], "remove": 0}), "reaches below the table"),
    ):
        bad.write_text(line + "\n")
        assert main(["make-task", "unstack", "--scenes-from", str(bad), "--out", str(tmp_path / "x.mcap"), "--no-progress"]) == 2
        assert message in capsys.readouterr().err
    # Geometry is judged before physics: one line naming the objects and the fault, at the spec's line.
    tipping = {**blocks[1], "position": [0.075, 0, 0.06]}  # its centre of mass lies beyond the base's edge
    for objects, message in (
        ([blocks[0]], "line 2: a scene needs at least 2 objects"),
        ([blocks[0], {**blocks[1], "position": [0.01, 0, 0.057]}], "line 2: objects[0] and objects[1] overlap by 3.0 mm"),
        (
            [{**blocks[0], "position": [0, 0, 0.1]}, blocks[1]],
            "line 2: objects[1] floats 40.0 mm clear of its nearest support (the table)",
        ),
        (
            [blocks[0], {**blocks[1], "position": [0.3, 0, 0.047]}],
            "line 2: objects[1] floats 27.0 mm clear of its nearest support (the table)",
        ),
        ([blocks[0], tipping], "line 2: the objects do not rest"),
    ):
        bad.write_text("# one scene\n" + json.dumps({"objects": objects, "remove": 0}) + "\n")
        assert main(["make-task", "unstack", "--scenes-from", str(bad), "--out", str(tmp_path / "f.mcap"), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    # A run refused before its first scene leaves no file behind to block the rerun.
    assert not (tmp_path / "f.mcap").exists() and not (tmp_path / "x.mcap").exists()
    assert main(["make-task", "unstack", "--counts", "0", "--out", str(tmp_path / "z.mcap"), "--no-progress"]) == 2
    assert "needs at least 2 blocks" in capsys.readouterr().err and not (tmp_path / "z.mcap").exists()
    # Nor the folders made for it.
    assert main(["make-task", "unstack", "--counts", "0", "--out", str(tmp_path / "a" / "b" / "c.mcap")]) == 2
    assert "needs at least 2 blocks" in capsys.readouterr().err and not (tmp_path / "a").exists()


def test_command_line_info_and_errors(cut_file, tmp_path, capsys):
    assert main(["info", str(cut_file), "--baselines"]) == 0
    text = capsys.readouterr().out
    assert "task: cut; scenes: 5 of 5" in text and "train standard  0 distractors:   3 scenes" in text
    assert "01-2" in text and "not in this file" in text  # the tiny file holds no 2-distractor test pool
    share = text.split("share of each pool's scenes whose label each one-feature rule gives")[1]
    value = float(share.split("train standard  0 distractors: knife edge over the food ")[1].split(",")[0])
    assert "stroke clear" in share.split("train standard  0 distractors:")[1].splitlines()[0]
    assert value == pytest.approx(round(3 * value) / 3, abs=1e-3)  # a share of the pool's 3 scenes
    (tmp_path / "blocker").write_text("a file where a folder is asked for")
    for argv, message in (
        (["make-task", "--out", str(tmp_path / "a.mcap")], "name the task"),
        (["make-task", "cut", "--out", str(tmp_path / "a.mcap")], "give --counts"),
        (
            ["make-task", "cut", "--counts", "7", "--scenes", "1", "--out", str(tmp_path / "a.mcap"), "--no-progress"],
            "0 to 4 distractors",
        ),
        (["make-task", "--preset", "tiny", "--out-dir", str(tmp_path / "blocker" / "x")], "cannot make the folder"),
        (["make-task", "cut", "--counts", "1", "--out", str(tmp_path / "blocker" / "b.mcap")], "cannot make the folder"),
        (["info", str(tmp_path / "none.mcap")], "does not exist"),
    ):
        assert main(argv) == 2, argv
        assert message in capsys.readouterr().err, argv
    with pytest.raises(SystemExit):
        main(["make-task", "juggle", "--out", str(tmp_path / "a.mcap")])


def test_make_task_out_dir_is_made_when_missing(tmp_path, monkeypatch, capsys):
    made = []

    def make(path, config, **_):
        made.append(path)
        return SimpleNamespace(path=path, scenes=config.scenes, computed=0, seconds=0.0, counters={})

    monkeypatch.setattr(relprecond.make, "make_task", make)
    out = tmp_path / "new" / "tasks"
    assert main(["make-task", "--preset", "tiny", "--out-dir", str(out), "--no-progress"]) == 0
    assert out.is_dir() and {path.parent for path in made} == {out} and len(made) == 3


def test_the_make_task_flags_are_make_task_config(flags_follow_config, tmp_path, monkeypatch, capsys):
    parser = build_parser()
    words = flags_follow_config(parser, ["make-task", "cut", "--out", "a.mcap"], MakeTaskConfig)
    assert words[:6] == ["--scenes", "20", "--family", "standard", "--part", "train"]  # --counts () gives no words
    made = []

    def make(path, config, **options):
        made.append((config, options["workers"]))
        return SimpleNamespace(path=path, scenes=config.scenes, computed=0, seconds=0.0, counters={})

    monkeypatch.setattr(relprecond.make, "make_task", make)
    assert main(["make-task", "cut", "--counts", "1", "2", "--out", str(tmp_path / "a.mcap"), "--no-progress"]) == 0
    ((config, workers),) = made
    assert config.pools == (Pool(1, "standard", "train", 20), Pool(2, "standard", "train", 20)) and workers is None
    assert config.generation == GenerationConfig()
    argv = ["make-task", "cut", "--counts", "0", "--out", str(tmp_path / "b.mcap"), "--no-progress"]
    assert main([*argv, "--scenes", "3", "--part", "test", "--seed", "2", "--workers", "1"]) == 0
    assert made[1][0].pools == (Pool(0, "standard", "test", 3),) and made[1][0].generation.seed == 2 and made[1][1] == 1
    for flag, value, message in (
        ("--scenes", "0", "must be >= 1, got 0"),
        ("--counts", "-1", "must be >= 0, got -1"),
        ("--family", "odd", "invalid choice"),
        ("--workers", "0", "must be >= 1, got 0"),
    ):
        with pytest.raises(SystemExit):
            main([*argv, flag, value])
        assert f"argument {flag}: {message}" in capsys.readouterr().err.splitlines()[-1]
    assert main(["make-task", "--preset", "tiny", "--out-dir", str(tmp_path), "--scenes", "5"]) == 2
    assert "--preset defines the pools itself: leave out --scenes" in capsys.readouterr().err


def test_make_task_reruns_a_task_file_or_a_saved_config_with_the_flags_given_in_place(cut_file, tmp_path, monkeypatch, capsys):
    made = tmp_path / "made.mcap"
    argv = ["--counts", "0", "1", "--scenes", "1", "--seed", "4", "--workers", "1", "--no-progress"]
    assert main(["make-task", "cut", *argv, "--out", str(made)]) == 0
    assert "time by phase (s, summed over processes): draw " in capsys.readouterr().out
    # The file's own config makes the same file again.
    remade = tmp_path / "remade.mcap"
    assert main(["make-task", "--config", str(made), "--workers", "1", "--no-progress", "--out", str(remade)]) == 0
    assert raw_messages(remade) == raw_messages(made)
    asked = []

    def make(path, config, **options):
        asked.append(config)
        return SimpleNamespace(path=path, scenes=config.scenes, computed=0, seconds=0.0, counters={})

    monkeypatch.setattr(relprecond.make, "make_task", make)
    assert main(["make-task", "--config", str(made), "--seed", "7", "--scenes", "2", "--out", str(tmp_path / "b.mcap")]) == 0
    config = asked.pop()
    assert config.task == "cut" and config.pools == (Pool(0, "standard", "train", 2), Pool(1, "standard", "train", 2))
    assert config.generation == GenerationConfig(seed=7)
    saved = tmp_path / "saved.json"
    write_config(MakeTaskConfig(counts=(2,), scenes=3, part="test"), saved)
    assert main(["make-task", "unstack", "--config", str(saved), "--counts", "3", "--out", str(tmp_path / "c.mcap")]) == 0
    assert asked.pop().pools == (Pool(3, "standard", "test", 3),)
    capsys.readouterr()
    for extra, message in (
        (["sweep", "--config", str(made)], f"--config {made} is a cut task file: leave out the task sweep or name cut"),
        (["--config", str(cut_file)], "its pools differ in size, family or part, which --counts cannot repeat"),
        (["--config", str(made), "--scenes-from", str(saved)], "gives the pools of a --counts run: leave out --scenes-from"),
    ):
        assert main(["make-task", *extra, "--out", str(tmp_path / "d.mcap")]) == 2, extra
        error = capsys.readouterr().err
        assert message in error and error.count("\n") == 1, extra
    assert asked == [] and not (tmp_path / "d.mcap").exists()


@pytest.mark.parametrize(("cores", "cpu", "cuda"), [(16, 16, CUDA_WORKERS), (32, 32, CUDA_WORKERS), (6, 6, 3), (1, 1, 1)])
def test_make_task_runs_a_process_per_core_on_the_cpu_and_a_few_sharing_a_gpu(monkeypatch, cores, cpu, cuda):
    monkeypatch.setattr(relprecond.make.os, "cpu_count", lambda: cores)
    assert (default_workers("cpu"), default_workers("cuda:0")) == (cpu, cuda)


class Asked(Exception):
    """Stops make_task where it hands its batches to the processes."""


@pytest.mark.parametrize(("device", "workers", "expected"), [("cuda:0", None, 3), ("cuda:0", 2, 2), ("cpu", None, 5)])
def test_make_task_hands_its_batches_to_the_default_processes_of_its_device(monkeypatch, tmp_path, device, workers, expected):
    monkeypatch.setattr(relprecond.make.os, "cpu_count", lambda: 5 if device == "cpu" else 6)

    def asked(*_args, workers, **_kwargs):
        raise Asked(workers)

    monkeypatch.setattr(relprecond.make, "run_batches", asked)
    sensing = dataclasses.replace(CONFIG.generation.sensing, device=device)
    config = dataclasses.replace(CONFIG, generation=dataclasses.replace(CONFIG.generation, sensing=sensing))  # 5 batches
    with pytest.raises(Asked) as raised:
        make_task(tmp_path / "t.mcap", config, workers=workers)
    assert raised.value.args == (expected,)


def test_files_made_with_one_shared_pool_start_its_processes_once_and_hold_the_same_scenes(cut_file, tmp_path, monkeypatch):
    started, handed = [], []
    run_batches = relprecond.make.run_batches
    monkeypatch.setattr(relprecond.make, "run_batches", lambda *a, **k: handed.append(k["pool"]) or run_batches(*a, **k))
    with task_pool("cpu", 2) as pool:
        first = pool.executor
        pool.executor = lambda: started.append(1) or first()  # count the files that use the processes
        make_task(tmp_path / "a.mcap", CONFIG, pool=pool)
        make_task(tmp_path / "b.mcap", dataclasses.replace(CONFIG, batch_size=2), pool=pool)
        assert len(started) == 2 and first() is first() is not None and handed == [first(), first()]  # one pool
        make_task(tmp_path / "a.mcap", CONFIG, pool=pool, resume=True)  # nothing to make: not handed out
        assert len(started) == 2
        with pytest.raises(ValueError, match="workers or a pool"):
            make_task(tmp_path / "c.mcap", CONFIG, pool=pool, workers=2)
    assert raw_messages(tmp_path / "a.mcap") == raw_messages(tmp_path / "b.mcap") == raw_messages(cut_file)
    with pytest.raises(ValueError, match="shut down"):
        pool.executor()
    with task_pool("cpu", 1) as single:  # one worker: this process computes, no pool starts
        assert single.executor() is None
        make_task(tmp_path / "d.mcap", CONFIG, pool=single)
    assert raw_messages(tmp_path / "d.mcap") == raw_messages(cut_file)
