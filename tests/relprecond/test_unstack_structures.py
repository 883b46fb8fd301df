"""The unstacking structures: robot-built (turned along or across the table), the marked block mostly
carrying something, and whether what it carries stays decided by where the centre of mass lies."""

import math

import numpy as np
import pytest

from relprecond.tasks import UnstackTask
from relprecond.tasks.common import Pool, candidate_rng
from relprecond.tasks.specs import candidate_from_spec
from relprecond.tasks.unstack import UnstackConfig, _com_x, _half_x, _two_supports
from relsim.multibody import MultiBodySimulator
from relvox.scene import transformed_bounds


@pytest.fixture(scope="module")
def simulator():
    return MultiBodySimulator()


def block(size, position, yaw=0.0):
    return {"shape": {"kind": "cuboid", "size": list(size)}, "position": list(position), "yaw": yaw}


def carries(objects, index):
    """Whether a block rests on block ``index``: its bottom within 5 mm of that top, footprints overlapping."""
    below = transformed_bounds(objects[index].shape.local_bounds(), objects[index].pose)
    for k, obj in enumerate(objects):
        above = transformed_bounds(obj.shape.local_bounds(), obj.pose)
        if (
            k != index
            and abs(above[0, 2] - below[1, 2]) < 0.005
            and (above[0, :2] < below[1, :2]).all()
            and (above[1, :2] > below[0, :2]).all()
        ):
            return True
    return False


def test_the_marked_block_mostly_carries_something_and_groups_stand_along_the_axes():
    task, jitter = UnstackTask(), UnstackConfig().yaw_jitter
    for count, family in ((3, "standard"), (6, "standard"), (5, "different")):
        drawn = [task.draw(candidate_rng(3, i, 0), Pool(count, family, "train", 1)) for i in range(150)]
        assert all(len(c.objects) == count for c in drawn)
        share = np.mean([carries(c.objects, c.extra["removed"]) for c in drawn])
        assert 0.8 < share < 0.97, (count, family, share)
        for candidate in drawn:
            for obj in candidate.objects:
                off_axis = obj.pose.yaw % (math.pi / 2)
                assert min(off_axis, math.pi / 2 - off_axis) <= jitter + 1e-9


def test_draws_are_deterministic():
    task = UnstackTask()
    a, b = (task.draw(candidate_rng(5, 2, 1), Pool(5, "standard", "train", 1)) for _ in range(2))
    assert a.skill == b.skill
    assert all(np.array_equal(p.pose.position, q.pose.position) for p, q in zip(a.objects, b.objects, strict=True))


def test_the_centre_of_mass_is_drawn_across_the_edge_of_the_support_that_remains():
    config = UnstackConfig()
    family, inside, margins = config.families["standard"], 0, []
    rng = np.random.default_rng(0)
    while len(margins) < 200:
        built = _two_supports(rng, family, int(rng.integers(3, 8)), config, "pillars")
        if built is None:
            continue
        blocks, marked = built
        beam = next(i for i, b in enumerate(blocks) if marked in b.supports)
        keep = next(s for s in blocks[beam].supports if s != marked)
        com = _com_x(blocks[beam:])
        toward = math.copysign(1.0, blocks[marked].x - blocks[keep].x)  # the edge the beam tips over
        margins.append(_half_x(blocks[keep]) - toward * (com - blocks[keep].x))
        inside += margins[-1] > 0
    assert 0.35 < inside / len(margins) < 0.65
    assert max(abs(m) for m in margins) <= config.margin + 1e-9


def test_the_judge_follows_the_centre_of_mass_over_the_remaining_support(simulator):
    h = 0.04
    left, beam = block((0.06, 0.04, h), (-0.035, 0, h / 2), math.pi / 2), block((0.1, 0.05, 0.03), (0, 0, h + 0.015))
    right = block((0.06, 0.04, h), (0.0217, 0, h / 2), math.pi / 2)  # its inner edge 1.7 mm right of the beam's middle

    def load(x):
        return block((0.06, 0.04, 0.03), (x, 0, h + 0.045))

    # Off-centre pillars: only the load's place on the beam differs; the left pillar goes.
    over = [left, right, beam, load(0.03)]  # beam + load: centre of mass 8 mm inside the right pillar
    past = [left, right, beam, load(-0.02)]  # 8 mm short of it
    # A cantilever held by a counterweight (nothing rests on the counterweight): the beam overhangs its
    # support, its own centre of mass 6 mm past the support's edge (falls) or 6 mm inside it (stays).
    support = block((0.06, 0.04, h), (0, 0, h / 2), math.pi / 2)

    def cantilever(centre):
        return [
            support,
            block((0.12, 0.05, 0.03), (centre, 0, h + 0.015)),
            block((0.04, 0.05, 0.05), (centre - 0.038, 0, h + 0.055)),
        ]

    cases = [(over, 0, True), (past, 0, False), (cantilever(0.026), 2, False), (cantilever(0.014), 2, True)]
    candidates = [candidate_from_spec("unstack", {"objects": blocks, "remove": remove}, 1)[0] for blocks, remove, _ in cases]
    assert [carries(c.objects, c.extra["removed"]) for c in candidates] == [True, True, False, False]
    verdicts = UnstackTask().judge(candidates, simulator, 0.5)
    for (_, _, expected), verdict in zip(cases, verdicts, strict=True):
        assert verdict.settle_displacement < 0.002  # every build rests before the removal
        assert verdict.label == expected, verdict.outcome
