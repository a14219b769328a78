"""Process management of a run with the five real node executables (``python -m``, source tree).

Every process a test starts is killed at teardown even when the test fails (the ``cleanup``
fixture kills the orchestrator and every node pid listed in the run's run.json).
"""

import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from blind_planner.errors import OrchestratorError
from blind_planner.run import orchestrator
from blind_planner.run.processes import NodeProcess, ProcessGroup, describe_exit, node_command, read_tail
from blind_planner.run.recording import read_bag_counts, read_events
from blind_planner.scenario.config import NODE_NAMES, Scenario

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.ros


def pid_gone(pid: int) -> bool:
    """True when the process no longer exists (a zombie counts as gone: it has exited)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return True
    return stat.rsplit(")", 1)[1].split()[0] in ("Z", "X")


def wait_for(cond, timeout: float, step: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return cond()


def run_info(out: Path) -> dict:
    try:
        return json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        return {}


@pytest.fixture
def cleanup():
    """Register Popen objects and run folders; everything still alive is SIGKILLed at teardown."""
    popens: list[subprocess.Popen] = []
    outs: list[Path] = []
    yield popens, outs
    for p in popens:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
    for out in outs:
        for node in run_info(out).get("nodes", {}).values():
            pid = node.get("pid")
            if pid and not pid_gone(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass


@pytest.fixture
def scenario(case_study_path) -> Scenario:
    return Scenario.load(case_study_path)


def start_cli_run(out: Path, case_study_path: Path, cleanup) -> subprocess.Popen:
    popens, outs = cleanup
    outs.append(out)
    out.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        [sys.executable, "-m", "blind_planner.cli", "run", "--scenario", str(case_study_path), "--out", str(out),
         "--no-progress", "--launcher", "module", "--wall-limit", "120"],
        cwd=ROOT, stdout=open(out.parent / f"{out.name}.stdout", "w"), stderr=subprocess.STDOUT)
    popens.append(proc)
    return proc


def wait_running(out: Path, proc: subprocess.Popen, timeout: float = 60.0) -> dict:
    ok = wait_for(lambda: run_info(out).get("state") == "running" or proc.poll() is not None, timeout)
    info = run_info(out)
    assert ok and info.get("state") == "running", (info, (out.parent / f"{out.name}.stdout").read_text())
    return info


def graph_names(domain_id: int, expected, timeout: float = 10.0) -> set[str]:
    """Node names seen in ``domain_id`` by a helper node of this test (waits for ``expected``)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    node = Node("test_graph_probe", context=ctx)
    try:
        wait_for(lambda: set(expected) <= {n for n, _ in node.get_node_names_and_namespaces()}, timeout)
        return {n for n, _ in node.get_node_names_and_namespaces()}
    finally:
        node.destroy_node()
        ctx.try_shutdown()


# -- unit level ---------------------------------------------------------------------------------

def test_node_command_prefers_installed_executable(tmp_path):
    exe = tmp_path / "lib" / "blind_planner" / "controller"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    assert node_command("controller", "p.yaml", "auto", prefix=tmp_path) == [
        str(exe), "--ros-args", "--params-file", "p.yaml"]
    assert node_command("controller", "p.yaml", "module", prefix=tmp_path) == [
        sys.executable, "-m", "blind_planner.nodes.controller", "--ros-args", "--params-file", "p.yaml"]
    assert node_command("ssp_planner", None, "auto", prefix=tmp_path) == [
        sys.executable, "-m", "blind_planner.nodes.ssp_planner"]
    with pytest.raises(OrchestratorError, match="ssp_planner not found"):
        node_command("ssp_planner", None, "installed", prefix=tmp_path)
    with pytest.raises(OrchestratorError, match="unknown launcher"):
        node_command("ssp_planner", None, "docker")


def test_describe_exit_and_read_tail(tmp_path):
    assert describe_exit(3) == "exit code 3"
    assert describe_exit(-9) == "killed by SIGKILL"
    log = tmp_path / "x.log"
    log.write_text("".join(f"line {i}\n" for i in range(30)))
    assert read_tail(log, 3) == ["line 27", "line 28", "line 29"]
    assert read_tail(tmp_path / "missing.log") == []


