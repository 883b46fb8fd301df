"""The settings of relprecond's commands, from which their flags are made (:mod:`relvox.options`).

:class:`EvalConfig`: one evaluation (``eval``) or saved model (``train``); :class:`ProbeConfig`: one
``probe``; :class:`MakeTaskConfig`: the pools of one ``make-task``; :class:`ReproduceConfig`: one run of
``reproduce``, its sizes a :class:`ReproducePreset` (named ones in :data:`REPRODUCE_PRESETS`). This module
imports no torch, so that every command, ``--help`` too, starts in well under a second.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from relprecond.inputs import RELATION_SOURCES
from relprecond.splits import PRESET_SIZES, Split
from relprecond.tasks.common import FAMILIES, PARTS, GenerationConfig, Pool
from relvox import argtypes, checks
from relvox.options import option, read_config

#: The format of an evaluation's result file (``relprecond eval --out``).
RESULT_FORMAT = "relprecond-eval-1"
#: The format of a probe's result file (``relprecond probe --out``).
PROBE_FORMAT = "relprecond-probe-1"
#: Where the encoder is looked for when none is given: this variable, then this path (from the working folder).
ENCODER_VARIABLE = "RELPRECOND_ENCODER"
DEFAULT_ENCODER = Path("runs/encoder/checkpoint.pt")
#: Which scenes of a --test-task file are tested: the split's test pools, or every scene.
TEST_PARTS = ("test", "all")
#: The plugins' training settings (:class:`relprecond.plugins.ModelContext`): the paper's, fewer epochs for
#: CPUs, a few epochs.
SCALES = ("paper", "quick", "demo")
#: How a relational model pools its graph: "mean" (the default: it does not grow with the object count, and
#: isolated far-away objects change nothing) or "sum" (the paper's).
READOUTS = ("mean", "sum")

_positive_int = argtypes.bounded(int, minimum=1)


def _seed_count(text: str) -> tuple[int, ...]:
    """The seeds 0..N-1 of ``--seeds N``."""
    return tuple(range(int(_positive_int(text))))


def _workers(value: Any) -> None:
    """Refuse a worker count that is neither None (one per core) nor an integer >= 1."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"workers must be an integer >= 1 or null, got {value!r}")


