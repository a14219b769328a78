"""Search for a case-study start / target / blind region where lambda flips the route.

Goal (the paper's result, docs/ARCHITECTURE.md §7.1): with everything else fixed, ``risk.lambda = 1``
crosses the blind region and ``risk.lambda = 300`` goes around it and takes longer.

Two stages:

1. Planning-only screen (cheap). For each candidate an :class:`AbstractionBuilder` is made, the
   observed tiles a robot would plausibly have identified when deciding are given the TRUE affine
   linearisation at their centres (this tool's only use of the truth: it stands in for the
   identification), the abstraction is built once (blind-tile results do not depend on lambda) and
   the planner is solved for every lambda from a decision point. It reports whether the planned
   route enters blind tiles, the values, the cost of the best route that avoids the blind region,
   and the blind actions on the crossing route with their outcome probabilities.
   Identification emulations (``--ident``): ``radius`` (observed tiles within ``--radius`` m of the
   start) and ``approach`` (observed tiles within ``--radius`` m of the straight segment from the
   start to the decision point, i.e. the tiles a robot has seen on its way there).
   The screen uses the scenario's ``risk.entry_outcomes`` (default ``conditioned``: the SSP runs over
   the blind tiles' entry states, docs/ARCHITECTURE.md §4.7, §4.8; ``--set risk.entry_outcomes=pooled``
   for the pooled outcomes). Per lambda it reports the **decision values** at the decision point
   (:func:`decision_values`): ``cross``, the best value of a policy that enters the blind region (the
   deterministic observed path to a tile bordering it, the step into a blind tile's entry state and
   the optimal value from there), and ``around``, the best value that never enters it (the SSP without
   blind actions; it does not depend on lambda or the risk seed). With ``--seeds`` the abstraction is
   built once per ``risk.seed`` and the Monte-Carlo spread of ``cross`` (mean, sample standard
   deviation) gives the margin of each lambda's decision in sigmas (:func:`seed_spread`).
2. Confirmation (``--confirm``): full :func:`~blind_planner.run.in_process.run_closed_loop` runs for
   every lambda, at most ``--jobs`` (<= 2) processes at a time (``--jobs 1``: in this process), with
   their metrics and wall time; ``--set KEY=VALUE`` applies to the screen and to these runs.

Run: ``python -m blind_planner.tools.scenario_search [--quick] [--family west|east] [--seeds 0 1 ...]
[--set KEY=VALUE ...] [--confirm N] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import FAILURE
from blind_planner.cores.planner import PlannerCore
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.planning import transition_system as ts
from blind_planner.scenario.config import Scenario
from blind_planner.tools.oracle import identify_with_true_models

BASE = Path(__file__).resolve().parents[2] / "config" / "case_study.yaml"
LAMBDAS = (1.0, 300.0)
FACETS = ("-x1", "+x1", "-x2", "+x2")


@dataclass
class Candidate:
    """A start, target and blind region (boxes as ``[[lo, hi], [lo, hi]]``)."""

    name: str
    start: list[float]
    target: list[float]
    blind: list[list[list[float]]]
    decision: list[float] | None = None   # where the robot decides; default: the start
    extra: list[str] = field(default_factory=list)

    def overrides(self, lam: float | None = None, n_samples: int | None = None) -> list[str]:
        out = [f"start={json.dumps(self.start)}", f"target={json.dumps(self.target)}",
               f"blind_regions={json.dumps(self.blind)}", *self.extra]
        if lam is not None:
            out.append(f"risk.lambda={lam:g}")
        if n_samples is not None:
            out.append(f"risk.n_samples={n_samples}")
        return out

    def scenario(self, lam: float | None = None, n_samples: int | None = None, base: Path = BASE) -> Scenario:
        return Scenario.load(base, self.overrides(lam, n_samples))


# ---------------------------------------------------------------------------------------- screen
def _identify(builder: AbstractionBuilder, scenario: Scenario, cand: Candidate, mode: str, radius: float) -> list:
    """Give emulated identified models to the observed tiles selected by ``mode``; return their ids."""
    p = builder.partition
    dyn = scenario.dynamics()
    start = np.asarray(cand.start, dtype=float)
    point = start if cand.decision is None else np.asarray(cand.decision, dtype=float)
    if mode == "approach":
        # Refine as the robot would have on its way (toward the target from each visited point).
        for s in np.linspace(0.0, 1.0, 9):
            builder.refine_toward_target(start + s * (point - start))
    chosen = []
    for t in p.tile_ids():
        if p.is_blind(t):
            continue
        c = p.box(t).center
        if mode == "radius":
            d = float(np.linalg.norm(c - start))
        elif mode == "approach":
            seg = point - start
            s = 0.0 if not np.any(seg) else float(np.clip((c - start) @ seg / (seg @ seg), 0.0, 1.0))
            d = float(np.linalg.norm(c - (start + s * seg)))
        else:
            raise ValueError(f"unknown identification mode {mode!r}")
        if d <= radius:
            chosen.append(t)
    return identify_with_true_models(builder, dyn, chosen)


def _without_blind(abstraction):
    a = copy.copy(abstraction)
    a.tiles = {}
    for tid, info in abstraction.tiles.items():
        info2 = copy.copy(info)
        if info.blind:
            info2.blind_actions = []
        a.tiles[tid] = info2
    return a


def _route_rows(abstraction, route, policy, lam: float, d_obs) -> list[dict]:
    rows = []
    for tid in route:
        info = abstraction.tiles[tid]
        if not info.blind or tid not in policy.actions:
            continue
        facet, succ = policy.actions[tid]
        act = next(b for b in info.blind_actions if b.facet == facet)
        risky = {str(d): round(p, 4) for d, p in act.outcomes.items() if d != succ}
        exp_cost = sum(p * (act.time_bound + (0.0 if d in (succ, FAILURE) else lam * d_obs(d)))
                       for d, p in act.outcomes.items())
        rows.append({"tile": tid, "center": info.box.center.tolist(), "facet": facet, "T": round(act.time_bound, 3),
                     "p_intended": round(act.outcomes.get(succ, 0.0), 4), "unintended": risky,
                     "paper_p_intended": round((act.paper_outcomes or {}).get(succ, float("nan")), 4),
                     "expected_step_cost": round(exp_cost, 3)})
    return rows


def route_table(abstraction, policy) -> list[str]:
    """One line per step of the nominal route: tile centre/size, blind flag, action, label, cost."""
    lines = []
    for tid in policy.route:
        info = abstraction.tiles[tid]
        c, size = info.box.center, info.box.size
        head = f"  {tid:4d} ({c[0]:5.1f},{c[1]:5.1f}) {size[0]:.0f}x{size[1]:.0f} {'B' if info.blind else 'O'}"
        head += f"{'i' if info.model is not None else ' '}"
        if tid not in policy.actions:
            lines.append(head + "  goal")
            continue
        facet, succ = policy.actions[tid]
        if info.blind:
            b = next(a for a in info.blind_actions if a.facet == facet)
            outs = ", ".join(f"{d}:{p:.3f}" for d, p in sorted(b.outcomes.items(), key=lambda kv: -kv[1]))
            lines.append(head + f"  {FACETS[facet]} -> {succ}  T={b.time_bound:.3f}  outcomes {outs}")
        else:
            a = next(a for a in info.observed_actions if a.facet == facet and a.successor == succ)
            lines.append(head + f"  {FACETS[facet]} -> {succ}  {a.label} cost={a.cost:.3f}  V={policy.values[tid]:.2f}")
    return lines


def _build(cand: Candidate, mode: str, radius: float, n_samples: int, lam: float, seed: int | None = None):
    """The candidate's scenario (``risk.seed`` = ``seed`` unless None), its emulated identification and
    the abstraction built once: ``(scenario, abstraction, identified tiles, build seconds)``."""
    t0 = time.perf_counter()
    seed_set = [] if seed is None else [f"risk.seed={int(seed)}"]
    scenario = Scenario.load(BASE, [*cand.overrides(lam, n_samples), *seed_set])
    builder = AbstractionBuilder(scenario)
    ident = _identify(builder, scenario, cand, mode, radius)
    abstraction = builder.build()
    return scenario, abstraction, ident, time.perf_counter() - t0


def _tile_name(system, s: int) -> str:
    t = system.tile_ids[s]
    return "F" if t is ts.FAILURE else str(t)


def decision_values(scenario: Scenario, abstraction, point, lam: float) -> dict:
    """The two values the planner weighs at ``point`` with this ``lam`` (the transition system of
    :class:`PlannerCore`, entry states included when the blind actions carry entry-conditioned outcomes).

    ``around``: the cheapest route that never enters a blind tile (observed actions are deterministic, so
    a Dijkstra pass over the observed states from the start state; equals the SSP without blind actions).
    ``cross``: the cheapest policy that enters the blind region: over every observed action into a blind
    tile, the Dijkstra cost to its tile plus its cost plus the SSP value of the (entry) state it leads to.
    ``value`` is the SSP's own value at the start (``min(cross, around)`` up to the solver tolerance);
    ``blind_steps`` are the blind actions the crossing policy plays along its intended outcomes (entry
    facet, facet, T, probability of the intended tile, the other outcomes)."""
    import heapq

    planner = PlannerCore(scenario, lam)
    goal_tile = abstraction.locate(planner.goal)
    system, sol = planner._solve(abstraction, goal_tile)
    mdp, V, blind = system.mdp, sol.values, system.blind
    s0 = system.state_of[abstraction.locate(point)]
    dist, heap = {s0: 0.0}, [(0.0, s0)]
    best = (np.inf, None)
    while heap:
        d, s = heapq.heappop(heap)
        if d > dist[s] or s in system.terminal_states:
            continue
        for c in mdp.choices_of(s):
            succ, _, _ = mdp.successors(c)
            if len(succ) != 1:
                continue
            j, ec = int(succ[0]), float(mdp.expected_cost[c])
            if blind[j]:
                if d + ec + V[j] < best[0]:
                    best = (d + ec + float(V[j]), c)
            elif d + ec < dist.get(j, np.inf):
                dist[j] = d + ec
                heapq.heappush(heap, (d + ec, j))
    out = {"value": float(V[s0]), "around": float(dist.get(system.goal_state, np.inf)), "cross": float(best[0]),
           "blind_steps": []}
    if best[1] is not None:
        c = best[1]
        tile, facet, _ = mdp.actions[c]
        s = int(mdp.successors(c)[0][0])
        out["entry"] = {"from_tile": int(tile), "facet": FACETS[facet], "blind_tile": _tile_name(system, s)}
        seen = set()
        while blind[s] and s not in seen and sol.policy[s] >= 0:
            seen.add(s)
            c = int(sol.policy[s])
            _, facet, _ = mdp.actions[c]
            succ, prob, _ = mdp.successors(c)
            nxt = int(system.intended_state[c])
            j = system.state_entry[s]
            out["blind_steps"].append({
                "tile": _tile_name(system, s), "entry": None if j is None else FACETS[j], "facet": FACETS[facet],
                "T": round(float(system.choice_time[c]), 3),
                "p_intended": round(float(sum(p for k, p in zip(succ, prob) if k == nxt)), 4),
                "unintended": {_tile_name(system, int(k)): round(float(p), 4) for k, p in zip(succ, prob) if k != nxt},
                "expected_step_cost": round(float(mdp.expected_cost[c]), 3)})
            s = nxt
    return out


def screen(cand: Candidate, mode: str = "approach", radius: float = 1.5, n_samples: int = 1000,
           lambdas=LAMBDAS, verbose: bool = False) -> dict:
    """Planning-only screen of one candidate (see the module docstring)."""
    scenario, abstraction, ident, build_s = _build(cand, mode, radius, n_samples, lambdas[0])
    point = np.asarray(cand.start if cand.decision is None else cand.decision, dtype=float)
    observed = [i.box.center for i in abstraction.tiles.values() if not i.blind]

    def d_obs(t):
        info = abstraction.tiles[t]
        return 0.0 if not info.blind else float(min(np.linalg.norm(info.box.center - c) for c in observed))

    out = {"name": cand.name, "start": cand.start, "target": cand.target, "blind": cand.blind,
           "decision": point.tolist(), "mode": mode, "radius": radius, "identified": len(ident),
           "entry_outcomes": scenario["risk.entry_outcomes"], "n_samples": n_samples,
           "blind_tiles": sum(1 for i in abstraction.tiles.values() if i.blind),
           "blind_actions": sum(len(i.blind_actions) for i in abstraction.tiles.values()),
           "build_s": round(build_s, 1), "lambda": {}}
    avoid = PlannerCore(scenario, 1.0).step(0, point, _without_blind(abstraction), True)
    out["avoid_value"] = None if avoid.policy is None else round(avoid.policy.values[avoid.policy.start_tile], 3)
    if verbose and avoid.policy is not None:
        print("avoid route:\n" + "\n".join(route_table(abstraction, avoid.policy)))
    for lam in lambdas:
        planner = PlannerCore(scenario, lam)
        res = planner.step(0, point, abstraction, True)
        if res.policy is None:
            out["lambda"][lam] = {"value": None, "reason": res.reason}
            continue
        pol = res.policy
        blind_on_route = [t for t in pol.route if abstraction.tiles[t].blind]
        dv = decision_values(scenario, abstraction, point, lam)
        out["lambda"][lam] = {"value": round(pol.values[pol.start_tile], 3), "route_len": len(pol.route),
                              "blind_on_route": len(blind_on_route),
                              "cross": round(dv["cross"], 3), "around": round(dv["around"], 3),
                              "entry": dv.get("entry"), "cross_blind_steps": dv["blind_steps"],
                              "blind_steps": _route_rows(abstraction, pol.route, pol, lam, d_obs)}
        if verbose:
            print(f"lambda {lam:g} route:\n" + "\n".join(route_table(abstraction, pol)))
            print(f"  decision values: cross {dv['cross']:.3f}, around {dv['around']:.3f}; crossing policy:")
            for r in dv["blind_steps"]:
                print(f"    {r}")
    l1, l2 = (out["lambda"][lam] for lam in (lambdas[0], lambdas[-1]))
    out["flip"] = bool(l1.get("blind_on_route") and l2.get("blind_on_route") == 0)
    return out


@contextmanager
def _nominal_model_memo():
    """Within the block the builder's volume maximisation (paper eq. bigOptimization) is computed once per
    exact input: it does not depend on ``risk.seed`` or ``risk.n_samples`` (only the rollouts do), so
    builds for several seeds reuse it. Deterministic, hence results identical to unmemoised builds."""
    from blind_planner.blind import nominal_model

    original = nominal_model.select_nominal_model
    memo: dict = {}

    def memoised(box, k, theta, input_box, **kw):
        c = theta.center
        key = (b"".join(np.ascontiguousarray(a, dtype=float).tobytes() for a in (
            box.lo, box.hi, c.A, c.B, c.c, c.x_ref, input_box.lo, input_box.hi,
            np.array([theta.eps_A, theta.eps_B, theta.eps_c]))), int(k), tuple(sorted(kw.items())))
        if key not in memo:
            memo[key] = original(box, k, theta, input_box, **kw)
        return memo[key]

    nominal_model.select_nominal_model = memoised
    try:
        yield
    finally:
        nominal_model.select_nominal_model = original


def seed_spread(cand: Candidate, seeds, mode: str = "approach", radius: float = 1.5, n_samples: int = 2000,
                lambdas=LAMBDAS) -> dict:
    """Decision values of ``cand`` for every ``risk.seed`` in ``seeds`` (one abstraction per seed) and their
    Monte-Carlo spread: per lambda the mean and sample standard deviation of ``cross`` over the seeds,
    ``around`` (seed-independent), the margin of the decision the lambda should take (lambda 1: around -
    cross, lambda 300: cross - around) and that margin in sigmas (mean over sd), and whether every seed
    decides the flip's way."""
    point = np.asarray(cand.start if cand.decision is None else cand.decision, dtype=float)
    per_seed = {lam: [] for lam in lambdas}
    t0 = time.perf_counter()
    with _nominal_model_memo():
        for seed in seeds:
            scenario, abstraction, _, _ = _build(cand, mode, radius, n_samples, lambdas[0], seed)
            for lam in lambdas:
                dv = decision_values(scenario, abstraction, point, lam)
                per_seed[lam].append((dv["cross"], dv["around"], dv["value"]))
    out = {"name": cand.name, "seeds": list(seeds), "n_samples": n_samples,
           "wall_s": round(time.perf_counter() - t0, 1), "lambda": {}}
    for i, lam in enumerate(lambdas):
        cross = np.array([r[0] for r in per_seed[lam]])
        around = np.array([r[1] for r in per_seed[lam]])
        sign = 1.0 if i == 0 else -1.0   # the first lambda should cross, the last go around
        margin = sign * (around - cross)
        sd = float(np.std(cross, ddof=1)) if len(cross) > 1 else float("nan")
        out["lambda"][lam] = {"cross": cross.round(4).tolist(), "around": float(around[0]),
                              "around_spread": float(np.ptp(around)),
                              "cross_mean": float(cross.mean()), "cross_sd": sd,
                              "margin_mean": float(margin.mean()), "margin_min": float(margin.min()),
                              "margin_sigma": float(margin.mean() / sd) if sd > 0 else float("inf"),
                              "all_seeds_agree": bool(np.all(margin > 0))}
    return out


