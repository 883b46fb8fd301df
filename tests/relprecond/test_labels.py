"""Task labels on hand-built scenes whose answer is known: statics for unstacking, lines for sweeping,
each cutting rule broken on its own."""

import math

import numpy as np
import pytest

from relprecond.tasks import CutTask, SweepTask, UnstackTask
from relprecond.tasks.common import Candidate
from relprecond.tasks.cutting_rules import CONTACT_DISTANCE, STROKE, cutting_rules, knife_pose_for_edge, signed_distance
from relprecond.tasks.specs import candidate_from_spec
from relsim.multibody import MultiBodySimulator
from relvox import Cuboid, Cylinder, Knife, Pose, SceneObject, Sphere


@pytest.fixture(scope="module")
def simulator():
    return MultiBodySimulator()


def block(size, position, yaw=0.0):
    return {"shape": {"kind": "cuboid", "size": list(size)}, "position": list(position), "yaw": yaw}


def unstack_candidate(blocks, remove):
    return candidate_from_spec("unstack", {"objects": blocks, "remove": remove}, 1)[0]


def test_unstacking_labels_follow_statics(simulator):
    h = 0.04
    tower = [block((0.1, 0.05, h), (0, 0, h / 2)), block((0.08, 0.05, h), (0.01, 0, 1.5 * h))]
    # A block across two others with its centre of mass over the right one: it stays when the left one goes.
    across = [
        block((0.05, 0.05, h), (-0.045, 0, h / 2)),
        block((0.05, 0.05, h), (0.045, 0, h / 2)),
        block((0.12, 0.05, h), (0.03, 0, 1.5 * h)),
    ]
    # A bridge: two pillars and a beam; a block beside it on the table.
    bridge = [
        block((0.06, 0.04, h), (-0.05, 0, h / 2), math.pi / 2),
        block((0.06, 0.04, h), (0.05, 0, h / 2), math.pi / 2),
        block((0.16, 0.05, 0.03), (0, 0, h + 0.015)),
        block((0.05, 0.05, 0.05), (0.0, 0.2, 0.025)),
    ]
    cases = [
        (unstack_candidate(tower, 0), False),  # the block resting on the removed one falls
        (unstack_candidate(tower, 1), True),  # the top block goes: nothing moves
        (unstack_candidate(across, 0), True),  # still supported under its centre of mass
        (unstack_candidate(across, 1), False),  # its centre of mass hangs over the gap
        (unstack_candidate(bridge, 0), False),  # the bridge loses a pillar
        (unstack_candidate(bridge, 3), True),  # the block beside it goes
    ]
    verdicts = UnstackTask().judge([c for c, _ in cases], simulator, 0.5)
    for (candidate, expected), verdict in zip(cases, verdicts, strict=True):
        assert verdict.settle_displacement < 0.002  # every build rests before the removal
        assert verdict.label == expected, (candidate.skill, verdict.outcome)
    assert verdicts[0].outcome["largest_move"] > 0.02 and verdicts[1].outcome["largest_move"] < 0.001


def test_sweeping_labels_on_hand_built_lines(simulator):
    def line(offsets):
        objects = []
        for i, dy in enumerate(offsets):
            kind = (
                {"shape": {"kind": "cylinder", "radius": 0.025, "height": 0.06}}
                if i % 2
                else {"shape": {"kind": "cuboid", "size": [0.05, 0.05, 0.06]}}
            )
            objects.append({**kind, "position": [-0.15 + 0.08 * i, dy, 0.03]})
        return candidate_from_spec("sweep", {"objects": objects}, 1)[0]

    cases = [line([0.0, 0.0, 0.0, 0.0]), line([0.0, 0.003, -0.002]), line([0.0, 0.0, 0.12, 0.0]), line([0.0, -0.1, 0.0])]
    verdicts = SweepTask().judge(cases, simulator, 0.5)
    assert [v.label for v in verdicts] == [True, True, False, False], [v.outcome for v in verdicts]
    # The passed object stays where it stood; the tool ends past the row.
    assert not verdicts[2].outcome["ahead_of_tool"][2] and verdicts[2].outcome["ahead_of_tool"][3]
    assert verdicts[0].outcome["tool_front_end"] > 0.15


