"""Run-time goals: validation, the step a stamped goal takes effect, and who follows it."""

import numpy as np
import pytest

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.cores.planner import PlannerCore
from blind_planner.geometry.boxes import Box
from blind_planner.run.tracker import RunTracker
from blind_planner.scenario.config import Scenario
from blind_planner.scenario.goals import GoalSchedule, goal_problem

DT = 50_000_000
WORKSPACE = Box.from_bounds([[-4.0, 4.0], [-4.0, 4.0]])
BLIND = [Box.from_bounds([[0.0, 1.0], [-1.0, 1.0]])]


@pytest.mark.parametrize("goal, words", [
    ([1.0, 2.0, 3.0], "shape (3,)"), ([np.nan, 0.0], "not finite"), ([5.0, 0.0], "outside the workspace"),
    ([0.5, 0.0], "blind region 0"),
])
def test_goal_problem_names_what_is_wrong(goal, words):
    assert words in goal_problem(goal, WORKSPACE, BLIND)


def test_goal_problem_accepts_a_goal_on_the_workspace_boundary():
    assert goal_problem([4.0, -4.0], WORKSPACE, BLIND) is None


def test_schedule_releases_each_goal_at_its_step():
    s = GoalSchedule(DT, WORKSPACE, BLIND, horizon_ns=100 * DT)
    assert s.due(0) is None and s.due(1 * DT) is None and s.next_step_ns == 2 * DT   # steps 0 and 1 processed
    a = s.offer([1.0, 1.0], 5 * DT)                  # ahead of time
    b = s.offer([2.0, 2.0], 0)                       # unstamped: next step
    c = s.offer([3.0, 3.0], 1 * DT)                  # step 1 is done: late
    d = s.offer([4.0, 4.0], 1 * DT + DT // 2)        # between steps: on time
    w = s.offer([5.0, 5.0], 10**18)                  # wall-clock stamp
    assert (a.effective_ns, a.late, a.wall_clock) == (5 * DT, False, False)
    assert (b.effective_ns, b.late) == (2 * DT, False) and (c.effective_ns, c.late) == (2 * DT, True)
    assert (d.effective_ns, d.late) == (1 * DT + DT // 2, False)
    assert (w.effective_ns, w.late, w.wall_clock) == (2 * DT, False, True)
    assert s.due(1 * DT) is None
    got = s.due(2 * DT)      # d, b, c, w all hold from step 2: the latest arrival among equal stamps wins
    assert got.goal.tolist() == [5.0, 5.0] and len(s) == 1
    assert s.due(4 * DT) is None and s.due(7 * DT).goal.tolist() == [1.0, 1.0] and len(s) == 0
    first = GoalSchedule(DT, WORKSPACE).offer([0.0, 0.0], 3)   # nothing processed yet: never late
    assert (first.effective_ns, first.late) == (3, False)
    with pytest.raises(ValueError, match=">= 0"):
        s.offer([0.0, 0.0], -1)
    assert "blind region 0" in s.request([0.5, 0.0], 0)[0] and len(s) == 0   # checked before it is queued


def test_planner_switches_goal_at_the_stamped_step():
    scenario = Scenario.load("config/ci_small.yaml")
    planner = PlannerCore(scenario)
    reason, _ = planner.request_goal([0.5, 0.0], 0)
    assert "blind region" in reason
    goal = [-3.0, -2.5]
    reason, sched = planner.request_goal(goal, 3 * DT)
    assert reason is None and sched.effective_ns == 3 * DT
    for k in range(3):
        planner.step(k * DT, None, None, False)
        assert planner.goal.tolist() == scenario.target.tolist()
    planner.step(3 * DT, None, None, False)
    assert planner.goal.tolist() == goal


def test_builder_refines_toward_a_new_goal_and_reports_its_tile():
    scenario = Scenario.load("config/ci_small.yaml")
    builder = AbstractionBuilder(scenario)
    h_min = float(scenario["partition.h_min"])
    start = scenario.start
    goal = np.array([scenario.workspace.lo[0] + 0.3, scenario.workspace.hi[1] - 0.3])
    assert goal_problem(goal, scenario.workspace, scenario.blind_regions) is None
    assert builder.set_target(goal, start)
    for lam in np.linspace(0.0, 1.0, 41):     # every tile on the segment to the new goal is refined
        tile = builder.partition.locate(start + lam * (goal - start))
        assert np.all(builder.partition.box(tile).size <= h_min + 1e-9)
    abstraction = builder.build(0)
    assert abstraction.target_tile == builder.partition.locate(goal)


def test_tracker_follows_each_goal_from_its_step(tmp_path):
    scenario = Scenario.load("config/ci_small.yaml")
    tracker = RunTracker(scenario, None)
    new_goal = np.array([-3.0, -2.5])
    tracker.on_status({"node": "ssp_planner", "event": "goal_accepted", "goal": new_goal.tolist(),
                       "stamp_ns": 2 * DT})
    tracker.on_pose(0, scenario.start)
    tracker.on_pose(1 * DT, new_goal)        # at the new goal before it holds: not a success
    assert not tracker.ended and tracker.target_at(1 * DT).tolist() == scenario.target.tolist()
    tracker.on_pose(2 * DT, new_goal)
    assert tracker.ended and tracker.result.value == "succeeded"
    m = tracker.close()
    assert m["final_error_m"] == 0.0
    assert [(e["event"], e["stamp_ns"]) for e in tracker.events.records()] == [
        ("goal_accepted", 2 * DT), ("target_reached", 2 * DT), ("run_end_decided", 2 * DT), ("run_end", 2 * DT)]
    assert list(tmp_path.iterdir()) == []     # no run folder given: nothing written


def test_tracker_records_no_event_for_a_goal_that_changes_nothing():
    scenario = Scenario.load("config/ci_small.yaml")
    tracker = RunTracker(scenario, None)
    # the orchestrator's target, accepted at step 0 or 1 depending on timing: the same record either way
    tracker.on_status({"node": "ssp_planner", "event": "goal_accepted", "goal": scenario.target.tolist(),
                       "stamp_ns": DT})
    assert tracker.events.records() == []


def test_identification_refines_toward_the_goal_at_its_step():
    from blind_planner.cores.identification import IdentificationCore

    scenario = Scenario.load("config/ci_small.yaml")
    core = IdentificationCore(scenario)
    goal = np.array([-3.0, -2.5])
    assert "outside" in core.request_goal([9.0, 0.0], DT)[0]
    reason, sched = core.request_goal(goal, 2 * DT)
    assert reason is None and sched.effective_ns == 2 * DT
    x, u = scenario.start, np.zeros(2)
    outs = [core.step(k * DT, x, None if k == 0 else u) for k in range(3)]
    assert not any(e["event"] == "goal_applied" for o in outs[:2] for e in o.events)
    applied = [e for e in outs[2].events if e["event"] == "goal_applied"]
    assert applied == [{"event": "goal_applied", "goal": goal.tolist(), "refined": True}]
    assert outs[2].abstraction is not None       # re-targeted even where no tile changed
    assert outs[2].abstraction.target_tile == core.builder.partition.locate(goal)
    assert outs[0].abstraction.target_tile == core.builder.partition.locate(scenario.target)


def test_identification_waits_for_a_pose_to_apply_a_goal():
    from blind_planner.cores.identification import IdentificationCore

    scenario = Scenario.load("config/ci_small.yaml")
    core = IdentificationCore(scenario)
    goal = np.array([-3.0, -2.5])
    core.request_goal(goal, 1 * DT)
    x, u = scenario.start, np.zeros(2)
    core.step(0, x, None)
    blind = core.step(1 * DT, None, u)              # due now, but no pose: no tile is split under a gap
    assert not [e for e in blind.events if e["event"] == "goal_applied"]
    assert core.builder.target.tolist() == scenario.target.tolist()
    seen = core.step(2 * DT, x, u)
    assert [e["goal"] for e in seen.events if e["event"] == "goal_applied"] == [goal.tolist()]
    assert core.builder.target.tolist() == goal.tolist()


def test_scenario_goal_changes_are_scheduled_from_the_scenario_not_from_messages():
    """A core switches at a scheduled change with no goal_pose message at all (a late-matching
    subscription cannot make a lockstep run depend on discovery); the message, when it comes, is a
    recognised duplicate that queues nothing."""
    s = Scenario.load("config/ci_small.yaml", ["goal_changes=[{at_s: 1.0, goal: [-3.0, -2.5]}]"])
    schedule = GoalSchedule.for_scenario(s)
    assert [(g.effective_ns, g.goal.tolist()) for g in schedule.scheduled] == [(1_000_000_000, [-3.0, -2.5])]
    reason, again = schedule.request(np.array([-3.0, -2.5]), 1_000_000_000)
    assert reason is None and again.duplicate and len(schedule) == 1
    reason, other = schedule.request(np.array([-3.0, -2.5]), 1_500_000_000)   # another stamp: a new goal
    assert reason is None and not other.duplicate and len(schedule) == 2
    planner = PlannerCore(s)
    assert planner.goals.scheduled and planner.goals.due(950_000_000) is None
    assert planner.goals.due(1_000_000_000).goal.tolist() == [-3.0, -2.5]


def test_the_tracker_records_scheduled_goal_changes_from_the_scenario(tmp_path):
    """No status message is needed: a ROS run whose planner status reached the monitor late (or
    never) records the same goal_accepted event and success rule as the in-process run."""
    from blind_planner.run.recording import read_events

    s = Scenario.load("config/ci_small.yaml", ["goal_changes=[{at_s: 1.0, goal: [-3.0, -2.5]}]"])
    tracker = RunTracker(s, tmp_path)
    assert tracker.target_at(950_000_000).tolist() == s.target.tolist()
    assert tracker.target_at(1_000_000_000).tolist() == [-3.0, -2.5]
    tracker.close()
    assert [(e["event"], e["stamp_ns"], e["goal"]) for e in read_events(tmp_path / "events.jsonl")
            if e["event"] == "goal_accepted"] == [("goal_accepted", 1_000_000_000, [-3.0, -2.5])]
