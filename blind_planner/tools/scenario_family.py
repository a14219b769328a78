"""A seeded family of random scenarios for one dynamics, screened by the oracle and flown in process.

``python -m blind_planner.tools.scenario_family --base config/case_study.yaml --count N --seed S --out DIR
[--lambdas 1 300] [--jobs 1] [--set KEY=VALUE ...] [--partition initial|finest] [--cells N] [--lp-cells N]
[--only ID ...]
[--folders]`` (``--out DIR --summary-only`` recomputes the summary of an existing table; ``--only 000 013`` flies
only those scenarios of the family, ``--folders`` writes a run folder per run under ``DIR/runs/``;
docs/ARCHITECTURE.md §7.5; issue 11 item 6):

1. **Generation** (:func:`generate_family`, seeded, deterministic). Every scenario keeps the base
   scenario's dynamics and constants and draws a start (anywhere in the workspace down to
   :data:`START_MARGIN` from the walls), a target (:data:`TARGET_MARGIN` from the walls, at least
   :data:`MIN_SEPARATION` from the start) and one axis-aligned blind box on or near the segment
   between them (its centre at a fraction :data:`BOX_ALONG` of the way, moved up to
   :data:`BOX_OFFSET` across it; side lengths whole multiples of ``partition.h_min`` from
   :data:`BOX_CELLS`, snapped to that grid and kept :data:`BOX_MARGIN` from the walls; start and
   target at least ``h_min`` from it). Slots alternate between routes *against* and *with* the mean
   drift of the true ``f`` over the workspace (sign of ``(target - start) . mean f``).
2. **Screening** by the evaluation oracle (:mod:`blind_planner.tools.oracle`, from the true dynamics;
   never seen by the planner): a candidate is kept only if its start is learnable (the drift alone over
   the first ``m`` control periods, which no method that does not know ``g`` can be sure to oppose,
   keeps the robot in the workspace: :func:`~blind_planner.tools.oracle.start_learnability`), the tile
   abstraction admits a path under the true models and the continuous minimum-time bound is finite;
   otherwise the slot draws again.
3. **Runs**: :func:`blind_planner.run.in_process.run_closed_loop` for every scenario and every lambda
   (``--jobs`` processes; 1 runs in this process), one row each in ``DIR/family.csv`` written as the runs
   end, and a summary (success rate per lambda, failure reasons, median ratio of traversal time to the
   oracle bound) printed and written to ``DIR/family.json``, with two lambdas also how the route changes
   between them (:func:`lambda_comparison`: blind time and traversal time per scenario).
   ``DIR/scenarios.json`` holds the generated scenarios with their oracle figures as soon as they are known.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import statistics
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from blind_planner.errors import ConfigError
from blind_planner.geometry.boxes import Box
from blind_planner.models.true_dynamics import ControlAffineDynamics
from blind_planner.run.recording import write_json_atomic
from blind_planner.scenario.config import Scenario, apply_overrides, read_yaml
from blind_planner.tools.oracle import (
    DEFAULT_CELLS,
    DEFAULT_LP_CELLS,
    PARTITIONS,
    certify_true_tiles,
    scenario_partition,
    start_learnability,
    tile_path,
    time_bracket,
)

#: Closest a start may be to a wall (m): starts "anywhere, including near the walls".
START_MARGIN = 0.25
#: Closest a target may be to a wall (m).
TARGET_MARGIN = 0.5
#: Least start-target distance (m), so a blind box fits between them.
MIN_SEPARATION = 4.0
#: Where along the start-target segment the blind box's centre is drawn (fraction of the way).
BOX_ALONG = (0.3, 0.7)
#: Largest offset (m) of the blind box's centre across the segment ("on or near" it).
BOX_OFFSET = 1.0
#: Side lengths of the blind box in multiples of ``partition.h_min`` (inclusive range).
BOX_CELLS = (1, 3)
#: Closest the blind box may be to a wall (m).
BOX_MARGIN = 1.0
#: Candidate draws per slot before the generation gives up.
MAX_ATTEMPTS = 400
DIRECTIONS = ("against", "with")
CSV_COLUMNS = ("scenario_id", "direction", "start", "target", "blind_box", "lambda", "result", "failure_reason",
               "traversal_time_s", "blind_time_s", "blind_tiles_entered", "unintended_transitions",
               "oracle_time_bound_s", "ratio", "oracle_path_time_bound_s", "sim_time_s", "wall_time_s",
               "oracle_achievable_s", "ratio_achievable")
#: Numeric columns of family.csv (read back as floats).
NUMERIC_COLUMNS = ("lambda", "traversal_time_s", "blind_time_s", "blind_tiles_entered", "unintended_transitions",
                   "oracle_time_bound_s", "ratio", "oracle_path_time_bound_s", "sim_time_s", "wall_time_s",
                   "oracle_achievable_s", "ratio_achievable")


@dataclass(frozen=True)
class FamilyScenario:
    """One generated, oracle-feasible scenario (``raw``: the scenario mapping before validation)."""

    scenario_id: str
    direction: str
    start: list[float]
    target: list[float]
    blind_box: list[list[float]]
    oracle_time_bound_s: float
    oracle_path_time_bound_s: float
    attempts: int
    raw: dict
    #: an achievable time under the true dynamics (tools.oracle.achievable_time): the minimum time lies
    #: between the bound and this
    oracle_achievable_s: float = math.inf


def mean_drift(scenario: Scenario, points_per_axis: int = 33) -> np.ndarray:
    """Mean of the true ``f`` over a grid of the workspace (generation only: it labels directions)."""
    ws = scenario.workspace
    axes = [np.linspace(lo, hi, points_per_axis) for lo, hi in zip(ws.lo, ws.hi)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, ws.n)
    return np.mean(scenario.dynamics().f(X), axis=0)


def _draw(rng: np.random.Generator, ws: Box, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One candidate ``(start, target, box lo, box hi)`` (not yet checked against the walls or the oracle)."""
    start = rng.uniform(ws.lo + START_MARGIN, ws.hi - START_MARGIN)
    target = rng.uniform(ws.lo + TARGET_MARGIN, ws.hi - TARGET_MARGIN)
    seg = target - start
    along = rng.uniform(*BOX_ALONG)
    across = rng.normal(size=ws.n)
    length = float(np.linalg.norm(seg))
    if length > 0:
        across -= (across @ seg) / length**2 * seg
    norm = float(np.linalg.norm(across))
    across = across / norm if norm > 0 else across
    centre = start + along * seg + rng.uniform(-BOX_OFFSET, BOX_OFFSET) * across
    size = h * rng.integers(BOX_CELLS[0], BOX_CELLS[1] + 1, size=ws.n)
    lo = ws.lo + h * np.round((centre - size / 2 - ws.lo) / h)
    return start, target, lo, lo + size


