"""Learned preconditions that are kept and used: ``relprecond train`` fits and saves one, ``relprecond
predict`` and :meth:`Precondition.predict` answer for new scenes.

A saved model (a ``.relp`` file, :mod:`relprecond.modelfile`) holds every seed's fitted model, its input
standardisation and a card (plugin, task, inputs and grid, encoder SHA-256, training split and digest,
selection, threshold, answering seed). Predictions of a loaded model are its fit's, bit-exact on the CPU.
The format and the card: docs/design/saved-models.md.
"""

from __future__ import annotations

import hashlib
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from relprecond.config import EvalConfig
from relprecond.evaluate import THRESHOLD, Cell, fit_models, open_cell, resolve_encoder, task_of
from relprecond.inputs import ENCODER_INPUTS, Encoder, SensedScene, build_inputs, compute_relations, visible_objects
from relprecond.modelfile import MODEL_FORMAT, read_model, write_model
from relprecond.plugins import ModelContext, PluginRegistry, RegisteredModel, SavableEstimator, load_registry
from relprecond.schema import TaskScene
from relprecond.stats import f1_scores
from relsim.provenance import package_versions, source_revision
from relvox import Grid


@dataclass(frozen=True)
class Verdict:
    """A precondition's answer for one scene: the probability that it holds, and whether it does (the
    probability at least the model's threshold)."""

    probability: float
    holds: bool


def scenes_digest(scenes: Sequence[TaskScene]) -> str:
    """SHA-256 of scenes' indices, labels and sensed masks (the training scenes' fingerprint)."""
    digest = hashlib.sha256()
    for scene in scenes:
        digest.update(f"{scene.index}:{int(scene.label)}:{scene.masks.shape}".encode())
        digest.update(np.packbits(scene.masks).tobytes())
    return digest.hexdigest()


def _log_loss(truth: np.ndarray, probability: np.ndarray) -> float:
    clipped = np.clip(probability, 1e-7, 1 - 1e-7)
    return float(-np.mean(np.where(truth, np.log(clipped), np.log(1 - clipped))))


def _grid_card(grid: Grid) -> dict[str, Any]:
    return {"shape": list(grid.shape), "voxel_size": float(grid.voxel_size), "lower": [float(v) for v in grid.lower]}


def _same_grid(grid: Grid, card: dict[str, Any]) -> bool:
    return (
        list(grid.shape) == list(card["shape"])
        and abs(float(grid.voxel_size) - float(card["voxel_size"])) <= 1e-12
        and np.allclose(np.asarray(grid.lower, float), np.asarray(card["lower"], float), rtol=0, atol=1e-9)
    )


def _grid_text(card: dict[str, Any]) -> str:
    return f"{tuple(card['shape'])} voxels of {card['voxel_size']} m from {tuple(card['lower'])}"


