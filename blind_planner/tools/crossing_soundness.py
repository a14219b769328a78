"""Do the tiles crossed on a prediction hold under the true dynamics? (docs/ARCHITECTURE.md §4.9)

With ``control.unidentified_tiles: cross_certified`` an unidentified observed tile is crossed with the
vertex controls its Lipschitz prediction certifies. This tool flies a scenario's closed loop in process,
collects every distinct predicted certificate that carries such controls in every abstraction version
the run built (so with the models the run itself identified, never oracle ones), and checks each one's
reach conditions under the simulator's TRUE dynamics on a grid of the tile and its facets
(:func:`blind_planner.tools.reachability_map.true_closed_loop_check_batch`). Evaluation only.

Run: ``python -m blind_planner.tools.crossing_soundness [--scenario FILE ...] [--lambdas L ...]
[--set KEY=VALUE ...] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable

import numpy as np

from blind_planner.abstraction.document import CERTIFIED, Abstraction, ObservedAction
from blind_planner.geometry.boxes import Box
from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario
from blind_planner.tools.reachability_map import ClosedLoopCheck, true_closed_loop_check_batch

DEFAULT_SCENARIOS = ("config/case_study.yaml", "config/uphill.yaml", "config/lambda_flip.yaml")
#: Points per axis of the tile grid and of each facet grid of the true check.
TILE_GRID, FACET_GRID = 11, 21


def predicted_crossings(abstractions: Iterable[Abstraction]) -> list[tuple[Box, ObservedAction]]:
    """Every distinct (tile box, certified action with vertex controls) of an unidentified observed tile
    over ``abstractions``, first occurrence kept."""
    found: dict[tuple, tuple[Box, ObservedAction]] = {}
    for a in abstractions:
        for info in a.tiles.values():
            if info.blind or info.model is not None:
                continue
            for act in info.observed_actions:
                if act.label == CERTIFIED and act.vertex_controls is not None:
                    key = (tuple(info.box.lo), tuple(info.box.hi), act.facet,
                           np.asarray(act.vertex_controls).tobytes())
                    found.setdefault(key, (info.box, act))
    return list(found.values())


def check_crossings(crossings: list[tuple[Box, ObservedAction]], scenario: Scenario) -> ClosedLoopCheck:
    """The true-dynamics reach check of each predicted crossing (``ok`` per crossing)."""
    boxes, acts = zip(*crossings)
    return true_closed_loop_check_batch(np.array([b.lo for b in boxes]), np.array([b.hi for b in boxes]),
                                        np.array([a.vertex_controls for a in acts]),
                                        np.array([a.facet for a in acts]), scenario.dynamics(),
                                        grid=TILE_GRID, facet_grid=FACET_GRID)


def run_and_check(scenario: Scenario) -> dict:
    """Fly ``scenario`` in process and check every predicted crossing its abstractions carried."""
    seen: dict[int, Abstraction] = {}

    def observer(t_ns, x, observed, abstraction, policy):
        if abstraction is not None:
            seen[abstraction.version] = abstraction

    result = run_closed_loop(scenario, observer=observer)
    crossings = predicted_crossings(seen.values())
    check = check_crossings(crossings, scenario) if crossings else None
    failed = [] if check is None else [
        {"lo": box.lo.tolist(), "hi": box.hi.tolist(), "facet": int(act.facet),
         "max_side_velocity": float(check.max_side_velocity[i]), "min_exit_velocity": float(check.min_exit_velocity[i])}
        for i, (box, act) in enumerate(crossings) if not check.ok[i]]
    return {"result": result.metrics["result"], "traversal_time_s": result.metrics["traversal_time_s"],
            "tiles_crossed_on_prediction": result.metrics["tiles_crossed_on_prediction"],
            "certificates": len(crossings), "hold": len(crossings) - len(failed), "failed": failed}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", nargs="+", default=list(DEFAULT_SCENARIOS))
    ap.add_argument("--lambdas", type=float, nargs="+", default=[1.0, 300.0])
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    args = ap.parse_args(argv)
    rows = []
    for path in args.scenario:
        for lam in args.lambdas:
            row = {"scenario": path, "lambda": lam,
                   **run_and_check(Scenario.load(path, [f"risk.lambda={lam}", *args.overrides]))}
            rows.append(row)
            print(f"{path} lambda {lam:g}: {row['result']} {row['traversal_time_s']:.2f} s, "
                  f"{row['tiles_crossed_on_prediction']} tiles crossed on a prediction; predicted certificates "
                  f"with controls {row['certificates']}, hold under the true dynamics {row['hold']}", flush=True)
            for f in row["failed"]:
                print(f"  FAILS: tile {f['lo']}-{f['hi']} facet {f['facet']}: side velocity up to "
                      f"{f['max_side_velocity']:.3f} m/s, exit velocity down to {f['min_exit_velocity']:.3f} m/s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0 if all(not r["failed"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