def _candidate_problem(ws: Box, h: float, start, target, lo, hi, direction: str, drift: np.ndarray) -> str | None:
    """Why a drawn candidate is refused before the oracle (None: keep it)."""
    if np.linalg.norm(target - start) < MIN_SEPARATION:
        return "separation"
    if np.any(lo < ws.lo + BOX_MARGIN - 1e-9) or np.any(hi > ws.hi - BOX_MARGIN + 1e-9):
        return "box_at_wall"
    grown = Box(lo - h, hi + h)
    if grown.contains(start) or grown.contains(target):
        return "box_on_endpoint"
    against = float((target - start) @ drift) < 0
    if against != (direction == "against"):
        return "direction"
    return None


def _rounded(v) -> list:
    return np.round(np.asarray(v, dtype=float), 3).tolist()


def oracle_figures(scenario: Scenario, partition: str = "initial", cells: int = DEFAULT_CELLS,
                   dynamics: ControlAffineDynamics | None = None) -> dict:
    """The screening answer of the oracle: its tile path and, only for a feasible path, its minimum-time
    lower bound from the cheap potentials (no programme: :func:`time_figures` adds it and the achievable
    time for the kept scenarios). ``dynamics``: the scenario's true dynamics, if already compiled (built
    from the scenario otherwise)."""
    dyn = scenario.dynamics() if dynamics is None else dynamics
    part = scenario_partition(scenario, partition)
    cert = certify_true_tiles(scenario, part, dyn)
    path = tile_path(cert, part.locate(scenario.start), part.locate(scenario.target))
    out = {"feasible": path.feasible, "path_time_bound_s": path.path_time_bound_s, "time_bound_s": math.inf}
    if path.feasible:
        out["time_bound_s"] = time_bracket(scenario, dyn, cells, lp_cells=0, achievable=False)[0].lower_bound_s
    return out


