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

import numpy as np

from .config import Scenario
from .controller_core import ControllerCore, Mode
from .gate_core import GateCore
from .identification_core import IdentificationCore
from .planner_core import PlannerCore
from .results import RunResult
from .sim_core import SimCore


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


def run_closed_loop(scenario: Scenario, max_steps: int | None = None, progress=None,
                    observer=None) -> ClosedLoopResult:
    """Run the scenario to success, failure, or ``sim.max_sim_time``; return rows, events, metrics.

    ``observer(t_ns, x_true, observed, abstraction, policy)`` (optional) is called every step with
    the planner's current view, e.g. to count blind-tile exits against their predicted outcomes.
    """
    wall0 = time.perf_counter()
    dt_ns = scenario.period_ns
    dt = dt_ns * 1e-9
    gate = GateCore(scenario.blind_regions, float(scenario["gate.noise_std"]),
                    float(scenario["gate.drop_probability"]), int(scenario["gate.seed"]))
    ident = IdentificationCore(scenario)
    planner = PlannerCore(scenario)
    ctrl = ControllerCore(scenario)
    sim = SimCore(scenario.dynamics(), scenario.start, dt, altitude=float(scenario["sim.altitude"]),
                  tracking=scenario["sim.tracking"])      # last: nothing after it can fail before the try
    workspace = scenario.workspace
    target, tol = scenario.target, float(scenario["target_tolerance"])
    k_max = int(np.floor(float(scenario["sim.max_sim_time"]) / dt + 1e-9))
    if max_steps is not None:
        k_max = min(k_max, max_steps)
    rows: list[StepRecord] = []
    events: list[dict] = []
    result, reason = RunResult.TIMEOUT, f"sim.max_sim_time {scenario['sim.max_sim_time']} s reached"
    u_prev = None
    abstraction = policy = None
    try:
        for k in range(k_max + 1):
            t_ns = k * dt_ns
            x_true = sim.x.copy()
            if not workspace.contains(x_true):
                result, reason = RunResult.FAILED_LEFT_WORKSPACE, f"left the workspace at {x_true.tolist()}"
                events.append({"t": t_ns * 1e-9, "event": "left_workspace", "x": x_true.tolist()})
                break
            decision = gate.filter(x_true)
            x_meas = None if not decision.observed or decision.x_out is None else np.asarray(decision.x_out)
            io = ident.step(t_ns, x_meas, u_prev)
            if io.abstraction is not None:
                abstraction = io.abstraction
            plan = planner.step(t_ns, x_meas, abstraction, io.abstraction is not None)
            if plan.policy is not None:
                policy = plan.policy
            out = ctrl.step(t_ns, x_meas, abstraction, policy, io.excitation_u)
            for src in (io.events, plan.events, out.events):
                for e in src:
                    events.append({"t": t_ns * 1e-9, **e})
            if plan.no_policy:
                result, reason = RunResult.FAILED_NO_POLICY, plan.reason
                break
            if any(e.get("event") == "blind_too_long" for e in out.events):
                result, reason = RunResult.FAILED_BLIND_TOO_LONG, "blind longer than control.blind_watchdog_s"
                break
            rows.append(StepRecord(t_ns, x_true, out.u.copy(), decision.observed, out.tile, out.mode.value))
            if observer is not None:
                observer(t_ns, x_true, decision.observed, abstraction, policy)
            if float(np.linalg.norm(x_true - target)) <= tol:   # the run monitor's rule (true pose)
                result, reason = RunResult.SUCCEEDED, None
                break
            if progress is not None:
                progress(t_ns * 1e-9, out.tile, out.mode.value, not decision.observed)
            sim.step(out.u)
            u_prev = out.u
    except KeyboardInterrupt:
        result, reason = RunResult.INTERRUPTED, "interrupted"
    finally:
        sim.close()
    res = ClosedLoopResult(result, reason, rows, events)
    res.metrics = summarise(scenario, res, time.perf_counter() - wall0, abstraction)
    return res


def summarise(scenario: Scenario, res: ClosedLoopResult, wall_time_s: float, abstraction=None) -> dict:
    """metrics.json content from the rows and events (same keys as the ROS run's monitor)."""
    dt = scenario.dt
    rows = res.rows
    tiles = []
    for r in rows:
        if r.tile is not None and (not tiles or tiles[-1] != r.tile):
            tiles.append(r.tile)
    blind_entries = 0
    prev_blind = False
    for r in rows:
        blind_now = not r.observed
        if blind_now and not prev_blind:
            blind_entries += 1
        prev_blind = blind_now
    blind_tiles = set()
    if abstraction is not None:
        blind_tiles = {t for t in tiles if t in abstraction.tiles and abstraction.tiles[t].blind}
    sim_t = rows[-1].t_ns * 1e-9 if rows else 0.0
    final_err = float(np.linalg.norm(rows[-1].x - scenario.target)) if rows else None
    return {
        "success": res.result is RunResult.SUCCEEDED,
        "result": res.result.value,
        "failure_reason": res.failure_reason,
        "traversal_time_s": sim_t if res.result is RunResult.SUCCEEDED else None,
        "blind_time_s": dt * sum(1 for r in rows if not r.observed),
        "blind_tiles_entered": len(blind_tiles),
        "blind_episodes": blind_entries,
        "tiles_visited": tiles,
        "replans": sum(1 for e in res.events if e.get("event") == "replanned"),
        "unintended_transitions": sum(1 for e in res.events if e.get("event") == "unintended_transition"),
        "identified_tiles": sum(1 for e in res.events if e.get("event") == "tile_identified"),
        "final_error_m": final_err,
        "sim_time_s": sim_t,
        "wall_time_s": wall_time_s,
        "real_time_factor": sim_t / wall_time_s if wall_time_s > 0 else None,
        "modes": sorted({r.mode for r in rows}),
        "lambda": float(scenario["risk.lambda"]),
        "scenario": scenario.data,
    }


__all__ = ["ClosedLoopResult", "Mode", "StepRecord", "run_closed_loop", "summarise"]


@dataclass
class FolderOutcome:
    """What :func:`run_to_folder` returns (the fields the CLI uses, like the orchestrator's outcome)."""

    result: RunResult
    metrics: dict

    @property
    def success(self) -> bool:
        return self.result is RunResult.SUCCEEDED


def run_to_folder(scenario: Scenario, out_dir) -> FolderOutcome:
    """Run in process and write metrics.json, trajectory.csv and events.jsonl into ``out_dir``.

    The files have the ROS run's formats; metrics are written even when the run fails or is
    interrupted (the rows so far are kept).
    """
    import json
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenario.dump(out / "scenario.resolved.yaml")
    res = run_closed_loop(scenario)   # an interrupt ends it as INTERRUPTED with the rows so far
    n, m = scenario.n, scenario.m
    header = ["t"] + [f"x{i + 1}" for i in range(n)] + [f"u{i + 1}" for i in range(m)] + ["observed", "tile", "mode"]
    lines = [",".join(header)]
    for r in res.rows:
        cells = [repr(r.t_ns * 1e-9)] + [repr(float(v)) for v in r.x] + [repr(float(v)) for v in r.u]
        cells += ["1" if r.observed else "0", "" if r.tile is None else str(r.tile), r.mode]
        lines.append(",".join(cells))
    (out / "trajectory.csv").write_text("\n".join(lines) + "\n")
    with open(out / "events.jsonl", "w") as f:
        for e in res.events:
            f.write(json.dumps(e, default=float) + "\n")
    metrics = dict(res.metrics)
    metrics["mode_of_run"] = "in_process"
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
    return FolderOutcome(res.result, metrics)