def cut_scene(*, lift=0.002, sideways=0.0, roll=0.0, along=0.0, blocker=None, food=None):
    knife = Knife()
    food = food or SceneObject(Cuboid((0.06, 0.06, 0.05)), Pose.from_xyz_yaw((0.0, 0.0, 0.025)), "food", "food")
    middle = np.array([-along, sideways, 0.05 + lift])
    pose = knife_pose_for_edge(knife, yaw=0.0, roll=roll, pitch=0.0, edge_middle=middle)
    objects = [SceneObject(knife, pose, "knife", "knife"), food]
    if blocker is not None:
        objects.append(SceneObject(Cuboid((0.03, 0.03, 0.03)), Pose.from_xyz_yaw((blocker, 0.0, 0.015)), "distractor", "d"))
    return objects


def test_each_cutting_rule_fails_on_its_own():
    good = cutting_rules(cut_scene(), 0, 1)
    assert good.holds and good.edge_distance == pytest.approx(0.002, abs=1e-6) and good.obstacles == ()
    lifted = cutting_rules(cut_scene(lift=CONTACT_DISTANCE + 0.005), 0, 1)
    assert (lifted.edge_contact, lifted.passes_through, lifted.stroke_clear) == (False, True, True)
    tilted = cutting_rules(cut_scene(roll=0.6), 0, 1)
    assert (tilted.edge_contact, tilted.passes_through, tilted.stroke_clear) == (True, False, True)
    # Slid along the blade until the food is past the tip: the edge still touches the food's edge, no cut through it.
    slid = cutting_rules(cut_scene(along=0.085), 0, 1)
    assert (slid.edge_contact, slid.passes_through, slid.stroke_clear) == (True, False, True)
    tip = Knife().blade_size[0] / 2  # the blade's tip, from the middle of the edge (at x = 0)
    blocked = cutting_rules(cut_scene(blocker=tip + 0.6 * STROKE), 0, 1)
    assert (blocked.edge_contact, blocked.passes_through, blocked.stroke_clear) == (True, True, False)
    assert blocked.obstacles == (2,)
    clear = cutting_rules(cut_scene(blocker=tip + STROKE + 0.03), 0, 1)
    assert clear.holds
    stuck = cutting_rules(cut_scene(lift=-0.02), 0, 1)  # the edge 2 cm inside the food
    assert not stuck.edge_contact and stuck.edge_depth == pytest.approx(0.02, abs=1e-6)


def test_signed_distances_to_the_food_shapes():
    points = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0]])
    cube = SceneObject(Cuboid((0.1, 0.1, 0.1)), Pose.from_xyz_yaw((0, 0, 0), 0.7))
    # In the cube's frame the third point is (0.2 cos 0.7, -0.2 sin 0.7): beyond a corner on both axes.
    corner = math.hypot(0.2 * math.cos(0.7) - 0.05, 0.2 * math.sin(0.7) - 0.05)
    np.testing.assert_allclose(signed_distance(points, cube), [0.05, -0.05, corner], atol=1e-9)
    np.testing.assert_allclose(signed_distance(points, SceneObject(Sphere(0.05))), [0.05, -0.05, 0.15])
    np.testing.assert_allclose(signed_distance(points, SceneObject(Cylinder(0.05, 0.1))), [0.05, -0.05, 0.15])


def test_drawn_cutting_scenes_follow_the_rules_and_hold_the_knife_over_the_table():
    task = CutTask()
    rng = np.random.default_rng(5)
    from relprecond.tasks.common import Pool

    for count in range(5):
        candidate: Candidate = task.draw(rng, Pool(count, "standard", "train", 1))
        labels = [o.label for o in candidate.objects]
        assert labels == ["knife", "food"] + ["distractor"] * count and candidate.free == list(range(1, count + 2))
        assert candidate.objects[0].world_bounds()[0, 2] > 0  # in the air
        for obj in candidate.objects[1:]:
            assert obj.world_bounds()[0, 2] == pytest.approx(0.0, abs=1e-9)  # on the table
