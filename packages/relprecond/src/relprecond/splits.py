"""The paper's train/test splits of each task, and the preset pools of scenes they draw from.

A split trains on some pools of a task dataset and tests on others: pools are (count, family, part),
and a scene's pool is stored with it, so a split is a pair of filters over one task file. Train and
test scenes never overlap (the parts differ). The counts are objects for sweeping and unstacking and
distractors for cutting, as in the paper's tables (Table 1: sweeping and cutting; Tables 2 to 4:
unstacking).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from relprecond.schema import TaskScene
from relprecond.tasks.common import Pool


@dataclass(frozen=True)
class Split:
    """Train on the ``train`` (count, family) pools' training scenes, test on the ``test`` ones' test scenes."""

    name: str
    task: str
    train: tuple[tuple[int, str], ...]
    test: tuple[tuple[int, str], ...]
    table: str  # where the paper reports it

    def is_train(self, scene: TaskScene) -> bool:
        return scene.part == "train" and (scene.count, scene.family) in self.train

    def is_test(self, scene: TaskScene) -> bool:
        return scene.part == "test" and (scene.count, scene.family) in self.test

    def describe(self) -> str:
        def pools(items: Sequence[tuple[int, str]]) -> str:
            return ", ".join(f"{count}" + ("" if family == "standard" else f" ({family})") for count, family in items)

        return f"train {pools(self.train)} -> test {pools(self.test)}"


S, D = "standard", "different"
#: The paper's splits by task, then name.
SPLITS: dict[str, dict[str, Split]] = {
    "sweep": {
        "34-4": Split("34-4", "sweep", ((3, S), (4, S)), ((4, S),), "Table 1"),
        "34-6": Split("34-6", "sweep", ((3, S), (4, S)), ((6, S),), "Table 1"),
        "34-6diff": Split("34-6diff", "sweep", ((3, S), (4, S)), ((6, D),), "Table 1"),
    },
    "cut": {
        "01-2": Split("01-2", "cut", ((0, S), (1, S)), ((2, S),), "Table 1"),
        "012-3": Split("012-3", "cut", ((0, S), (1, S), (2, S)), ((3, S),), "Table 1; appendix cutting table"),
        "012-4": Split("012-4", "cut", ((0, S), (1, S), (2, S)), ((4, S),), "Table 1; Table 4 ablations"),
    },
    "unstack": {
        "345-7": Split("345-7", "unstack", ((3, S), (4, S), (5, S)), ((7, S),), "Table 2; Table 4 ablations"),
        "3457-6": Split("3457-6", "unstack", ((3, S), (4, S), (5, S), (7, S)), ((6, S),), "Table 2"),
        "67-4": Split("67-4", "unstack", ((6, S), (7, S)), ((4, S),), "appendix unstacking table"),
        "345-diff": Split("345-diff", "unstack", ((3, S), (4, S), (5, S)), ((4, D), (5, D)), "Table 3"),
    },
}


def split_named(task: str, name: str) -> Split:
    """The split ``name`` of ``task``; unknown names list the known ones."""
    if task not in SPLITS:
        raise ValueError(f"unknown task {task!r}; known tasks: {', '.join(SPLITS)}")
    if name not in SPLITS[task]:
        raise ValueError(f"unknown split {name!r} of {task}; known splits: {', '.join(SPLITS[task])}")
    return SPLITS[task][name]


#: Scenes per pool of each preset: (training pools, test pools); sweeping's 3- and 4-object training pools
#: share the training size (the paper's 25 scenes: 13 and 12).
PRESET_SIZES: dict[str, dict[str, tuple[int, int]]] = {
    "paper": {"sweep": (25, 100), "cut": (20, 100), "unstack": (15, 100)},
    "quick": {"sweep": (12, 12), "cut": (10, 12), "unstack": (8, 12)},
    "demo": {"sweep": (10, 8), "cut": (8, 8), "unstack": (6, 8)},
    "tiny": {"sweep": (4, 2), "cut": (2, 2), "unstack": (2, 2)},
}


def preset_pools(task: str, preset: str, *, splits: Sequence[str] | None = None) -> tuple[Pool, ...]:
    """The pools a preset generates for ``task``: every pool the task's splits (or the given ``splits``) use.

    ``paper``: training pools of the paper's sizes (sweeping: 25 training scenes; unstacking: 15 per block
    count; cutting: 20 per distractor count: learning from few scenes is the paper's point) and test pools
    of 100 scenes, so that binomial noise (about +-0.05 wt-F1 at 100) cannot pass for a difference; ``quick``: about half of that
    (sweeping 12 training scenes, cutting 10 and unstacking 8 per pool, test pools of 12), the CPU
    pipeline of ``relprecond reproduce --preset quick``; ``demo`` and ``tiny``: a few scenes per pool.
    """
    if preset not in PRESET_SIZES:
        raise ValueError(f"unknown preset {preset!r}; known presets: {', '.join(PRESET_SIZES)}")
    chosen = [split_named(task, name) for name in splits] if splits is not None else list(SPLITS[task].values())
    train, test = PRESET_SIZES[preset][task]
    training: tuple[Pool, ...]
    if task == "sweep":
        training = (Pool(3, S, "train", train - train // 2), Pool(4, S, "train", train // 2))
    else:
        training = tuple(Pool(count, family, "train", train) for count, family in _pools(chosen, "train"))
    pools = _pools(chosen, "test")
    different = sum(family != S for _, family in pools)  # the different-shapes test set is split over its pools
    testing = tuple(Pool(count, family, "test", test if family == S else max(1, test // different)) for count, family in pools)
    return training + testing


def _pools(splits: Sequence[Split], part: str) -> list[tuple[int, str]]:
    """The (count, family) pools that the splits train (or test) on, in a fixed order."""
    found: list[tuple[int, str]] = []
    for split in splits:
        for pool in split.train if part == "train" else split.test:
            if pool not in found:
                found.append(pool)
    return sorted(found, key=lambda p: (p[1] != S, p[0]))