def time_figures(raw: dict, cells: int = DEFAULT_CELLS, lp_cells: int = DEFAULT_LP_CELLS,
                 dynamics: ControlAffineDynamics | None = None) -> tuple[float, float]:
    """(lower bound, achievable time) of the oracle for the scenario mapping ``raw`` (s), the programme's
    potential (``lp_cells``) included: :func:`blind_planner.tools.oracle.time_bracket`."""
    scenario = Scenario.from_dict(raw)
    tb, reach = time_bracket(scenario, scenario.dynamics() if dynamics is None else dynamics, cells,
                             lp_cells=lp_cells)
    return float(tb.lower_bound_s), float(reach)


def _time_figures_job(args: tuple) -> tuple[float, float]:
    """:func:`time_figures` in a worker process (the dynamics compiled there)."""
    return time_figures(*args)


def generate_family(base_raw: dict, count: int, seed: int, partition: str = "initial",
                    cells: int = DEFAULT_CELLS, max_attempts: int = MAX_ATTEMPTS,
                    on_scenario=None, lp_cells: int = DEFAULT_LP_CELLS,
                    jobs: int = 1) -> tuple[list[FamilyScenario], dict]:
    """``count`` oracle-feasible scenarios for the base scenario's dynamics, from ``seed``; and the counts
    of refused candidates by reason. Slot ``i`` wants direction ``DIRECTIONS[i % 2]``; raises
    :class:`RuntimeError` if a slot finds none in ``max_attempts`` draws.

    Candidates are screened with the tile path and the cheap potentials (a certified tile path implies a
    trajectory, so the programme's bound of a kept candidate is finite too); the kept ones then get the
    full time figures (:func:`time_figures`: the programme's potential and the achievable time), in
    ``jobs`` processes. ``on_scenario`` is called per member once they have them."""
    base = Scenario.from_dict(copy.deepcopy(base_raw))
    ws = base.workspace
    h = float(base["partition.h_min"])
    drift = mean_drift(base)
    dyn = base.dynamics()   # every candidate keeps the base's dynamics: compiled once
    rng = np.random.default_rng(seed)
    refused: Counter = Counter()
    family: list[FamilyScenario] = []
    name = str(base_raw.get("name", "scenario"))
    for i in range(count):
        direction = DIRECTIONS[i % 2]
        for attempt in range(1, max_attempts + 1):
            start, target, lo, hi = _draw(rng, ws, h)
            start, target, lo, hi = (np.round(v, 3) for v in (start, target, lo, hi))
            why = _candidate_problem(ws, h, start, target, lo, hi, direction, drift)
            if why is not None:
                refused[why] += 1
                continue
            raw = copy.deepcopy(base_raw)
            box = [[float(a), float(b)] for a, b in zip(lo, hi)]
            raw.update(name=f"{name}_family_s{seed}_{i:03d}", start=_rounded(start), target=_rounded(target),
                       blind_regions=[box])
            raw.pop("goal_changes", None)
            try:
                scenario = Scenario.from_dict(raw)
            except ConfigError:
                refused["invalid"] += 1
                continue
            if not start_learnability(dyn, ws, scenario.start, float(scenario["control.rate_hz"])).learnable:
                refused["unlearnable_start"] += 1
                continue
            fig = oracle_figures(scenario, partition, cells, dyn)
            if not fig["feasible"] or not math.isfinite(fig["time_bound_s"]):
                refused["oracle_infeasible"] += 1
                continue
            family.append(FamilyScenario(f"{i:03d}", direction, raw["start"], raw["target"], box,
                                         float(fig["time_bound_s"]), float(fig["path_time_bound_s"]), attempt, raw))
            break
        else:
            raise RuntimeError(f"slot {i} ({direction} the drift): no oracle-feasible scenario in "
                               f"{max_attempts} draws")
    args = [(m.raw, cells, lp_cells) for m in family]
    if jobs > 1 and len(family) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            figures = list(pool.map(_time_figures_job, args))
    else:
        figures = [time_figures(*a, dynamics=dyn) for a in args]
    family = [replace(m, oracle_time_bound_s=lb, oracle_achievable_s=reach) for m, (lb, reach) in zip(family, figures)]
    for member in family:
        if on_scenario is not None:
            on_scenario(member)
    return family, dict(sorted(refused.items()))


