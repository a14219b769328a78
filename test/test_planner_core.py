"""PlannerCore: goal validation, replanning triggers, policy and route consistency."""

import numpy as np
import pytest

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import Abstraction
from blind_planner.cores.planner import PlannerCore
from blind_planner.scenario.config import Scenario
from blind_planner.tools.oracle import identify_with_true_models


@pytest.fixture(scope="module")
def setup():
    s = Scenario.load("config/ci_small.yaml", ["blind_regions=[]"])
    b = AbstractionBuilder(s)
    identify_with_true_models(b, s.dynamics(), b.partition.tile_ids())   # every tile (test only)
    return s, b.build(0)


def test_goal_outside_workspace_or_blind_is_rejected():
    s = Scenario.load("config/ci_small.yaml")
    core = PlannerCore(s)
    assert "outside the workspace" in core.set_goal([9.0, 0.0])
    assert "blind region" in core.set_goal([0.5, 0.0])
    assert "dimension" in core.set_goal([0.0, 0.0, 0.0])
    assert "not finite" in core.set_goal([np.nan, 0.0])
    assert core.set_goal([-3.0, -3.0]) is None and np.array_equal(core.goal, [-3.0, -3.0])


def test_policy_route_follows_actions_to_the_goal(setup):
    s, a = setup
    core = PlannerCore(s)
    out = core.step(0, s.start, a, True)
    assert out.policy is not None and not out.no_policy
    p = out.policy
    goal_tile = a.locate(s.target)
    assert p.route[0] == a.locate(s.start) and p.route[-1] == goal_tile
    for t, nxt in zip(p.route, p.route[1:]):
        assert p.actions[t][1] == nxt
        assert any(act.facet == p.actions[t][0] and act.successor == nxt for act in a.tiles[t].observed_actions)
    # Values decrease along the route and are zero at the goal (positive costs).
    vals = [p.values[t] for t in p.route]
    assert vals[-1] == 0.0 and all(v1 > v2 for v1, v2 in zip(vals, vals[1:]))


def test_replans_only_on_triggers(setup):
    s, a = setup
    core = PlannerCore(s)
    assert core.step(0, s.start, a, True).policy is not None          # first abstraction
    assert core.step(1, s.start, a, False).policy is None             # same tile, same abstraction
    assert core.step(2, None, a, False).policy is None                # blind step, nothing new
    other = np.array(s.start) + np.array([0.0, -1.0])
    assert core.step(3, other, a, False).policy is not None           # tile entry
    assert core.step(4, other, a, True).policy is not None            # new abstraction
    assert core.set_goal([-3.0, -3.0]) is None
    new = core.step(5, other, a, False).policy                        # new goal
    assert new is not None and new.goal == [-3.0, -3.0] and new.route[-1] == a.locate([-3.0, -3.0])
    assert core.step(6, other, a, False).policy is None


def test_policy_json_round_trip(setup):
    s, a = setup
    p = PlannerCore(s).step(0, s.start, a, True).policy
    from blind_planner.abstraction.document import Policy
    assert Policy.from_dict(p.to_dict()).to_dict() == p.to_dict()
    assert Abstraction.from_dict(a.to_dict()).to_dict() == a.to_dict()


def test_no_proper_policy_is_reported(setup):
    s, a = setup
    stripped = Abstraction.from_dict(a.to_dict())
    start = stripped.locate(s.start)
    stripped.tiles[start].observed_actions = []
    out = PlannerCore(s).step(0, s.start, stripped, True)
    assert out.no_policy and "no proper policy" in out.reason
