"""The whole loop in one process (no ROS): success through a blind region, blindness, determinism."""

import numpy as np
import pytest

from blind_planner.run.in_process import run_closed_loop
from blind_planner.run.results import RunResult
from blind_planner.scenario.config import Scenario


@pytest.fixture(scope="module")
def ci_run():
    scenario = Scenario.load("config/ci_small.yaml")
    return scenario, run_closed_loop(scenario)


def test_reaches_the_target_through_the_blind_region(ci_run):
    scenario, res = ci_run
    assert res.result is RunResult.SUCCEEDED, res.failure_reason
    last = res.rows[-1]
    assert np.linalg.norm(last.x - scenario.target) <= scenario["target_tolerance"]
    assert res.metrics["blind_time_s"] > 0
    assert res.metrics["blind_tiles_entered"] >= 1
    modes = {r.mode for r in res.rows}
    assert {"IDENTIFY", "REACH", "BLIND_OPEN_LOOP", "FINAL_APPROACH"} <= modes


def test_the_gate_blinded_every_step_inside_the_blind_box(ci_run):
    scenario, res = ci_run
    box = scenario.blind_regions[0]
    inside = [r for r in res.rows if box.contains(r.x)]
    assert inside, "the run never entered the blind box"
    assert all(not r.observed for r in inside)
    assert all(r.observed for r in res.rows if not box.contains(r.x))
    assert all(r.mode in ("BLIND_OPEN_LOOP", "RECOVER") for r in res.rows if not r.observed)


def test_commands_stay_in_the_input_box(ci_run):
    scenario, res = ci_run
    U = np.array([r.u for r in res.rows])
    assert np.all(U >= scenario.input_box.lo - 1e-12) and np.all(U <= scenario.input_box.hi + 1e-12)


def test_same_scenario_twice_is_identical():
    scenario = Scenario.load("config/ci_small.yaml")
    a = run_closed_loop(scenario, max_steps=25)
    b = run_closed_loop(scenario, max_steps=25)
    assert len(a.rows) == len(b.rows) > 20
    for ra, rb in zip(a.rows, b.rows):
        assert ra.t_ns == rb.t_ns and ra.mode == rb.mode and ra.tile == rb.tile
        assert np.array_equal(ra.x, rb.x) and np.array_equal(ra.u, rb.u)


def test_the_time_limit_is_one_rule_in_the_loop_and_the_tracker():
    """``sim.max_sim_time`` not a multiple of the period: the in-process loop and the run tracker both end
    at ``Scenario.max_steps``, the first step at or after the limit (the simulator node: test_sim_node)."""
    from blind_planner.run.tracker import RunTracker

    s = Scenario.load("config/ci_small.yaml", ["sim.max_sim_time=0.12"])
    assert s.max_steps == 3 and s.max_stamp_ns == 150_000_000
    res = run_closed_loop(s)
    assert res.result is RunResult.TIMEOUT, res.failure_reason
    assert [r.t_ns for r in res.rows] == [k * s.period_ns for k in range(s.max_steps + 1)]
    assert "sim.max_sim_time = 0.12 s" in res.failure_reason
    tracker = RunTracker(s, None)
    for k in range(s.max_steps):
        tracker.on_pose(k * s.period_ns, s.start)
        assert not tracker.ended, k
    tracker.on_pose(s.max_steps * s.period_ns, s.start)
    assert tracker.result is RunResult.TIMEOUT and tracker.end_stamp == s.max_stamp_ns


def test_in_process_cli_run_writes_its_files_even_when_it_fails(tmp_path):
    from blind_planner.cli import main

    out = tmp_path / "short"
    code = main(["run", "--scenario", "config/ci_small.yaml", "--set", "sim.max_sim_time=0.3", "--out", str(out),
                 "--in-process", "--no-progress"])
    assert code == 1
    import csv
    import json
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["success"] is False and metrics["result"] == "timeout"
    rows = list(csv.DictReader(open(out / "trajectory.csv")))
    assert len(rows) == 7 and rows[0]["mode"] == "IDENTIFY"
    events = [json.loads(line)["event"] for line in (out / "events.jsonl").read_text().splitlines()]
    assert events[0] == "tile_entered" and events[-2:] == ["run_end_decided", "run_end"]


def test_in_process_folder_keeps_rows_and_metrics_when_the_loop_raises(tmp_path, monkeypatch):
    from blind_planner.run import in_process as closed_loop

    calls = {"n": 0}
    original = closed_loop.ControllerCore.step

    def failing_step(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("controller bug")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(closed_loop.ControllerCore, "step", failing_step)
    out = tmp_path / "crash"
    with pytest.raises(RuntimeError, match="controller bug"):
        closed_loop.run_to_folder(Scenario.load("config/ci_small.yaml"), out)
    import json
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["result"] == "interrupted" and "RuntimeError: controller bug" in metrics["failure_reason"]
    lines = (out / "trajectory.csv").read_text().splitlines()
    assert len(lines) == 1 + 5   # header, four complete steps and the pose of the step that raised
    assert lines[-1].split(",")[-1] == "" and metrics["steps"] == 5


def test_algorithms_and_the_in_process_loop_do_not_import_rclpy():
    import subprocess
    import sys

    code = ("import sys, blind_planner.run.in_process, blind_planner.run.tracker, blind_planner.tools.ssp_benchmark; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosidl_runtime_py')); "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_refit_while_driving_uses_the_driving_samples():
    scenario = Scenario.load("config/ci_small.yaml", ["identification.refit_while_driving=true"])
    res = run_closed_loop(scenario)
    assert res.result is RunResult.SUCCEEDED, res.failure_reason
    refits = [e for e in res.events if e["event"] == "tile_refit"]
    identified = {e["tile"]: e["samples"] for e in res.events if e["event"] == "tile_identified"}
    assert refits, "no tile was refit on its driving samples"
    for e in refits:
        assert e["samples"] > identified[e["tile"]] and e["residual_rms"] < 0.05