def test_stop_escalates_to_sigkill_for_a_process_ignoring_signals(tmp_path):
    code = ("import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); time.sleep(60)")
    p = NodeProcess("stubborn", [sys.executable, "-c", code], tmp_path / "stubborn.log")
    group = ProcessGroup([p])
    group.start_all()
    try:
        assert wait_for(lambda: "ready" in p.log_path.read_text().splitlines(), 10.0)
        t = time.monotonic()
        codes = group.stop(int_grace_s=0.3, term_grace_s=0.3, kill_grace_s=2.0)
        assert codes == {"stubborn": -signal.SIGKILL}
        assert time.monotonic() - t < 3.0
    finally:
        if p.running:
            p.popen.kill()


def test_every_outcome_writes_the_run_folder_also_when_reused(scenario, tmp_path):
    out = tmp_path / "run"
    for _ in range(2):  # the second run into the same folder replaces the bag and the files
        outcome = orchestrator.run(scenario, out, handle_signals=False, nodes=(), wall_limit_s=0.3)
        m = json.loads((out / "metrics.json").read_text())
        assert m == json.loads(json.dumps(outcome.metrics))
        assert m["result"] == "timeout" and m["failure_reason"] == "wall-clock limit of 0.3 s reached"
        assert m["scenario"] == scenario.data and m["node_exit_codes"] == {}
        assert read_bag_counts(out / "bag") == {"/goal_pose": 1}
        assert (out / "trajectory.csv").read_text() == "t,x1,x2,u1,u2,observed,tile,mode\n"
        assert [e["event"] for e in read_events(out / "events.jsonl")] == [
            "goal_published", "run_end_decided", "run_end"]
        assert run_info(out)["state"] == "finished"
        assert (out / "scenario.resolved.yaml").exists() and (out / "controller.params.yaml").exists()


def test_a_node_that_cannot_be_started(scenario, tmp_path):
    outcome = orchestrator.run(scenario, tmp_path / "run", handle_signals=False, nodes=("controller",),
                               command_overrides={"controller": [str(tmp_path / "no-such-exe")]}, err=io.StringIO())
    assert outcome.result.value == "failed_node_died"
    assert outcome.metrics["failure_reason"].startswith("cannot start node 'controller'")


# -- with the real nodes ------------------------------------------------------------------------

def test_a_killed_node_is_reported_and_the_rest_are_stopped(scenario, tmp_path, cleanup):
    out = tmp_path / "run"
    cleanup[1].append(out)
    killed = {}

    def killer():
        if wait_for(lambda: run_info(out).get("state") == "running", 60.0):
            pid = run_info(out)["nodes"]["controller"]["pid"]
            killed["pid"] = pid
            os.kill(pid, signal.SIGKILL)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    err = io.StringIO()
    outcome = orchestrator.run(scenario, out, launcher="module", handle_signals=False, wall_limit_s=60, err=err)
    thread.join(timeout=5)
    m = outcome.metrics
    assert killed, err.getvalue()
    assert m["result"] == "failed_node_died" and outcome.success is False
    assert m["died_node"]["node"] == "controller" and m["died_node"]["exit_code"] == -signal.SIGKILL
    assert m["died_node"]["log_tail"][0].startswith("# ") and "blind_planner.nodes.controller" in m["died_node"][
        "log_tail"][0]
    assert m["failure_reason"] == "node 'controller' died during the run (killed by SIGKILL)"
    text = err.getvalue()
    assert "node 'controller' died (killed by SIGKILL)" in text and "lines of" in text and "controller.log" in text
    assert set(m["node_exit_codes"]) == set(NODE_NAMES)
    assert all(code is not None for code in m["node_exit_codes"].values())
    assert all(pid_gone(n["pid"]) for n in run_info(out)["nodes"].values())
    assert json.loads((out / "metrics.json").read_text())["result"] == "failed_node_died"
    assert [e["event"] for e in read_events(out / "events.jsonl")][-3:] == ["node_died", "run_end_decided", "run_end"]


def test_sigterm_to_the_orchestrator_stops_every_node(case_study_path, tmp_path, cleanup):
    out = tmp_path / "run"
    proc = start_cli_run(out, case_study_path, cleanup)
    info = wait_running(out, proc)
    names = graph_names(info["domain_id"], NODE_NAMES)
    assert set(NODE_NAMES) <= names
    pids = [n["pid"] for n in info["nodes"].values()]
    assert all(not pid_gone(p) for p in pids)
    t = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=20)
    assert time.monotonic() - t < 10.0
    assert rc == 1
    assert all(pid_gone(p) for p in pids)
    m = json.loads((out / "metrics.json").read_text())
    assert m["result"] == "interrupted" and m["failure_reason"] == "interrupted by SIGTERM"
    assert set(m["node_exit_codes"]) == set(NODE_NAMES)
    assert all(code is not None for code in m["node_exit_codes"].values()), m["node_exit_codes"]
    counts = read_bag_counts(out / "bag")
    assert counts == {t: n for t, n in m["messages_received"].items() if n}
    assert counts.get("/goal_pose") == 1
    assert run_info(out)["state"] == "finished"