def _run_one(raw: dict, lam: float, folder: str | None = None) -> dict:
    """One closed loop (``risk.lambda = lam``); the metrics the table needs and the wall time. With ``folder``
    the run writes a run folder there (``run.in_process.run_to_folder``: trajectory, events, views, report)."""
    from blind_planner.run.in_process import run_closed_loop, run_to_folder  # loaded in the worker, not at import

    wall0 = time.perf_counter()
    scenario = Scenario.from_dict(raw, [f"risk.lambda={lam!r}"])
    m = run_to_folder(scenario, folder).metrics if folder is not None else run_closed_loop(scenario).metrics
    return {"result": m["result"], "failure_reason": m["failure_reason"], "traversal_time_s": m["traversal_time_s"],
            "blind_time_s": m.get("blind_time_s"), "blind_tiles_entered": m.get("blind_tiles_entered"),
            "unintended_transitions": m.get("unintended_transitions"),
            "sim_time_s": m.get("sim_time_s"), "wall_time_s": round(time.perf_counter() - wall0, 2)}


def table_row(member: FamilyScenario, lam: float, run: dict) -> dict:
    """One family.csv row; ``ratio`` = traversal time / oracle bound, ``ratio_achievable`` = traversal time /
    the oracle's achievable time (successes only; the minimum time lies between the two)."""
    trav = run["traversal_time_s"]
    ratio = None if trav is None or member.oracle_time_bound_s <= 0 else trav / member.oracle_time_bound_s
    reach = member.oracle_achievable_s
    ratio_reach = None if trav is None or not 0 < reach < math.inf else trav / reach
    return {"scenario_id": member.scenario_id, "direction": member.direction, "start": json.dumps(member.start),
            "target": json.dumps(member.target), "blind_box": json.dumps(member.blind_box), "lambda": lam,
            "result": run["result"], "failure_reason": run["failure_reason"] or "", "traversal_time_s": trav,
            "blind_time_s": run.get("blind_time_s"), "blind_tiles_entered": run.get("blind_tiles_entered"),
            "unintended_transitions": run.get("unintended_transitions"),
            "oracle_time_bound_s": round(member.oracle_time_bound_s, 4),
            "ratio": None if ratio is None else round(ratio, 3),
            "oracle_path_time_bound_s": round(member.oracle_path_time_bound_s, 4),
            "sim_time_s": run["sim_time_s"], "wall_time_s": run["wall_time_s"],
            "oracle_achievable_s": round(reach, 4) if math.isfinite(reach) else None,
            "ratio_achievable": None if ratio_reach is None else round(ratio_reach, 3)}


