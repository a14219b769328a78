"""Calibration of the blind-tile exit probabilities against closed-loop simulator runs (issue 5).

Runs the whole closed loop (in process: simulator, gate, identification, planner, controller) from
several starts through the case study's blind box, and for every blind tile the true state passes
through records the policy's intended facet at entry, the planner's outcome probabilities (the
rollout estimate in use, and the paper's volume ratio) and the tile the true state actually went
to. Prints the predicted probability of the intended exit next to the observed frequency.

    python -m blind_planner.tools.calibration [--starts N] [--json FILE]

Uses the true state only to score the planner's predictions (as a referee); the planner never sees it.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario

#: Starts east of the case-study blind box, one per row it spans (x2 in [-2.5, 2.5]).
DEFAULT_STARTS = [[6.0, 1.5], [6.0, 0.5], [6.0, 2.5], [6.0, -0.5], [5.5, 1.5], [6.5, 0.5]]


class BlindExitRecorder:
    """Observer for :func:`run_closed_loop`: one record per blind tile traversed (true state)."""

    def __init__(self):
        self.records: list[dict] = []
        self._current: dict | None = None

    def __call__(self, t_ns, x_true, observed, abstraction, policy) -> None:
        if abstraction is None:
            return
        tile = abstraction.locate(x_true)
        cur = self._current
        if cur is not None and tile != cur["tile"]:
            cur["actual"] = tile
            self.records.append(cur)
            self._current = cur = None
        if cur is None and tile is not None and abstraction.tiles[tile].blind and policy is not None:
            action = policy.actions.get(tile)
            match = [b for b in abstraction.tiles[tile].blind_actions if (b.facet, b.successor) == action]
            if match:
                b = match[0]
                self._current = {"tile": tile, "facet": b.facet, "intended": b.successor,
                                 "p_rollout": b.outcomes.get(b.successor, 0.0),
                                 "p_paper": (b.paper_outcomes or {}).get(b.successor, 0.0), "t": t_ns * 1e-9}


def calibrate(starts, overrides=()) -> list[dict]:
    rows = []
    for start in starts:
        s = Scenario.load("config/case_study.yaml", [f"start={list(start)}", *overrides])
        rec = BlindExitRecorder()
        res = run_closed_loop(s, observer=rec)
        for r in rec.records:
            rows.append({**r, "start": list(start), "hit": r["actual"] == r["intended"], "run": res.result.value})
    return rows


def table(rows: list[dict]) -> str:
    if not rows:
        return "no blind tile was traversed"
    hits = np.array([r["hit"] for r in rows], dtype=float)
    pr = np.array([r["p_rollout"] for r in rows])
    pp = np.array([r["p_paper"] for r in rows])
    n = len(rows)
    half = 1.96 * np.sqrt(max(hits.mean() * (1 - hits.mean()), 1e-12) / n)
    lines = [f"{n} blind-tile traversals in closed loop",
             f"  observed intended-exit frequency     {hits.mean():.3f} (+/- {half:.3f}, 95 % normal approx.)",
             f"  mean predicted p, rollout estimator  {pr.mean():.3f}",
             f"  mean predicted p, paper estimator    {pp.mean():.3f}",
             "  tile  facet  intended  actual  p_rollout  p_paper  start"]
    for r in rows:
        lines.append(f"  {r['tile']:>4}  {r['facet']:>5}  {r['intended']:>8}  {str(r['actual']):>6}  "
                     f"{r['p_rollout']:>9.3f}  {r['p_paper']:>7.3f}  {r['start']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=len(DEFAULT_STARTS), help="how many of the default starts")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="scenario override")
    ap.add_argument("--json", help="also write the records as JSON")
    args = ap.parse_args(argv)
    rows = calibrate(DEFAULT_STARTS[: args.starts], args.overrides)
    print(table(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