def format_spread(sp: dict) -> str:
    lines = [f"{sp['name']}: n_samples {sp['n_samples']}, seeds {sp['seeds'][0]}-{sp['seeds'][-1]} "
             f"({len(sp['seeds'])}), {sp['wall_s']} s"]
    for lam, v in sp["lambda"].items():
        lines.append(f"  lambda {lam:g}: cross {v['cross_mean']:.3f} +- {v['cross_sd']:.3f} (sd over seeds; "
                     f"min {min(v['cross']):.3f}, max {max(v['cross']):.3f}), around {v['around']:.3f}; "
                     f"margin {v['margin_mean']:.3f} (min {v['margin_min']:.3f}) = {v['margin_sigma']:.1f} sigma; "
                     f"every seed decides {'cross' if lam == LAMBDAS[0] else 'around'}: {v['all_seeds_agree']}")
    return "\n".join(lines)


def _row(r: dict) -> str:
    def cell(lam):
        v = r["lambda"].get(lam, {})
        if v.get("value") is None:
            return f"{'none':>8} {'-':>3} {'-':>8}"
        return f"{v['value']:8.1f} {v['blind_on_route']:3d} {v['cross']:8.1f}"
    av = "-" if r["avoid_value"] is None else f"{r['avoid_value']:.1f}"
    return (f"{r['name']:<30} {r['mode']:<8} {r['radius']:4.1f} {r['identified']:4d} {r['blind_tiles']:3d} "
            f"{r['blind_actions']:4d} {r['build_s']:6.1f}  {cell(LAMBDAS[0])}  {cell(LAMBDAS[-1])}  {av:>8}  "
            f"{'FLIP' if r['flip'] else ''}")