def summarize(rows: list[dict], lambdas: list[float]) -> dict:
    """Per lambda: runs, successes, success rate, failure reasons (result: reason), median traversal time
    and median ratio to the oracle bound over the successes; the same split by direction. With two
    lambdas or more also ``lambda_comparison`` of the smallest and the largest."""
    out = {}
    for lam in lambdas:
        mine = [r for r in rows if float(r["lambda"]) == float(lam)]
        ok = [r for r in mine if r["result"] == "succeeded"]
        ratios = [float(r["ratio"]) for r in ok if r["ratio"] not in (None, "")]
        times = [float(r["traversal_time_s"]) for r in ok]
        by_dir = {}
        for d in DIRECTIONS:
            sub = [r for r in mine if r["direction"] == d]
            sub_ok = [r for r in sub if r["result"] == "succeeded"]
            by_dir[d] = {"runs": len(sub), "successes": len(sub_ok),
                         "median_ratio": _median([float(r["ratio"]) for r in sub_ok if r["ratio"] not in (None, "")])}
        out[f"{float(lam):g}"] = {
            "runs": len(mine), "successes": len(ok), "success_rate": len(ok) / len(mine) if mine else None,
            "failures": dict(sorted(Counter(r["result"] for r in mine if r["result"] != "succeeded").items())),
            "failure_reasons": {r["scenario_id"]: f"{r['result']}: {r['failure_reason']}" for r in mine
                                if r["result"] != "succeeded"},
            "median_traversal_time_s": _median(times), "median_ratio": _median(ratios),
            "max_ratio": max(ratios) if ratios else None,
            "median_ratio_achievable": _median([float(r["ratio_achievable"]) for r in ok
                                                if r.get("ratio_achievable") not in (None, "")]),
            "by_direction": by_dir}
    if len(lambdas) >= 2:
        out["lambda_comparison"] = lambda_comparison(rows, float(min(lambdas)), float(max(lambdas)))
    return out


def lambda_comparison(rows: list[dict], low: float, high: float) -> dict:
    """How the route changes from ``risk.lambda = low`` to ``high`` per scenario (issue 14 item 6).

    Over the scenarios flown at both lambdas and successful at both: ``flip`` (``low`` enters the blind
    region, ``high`` does not and takes longer: the paper's trade), ``less_blind_slower`` (``high`` spends
    less time blind and takes longer, but still enters), ``same`` (equal blind time and traversal time),
    ``other`` (any other change: e.g. ``high`` more blind or faster); and the scenarios where only one
    lambda succeeded. Each class lists its scenario ids with ``(blind s, traversal s)`` at ``low``, ``high``.
    """
    by_id: dict[str, dict[float, dict]] = {}
    for r in rows:
        by_id.setdefault(r["scenario_id"], {})[float(r["lambda"])] = r
    out: dict[str, dict] = {k: {} for k in ("flip", "less_blind_slower", "same", "other", "one_failed")}
    for sid, runs in sorted(by_id.items()):
        if low not in runs or high not in runs:
            continue
        a, b = runs[low], runs[high]
        if (a["result"] == "succeeded") != (b["result"] == "succeeded"):
            out["one_failed"][sid] = {f"{low:g}": a["result"], f"{high:g}": b["result"]}
            continue
        if a["result"] != "succeeded":
            continue
        blind_a, blind_b = float(a["blind_time_s"] or 0.0), float(b["blind_time_s"] or 0.0)
        trav_a, trav_b = float(a["traversal_time_s"]), float(b["traversal_time_s"])
        if blind_a == blind_b and trav_a == trav_b:
            kind = "same"
        elif blind_a > 0 and blind_b == 0 and trav_b > trav_a:
            kind = "flip"
        elif blind_b < blind_a and trav_b > trav_a:
            kind = "less_blind_slower"
        else:
            kind = "other"
        out[kind][sid] = {f"{low:g}": [blind_a, trav_a], f"{high:g}": [blind_b, trav_b]}
    return {"low": low, "high": high, "counts": {k: len(v) for k, v in out.items()}, **out}


def _median(values: list[float]) -> float | None:
    return float(statistics.median(values)) if values else None


