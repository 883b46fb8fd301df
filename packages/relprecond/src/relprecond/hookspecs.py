"""The hook specification of relprecond's plugins (pluggy project "relprecond") and what the hook returns.

A plugin is a module whose ``relprecond_models`` function, marked ``@relprecond.hookimpl``, returns its
models as :class:`ModelSpec` values. relprecond's own models (:data:`relprecond.plugins.BUILTIN_PLUGINS`)
are plugins exactly like external ones, which are found through the entry-point group ``relprecond``;
docs/plugins.md shows how to write one.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    from relprecond.plugins import Estimator, ModelContext

#: The pluggy project name, and the entry-point group of external plugins.
PROJECT = "relprecond"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@dataclass(frozen=True, kw_only=True)
class ModelSpec:
    """One precondition model of a plugin.

    Attributes:
        name: the model's name on the command line (``relprecond eval --plugin NAME``); unique over all
            plugins (a name that two plugins give can be used from neither, and the error names both).
        factory: builds a fresh, untrained model for one run (one task, training split and seed; see
            :class:`relprecond.plugins.ModelContext` and :class:`relprecond.plugins.Estimator`). A model
            that also has ``select`` and ``adopt`` (:class:`relprecond.plugins.SelectingEstimator`) has its
            hyper-parameters chosen once per cell by k-fold cross-validation of the training split; one
            that also has ``state`` and ``restore`` (:class:`relprecond.plugins.SavableEstimator`) can be
            saved by ``relprecond train`` and used by ``relprecond predict``.
        consumes: what the model reads of a scene, any of :data:`relprecond.inputs.INPUTS`; the framework
            computes only these.
        description: one line for ``relprecond plugins``.
        tasks: the tasks the model applies to (None: all); on others it is reported as not applicable
            (N/A), as the paper reports Real2Sim on cutting.
    """

    name: str
    factory: Callable[[ModelContext], Estimator]
    consumes: Collection[str]
    description: str = ""
    tasks: Collection[str] | None = None


@hookspec(historic=True)
def relprecond_models() -> Sequence[ModelSpec]:
    """The plugin's precondition models (a list, empty for none).

    Historic: relprecond's loader asks every plugin as it is registered, so each model is known to come
    from the plugin that returned it.
    """
    raise NotImplementedError  # a hook specification: plugins implement it
