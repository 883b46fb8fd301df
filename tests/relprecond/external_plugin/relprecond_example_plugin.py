"""An external relprecond plugin, installed by the tests as a distribution (the dist-info beside it)."""

import numpy as np

from relprecond import ModelSpec, hookimpl


class MajorityClass:
    """The majority class of the training labels, for every scene that has a sensed object."""

    def fit(self, train, labels, validation, validation_labels) -> None:
        self.value = float(np.mean(labels) >= 0.5)

    def predict(self, scenes) -> np.ndarray:
        return np.array([self.value if len(s.centroids) else 0.0 for s in scenes])


@hookimpl
def relprecond_models() -> list[ModelSpec]:
    return [
        ModelSpec(
            name="example_majority",
            factory=lambda context: MajorityClass(),
            consumes=("centroids",),
            description="the training split's majority class (an external plugin)",
        )
    ]
