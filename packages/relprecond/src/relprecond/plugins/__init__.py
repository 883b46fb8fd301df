"""The plugin registry: built-in and external precondition models, found and asked through pluggy.

Every model comes from a plugin's ``relprecond_models()`` hook (:mod:`relprecond.hookspecs`). The
registry registers relprecond's built-in plugin modules, then loads every entry point of the group
``relprecond`` with pluggy (unless ``RELPRECOND_NO_EXTERNAL_PLUGINS`` is set). A plugin that fails to
import, raises in its hook or returns a malformed spec is reported (``relprecond plugins``) and the other
models work; a name that two plugins give is refused, naming both.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.metadata
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Protocol

import numpy as np
import pluggy

from relprecond import hookspecs
from relprecond.hookspecs import ModelSpec
from relprecond.inputs import INPUTS, SceneInputs
from relprecond.tasks import TASKS
from relsim.provenance import package_versions

ENTRY_POINT_GROUP = hookspecs.PROJECT
#: Set (to anything but "" or "0") to load no external plugins.
DISABLE_EXTERNAL = "RELPRECOND_NO_EXTERNAL_PLUGINS"
#: relprecond's own plugin modules, registered and asked exactly like external ones.
BUILTIN_PLUGINS = (
    "relprecond.plugins.relational",
    "relprecond.plugins.cnn",
    "relprecond.plugins.real2sim",
)


@dataclass(frozen=True)
class ModelContext:
    """What a model factory knows of the run it builds a model for.

    Attributes:
        task: "sweep", "cut" or "unstack".
        label_names: the task's object labels (knife / food / distractor; remove / block; none for sweep),
            the one-hot node labels of :class:`relprecond.inputs.SceneInputs`.
        embedding_size: size of the relation embeddings (with "relations"), else None.
        grid_channels: channels of the scene grid (with "grid"), else None.
        seed: the run's seed (a model draws its initialisation and shuffles from it).
        device: torch device, "cpu" or "cuda:N".
        scale: "paper" (the paper's training settings), "quick" (fewer epochs, for CPUs) or "demo" (a few
            epochs: shows the pipeline, measures nothing).
        readout: how the relational models pool their graph, "mean" (default) or "sum" (the paper's).
    """

    task: str
    label_names: tuple[str, ...]
    embedding_size: int | None
    grid_channels: int | None
    seed: int
    device: str = "cpu"
    scale: str = "paper"
    readout: str = "mean"


class Estimator(Protocol):
    """A precondition model: trained on a split's training scenes, then asked for probabilities."""

    def fit(
        self, train: Sequence[SceneInputs], labels: np.ndarray, validation: Sequence[SceneInputs], validation_labels: np.ndarray
    ) -> None:
        """Train on ``train`` ((N,) bool ``labels``) and ``validation`` together: ``relprecond eval`` hands
        the whole training split over as ``train`` (``validation`` empty); a model that selects its
        hyper-parameters does so by the folds given to ``select``, or by folds of its own."""
        ...

    def predict(self, scenes: Sequence[SceneInputs]) -> np.ndarray:
        """(N,) probabilities in [0, 1] that the precondition holds. It leaves the model as it was: one
        trained model answers for every cell that trains alike (:class:`relprecond.evaluate.TrainedModels`)."""
        ...


class SelectingEstimator(Estimator, Protocol):
    """A model that chooses its hyper-parameters: ``relprecond eval`` calls ``select`` once per cell (on
    the first seed's model, with stratified k-fold rows of the training split), then ``adopt`` on every
    seed's model before ``fit``, so that every model gets the same selection budget and none sees the test."""

    def select(self, train: Sequence[SceneInputs], labels: np.ndarray, folds: Sequence[tuple[np.ndarray, np.ndarray]]) -> dict:
        """Choose by cross-validation over ``folds`` ((training rows, validation rows) of ``train``); returns
        the choice (JSON-compatible)."""
        ...

    def adopt(self, choice: dict) -> None:
        """Use a choice returned by ``select``."""
        ...


class JointEstimator(Estimator, Protocol):
    """A model whose seeds train faster together: ``relprecond eval`` calls ``fit_together`` on the first
    seed's model (after every seed adopted the selection) in place of each seed's ``fit``."""

    def fit_together(self, estimators: Sequence[Estimator], train: Sequence[SceneInputs], labels: np.ndarray) -> None:
        """Fit ``estimators`` (of this model's factory, each with its own seed and the same choice; this
        one among them) on ``train`` ((N,) bool ``labels``) at once, each as its own ``fit`` would."""
        ...


class SavableEstimator(Estimator, Protocol):
    """A model that can be saved once fitted (``relprecond train``) and used again (``relprecond predict``):
    a fresh estimator of the same factory and context, given what ``state`` returned, predicts exactly
    what the fitted one did."""

    def state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(what the fit chose, JSON-compatible; the fitted arrays by name: weights, input scales)."""
        ...

    def restore(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        """Become the fitted model that ``state`` described."""
        ...


@dataclass(frozen=True)
class RegisteredModel:
    """One model of the registry: its name, factory, inputs and where it came from."""

    name: str
    factory: Callable[[ModelContext], Estimator]
    consumes: frozenset[str]
    description: str
    source: str  # the plugin's name (a built-in module's name or an entry point's)
    distribution: str  # the installed distribution that provides it
    version: str
    tasks: frozenset[str] | None = None  # the tasks it applies to (None: all)

    def applies_to(self, task: str) -> bool:
        return self.tasks is None or task in self.tasks

    def settings_digest(self) -> str | None:
        """SHA-256 of the settings its factory holds, where the factory is a method of a dataclass instance
        (the built-ins' configs: architecture, training grid, precision), else None: a cached result is
        kept only where they are the same (:func:`relprecond.cells.cached_result`)."""
        owner = getattr(self.factory, "__self__", None)
        if owner is None or not dataclasses.is_dataclass(owner) or isinstance(owner, type):
            return None
        text = json.dumps(dataclasses.asdict(owner), sort_keys=True, default=repr)
        return hashlib.sha256(text.encode()).hexdigest()


@dataclass
class PluginRegistry:
    """The registered models by name, and the plugins that failed (plugin name -> one-line message).

    Attributes:
        manager: the pluggy plugin manager that holds every plugin that loaded.
        models: the models by name.
        failures: the plugins that failed to import, raised in their hook or returned a malformed spec.
        conflicts: names given by more than one plugin -> the error naming both; such a name cannot be used.
    """

    manager: pluggy.PluginManager
    models: dict[str, RegisteredModel] = field(default_factory=dict)
    failures: dict[str, str] = field(default_factory=dict)
    conflicts: dict[str, str] = field(default_factory=dict)

    def get(self, name: str) -> RegisteredModel:
        """The model ``name``; unknown names list the known ones (and the plugins that failed)."""
        if name in self.conflicts:
            raise ValueError(self.conflicts[name])
        if name not in self.models:
            broken = f"; plugins that failed to load: {', '.join(self.failures)}" if self.failures else ""
            raise ValueError(f"unknown plugin {name!r}; known: {', '.join(sorted(self.models))}{broken}")
        return self.models[name]

    def plugin_origins(self) -> dict[str, tuple[str, str] | None]:
        """Every loaded plugin's name -> (distribution, version) of an external plugin (pluggy's
        :meth:`~pluggy.PluginManager.list_plugin_distinfo`), None for a built-in one."""
        installed = {id(plugin): (dist.project_name, dist.version) for plugin, dist in self.manager.list_plugin_distinfo()}
        return {name: installed.get(id(plugin)) for name, plugin in self.manager.list_name_plugin()}


def _spec_problem(spec: object) -> str | None:
    """What is wrong with one item of a plugin's answer, or None for a well-formed :class:`ModelSpec`
    (a predicate that follows "plugin NAME (ORIGIN) ...")."""
    if not isinstance(spec, ModelSpec):
        return f"returned {type(spec).__name__} {spec!r:.60} among its models, not a relprecond.ModelSpec"
    name = spec.name
    if not isinstance(name, str) or name.split() != [name]:
        return f"returned a model named {name!r}: a model's name is one word"
    if not callable(spec.factory):
        return f"returned model {name!r} whose factory {spec.factory!r:.60} is not callable"
    if not isinstance(spec.description, str):
        return f"returned model {name!r} whose description is {type(spec.description).__name__}, not a string"
    for field_name, known in (("consumes", INPUTS), ("tasks", tuple(TASKS))):
        values = getattr(spec, field_name)
        if values is None and field_name == "tasks":
            continue
        if not isinstance(values, (tuple, list, set, frozenset)) or not all(isinstance(v, str) for v in values):
            return f"returned model {name!r} whose {field_name} is {values!r:.60}, not a tuple of names"
        unknown = sorted(set(values) - set(known))
        if unknown:
            return f"returned model {name!r} whose {field_name} holds unknown names {unknown}; known: {', '.join(known)}"
    return None


def _add_plugin(registry: PluginRegistry, name: str, load: Callable[[], object], answers: list[object], origin: str) -> None:
    """Register the plugin ``name`` by ``load`` and add the models its hook returned.

    Args:
        load: registers the plugin with ``registry.manager`` (importing it first).
        answers: the results of the historic hook call so far; what ``load`` appends is this plugin's.
        origin: where the plugin comes from, for messages ("built-in" or a distribution and version).
    """
    manager, start = registry.manager, len(answers)
    try:
        load()
    except Exception as error:  # a broken plugin must not take the others down
        step = "its relprecond_models hook failed" if manager.has_plugin(name) else "failed to import"
        if manager.has_plugin(name):
            manager.unregister(name=name)
        registry.failures[name] = f"plugin {name} ({origin}) {step}: {type(error).__name__}: {error}"
        return
    specs: list[ModelSpec] = []
    for answer in answers[start:]:
        if isinstance(answer, (list, tuple)):
            problem = next((p for p in map(_spec_problem, answer) if p is not None), None)
            specs += answer
        else:
            problem = f"returned {type(answer).__name__} from relprecond_models, not a list of relprecond.ModelSpec"
        if problem is not None:
            manager.unregister(name=name)
            registry.failures[name] = f"plugin {name} ({origin}) {problem}"
            return
    if not manager.has_plugin(name):  # nothing was registered under the name: no models
        return
    installed = registry.plugin_origins()[name]
    if installed is None:  # a built-in; a source checkout on the path has no version: "not installed"
        installed = ("relprecond", package_versions(("relprecond",))["relprecond"])
    distribution, version = installed
    for spec in specs:
        if spec.name in registry.conflicts:
            continue
        if spec.name in registry.models:
            other = registry.models.pop(spec.name)
            other_origin = "built-in" if other.source in BUILTIN_PLUGINS else f"{other.distribution} {other.version}"
            registry.conflicts[spec.name] = (
                f"model name {spec.name!r} is given by two plugins, {other.source} ({other_origin}) and {name} ({origin}): "
                "neither is used"
            )
            continue
        registry.models[spec.name] = RegisteredModel(
            spec.name,
            spec.factory,
            frozenset(spec.consumes),
            spec.description,
            name,
            distribution,
            version,
            None if spec.tasks is None else frozenset(spec.tasks),
        )


def _register_module(manager: pluggy.PluginManager, name: str) -> None:
    manager.register(importlib.import_module(name), name=name)


def load_registry(*, external: bool | None = None) -> PluginRegistry:
    """Register every plugin and collect its models.

    Args:
        external: load the entry-point plugins (default: unless ``RELPRECOND_NO_EXTERNAL_PLUGINS`` is set).
    """
    if external is None:
        external = os.environ.get(DISABLE_EXTERNAL, "") in ("", "0")
    manager = pluggy.PluginManager(hookspecs.PROJECT)
    manager.add_hookspecs(hookspecs)
    registry = PluginRegistry(manager)
    answers: list[object] = []
    # Historic: pluggy calls the hook of each plugin as it is registered, so what a plugin returns is
    # known to be its own, and a plugin that raises is left out alone.
    manager.hook.relprecond_models.call_historic(result_callback=answers.append)
    for name in BUILTIN_PLUGINS:
        _add_plugin(registry, name, partial(_register_module, manager, name), answers, "built-in")
    if not external:
        return registry
    for entry in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        origin = f"{entry.dist.name} {entry.dist.version}" if entry.dist is not None else "unknown distribution"
        if manager.has_plugin(entry.name):  # pluggy's loader would skip it without a word
            registry.failures[f"{entry.name} ({origin})"] = (
                f"plugin {entry.name} ({origin}) is not loaded: another plugin has that entry-point name"
            )
            continue
        _add_plugin(
            registry,
            entry.name,
            partial(manager.load_setuptools_entrypoints, ENTRY_POINT_GROUP, name=entry.name),
            answers,
            origin,
        )
    return registry
