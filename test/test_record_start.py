"""Issue 13 item 11: the run record's start-up (docs/ARCHITECTURE.md §6 "Record streams out of order").

The run monitor subscribes each record stream (gate_tick, controller_state, ...) twice, transient
local and volatile. When the volatile subscription matches a node's publisher after step 0 went out
and before the transient-local one has delivered that publisher's history, step 1 arrives before
step 0. The record must not lose step 0 (a row with empty cells): per-step streams are taken in
stamp order whatever order they arrive in.
"""

import inspect

import numpy as np
import pytest

from blind_planner.run.recording import read_events
from blind_planner.run.results import RunResult
from blind_planner.run.tracker import RunTracker
from blind_planner.scenario.config import Scenario

DT = 50_000_000  # 20 Hz

#: (pose, observed, (tile, mode, tile_blind), command) per step
STEPS = [
    ([-3.0, -3.0], True, (10, "IDENTIFY", False), [1.0, 1.0]),
    ([-2.5, -2.5], True, (10, "IDENTIFY", False), [1.5, 1.0]),
    ([0.0, 0.0], False, (11, "BLIND_OPEN_LOOP", True), [2.0, 2.0]),
    ([0.5, 0.5], False, (11, "BLIND_OPEN_LOOP", True), [2.0, 2.0]),
    ([2.0, 2.0], True, (12, "REACH", False), [1.0, 1.0]),
    ([2.9, 3.05], True, (12, "FINAL_APPROACH", False), [0.0, 0.0]),
]


@pytest.fixture
def scenario() -> Scenario:
    return Scenario.from_dict({
        "workspace": [[-4, 4], [-4, 4]], "input_bounds": [[-5, 5], [-5, 5]],
        "blind_regions": [[[-1, 1], [-1, 1]]], "start": [-3, -3], "target": [3.0, 3.0], "target_tolerance": 0.2,
        "control": {"rate_hz": 20.0}, "sim": {"max_sim_time": 10.0}})


def _in_order(tracker: RunTracker) -> None:
    for k, (x, observed, (tile, mode, blind), u) in enumerate(STEPS):
        tracker.on_pose(k * DT, np.array(x))
        tracker.on_tick(k * DT, observed)
        tracker.on_controller_state(k * DT, tile, mode, blind)
        tracker.on_cmd(k * DT, np.array(u))


def _late_history(tracker: RunTracker, late: int) -> None:
    """What the monitor receives when its volatile record subscriptions matched the nodes' publishers
    after step ``late - 1`` was published and the transient-local ones deliver their history only
    after step ``late``: steps ``late``.. first, then 0..``late - 1`` (the history), then the rest."""
    def record(k):
        _, observed, (tile, mode, blind), u = STEPS[k]
        tracker.on_tick(k * DT, observed)
        tracker.on_controller_state(k * DT, tile, mode, blind)
        tracker.on_cmd(k * DT, np.array(u))

    for k in range(late + 1):
        tracker.on_pose(k * DT, np.array(STEPS[k][0]))
    record(late)                       # volatile subscription: live from step `late`
    for k in range(late):              # transient local: the history, stamp order
        record(k)
    for k in range(late + 1, len(STEPS)):
        tracker.on_pose(k * DT, np.array(STEPS[k][0]))
        record(k)


def _record(tracker: RunTracker, folder) -> tuple[bytes, list, dict]:
    m = tracker.close()
    events = [(e["event"], e["stamp_ns"], e.get("tile"), e.get("mode")) for e in read_events(folder / "events.jsonl")]
    return (folder / "trajectory.csv").read_bytes(), events, m


@pytest.mark.parametrize("late", [1, 3])
def test_record_streams_arriving_out_of_stamp_order_lose_no_step(scenario, tmp_path, late):
    """Step 1 (or 3) before step 0: the trajectory, events and metrics equal those of the in-order feed."""
    reference = RunTracker(scenario, tmp_path / "in_order")
    _in_order(reference)
    want_csv, want_events, want = _record(reference, tmp_path / "in_order")
    tracker = RunTracker(scenario, tmp_path / "late")
    _late_history(tracker, late)
    got_csv, got_events, got = _record(tracker, tmp_path / "late")
    rows = got_csv.decode().splitlines()[1:]
    assert all(cell != "" for row in rows for cell in row.split(",")), rows
    assert got_csv == want_csv
    assert got_events == want_events
    for key in ("result", "tiles_visited", "blind_tiles_entered", "blind_steps", "trajectory_rows", "steps"):
        assert got[key] == want[key], key


