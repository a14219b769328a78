"""Measurement noise: the closed loop with Gaussian pose noise, per noise level and seed.

``python -m blind_planner.tools.noise_report [--scenario config/ci_small.yaml] [--noise 0.01 0.05]
[--seeds 10] [--jobs 2] [--set KEY=VALUE ...] [--json FILE]`` runs the in-process loop
(:func:`blind_planner.run.in_process.run_closed_loop`, identical to a ROS run) for every
(``gate.noise_std``, seed) with ``gate.seed`` and ``sim.seed`` set to the seed, and prints one row per
run (result, traversal time, identified tiles, the noise estimated by the identification, its largest
velocity-error bounds, time spent identifying), then per noise level the success rate, the failure
reasons and the traversal time's mean, standard deviation, median and range over the successful
runs. docs/ARCHITECTURE.md §4.3 quotes its output (issue 13 item 3: noise-aware identification).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario


def run_one(path: str, noise: float, seed: int, overrides: tuple[str, ...] = ()) -> dict:
    """One in-process run at ``gate.noise_std = noise`` with gate and simulator seeded by ``seed``."""
    scenario = Scenario.load(path, [f"gate.noise_std={noise}", f"gate.seed={seed}", f"sim.seed={seed}",
                                    *overrides])
    res = run_closed_loop(scenario)
    ident = [e for e in res.events if e.get("event") == "tile_identified"]
    noisy = [e for e in ident if "noise_std" in e]
    return {"noise": noise, "seed": seed, "result": res.result.value, "success": bool(res.result.success),
            "failure_reason": res.failure_reason, "traversal_time_s": res.metrics.get("traversal_time_s"),
            "identified": len(ident),
            "noise_estimate": float(np.median([e["noise_std"] for e in noisy])) if noisy else None,
            "eps_B_max": max((e["eps_B"] for e in noisy), default=None),
            "eps_c_max": max((e["eps_c"] for e in noisy), default=None),
            "identify_s": sum(r.mode == "IDENTIFY" for r in res.rows) * scenario.dt,
            "unintended": sum(e.get("event") == "unintended_transition" for e in res.events)}


def summary(rows: list[dict]) -> list[dict]:
    """Per noise level: runs, successes, failure reasons, traversal time statistics (successful runs)."""
    out = []
    for noise in sorted({r["noise"] for r in rows}):
        group = [r for r in rows if r["noise"] == noise]
        times = np.array([r["traversal_time_s"] for r in group if r["success"]], dtype=float)
        reasons = Counter(f"{r['result']}: {r['failure_reason']}" for r in group if not r["success"])
        stats = {}
        if times.size:
            stats = {"traversal_mean_s": float(times.mean()), "traversal_std_s": float(times.std(ddof=0)),
                     "traversal_median_s": float(np.median(times)), "traversal_min_s": float(times.min()),
                     "traversal_max_s": float(times.max())}
        out.append({"noise": noise, "runs": len(group), "succeeded": sum(r["success"] for r in group),
                    "success_rate": sum(r["success"] for r in group) / len(group), "failures": dict(reasons),
                    **stats})
    return out


def _fmt(v, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="config/ci_small.yaml")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.01, 0.05], help="gate.noise_std values (m)")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0 .. N-1 per noise level")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="extra scenario override (repeatable)")
    ap.add_argument("--json", default=None, help="also write rows and summary to this file")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.jobs < 1:
        ap.error("--seeds and --jobs must be at least 1")
    cases = [(args.scenario, noise, seed, tuple(args.overrides)) for noise in args.noise for seed in range(args.seeds)]
    print(f"{'noise_m':>7} {'seed':>4} {'result':>22} {'traversal_s':>11} {'tiles':>5} {'sigma_m':>8} "
          f"{'eps_B':>6} {'eps_c':>6} {'identify_s':>10} {'unintended':>10}", flush=True)
    rows = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for r in pool.map(run_one, *zip(*cases)):
            rows.append(r)
            print(f"{r['noise']:>7g} {r['seed']:>4} {r['result']:>22} {_fmt(r['traversal_time_s']):>11} "
                  f"{r['identified']:>5} {_fmt(r['noise_estimate'], '.4f'):>8} {_fmt(r['eps_B_max'], '.3f'):>6} "
                  f"{_fmt(r['eps_c_max'], '.3f'):>6} {r['identify_s']:>10.2f} {r['unintended']:>10}", flush=True)
    print()
    print(f"{'noise_m':>7} {'success':>9} {'traversal mean +- std':>22} {'median':>7} {'range':>13}  failures")
    summ = summary(rows)
    for s in summ:
        spread = (f"{s['traversal_mean_s']:.2f} +- {s['traversal_std_s']:.2f}" if "traversal_mean_s" in s else "-")
        rng = f"{s['traversal_min_s']:.2f}-{s['traversal_max_s']:.2f}" if "traversal_min_s" in s else "-"
        print(f"{s['noise']:>7g} {s['succeeded']:>4}/{s['runs']:<4} {spread:>22} "
              f"{_fmt(s.get('traversal_median_s')):>7} {rng:>13}  {s['failures'] or ''}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"scenario": args.scenario, "rows": rows, "summary": summ}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
