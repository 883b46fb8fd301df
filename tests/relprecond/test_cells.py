"""relprecond.cells: many cells in parallel processes, cached ones read back, a failing one reported alone."""

import dataclasses
import json
import time

import pytest

import relprecond.cells
import relprecond.evaluate
from relprecond.cells import CellJob, cached_result, cell_device, run_cells, work_units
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
    read_back = {}
    run_cells(jobs[:3], processes=2, done=lambda j, result, error: read_back.setdefault(j.path.name, (result, error)))
    assert len(read_back) == 3 and all(read_back[name][0] == json.loads(json.dumps(ended[name][0])) for name in read_back)
    # another seed list is another cell
    other = CellJob(jobs[2].path, EvalConfig("centroid", unstack_file, SPLIT, encoder, (0, 1), folds=2, scale="demo"), digest)
    assert cached_result(other) is None and cached_result(jobs[2]) is not None
    # ... and so is the cell of the same plugin with other settings (here the sparse graph's), or one made
    # before results recorded the settings
    registry = relprecond.cells.load_registry()
    assert cached_result(jobs[2], registry=registry) is not None
    model = registry.models["centroid"]
    registry.models["centroid"] = dataclasses.replace(
        model, factory=dataclasses.replace(model.factory.__self__, sparse=not model.factory.__self__.sparse).estimator
    )
    assert registry.models["centroid"].settings_digest() != model.settings_digest()
    assert cached_result(jobs[2], registry=registry) is None
    registry.models["centroid"] = model
    saved = json.loads(jobs[2].path.read_text())
    del saved["plugin"]["settings_sha256"]
    jobs[2].path.write_text(json.dumps(saved))
    assert cached_result(jobs[2], registry=registry) is None and cached_result(jobs[2]) is not None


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


def test_the_cells_on_a_gpu_run_here_while_the_processes_run_the_cpus(unstack_file, tmp_path, monkeypatch):
    digest = file_digest(unstack_file)

    def job(plugin, device):
        config = EvalConfig(plugin, unstack_file, SPLIT, None, (0,), folds=2, scale="demo", device=device)
        return CellJob(tmp_path / f"{plugin}-{device}.json", config, digest)

    on_cpu = [job("centroid", "cpu"), job("centroid_box", "cpu")]
    on_gpu = job("centroid", "cuda:0")  # never run: this process's cell is the fake below
    seen = {}

    def gpu_cell(cell, **kwargs):
        assert cell == on_gpu, "only the GPU's cell runs in this process"
        # It starts before the processes (spawned, importing torch) end a cell, and ends once they have.
        seen["cpu cells done at its start"] = sum(j.path.exists() for j in on_cpu)
        deadline = time.monotonic() + 120
        while not all(j.path.exists() for j in on_cpu) and time.monotonic() < deadline:
            time.sleep(0.05)
        return {"fake": True}, None

    monkeypatch.setattr(relprecond.cells, "_outcome", gpu_cell)
    ended = {}
    run_cells([*on_cpu, on_gpu], processes=2, done=lambda j, result, error: ended.setdefault(j.path.name, (result, error)))
    assert seen["cpu cells done at its start"] == 0
    assert ended[on_gpu.path.name] == ({"fake": True}, None)
    assert all(ended[j.path.name][1] is None and ended[j.path.name][0]["test_scenes"] == 16 for j in on_cpu), ended


def test_cells_of_models_on_relations_go_to_the_cpu_and_those_on_grids_or_scenes_stay_on_the_gpu():
    registry = relprecond.cells.load_registry()
    where = {name: cell_device(registry, name, "cuda:0", host=True) for name in registry.models}
    assert {name for name, device in where.items() if device == "cuda:0"} == {"resnet18", "resnet34", "vgg", "real2sim"}
    assert where["gnn_sparse"] == where["discrete_rel"] == where["centroid"] == "cpu"
    assert cell_device(registry, "gnn", "cuda:0", host=False) == "cuda:0"
    assert cell_device(registry, "vgg", "cpu", host=True) == "cpu"


