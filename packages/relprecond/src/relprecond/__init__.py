"""relprecond: skill preconditions from object relations.

The synthetic tasks of the paper (sweeping, food cutting, block unstacking) with ground truth from
physics or explicit rules and voxels from a noisy multi-camera sensor (``relprecond make-task``); the
paper's models as plugins (``relprecond eval``); saved models that answer for new scenes
(:class:`Precondition`, ``relprecond train`` and ``predict``).
"""

from relprecond.hookspecs import ModelSpec, hookimpl
from relprecond.schema import TASK_FORMAT, TaskScene
from relprecond.splits import SPLITS, Split, split_named

__version__ = "0.1.0"

__all__ = ["SPLITS", "TASK_FORMAT", "ModelSpec", "Precondition", "Split", "TaskScene", "Verdict", "hookimpl", "split_named"]


def __getattr__(name: str):
    # torch and the plugins load only when a saved model is asked for, not with every task file.
    if name in ("Precondition", "Verdict"):
        from relprecond import precondition

        return getattr(precondition, name)
    raise AttributeError(f"module 'relprecond' has no attribute {name!r}")
