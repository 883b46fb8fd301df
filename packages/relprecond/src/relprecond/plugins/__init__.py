"""The plugin registry: built-in and external precondition models, found and registered through pluggy.

Every model is registered by a plugin's ``register_models(register)`` hook (:mod:`relprecond.hookspecs`).
The registry loads relprecond's built-in plugin modules, then every entry point of the group
``relprecond`` (unless ``RELPRECOND_NO_EXTERNAL_PLUGINS`` is set), calls each plugin's hook on its own
so that every model knows where it came from, and keeps going when a plugin fails to import or to
register: the failure is reported (``relprecond plugins``) and the other models work.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pluggy

from relprecond import hookspecs
from relprecond.inputs import INPUTS, SceneInputs

ENTRY_POINT_GROUP = "relprecond"
#: Set (to anything but "" or "0") to load no external plugins.
DISABLE_EXTERNAL = "RELPRECOND_NO_EXTERNAL_PLUGINS"
#: relprecond's own plugin modules, registered exactly like external ones.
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
        """(N,) probabilities in [0, 1] that the precondition holds."""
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
    source: str  # the plugin's name (a module or entry-point name)
    distribution: str  # the installed distribution that provides it
    version: str
    tasks: frozenset[str] | None = None  # the tasks it applies to (None: all)

    def applies_to(self, task: str) -> bool:
        return self.tasks is None or task in self.tasks


@dataclass
class PluginRegistry:
    """The registered models by name, and the plugins that failed (source -> message)."""

    models: dict[str, RegisteredModel] = field(default_factory=dict)
    failures: dict[str, str] = field(default_factory=dict)
    #: Names registered by more than one plugin -> the error naming both; such a name cannot be used.
    conflicts: dict[str, str] = field(default_factory=dict)

    def get(self, name: str) -> RegisteredModel:
        """The model ``name``; unknown names list the known ones (and the plugins that failed)."""
        if name in self.conflicts:
            raise ValueError(self.conflicts[name])
        if name not in self.models:
            broken = f"; plugins that failed to load: {', '.join(self.failures)}" if self.failures else ""
            raise ValueError(f"unknown plugin {name!r}; known: {', '.join(sorted(self.models))}{broken}")
        return self.models[name]


def _distribution_of(module: Any) -> tuple[str, str]:
    """(distribution, version) that installed ``module``'s top-level package."""
    top = getattr(module, "__name__", type(module).__module__).split(".")[0]
    # Editable installs are not in packages_distributions(); most distributions are named as their package.
    names = [top, *importlib.metadata.packages_distributions().get(top, [])]
    for name in names:
        try:
            return name, importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return top, "unknown"


def _external_plugins(failures: dict[str, str]) -> list[tuple[str, Any, str, str]]:
    """(name, plugin object, distribution, version) of every loadable entry point of the group."""
    found = []
    for entry in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        distribution = entry.dist.name if entry.dist is not None else "unknown"
        version = entry.dist.version if entry.dist is not None else "unknown"
        try:
            found.append((entry.name, entry.load(), distribution, version))
        except Exception as error:  # a broken plugin must not take the others down
            failures[entry.name] = f"from {distribution} {version}: failed to import: {type(error).__name__}: {error}"
    return found


def load_registry(*, external: bool | None = None, builtins: Sequence[str] = BUILTIN_PLUGINS) -> PluginRegistry:
    """Find, load and register every plugin's models.

    Args:
        external: load the entry-point plugins (default: unless ``RELPRECOND_NO_EXTERNAL_PLUGINS`` is set).
        builtins: the built-in plugin modules.
    """
    if external is None:
        external = os.environ.get(DISABLE_EXTERNAL, "") in ("", "0")
    manager = pluggy.PluginManager("relprecond")
    manager.add_hookspecs(hookspecs)
    registry = PluginRegistry()
    plugins: list[tuple[str, Any, str, str]] = []
    for name in builtins:
        module = importlib.import_module(name)
        plugins.append((name, module, *_distribution_of(module)))
    if external:
        plugins += _external_plugins(registry.failures)
    for name, plugin, distribution, version in plugins:
        try:
            manager.register(plugin, name=name)
        except ValueError as error:  # pluggy refuses a plugin registered twice
            registry.failures[name] = f"from {distribution} {version}: {error}"
            continue
        for implementation in manager.hook.register_models.get_hookimpls():
            if implementation.plugin is not plugin:
                continue

            def register(
                model_name: str,
                factory: Callable[[ModelContext], Estimator],
                *,
                consumes: Iterable[str],
                description: str = "",
                tasks: Iterable[str] | None = None,
                _source: str = name,
                _distribution: str = distribution,
                _version: str = version,
            ) -> None:
                consumed = frozenset(consumes)
                unknown = sorted(consumed - set(INPUTS))
                if unknown:
                    raise ValueError(f"model {model_name!r} consumes unknown inputs {unknown}; known: {', '.join(INPUTS)}")
                if model_name in registry.models:
                    other = registry.models[model_name]
                    message = (
                        f"model name {model_name!r} is registered twice: by {other.source} ({other.distribution}) "
                        f"and by {_source} ({_distribution})"
                    )
                    registry.conflicts[model_name] = message
                    raise ValueError(message)
                registry.models[model_name] = RegisteredModel(
                    model_name,
                    factory,
                    consumed,
                    description,
                    _source,
                    _distribution,
                    _version,
                    None if tasks is None else frozenset(tasks),
                )

            try:
                implementation.function(register=register)
            except Exception as error:
                registry.failures[name] = (
                    f"from {distribution} {version}: register_models failed: {type(error).__name__}: {error}"
                )
    return registry
