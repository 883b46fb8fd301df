"""relprecond.cells: many cells in parallel processes, cached ones read back, a failing one reported alone."""

import json

import pytest

import relprecond.cells
from relprecond.cells import CellJob, cached_result, run_cells, work_units
from relprecond.config import EvalConfig
from relprecond.inputs import Encoder, file_digest, relation_cache_path
from relprecond.splits import Split

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relprecond-encoder")

SPLIT = Split("3-3", "unstack", ((3, "standard"),), ((3, "standard"),), "a test split")


def test_cells_run_in_two_processes_a_failing_one_alone_and_a_second_run_reads_them_back(
    unstack_file, encoder, tmp_path, monkeypatch
):
    digest = file_digest(unstack_file)

    def job(plugin, **options):
        config = EvalConfig(plugin, unstack_file, SPLIT, encoder, (0,), folds=2, scale="demo", **options)
        return CellJob(tmp_path / f"{plugin}-{options.get('relations', 'sensed')}.json", config, digest)

    jobs = [job("gnn_sparse"), job("gnn_sparse", relations="exact"), job("centroid"), job("no_such_model")]
    ended = {}
    run_cells(jobs, processes=2, done=lambda j, result, error: ended.setdefault(j.path.name, (result, error)))
    assert set(ended) == {j.path.name for j in jobs}
    for j in jobs[:3]:
        result, error = ended[j.path.name]
        assert error is None and json.loads(j.path.read_text()) == json.loads(json.dumps(result))
        assert result["test_scenes"] == 16 and 0.0 <= result["weighted_f1"]["mean"] <= 1.0
    result, error = ended["no_such_model-sensed.json"]
    assert result is None and "no_such_model" in error and not jobs[3].path.exists()
    # the relations both sources need are cached beside the task file (computed before the processes start)
    trained = Encoder.load(encoder)
    assert all(relation_cache_path(unstack_file, trained, source).is_file() for source in ("sensed", "exact"))

    def refuse(*args, **kwargs):
        raise AssertionError("a cached cell was recomputed")

    monkeypatch.setattr(relprecond.cells, "evaluate_plugin", refuse)
    again = {}
    run_cells(jobs[:3], processes=2, done=lambda j, result, error: again.setdefault(j.path.name, (result, error)))
    assert len(again) == 3 and all(again[name][0] == json.loads(json.dumps(ended[name][0])) for name in again)
    # another seed list is another cell
    other = CellJob(jobs[2].path, EvalConfig("centroid", unstack_file, SPLIT, encoder, (0, 1), folds=2, scale="demo"), digest)
    assert cached_result(other) is None and cached_result(jobs[2]) is not None


def test_the_cells_of_the_slowest_models_start_first_and_real2sims_of_one_file_share_a_process(tmp_path):
    registry = relprecond.cells.load_registry()
    plugins = ["gnn", "resnet18", "majority", "real2sim", "rn", "vgg"]
    jobs = [CellJob(tmp_path / f"{p}.json", EvalConfig(p, tmp_path / "t.mcap", SPLIT, None, (0,)), "0") for p in plugins]
    units = work_units(jobs, registry)
    assert [[j.config.plugin for j in unit] for unit in units] == [
        ["resnet18"],
        ["real2sim"],
        ["vgg"],
        ["gnn"],
        ["majority"],
        ["rn"],
    ]
    # Real2Sim's cells of one task file (its other splits) run in one process, which simulates a scene once
    # for all of them; those of another file, or tested on another file, are other units.
    other_split = Split("3-4", "unstack", ((3, "standard"),), ((4, "standard"),), "another split")

    def real2sim(name, task, split=SPLIT, test_task=None):
        return CellJob(tmp_path / name, EvalConfig("real2sim", tmp_path / task, split, None, (0,), test_task=test_task), "0")

    shared = [real2sim("a", "t.mcap"), real2sim("b", "t.mcap", other_split)]
    alone = [real2sim("c", "u.mcap"), real2sim("d", "t.mcap", test_task=tmp_path / "u.mcap")]
    units = work_units([jobs[0], shared[0], alone[0], shared[1], alone[1], jobs[1]], registry)
    assert units == [shared, [alone[0]], [alone[1]], [jobs[1]], [jobs[0]]]