def test_children_die_when_the_orchestrator_is_killed(case_study_path, tmp_path, cleanup):
    out = tmp_path / "run"
    proc = start_cli_run(out, case_study_path, cleanup)
    info = wait_running(out, proc)
    pids = [n["pid"] for n in info["nodes"].values()]
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert wait_for(lambda: all(pid_gone(p) for p in pids), 10.0), [p for p in pids if not pid_gone(p)]


def test_a_node_that_never_joins_times_out_by_name(scenario, tmp_path):
    out = tmp_path / "run"
    never = [sys.executable, "-c", "import time; time.sleep(120)"]
    err = io.StringIO()
    t = time.monotonic()
    outcome = orchestrator.run(scenario, out, launcher="module", handle_signals=False, startup_timeout_s=4.0,
                               nodes=("observation_gate", "controller"), command_overrides={"controller": never},
                               err=err)
    assert time.monotonic() - t < 30
    m = outcome.metrics
    assert m["result"] == "timeout"
    assert m["failure_reason"].startswith("node(s) did not join the ROS graph within 4 s: controller (")
    assert "observation_gate" not in m["failure_reason"].split("(")[0]
    assert "did not join" in err.getvalue()
    assert set(m["node_exit_codes"]) == {"observation_gate", "controller"}
    assert all(pid_gone(n["pid"]) for n in run_info(out)["nodes"].values())


def test_a_node_dying_at_startup_is_reported_with_code_and_log(scenario, tmp_path):
    out = tmp_path / "run"
    dying = [sys.executable, "-c", "import sys; print('bad parameter foo'); sys.exit(3)"]
    err = io.StringIO()
    outcome = orchestrator.run(scenario, out, launcher="module", handle_signals=False, startup_timeout_s=30.0,
                               nodes=("observation_gate", "controller"), command_overrides={"controller": dying},
                               record=False, err=err)
    m = outcome.metrics
    assert m["result"] == "failed_node_died"
    assert m["died_node"]["node"] == "controller" and m["died_node"]["exit_code"] == 3
    assert m["died_node"]["log_tail"][-1] == "bad parameter foo"
    assert m["failure_reason"] == "node 'controller' died before joining the ROS graph (exit code 3)"
    assert "node 'controller' died (exit code 3)" in err.getvalue() and "    bad parameter foo" in err.getvalue()
    assert not (out / "bag").exists()
    assert all(pid_gone(n["pid"]) for n in run_info(out)["nodes"].values())


# -- a closed loop with the real simulator and gate and a stand-in controller ------------------

STAND_IN_CONTROLLER = r"""
import sys
import numpy as np
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.node import Node
from std_msgs.msg import String
from blind_planner.scenario.config import Scenario
from blind_planner import topics
from blind_planner.nodes import common as c
from msg_adapters import encode_json, input_to_twist, pose_to_state

sc = Scenario.load(sys.argv[1])
dyn = sc.dynamics()


class StandIn(Node):
    # Test stand-in: true-dynamics inversion towards the goal at 2 m/s, from the true pose.
    def __init__(self):
        super().__init__("controller")
        self.goal, self.pending = None, None
        self.cmd = self.create_publisher(TwistStamped, topics.CMD_VEL, c.STEP_QOS)
        self.state = self.create_publisher(String, topics.CONTROLLER_STATE, c.STEP_QOS)
        self.create_subscription(PoseStamped, topics.GROUND_TRUTH_POSE, self.on_pose, c.STEP_QOS)
        self.create_subscription(PoseStamped, topics.GOAL_POSE, self.on_goal, c.LATCHED_QOS)

    def on_goal(self, msg):
        self.goal = pose_to_state(msg, sc.n)[0]
        if self.pending is not None:
            self.on_pose(self.pending)

    def on_pose(self, msg):
        if self.goal is None:  # nothing moves before the goal
            self.pending = msg
            return
        x, stamp = pose_to_state(msg, sc.n)
        d = self.goal - x
        dist = float(np.linalg.norm(d))
        v = d / dist * min(2.0, dist / sc.dt) if dist > 0 else np.zeros(sc.n)
        u = np.clip(np.linalg.solve(dyn.g(x), v - dyn.f(x)), sc.input_box.lo, sc.input_box.hi)
        tile = (int(np.floor(x[0])) + 8) * 16 + int(np.floor(x[1])) + 8   # 1 m cell id, see _cell
        blind = any(b.contains(x) for b in sc.blind_regions)
        self.state.publish(encode_json("blind_planner/status", {
            "node": "controller", "kind": "controller_state", "stamp_ns": stamp, "tile": tile,
            "tile_blind": blind, "mode": "open_loop" if blind else "reach"}))
        self.cmd.publish(input_to_twist(u, stamp))


raise SystemExit(c.run_node(StandIn))
"""