def format_summary(summary: dict) -> str:
    """The stdout table of :func:`summarize`."""
    lines = []
    for lam, s in summary.items():
        if lam == "lambda_comparison":
            lines.append(f"lambda {s['low']:g} -> {s['high']:g} (scenarios successful at both): "
                         + ", ".join(f"{k} {n}" for k, n in s["counts"].items())
                         + "".join(f"; {k}: {', '.join(s[k])}" for k in ("flip", "less_blind_slower") if s[k]))
            continue
        rate = "n/a" if s["success_rate"] is None else f"{100 * s['success_rate']:.0f} %"
        med = "n/a" if s["median_ratio"] is None else f"{s['median_ratio']:.2f}"
        reach = s.get("median_ratio_achievable")
        lines.append(f"lambda {lam}: {s['successes']}/{s['runs']} succeeded ({rate}), median traversal / oracle "
                     f"bound {med}, / achievable time {'n/a' if reach is None else f'{reach:.2f}'} (median "
                     f"traversal {s['median_traversal_time_s']} s)")
        for d, sd in s["by_direction"].items():
            lines.append(f"  {d} the drift: {sd['successes']}/{sd['runs']}, median ratio {sd['median_ratio']}")
        for result, n in s["failures"].items():
            lines.append(f"  {n} x {result}")
        for sid, reason in s["failure_reasons"].items():
            lines.append(f"    scenario {sid}: {reason}")
    return "\n".join(lines)


def run_folder(out_dir: Path, member: FamilyScenario, lam: float) -> str:
    """``DIR/runs/<scenario id>_lam<lambda>``: the run folder of ``--folders``."""
    return str(out_dir / "runs" / f"{member.scenario_id}_lam{float(lam):g}")


