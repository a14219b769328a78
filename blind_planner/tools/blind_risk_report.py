"""Blind-tile risk report on a representative case-study setup (docs/ARCHITECTURE.md §9.5, §9.6, §9.8).

Blind region ``[-2, 1] x [-1, 3]`` refined into 1 m tiles; Theta of every blind tile predicted
(centred form, docs/ARCHITECTURE.md §9.2) from the TRUE linearisation at the nearest observed 1 m tile centre just
outside the region, with L_df = 0.045, L_g = 0.03. The truth is used here only to create the
reference models an identification would produce, and to replay the schedules under the true
nonlinear dynamics; the algorithms under test never see it.

For every blind tile and facet it reports: admissibility, certified log-volume, solve time and
failures of both nominal-model methods; the paper's intended-facet probability; the rollout hit rate
of the intended facet for the paper schedule and the robust schedule (pooled over entries at the
centres of the non-exit facets); and whether the true dynamics leave through the intended facet.

Run: ``python -m blind_planner.tools.blind_risk_report [--samples N] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import time
from functools import partial

import numpy as np

from blind_planner.blind.exit_probability import (
    default_entry_states,
    paper_exit_probabilities,
    rollout_exit_probabilities,
)
from blind_planner.blind.nominal_model import METHODS, select_nominal_model, worst_case_exit_time
from blind_planner.blind.schedule import Leg, OpenLoopSchedule, build_schedule
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import ModelSet, predicted_model_set
from blind_planner.models.ode import rk4
from blind_planner.models.true_dynamics import ControlAffineDynamics, true_affine_linearisation

BLIND = ((-2.0, 1.0), (-1.0, 3.0))
INPUT_BOX = Box([-5.0, -5.0], [5.0, 5.0])
L_DF, L_G = 0.045, 0.03


def case_study_blind_tiles(blind=BLIND, h: float = 1.0, L_df: float = L_DF, L_g: float = L_G):
    """``[(box, theta, source_centre)]`` for every h-tile of the blind box (see module docstring)."""
    dyn = ControlAffineDynamics.case_study()
    (x0, x1), (y0, y1) = blind
    xs = np.arange(x0 - h / 2, x1 + h, h)
    ys = np.arange(y0 - h / 2, y1 + h, h)
    observed = np.array([(x, y) for x in xs for y in ys if not (x0 < x < x1 and y0 < y < y1)])
    out = []
    for cx in np.arange(x0 + h / 2, x1, h):
        for cy in np.arange(y0 + h / 2, y1, h):
            centre = np.array([cx, cy])
            src = observed[int(np.argmin(np.linalg.norm(observed - centre, axis=1)))]
            theta = predicted_model_set(true_affine_linearisation(dyn, src), centre, L_df, L_g)
            out.append((Box(centre - h / 2, centre + h / 2), theta, src))
    return out


def true_first_exit(dyn: ControlAffineDynamics, box: Box, schedule: OpenLoopSchedule, entry, time_cap: float,
                    substeps: int = 20) -> tuple[int, float]:
    """Replay ``schedule`` (last input held after its end) under the true nonlinear dynamics (RK4,
    ``substeps`` per control period). Returns ``(first facet crossed or -1, max deviation in m from
    the nominal states at the control instants while inside)``."""
    x = np.asarray(entry, dtype=float).copy()
    h = schedule.dt / substeps
    dev = 0.0
    t = schedule.t0
    k = 0
    while t < schedule.t0 + time_cap:
        u = schedule.input_at(t, hold=True)
        if k < len(schedule.nominal_states):
            dev = max(dev, float(np.linalg.norm(x - schedule.nominal_states[k])))
        rhs = partial(dyn.velocity, u=u)
        for _ in range(substeps):
            x = rk4(rhs, x, h)
            g = box.normals @ x - box.offsets
            if np.any(g > 0):
                return int(np.argmax(g)), dev
        t += schedule.dt
        k += 1
    return -1, dev


def run(n_samples: int = 6000, seed: int = 0, dt: float = 0.05, side_margin: float = 0.05,
        exit_margin: float = 0.1) -> dict:
    dyn = ControlAffineDynamics.case_study()
    rows = []
    for ti, (box, theta, src) in enumerate(case_study_blind_tiles()):
        for k in range(2 * box.n):
            row = {"tile": box.center.tolist(), "source": src.tolist(), "facet": k,
                   "eps": [theta.eps_A, theta.eps_B, theta.eps_c]}
            sols = {}
            for method in METHODS:
                sol = select_nominal_model(box, k, theta, INPUT_BOX, method=method, side_margin=side_margin,
                                           exit_margin=exit_margin, seed=seed)
                sols[method] = sol
                row[method] = {"admissible": sol.admissible, "log_volume": sol.log_volume_ratio,
                               "time_s": sol.solve_time_s, "failed": bool(sol.details.get("solver_failed")),
                               "failed_starts": int(sol.details.get("n_fail", 0)),
                               "starts": len(sol.details.get("statuses", [])),
                               "not_converged_starts": sum(not st.startswith("0:")
                                                           for st in sol.details.get("statuses", [])),
                               "T_worst": worst_case_exit_time(box, k, sol)}
            sol = sols["alternating"]
            if sol.admissible:
                row.update(_risk(dyn, box, k, sol, theta, n_samples, seed + 1000 * ti + k, dt))
            rows.append(row)
    return {"rows": rows, "summary": _summary(rows), "n_samples": n_samples, "dt": dt,
            "margins": {"side": side_margin, "exit": exit_margin}}


def _risk(dyn, box: Box, k: int, sol, theta: ModelSet, n_samples: int, seed: int, dt: float) -> dict:
    paper = paper_exit_probabilities(box, sol.vertex_inputs, theta, n_samples, seed)
    out = {"paper_p": paper.p[k], "paper_raw": paper.raw[k]}
    entries = default_entry_states(box, k)
    per = max(1, n_samples // len(entries))
    leg = Leg(box, k, sol.model, sol.vertex_inputs)
    for name, robust in (("rollout", False), ("robust", True)):
        hits, stuck, true_hits, drift, t_nom, failed_nominal = 0.0, 0.0, 0, 0.0, [], 0
        for e_i, entry in enumerate(entries):
            sch = build_schedule(entry, [leg], dt, 60.0, robust=robust, input_box=INPUT_BOX)
            failed_nominal += int(not sch.completed)
            t_nom.append(sch.exit_time - sch.t0 if sch.completed else np.nan)
            r = rollout_exit_probabilities(box, sch, theta, entry, per, seed + 17 * e_i)
            hits += r.p[k]
            stuck += r.stuck
            f_true, dev = true_first_exit(dyn, box, sch, entry, max(3 * (sch.end_time - sch.t0), 1.0))
            true_hits += int(f_true == k)
            drift = max(drift, dev)
        ne = len(entries)
        out[name] = {"hit": hits / ne, "stuck": stuck / ne, "true_hits": true_hits, "entries": ne,
                     "max_true_drift_m": drift, "nominal_time_s": float(np.nanmean(t_nom)),
                     "nominal_failed": failed_nominal}
    return out


def _summary(rows: list[dict]) -> dict:
    s: dict = {}
    for method in METHODS:
        adm = [r[method] for r in rows if r[method]["admissible"]]
        s[method] = {"admissible": len(adm), "actions": len(rows),
                     "mean_log_volume": float(np.mean([a["log_volume"] for a in adm])) if adm else None,
                     "mean_time_s": float(np.mean([r[method]["time_s"] for r in rows])),
                     "max_time_s": float(np.max([r[method]["time_s"] for r in rows])),
                     "solver_failures": int(sum(a["failed"] for a in adm)),
                     "failed_starts": int(sum(a["failed_starts"] for a in adm)),
                     "starts": int(sum(a["starts"] for a in adm)),
                     "not_converged_starts": int(sum(a["not_converged_starts"] for a in adm))}
    both = [r for r in rows if r["alternating"]["admissible"] and r["slsqp"]["admissible"]]
    d = np.array([r["alternating"]["log_volume"] - r["slsqp"]["log_volume"] for r in both])
    s["alternating_better"] = int(np.sum(d > 1e-3))
    s["slsqp_better"] = int(np.sum(d < -1e-3))
    s["tie"] = int(np.sum(np.abs(d) <= 1e-3))
    s["max_gap_alt_minus_slsqp"] = [float(d.min()), float(d.max())] if d.size else None
    risk = [r for r in rows if "rollout" in r]
    slow = [r for r in risk if r["rollout"]["nominal_time_s"] > 1.0]
    for name, sel in (("all", risk), ("slow_exits", slow)):
        if not sel:
            continue
        s[name] = {"actions": len(sel),
                   "paper_p_intended": float(np.mean([r["paper_p"] for r in sel])),
                   "paper_raw_intended": float(np.mean([r["paper_raw"] for r in sel])),
                   "rollout_hit_paper_schedule": float(np.mean([r["rollout"]["hit"] for r in sel])),
                   "rollout_hit_robust_schedule": float(np.mean([r["robust"]["hit"] for r in sel])),
                   "true_hits_paper_schedule": f"{sum(r['rollout']['true_hits'] for r in sel)}/"
                                               f"{sum(r['rollout']['entries'] for r in sel)}",
                   "true_hits_robust_schedule": f"{sum(r['robust']['true_hits'] for r in sel)}/"
                                                f"{sum(r['robust']['entries'] for r in sel)}",
                   "max_true_drift_m": float(max(r["rollout"]["max_true_drift_m"] for r in sel))}
    return s


def _print(result: dict) -> None:
    print(f"{'tile':>12} k | {'alt logV':>8} {'t[s]':>5} | {'slsqp logV':>10} {'t[s]':>5} | {'T_wc':>5} | "
          f"{'p_paper':>7} | {'hit pap':>7} {'hit rob':>7} | truth pap/rob")
    for r in result["rows"]:
        a, b = r["alternating"], r["slsqp"]
        line = (f"{str(np.round(r['tile'], 1)):>12} {r['facet']} | {a['log_volume']:8.3f} {a['time_s']:5.2f} | "
                f"{b['log_volume']:10.3f} {b['time_s']:5.2f} | {a['T_worst']:5.2f} | ")
        if "rollout" in r:
            line += (f"{r['paper_p']:7.3f} | {r['rollout']['hit']:7.3f} {r['robust']['hit']:7.3f} | "
                     f"{r['rollout']['true_hits']}/{r['rollout']['entries']} {r['robust']['true_hits']}/"
                     f"{r['robust']['entries']}")
        else:
            line += "inadmissible"
        print(line)
    print(json.dumps(result["summary"], indent=2))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=6000, help="Monte Carlo samples per action (default 6000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dt", type=float, default=0.05, help="control period in s (case study: 20 Hz)")
    ap.add_argument("--json", default=None, help="also write the full result here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    result = run(args.samples, args.seed, args.dt)
    _print(result)
    print(f"total {time.perf_counter() - t0:.1f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
