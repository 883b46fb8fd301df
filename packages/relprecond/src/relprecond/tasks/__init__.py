"""The three tasks of the paper, regenerated synthetically: sweeping, food cutting, block unstacking."""

from __future__ import annotations

from relprecond.tasks.common import FAMILIES, PARTS, GenerationConfig, Pool, SensingConfig, TaskGenerator
from relprecond.tasks.cut import CutConfig, CutTask
from relprecond.tasks.sweep import SweepConfig, SweepTask
from relprecond.tasks.unstack import UnstackConfig, UnstackTask

#: The task generators by name (the CLI's names).
TASKS: dict[str, type] = {"sweep": SweepTask, "cut": CutTask, "unstack": UnstackTask}


def task_generator(name: str) -> TaskGenerator:
    """The generator of task ``name`` with its default config; unknown names list the known ones."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return TASKS[name]()


__all__ = [
    "FAMILIES",
    "PARTS",
    "TASKS",
    "CutConfig",
    "CutTask",
    "GenerationConfig",
    "Pool",
    "SensingConfig",
    "SweepConfig",
    "SweepTask",
    "TaskGenerator",
    "UnstackConfig",
    "UnstackTask",
    "task_generator",
]
