"""Benchmarks: each runs our code and its baseline in one process on the same inputs and reports the ratio.

``python -m blind_planner.tools.bench [--only NAME ...] [--repeats N] [--quick]`` (``make bench``) writes
``bench/results.json`` and the tables between the ``bench:begin`` / ``bench:end`` markers of
docs/PERFORMANCE.md (the rest of that file is written by hand). Ours and the baseline alternate on each
input, so a load change on the (shared) machine hits both; every number comes with its spread.

A benchmark is a function ``fn(args) -> dict`` registered with :func:`benchmark`; its dict has ``title``,
``unit``, ``rows`` (``[{case, ours, baseline, ...}]`` with :func:`stats` dicts), ``verdict`` (whether
ours and the baseline gave equal answers, and how that was judged) and optionally ``notes``. Add one
by writing such a function; :func:`render_markdown` makes its table.

Benchmarks:

* ``blind_facet_nominal`` — the nominal-model selection of one blind facet (paper eq. bigOptimization,
  docs/ARCHITECTURE.md §4.7) on the 48 case-study blind actions of tools/blind_risk_report.py:
  ``alternating`` (compiled sub-problems) against ``alternating_reference`` (before) and ``slsqp``.
* ``blind_facet_solve`` — the whole blind-facet solve of the abstraction builder (nominal model, the
  paper's probabilities, rollouts of the robust schedule) on the same actions, against the same steps
  as before (reference nominal model, robust inputs by one HiGHS LP per vertex and entry, one rollout
  per entry).
* ``case_study_in_process`` — ``compare --in-process`` of config/case_study.yaml (lambda 1 and 300 in
  one process): wall time and real-time factor, against the builder with the baseline facet solve.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import re
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "bench" / "results.json"
PERFORMANCE_MD = ROOT / "docs" / "PERFORMANCE.md"
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"
MARGINS = {"side_margin": 0.05, "exit_margin": 0.1}

BENCHMARKS: dict[str, Callable[[argparse.Namespace], dict]] = {}


def benchmark(name: str):
    """Register ``fn(args) -> dict`` as benchmark ``name``."""
    def deco(fn):
        BENCHMARKS[name] = fn
        return fn
    return deco


def stats(samples) -> dict:
    """Median and spread (10th / 90th percentile, min, max) of timing samples (s)."""
    a = np.asarray(samples, dtype=float)
    return {"n": int(a.size), "median": float(np.median(a)), "p10": float(np.percentile(a, 10)),
            "p90": float(np.percentile(a, 90)), "min": float(a.min()), "max": float(a.max()),
            "mean": float(a.mean())}


def _timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def _actions():
    from blind_planner.tools.blind_risk_report import INPUT_BOX, case_study_blind_tiles

    return [(box, k, theta) for box, theta, _ in case_study_blind_tiles() for k in range(2 * box.n)], INPUT_BOX


def _warm_up(actions, input_box) -> float:
    """Compile the shared sub-problems of every shape once (a one-off cost per process); returns it (s)."""
    from blind_planner.blind.nominal_model import select_nominal_model

    t0 = time.perf_counter()
    for box, k, theta in actions[:2 * actions[0][0].n]:
        select_nominal_model(box, k, theta, input_box, **MARGINS)
    return time.perf_counter() - t0


# ------------------------------------------------------------------------------------------ benchmarks
@benchmark("blind_facet_nominal")
def bench_blind_facet_nominal(args) -> dict:
    from blind_planner.blind.nominal_model import _ALTERNATING_MAX_ROUNDS, select_nominal_model

    actions, ib = _actions()
    compile_s = _warm_up(actions, ib)
    methods = ("alternating", "alternating_reference") + (() if args.quick else ("slsqp",))
    times = {m: [] for m in methods}
    same_admissible, logv_gap, logv_gap_converged = True, 0.0, 0.0
    for _ in range(args.repeats):
        for box, k, theta in actions:
            sols = {}
            for m in methods:
                sols[m], dt = _timed(select_nominal_model, box, k, theta, ib, method=m, **MARGINS)
                times[m].append(dt)
            new, ref = sols["alternating"], sols["alternating_reference"]
            same_admissible &= len({s.admissible for s in sols.values()}) == 1
            if new.admissible and ref.admissible:
                gap = abs(new.log_volume_ratio - ref.log_volume_ratio)
                logv_gap = max(logv_gap, gap)
                if len(ref.details["objective_history"]) < _ALTERNATING_MAX_ROUNDS:
                    logv_gap_converged = max(logv_gap_converged, gap)
    ours = stats(times["alternating"])
    rows = [{"case": f"vs {m}", "unit": "ms", "ours": ours, "baseline": stats(times[m]),
             "ratio": stats(times[m])["median"] / ours["median"]} for m in methods[1:]]
    return {"title": "Nominal model of one blind facet (48 case-study actions)", "unit": "s per facet",
            "rows": rows,
            "verdict": {"equal": bool(same_admissible and logv_gap_converged <= 1e-6),
                        "same_admissibility_all_methods": bool(same_admissible),
                        "max_log_volume_gap_vs_reference": logv_gap,
                        "max_log_volume_gap_vs_reference_converged": logv_gap_converged},
            "notes": [f"one-off compilation of the shared sub-problems: {compile_s:.2f} s per process",
                      "equal: same admissibility for every method; log-volume within 1e-6 of the reference "
                      "wherever the reference converged (test/test_blind_fast_paths.py)"]}


def _facet_solve_baseline(box, k, theta, ib, dt: float, n_samples: int, seed: int):
    """The blind-facet solve as before: reference nominal model; per entry, robust inputs from one HiGHS LP
    per vertex and gain and one rollout."""
    from blind_planner.blind import exit_probability as ep
    from blind_planner.blind import schedule as sch
    from blind_planner.blind.nominal_model import select_nominal_model, worst_case_exit_time

    sol = select_nominal_model(box, k, theta, ib, method="alternating_reference", **MARGINS)
    if not sol.admissible or not np.isfinite(worst_case_exit_time(box, k, sol)):
        return None
    paper = ep.paper_exit_probabilities(box, sol.vertex_inputs, theta, n_samples=n_samples, seed=seed)
    entries = ep.default_entry_states(box, k)
    leg = sch.Leg(box, k, sol.model, sol.vertex_inputs, input_box=ib)
    seeds = np.random.default_rng(seed).integers(0, 2**63 - 1, size=len(entries))
    per = max(1, n_samples // len(entries))
    counts, n_stuck = np.zeros(2 * box.n), 0.0
    for entry, s in zip(entries, seeds):
        U, _ = sch.robust_vertex_inputs(box, k, sol.model, ib, reference=True)
        legs = [leg if U is None else sch.Leg(box, k, sol.model, U, None, ib)]
        schedule = sch.build_schedule(entry, legs, dt, sch.MAX_SCHEDULE_TIME_S)
        r = ep.rollout_exit_probabilities(box, schedule, theta, entry, per, int(s))
        counts += np.rint(r.raw * per)
        n_stuck += r.stuck * per
    total = per * len(entries)
    return sol, paper.p, counts / total, n_stuck / total


def _facet_solve_ours(box, k, theta, ib, dt: float, n_samples: int, seed: int):
    from blind_planner.blind import exit_probability as ep
    from blind_planner.blind.nominal_model import select_nominal_model, worst_case_exit_time

    sol = select_nominal_model(box, k, theta, ib, method="alternating", **MARGINS)
    if not sol.admissible or not np.isfinite(worst_case_exit_time(box, k, sol)):
        return None
    paper = ep.paper_exit_probabilities(box, sol.vertex_inputs, theta, n_samples=n_samples, seed=seed)
    roll = ep.tile_rollout_probabilities(box, k, sol, theta, dt, n_samples=n_samples, seed=seed, robust=True,
                                         input_box=ib)
    return sol, paper.p, roll.p, roll.stuck


@benchmark("blind_facet_solve")
def bench_blind_facet_solve(args) -> dict:
    actions, ib = _actions()
    compile_s = _warm_up(actions, ib)
    n_samples = 2000   # config/case_study.yaml
    t_ours, t_base, p_gap, k_gap = [], [], 0.0, 0.0
    same = True
    for _ in range(args.repeats):
        for i, (box, k, theta) in enumerate(actions):
            a, ta = _timed(_facet_solve_ours, box, k, theta, ib, 0.05, n_samples, 1000 + i)
            b, tb = _timed(_facet_solve_baseline, box, k, theta, ib, 0.05, n_samples, 1000 + i)
            t_ours.append(ta)
            t_base.append(tb)
            same &= (a is None) == (b is None)
            if a is not None and b is not None:
                p_gap = max(p_gap, float(np.max(np.abs(a[2] - b[2]))))
                k_gap = max(k_gap, abs(int(np.argmax(a[2])) - int(np.argmax(b[2]))))
    ours, base = stats(t_ours), stats(t_base)
    return {"title": "Whole blind-facet solve (nominal model + probabilities + rollouts, 48 actions)",
            "unit": "s per facet",
            "rows": [{"case": "vs the previous steps", "unit": "ms", "ours": ours, "baseline": base,
                      "ratio": base["median"] / ours["median"]}],
            "verdict": {"equal": bool(same and k_gap == 0), "same_admissibility": bool(same),
                        "max_rollout_probability_gap": p_gap, "most_likely_facet_differs": bool(k_gap)},
            "notes": [f"one-off compilation of the shared sub-problems: {compile_s:.2f} s per process",
                      "rollout probabilities differ only through the (non-unique) nominal model and inputs; "
                      "with the same solution they are identical (test/test_blind_fast_paths.py)"]}


@contextlib.contextmanager
def _baseline_builder():
    """Builders whose blind facets are solved as before (and not served from the process-wide cache)."""
    from blind_planner.abstraction import builder as bmod

    real = bmod.AbstractionBuilder._solve_blind_facet

    def solve(self, tile_id, box, k, theta):
        got = _facet_solve_baseline(box, k, theta, self.input_box, self.dt, self.n_samples,
                                    bmod.blind_facet_seed(self.risk_seed, tile_id, k))
        if got is None:
            return None
        from blind_planner.blind.nominal_model import worst_case_exit_time

        sol, p_paper, p_roll, stuck = got
        return bmod.BlindFacetSolution(float(worst_case_exit_time(box, k, sol)), sol.model, sol.vertex_inputs,
                                       np.asarray(p_roll, dtype=float), float(stuck),
                                       np.asarray(p_paper, dtype=float),
                                       float(sol.log_volume_ratio))

    bmod.AbstractionBuilder._solve_blind_facet = solve
    try:
        yield
    finally:
        bmod.AbstractionBuilder._solve_blind_facet = real


def _case_study(lambdas=(1.0, 300.0)):
    from blind_planner.abstraction.builder import clear_blind_facet_cache
    from blind_planner.cli import yaml_float
    from blind_planner.run.in_process import run_closed_loop
    from blind_planner.scenario.config import Scenario

    clear_blind_facet_cache()
    out = []
    t0 = time.perf_counter()
    for lam in lambdas:
        s = Scenario.load(str(ROOT / "config" / "case_study.yaml"), [f"risk.lambda={yaml_float(lam)}"])
        res = run_closed_loop(s)
        m = res.metrics
        out.append({"lambda": lam, "traversal_time_s": m.get("traversal_time_s"),
                    "real_time_factor": m.get("real_time_factor"), "wall_time_s": m.get("wall_time_s")})
    return out, time.perf_counter() - t0


@benchmark("case_study_in_process")
def bench_case_study(args) -> dict:
    rows, walls_o, walls_b, rtf_o, rtf_b, same = [], [], [], [], [], True
    for _ in range(max(1, args.case_repeats)):
        ours, wo = _case_study()
        with _baseline_builder():
            base, wb = _case_study()
        walls_o.append(wo)
        walls_b.append(wb)
        rtf_o += [r["real_time_factor"] for r in ours]
        rtf_b += [r["real_time_factor"] for r in base]
        same &= [r["traversal_time_s"] for r in ours] == [r["traversal_time_s"] for r in base]
        traversal = [r["traversal_time_s"] for r in ours]
    o, b = stats(walls_o), stats(walls_b)
    rows.append({"case": "compare, lambda 1 and 300 (wall time)", "unit": "s", "ours": o, "baseline": b,
                 "ratio": b["median"] / o["median"]})
    ro, rb = stats(rtf_o), stats(rtf_b)
    rows.append({"case": "real-time factor per run (sim s / wall s)", "unit": "", "ours": ro, "baseline": rb,
                 "ratio": ro["median"] / rb["median"]})
    return {"title": "Case study in process (config/case_study.yaml)", "unit": "see case",
            "rows": rows,
            "verdict": {"equal": bool(same), "traversal_time_s": traversal},
            "notes": ["a real-time factor is higher-is-better: its ratio is ours / baseline",
                      "ours starts with an empty blind-facet cache; the second run reuses the first run's facets"]}


# ------------------------------------------------------------------------------------------ output
def _fmt(s: dict, unit: str) -> str:
    """``median (p10–p90)``: samples in s shown in ms (``unit="ms"``) or s (``"s"``), or plain numbers."""
    if unit == "ms":
        return f"{s['median'] * 1e3:.1f} ms ({s['p10'] * 1e3:.1f}–{s['p90'] * 1e3:.1f})"
    if unit == "s":
        rng = f" ({s['p10']:.1f}–{s['p90']:.1f})" if s["n"] > 1 else " (one run)"
        return f"{s['median']:.1f} s{rng}"
    return f"{s['median']:.3g} ({s['p10']:.3g}–{s['p90']:.3g})"


def render_markdown(results: dict) -> str:
    """The tables of docs/PERFORMANCE.md: per benchmark, median (10th–90th percentile) and the ratio."""
    env = results["environment"]
    lines = [f"Measured {results['date']} on {env['machine']} ({env['cpus']} CPUs, load average "
             f"{env['load_average']}), `make bench` (`--repeats {results['repeats']}`). Median (10th–90th "
             "percentile); ratio = baseline median / ours (real-time factor: ours / baseline).", ""]
    for name, r in results["benchmarks"].items():
        lines += [f"**{r['title']}** (`{name}`)", "", "| case | ours | baseline | ratio |", "|---|---|---|---|"]
        for row in r["rows"]:
            unit = row.get("unit", "ms")
            lines.append(f"| {row['case']} | {_fmt(row['ours'], unit)} | {_fmt(row['baseline'], unit)} | "
                         f"{row['ratio']:.1f}x |")
        v = r["verdict"]
        detail = ", ".join(f"{k} = {v[k]:.3g}" if isinstance(v[k], float) else f"{k} = {v[k]}"
                           for k in v if k != "equal")
        lines += ["", f"Equal answers: **{'yes' if v['equal'] else 'NO'}** ({detail})."]
        lines += [f"- {n}" for n in r.get("notes", [])] + [""]
    return "\n".join(lines).rstrip() + "\n"


def write_outputs(results: dict, md_path: Path = PERFORMANCE_MD, json_path: Path = RESULTS) -> None:
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(results, indent=1) + "\n")
    table = render_markdown(results)
    text = md_path.read_text() if md_path.exists() else f"# Performance\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        text = text.rstrip() + f"\n\n{BEGIN}\n{END}\n"
    text = re.sub(re.escape(BEGIN) + r".*?" + re.escape(END), lambda _: f"{BEGIN}\n{table}{END}", text, flags=re.S)
    md_path.write_text(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), default=None)
    ap.add_argument("--repeats", type=int, default=3, help="passes over every input (default 3)")
    ap.add_argument("--case-repeats", type=int, default=1, help="case-study repetitions (default 1; ~2 min each)")
    ap.add_argument("--quick", action="store_true", help="one pass, no SLSQP")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--render-only", action="store_true", help="re-render docs/PERFORMANCE.md from bench/results.json")
    args = ap.parse_args(argv)
    if args.render_only:
        write_outputs(json.loads(RESULTS.read_text()))
        return 0
    if args.quick:
        args.repeats = 1
    import os

    results = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "repeats": args.repeats,
               "environment": {"machine": platform.platform(), "python": platform.python_version(),
                               "cpus": os.cpu_count(), "load_average": [round(x, 2) for x in os.getloadavg()]},
               "benchmarks": {}}
    for name in args.only or list(BENCHMARKS):
        print(f"== {name}", flush=True)
        results["benchmarks"][name] = BENCHMARKS[name](args)
    print(render_markdown(results))
    if not args.no_write:
        write_outputs(results)
        print(f"wrote {RESULTS} and {PERFORMANCE_MD}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
