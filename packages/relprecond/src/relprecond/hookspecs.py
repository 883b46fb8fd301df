"""The hook specifications of relprecond's plugins (pluggy project name "relprecond").

A plugin is a module (or any object) with functions marked ``@relprecond.hookimpl``; relprecond's own
models are plugin modules exactly like external ones (:data:`relprecond.plugins.BUILTIN_PLUGINS`). External
plugins are found through the entry-point group ``relprecond`` (``[project.entry-points.relprecond]``
in their pyproject.toml); ``RELPRECOND_NO_EXTERNAL_PLUGINS=1`` turns that off.

A minimal external plugin::

    import relprecond

    class Always:  # an Estimator
        def fit(self, train, labels, validation, validation_labels): ...
        def predict(self, scenes): return [1.0] * len(scenes)

    @relprecond.hookimpl
    def register_models(register):
        register("always", lambda context: Always(), consumes=(), description="predicts success")
"""

from __future__ import annotations

from collections.abc import Callable

import pluggy

hookspec = pluggy.HookspecMarker("relprecond")
hookimpl = pluggy.HookimplMarker("relprecond")


@hookspec
def register_models(register: Callable[..., None]) -> None:
    """Register precondition models.

    Call ``register(name, factory, *, consumes, description="", tasks=None)`` once per model:

    - ``name`` (str): the model's name on the command line (``relprecond eval --plugin NAME``); it must
      be unique over all plugins (a duplicate is an error that names both).
    - ``factory`` (``Callable[[ModelContext], Estimator]``): builds a fresh, untrained model for one run
      (one task, split and seed; see :class:`relprecond.plugins.ModelContext` and
      :class:`relprecond.plugins.Estimator`). A model that also has ``select`` and ``adopt``
      (:class:`relprecond.plugins.SelectingEstimator`) has its hyper-parameters chosen once per cell by
      k-fold cross-validation of the training split. A model that also has ``state`` and ``restore``
      (:class:`relprecond.plugins.SavableEstimator`) can be saved by ``relprecond train`` and used by
      ``relprecond predict``.
    - ``consumes`` (iterable of str): what the model reads of a scene, any of
      :data:`relprecond.inputs.INPUTS` ("relations", "coverage", "discrete", "centroids", "boxes",
      "distances", "grid", "scene"); the framework computes only these.
    - ``description`` (str): one line for ``relprecond plugins``.
    - ``tasks`` (iterable of str or None): the tasks the model applies to (None: all); on others it is
      reported as not applicable (N/A), as the paper reports Real2Sim on cutting.
    """
