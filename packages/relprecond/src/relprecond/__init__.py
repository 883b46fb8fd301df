"""relprecond: skill preconditions from object relations.

The synthetic tasks of the paper (sweeping, food cutting, block unstacking) with ground truth from
physics or explicit rules and voxels from a noisy multi-camera sensor; ``relprecond make-task``.
"""

from relprecond.hookspecs import hookimpl
from relprecond.schema import TASK_FORMAT, TaskScene
from relprecond.splits import SPLITS, Split, split_named

__version__ = "0.1.0"

__all__ = ["SPLITS", "TASK_FORMAT", "Split", "TaskScene", "hookimpl", "split_named"]