HEADER = (f"{'candidate':<30} {'mode':<8} {'rad':>4} {'idn':>4} {'nb':>3} {'nba':>4} {'build':>6}  "
          f"{'V(l=1)':>8} {'nb1':>3} {'X(l=1)':>8}  {'V(l=300)':>8} {'nb3':>3} {'X(l=300)':>8}  {'V(avoid)':>8}")


def flip_margins(r: dict) -> tuple[float, float]:
    """Screen row -> (lambda 1: around - cross, lambda 300: cross - around); both positive: a flip."""
    lo, hi = r["lambda"].get(LAMBDAS[0], {}), r["lambda"].get(LAMBDAS[-1], {})
    if lo.get("value") is None or hi.get("value") is None:
        return (-np.inf, -np.inf)
    return (lo["around"] - lo["cross"], hi["cross"] - hi["around"])


# ---------------------------------------------------------------------------------------- survey


def blind_action_survey(centers, dists, n_samples: int = 1000, h: float = 1.0, base: Path = BASE) -> list[dict]:
    """Blind-tile actions of an ``h`` tile at each centre, Theta predicted from the TRUE linearisation
    at distance ``d`` BEHIND the motion (where the robot came from), for every facet: admissible, T,
    rho, the rollout exit probabilities per facet and the paper's intended probability."""
    from blind_planner.blind import exit_probability
    from blind_planner.blind.nominal_model import select_nominal_model, worst_case_exit_time
    from blind_planner.geometry.boxes import Box
    from blind_planner.models.affine import predicted_model_set

    s = Scenario.load(base)
    dyn = s.dynamics()
    ib = s.input_box
    L_df, L_g = float(s["lipschitz.L_df"]), float(s["lipschitz.L_g"])
    side, exitm = float(s["reachability.side_margin"]), float(s["risk.blind_exit_margin"])
    rows = []
    for c in centers:
        c = np.asarray(c, dtype=float)
        box = Box(c - h / 2, c + h / 2)
        for k in range(4):
            axis, upper = k // 2, k % 2
            back = np.zeros(2)
            back[axis] = -1.0 if upper else 1.0
            for d in dists:
                theta = predicted_model_set(true_affine_linearisation(dyn, c + d * back), c, L_df, L_g)
                sol = select_nominal_model(box, k, theta, ib, method="alternating", side_margin=side,
                                           exit_margin=exitm)
                row = {"center": c.tolist(), "facet": FACETS[k], "d": d, "admissible": bool(sol.admissible)}
                if sol.admissible:
                    T = worst_case_exit_time(box, k, sol)
                    roll = exit_probability.tile_rollout_probabilities(box, k, sol, theta, s.dt, n_samples=n_samples,
                                                                       seed=k, robust=True, input_box=ib)
                    paper = exit_probability.paper_exit_probabilities(box, sol.vertex_inputs, theta,
                                                                      n_samples=n_samples, seed=k)
                    row.update(T=round(float(T), 3), rho=np.round(sol.rho, 3).tolist(),
                               p=np.round(roll.p, 3).tolist(), stuck=round(float(roll.stuck), 3),
                               paper_p=round(float(paper.p[k]), 3))
                rows.append(row)
                print(" ".join(f"{k}={v}" for k, v in row.items()), flush=True)
    return rows


