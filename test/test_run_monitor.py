"""Run monitor: outcome decisions, metrics, trajectory and events from synthetic per-step data.

The tracker is fed directly; the RunMonitor node is fed by a publisher node in this process over
real DDS (raw subscriptions -> bag, decoded messages -> tracker).
"""

import json
import math
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from blind_planner import topics
from blind_planner.nodes import common as c
from blind_planner.run.monitor import RunMonitor
from blind_planner.run.recording import read_bag_counts, read_events, read_trajectory
from blind_planner.run.results import RunResult
from blind_planner.run.tracker import RunTracker
from blind_planner.scenario.config import Scenario
from msg_adapters import encode_json, input_to_twist, state_to_pose
from msg_adapters.stamps import ns_to_stamp

DT = 50_000_000  # 20 Hz
TARGET = [3.0, 3.0]


@pytest.fixture
def scenario() -> Scenario:
    return Scenario.from_dict({
        "workspace": [[-4, 4], [-4, 4]], "input_bounds": [[-5, 5], [-5, 5]],
        "blind_regions": [[[-1, 1], [-1, 1]]], "start": [-3, -3], "target": TARGET, "target_tolerance": 0.2,
        "control": {"rate_hz": 20.0}, "sim": {"max_sim_time": 10.0}})


#: (pose, observed, (tile, mode, tile_blind), applied command) per step k = 0..4; step 4 is in the target ball.
STEPS = [
    ([-3.0, -3.0], True, (10, "excite", False), [1.0, 1.0]),
    ([0.0, 0.0], False, (11, "open_loop", True), [2.0, 2.0]),
    ([0.5, 0.5], False, (11, "open_loop", True), [2.0, 2.0]),
    ([2.0, 2.0], True, (12, "reach", False), [1.0, 1.0]),
    ([2.9, 3.05], True, (12, "final", False), [0.0, 0.0]),
]

EXPECTED_CSV = (
    "t,x1,x2,u1,u2,observed,tile,mode\n"
    "0.0,-3.0,-3.0,1.0,1.0,1,10,excite\n"
    "0.05,0.0,0.0,2.0,2.0,0,11,open_loop\n"
    "0.1,0.5,0.5,2.0,2.0,0,11,open_loop\n"
    "0.15,2.0,2.0,1.0,1.0,1,12,reach\n"
    "0.2,2.9,3.05,0.0,0.0,1,12,final\n")

STATUSES = [
    {"node": "ssp_planner", "level": "ok", "message": "replanned from tile 12", "event": "replanned",
     "stamp_ns": 3 * DT},
    {"node": "controller", "level": "warn", "message": "left 11 through x-", "event": "unintended_transition",
     "stamp_ns": 3 * DT, "tile": 11},
    {"node": "identification", "level": "error", "message": "fit residual high", "stamp_ns": 3 * DT},
]


def _feed(tracker: RunTracker, steps=STEPS) -> None:
    for k, (x, observed, (tile, mode, blind), u) in enumerate(steps):
        tracker.on_pose(k * DT, np.array(x))
        tracker.on_tick(k * DT, observed)
        tracker.on_controller_state(k * DT, tile, mode, blind)
        tracker.on_cmd(k * DT, np.array(u))
        if k == 3:
            for s in STATUSES:
                tracker.on_status(s)