def test_cells_that_train_alike_train_once_and_score_as_if_each_had_trained(unstack_file, encoder, tmp_path, monkeypatch):
    digest = file_digest(unstack_file)
    again = Split("3-3 again", "unstack", SPLIT.train, SPLIT.test, "the same training pools")

    def job(plugin, split, seeds=(0, 1), name="", **options):
        config = EvalConfig(plugin, unstack_file, split, encoder, seeds, folds=2, scale="demo", grid_pool=4, **options)
        return CellJob(tmp_path / split.name / f"{plugin}-{len(seeds)}{name}.json", config, digest)

    plugins = ("gnn_sparse", "centroid_box", "vgg")
    jobs = [job(plugin, split) for split in (SPLIT, again) for plugin in plugins]
    # Trained alike but tested on other scenes (every scene of a test file); trained otherwise: other seeds,
    # the exact objects' relations.
    jobs += [job("centroid_box", again, name="-all", test_task=unstack_file, test_part="all")]
    jobs += [job("centroid_box", again, (0,)), job("gnn_sparse", again, name="-exact", relations="exact")]
    registry = relprecond.cells.load_registry()
    assert sorted(len(unit) for unit in work_units(jobs, registry)) == [1, 1, 2, 2, 3]
    trainings = []
    fit_models = relprecond.evaluate.fit_models

    def counted(cell, config, *args, **kwargs):
        trainings.append((config.plugin, len(config.seeds)))
        return fit_models(cell, config, *args, **kwargs)

    monkeypatch.setattr(relprecond.evaluate, "fit_models", counted)
    ended = {}
    run_cells(jobs, processes=1, done=lambda j, result, error: ended.setdefault(j.path, (result, error)))
    assert sorted(trainings) == sorted([(plugin, 2) for plugin in plugins] + [("centroid_box", 1), ("gnn_sparse", 2)])
    assert sum(result["training_reused"] for result, _ in ended.values()) == 4
    assert ended[jobs[6].path][0]["test_scenes"] == 48 and ended[jobs[4].path][0]["test_scenes"] == 16
    # Each result is the one a cell that trained alone makes, its own split's.
    for j in jobs:
        result, error = ended[j.path]
        assert error is None, error
        assert result["split"]["name"] == j.config.split.name
        alone = relprecond.evaluate.evaluate_plugin(j.config, registry=registry)
        volatile = {"seconds", "training_reused"}
        assert {k: v for k, v in result.items() if k not in volatile} == {k: v for k, v in alone.items() if k not in volatile}
    # A cell whose process failed after it wrote its result keeps it; one that wrote none fails.
    assert relprecond.cells._written_or(jobs[0], "process died", registry)[0] == json.loads(json.dumps(ended[jobs[0].path][0]))
    unwritten = dataclasses.replace(jobs[0], path=tmp_path / "never.json")
    assert relprecond.cells._written_or(unwritten, "process died", registry) == (None, "process died")


def test_cells_of_the_paper_splits_that_train_on_the_same_pools_share_a_unit_by_name_or_split(tmp_path):
    registry = relprecond.cells.load_registry()

    def job(split, plugin="gnn"):
        name = split if isinstance(split, str) else split.name
        return CellJob(tmp_path / f"{name}.json", EvalConfig(plugin, tmp_path / "t.mcap", split, None, (0,)), "0")

    listed = Split("mine", "sweep", [(3, "standard"), (4, "standard")], [(6, "standard")], "pools as lists")
    named = [job("34-4"), job("34-6"), job(listed), job("34-6diff", "rn"), job("01-2"), job("012-3"), job("012-4")]
    units = work_units(named, registry)
    assert [[j.path.stem for j in unit] for unit in units] == [
        ["34-4", "34-6", "mine"],
        ["012-3", "012-4"],
        ["34-6diff"],
        ["01-2"],
    ]
