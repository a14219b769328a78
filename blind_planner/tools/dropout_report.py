"""Pose dropouts: the closed loop with random gate drops, with and without dead reckoning.

``python -m blind_planner.tools.dropout_report [--scenario config/ci_small.yaml] [--seeds 0 1 2 3]
[--limits 0 3] [--drop-probability 0.05 ...] [--jobs 2] [--json FILE]`` runs the in-process loop for
every (drop probability, gate seed, limit) and prints traversal time, gate-missing steps, controller
sight losses, bridged dropouts and RECOVER steps, then per (drop probability, limit) the success
rate and the traversal time's median and range over seeds (docs/ARCHITECTURE.md §4.10 and
docs/RELIABILITY.md quote its output).
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario


def run_one(path: str, seed: int, limit: int, drop_probability: float) -> dict:
    """One in-process run; the counts come from its events and rows."""
    scenario = Scenario.load(path, [f"gate.drop_probability={drop_probability}", f"gate.seed={seed}",
                                    f"control.max_dropout_steps={limit}"])
    res = run_closed_loop(scenario)
    names = [e.get("event") for e in res.events]
    return {"drop_probability": drop_probability, "seed": seed, "limit": limit, "result": res.result.value,
            "success": res.result.success,
            "traversal_time_s": res.metrics["traversal_time_s"], "missing_steps": res.metrics["blind_steps"],
            "sight_losses": names.count("sight_lost"), "dropouts": names.count("dropout"),
            "recover_steps": sum(r.mode == "RECOVER" for r in res.rows)}


def summary(rows: list[dict]) -> list[dict]:
    """Per (drop probability, limit): runs, success rate, traversal median / min / max (successes)."""
    out = []
    for key in sorted({(r["drop_probability"], r["limit"]) for r in rows}):
        group = [r for r in rows if (r["drop_probability"], r["limit"]) == key]
        times = [r["traversal_time_s"] for r in group if r["success"]]
        out.append({"drop_probability": key[0], "limit": key[1], "runs": len(group),
                    "succeeded": sum(r["success"] for r in group),
                    "failures": sorted({r["result"] for r in group if not r["success"]}),
                    "traversal_median_s": float(np.median(times)) if times else None,
                    "traversal_min_s": min(times) if times else None, "traversal_max_s": max(times) if times else None})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="config/ci_small.yaml")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--limits", type=int, nargs="+", default=[0, 3])
    ap.add_argument("--drop-probability", type=float, nargs="+", default=[0.05])
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (at most one per core)")
    ap.add_argument("--json", default=None, help="also write the rows and the summary to this file")
    args = ap.parse_args(argv)
    grid = [(args.scenario, seed, limit, p)
            for p in args.drop_probability for seed in args.seeds for limit in args.limits]
    if args.jobs <= 1:
        rows = [run_one(*job) for job in grid]
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            rows = list(pool.map(run_one, *zip(*grid, strict=True)))
    print(f"{'p_drop':>6} {'seed':>4} {'limit':>5} {'result':>22} {'traversal_s':>11} {'missing':>7} "
          f"{'sight_lost':>10} {'dropouts':>8} {'recover':>7}")
    for r in rows:
        t = "-" if r["traversal_time_s"] is None else f"{r['traversal_time_s']:.2f}"
        print(f"{r['drop_probability']:>6g} {r['seed']:>4} {r['limit']:>5} {r['result']:>22} {t:>11} "
              f"{r['missing_steps']:>7} {r['sight_losses']:>10} {r['dropouts']:>8} {r['recover_steps']:>7}")
    print()
    print(f"{'p_drop':>6} {'limit':>5} {'success':>9} {'traversal median [min, max] s':>30}  failures")
    table = summary(rows)
    for g in table:
        t = "-" if g["traversal_median_s"] is None else (
            f"{g['traversal_median_s']:.2f} [{g['traversal_min_s']:.2f}, {g['traversal_max_s']:.2f}]")
        print(f"{g['drop_probability']:>6g} {g['limit']:>5} {g['succeeded']:>4}/{g['runs']:<4} {t:>30}  "
              f"{', '.join(g['failures']) or '-'}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "summary": table}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