def test_success_metrics_trajectory_and_events(scenario, tmp_path):
    tracker = RunTracker(scenario, tmp_path)
    _feed(tracker)
    assert tracker.result is RunResult.SUCCEEDED and tracker.end_stamp == 4 * DT
    tracker.on_pose(5 * DT, np.array([3.0, 3.0]))  # after the end: ignored
    tracker.on_status({"node": "ssp_planner", "event": "replanned", "message": "late", "stamp_ns": 5 * DT})
    assert tracker.rows_ready()
    m = tracker.close(wall_time_s=0.5)
    assert (tmp_path / "trajectory.csv").read_text() == EXPECTED_CSV
    assert m["success"] is True and m["result"] == "succeeded" and m["failure_reason"] is None
    assert m["traversal_time_s"] == 0.2
    assert m["blind_time_s"] == 0.1 and m["blind_steps"] == 2
    assert m["blind_tiles_entered"] == 1 and m["blind_tiles_entered_source"] == "controller_state"
    assert m["tiles_visited"] == [10, 11, 12]
    assert m["replans"] == 1 and m["unintended_transitions"] == 1 and m["status_errors"] == 1
    assert m["final_error_m"] == pytest.approx(math.hypot(0.1, 0.05))
    assert m["steps"] == 5 and m["trajectory_rows"] == 5 and m["sim_time_s"] == 0.2
    assert m["real_time_factor"] == pytest.approx(0.2 / 0.5)
    assert m["scenario"]["target"] == TARGET
    json.dumps(m, allow_nan=False)  # metrics are plain finite JSON
    events = [(e["event"], e["stamp_ns"]) for e in read_events(tmp_path / "events.jsonl")]
    assert events == [
        ("tile_entered", 0), ("mode_changed", 0),
        ("sight_lost", DT), ("tile_entered", DT), ("mode_changed", DT),
        ("sight_regained", 3 * DT), ("tile_entered", 3 * DT), ("mode_changed", 3 * DT),
        ("unintended_transition", 3 * DT), ("status_error", 3 * DT), ("replanned", 3 * DT),
        ("mode_changed", 4 * DT), ("target_reached", 4 * DT), ("run_end_decided", 4 * DT),
        ("run_end", 4 * DT)]
    ev = read_events(tmp_path / "events.jsonl")
    assert ev[3]["tile"] == 11 and ev[3]["blind"] is True and ev[3]["previous"] == 10
    assert ev[5]["blind_for_s"] == pytest.approx(0.1)
    assert ev[9]["node"] == "identification" and ev[9]["message"] == "fit residual high"


@pytest.mark.parametrize("event,result", [("left_workspace", RunResult.FAILED_LEFT_WORKSPACE),
                                          ("no_policy", RunResult.FAILED_NO_POLICY),
                                          ("blind_too_long", RunResult.FAILED_BLIND_TOO_LONG)])
def test_failure_events_end_the_run_at_their_stamp(scenario, tmp_path, event, result):
    tracker = RunTracker(scenario, tmp_path)
    _feed(tracker, STEPS[:2])
    tracker.on_status({"node": "x", "level": "error", "message": "it happened", "event": event, "stamp_ns": DT})
    _feed(tracker, STEPS[:3])  # step 2 comes after the end and is not recorded
    m = tracker.close()
    assert m["result"] == result.value and m["success"] is False
    assert m["failure_reason"] == "x: it happened"
    assert m["traversal_time_s"] is None and m["steps"] == 2
    _, rows = read_trajectory(tmp_path / "trajectory.csv")
    assert [r[0] for r in rows] == ["0.0", "0.05"]


def test_sim_time_limit_is_a_timeout(scenario, tmp_path):
    tracker = RunTracker(scenario, tmp_path)
    tracker.on_pose(199 * DT, np.array([0.0, 2.0]))
    assert not tracker.ended
    tracker.on_pose(200 * DT, np.array([0.0, 2.0]))  # t = 10 s = sim.max_sim_time
    assert tracker.result is RunResult.TIMEOUT
    assert "sim.max_sim_time = 10 s" in tracker.failure_reason


def test_repeated_status_counts_once_and_resent_steps_are_deduplicated(scenario, tmp_path):
    tracker = RunTracker(scenario, tmp_path)
    replan = {"node": "ssp_planner", "level": "ok", "message": "replanned", "event": "replanned"}
    tracker.on_status(replan)
    tracker.on_status(dict(replan))  # a re-send of the same status
    tracker.on_status({**replan, "replans": 2})
    tracker.on_tick(0, False)
    tracker.on_tick(0, False)  # resent tick of the same step
    m = tracker.close()
    assert m["replans"] == 2 and m["blind_steps"] == 1
    assert m["result"] == "interrupted"  # closed without an outcome


def test_blind_entries_from_true_pose_without_controller_state(scenario, tmp_path):
    tracker = RunTracker(scenario, tmp_path)
    path = [[-3, -3], [-1, 0], [0, 0], [2, 2], [1, 1], [1.0, -1.0], [3, 0]]  # boundary points count as blind
    for k, x in enumerate(path):
        tracker.on_pose(k * DT, np.array(x, dtype=float))
    m = tracker.close()
    assert m["blind_tiles_entered"] == 2 and m["blind_tiles_entered_source"] == "ground_truth"
    assert m["tiles_visited"] == []


