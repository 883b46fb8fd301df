"""benchmarks/relprecond_versus.py: two protocol runs paired on the same test scenes."""

import importlib.util
import json
from pathlib import Path

import pytest

_PATH = Path(__file__).parents[2] / "benchmarks" / "relprecond_versus.py"
_SPEC = importlib.util.spec_from_file_location("relprecond_versus", _PATH)
versus = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(versus)

TRUTH = [True, False] * 10


def _cell(folder: Path, split: str, row: str, predicted: list[list[bool]], scenes=None, digest="abc") -> None:
    scenes = scenes or list(range(len(TRUTH)))
    rows = [
        {"seed": seed, "scene": scene, "truth": t, "predicted": p}
        for seed, seeds_predictions in enumerate(predicted)
        for scene, t, p in zip(scenes, TRUTH, seeds_predictions, strict=True)
    ]
    path = folder / split / f"{row}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    result = {"task_file": {"sha256": digest}, "applicable": True, "weighted_f1": {"mean": 0.5}, "predictions": rows}
    path.write_text(json.dumps(result))


def test_a_row_is_paired_with_itself_on_the_same_scenes_and_a_better_one_differs(tmp_path):
    wrong = [[not t for t in TRUTH]] * 2
    _cell(tmp_path / "a", "345-7", "gnn", wrong)
    _cell(tmp_path / "b", "345-7", "gnn", [TRUTH, TRUTH])
    _cell(tmp_path / "a", "345-7", "rn", [TRUTH])
    _cell(tmp_path / "b", "345-7", "rn", [TRUTH])
    _cell(tmp_path / "a", "345-7", "only_in_a", [TRUTH])
    rows = {r["row"]: r for r in versus.compare(tmp_path / "a", tmp_path / "b")}
    assert set(rows) == {"gnn", "rn"}  # rows of both runs only
    assert rows["gnn"]["mean"] == pytest.approx(1.0) and rows["gnn"]["significant"]
    assert (rows["rn"]["mean"], rows["rn"]["low"], rows["rn"]["high"]) == (0.0, 0.0, 0.0) and not rows["rn"]["significant"]
    text = versus.table(list(rows.values()), ("a", "b"))
    assert "| 345-7 | gnn | 0.500 | 0.500 | +1.000 [+1.000, +1.000] **differs** |" in text


def test_runs_on_other_scenes_or_another_task_file_are_refused(tmp_path):
    _cell(tmp_path / "a", "345-7", "gnn", [TRUTH])
    _cell(tmp_path / "b", "345-7", "gnn", [TRUTH], scenes=list(range(100, 120)))
    with pytest.raises(ValueError, match="different scenes"):
        versus.compare(tmp_path / "a", tmp_path / "b")
    _cell(tmp_path / "b", "345-7", "gnn", [TRUTH], digest="other")
    with pytest.raises(ValueError, match="different task files"):
        versus.compare(tmp_path / "a", tmp_path / "b")


def test_two_probe_results_are_compared_by_the_same_command(tmp_path, monkeypatch, capsys):
    truth = "10" * 10
    target = {"truth": truth, "groups": list(range(20)), "cells": {"learned/sensed": {"f1": 0.0, "predicted": "01" * 10}}}
    first = {"task_files": [{"sha256": "d"}], "columns": ["learned/sensed"], "targets": {"touch": target}}
    better = json.loads(json.dumps(first))
    better["targets"]["touch"]["cells"]["learned/sensed"] = {"f1": 1.0, "predicted": truth}
    for name, result in (("a.json", first), ("b.json", better)):
        (tmp_path / name).write_text(json.dumps(result))
    monkeypatch.setattr("sys.argv", ["versus", str(tmp_path / "a.json"), str(tmp_path / "b.json"), "--names", "a", "b"])
    versus.main()
    assert "| touch | learned/sensed | 0.000 | 1.000 | +1.000 [+1.000, +1.000] **differs** |" in capsys.readouterr().out
