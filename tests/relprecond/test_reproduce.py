"""``relprecond reproduce`` end to end on a tiny preset: every stage runs, the report holds our cells beside
the paper's, and a second run recomputes nothing."""

import dataclasses
import importlib
import json
import subprocess
import sys
import time

import pytest

from relembed.checkpoint import load_checkpoint
from relprecond.cli import main
from relprecond.config import REPRODUCE_PRESETS, ReproduceConfig, ReproducePreset
from relprecond.plugins import load_registry
from relprecond.reproduce import Stages, plugin_names, reproduce
from relvox.options import read_config, write_config

#: 32 + 16 pair scenes, one epoch of the small encoder at 36^3, the tiny unstacking pools of one split, one seed.
TINY = ReproducePreset(
    name="tiny",
    pair_scenes=32,
    held_scenes=16,
    encoder="cpu-small",
    encoder_epochs=1,
    encoder_grid=36,  # the small model's smallest grid
    task_preset="tiny",
    splits={"unstack": ("345-7",)},
    seeds=2,
    folds=2,
    scale="demo",
    grid_pool=4,
    showcase_scenes=6,
    showcase_seeds=3,
    showcase_folds=2,
    showcase_scale="demo",
    measures=False,
)


@pytest.mark.slow
def test_every_stage_runs_into_a_new_folder_and_a_second_run_recomputes_nothing(tmp_path, monkeypatch):
    folder = tmp_path / "not" / "yet" / "there"
    config = ReproduceConfig(preset=TINY, workers=1, plugins=("centroid", "gnn_sparse"))
    report = reproduce(folder, config, say=lambda message: None, progress=True)
    assert read_config(ReproduceConfig, folder / "config.json") == config  # kept beside the report
    text = report.read_text()
    assert "## unstack: train 3, 4, 5 -> test 7 (" in text
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    ours = {row.split(" | ")[0][2:]: row.split(" | ")[1] for row in rows if " | " in row}
    for name in ("centroid", "gnn_sparse"):
        for value in ours[name].split("\\|"):  # "mean +- std [low, high]"
            mean = float(value.split("+-")[0])
            low, high = (float(v) for v in value.split("[")[1].split("]")[0].split(","))
            assert 0.0 <= low <= high <= 1.0 and 0.0 <= mean <= 1.0
    for baseline in ("majority class", "rule", "logistic regression"):
        assert f"| *{baseline}* (trivial: " in text
    assert (
        "Share of the test scenes whose label a one-feature rule gives (exact objects): 'nothing on the removed block' " in text
    )
    gnn_row = next(row for row in rows if row.startswith("| gnn_sparse |"))
    assert " | 0.864 \\| 0.898 | " in gnn_row  # the paper's Table 2 beside ours
    assert sum(row.split(" | ")[-1] == "best |" for row in rows) == 2  # one best row a split, the others paired to it
    assert "Cells that failed" not in text
    timings = json.loads((folder / "timings.json").read_text())
    assert set(timings) >= {"record pairs", "train encoder", "evaluate encoder", "make tasks", "evaluate plugins"}
    cells = sorted(p.name for p in (folder / "results" / "unstack" / "345-7").iterdir())
    assert cells == ["centroid.json", "gnn_sparse.json", "gnn_sparse@exact.json"]  # the oracle beside the sensed
    assert "## unstack: train 3 -> test 3 (relprecond.tasks.showcase)" in text  # the split where relations decide
    showcase = json.loads((folder / "results" / "unstack" / "relations" / "gnn_sparse.json").read_text())
    assert (showcase["config"]["seeds"], showcase["config"]["scale"]) == ([0, 1, 2], "demo")  # its own budget, not the preset's
    assert "This split's cells: 3 seed(s), training scale `demo`, 2-fold cross-validation." in text
    short = text.split("## In short")[1].strip().splitlines()
    assert short[0].startswith("- measured, unstack relations (3 test scenes), wt-F1 [95 % CI]: centroid ")
    assert short[1].startswith("- exercised only (preset `tiny`") and short[1].endswith(": unstack 345-7")
    assert short[2] == f"- report: {folder / 'report.md'}"
    exact = json.loads((folder / "results" / "unstack" / "345-7" / "gnn_sparse@exact.json").read_text())
    assert exact["encoder"]["relations"] == "exact" and any(row.startswith("| gnn_sparse@exact |") for row in rows)

    def refuse(*args, **kwargs):
        raise AssertionError("a finished stage was recomputed")

    for module, name in (
        ("relsim.record", "record"),
        ("relembed.train", "train"),  # (the package exports a function of the module's name)
        ("relprecond.make", "make_task"),
        ("relprecond.cells", "evaluate_plugin"),
    ):
        monkeypatch.setattr(importlib.import_module(module), name, refuse)
    resumed_report = reproduce(folder, config, say=lambda message: None)
    assert "Cells that failed" not in resumed_report.read_text()
    assert [line for line in resumed_report.read_text().splitlines() if line.startswith("| centroid")] == [
        line for line in text.splitlines() if line.startswith("| centroid")
    ]
    monkeypatch.undo()
    # Another task file of the task: every split's models are also tested on all its scenes.
    other = folder / "tasks" / "unstack-relations.mcap"
    config = ReproduceConfig(preset=TINY, workers=1, plugins=("centroid",), test_tasks=(other,), test_part="all")
    tested = reproduce(folder, config, say=lambda message: None).read_text()
    assert "## unstack: train 3, 4, 5 -> test 7 (" in tested and f", tested on {other}" in tested
    on_other = next((folder / "results" / "unstack" / "345-7").glob("on-unstack-relations-*"))
    cell = json.loads((on_other / "centroid.json").read_text())
    assert cell["test_scenes"] == 6 and cell["train_file"]["path"] == str(folder / "tasks" / "unstack.mcap")
    assert "- exercised only" in tested and f"unstack 345-7 tested on {other}" in tested
    # The folder's encoder was trained at 36^3: a preset of another grid is refused, not given that encoder.
    other_grid = dataclasses.replace(TINY, encoder_grid=40)
    with pytest.raises(ValueError, match="trained with other settings than this run's; choose another --out"):
        reproduce(folder, ReproduceConfig(preset=other_grid, workers=1, plugins=("centroid",)), say=lambda message: None)
    assert load_checkpoint(folder / "encoder" / "checkpoint.pt").config.grid == 36
    # Table 4 in the same folder: one more encoder per loss preset, and the ablation's plugin on its split on
    # that encoder's relations, beside the paper's number; the finished stages are reused.
    ablated = dataclasses.replace(
        TINY, ablations=("position-only",), plugins=("gnn_sparse",), oracle_plugins=(), showcase_scenes=0
    )
    for module, name in (("relsim.record", "record"), ("relprecond.make", "make_task")):
        monkeypatch.setattr(importlib.import_module(module), name, refuse)
    table = reproduce(folder, ReproduceConfig(preset=ablated, workers=1), say=lambda message: None).read_text()
    assert load_checkpoint(folder / "encoder-position-only" / "checkpoint.pt").config.losses == "position-only"
    cell = json.loads((folder / "results" / "unstack" / "345-7" / "gnn_sparse@position-only.json").read_text())
    assert cell["encoder"]["path"] == str(folder / "encoder-position-only" / "checkpoint.pt")
    row = next(line for line in table.splitlines() if line.startswith("| gnn_sparse@position-only |"))
    assert " | 0.672 \\| 0.759 | " in row and "Cells that failed" not in table