# ---------------------------------------------------------------------------------------------
# Through ROS: a publisher node in this process feeds the monitor node.

def _spin_until(executor, cond, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        executor.spin_once(timeout_sec=0.02)
    return cond()


@pytest.fixture
def ros_context():
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    ctx.try_shutdown()


def test_monitor_node_records_synthetic_run(scenario, tmp_path, ros_context):
    tracker = RunTracker(scenario, tmp_path)
    monitor = RunMonitor(scenario, tracker, tmp_path / "bag", context=ros_context)
    feeder = Node("synthetic_feeder", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(monitor)
    executor.add_node(feeder)
    try:
        pubs = {t: feeder.create_publisher(cls, t, qos) for t, cls, qos in [
            (topics.CLOCK, Clock, c.STEP_QOS), (topics.GROUND_TRUTH_POSE, type(state_to_pose([0, 0], 0)), c.STEP_QOS),
            (topics.APPLIED_CMD, type(input_to_twist([0, 0], 0)), c.STEP_QOS), (topics.GATE_TICK, String, c.STEP_QOS),
            (topics.CONTROLLER_STATE, String, c.STEP_QOS), (topics.STATUS, String, c.STATUS_QOS)]}
        resolved = {t: monitor.resolve_topic_name(t) for t in pubs}
        goal = []
        feeder.create_subscription(type(state_to_pose([0, 0], 0)), topics.GOAL_POSE, goal.append, c.LATCHED_QOS)
        assert _spin_until(executor, lambda: not monitor.unmatched_topics()
                           and all(p.get_subscription_count() > 0 for p in pubs.values()), 10.0)
        monitor.publish_goal()
        sent = {t: 0 for t in pubs}

        def send(topic, msg):
            pubs[topic].publish(msg)
            sent[topic] += 1

        for k, (x, observed, (tile, mode, blind), u) in enumerate(STEPS):
            s = k * DT
            send(topics.CLOCK, Clock(clock=ns_to_stamp(s)))
            send(topics.GROUND_TRUTH_POSE, state_to_pose(x, s, altitude=1.0))
            if k == 1:
                send(topics.GROUND_TRUTH_POSE, state_to_pose(x, s, altitude=1.0))  # the sim's resend
            send(topics.GATE_TICK, encode_json("blind_planner/tick", {"node": "observation_gate", "stamp_ns": s,
                                                                 "observed": observed, "dropped": False}))
            send(topics.CONTROLLER_STATE, encode_json("blind_planner/status", {
                "node": "controller", "kind": "controller_state", "stamp_ns": s, "mode": mode, "tile": tile,
                "tile_blind": blind}))
            send(topics.APPLIED_CMD, input_to_twist(u, s))
            if k == 3:
                for st in STATUSES:
                    send(topics.STATUS, encode_json("blind_planner/status", st))
            if k == 2:
                send(topics.GATE_TICK, String(data="not json"))  # rejected, logged, not fatal
            executor.spin_once(timeout_sec=0.01)
        assert _spin_until(executor, lambda: tracker.ended and tracker.rows_ready()
                           and all(monitor.received[resolved[t]] == n for t, n in sent.items()),
                           10.0), (monitor.received, sent)
        assert _spin_until(executor, lambda: bool(goal), 5.0)
        received = monitor.close()
        m = tracker.close()
    finally:
        executor.shutdown(timeout_sec=1.0)
        monitor.destroy_node()
        feeder.destroy_node()
    assert goal[0].header.frame_id == "map" and (goal[0].pose.position.x, goal[0].pose.position.y) == (3.0, 3.0)
    assert goal[0].pose.position.z == 1.0  # sim.altitude
    assert (tmp_path / "trajectory.csv").read_text() == EXPECTED_CSV
    assert m["result"] == "succeeded" and m["traversal_time_s"] == 0.2 and m["blind_time_s"] == 0.1
    assert m["tiles_visited"] == [10, 11, 12] and m["replans"] == 1 and m["unintended_transitions"] == 1
    assert m["rejected_messages"] == 1
    counts = read_bag_counts(tmp_path / "bag")
    for topic, n in sent.items():
        assert counts[resolved[topic]] == n == received[resolved[topic]]
    assert counts["/goal_pose"] == 1
    assert counts["/ground_truth/pose"] == 6  # the resend is in the bag, not in the trajectory


def test_monitor_matching_late_still_gets_the_record_streams_once(scenario, tmp_path, ros_context):
    """status and controller_state keep a history (RECORD_QOS): a monitor that matches after the first
    steps (discovery under CPU load) gets them, and each message once although both of its
    subscriptions (transient local and volatile) match such a publisher."""
    feeder = Node("record_feeder", context=ros_context)
    executor = SingleThreadedExecutor(context=ros_context)
    executor.add_node(feeder)
    monitor = None
    try:
        state_pub = feeder.create_publisher(String, topics.CONTROLLER_STATE, c.RECORD_QOS)
        status_pub = feeder.create_publisher(String, topics.STATUS, c.RECORD_QOS)

        def state(k):
            return encode_json("blind_planner/status", {"node": "controller", "kind": "controller_state",
                                                        "stamp_ns": k * DT, "mode": "REACH", "tile": 20 + k,
                                                        "tile_blind": False})
        for k in range(3):       # before any monitor exists
            state_pub.publish(state(k))
        status_pub.publish(encode_json("blind_planner/status", STATUSES[0]))
        tracker = RunTracker(scenario, tmp_path)
        monitor = RunMonitor(scenario, tracker, tmp_path / "bag", context=ros_context)
        executor.add_node(monitor)
        topic = monitor.resolve_topic_name(topics.CONTROLLER_STATE)
        assert _spin_until(executor, lambda: monitor.received[topic] == 3, 10.0), monitor.received
        assert _spin_until(executor, lambda: state_pub.get_subscription_count() >= 2, 10.0)
        for k in range(3, 5):    # live: reaches both subscriptions
            state_pub.publish(state(k))
        assert _spin_until(executor, lambda: monitor.received[topic] == 5, 10.0), monitor.received
        status_topic = monitor.resolve_topic_name(topics.STATUS)
        # the status subscriptions may match a little after controller_state's (discovery order)
        assert _spin_until(executor, lambda: monitor.received[status_topic] >= 1, 10.0), monitor.received
        executor.spin_once(timeout_sec=0.3)
        assert monitor.received[topic] == 5 and monitor.received[status_topic] == 1
        assert tracker.tiles_visited == [20 + k for k in range(5)] and tracker.replans == 1
        monitor.close()
        tracker.close()
    finally:
        executor.shutdown(timeout_sec=1.0)
        if monitor is not None:
            monitor.destroy_node()
        feeder.destroy_node()


def test_tracker_counts_rejections_per_node_and_topic_and_records_goal_rejections(scenario, tmp_path):
    """Issue 13 item 8: every node's rejections reach metrics.json per node and topic, and goal
    rejections and pose conflicts are events."""
    tracker = RunTracker(scenario, tmp_path)
    tracker.on_status({"node": "controller", "level": "warn", "event": "counters",
                       "rejected": {"pose": 3}, "pose_conflicts": 0})
    tracker.on_status({"node": "controller", "level": "warn", "event": "counters",
                       "rejected": {"pose": 7, "blind_planner/policy": 1}, "pose_conflicts": 4})
    tracker.on_status({"node": "observation_gate", "level": "warn", "message": "gating poses", "rejected": 2})
    tracker.on_status({"node": "ssp_planner", "level": "warn", "event": "goal_rejected", "reason": "outside",
                       "goal": [9.0, 0.0]})
    tracker.note_rejected("/blind_planner/status", "bad json")
    m = tracker.close()
    assert m["rejections"] == {"controller": {"pose": 7, "blind_planner/policy": 1},
                               "observation_gate": {"ground_truth/pose": 2},
                               "run_monitor": {"/blind_planner/status": 1}}
    assert m["rejected_messages"] == 11 and m["pose_conflicts"] == 4
    names = [e["event"] for e in read_events(tmp_path / "events.jsonl")]
    assert names.count("message_rejected") == 4   # first per (node, topic)
    assert "goal_rejected" in names and "pose_conflict" in names
