"""Real time: the closed loop under ROS with the simulator on the wall clock, per factor, lambda and repeat.

``python -m blind_planner.tools.realtime_report [--scenario config/case_study.yaml] [--factors 1 2 5]
[--lambdas 1 300] [--repeats 1] [--out DIR] [--set KEY=VALUE ...] [--json FILE]`` runs one ROS run
(``blind-planner run``, five node processes, recorded) per (``sim.real_time_factor``, lambda,
repeat), one after the other (real time needs the machine to itself), and prints per run the result,
traversal time, blind tiles entered, deadline misses over steps and the controller's per-period
latency (p50 / p99 / max), then per (factor, lambda) the successes and the route it took next to the
lockstep run's (in process, the reference: docs/ARCHITECTURE.md §3 "Real time"). The load average is
printed with each row: a real-time run competes with everything else on the machine.
docs/PERFORMANCE.md "Real time" quotes its output.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario


def run_one(scenario: str, factor: float, lam: float, out: Path, overrides: tuple[str, ...] = ()) -> dict:
    """One real-time ROS run; the row of the report (``error`` set when the run produced no metrics)."""
    cmd = [sys.executable, "-m", "blind_planner.cli", "run", "--scenario", scenario, "--out", str(out),
           "--no-progress", "--launcher", "module", "--wall-limit", "900",
           "--set", "sim.lockstep=false", "--set", f"sim.real_time_factor={factor:g}",
           "--set", f"risk.lambda={lam:g}", *[a for o in overrides for a in ("--set", o)]]
    load = os.getloadavg()[0]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    summary = next((line for line in proc.stdout.splitlines() if line.startswith("result:")), None)
    row = {"factor": factor, "lambda": lam, "load_before": round(load, 2), "run": str(out), "summary": summary,
           "exit_code": proc.returncode}
    try:
        m = json.loads((out / "metrics.json").read_text())
    except (OSError, ValueError) as exc:
        return {**row, "error": f"no metrics.json: {exc}"}
    lat = m.get("controller_latency") or {}
    return {**row, "result": m["result"], "traversal_time_s": m.get("traversal_time_s"),
            "blind_tiles_entered": m.get("blind_tiles_entered"), "deadline_misses": m.get("deadline_misses"),
            "steps": m.get("steps"), "p50_ms": lat.get("p50_ms"), "p99_ms": lat.get("p99_ms"),
            "max_ms": lat.get("max_ms"), "through_blind": bool(m.get("blind_tiles_entered"))}


def lockstep_reference(scenario: str, lam: float, overrides: tuple[str, ...] = ()) -> dict:
    """The in-process (lockstep) run of the same scenario and lambda."""
    res = run_closed_loop(Scenario.load(scenario, [f"risk.lambda={lam:g}", *overrides]))
    return {"result": res.result.value, "traversal_time_s": res.metrics.get("traversal_time_s"),
            "through_blind": bool(res.metrics.get("blind_tiles_entered"))}


def _f(v, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="config/case_study.yaml")
    ap.add_argument("--factors", type=float, nargs="+", default=[1.0, 2.0, 5.0])
    ap.add_argument("--lambdas", type=float, nargs="+", default=[1.0, 300.0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--out", default=None, help="folder for the run folders (default: a temporary one)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    args = ap.parse_args(argv)
    if args.repeats < 1 or any(f <= 0 for f in args.factors):
        ap.error("--repeats must be >= 1 and every factor > 0")
    base = Path(args.out or tempfile.mkdtemp(prefix="realtime_report_"))
    overrides = tuple(args.overrides)
    refs = {lam: lockstep_reference(args.scenario, lam, overrides) for lam in args.lambdas}
    print(f"{'factor':>6} {'lambda':>6} {'rep':>3} {'result':>22} {'traversal_s':>11} {'blind':>5} {'misses':>12} "
          f"{'p50_ms':>7} {'p99_ms':>7} {'max_ms':>7} {'load':>5}", flush=True)
    rows = []
    for factor in args.factors:
        for lam in args.lambdas:
            for rep in range(args.repeats):
                r = run_one(args.scenario, factor, lam, base / f"rtf_{factor:g}_lam_{lam:g}_{rep}", overrides)
                r["repeat"] = rep
                rows.append(r)
                if "error" in r:
                    print(f"{factor:>6g} {lam:>6g} {rep:>3} {r['error']}", flush=True)
                    continue
                misses = f"{r['deadline_misses']}/{r['steps']}"
                print(f"{factor:>6g} {lam:>6g} {rep:>3} {r['result']:>22} {_f(r['traversal_time_s']):>11} "
                      f"{r['blind_tiles_entered']!s:>5} {misses:>12} {_f(r['p50_ms'], '.1f'):>7} "
                      f"{_f(r['p99_ms'], '.1f'):>7} {_f(r['max_ms'], '.1f'):>7} {r['load_before']:>5}", flush=True)
    print()
    print(f"{'factor':>6} {'lambda':>6} {'success':>8} {'same route as lockstep':>23}  lockstep reference")
    for factor in args.factors:
        for lam in args.lambdas:
            group = [r for r in rows if r["factor"] == factor and r["lambda"] == lam and "error" not in r]
            ok = [r for r in group if r["result"] == "succeeded"]
            same = sum(r["through_blind"] == refs[lam]["through_blind"] for r in ok)
            ref = refs[lam]
            print(f"{factor:>6g} {lam:>6g} {len(ok):>3}/{len(group):<4} {same:>12}/{len(ok):<10}  "
                  f"{ref['result']}, {_f(ref['traversal_time_s'])} s, "
                  f"{'through' if ref['through_blind'] else 'around'} the blind region")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "lockstep": {str(k): v for k, v in refs.items()}},
                                              indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