def test_the_command_refuses_an_output_that_is_a_file_and_unknown_plugins(tmp_path, capsys):
    afile = tmp_path / "a-file"
    afile.write_text("")
    assert main(["reproduce", "--out", str(afile)]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert main(["reproduce", "--out", str(tmp_path / "new"), "--plugins", "no_such_model"]) == 2
    assert "no_such_model" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()  # refused before anything was made


@pytest.fixture
def asked(monkeypatch):
    """The (folder, config) that each `relprecond reproduce` command line would run, and whether it shows progress
    (nothing is run)."""
    calls, shown = [], []

    def record(folder, config, *, progress):
        calls.append((folder, config))
        shown.append(progress)
        (folder / "report.md").write_text("a report\n")
        return folder / "report.md"

    monkeypatch.setattr(importlib.import_module("relprecond.reproduce"), "reproduce", record)
    return calls, shown


def test_the_command_runs_a_preset_or_a_saved_config_with_the_flags_given_in_place(tmp_path, asked, capsys):
    calls, shown = asked
    out = tmp_path / "made" / "here"
    assert main(["reproduce", "--out", str(out)]) == 0  # the README's demo: the demo preset, every plugin, on cpu
    assert calls[-1] == (out, ReproduceConfig(preset=REPRODUCE_PRESETS["demo"])) and out.is_dir()
    assert main(["reproduce", "--preset", "quick", "--out", str(out), "--device", "cuda:1", "--workers", "3"]) == 0
    assert calls[-1][1] == ReproduceConfig(preset=REPRODUCE_PRESETS["quick"], device="cuda:1", workers=3)
    saved = tmp_path / "config.json"
    write_config(ReproduceConfig(preset=TINY, plugins=("centroid",), test_part="all"), saved)
    assert main(["reproduce", "--config", str(saved), "--out", str(out), "--test-part", "test"]) == 0
    assert calls[-1][1] == ReproduceConfig(preset=TINY, plugins=("centroid",))
    assert main(["reproduce", "--config", str(saved), "--preset", "demo", "--out", str(out)]) == 2
    assert "--config holds its preset: leave out --preset" in capsys.readouterr().err
    saved.write_text(saved.read_text().replace('"workers": null', '"workers": 0'))
    assert main(["reproduce", "--config", str(saved), "--out", str(out)]) == 2
    assert f"--config {saved}: workers must be an integer >= 1 or null, got 0" in capsys.readouterr().err
    saved.write_text(
        saved.read_text().replace('"workers": 0', '"workers": null').replace('"showcase_folds": 2', '"showcase_folds": 1')
    )
    assert main(["reproduce", "--config", str(saved), "--out", str(out)]) == 2
    assert f"--config {saved}: preset.showcase_folds must be an integer >= 2, got 1" in capsys.readouterr().err
    saved.write_text(
        saved.read_text().replace('"showcase_folds": 1', '"showcase_folds": 2').replace('"encoder_grid": 36', '"encoder_grid": 4')
    )
    assert main(["reproduce", "--config", str(saved), "--out", str(out)]) == 2
    assert f"--config {saved}: preset.encoder_grid must be None or an integer >= 8, got 4" in capsys.readouterr().err
    assert len(calls) == 3 and shown == [True, True, True]
    assert main(["reproduce", "--out", str(out), "--no-progress"]) == 0
    assert shown[-1] is False


def test_the_paper_table_and_its_ablations_are_two_presets_and_a_run_names_its_plugins_first():
    paper, ablations = REPRODUCE_PRESETS["paper"], REPRODUCE_PRESETS["paper-ablations"]
    assert paper.ablations == () and paper.splits is None and paper.plugins is None  # every split and plugin
    assert set(ablations.ablations) == {"predictive-only", "no-contact-predictive", "contrastive-only", "position-only"}
    # Its splits are those of Table 4's rows, and each row's plugin is evaluated (else the row is left out).
    assert {task: set(splits) for task, splits in ablations.splits.items()} == {
        task: set(rows) for task, rows in ablations.ablation_plugins.items()
    }
    assert {plugin for rows in ablations.ablation_plugins.values() for plugin in rows.values()} <= set(ablations.plugins)
    registry = load_registry()
    assert plugin_names(ReproduceConfig(preset=ablations), registry) == ["gnn", "gnn_sparse"]
    assert plugin_names(ReproduceConfig(preset=ablations, plugins=("rn",)), registry) == ["rn"]
    assert plugin_names(ReproduceConfig(preset=paper), registry) == sorted(registry.models)


def test_a_run_killed_inside_a_stage_leaves_its_time_to_the_run_that_resumes_it(tmp_path):
    script = (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from relprecond.reproduce import Stages\n"
        "Stages(Path(sys.argv[1]), print, every=0.05).run('slow', lambda: time.sleep(120))\n"
    )
    started = time.monotonic()
    process = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.DEVNULL)
    path = tmp_path / "timings.json"
    try:
        while time.monotonic() - started < 60 and not (path.is_file() and json.loads(path.read_text())["slow"] >= 0.3):
            time.sleep(0.05)
    finally:
        process.kill()  # no chance to write anything more
        process.wait()
    left = json.loads(path.read_text())["slow"]
    assert 0.3 <= left <= time.monotonic() - started
    stages = Stages(tmp_path, lambda message: None)
    stages.run("slow", lambda: None)  # resumed: the stage ends at once, after the time already spent
    assert left <= stages.seconds["slow"] < left + 1.0

    def failing():
        time.sleep(0.1)
        raise RuntimeError("a stage that fails")

    with pytest.raises(RuntimeError, match="a stage that fails"):
        stages.run("failing", failing)
    kept = json.loads(path.read_text())
    assert kept["failing"] >= 0.1 and kept["slow"] == stages.seconds["slow"]
