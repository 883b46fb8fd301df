"""A tiny relsim dataset with trajectories, a one-epoch relembed run and three small relprecond task files
(from scene specs), shared by the relviz tests."""

import dataclasses
import json

import pytest

from relembed.config import PRESETS
from relembed.train import train
from relsim import PhysicsConfig, RecordConfig, SceneConfig
from relsim.record import record
from relviz.cli import main

#: 6 scenes x 37 actions (18 fixed, 18 adaptive, a release), 0.2 s episodes, a trajectory sample every 20 ms (10 per action).
PAIRS = RecordConfig(
    scenes=6,
    seed=3,
    worlds=6,
    scene=SceneConfig(placement="near"),
    physics=PhysicsConfig(move_time=0.1, hold_time=0.1, sample_period=0.02),
    trajectories=True,
)
TINY = dataclasses.replace(PRESETS["cpu-small"], grid=40, batch_size=4, epochs=1, validation_fraction=0.34)


@pytest.fixture(scope="session")
def pairs(tmp_path_factory):
    path = tmp_path_factory.mktemp("relviz") / "pairs.mcap"
    record(path, PAIRS, workers=1)
    return path


@pytest.fixture(scope="session")
def run_folder(pairs, tmp_path_factory):
    """A relembed run of one epoch on ``pairs`` (checkpoint.pt and log.jsonl)."""
    folder = tmp_path_factory.mktemp("relviz-run") / "run"
    train([pairs], folder, TINY, progress=False)
    return folder


def _cut_specs():
    """Two cutting scenes: a knife resting on a loaf with a cup in its stroke (scene 0), and without the cup."""
    import numpy as np

    from relprecond.tasks.cutting_rules import knife_pose_for_edge
    from relvox import Knife, SceneObject

    pose = knife_pose_for_edge(Knife(), yaw=0.0, roll=0.0, pitch=0.0, edge_middle=np.array([0.0, 0.0, 0.052]))
    knife = {k: v for k, v in SceneObject(Knife(), pose, name="knife").to_spec().items() if k != "label"}
    loaf = {"shape": {"kind": "cuboid", "size": [0.06, 0.06, 0.05]}, "position": [0, 0, 0.025], "name": "loaf"}
    cup = {"shape": {"kind": "cylinder", "radius": 0.02, "height": 0.04}, "position": [0.09, 0, 0.02], "name": "cup"}
    return [{"objects": [knife, loaf, cup], "knife": 0, "food": 1}, {"objects": [knife, loaf], "knife": 0, "food": 1}]


def _unstack_specs():
    """A tower of two blocks: taking the bottom one away (scene 0) fells the top one; taking the top one does not."""
    blocks = [
        {"shape": {"kind": "cuboid", "size": [0.1, 0.05, 0.04]}, "position": [0, 0, 0.02], "name": "base"},
        {"shape": {"kind": "cuboid", "size": [0.08, 0.05, 0.04]}, "position": [0.01, 0, 0.06], "name": "top"},
    ]
    return [{"objects": blocks, "remove": 0}, {"objects": blocks, "remove": 1}]


def _sweep_specs():
    """A cube and a cylinder in a row, swept by the stick (the paper's tool rule)."""
    row = [
        {"shape": {"kind": "cuboid", "size": [0.05, 0.05, 0.05]}, "position": [0, 0, 0.025]},
        {"shape": {"kind": "cylinder", "radius": 0.02, "height": 0.06}, "position": [0.08, 0.01, 0.03]},
    ]
    return [{"objects": row}]


@pytest.fixture(scope="session")
def task_files(tmp_path_factory):
    """{task: path} of three relprecond task files made from scene specs (all scenes in the test part)."""
    from relprecond.make import TaskDatasetConfig, make_task
    from relprecond.tasks import Pool

    folder = tmp_path_factory.mktemp("relviz-tasks")
    files = {}
    for task, specs in (("cut", _cut_specs()), ("unstack", _unstack_specs()), ("sweep", _sweep_specs())):
        spec_file = folder / f"{task}.jsonl"
        spec_file.write_text("".join(json.dumps(spec) + "\n" for spec in specs))
        files[task] = folder / f"{task}.mcap"
        make_task(files[task], TaskDatasetConfig(task, (Pool(0, "standard", "test", 1),)), workers=1, specs=spec_file)
    return files


@pytest.fixture
def relviz(capsys):
    """Run the relviz CLI in-process: returns (exit code, stdout, stderr)."""

    def run(*argv):
        code = main([str(a) for a in argv])
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    return run
