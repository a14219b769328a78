"""The whole loop in one process (no ROS): success through a blind region, blindness, determinism."""

import numpy as np
import pytest

from blind_planner.closed_loop import run_closed_loop
from blind_planner.config import Scenario
from blind_planner.results import RunResult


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
    assert (out / "events.jsonl").read_text().count("tile_entry") >= 1


def test_refit_while_driving_uses_the_driving_samples():
    scenario = Scenario.load("config/ci_small.yaml", ["identification.refit_while_driving=true"])
    res = run_closed_loop(scenario)
    assert res.result is RunResult.SUCCEEDED, res.failure_reason
    refits = [e for e in res.events if e["event"] == "tile_refit"]
    identified = {e["tile"]: e["samples"] for e in res.events if e["event"] == "tile_identified"}
    assert refits, "no tile was refit on its driving samples"
    for e in refits:
        assert e["samples"] > identified[e["tile"]] and e["residual_rms"] < 0.05