@dataclass
class Precondition:
    """A fitted precondition model of every seed, with its card.

    Attributes:
        card: what the model is and how it was made (see the module docstring).
        states: seed -> (meta, arrays) of the seed's fitted model (``SavableEstimator.state``).
        models: seed -> the fitted estimator.
        encoder: the relation encoder (None if the model reads no relations).
        registered: the plugin's registered model.
        device: torch device of the models and the encoder.
    """

    card: dict[str, Any]
    states: dict[int, tuple[dict[str, Any], dict[str, np.ndarray]]]
    models: dict[int, Any]
    encoder: Encoder | None
    registered: RegisteredModel
    device: str = "cpu"
    path: Path | None = field(default=None)

    # --- what it is

    @property
    def task(self) -> str:
        return str(self.card["task"]["kind"])

    @property
    def label_names(self) -> tuple[str, ...]:
        return tuple(self.card["task"]["label_names"])

    @property
    def seed(self) -> int:
        """The seed that answers unless another is asked for."""
        return int(self.card["chosen_seed"])

    @property
    def threshold(self) -> float:
        return float(self.card["threshold"])

    def describe(self) -> str:
        """One line: plugin, task, split, seeds, encoder."""
        card = self.card
        encoder = f", encoder {card['encoder']['sha256'][:12]}" if card.get("encoder") else ""
        return (
            f"{card['plugin']['name']} on {self.task} split {card['training']['split']['name']} "
            f"({card['training']['scenes']} scenes), {len(self.models)} seeds (answering: {self.seed}){encoder}"
        )

    # --- saving and loading

    def save(self, path: Path) -> Path:
        """Write the model to ``path`` (beside it, then renamed over it)."""
        arrays: dict[str, np.ndarray] = {}
        metas: dict[str, Any] = {}
        for seed, (meta, seed_arrays) in self.states.items():
            metas[str(seed)] = meta
            arrays.update({f"seed{seed}/{name}": value for name, value in seed_arrays.items()})
        write_model(Path(path), {**self.card, "states": metas}, arrays)
        self.path = Path(path)
        return self.path

    @classmethod
    def load(
        cls,
        path: Path,
        *,
        encoder: Path | None = None,
        device: str = "cpu",
        registry: PluginRegistry | None = None,
    ) -> Precondition:
        """A saved model, its plugin and (if it reads relations) its encoder: ``encoder``, else the path
        on the card, else $RELPRECOND_ENCODER or runs/encoder/checkpoint.pt; an encoder whose SHA-256 is
        not the card's is refused.

        Raises:
            ValueError: a damaged, cut-off or foreign file, an unknown plugin, or a wrong or missing encoder.
        """
        path = Path(path)
        card, arrays = read_model(path)
        registry = registry if registry is not None else load_registry()
        try:
            registered = registry.get(card["plugin"]["name"])
            context = card["context"]
            task, label_names = str(card["task"]["kind"]), tuple(card["task"]["label_names"])
            contexts = {
                int(seed): ModelContext(
                    task,
                    label_names,
                    context["embedding_size"],
                    context["grid_channels"],
                    int(seed),
                    device,
                    context["scale"],
                    context["readout"],
                )
                for seed in card["seeds_fitted"]
            }
            metas = card["states"]
            consumes = frozenset(card["inputs"]["consumes"])
            if card.get("encoder") is not None and not {"sha256", "path"} <= set(card["encoder"]):
                raise KeyError("encoder.sha256 or encoder.path")
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path}: its card is incomplete or does not fit this relprecond ({error})") from None
        if consumes != registered.consumes:
            raise ValueError(
                f"{path} was trained on the inputs {', '.join(sorted(consumes))} of plugin {registered.name}, which now "
                f"reads {', '.join(sorted(registered.consumes))} ({registered.distribution} {registered.version}): train it again"
            )
        if card["plugin"].get("version") != registered.version:
            warnings.warn(
                f"{path} was trained with {registered.name} {card['plugin'].get('version')}; this is {registered.version}",
                stacklevel=2,
            )
        loaded = _load_encoder(card, path, encoder, device) if card.get("encoder") else None
        models, states = {}, {}
        for seed, seed_context in contexts.items():
            prefix = f"seed{seed}/"
            seed_arrays = {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
            estimator = cast(SavableEstimator, registered.factory(seed_context))  # its plugin saved it
            try:
                estimator.restore(metas[str(seed)], seed_arrays)
            except (KeyError, ValueError) as error:
                raise ValueError(f"{path}: seed {seed}'s model does not load: {error}") from None
            models[seed], states[seed] = estimator, (metas[str(seed)], seed_arrays)
        return cls({k: v for k, v in card.items() if k != "states"}, states, models, loaded, registered, device, path)

    # --- answers

    def fitted(self, seed: int | None = None) -> Any:
        """The fitted estimator of ``seed`` (default: the card's)."""
        seed = self.seed if seed is None else seed
        if seed not in self.models:
            raise ValueError(f"the model has no seed {seed}; its seeds: {', '.join(map(str, sorted(self.models)))}")
        return self.models[seed]

    def check_scene(self, scene: SensedScene) -> None:
        """Refuse a scene the model cannot answer for: masks on another grid, fewer than 2 objects seen,
        labels the model does not know."""
        grid_card = self.card["inputs"]["grid"]
        if not _same_grid(scene.grid, grid_card):
            raise ValueError(
                f"scene {scene.index}: its masks are on the grid {tuple(scene.grid.shape)} voxels of {scene.grid.voxel_size} m "
                f"from {tuple(float(v) for v in scene.grid.lower)}; the model was trained on {_grid_text(grid_card)}"
            )
        unknown = sorted({str(label) for label in scene.labels if label is not None and label not in self.label_names})
        if unknown:
            known = ", ".join(self.label_names) or "none"
            raise ValueError(f"scene {scene.index}: object labels {', '.join(unknown)} are not the model's ({known})")
        seen = len(visible_objects(scene))
        if seen < 2:
            raise ValueError(f"scene {scene.index}: {seen} object seen (a non-empty mask); a precondition needs at least 2")

    def probabilities(
        self,
        scenes: Sequence[TaskScene | SensedScene],
        *,
        seed: int | None = None,
        relations: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
        progress: bool = False,
    ) -> np.ndarray:
        """(N,) probability that the precondition holds in each scene (the seed ``seed``, else the card's).

        Args:
            scenes: task files' scenes or :class:`relprecond.inputs.SensedScene` of one's own masks.
            relations: the scenes' relations where already computed (a task file's cache); else they are
                computed from the masks with the encoder.
        """
        model = self.fitted(seed)
        sensed = [SensedScene.of(s) for s in scenes]
        for scene in sensed:
            self.check_scene(scene)
        consumes = self.registered.consumes
        if consumes & ENCODER_INPUTS and relations is None:
            assert self.encoder is not None
            source = self.card["inputs"]["relations"]
            relations = compute_relations(sensed, self.encoder, device=self.device, progress=progress, source=source)
        inputs = build_inputs(
            sensed, consumes, self.label_names, relations=relations, grid_pool=int(self.card["inputs"]["grid_pool"])
        )
        return np.asarray(model.predict(inputs), dtype=np.float64)

    def predict(
        self, masks: np.ndarray | Sequence[np.ndarray], labels: Sequence[str | None], grid: Grid, *, seed: int | None = None
    ) -> Verdict:
        """The answer for one scene seen by one's own perception.

        Args:
            masks: (N, L, W, H) bool sensed masks of the scene's objects in the workspace ``grid``.
            labels: (N,) the objects' task labels (e.g. "remove" and "block" for unstacking; None for sweeping).
            grid: the workspace grid of the masks: the one the model was trained on.
        """
        masks = np.asarray(masks)
        if masks.ndim != 4 or masks.dtype != bool:
            raise ValueError(f"masks must be a boolean (N, L, W, H) array, got {masks.dtype} {masks.shape}")
        if masks.shape[1:] != tuple(grid.shape):
            raise ValueError(f"masks of shape {masks.shape[1:]} are not on the grid of {tuple(grid.shape)} voxels given")
        if len(labels) != len(masks):
            raise ValueError(f"give one label per mask: {len(labels)} labels for {len(masks)} masks")
        probability = float(self.probabilities([SensedScene(0, masks, tuple(labels), grid)], seed=seed)[0])
        return Verdict(probability, probability >= self.threshold)


def _load_encoder(card: dict[str, Any], path: Path, given: Path | None, device: str) -> Encoder:
    """The encoder of the card's digest: ``given``, else the card's path, else the default places."""
    wanted = str(card["encoder"]["sha256"])
    if given is not None:
        candidates = [Path(given)]
    else:
        recorded = Path(card["encoder"]["path"])
        candidates = [recorded] if recorded.is_file() else []
        try:
            candidates.append(resolve_encoder(None))
        except ValueError:
            pass
    for candidate in candidates:
        try:
            encoder = Encoder.load(candidate, device=device)
        except ValueError:
            if given is not None:
                raise
            continue  # a damaged checkpoint where the card points: the default places may hold the right one
        if encoder.digest == wanted:
            return encoder
        if given is not None:
            raise ValueError(
                f"--encoder {given} (sha256 {encoder.digest[:12]}...) is not the encoder {path} was trained with "
                f"(sha256 {wanted[:12]}..., {card['encoder']['path']})"
            )
    tried = ", ".join(str(c) for c in candidates) or "none found"
    raise ValueError(
        f"{path} needs the encoder {card['encoder']['path']} (sha256 {wanted[:12]}...); tried {tried}: pass --encoder"
    )


def train_precondition(config: EvalConfig, *, registry: PluginRegistry | None = None, progress: bool = False) -> Precondition:
    """Fit ``config.plugin`` on the split's training scenes of ``config.task_file``, every seed, for keeping
    (the split's test scenes are not read)."""
    if config.test_task is not None:
        raise ValueError("training reads the training split only: leave out the test task")
    start = time.perf_counter()

    def savable(cell: Cell) -> None:  # before the relations are computed
        if not cell.model.applies_to(cell.task):
            raise ValueError(f"plugin {cell.model.name} does not apply to {cell.task}")
        probe = cell.model.factory(cell.contexts(config, None)[0])
        if not (callable(getattr(probe, "state", None)) and callable(getattr(probe, "restore", None))):
            raise ValueError(f"plugin {cell.model.name} cannot be saved: its model has no state() and restore()")

    cell = open_cell(config, registry=registry, progress=progress, needs_test=False, check=savable)
    train_inputs = cell.inputs(cell.train, config)
    grid_channels = train_inputs[0].grid.shape[0] if train_inputs[0].grid is not None else None
    estimators, selection = fit_models(cell, config, train_inputs, progress=progress)
    truth = np.array([s.label for s in cell.train])
    seeds, states = [], {}
    models: dict[int, SavableEstimator] = {}
    for seed, estimator in zip(config.seeds, estimators, strict=True):
        probability = np.asarray(estimator.predict(train_inputs), dtype=np.float64)
        f1, weighted = f1_scores(truth, probability >= THRESHOLD)
        seeds.append(
            {"seed": seed, "train_log_loss": _log_loss(truth, probability), "train_f1": f1, "train_weighted_f1": weighted}
        )
        states[seed] = estimator.state()
    # The models handed back are restored from the states, as a loaded file's are (and keep no scene).
    for context in cell.contexts(config, grid_channels):
        models[context.seed] = cast(SavableEstimator, cell.model.factory(context))  # savable() checked the plugin
        models[context.seed].restore(*states[context.seed])
    chosen = min(seeds, key=lambda entry: entry["train_log_loss"])["seed"]
    model = cell.model
    card: dict[str, Any] = {
        "format": MODEL_FORMAT,
        "plugin": {"name": model.name, "source": model.source, "distribution": model.distribution, "version": model.version},
        "task": {"kind": cell.task, "label_names": list(cell.label_names)},
        "context": {
            "embedding_size": cell.encoder.embedding_size if cell.encoder is not None else None,
            "grid_channels": grid_channels,
            "scale": config.scale,
            "readout": config.readout,
        },
        "inputs": {
            "consumes": sorted(model.consumes),
            "grid": _grid_card(cell.train[0].grid),
            "grid_pool": config.grid_pool,
            "relations": config.relations,
        },
        "encoder": None
        if cell.encoder is None
        else {"path": str(cell.encoder.path), "sha256": cell.encoder.digest, "epoch": cell.encoder.run.epoch},
        "training": {
            "task_file": {"path": str(config.task_file), "sha256": cell.task_digest},
            "split": {"name": cell.split.name, "description": cell.split.describe()},
            "scenes": len(cell.train),
            "positive": int(truth.sum()),
            "scenes_sha256": scenes_digest(cell.train),
            "folds": config.folds,
        },
        "selection": selection,
        "seeds": seeds,
        "seeds_fitted": list(config.seeds),
        "chosen_seed": chosen,
        "chosen_by": "the lowest log loss on the training split",
        "threshold": THRESHOLD,
        "seconds": time.perf_counter() - start,
        "versions": package_versions(("relprecond", "relembed", "relsim", "relvox", "torch", "numpy")),
        "source_revision": source_revision(),
    }
    return Precondition(card, states, models, cell.encoder, model, config.device)


def check_task_file(precondition: Precondition, metadata: dict[str, str], path: Path) -> None:
    """Refuse a task file the model cannot answer for (another task kind or other label names)."""
    from relprecond.tasks import task_generator

    task = task_of(metadata, path)
    if task != precondition.task:
        raise ValueError(f"{path} holds {task} scenes, but the model answers for {precondition.task}")
    names = tuple(task_generator(task).label_names)
    if names != precondition.label_names:
        raise ValueError(f"{path}: its labels {names} are not the model's {precondition.label_names}")
