"""The five real node processes through the orchestrator, on the CI scenario.

Asserts success, that the gate really blinded the controller (no `pose` message inside the blind
box, while the true trajectory went through it), that the route matches lambda = 1 (through the
blind region), that the ROS run reproduces the in-process closed loop exactly (trajectory.csv and
views.jsonl byte for byte, step metrics and events equal), and that two
lockstep runs give byte-identical trajectory.csv files.
"""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest
from dropout_events import ENDINGS, dropout_endings
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from blind_planner.run.in_process import run_closed_loop, run_to_folder
from blind_planner.run.recording import read_events
from blind_planner.scenario.config import Scenario

SCENARIO = "config/ci_small.yaml"
pytestmark = pytest.mark.ros


def _run(out, *extra):
    cmd = [sys.executable, "-m", "blind_planner.cli", "run", "--scenario", SCENARIO, "--out", str(out),
           "--no-progress", "--launcher", "module", "--wall-limit", "600", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("e2e")
    first = _run(base / "a")
    second = _run(base / "b")
    return base, first, second


def _poses(bag, topic):
    ts = get_typestore(Stores.ROS2_JAZZY)
    out = []
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        for conn, _, raw in reader.messages(connections=conns):
            m = ts.deserialize_cdr(raw, conn.msgtype)
            out.append((m.pose.position.x, m.pose.position.y))
    return np.array(out)


def test_run_succeeds_through_the_blind_region(runs):
    base, first, _ = runs
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    metrics = json.loads((base / "a" / "metrics.json").read_text())
    assert metrics["success"] is True and metrics["result"] == "succeeded"
    assert metrics["blind_tiles_entered"] >= 1 and metrics["blind_time_s"] > 0     # lambda = 1 route
    assert set(metrics["node_exit_codes"].values()) == {0}
    # every step node reports its per-step time (lockstep: the step's compute and publishing)
    for node in ("identification", "ssp_planner", "controller"):
        lat = metrics["step_latency"][node]
        assert lat["real_time"] is False and lat["periods"] > 0 and 0 < lat["p50_ms"] <= lat["max_ms"]
    for node in ("identification", "ssp_planner"):   # lockstep never gives a step up (the simulator re-sends)
        assert metrics["step_latency"][node]["lost_steps"] == 0


def test_gate_blinded_the_controller(runs):
    base, _, _ = runs
    box = Scenario.load(SCENARIO).blind_regions[0]
    truth = _poses(base / "a" / "bag", "/ground_truth/pose")
    measured = _poses(base / "a" / "bag", "/pose")
    inside = [box.contains(p) for p in truth]
    assert any(inside), "the true trajectory never entered the blind box"
    assert len(measured) > 0 and not any(box.contains(p) for p in measured)


#: metrics.json fields that come from the steps (not from wall clocks, processes or message counts).
STEP_METRICS = ("success", "result", "failure_reason", "traversal_time_s", "blind_time_s", "blind_steps",
                "blind_tiles_entered", "blind_tiles_entered_source", "blind_region_entries", "tiles_visited",
                "replans", "identified_tiles", "tiles_crossed_on_prediction", "dropouts", "unintended_transitions",
                "status_errors", "final_error_m",
                "final_position", "sim_time_s", "steps", "trajectory_rows")


def test_ros_run_matches_the_in_process_loop(runs, tmp_path):
    base, _, _ = runs
    outcome = run_to_folder(Scenario.load(SCENARIO), tmp_path / "in_process")
    reference = outcome.metrics
    assert (base / "a" / "trajectory.csv").read_bytes() == (tmp_path / "in_process" / "trajectory.csv").read_bytes()
    # the planner's views (every abstraction and policy version) reach both records identically
    assert (base / "a" / "views.jsonl").read_bytes() == (tmp_path / "in_process" / "views.jsonl").read_bytes()
    assert "bag: [bag/](bag/)" in (base / "a" / "report.md").read_text()
    ros = json.loads((base / "a" / "metrics.json").read_text())
    assert {k: ros[k] for k in STEP_METRICS} == {k: reference[k] for k in STEP_METRICS}
    assert reference["mode_of_run"] == "in_process" and reference["identified_tiles"] >= 2
    with open(base / "a" / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == reference["steps"] > 20 and {r["mode"] for r in rows} >= {"IDENTIFY", "BLIND_OPEN_LOOP"}
    ros_events = [(e["event"], e["stamp_ns"]) for e in read_events(base / "a" / "events.jsonl")]
    local_events = [(e["event"], e["stamp_ns"]) for e in read_events(tmp_path / "in_process" / "events.jsonl")]
    # Only the ROS run has a goal message (the orchestrator publishes the target; the planner re-confirms
    # the goal it already had, which is no event). Everything else is the same.
    assert ros_events[0] == ("goal_published", None) and ros_events[1:] == local_events


def test_two_lockstep_runs_are_identical(runs):
    base, first, second = runs
    assert first.returncode == 0 and second.returncode == 0
    a = (base / "a" / "trajectory.csv").read_bytes()
    b = (base / "b" / "trajectory.csv").read_bytes()
    assert a == b and len(a) > 1000


def test_case_study_lambda_300_avoids_the_blind_region_under_ros(tmp_path):
    """The route matches lambda under ROS too: the case study at lambda = 300 goes around (no true pose
    inside the blind box, never blind) and reproduces the in-process run. With the paper's pooled blind
    outcomes and identify-every-tile rule (the flip of docs/ARCHITECTURE.md §7.3; the defaults cross at
    lambda = 300 too)."""
    out = tmp_path / "cs300"
    paper_like = ["risk.entry_outcomes=pooled", "control.unidentified_tiles=identify"]
    cmd = [sys.executable, "-m", "blind_planner.cli", "run", "--scenario", "config/case_study.yaml", "--set",
           "risk.lambda=300", *[a for k in paper_like for a in ("--set", k)], "--out", str(out), "--no-progress",
           "--launcher", "module", "--wall-limit", "600"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["success"] and metrics["blind_time_s"] == 0
    box = Scenario.load("config/case_study.yaml").blind_regions[0]
    truth = _poses(out / "bag", "/ground_truth/pose")
    assert len(truth) > 100 and not any(box.contains(p) for p in truth)
    reference = run_closed_loop(Scenario.load("config/case_study.yaml", ["risk.lambda=300", *paper_like]))
    assert metrics["traversal_time_s"] == reference.metrics["traversal_time_s"]


def test_a_scheduled_goal_change_is_followed_identically_under_ros(tmp_path):
    """goal_changes: the orchestrator publishes the new goal stamped t = 1 s; identification refines toward
    it and the planner replans for it at that step in both runs, which stay equal byte for byte."""
    change = "goal_changes=[{at_s: 1.0, goal: [-3.0, -2.5]}]"
    proc = _run(tmp_path / "ros", "--set", change)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    scenario = Scenario.load(SCENARIO, [change])
    local = run_to_folder(scenario, tmp_path / "in_process")
    ros = json.loads((tmp_path / "ros" / "metrics.json").read_text())
    assert ros["success"] and np.linalg.norm(np.array(ros["final_position"]) - [-3.0, -2.5]) <= 0.2
    ros_csv, local_csv = (tmp_path / d / "trajectory.csv" for d in ("ros", "in_process"))
    assert ros_csv.read_bytes() == local_csv.read_bytes()
    assert {k: ros[k] for k in STEP_METRICS} == {k: local.metrics[k] for k in STEP_METRICS}
    ros_events = read_events(tmp_path / "ros" / "events.jsonl")
    assert [(e["event"], e["stamp_ns"]) for e in ros_events if e["event"] != "goal_published"] == [
        (e["event"], e["stamp_ns"]) for e in read_events(tmp_path / "in_process" / "events.jsonl")]
    # the switch happens at the step of t = 1 s: accepted and replanned for there; applied (refined toward)
    # by identification at the first step from then on with a pose (it waits for one)
    with ros_csv.open() as f:
        first_seen = next(round(float(r["t"]) * 1e9) for r in csv.DictReader(f)
                          if float(r["t"]) >= 1.0 and r["observed"] == "1")
    assert [(e["event"], e["stamp_ns"], e["goal"]) for e in ros_events
            if e["event"] in ("goal_accepted", "goal_applied")] == [
        ("goal_accepted", 1_000_000_000, [-3.0, -2.5]), ("goal_applied", first_seen, [-3.0, -2.5])]
    replans = [e for e in ros_events if e["event"] == "replanned"]
    before = [e for e in replans if e["stamp_ns"] < 1_000_000_000]
    at = [e for e in replans if e["stamp_ns"] == 1_000_000_000]
    assert before and at and at[0]["route"][-1] != before[-1]["route"][-1]   # a new goal tile


def test_dropouts_under_ros_equal_the_in_process_loop(tmp_path):
    """Gate drops with dead reckoning: both dropout trackers (identification, controller) decide the same
    under ROS as in process, so the runs stay equal byte for byte."""
    sets = ["gate.drop_probability=0.05", "control.max_dropout_steps=3"]
    proc = _run(tmp_path / "ros", *[a for s in sets for a in ("--set", s)])
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    local = run_to_folder(Scenario.load(SCENARIO, sets), tmp_path / "in_process")
    ros_csv, local_csv = (tmp_path / d / "trajectory.csv" for d in ("ros", "in_process"))
    assert ros_csv.read_bytes() == local_csv.read_bytes()
    ros = json.loads((tmp_path / "ros" / "metrics.json").read_text())
    assert {k: ros[k] for k in STEP_METRICS} == {k: local.metrics[k] for k in STEP_METRICS}
    assert ros["dropouts"] >= 1 and ros["dropouts"] == local.metrics["dropouts"]
    names = [e["event"] for e in read_events(tmp_path / "ros" / "events.jsonl")]
    endings = dropout_endings(names)   # bridged, or run into the blind region (docs/ARCHITECTURE.md §4.10)
    assert len(endings) == ros["dropouts"] and set(endings) <= set(ENDINGS)
    assert names.count("dropout_recovered") == endings.count("dropout_recovered") >= 1


def test_a_second_pose_publisher_cannot_replace_the_gates_poses(tmp_path):
    """Issue 13 item 7: an impostor on `pose` sends plausible poses stamped for current and future
    steps during the whole run. The step nodes take pose k from the gate's tick, so the run equals
    the in-process loop byte for byte, and the conflicts are counted and reported."""
    import os
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from blind_planner.nodes.common import STEP_QOS
    from msg_adapters import state_to_pose

    out = tmp_path / "ros"
    cmd = [sys.executable, "-m", "blind_planner.cli", "run", "--scenario", SCENARIO, "--out", str(out),
           "--no-progress", "--launcher", "module", "--wall-limit", "600"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = None
    try:
        deadline = time.monotonic() + 120
        while not (out / "run.json").exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        domain = json.loads((out / "run.json").read_text())["domain_id"]
        ctx = Context()
        rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("impostor", context=ctx)
        pub = node.create_publisher(type(state_to_pose([0.0, 0.0], 0)), "pose", STEP_QOS)
        period = Scenario.load(SCENARIO).period_ns
        k = 0
        while proc.poll() is None:
            for j in range(k, k + 40):     # a burst of poses for the next 40 steps, 0.3 m off
                pub.publish(state_to_pose([0.8, 2.7 - 0.05 * (j % 40)], j * period))
            k = (k + 10) % 400
            time.sleep(0.05)
        node.destroy_node()
    finally:
        if proc.poll() is None:
            proc.terminate()
        output = proc.communicate(timeout=120)[0]
        if ctx is not None:
            rclpy.try_shutdown(context=ctx)
    assert proc.returncode == 0, output[-3000:]
    local = run_to_folder(Scenario.load(SCENARIO), tmp_path / "in_process")
    assert (out / "trajectory.csv").read_bytes() == (tmp_path / "in_process" / "trajectory.csv").read_bytes()
    ros = json.loads((out / "metrics.json").read_text())
    assert ros["success"] and local.metrics["success"]
    assert ros["pose_conflicts"] > 0
    assert "pose_conflict" in [e["event"] for e in read_events(out / "events.jsonl")]
    assert os.path.exists(out / "logs" / "controller.log")
    assert "pose conflict" in (out / "logs" / "controller.log").read_text()
