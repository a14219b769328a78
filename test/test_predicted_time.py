"""metrics.json's predicted time next to the realised traversal time (issue "Honest risk", deliverable 2;
docs/ARCHITECTURE.md §4.8, §6): the first policy's expected time under the time cost."""

import pytest

from blind_planner.run.in_process import run_closed_loop
from blind_planner.run.tracker import RunTracker
from blind_planner.scenario.config import Scenario


def _policy_doc(stamp_ns: int, version: int, expected: float | None, success: float | None) -> dict:
    return {"version": version, "abstraction_version": 1, "stamp_ns": stamp_ns, "start_tile": 3, "lambda": 1.0,
            "actions": {}, "values": {"3": 9.0}, "route": [3], "goal": None, "success_probability": success,
            "expected_time_s": expected, "risky_actions": []}


def test_the_tracker_reports_the_first_policys_prediction():
    s = Scenario.load("config/ci_small.yaml")
    tracker = RunTracker(s, None)
    tracker.on_pose(0, s.start)
    tracker.on_policy(_policy_doc(50_000_000, 2, 7.5, 0.9))
    tracker.on_policy(_policy_doc(0, 1, 12.25, 0.98))      # earlier, arrived late: it is the first
    tracker.on_policy(_policy_doc(100_000_000, 3, 3.0, 1.0))
    m = tracker.close()
    assert m["predicted_time_s"] == 12.25 and m["predicted_success_probability"] == 0.98
    keys = list(m)
    assert keys.index("predicted_time_s") == keys.index("traversal_time_s") + 1
    # no policy: nothing predicted
    empty = RunTracker(s, None)
    empty.on_pose(0, s.start)
    assert empty.close()["predicted_time_s"] is None


def test_in_process_run_reports_the_planners_prediction_at_the_start():
    s = Scenario.load("config/ci_small.yaml")
    policies = []

    def observer(t_ns, x, observed, abstraction, policy):
        if policy is not None and (not policies or policies[-1].version != policy.version):
            policies.append(policy)

    res = run_closed_loop(s, observer=observer)
    m = res.metrics
    assert m["success"] and m["traversal_time_s"] > 0
    first = policies[0]
    assert first.stamp_ns == 0
    assert m["predicted_time_s"] == pytest.approx(first.expected_time_s) and m["predicted_time_s"] > 0
    assert m["predicted_success_probability"] == pytest.approx(first.success_probability)
    # nothing is identified at the start: every edge is uncertain, so the prediction is the exploration
    # weights' sum along the route, the SSP value itself (no blind action, no risk term)
    assert first.expected_time_s == pytest.approx(first.values[first.start_tile])
    # later policies predict the remaining time from their own start tile
    assert all(p.expected_time_s is not None and p.expected_time_s >= 0 for p in policies)
