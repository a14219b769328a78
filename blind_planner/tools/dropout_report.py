"""Pose dropouts: the closed loop with random gate drops, with and without dead reckoning.

``python -m blind_planner.tools.dropout_report [--scenario config/ci_small.yaml] [--seeds 0 1 2 3]
[--limits 0 3] [--drop-probability 0.05]`` runs the in-process loop for every (gate seed, limit) and
prints traversal time, gate-missing steps, controller sight losses, bridged dropouts and RECOVER
steps (docs/ARCHITECTURE.md §4.10 quotes its output).
"""

from __future__ import annotations

import argparse

from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario


def run_one(path: str, seed: int, limit: int, drop_probability: float) -> dict:
    """One in-process run; the counts come from its events and rows."""
    scenario = Scenario.load(path, [f"gate.drop_probability={drop_probability}", f"gate.seed={seed}",
                                    f"control.max_dropout_steps={limit}"])
    res = run_closed_loop(scenario)
    names = [e.get("event") for e in res.events]
    return {"seed": seed, "limit": limit, "result": res.result.value,
            "traversal_time_s": res.metrics["traversal_time_s"], "missing_steps": res.metrics["blind_steps"],
            "sight_losses": names.count("sight_lost"), "dropouts": names.count("dropout"),
            "recover_steps": sum(r.mode == "RECOVER" for r in res.rows)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="config/ci_small.yaml")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--limits", type=int, nargs="+", default=[0, 3])
    ap.add_argument("--drop-probability", type=float, default=0.05)
    args = ap.parse_args(argv)
    print(f"{'seed':>4} {'limit':>5} {'result':>10} {'traversal_s':>11} {'missing':>7} {'sight_lost':>10} "
          f"{'dropouts':>8} {'recover':>7}")
    for seed in args.seeds:
        for limit in args.limits:
            r = run_one(args.scenario, seed, limit, args.drop_probability)
            t = "-" if r["traversal_time_s"] is None else f"{r['traversal_time_s']:.2f}"
            print(f"{seed:>4} {limit:>5} {r['result']:>10} {t:>11} {r['missing_steps']:>7} {r['sight_losses']:>10} "
                  f"{r['dropouts']:>8} {r['recover_steps']:>7}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
