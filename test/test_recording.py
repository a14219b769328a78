"""Run-folder writers: trajectory.csv row assembly and formatting, events.jsonl, the MCAP bag."""

import json

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from blind_planner.run.recording import (
    BagWriter,
    EventLog,
    TrajectoryWriter,
    dedupe_consecutive,
    read_bag_counts,
    read_events,
    read_trajectory,
    write_json_atomic,
)
from msg_adapters import state_to_pose
from msg_adapters.stamps import ns_to_stamp

DT = 50_000_000


def _full_row(w, k, x, u, observed=True, ctrl=("t0", "reach")):
    s = k * DT
    w.add(s, "x", np.array(x))
    w.add(s, "u", np.array(u))
    w.add(s, "observed", observed)
    w.add(s, "ctrl", ctrl)


def test_rows_are_written_in_stamp_order_once_complete(tmp_path):
    w = TrajectoryWriter(tmp_path / "t.csv", n=2, m=2)
    # the true poses come in order; step 1 completes before step 0 does and must wait for it
    w.add(0, "x", np.array([-6.5, -6.5]))
    _full_row(w, 1, [0.25, -1.0], [0.5, 0.0])
    assert w.rows_written == 0
    w.add(0, "u", np.array([1.0, 2.0]))
    w.add(0, "ctrl", (7, "excite"))
    assert w.rows_written == 0
    w.add(0, "observed", False)
    assert w.rows_written == 2
    w.close()
    assert (tmp_path / "t.csv").read_text() == (
        "t,x1,x2,u1,u2,observed,tile,mode\n"
        "0.0,-6.5,-6.5,1.0,2.0,0,7,excite\n"
        "0.05,0.25,-1.0,0.5,0.0,1,t0,reach\n")


def test_float_formatting_is_repr_and_first_value_wins(tmp_path):
    w = TrajectoryWriter(tmp_path / "t.csv", n=1, m=1)
    w.add(3 * DT, "x", np.array([0.1 + 0.2]))
    w.add(3 * DT, "x", np.array([99.0]))  # a resend of the same step does not change the row
    w.add(3 * DT, "u", np.array([1e-17]))
    w.add(3 * DT, "observed", True)
    w.add(3 * DT, "ctrl", ([1, 2], 'a,"b"'))
    w.close()
    header, rows = read_trajectory(tmp_path / "t.csv")
    assert header == ["t", "x1", "u1", "observed", "tile", "mode"]
    assert rows == [["0.15", "0.30000000000000004", "1e-17", "1", "[1,2]", 'a,"b"']]


def test_incomplete_rows_go_out_after_the_lag_or_at_close(tmp_path):
    w = TrajectoryWriter(tmp_path / "t.csv", n=1, m=1, lag_steps=2)
    for k in range(4):  # no controller state ever arrives
        w.add(k * DT, "x", np.array([float(k)]))
        w.add(k * DT, "u", np.array([0.0]))
        w.add(k * DT, "observed", True)
    # rows 0 and 1 have two later poses each; 2 and 3 wait
    assert w.rows_written == 2
    w.add(DT, "ctrl", ("late", "late"))  # data for a written row is ignored
    assert w.late == 1
    w.close()
    _, rows = read_trajectory(tmp_path / "t.csv")
    assert [r[0] for r in rows] == ["0.0", "0.05", "0.1", "0.15"]
    assert all(r[3:] == ["1", "", ""] for r in rows)


def test_set_end_drops_later_rows(tmp_path):
    w = TrajectoryWriter(tmp_path / "t.csv", n=1, m=1)
    for k in range(3):
        w.add(k * DT, "x", np.array([float(k)]))
    w.set_end(DT)
    w.add(2 * DT, "u", np.array([1.0]))
    w.add(5 * DT, "x", np.array([5.0]))
    assert not w.pending_complete()
    w.close()
    _, rows = read_trajectory(tmp_path / "t.csv")
    assert rows == [["0.0", "0.0", "", "", "", ""], ["0.05", "1.0", "", "", "", ""]]


def test_event_log_lines(tmp_path):
    log = EventLog(tmp_path / "e.jsonl")
    log.emit("sight_lost", 2 * DT, dropped=False)
    log.emit("run_end", None, result="succeeded", value=float("nan"))
    log.close()
    assert read_events(tmp_path / "e.jsonl") == [
        {"event": "sight_lost", "stamp_ns": 100_000_000, "t": 0.1, "dropped": False},
        {"event": "run_end", "stamp_ns": None, "t": None, "result": "succeeded", "value": None}]


def _emit_all(log, events):
    for name, stamp, fields in events:
        log.emit(name, stamp, **fields)