def test_a_repeat_of_a_step_is_still_ignored_and_nothing_after_the_end_counts(scenario, tmp_path):
    tracker = RunTracker(scenario, tmp_path)
    tracker.on_pose(0, np.array(STEPS[0][0]))
    tracker.on_controller_state(DT, 11, "REACH", False)        # early (volatile)
    tracker.on_controller_state(0, 10, "IDENTIFY", False)      # step 0 (history)
    tracker.on_controller_state(DT, 12, "REACH", False)        # step 1 again (history): a repeat
    tracker.on_controller_state(0, 13, "REACH", False)         # a resend of step 0: ignored
    assert tracker.tiles_visited == [10, 11]
    tracker.on_pose(DT, np.array(STEPS[1][0]))
    tracker.end(RunResult.TIMEOUT, stamp=DT)
    tracker.on_controller_state(3 * DT, 14, "REACH", False)    # after the end
    tracker.on_controller_state(2 * DT, 14, "REACH", False)
    m = tracker.close()
    assert m["tiles_visited"] == [10, 11]


# ---------------------------------------------------------------------------------------------
# The run monitor's two subscriptions per record stream, driven directly (no discovery timing).

@pytest.fixture
def ros_context():
    rclpy = pytest.importorskip("rclpy")
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    ctx.try_shutdown()


@pytest.mark.ros
def test_monitor_whose_volatile_subscription_matched_first_records_step_0(scenario, tmp_path, ros_context):
    """The volatile subscription of each record stream delivers steps 1.. live before the transient-local
    one delivers the history 0, 1.. (each message once): trajectory.csv is the in-order one."""
    from rclpy.qos import DurabilityPolicy
    from rclpy.serialization import serialize_message

    from blind_planner import topics
    from blind_planner.run.monitor import RunMonitor
    from msg_adapters import encode_gate_tick, encode_json, input_to_twist, state_to_pose

    reference = RunTracker(scenario, tmp_path / "in_order")
    _in_order(reference)
    want_csv, _, _ = _record(reference, tmp_path / "in_order")

    tracker = RunTracker(scenario, tmp_path / "ros")
    monitor = RunMonitor(scenario, tracker, None, context=ros_context)
    try:
        subs: dict[tuple[str, str], object] = {}
        for sub in monitor.subscriptions:
            durable = sub.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
            subs[(sub.topic_name, "tl" if durable else "vol")] = sub

        def messages(k):
            x, observed, (tile, mode, blind), u = STEPS[k]
            s = k * DT
            state = encode_json("blind_planner/status", {"node": "controller", "kind": "controller_state",
                                                         "stamp_ns": s, "mode": mode, "tile": tile,
                                                         "tile_blind": blind})
            return {topics.GATE_TICK: encode_gate_tick("observation_gate", s, observed, False,
                                                       np.array(x) if observed else None),
                    topics.CONTROLLER_STATE: state, topics.APPLIED_CMD: input_to_twist(u, s)}

        def deliver(topic, which, k, msg):
            sub = subs[(monitor.resolve_topic_name(topic), which)]
            info = {"source_timestamp": 1000 + k, "publication_sequence_number": k + 1}
            args = (info,) if len(inspect.signature(sub.callback).parameters) == 2 else ()   # as rclpy does
            sub.callback(serialize_message(msg), *args)

        def pose(k):
            deliver(topics.GROUND_TRUTH_POSE, "vol", k, state_to_pose(STEPS[k][0], k * DT, altitude=1.0))

        pose(0)
        pose(1)
        for topic, msg in messages(1).items():          # volatile: matched after step 0 went out
            deliver(topic, "vol", 1, msg)
        for k in (0, 1):                                 # transient local: the history (1 is a duplicate)
            for topic, msg in messages(k).items():
                deliver(topic, "tl", k, msg)
        for k in range(2, len(STEPS)):                   # both live
            pose(k)
            for which in ("vol", "tl"):
                for topic, msg in messages(k).items():
                    deliver(topic, which, k, msg)
    finally:
        monitor.destroy_node()
    got_csv, _, m = _record(tracker, tmp_path / "ros")
    assert got_csv == want_csv, got_csv.decode()
    assert m["result"] == "succeeded" and m["tiles_visited"] == [10, 11, 12]
