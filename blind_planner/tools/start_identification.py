"""How much ground the first identification loses: many seeded starts, the identification alone, true dynamics.

``python -m blind_planner.tools.start_identification [--scenario config/case_study.yaml] [--starts 200]
[--seed 0] [--clearance 0.75] [--set KEY=VALUE ...] [--json FILE]`` draws starts uniformly over the
workspace shrunk by ``clearance`` (so the tiles along the walls are included), and from each runs the
identification core (:class:`~blind_planner.cores.identification.IdentificationCore`) on the true dynamics,
applying its excitation as the controller does in ``IDENTIFY`` (clipped to the input box; RK4 with the
simulator's substeps), until the first ``tile_identified`` event, the robot leaves the workspace, or
``--max-steps``. The scenario's blind regions are dropped (they only change the partition and would
cost a blind-tile solve per build; the first identification is in an observed tile either way).

Per start it records the first identification's ``stayed_in_tile`` and ``moved_m`` (from the event), the
bootstrap's displacement and whether it returned to the start tile (``identification.bootstrap: handover``
or ``return``, event ``identification_bootstrap``), the ground lost (start to the pose at identification)
and whether a *station-keeping input* exists at the start: ``f(x0) + g(x0) u = 0`` for some ``u`` in the
input box (the true f, g: this is an evaluation tool).
The headline is the fraction of first identifications that stayed in their tile among the starts with a
station-keeping input (issue 11 item 1; docs/ARCHITECTURE.md §4.3), also split by distance to the nearest
wall. ``--set identification.bootstrap=start_tile`` gives the figure of the earlier behaviour.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear

from blind_planner.cores.identification import IdentificationCore
from blind_planner.cores.sim import kinematic_substeps
from blind_planner.errors import ConfigError
from blind_planner.models.ode import rk4
from blind_planner.scenario.config import Scenario

#: Distance to the nearest wall (m) below which a start counts as "near the walls" in the split.
NEAR_WALL_M = 1.5
#: Residual (m/s) below which the bounded least squares ``min ||g u + f||`` counts as a station-keeping input.
STATION_KEEPING_TOL = 1e-9


def station_keeping_input(f: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """An input in ``[lo, hi]`` with ``f + g u = 0``, or None (bounded least squares on ``g u = -f``)."""
    res = lsq_linear(g, -f, bounds=(lo, hi), method="bvls")
    return res.x if float(np.linalg.norm(g @ res.x + f)) <= STATION_KEEPING_TOL * max(1.0, float(np.linalg.norm(f))) \
        else None


def draw_starts(scenario: Scenario, count: int, seed: int, clearance: float) -> np.ndarray:
    """``(count, n)`` starts uniform over the workspace shrunk by ``clearance`` (seeded)."""
    ws = scenario.workspace
    lo, hi = ws.lo + clearance, ws.hi - clearance
    if np.any(hi <= lo):
        raise ConfigError("--clearance", f"{clearance} m leaves no workspace ({ws.bounds()})")
    return np.random.default_rng(seed).uniform(lo, hi, size=(count, ws.n))


def first_identification(scenario: Scenario, max_steps: int = 200) -> dict:
    """Run the identification core alone from ``scenario.start`` until its first ``tile_identified``."""
    dyn = scenario.dynamics()
    ib = scenario.input_box
    ident = IdentificationCore(scenario)
    dt = scenario.dt
    substeps = kinematic_substeps(dt)
    x = scenario.start.astype(float).copy()
    x0 = x.copy()
    u_prev = None
    bootstrap = None
    row = {"start": x0.tolist(), "identified": False, "left_workspace": False}
    sk = station_keeping_input(dyn.f(x0), dyn.g(x0), ib.lo, ib.hi)
    row["station_keeping"] = sk is not None
    row["wall_distance_m"] = float(np.min(np.minimum(x0 - scenario.workspace.lo, scenario.workspace.hi - x0)))
    row["start_tile_box"] = ident.builder.partition.box(ident.builder.partition.locate(x0)).bounds()
    for k in range(max_steps):
        out = ident.step(k * scenario.period_ns, x.copy(), u_prev)
        for e in out.events:
            if e.get("event") == "identification_bootstrap" and bootstrap is None:
                bootstrap = e
            if e.get("event") == "tile_identified":
                row.update(identified=True, steps=k, tile=e["tile"], stayed_in_tile=bool(e["stayed_in_tile"]),
                           moved_m=float(e["moved_m"]), ground_lost_m=float(np.linalg.norm(x - x0)),
                           tile_box=ident.builder.partition.box(e["tile"]).bounds(),
                           bootstrap_moved_m=None if bootstrap is None else float(bootstrap["moved_m"]),
                           bootstrap_returned=None if bootstrap is None else bool(bootstrap["returned"]))
                return row
        u = np.zeros(scenario.m) if out.excitation_u is None else np.asarray(out.excitation_u, dtype=float)
        u = np.clip(u, ib.lo, ib.hi)
        x = rk4(lambda s, u=u: dyn.velocity(s, u), x, dt, substeps)
        u_prev = u
        if not scenario.workspace.contains(x):
            row["left_workspace"] = True
            break
    row["stayed_in_tile"] = False
    row["ground_lost_m"] = float(np.linalg.norm(x - x0))
    return row


def summary(rows: list[dict]) -> dict:
    """Fractions that stayed in their tile: among station-keeping starts (the headline), all, and by wall band."""
    def frac(sel):
        sel = list(sel)
        return {"count": len(sel), "stayed": sum(r["stayed_in_tile"] for r in sel),
                "fraction": (sum(r["stayed_in_tile"] for r in sel) / len(sel)) if sel else None}

    sk = [r for r in rows if r["station_keeping"]]
    ident = [r for r in sk if r["identified"]]
    moved = np.array([r["moved_m"] for r in ident]) if ident else np.zeros(0)
    lost = np.array([r["ground_lost_m"] for r in ident]) if ident else np.zeros(0)
    boot = np.array([r["bootstrap_moved_m"] for r in ident if r.get("bootstrap_moved_m") is not None])
    return {
        "starts": len(rows), "station_keeping": frac(sk), "all": frac(rows),
        "near_walls": frac(r for r in sk if r["wall_distance_m"] < NEAR_WALL_M),
        "away_from_walls": frac(r for r in sk if r["wall_distance_m"] >= NEAR_WALL_M),
        "outcomes": dict(Counter("identified" if r["identified"] else
                                 ("left_workspace" if r["left_workspace"] else "not_identified") for r in sk)),
        "moved_m_median": float(np.median(moved)) if moved.size else None,
        "moved_m_max": float(np.max(moved)) if moved.size else None,
        "ground_lost_m_median": float(np.median(lost)) if lost.size else None,
        "bootstrap_moved_m_median": float(np.median(boot)) if boot.size else None,
        "bootstrap_handovers": int(boot.size),
        "bootstrap_returned": sum(bool(r.get("bootstrap_returned")) for r in ident),
        "steps_median": float(np.median([r["steps"] for r in ident])) if ident else None,
    }


def run(scenario_path: str, starts: int, seed: int, clearance: float, overrides: list[str],
        max_steps: int = 200) -> tuple[list[dict], dict]:
    """Every start's row and the summary."""
    base = Scenario.load(scenario_path, [*overrides, "blind_regions=[]"])
    rows = []
    for x0 in draw_starts(base, starts, seed, clearance):
        s = Scenario.load(scenario_path, [*overrides, "blind_regions=[]", f"start={x0.tolist()}"])
        rows.append(first_identification(s, max_steps))
    return rows, summary(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m blind_planner.tools.start_identification",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="config/case_study.yaml", metavar="FILE")
    parser.add_argument("--starts", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--clearance", type=float, default=0.75, help="m kept from the walls (default 0.75)")
    parser.add_argument("--max-steps", type=int, default=200, help="steps per start before giving up")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE")
    parser.add_argument("--json", type=Path, default=None, help="write every row and the summary here")
    args = parser.parse_args(argv)
    try:
        rows, summ = run(args.scenario, args.starts, args.seed, args.clearance, args.overrides, args.max_steps)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sk, nw, aw = summ["station_keeping"], summ["near_walls"], summ["away_from_walls"]

    def pct(d):
        return "-" if d["fraction"] is None else f"{100 * d['fraction']:.1f} % ({d['stayed']}/{d['count']})"

    print(f"{summ['starts']} starts, {sk['count']} with a station-keeping input; first identification stayed in "
          f"its tile: {pct(sk)}")
    print(f"  near the walls (< {NEAR_WALL_M} m): {pct(nw)}; away from them: {pct(aw)}; all starts: {pct(summ['all'])}")
    print(f"  outcomes {summ['outcomes']}; moved median {summ['moved_m_median']} m, max {summ['moved_m_max']} m; "
          f"ground lost median {summ['ground_lost_m_median']} m; bootstrap moved median "
          f"{summ['bootstrap_moved_m_median']} m ({summ['bootstrap_handovers']} handovers, "
          f"{summ['bootstrap_returned']} after returning); steps median {summ['steps_median']}")
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": rows, "summary": summ}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