def test_event_log_closes_in_stamp_order_whatever_the_arrival_order(tmp_path):
    # Two ROS-like arrival orders of the same events: the gate's tick stream lags the poses.
    a = [("tile_entered", 0, {"tile": "a"}), ("sight_lost", DT, {}), ("replanned", DT, {"node": "ssp_planner"}),
         ("status_error", DT, {"node": "controller"}), ("sight_regained", 2 * DT, {}),
         ("target_reached", 3 * DT, {}), ("run_end_decided", 3 * DT, {}), ("run_end", 3 * DT, {})]
    b = [a[0], a[3], a[2], a[5], a[6], a[1], ("node_died", None, {"node": "x"}), a[4], a[7]]
    for name, events in (("a", a), ("b", b)):
        log = EventLog(tmp_path / f"{name}.jsonl")
        _emit_all(log, events)
        if name == "b":  # before close the file is in arrival order (a crashed run keeps it)
            assert [e["event"] for e in read_events(tmp_path / "b.jsonl")][:3] == [
                "tile_entered", "status_error", "replanned"]
        log.close()
    names_a = [e["event"] for e in read_events(tmp_path / "a.jsonl")]
    assert names_a == ["tile_entered", "sight_lost", "status_error", "replanned", "sight_regained",
                       "target_reached", "run_end_decided", "run_end"]
    names_b = [e["event"] for e in read_events(tmp_path / "b.jsonl")]
    # the unstamped event sorts with the stamp of the line before it (the sight loss at DT)
    assert names_b == ["tile_entered", "sight_lost", "status_error", "replanned", "node_died", "sight_regained",
                       "target_reached", "run_end_decided", "run_end"]
    assert not (tmp_path / "b.jsonl.tmp").exists()


def test_event_log_can_keep_arrival_order(tmp_path):
    log = EventLog(tmp_path / "e.jsonl", sort_on_close=False)
    _emit_all(log, [("sight_regained", 2 * DT, {}), ("sight_lost", DT, {})])
    log.close()
    assert [e["event"] for e in read_events(tmp_path / "e.jsonl")] == ["sight_regained", "sight_lost"]


def test_write_json_atomic_rejects_nan_and_leaves_no_partial_file(tmp_path):
    path = write_json_atomic(tmp_path / "m.json", {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}
    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "m.json", {"a": float("nan")})
    assert json.loads(path.read_text()) == {"a": 1}


def test_dedupe_consecutive():
    assert dedupe_consecutive([1, 1, 2, 2, 1, [3], [3]]) == [1, 2, 1, [3]]


def test_bag_round_trip_counts_and_content(tmp_path):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    topics = {"/clock": ("rosgraph_msgs/msg/Clock", False),
              "/ground_truth/pose": ("geometry_msgs/msg/PoseStamped", False),
              "/blind_planner/applied_cmd": ("geometry_msgs/msg/TwistStamped", False),
              "/goal_pose": ("geometry_msgs/msg/PoseStamped", True),
              "/blind_planner/status": ("std_msgs/msg/String", False),
              "/plan": ("nav_msgs/msg/Path", True)}
    bag = BagWriter(tmp_path / "bag", topics)
    for k in range(5):
        bag.write("/clock", serialize_message(Clock(clock=ns_to_stamp(k * DT))), 1000 + k)
        bag.write("/ground_truth/pose", serialize_message(state_to_pose([k, -k], k * DT, altitude=1.0)), 1000 + k)
    for k in range(3):
        bag.write("/blind_planner/applied_cmd", serialize_message(TwistStamped()), 2000 + k)
    bag.write("/goal_pose", serialize_message(PoseStamped()), 3000)
    bag.write("/blind_planner/status", serialize_message(String(data="hello")), 3001)
    bag.close()
    assert bag.counts["/plan"] == 0
    assert read_bag_counts(tmp_path / "bag") == {"/clock": 5, "/ground_truth/pose": 5,
                                                 "/blind_planner/applied_cmd": 3, "/goal_pose": 1,
                                                 "/blind_planner/status": 1}
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(tmp_path / "bag") as reader:
        assert {c.topic for c in reader.connections} == set(topics)
        poses = [store.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages()
                 if c.topic == "/ground_truth/pose"]
        status = [store.deserialize_cdr(raw, c.msgtype) for c, _, raw in reader.messages()
                  if c.topic == "/blind_planner/status"]
        goal_qos = next(c for c in reader.connections if c.topic == "/goal_pose").ext.offered_qos_profiles
    assert "storage_identifier: mcap" in (tmp_path / "bag" / "metadata.yaml").read_text()
    assert [p.pose.position.x for p in poses] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert poses[3].header.stamp.nanosec == 150_000_000 and poses[3].pose.position.z == 1.0
    assert status[0].data == "hello"
    assert goal_qos[0].durability.name == "TRANSIENT_LOCAL"


def test_event_log_puts_the_runs_start_first_whenever_it_was_written(tmp_path):
    # the orchestrator publishes the goal after it has seen the first step(s): how many depends on timing
    log = EventLog(tmp_path / "e.jsonl")
    _emit_all(log, [("tile_entered", 0, {}), ("mode_changed", DT, {}), ("goal_published", None, {}),
                    ("sight_lost", 2 * DT, {})])
    log.close()
    assert [e["event"] for e in read_events(tmp_path / "e.jsonl")] == [
        "goal_published", "tile_entered", "mode_changed", "sight_lost"]