def _choice(name: str, value: Any, known: tuple[str, ...]) -> None:
    if value not in known:
        raise ValueError(f"{name} must be one of {', '.join(known)}, got {value!r}")


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation.

    Attributes:
        plugin: the model's registered name.
        task_file: the task dataset; split: the name of one of its task's splits (:data:`relprecond.SPLITS`),
            or a :class:`relprecond.Split` of one's own.
        encoder: the relembed checkpoint of the relation embeddings (see :func:`relprecond.evaluate.resolve_encoder`).
        seeds: one training run per seed.
        folds: the k of the k-fold cross-validation that selects the hyper-parameters (on the training split).
        scale: one of :data:`SCALES` (see :class:`relprecond.plugins.ModelContext`); grid_pool:
            max-pooling factor of the CNN baselines' scene grid.
        readout: the relational models' pooling, "mean" or "sum" (the paper's).
        relations: the pair grids of the relation embeddings, "sensed" (the sensor's masks) or "exact"
            (the exact objects: an oracle that tells the sensor's errors from the representation's).
        device: torch device.
        test_task: test on this task file's scenes (of the same task) instead of the split's test pools of
            ``task_file``; test_part: which of its scenes, "test" (the split's test pools) or "all".
    """

    plugin: str = option(help="the model (`relprecond plugins` lists them)")
    task_file: Path = option(help="the task dataset (.mcap of relprecond make-task)", flag="task")
    split: str | Split = option(help="the split (e.g. 345-7; `relprecond info FILE` names the task's)")
    encoder: Path | None = option(None, help=f"relembed checkpoint (default: ${ENCODER_VARIABLE}, {DEFAULT_ENCODER})")
    seeds: tuple[int, ...] = option(
        tuple(range(10)), help="training runs with seeds 0..N-1", parse=_seed_count, show=lambda seeds: [str(len(seeds))]
    )
    folds: int = option(5, help="k of the k-fold CV that selects on the training split", minimum=2)
    scale: str = option("paper", help="training settings (quick: for CPUs; demo: a few epochs)", choices=SCALES)
    grid_pool: int = option(1, help="max-pool the CNN baselines' scene grid by this", minimum=1)
    readout: str = option("mean", help="the relational models' pooling (sum: the paper's)", choices=READOUTS)
    relations: str = option(
        "sensed",
        help="pair grids of the relations: the sensed masks or the exact objects (an oracle)",
        choices=RELATION_SOURCES,
    )
    device: str = option("cpu", help="torch device: cpu or cuda:N", parse=argtypes.device)
    test_task: Path | None = option(
        None, help="test on this task file (same task; e.g. another seed or hand-built scenes) instead of the split's test pools"
    )
    test_part: str = option(
        "test", help="with --test-task: its scenes of the split's test pools, or all of them", choices=TEST_PARTS
    )
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("seeds: give at least one seed")
        if isinstance(self.folds, bool) or not isinstance(self.folds, int) or self.folds < 2:
            raise ValueError(f"folds must be an integer >= 2, got {self.folds!r}")
        _choice("scale", self.scale, SCALES)
        _choice("readout", self.readout, READOUTS)
        _choice("test_part", self.test_part, TEST_PARTS)
        _choice("relations", self.relations, RELATION_SOURCES)


@dataclass(frozen=True, kw_only=True)
class ProbeConfig:
    """One run of ``relprecond probe`` (:mod:`relprecond.probe`).

    Attributes:
        task_files: the task datasets whose scenes' ordered object pairs are probed (any mix of tasks).
        encoder: the relembed checkpoint of the learned relations (see :func:`relprecond.evaluate.resolve_encoder`).
        folds: the k of the k-fold cross-validation by scene.
        untrained_seed: the seed of the untrained encoder of the same architecture.
        device: torch device of the relation embeddings.
    """

    task_files: tuple[Path, ...] = option(help="task files (.mcap of make-task): any mix of sweep, cut, unstack", flag="task")
    encoder: Path | None = option(None, help=f"relembed checkpoint (default: ${ENCODER_VARIABLE}, {DEFAULT_ENCODER})")
    folds: int = option(5, help="k of the k-fold cross-validation by scene", minimum=2)
    untrained_seed: int = option(0, help="seed of the untrained encoder of the same architecture", minimum=0)
    device: str = option("cpu", help="torch device: cpu or cuda:N", parse=argtypes.device)

    def __post_init__(self) -> None:
        object.__setattr__(self, "task_files", tuple(Path(p) for p in self.task_files))
        if not self.task_files:
            raise ValueError("task_files: give at least one task file")
        if isinstance(self.folds, bool) or not isinstance(self.folds, int) or self.folds < 2:
            raise ValueError(f"folds must be an integer >= 2, got {self.folds!r}")
        checks.non_negative_int("untrained_seed", self.untrained_seed)


def _config_of_probe(data: Any) -> Any:
    """The config of a probe's result, or ``data`` itself."""
    if not (isinstance(data, dict) and data.get("format") == PROBE_FORMAT):
        return data
    if not isinstance(data.get("config"), dict):
        raise ValueError(f"a {PROBE_FORMAT} result without its config")
    return data["config"]


def read_probe_config(path: Path) -> ProbeConfig:
    """The :class:`ProbeConfig` of a file: a saved config (:func:`relvox.options.write_config`) or the result
    of ``relprecond probe --out``.

    Raises:
        ValueError: in one line naming the file, for a file that is neither or a bad value.
    """
    return read_config(ProbeConfig, path, unwrap=_config_of_probe)


@dataclass(frozen=True, kw_only=True)
class MakeTaskConfig:
    """One ``make-task`` run of its own pools (not ``--preset``, not ``--scenes-from``).

    Attributes:
        counts: the object counts (distractors for cut) of the pools, one pool each.
        scenes: scenes per pool; family: their shapes and sizes (one of :data:`relprecond.tasks.FAMILIES`);
            part: the part of the splits they are (one of :data:`relprecond.tasks.PARTS`).
        generation: seeds, acceptance, settle check, physics and sensor.
        workers: worker processes (None: one per core; on CUDA :data:`relprecond.make.CUDA_WORKERS`, at most
            half the cores; it does not change the scenes).
    """

    counts: tuple[int, ...] = option((), help="object counts (distractors for cut) of the pools", minimum=0)
    scenes: int = option(20, help="scenes per count", minimum=1)
    family: str = option("standard", help="shapes and sizes", choices=FAMILIES)
    part: str = option("train", help="which part of the splits the scenes are", choices=PARTS)
    generation: GenerationConfig = field(default_factory=GenerationConfig)
    workers: int | None = option(
        None, help="worker processes", minimum=1, default_text="one per core; on CUDA half the cores, at most 8"
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "counts", tuple(self.counts))
        for count in self.counts:
            if isinstance(count, bool) or not isinstance(count, int) or count < 0:
                raise ValueError(f"counts must be integers >= 0, got {count!r}")
        checks.positive_int("scenes", self.scenes)
        _choice("family", self.family, FAMILIES)
        _choice("part", self.part, PARTS)
        _workers(self.workers)

    def pools(self) -> tuple[Pool, ...]:
        """One pool of ``scenes`` scenes per count, in the order of ``counts``."""
        return tuple(Pool(count, self.family, self.part, self.scenes) for count in self.counts)


def _config_of_result(data: Any) -> Any:
    """The config of an evaluation's result (which names its split apart from it), or ``data`` itself."""
    if not (isinstance(data, dict) and data.get("format") == RESULT_FORMAT):
        return data
    config, split = data.get("config"), data.get("split")
    if not isinstance(config, dict) or not isinstance(split, dict) or not isinstance(split.get("name"), str):
        raise ValueError(f"a {RESULT_FORMAT} result without its config and split name")
    return {**config, "split": split["name"]}


def read_eval_config(path: Path) -> EvalConfig:
    """The :class:`EvalConfig` of a file: a saved config (:func:`relvox.options.write_config`) or the result
    of ``relprecond eval --out``.

    Raises:
        ValueError: in one line naming the file, for a file that is neither or a bad value.
    """
    return read_config(EvalConfig, path, unwrap=_config_of_result)


@dataclass(frozen=True, kw_only=True)
class ReproducePreset:
    """How big each stage of ``relprecond reproduce`` is.

    Attributes:
        pair_scenes, held_scenes: pair scenes of the encoder's training data and held-out data.
        encoder: relembed preset name; encoder_epochs: its epochs; encoder_grid: its voxels per axis
            (None: the preset's).
        task_preset: the pools of the task datasets (:data:`relprecond.splits.PRESET_SIZES`).
        splits: the splits evaluated, per task (None: all of the paper's).
        seeds: training runs per cell; folds: the k of the selection's k-fold CV; scale: the plugins'
        training scale (one of :data:`SCALES`); grid_pool: the CNNs' grid pooling.
        ablations: loss presets of extra encoders (Table 4), evaluated with ``ablation_plugins``
            ({task: {split: plugin}}).
        plugins: the plugins evaluated unless the run names its own (None: every registered one).
        oracle_plugins: plugins evaluated a second time on the exact objects' relations (row ``NAME@exact``).
        showcase_scenes: scenes of the relations-decide split (:mod:`relprecond.tasks.showcase`, half of
            them for training; 0: none), evaluated with ``showcase_plugins``.
        showcase_seeds, showcase_folds, showcase_scale: that split's seeds, k-fold and training scale. It is
            measured even where the preset's own splits are not, so by default it gets the paper's recipe
            (10 seeds, 5 folds, up to 200 epochs): its 24 training scenes train in seconds.
        measures: whether the preset's own splits are large enough to measure anything (else the report
            says that they only exercise the pipeline).
    """

    name: str
    pair_scenes: int
    held_scenes: int
    encoder: str
    encoder_epochs: int
    encoder_grid: int | None = None
    task_preset: str
    splits: dict[str, tuple[str, ...]] | None = None
    seeds: int
    folds: int = 5
    scale: str
    grid_pool: int = 1
    ablations: tuple[str, ...] = ()
    plugins: tuple[str, ...] | None = None
    oracle_plugins: tuple[str, ...] = ("gnn_sparse",)
    showcase_scenes: int = 0
    showcase_plugins: tuple[str, ...] = ("gnn_sparse", "discrete_rel", "centroid")
    showcase_seeds: int = 10
    showcase_folds: int = 5
    showcase_scale: str = "paper"
    measures: bool = True
    ablation_plugins: dict[str, dict[str, str]] = field(
        default_factory=lambda: {"cut": {"012-4": "gnn"}, "unstack": {"345-7": "gnn_sparse"}}
    )

    def __post_init__(self) -> None:
        _choice("preset.task_preset", self.task_preset, tuple(PRESET_SIZES))
        _choice("preset.scale", self.scale, SCALES)
        _choice("preset.showcase_scale", self.showcase_scale, SCALES)
        grid = self.encoder_grid
        if grid is not None and (isinstance(grid, bool) or not isinstance(grid, int) or grid < 8):
            raise ValueError(f"preset.encoder_grid must be None or an integer >= 8, got {grid!r}")
        for name, least in (("seeds", 1), ("folds", 2), ("showcase_seeds", 1), ("showcase_folds", 2)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"preset.{name} must be an integer >= {least}, got {value!r}")

    def budget(self, *, showcase: bool) -> tuple[int, int, str]:
        """(seeds, folds, scale) of the cells of a split: the relations-decide split's own, or the preset's."""
        if showcase:
            return self.showcase_seeds, self.showcase_folds, self.showcase_scale
        return self.seeds, self.folds, self.scale


REPRODUCE_PRESETS: dict[str, ReproducePreset] = {
    "demo": ReproducePreset(
        name="demo",
        pair_scenes=600,
        held_scenes=300,
        encoder="cpu-small",
        encoder_epochs=4,
        task_preset="demo",
        splits={"sweep": ("34-4",), "cut": ("01-2",), "unstack": ("345-7",)},
        seeds=1,
        folds=2,
        scale="demo",
        grid_pool=4,
        showcase_scenes=48,
        measures=False,
    ),
    # every split of the paper on two CPU cores: small pools, one seed, short training
    "quick": ReproducePreset(
        name="quick",
        pair_scenes=1500,
        held_scenes=500,
        encoder="cpu-small",
        encoder_epochs=4,
        # 40^3, not cpu-small's 48^3: 0.58 of the encoder's and the relations' convolutions, for the 20
        # minutes; at 40^3 and 4 epochs the small model still learns the relations that decide the
        # relprecond tests' unstacking scenes (tests/relprecond/conftest.py)
        encoder_grid=40,
        task_preset="quick",
        seeds=1,
        folds=3,
        scale="quick",
        grid_pool=4,
        measures=False,
    ),
    # the encoder at 4 epochs: what fits beside the recording, the task files and the cells in 25 minutes on
    # one H100 by the stages' measured rates (an epoch of the 100,000 scenes takes about 0.85 min there)
    "paper": ReproducePreset(
        name="paper",
        pair_scenes=100_000,
        held_scenes=2000,
        encoder="paper",
        encoder_epochs=4,
        task_preset="paper",
        seeds=10,
        folds=5,
        scale="paper",
    ),
    # Table 4 on its own: the encoder and the four ablation encoders at 3 epochs each (what fits beside
    # the recording, the two task files and the cells in 25 minutes on one H100, by the stages' measured
    # rates), each through the ablation's plugin on its split
    "paper-ablations": ReproducePreset(
        name="paper-ablations",
        pair_scenes=100_000,
        held_scenes=2000,
        encoder="paper",
        encoder_epochs=3,
        task_preset="paper",
        splits={"cut": ("012-4",), "unstack": ("345-7",)},
        seeds=10,
        folds=5,
        scale="paper",
        ablations=("predictive-only", "no-contact-predictive", "contrastive-only", "position-only"),
        plugins=("gnn", "gnn_sparse"),
        oracle_plugins=(),
    ),
}


@dataclass(frozen=True, kw_only=True)
class ReproduceConfig:
    """One run of ``relprecond reproduce`` (saved as ``config.json`` beside its report).

    Attributes:
        preset: how big each stage is (default :data:`REPRODUCE_PRESETS` ``demo``).
        plugins: the plugins evaluated (None: every registered one).
        device: the device of every stage: "cpu" or "cuda:N".
        workers: worker processes of the recordings, the task datasets and the cells on the CPU (None: one
            per core, the task datasets on CUDA as ``make-task``'s; the cells' processes run one torch thread
            each, :mod:`relprecond.cells`).
        test_tasks: task files of one's own: every split of their task is also tested on each of them.
        test_part: which of their scenes: "test" (those of the split's test pools) or "all".
        host_cells: on a GPU, the cells of the models that read neither the scene grid nor the scene run
            on the CPU, in ``workers`` processes, while the GPU runs the others' (the 3-D CNNs', which
            need its time most: :func:`relprecond.cells.cell_device`).
    """

    preset: ReproducePreset = field(default_factory=lambda: REPRODUCE_PRESETS["demo"])
    plugins: tuple[str, ...] | None = option(None, help="only these plugins (default: every registered one)")
    device: str = option("cpu", help="cpu or cuda:N (the paper preset wants a GPU)", parse=argtypes.device)
    workers: int | None = option(None, help="CPU worker processes", minimum=1, default_text="one per core")
    test_tasks: tuple[Path, ...] = option(
        (), help="task files of one's own: every split of their task is also tested on each of them", flag="test_task"
    )
    test_part: str = option(
        "test", help="with --test-task: their scenes of each split's test pools, or all of them", choices=TEST_PARTS
    )
    host_cells: bool = option(
        True, help="on a GPU, run the cells of models that read no grid or scene in CPU processes beside the GPU's"
    )

    def __post_init__(self) -> None:
        if self.plugins is not None:
            object.__setattr__(self, "plugins", tuple(self.plugins))
            if not self.plugins:
                raise ValueError("plugins: give at least one (or null for every registered one)")
        object.__setattr__(self, "test_tasks", tuple(Path(p) for p in self.test_tasks))
        _workers(self.workers)
        _choice("test_part", self.test_part, TEST_PARTS)
