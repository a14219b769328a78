"""Benchmarks: each runs our code and its baseline in one process on the same inputs and reports the ratio.

``python -m blind_planner.tools.bench [--only NAME ...] [--skip NAME ...] [--repeats N] [--quick]`` (``make
bench``) writes ``bench/results.json`` and the tables between the ``bench:begin`` / ``bench:end`` markers of
docs/PERFORMANCE.md (the rest of that file is written by hand); benchmarks not run this time keep their
previous results, with the date they were measured. Ours and the baseline alternate on each input, so a
load change on the (shared) machine hits both; every number comes with its spread.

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
* ``reach_labelling`` — the facet labels of every observed tile (reach.facet, reach.predicted; paper eqs.
  reachOriginal1-4, reachableCondition, nonreachableCondition) of the case study at h_min 1 and 0.5 and of
  a 3-D scenario, against one HiGHS ``linprog`` per facet (tools/reach_highs.py); equal labels.
* ``ssp_stormpy`` — the SSP solver against stormpy's model checking on the random and grid MDPs of
  tools/ssp_benchmark.py at 10^3, 10^4 and 10^5 states; equal values.
* ``ros_memory`` — peak resident memory of all processes of a lockstep ROS run of config/ci_small.yaml
  (tools/process_tree.py), against the messaging floor's processes. Starts ROS processes (``--skip``).
* ``ros_step_latency`` — wall time per step of the same runs against the messaging floor's round trip
  (tools/messaging_floor.py: the same five hops and message types through five bare rclpy processes).
  Shares the runs of ``ros_memory`` (``--ros-runs``).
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


def _labelling_scenarios() -> list[tuple[str, str, object]]:
    """``(case, unit, scenario)`` of the labelling benchmark: the case study at h_min 1 and 0.5, and the
    3-D scenario of tools/reach_highs.py (none ships)."""
    import copy

    from blind_planner.scenario.config import Scenario
    from blind_planner.tools.reach_highs import SCENARIO_3D

    cs = str(ROOT / "config" / "case_study.yaml")
    return [("case study, h_min 1", "ms", Scenario.load(cs)),
            ("case study, h_min 0.5", "ms", Scenario.load(cs, ["partition.h_min=0.5"])),
            ("n = 3, m = 3 (tools/reach_highs.SCENARIO_3D)", "s", Scenario.from_dict(copy.deepcopy(SCENARIO_3D)))]


@benchmark("reach_labelling")
def bench_reach_labelling(args) -> dict:
    from collections import Counter

    from blind_planner.tools.reach_highs import compare_labels, partition_labels, route_identified_builder

    rows, notes, compared, mismatched, closest = [], [], 0, 0, float("inf")
    for case, unit, scenario in _labelling_scenarios():
        b = route_identified_builder(scenario)
        b.build(solve_blind=False)          # warm-up: cached row patterns, imports
        inner = 1 if unit == "s" else 5
        t_ours, t_base, mm = [], [], 0
        for _ in range(args.repeats):
            for _ in range(inner):
                a, dt = _timed(b.build, solve_blind=False)
                t_ours.append(dt)
            (labels, t_min), dt = _timed(partition_labels, b)
            t_base.append(dt)
            c, m_rep, cl = compare_labels(a, labels, t_min)
            mm = max(mm, m_rep)
        compared, mismatched, closest = compared + c, mismatched + mm, min(closest, cl)
        o, bs = stats(t_ours), stats(t_base)
        rows.append({"case": case, "unit": unit, "ours": o, "baseline": bs, "ratio": bs["median"] / o["median"]})
        p = b.partition
        observed = [t for t in p.tile_ids() if not p.is_blind(t)]
        counts = Counter(x for lab in labels.values() for x in lab)
        notes.append(f"{case}: {len(observed)} observed tiles ({len(b.models)} identified on the start-target "
                     f"segment, the rest predicted), {c} facets compared, HiGHS labels {dict(sorted(counts.items()))}")
    notes += ["ours: `AbstractionBuilder.build(solve_blind=False)`, i.e. the labels and observed actions of every "
              "observed tile (reach.facet for the identified, reach.predicted with up to 8 references for the rest; "
              "blind tiles skipped); baseline: tools/reach_highs.py, one HiGHS `linprog` per facet and reference "
              "(expanded set, then certificate), verdicts only",
              "targets (case study): >= 50x faster than the baseline and < 50 ms"]
    return {"title": "Reachability labelling of the observed partition vs one HiGHS LP per facet",
            "unit": "s per labelling", "rows": rows,
            "verdict": {"equal": mismatched == 0, "facets_compared": compared, "mismatches": mismatched,
                        "closest_lp_t_min_to_threshold": closest},
            "notes": notes}


@benchmark("ssp_stormpy")
def bench_ssp_stormpy(args) -> dict:
    from blind_planner.planning.ssp import solve_ssp
    from blind_planner.tools.ssp_benchmark import grid_mdp, random_mdp, stormpy_solve

    rows, notes, gap, same_inf = [], [], 0.0, True
    for n in (1000, 10_000, 100_000):
        side = int(round(np.sqrt(n)))
        for case, (mdp, goals) in ((f"random, {n} states", random_mdp(n, 0)),
                                   (f"grid {side}x{side}, {side * side} states", grid_mdp(side, 0))):
            t_ours, t_storm, t_build = [], [], []
            for _ in range(args.repeats):
                sol, dt = _timed(solve_ssp, mdp, goals)
                vals, _, tb, tc = stormpy_solve(mdp, goals)
                t_ours.append(dt)
                t_storm.append(tc)
                t_build.append(tb)
                fin = np.isfinite(vals)
                same_inf &= bool(np.array_equal(fin, np.isfinite(sol.values)))
                if fin.any():
                    gap = max(gap, float(np.max(np.abs(vals[fin] - sol.values[fin]))))
            o, s = stats(t_ours), stats(t_storm)
            rows.append({"case": case, "unit": "ms", "ours": o, "baseline": s, "ratio": s["median"] / o["median"]})
            notes.append(f"{case}: {mdp.n_choices} choices; stormpy model built from ours in "
                         f"{np.median(t_build) * 1e3:.0f} ms (not counted)")
    notes += ["ours: `planning.ssp.solve_ssp` (Gauss-Seidel, tol 1e-9) from its MDP; baseline: stormpy "
              "`Rmin=? [F \"goal\"]`, sound value iteration at absolute precision 1e-10 "
              "(tools/ssp_benchmark.stormpy_solve), model checking only",
              "equal: the same states without a proper policy (infinite values) and values within 1e-6 "
              "(test/test_ssp_stormpy.py); target: within 2x of stormpy (ratio >= 0.5) at 10^5 states"]
    return {"title": "SSP solve vs stormpy (random and grid MDPs of tools/ssp_benchmark.py, seed 0)",
            "unit": "s per solve", "rows": rows,
            "verdict": {"equal": bool(same_inf and gap <= 1e-6), "same_improper_states": bool(same_inf),
                        "max_value_gap": gap},
            "notes": notes}


#: ROS runs and messaging-floor runs of this process (the memory and step-latency benchmarks share them).
_ROS_RUNS: list[dict] = []
#: Round trips the messaging floor times per run.
FLOOR_STEPS = 500


def _sampled_run(argv: list[str], tmp: Path, name: str):
    from blind_planner.tools.process_tree import run_sampled

    log = tmp / f"{name}.log"
    got = run_sampled(argv, cwd=ROOT, timeout_s=900.0, log_path=log)
    if got.returncode != 0 or got.timed_out:
        tail = log.read_text(errors="replace").splitlines()[-20:] if log.exists() else []
        raise RuntimeError(f"{' '.join(argv)}: exit {got.returncode}{' (timed out)' if got.timed_out else ''}; "
                           + "\n".join(tail))
    return got


def _ros_runs(args) -> list[dict]:
    """``--ros-runs`` pairs of (a lockstep ROS run of config/ci_small.yaml as ``blind-planner run`` makes it,
    bag recording on; then the messaging floor), each under the process-tree memory sampler; cached."""
    import sys
    import tempfile

    while len(_ROS_RUNS) < max(1, args.ros_runs):
        with tempfile.TemporaryDirectory(prefix="bench_ros_") as tmp:
            tmp = Path(tmp)
            run_dir = tmp / "run"
            ros = _sampled_run([sys.executable, "-m", "blind_planner.cli", "run", "--scenario",
                                str(ROOT / "config" / "ci_small.yaml"), "--out", str(run_dir), "--no-progress"],
                               tmp, "run")
            metrics = json.loads((run_dir / "metrics.json").read_text())
            run_json = json.loads((run_dir / "run.json").read_text())
            names = {info["pid"]: name for name, info in run_json["nodes"].items()}
            names[run_json["pid"]] = "orchestrator"
            floor_json = tmp / "floor.json"
            floor = _sampled_run([sys.executable, "-m", "blind_planner.tools.messaging_floor", "--steps",
                                  str(FLOOR_STEPS), "--json", str(floor_json)], tmp, "floor")
            fl = json.loads(floor_json.read_text())
            relay_of = {pid: name for name, pid in fl["pids"].items()}
        _ROS_RUNS.append({
            "result": metrics["result"], "steps": int(metrics["steps"]), "wall_time_s": float(metrics["wall_time_s"]),
            "total_wall_s": float(metrics.get("total_wall_s") or ros.wall_s),
            "controller_latency": metrics.get("controller_latency") or {},
            "step_latency": metrics.get("step_latency") or {},
            "peak_rss_sum_kib": ros.peak_rss_sum_kib, "hwm_sum_kib": ros.hwm_sum_kib,
            "hwm_kib": {names.get(p.pid, p.name): p.hwm_kib for p in ros.processes.values()},
            "floor_round_trip_s": fl["round_trip_s"], "floor_peak_rss_sum_kib": floor.peak_rss_sum_kib,
            "floor_hwm_sum_kib": floor.hwm_sum_kib,
            "floor_hwm_kib": {relay_of.get(p.pid, "launcher"): p.hwm_kib for p in floor.processes.values()},
        })
    return _ROS_RUNS[:max(1, args.ros_runs)]


@benchmark("ros_memory")
def bench_ros_memory(args) -> dict:
    runs = _ros_runs(args)
    mib = 1.0 / 1024.0
    rows = []
    for case, key in (("sampled peak of the summed VmRSS (MiB)", "peak_rss_sum_kib"),
                      ("sum of every process's own peak, VmHWM (MiB)", "hwm_sum_kib")):
        o = stats([r[key] * mib for r in runs])
        b = stats([r["floor_" + key] * mib for r in runs])
        rows.append({"case": case, "unit": "", "ours": o, "baseline": b, "ratio": o["median"] / b["median"],
                     "ratio_kind": "ours / floor"})
    per = {}
    for r in runs:
        for name, kib in r["hwm_kib"].items():
            per.setdefault(name, []).append(kib * mib)
    breakdown = ", ".join(f"{k} {np.median(v):.0f}" for k, v in sorted(per.items()))
    floor_per = {}
    for r in runs:
        for name, kib in r["floor_hwm_kib"].items():
            floor_per.setdefault(name, []).append(kib * mib)
    worst = max(r["hwm_sum_kib"] for r in runs) * mib
    return {"title": "Peak resident memory of a lockstep ROS run (config/ci_small.yaml, all processes)",
            "unit": "MiB", "rows": rows,
            "verdict": {"equal": all(r["result"] == "succeeded" for r in runs), "label": "Runs succeeded",
                        "runs": len(runs), "under_1_GiB": bool(worst < 1024.0), "worst_hwm_sum_MiB": worst},
            "notes": ["ours: `python -m blind_planner.cli run --scenario config/ci_small.yaml --no-progress` (bag "
                      "recording on), its process tree sampled every 50 ms from /proc (tools/process_tree.py); "
                      "baseline: the messaging floor's tree (tools/messaging_floor.py: a launcher without rclpy and "
                      "five bare rclpy relays), the least six such processes take",
                      f"per process, median VmHWM (MiB): {breakdown}",
                      "floor per process (MiB): " + ", ".join(f"{k} {np.median(v):.0f}"
                                                              for k, v in sorted(floor_per.items())),
                      "target: < 1 GiB in total (the VmHWM sum bounds the simultaneous peak from above)"]}


@benchmark("ros_step_latency")
def bench_ros_step_latency(args) -> dict:
    runs = _ros_runs(args)
    o = stats([r["wall_time_s"] / r["steps"] for r in runs])
    b = stats([t for r in runs for t in r["floor_round_trip_s"]])
    lat = [r["controller_latency"] for r in runs if r["controller_latency"]]
    notes = [f"ours: wall time from the first to the last step / steps of a lockstep run of config/ci_small.yaml "
             f"(one sample per run, {len(runs)} runs, {runs[0]['steps']} steps each; start-up excluded, "
             f"{np.median([r['total_wall_s'] for r in runs]):.1f} s in all per run); baseline: one round trip of "
             f"the messaging floor (tools/messaging_floor.py, {FLOOR_STEPS} per run after 20 untimed): "
             "PoseStamped, three String ticks and a TwistStamped through five rclpy processes on localhost UDP",
             "target: within 3x of the floor (ratio <= 3)"]
    if lat:
        p50, p99 = (np.median([x[k] for x in lat]) for k in ("p50_ms", "p99_ms"))
        notes.append("controller's own per-step time (metrics.json controller_latency), median over runs: "
                     f"p50 {p50:.1f} ms, p99 {p99:.1f} ms")
    rows = [{"case": "per step", "unit": "ms", "ours": o, "baseline": b, "ratio": o["median"] / b["median"],
             "ratio_kind": "ours / floor"}]
    # per node: its median per-step time (metrics.json step_latency p50, s) against one hop of the floor
    hop = stats([t / 5.0 for r in runs for t in r["floor_round_trip_s"]])
    for node in ("identification", "ssp_planner", "controller"):
        p50 = [r["step_latency"][node]["p50_ms"] * 1e-3 for r in runs
               if (r.get("step_latency") or {}).get(node, {}).get("p50_ms") is not None]
        if p50:
            ours = stats(p50)
            rows.append({"case": f"{node}, median per-step time vs one hop", "unit": "ms", "ours": ours,
                         "baseline": hop, "ratio": ours["median"] / hop["median"], "ratio_kind": "ours / floor"})
    notes.append("per node: the median of each run's p50 per-step time of the node (its compute and publishing, "
                 "metrics.json step_latency) against one hop of the floor (its round trip / 5)")
    return {"title": "Wall time per lockstep step (ROS, config/ci_small.yaml) vs the messaging floor",
            "unit": "s per step",
            "rows": rows,
            "verdict": {"equal": all(r["result"] == "succeeded" for r in runs), "label": "Runs succeeded",
                        "runs": len(runs)},
            "notes": notes}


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
             f"{env['load_average']}), `make bench` (`--repeats {results['repeats']}`); a table measured in an "
             "earlier run (`--only`) gives its own date. Median (10th–90th percentile); ratio = baseline median / "
             "ours (real-time factor, and rows marked *ours / floor*: ours / baseline).", ""]
    for name, r in results["benchmarks"].items():
        when = r.get("measured")
        when = (f" — measured {when['date']}, load average {when['load_average']}, `--repeats {when['repeats']}`"
                if when and when["date"] != results["date"] else "")
        lines += [f"**{r['title']}** (`{name}`){when}", "", "| case | ours | baseline | ratio |",
                  "|---|---|---|---|"]
        for row in r["rows"]:
            unit = row.get("unit", "ms")
            kind = f" ({row['ratio_kind']})" if row.get("ratio_kind") else ""
            lines.append(f"| {row['case']} | {_fmt(row['ours'], unit)} | {_fmt(row['baseline'], unit)} | "
                         f"{row['ratio']:.1f}x{kind} |")
        v = r["verdict"]
        detail = ", ".join(f"{k} = {v[k]:.3g}" if isinstance(v[k], float) else f"{k} = {v[k]}"
                           for k in v if k not in ("equal", "label"))
        lines += ["", f"{v.get('label', 'Equal answers')}: **{'yes' if v['equal'] else 'NO'}** ({detail})."]
        lines += [f"- {n}" for n in r.get("notes", [])] + [""]
    return "\n".join(lines).rstrip() + "\n"


def merged_with_previous(results: dict, json_path: Path = RESULTS) -> dict:
    """``results`` plus the benchmarks of the previous ``json_path`` this run did not measure (``--only``,
    ``--skip``), each stamped with the date, load and repeats it was measured at; in registration order."""
    try:
        old = json.loads(json_path.read_text())
    except (OSError, ValueError):
        return results
    merged = {}
    for name in list(BENCHMARKS) + [n for n in old.get("benchmarks", {}) if n not in BENCHMARKS]:
        if name in results["benchmarks"]:
            merged[name] = results["benchmarks"][name]
        elif name in old.get("benchmarks", {}):
            r = old["benchmarks"][name]
            r.setdefault("measured", {"date": old.get("date"), "repeats": old.get("repeats"),
                                      "load_average": old.get("environment", {}).get("load_average")})
            merged[name] = r
    return {**results, "benchmarks": merged}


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
    ap.add_argument("--skip", nargs="+", choices=sorted(BENCHMARKS), default=[],
                    help="leave these out (e.g. ros_memory ros_step_latency: they start ROS processes)")
    ap.add_argument("--ros-runs", type=int, default=2,
                    help="lockstep ROS runs of config/ci_small.yaml, each with a messaging-floor run (default 2)")
    ap.add_argument("--quick", action="store_true", help="one pass, no SLSQP")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument("--render-only", action="store_true", help="re-render docs/PERFORMANCE.md from bench/results.json")
    args = ap.parse_args(argv)
    if args.render_only:
        write_outputs(json.loads(RESULTS.read_text()))
        return 0
    if args.quick:
        args.repeats = 1
        args.ros_runs = 1
    import os

    results = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "repeats": args.repeats,
               "environment": {"machine": platform.platform(), "python": platform.python_version(),
                               "cpus": os.cpu_count(), "load_average": [round(x, 2) for x in os.getloadavg()]},
               "benchmarks": {}}
    for name in args.only or [b for b in BENCHMARKS if b not in args.skip]:
        print(f"== {name}", flush=True)
        results["benchmarks"][name] = BENCHMARKS[name](args)
        results["benchmarks"][name]["measured"] = {"date": results["date"], "repeats": args.repeats,
                                                   "load_average": [round(x, 2) for x in os.getloadavg()]}
    if not args.no_write:
        results = merged_with_previous(results)
    print(render_markdown(results))
    if not args.no_write:
        write_outputs(results)
        print(f"wrote {RESULTS} and {PERFORMANCE_MD}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