# ---------------------------------------------------------------------------------------- confirm
def _closed_loop_job(args) -> dict:
    from blind_planner.run.in_process import run_closed_loop

    cand, lam, n_samples = args
    scenario = cand.scenario(lam, n_samples)
    res = run_closed_loop(scenario)
    m = res.metrics
    keys = ("success", "result", "failure_reason", "traversal_time_s", "blind_time_s", "blind_tiles_entered",
            "unintended_transitions", "replans", "identified_tiles", "sim_time_s", "wall_time_s", "tiles_visited")
    out = {k: m.get(k) for k in keys}
    out["name"], out["lambda"] = cand.name, lam
    routes = [e for e in res.events if e.get("event") == "replanned"]
    out["first_route"] = routes[0]["route"] if routes else None
    out["first_value"] = routes[0]["value"] if routes else None
    out["path"] = [[round(float(v), 2) for v in r.x] for r in res.rows[:: max(1, len(res.rows) // 40)]]
    return out


def explain_closed_loop(cand: Candidate, lam: float, n_samples: int | None = None) -> dict:
    """One closed-loop run that records every replan (abstraction, policy), then explains the decision.

    The planner class used by :func:`run_closed_loop` is swapped, in this process only, for a subclass
    that keeps what each replan saw; nothing in the loop changes. For the first replan whose route
    enters no blind tile after one that did (or, if the route never leaves the blind region, the last
    replan before the robot went blind) it prints the route and re-solves the same abstraction for
    every lambda and without blind actions, so the costs of both routes can be compared."""
    from blind_planner.run import in_process as closed_loop

    records = []

    class RecordingPlanner(PlannerCore):
        def step(self, t_ns, x, abstraction, new_abstraction):
            out = super().step(t_ns, x, abstraction, new_abstraction)
            if out.policy is not None:
                records.append((t_ns * 1e-9, None if x is None else np.asarray(x).tolist(), abstraction, out.policy))
            return out

    original = closed_loop.PlannerCore
    closed_loop.PlannerCore = RecordingPlanner
    try:
        scenario = cand.scenario(lam, n_samples)
        res = closed_loop.run_closed_loop(scenario)
    finally:
        closed_loop.PlannerCore = original

    def n_blind(a, pol):
        return sum(1 for t in pol.route if a.tiles[t].blind)

    blind_t = [r.t_ns * 1e-9 for r in res.rows if not r.observed]
    if blind_t:   # it went blind: the last replan before that
        pick = max(i for i, r in enumerate(records) if r[0] < blind_t[0] and r[1] is not None)
    else:         # it never did: the last replan at which lambda = 1 would have crossed
        scenario1 = cand.scenario(LAMBDAS[0], n_samples)
        pick = len(records) - 1
        for i, (_, x, a, _) in enumerate(records):
            if x is None:
                continue
            r1 = PlannerCore(scenario1, LAMBDAS[0]).step(0, x, a, True)
            if r1.policy is not None and n_blind(a, r1.policy):
                pick = i
    t, x, a, pol = records[pick]
    out = {"name": cand.name, "lambda": lam, "metrics": {k: res.metrics[k] for k in (
        "success", "traversal_time_s", "blind_time_s", "blind_tiles_entered", "unintended_transitions",
        "wall_time_s")}, "decision_t": t, "decision_x": x, "values": {}}
    print(f"== {cand.name} lambda={lam:g}: decision replan at t={t:.2f} s, x={np.round(x, 2).tolist()}")
    print("\n".join(route_table(a, pol)))
    for lam2 in LAMBDAS:
        r2 = PlannerCore(scenario, lam2).step(0, x, a, True)
        if r2.policy is not None:
            out["values"][lam2] = r2.policy.values[r2.policy.start_tile]
            print(f"  same abstraction, lambda={lam2:g}: value {out['values'][lam2]:.2f}, "
                  f"blind tiles on route {n_blind(a, r2.policy)}")
            if lam2 != lam:
                print("\n".join(route_table(a, r2.policy)))
    av = PlannerCore(scenario, 1.0).step(0, x, _without_blind(a), True)
    if av.policy is not None:
        out["values"]["avoid"] = av.policy.values[av.policy.start_tile]
        print(f"  same abstraction without blind actions: value {out['values']['avoid']:.2f}")
    print(f"  metrics {out['metrics']}", flush=True)
    return out


def confirm(cands: list[Candidate], n_samples: int | None = None, jobs: int = 2, lambdas=LAMBDAS) -> list[dict]:
    jobs = max(1, min(2, jobs))
    tasks = [(c, lam, n_samples) for c in cands for lam in lambdas]
    if jobs == 1:   # in this process: one process at a time
        results = [_closed_loop_job(t) for t in tasks]
    else:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            results = list(ex.map(_closed_loop_job, tasks))
    for r in results:
        tt = r["traversal_time_s"]
        print(f"{r['name']:<22} lambda={r['lambda']:>5g} success={r['success']!s:<5} "
              f"traversal={'-' if tt is None else f'{tt:.2f}'} s blind={r['blind_time_s']:.2f} s "
              f"blind_tiles={r['blind_tiles_entered']} unintended={r['unintended_transitions']} "
              f"replans={r['replans']} wall={r['wall_time_s']:.1f} s {r['failure_reason'] or ''}", flush=True)
    return results


# ---------------------------------------------------------------------------------------- candidates
def _west(row: float, x0: float, w: int, above: int, below: int, sx: float = 6.0, tx: float = -1.5) -> Candidate:
    """Move -x1 along ``row`` from ``sx`` to ``tx`` through a blind box ``w`` tiles wide whose west
    edge is ``x0`` and which reaches ``above`` / ``below`` tiles beyond the row's tile; the robot
    decides just east of the box."""
    r0 = float(np.floor(row))
    box = [[x0, x0 + w], [r0 - below, r0 + 1 + above]]
    name = f"W r{row:g} x{x0:g} w{w} a{above} b{below} t{tx:g}"
    return Candidate(name, [sx, row], [tx, row], [box], [x0 + w + 0.5, row])


def _east(row: float, x0: float, w: int, lo: int, hi: int, sx: float, tx: float) -> Candidate:
    """Move +x1 (against the drift) along ``row`` from ``sx`` to ``tx`` through a blind box ``w`` tiles
    wide whose west edge is ``x0`` and which spans ``[lo, hi]`` in x2; the robot decides just west of the box."""
    box = [[x0, x0 + w], [lo, hi]]
    name = f"E r{row:g} x{x0:g} w{w} [{lo},{hi}] s{sx:g} t{tx:g}"
    return Candidate(name, [sx, row], [tx, row], [box], [x0 - 0.5, row])


def east_candidates() -> list[Candidate]:
    """Blind boxes on a +x1 route: a blind +x1 move against the drift, entered from its opposite facet,
    leaks a lot (p_intended about 0.35 on the 4 x 3 test grid, docs/ARCHITECTURE.md §4.7), mostly
    downward with the drift; the leaks that land in blind tiles cost ``lambda d_obs``. Rows and columns
    in the lower right, where the true dynamics certify +x1 exits (the oracle's map, §7.1); box edges
    on odd coordinates (see :func:`candidates`); going around needs slow +x2 moves or a long detour."""
    out = []
    for row in (-0.5, -1.5, -2.5, -3.5, -4.5):
        r0 = int(np.floor(row))
        for x0 in (-1.0, 1.0, 3.0):
            for lo, hi in ((-7, 1), (-5, 1), (-7, -1), (-5, 3), (-3, 1), (-7, 3)):
                if not (lo <= r0 - 1 and r0 + 2 <= hi):
                    continue
                out.append(_east(row, x0, 2, lo, hi, x0 - 2.5, min(7.5, x0 + 4.5)))
    # Higher rows, where the true dynamics certify no +x2 exit in the box (no safe climbing staircase
    # through it, §7.8): boxes up to 1 m below the top wall, so going around means going below.
    for row in (0.5, 1.5, 2.5, 3.5):
        r0 = int(np.floor(row))
        for x0 in (1.0, 3.0):
            for lo, hi in ((-1, 5), (-1, 7), (1, 5), (1, 7), (-3, 7)):
                if not (lo <= r0 - 1 and r0 + 2 <= hi):
                    continue
                out.append(_east(row, x0, 2, lo, hi, x0 - 1.5, min(7.5, x0 + 4.5)))
    return out


def _north(col: float, y0: float, h: int, lo: int, hi: int, sy: float, ty: float) -> Candidate:
    """Move +x2 (against the drift) along the column ``col`` from ``sy`` to ``ty`` through a blind box
    ``h`` tiles high whose south edge is ``y0`` and which spans ``[lo, hi]`` in x1; the robot decides
    just south of the box."""
    box = [[lo, hi], [y0, y0 + h]]
    name = f"N c{col:g} y{y0:g} h{h} [{lo},{hi}] s{sy:g} t{ty:g}"
    return Candidate(name, [col, sy], [col, ty], [box], [col, y0 - 0.5])


def north_candidates() -> list[Candidate]:
    """Blind boxes wide in x1 on a +x2 route (against the drift): every way up through the box takes a
    blind +x2 exit, and the cheap safe blind moves (with the drift, or turning) lead sideways or down."""
    out = []
    for col in (0.5, 2.5, 4.5):
        c0 = int(np.floor(col))
        for y0 in (-3.0, -1.0):
            for lo, hi in ((-3, 3), (-1, 3), (-1, 5), (1, 5), (1, 7), (3, 7), (-3, 5)):
                if not (lo <= c0 - 1 and c0 + 2 <= hi):
                    continue
                out.append(_north(col, y0, 2, lo, hi, y0 - 2.5, y0 + 4.5))
    return out


def candidates(quick: bool = False, family: str = "west") -> list[Candidate]:
    """Blind boxes on a -x1 route with blind tiles above and below the route's row: -x1 blind moves
    two or more tiles from the last identified tile leak a few % into the +-x2 neighbours (blind,
    so lambda * d_obs applies); going around needs slow or unexplored +x2 moves.

    Box edges sit on odd coordinates so that every facet-neighbour of a blind tile is a 1 m tile
    from the start (the coarse 4 m grid lines are even): a neighbour refined later would leave
    cached blind actions pointing at a retired tile id."""
    if family == "east":
        return east_candidates()
    if family == "north":
        return north_candidates()
    if quick:
        return [_west(1.5, 1.0, 2, 1, 4)]   # the confirmed flip (blind [1, 3] x [-3, 3])
    out = []
    for row in (0.5, 1.5, 2.5):
        for lo, hi in ((-1, 3), (-1, 5), (1, 5), (-3, 3), (-3, 5)):
            r0 = int(np.floor(row))
            if not lo <= r0 - 1 or not r0 + 2 <= hi:
                continue
            out.append(_west(row, 1.0, 2, hi - r0 - 1, r0 - lo))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one candidate, fewer samples")
    ap.add_argument("--family", default="west", choices=("west", "east", "north"),
                    help="candidate family: west (with the drift, the shipped case study's), east or north "
                         "(against it)")
    ap.add_argument("--candidate", nargs=4, metavar=("START", "TARGET", "BLIND", "DECISION"), default=None,
                    help="one explicit candidate, JSON lists (e.g. '[-0.5,-2.5]' '[5.5,-2.5]' '[[[1,3],[-5,1]]]' "
                         "'[0.5,-2.5]')")
    ap.add_argument("--only", default=None, help="screen only candidates whose name contains this")
    ap.add_argument("--ident", default="approach", choices=("approach", "radius"))
    ap.add_argument("--radius", type=float, default=1.5)
    ap.add_argument("--samples", type=int, default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="scenario override for the screen and the closed loops (e.g. risk.entry_outcomes=pooled)")
    ap.add_argument("--seeds", type=int, nargs="*", default=None,
                    help="risk seeds of the Monte-Carlo spread of the decision values (seed_spread)")
    ap.add_argument("--spread", type=int, default=0,
                    help="seed spread for the N candidates with the largest flip margin (all with --candidate)")
    ap.add_argument("--confirm", type=int, default=0, help="closed-loop runs for the N best candidates")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--explain", type=float, default=None, metavar="LAMBDA",
                    help="one recorded closed-loop run of the first candidate with this lambda, explained")
    ap.add_argument("--part", default="0/1", help="i/N: screen every N-th candidate starting at i")
    ap.add_argument("--survey", action="store_true", help="blind-action risk over a grid of tile centres")
    args = ap.parse_args(argv)
    if args.survey:
        pts = [[x, y] for y in (5.5, 2.5, -0.5, -3.5) for x in (-3.5, -0.5, 2.5, 5.5)]
        rows = blind_action_survey(pts, (1.0, 2.0, 3.0), args.samples or 1000)
        if args.json:
            args.json.write_text(json.dumps(rows, indent=1))
        return 0
    n = args.samples or (1000 if args.quick else 2000)
    if args.candidate is not None:
        st, tg, bl, dc = (json.loads(v) for v in args.candidate)
        cands = [Candidate(f"C s{st} t{tg} b{bl}".replace(" ", ""), st, tg, bl, dc)]
    else:
        cands = [c for c in candidates(args.quick, args.family) if args.only is None or args.only in c.name]
    cands = [replace(c, extra=[*c.extra, *args.overrides]) for c in cands]
    rows = []
    if args.explain is not None:
        explain_closed_loop(cands[0], args.explain, args.samples or 2000)
        return 0
    i, n_parts = (int(v) for v in args.part.split("/"))
    print(HEADER, flush=True)
    for cand in cands[i::n_parts]:
        r = screen(cand, args.ident, args.radius, n, verbose=args.verbose)
        rows.append(r)
        m1, m3 = flip_margins(r)
        print(_row(r) + f"  margins {m1:.1f} {m3:.1f}", flush=True)
    out = {"screen": rows}
    by_name = {c.name: c for c in cands}
    ranked = sorted(rows, key=lambda r: -min(flip_margins(r)))
    if args.seeds and (args.spread or args.candidate is not None):
        out["spread"] = []
        for r in ranked[: max(args.spread, 1 if args.candidate is not None else 0)]:
            sp = seed_spread(by_name[r["name"]], args.seeds, args.ident, args.radius, n)
            out["spread"].append(sp)
            print(format_spread(sp), flush=True)
    if args.confirm:
        best = sorted(rows, key=lambda r: (not r["flip"], -min(flip_margins(r))))[: args.confirm]
        out["confirm"] = confirm([by_name[r["name"]] for r in best], n, args.jobs)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
