"""Blind-action times of a scenario under the three ``risk.blind_time`` rules, against the truth
(docs/ARCHITECTURE.md §4.7, §9.8).

Every observed tile is given the TRUE linearisation at its centre (an oracle identification: this
tool's only use of the truth besides the replays), the abstraction is built once, and for every
blind action it reports the paper-like bound ``margin`` (width / worst-case exit speed over
Theta_reach), the rollout mean (``mean``, the default) and upper ``risk.time_quantile``
(``quantile``), and the true first-exit time of the schedule the controller plays (robust inputs of
the one-tile route, the same entries as the rollouts: the centres of the other facets), replayed
under the simulator's dynamics with RK4.

Run: ``python -m blind_planner.tools.blind_times [--scenario FILE] [--set KEY=VALUE ...] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
from functools import partial
from pathlib import Path

import numpy as np

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.blind.exit_probability import default_entry_states
from blind_planner.blind.schedule import MAX_SCHEDULE_TIME_S, Leg, build_schedule
from blind_planner.models.ode import rk4
from blind_planner.scenario.config import Scenario
from blind_planner.tools.oracle import identify_with_true_models

CASE_STUDY = Path(__file__).resolve().parents[2] / "config" / "case_study.yaml"
FACETS = ("-x1", "+x1", "-x2", "+x2")
#: RK4 steps per control period of the true replay, and its time cap (s).
SUBSTEPS, TIME_CAP_S = 20, 30.0


def true_exit_time(scenario: Scenario, box, schedule, entry) -> tuple[int, float]:
    """``(facet, time)`` of the first facet of ``box`` the true dynamics cross under ``schedule`` (its
    last input held after its end) from ``entry``; ``(-1, nan)`` within TIME_CAP_S."""
    dyn = scenario.dynamics()
    x, h, t = np.asarray(entry, dtype=float).copy(), schedule.dt / SUBSTEPS, schedule.t0
    while t < schedule.t0 + TIME_CAP_S:
        rhs = partial(dyn.velocity, u=schedule.input_at(t, hold=True))
        for i in range(SUBSTEPS):
            x_new = rk4(rhs, x, h)
            g_new = box.normals @ x_new - box.offsets
            if np.any(g_new > 0):   # linear interpolation to the facet reached first
                g_old = box.normals @ x - box.offsets
                frac = np.where(g_new > 0, g_old / (g_old - g_new), np.inf)
                f = int(np.argmin(frac))
                return f, t - schedule.t0 + (i + float(frac[f])) * h
            x = x_new
        t += schedule.dt
    return -1, float("nan")


def run(scenario: Scenario) -> list[dict]:
    """One row per blind action of the oracle abstraction (see the module docstring)."""
    b = AbstractionBuilder(scenario)
    identify_with_true_models(b, scenario.dynamics())
    a = b.build(0)
    robust = scenario["risk.schedule"] == "robust"
    rows = []
    for tid, info in sorted(a.tiles.items()):
        for act in info.blind_actions:
            true = []
            for entry in default_entry_states(info.box, act.facet):
                leg = Leg(info.box, act.facet, act.nominal, act.vertex_inputs)
                played = build_schedule(entry, [leg], scenario.dt, MAX_SCHEDULE_TIME_S, robust=robust,
                                        input_box=scenario.input_box)
                true.append(true_exit_time(scenario, info.box, played, entry))
            rows.append({"tile": tid, "center": info.box.center.tolist(), "facet": act.facet,
                         "margin_s": act.worst_case_time, "mean_s": act.expected_time,
                         "quantile_s": act.quantile_time, "p_intended": act.outcomes.get(act.successor, 0.0),
                         "true_s": [t for _, t in true], "true_intended": sum(f == act.facet for f, _ in true),
                         "entries": len(true)})
    return rows


def summary(rows: list[dict], q: float) -> list[str]:
    """A markdown table: per exit direction, medians of the three rules and of the true mean time."""
    lines = [f"| exit | actions | margin T (median) | mean T (median) | q{q:g} T (median) | true mean time "
             "(median) | true exits intended | true time <= q |",
             "|---|---|---|---|---|---|---|---|"]
    for k, name in enumerate(FACETS):
        sel = [r for r in rows if r["facet"] == k]
        if not sel:
            continue
        true_mean = [float(np.nanmean(r["true_s"])) for r in sel]
        within = sum(np.sum(np.asarray(r["true_s"]) <= r["quantile_s"] + 1e-9) for r in sel)
        med = {key: float(np.median([r[key] for r in sel])) for key in ("margin_s", "mean_s", "quantile_s")}
        n_true = sum(r["entries"] for r in sel)
        lines.append(f"| {name} | {len(sel)} | {med['margin_s']:.3f} s | {med['mean_s']:.3f} s | "
                     f"{med['quantile_s']:.3f} s | {np.nanmedian(true_mean):.3f} s | "
                     f"{sum(r['true_intended'] for r in sel)}/{n_true} | {within}/{n_true} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=CASE_STUDY)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    scenario = Scenario.load(args.scenario, args.set)
    rows = run(scenario)
    print("\n".join(summary(rows, float(scenario["risk.time_quantile"]))))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