def _cell(tile_id: int) -> tuple[int, int]:
    """The stand-in controller's 1 m cell (floor x1, floor x2) from its tile id (ids are integers)."""
    return tile_id // 16 - 8, tile_id % 16 - 8


def _closed_loop_run(case_study_path, out: Path):
    scenario = Scenario.load(case_study_path, ["blind_regions=[[[-1, 1], [3, 5]]]", "start=[0, 6.5]",
                                               "target=[0, 1.5]", "sim.max_sim_time=30"])
    argv = [sys.executable, "-c", STAND_IN_CONTROLLER, str(out / "scenario.resolved.yaml")]
    return orchestrator.run(scenario, out, launcher="module", handle_signals=False, wall_limit_s=60,
                            nodes=("quadrotor_sim", "observation_gate", "controller"),
                            command_overrides={"controller": argv})


def test_closed_loop_success_is_recorded_and_deterministic(case_study_path, tmp_path, cleanup):
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        cleanup[1].append(out)
        outcome = _closed_loop_run(case_study_path, out)
        assert outcome.result.value == "succeeded", (outcome.metrics["failure_reason"],
                                                     (out / "logs" / "controller.log").read_text()[-2000:])
        runs.append((out, outcome.metrics))
    (a, ma), (b, mb) = runs
    assert (a / "trajectory.csv").read_bytes() == (b / "trajectory.csv").read_bytes()
    keys = ("result", "traversal_time_s", "blind_time_s", "blind_tiles_entered", "tiles_visited", "final_error_m",
            "steps", "trajectory_rows")
    assert {k: ma[k] for k in keys} == {k: mb[k] for k in keys}
    assert 2.0 < ma["traversal_time_s"] < 3.5
    assert 0.7 < ma["blind_time_s"] < 1.3 and ma["blind_tiles_entered"] >= 1
    assert ma["blind_tiles_entered_source"] == "controller_state" and ma["final_error_m"] <= 0.2
    assert _cell(ma["tiles_visited"][0]) == (0, 6) and _cell(ma["tiles_visited"][-1])[1] == 1
    header, rows = _read_csv(a / "trajectory.csv")
    assert header == ["t", "x1", "x2", "u1", "u2", "observed", "tile", "mode"]
    assert len(rows) == ma["steps"] == ma["trajectory_rows"]
    assert all(all(cell != "" for cell in r) for r in rows)  # every row complete
    assert [r[0] for r in rows] == [repr(k * 50_000_000 / 1e9) for k in range(len(rows))]
    assert (float(rows[0][1]), float(rows[0][2])) == (0.0, 6.5)
    assert sum(r[5] == "0" for r in rows) == ma["blind_steps"]
    names = [e["event"] for e in read_events(a / "events.jsonl")]
    assert names.count("sight_lost") == 1 and names.count("sight_regained") == 1
    # The closed events.jsonl is in stamp order whatever order the topics arrived in, the run's end
    # last, and so repeatable across two lockstep runs.
    assert names[-2:] == ["run_end_decided", "run_end"] and names.count("target_reached") == 1
    stamps = [e["stamp_ns"] for e in read_events(a / "events.jsonl")[:-2] if e["stamp_ns"] is not None]
    assert stamps == sorted(stamps)
    assert (a / "events.jsonl").read_bytes() == (b / "events.jsonl").read_bytes()
    counts = read_bag_counts(a / "bag")
    assert counts["/ground_truth/pose"] >= ma["steps"] and counts["/goal_pose"] == 1
    assert counts["/cmd_vel"] >= ma["steps"] - 1 and counts["/blind_planner/gate_tick"] >= ma["steps"]


def _read_csv(path: Path):
    import csv

    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]
