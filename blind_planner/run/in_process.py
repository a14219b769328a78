"""The whole closed loop in one process, step by step, without ROS.

It runs exactly the per-step calls the five nodes make under the lockstep protocol (simulator ->
gate -> identification -> planner -> controller -> simulator), so a ROS run and an in-process run
of the same scenario give the same trajectory. Used for fast experiments (scenario search, the
case-study tables), for ROS-free end-to-end tests, and as the reference the ROS run is checked
against.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from blind_planner.cores.controller import ControllerCore, Mode
from blind_planner.cores.controller import status_level as controller_status_level
from blind_planner.cores.gate import GateCore
from blind_planner.cores.identification import STATUS_EVENTS as IDENTIFICATION_STATUS_EVENTS
from blind_planner.cores.identification import IdentificationCore
from blind_planner.cores.planner import PlannerCore
from blind_planner.cores.planner import status_level as planner_status_level
from blind_planner.cores.sim import SimCore
from blind_planner.cores.sim_stepper import ApplyCommand, SimStepper
from blind_planner.run.recording import write_json_atomic
from blind_planner.run.results import RunResult
from blind_planner.run.tracker import RunTracker
from blind_planner.scenario.config import Scenario
from blind_planner.views.report import try_run_report


@dataclass
class StepRecord:
    t_ns: int
    x: np.ndarray
    u: np.ndarray
    observed: bool
    tile: int | None
    mode: str


@dataclass
class ClosedLoopResult:
    result: RunResult
    failure_reason: str | None
    rows: list[StepRecord]
    events: list[dict]
    metrics: dict = field(default_factory=dict)


def _status(node: str, stamp: int, event: dict, level: str = "ok", **extra) -> dict:
    return {"node": node, "level": level, "stamp_ns": stamp, **extra, **event}


def run_closed_loop(scenario: Scenario, max_steps: int | None = None, progress=None,
                    observer=None, out_dir: str | Path | None = None) -> ClosedLoopResult:
    """Run the scenario to success, failure, or ``sim.max_sim_time``; return rows, events, metrics.

    The outcome and ``metrics`` come from the ROS run's own bookkeeping
    (:class:`~blind_planner.run.tracker.RunTracker`), fed per step with what the run monitor would
    receive, so both kinds of run report the same metrics. With ``out_dir`` the tracker writes
    trajectory.csv and events.jsonl there as the run goes (see :func:`run_to_folder`).

    ``observer(t_ns, x_true, observed, abstraction, policy)`` (optional) is called every step with
    the planner's current view, e.g. to count blind-tile exits against their predicted outcomes.
    """
    wall0 = time.perf_counter()
    dt_ns = scenario.period_ns
    gate = GateCore(scenario.blind_regions, float(scenario["gate.noise_std"]),
                    float(scenario["gate.drop_probability"]), int(scenario["gate.seed"]))
    ident = IdentificationCore(scenario)
    planner = PlannerCore(scenario)
    ctrl = ControllerCore(scenario)
    tracker = RunTracker(scenario, out_dir, lag_steps=1)
    workspace = scenario.workspace
    k_max = scenario.max_steps   # the time limit's one rule (the simulator node and the tracker use it too)
    if max_steps is not None:
        k_max = min(k_max, max_steps)
    rows: list[StepRecord] = []
    events: list[dict] = []
    u_prev = None
    abstraction = policy = None
    sim = None
    try:
        # the scenario's goal changes are queued by each core and recorded by the tracker from the scenario
        sim = SimCore(scenario.dynamics(), scenario.start, scenario.dt, altitude=float(scenario["sim.altitude"]),
                      tracking=scenario["sim.tracking"])
        # the simulator node's stepping rules (lockstep; no peers to wait for, no resends)
        stepper = SimStepper(dt_ns, k_max, scenario.m)
        stepper.start()
        while not stepper.finished:
            t_ns = stepper.t_ns
            x_true = sim.x.copy()
            tracker.on_pose(t_ns, x_true)
            if not workspace.contains(x_true):
                events.append({"t": t_ns * 1e-9, "event": "left_workspace", "x": x_true.tolist()})
                tracker.on_status(_status("quadrotor_sim", t_ns, {"event": "left_workspace"}, "error",
                                          message=f"left the workspace at {x_true.tolist()}"))
                break
            decision = gate.filter(x_true)
            tracker.on_tick(t_ns, decision.observed, decision.dropped)
            x_meas = None if not decision.observed or decision.x_out is None else np.asarray(decision.x_out)
            io = ident.step(t_ns, x_meas, u_prev)
            if io.abstraction is not None:
                abstraction = io.abstraction
                tracker.on_abstraction(abstraction.to_dict())   # what the node publishes
            plan = planner.step(t_ns, x_meas, abstraction, io.abstraction is not None)
            if plan.policy is not None:
                policy = plan.policy
                tracker.on_policy(policy.to_dict())
            out = ctrl.step(t_ns, x_meas, abstraction, policy, io.excitation_u)
            for src in (io.events, plan.events, out.events):
                for e in src:
                    events.append({"t": t_ns * 1e-9, **e})
            tracker.on_controller_state(t_ns, out.tile, out.mode.value, bool(out.tile_blind))
            tracker.on_cmd(t_ns, out.u)
            for e in io.events:
                if e.get("event") in IDENTIFICATION_STATUS_EVENTS:
                    tracker.on_status(_status("identification", t_ns, e))
            for e in plan.events:
                tracker.on_status(_status("ssp_planner", t_ns, e, planner_status_level(e)))
            for e in out.events:
                tracker.on_status(_status("controller", t_ns, e, controller_status_level(e), mode=out.mode.value))
            rows.append(StepRecord(t_ns, x_true, out.u.copy(), decision.observed, out.tile, out.mode.value))
            if observer is not None:
                observer(t_ns, x_true, decision.observed, abstraction, policy)
            if tracker.ended:
                break
            if progress is not None:
                progress(t_ns * 1e-9, out.tile, out.mode.value, not decision.observed)
            for action in stepper.on_command(t_ns, out.u):   # apply u for step k; then step k+1 or the end
                if isinstance(action, ApplyCommand) and action.integrate:
                    sim.step(action.u)
            u_prev = out.u
        else:
            if max_steps is not None and not tracker.ended:
                tracker.end(RunResult.TIMEOUT, f"max_steps = {max_steps} reached")
    except KeyboardInterrupt:
        tracker.end(RunResult.INTERRUPTED, "interrupted")
    except BaseException as exc:  # a bug: the run folder still gets its rows and metrics, then it propagates
        tracker.end(RunResult.INTERRUPTED, f"in-process loop stopped by {type(exc).__name__}: {exc}")
        _finish(tracker, out_dir, wall0)
        raise
    finally:
        if sim is not None:
            sim.close()
    metrics = _finish(tracker, out_dir, wall0)
    return ClosedLoopResult(RunResult(metrics["result"]), metrics["failure_reason"], rows, events, metrics)


def _finish(tracker: RunTracker, out_dir: str | Path | None, wall0: float) -> dict:
    """Close the tracker's files and, with a run folder, write metrics.json and report.md."""
    metrics = tracker.close(wall_time_s=time.perf_counter() - wall0, mode_of_run="in_process")
    if out_dir is not None:
        write_json_atomic(Path(out_dir) / "metrics.json", metrics)
        try_run_report(out_dir)
    return metrics


__all__ = ["ClosedLoopResult", "Mode", "StepRecord", "run_closed_loop", "run_to_folder"]


@dataclass
class FolderOutcome:
    """What :func:`run_to_folder` returns (the fields the CLI uses, like the orchestrator's outcome)."""

    result: RunResult
    metrics: dict

    @property
    def success(self) -> bool:
        return self.result is RunResult.SUCCEEDED


def run_to_folder(scenario: Scenario, out_dir: str | Path) -> FolderOutcome:
    """Run in process and write metrics.json, trajectory.csv, events.jsonl, views.jsonl and report.md
    into ``out_dir``.

    The files are the ROS run's, written by the same recorder as the run goes; metrics.json is
    written whatever happened (when the loop raises, before the error propagates).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("metrics.json", "report.md", "figure.png", "views.jsonl"):   # as the ROS run: no old outcome
        (out / stale).unlink(missing_ok=True)
    scenario.dump(out / "scenario.resolved.yaml")
    res = run_closed_loop(scenario, out_dir=out)   # an interrupt ends it as INTERRUPTED, rows kept
    return FolderOutcome(res.result, res.metrics)