def run_family(family: list[FamilyScenario], lambdas: list[float], out_dir: Path, jobs: int = 1,
               log=None, folders: bool = False) -> list[dict]:
    """Fly every scenario for every lambda; family.csv gets each row as it ends (in job order). ``folders``:
    every run also writes its run folder (:func:`run_folder`)."""
    jobs_list = [(m, float(lam)) for m in family for lam in lambdas]
    rows: list[dict] = []
    with (out_dir / "family.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        fh.flush()

        def record(member: FamilyScenario, lam: float, run: dict) -> None:
            row = table_row(member, lam, run)
            rows.append(row)
            writer.writerow(row)
            fh.flush()
            if log is not None:
                log(f"[{len(rows)}/{len(jobs_list)}] {member.scenario_id} ({member.direction}) lambda {lam:g}: "
                    f"{row['result']} {row['failure_reason']} t={row['traversal_time_s']} ratio={row['ratio']} "
                    f"(wall {row['wall_time_s']} s)")

        def where(member: FamilyScenario, lam: float) -> str | None:
            return run_folder(out_dir, member, lam) if folders else None

        if jobs <= 1:
            for member, lam in jobs_list:
                record(member, lam, _run_one(member.raw, lam, where(member, lam)))
        else:
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                futures = [pool.submit(_run_one, m.raw, lam, where(m, lam)) for m, lam in jobs_list]
                for (member, lam), fut in zip(jobs_list, futures):
                    record(member, lam, fut.result())
    return rows


def read_rows(path: Path) -> list[dict]:
    """family.csv back as rows (numbers as floats, empty cells as None)."""
    def num(v: str):
        return None if v == "" else float(v)

    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for key in NUMERIC_COLUMNS:
            r[key] = num(r.get(key, ""))   # a table written before a column existed reads it as None
    return rows


def resummarize(out: Path) -> dict:
    """Recompute the summary of ``out/family.csv`` (e.g. of a family stopped early) into family.json."""
    rows = read_rows(out / "family.csv")
    lambdas = list(dict.fromkeys(r["lambda"] for r in rows))
    path = out / "family.json"
    doc = json.loads(path.read_text()) if path.exists() else {}
    doc.update(summary=summarize(rows, lambdas), runs_in_table=len(rows))
    write_json_atomic(path, doc)
    return doc["summary"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m blind_planner.tools.scenario_family",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--base", metavar="FILE", help="base scenario YAML (its dynamics and constants)")
    ap.add_argument("--count", type=int, help="oracle-feasible scenarios to generate")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--lambdas", type=float, nargs="+", default=[1.0, 300.0])
    ap.add_argument("--jobs", type=int, default=1, help="closed-loop worker processes (1: in this process)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                    help="override one base-scenario value (YAML syntax); repeatable")
    ap.add_argument("--partition", choices=PARTITIONS, default="initial", help="the oracle's partition")
    ap.add_argument("--cells", type=int, default=DEFAULT_CELLS, help="the oracle's time-bound grid")
    ap.add_argument("--lp-cells", type=int, default=DEFAULT_LP_CELLS,
                    help="the grid of the oracle's linear-programme potential (0: skip it; about 7 s a kept "
                         "scenario on the case study)")
    ap.add_argument("--summary-only", action="store_true",
                    help="only recompute the summary of DIR/family.csv (e.g. of a family stopped early)")
    ap.add_argument("--only", nargs="+", default=None, metavar="ID",
                    help="fly only these scenario ids of the generated family (e.g. 000 013); the family is "
                         "generated in full, so the ids name the same scenarios")
    ap.add_argument("--folders", action="store_true",
                    help="write a run folder per run, DIR/runs/<id>_lam<lambda> (trajectory, events, views, report)")
    args = ap.parse_args(argv)
    if args.summary_only:
        print(format_summary(resummarize(Path(args.out))))
        return 0
    if args.base is None or args.count is None:
        ap.error("--base and --count are required (unless --summary-only)")
    if args.count < 1 or args.jobs < 1:
        print("error: --count and --jobs must be at least 1", file=sys.stderr)
        return 2
    if args.lp_cells < 0:
        print(f"error: --lp-cells must be >= 0, got {args.lp_cells}", file=sys.stderr)
        return 2
    try:
        base_raw = read_yaml(args.base)
        if not isinstance(base_raw, dict):
            raise ConfigError("", f"{args.base} is not a mapping")
        base_raw = apply_overrides(base_raw, args.overrides)
        Scenario.from_dict(copy.deepcopy(base_raw))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    wall0 = time.perf_counter()
    generated: list[dict] = []

    def on_scenario(member: FamilyScenario) -> None:
        generated.append({k: None if isinstance(v, float) and not math.isfinite(v) else v   # JSON has no inf
                          for k, v in asdict(member).items() if k != "raw"})
        write_json_atomic(out / "scenarios.json", generated)
        log(f"scenario {member.scenario_id} ({member.direction}, {member.attempts} draws): start {member.start} "
            f"target {member.target} box {member.blind_box} oracle bound {member.oracle_time_bound_s:.2f} s")

    family, refused = generate_family(base_raw, args.count, args.seed, args.partition, args.cells,
                                      on_scenario=on_scenario, lp_cells=args.lp_cells, jobs=args.jobs)
    gen_wall = time.perf_counter() - wall0
    if args.only is not None:
        unknown = sorted(set(args.only) - {m.scenario_id for m in family})
        if unknown:
            print(f"error: --only: no scenario {', '.join(unknown)} in a family of {len(family)}", file=sys.stderr)
            return 2
        family = [m for m in family if m.scenario_id in set(args.only)]
    rows = run_family(family, args.lambdas, out, args.jobs, log, folders=args.folders)
    summary = summarize(rows, args.lambdas)
    write_json_atomic(out / "family.json", {
        "base": str(args.base), "overrides": args.overrides, "count": args.count, "seed": args.seed,
        "lambdas": args.lambdas, "only": args.only, "oracle_partition": args.partition, "refused_candidates": refused,
        "generation_wall_s": round(gen_wall, 1), "wall_s": round(time.perf_counter() - wall0, 1),
        "summary": summary})
    print(format_summary(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
