"""Calibration of the blind-tile exit probabilities (issue 14 item 8; docs/ARCHITECTURE.md §4.7, §8).

Two sources of blind-tile traversals, each scored against the probability the planner gave the
intended exit facet k (ours: the rollout estimate of the entry facet's outcome, pooled only for an
unknown entry; the paper's: the volume ratio) and, for comparison, the paper's:

* closed loops: seeded in-process runs (:func:`~blind_planner.run.in_process.run_closed_loop`,
  identical to a ROS run) from several starts per scenario, lambda 1 and 300; every blind tile the
  true state crosses (:class:`BlindExitRecorder`), predicted by the blind action the policy plays
  for the facet it was entered through;
* single-tile replays: every admissible blind action and entry facet of every abstraction version
  those runs built (identified models only), its played schedule (the controller's: one leg,
  robust inputs with ``risk.schedule: robust``) replayed under the simulator's true dynamics
  (:func:`blind_planner.tools.blind_times.true_exit_time`) from K seeded random points of the
  entry facet, slow exits against the drift included.

The event is "the true state leaves the tile first through facet k" (the prediction sums the
outcomes of every tile across k). The true dynamics only referee the outcome; the planner never
sees them. Writes ``traversals.csv``, ``reliability.png``, ``calibration.json`` and ``report.md`` into
``--out``.

    python -m blind_planner.tools.calibration --out DIR [--scenarios FILE ...] [--seeds N]
        [--replays-per-action K] [--jobs J] [--quick] [--set KEY=VALUE ...]
    blind-planner calibrate (the same arguments)
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from functools import lru_cache
from pathlib import Path

import numpy as np

from blind_planner.abstraction.document import FAILURE, Abstraction, BlindAction, Policy
from blind_planner.blind.exit_probability import ENTRY_SPREAD
from blind_planner.blind.schedule import MAX_SCHEDULE_TIME_S, Leg, build_schedule, robust_legs
from blind_planner.cores.blind_route import blind_action_of
from blind_planner.errors import ConfigError
from blind_planner.geometry.boxes import Box, facet_axis_side
from blind_planner.run.in_process import run_closed_loop
from blind_planner.run.sweep import SEED_KEYS
from blind_planner.scenario.config import Scenario
from blind_planner.tools.blind_times import TIME_CAP_S, true_exit_time

CONFIG = Path(__file__).resolve().parents[2] / "config"
DEFAULT_SCENARIOS = (CONFIG / "case_study.yaml", CONFIG / "uphill.yaml")
#: Starts per scenario name (the scenario's own start first); another scenario uses its own start.
STARTS = {
    "case_study": ((6.0, 1.5), (6.0, 0.5), (6.0, 2.5), (6.0, -0.5), (5.5, 1.5), (6.5, 0.5)),
    "uphill": ((2.5, -6.5), (3.5, -6.5), (1.5, -6.5)),
}
LAMBDAS = (1.0, 300.0)
DEFAULT_SEEDS, DEFAULT_REPLAYS = 2, 1
#: Pose noise (m, ``gate.noise_std``) of the runs with seed >= 1, so that the gate seed draws another run
#: (seed 0 is the shipped scenario, noise-free; without noise risk.seed alone rarely changes the route).
DEFAULT_GATE_NOISE_M = 0.01
#: Reliability bins of the predicted probability (equal width; 1.0 falls in the last).
N_BINS = 10
#: The target: |mean predicted - observed frequency| <= TARGET_GAP in every bin with >= MIN_BIN_COUNT traversals.
TARGET_GAP, MIN_BIN_COUNT = 0.05, 30
#: Cluster bootstrap of the Brier scores (clusters: a closed-loop run, a replayed action and entry).
N_BOOTSTRAP, BOOTSTRAP_SEED = 2000, 0
#: Base seed of the replays' random entry points (each action and entry facet: its own stream).
REPLAY_SEED = 14
#: Relative inset of a replay's entry point toward the tile centre (as the estimator's entry states).
ENTRY_INSET = 1e-9
COLUMNS = ("source", "scenario", "seed", "lambda", "start", "run", "version", "tile", "exit_facet", "exit_dir",
           "entry_facet", "entry_dir", "basis", "p_ours", "p_paper", "observed_facet", "hit", "exit_time_s",
           "entry_point", "entry_offset", "recover", "scored", "group")


def facet_name(k: int | None) -> str:
    """``-x1``, ``+x1``, ``-x2``, ...; ``?`` for None, ``none`` for -1 (no exit)."""
    if k is None:
        return "?"
    if k < 0:
        return "none"
    axis, side = facet_axis_side(int(k))
    return f"{'+' if side else '-'}x{axis + 1}"


def facet_probability(abstraction: Abstraction, tile: int, facet: int, outcomes: dict | None) -> float:
    """The probability ``outcomes`` (successor tile id or FAILURE -> p) gives to leaving ``tile``
    through ``facet``: the sum over the tiles across it (NaN without outcomes)."""
    if not outcomes:
        return float("nan")
    return float(sum(p for s, p in outcomes.items() if s != FAILURE and s != tile and s in abstraction.tiles
                     and abstraction.facing_facet(tile, s) == facet))


def predicted_exit(abstraction: Abstraction, tile: int, action: BlindAction, entry: int | None) -> dict:
    """``{"p_ours", "p_paper", "basis"}`` for ``action`` of blind ``tile`` entered through ``entry``: ours
    from the entry facet's outcomes (basis ``entry``), the pooled ones when the entry is unknown or
    has none (``pooled``); the paper's volume ratio, which does not depend on the entry."""
    eo = action.entry_outcomes or {}
    basis = "entry" if entry is not None and entry in eo else "pooled"
    ours = eo[entry] if basis == "entry" else action.outcomes
    return {"p_ours": facet_probability(abstraction, tile, action.facet, ours),
            "p_paper": facet_probability(abstraction, tile, action.facet, action.paper_outcomes), "basis": basis}


def crossed_facet(box: Box, x_in, x_out) -> int:
    """The facet of ``box`` the step from ``x_in`` (inside) to ``x_out`` (outside, or on an upper face:
    tiles are half-open) crosses first, by linear interpolation."""
    g_in = box.normals @ np.asarray(x_in, dtype=float) - box.offsets
    g_out = box.normals @ np.asarray(x_out, dtype=float) - box.offsets
    out = (g_out >= 0) & (g_out > g_in)
    if not np.any(out):
        return int(np.argmax(g_out))
    frac = np.where(out, -g_in / np.where(out, g_out - g_in, 1.0), np.inf)
    return int(np.argmin(frac))


def entry_offset(box: Box, facet: int, x) -> float:
    """How far ``x`` lies from the centre of ``facet`` along it: 0 at the centre, 1 on its border (the
    estimator's ``risk.entry_states: central`` states are at 0 and ``ENTRY_SPREAD``)."""
    axis, _ = facet_axis_side(int(facet))
    rel = np.abs(np.asarray(x, dtype=float) - box.center) / (box.size / 2)
    return float(np.max(np.delete(rel, axis))) if box.n > 1 else 0.0


class BlindExitRecorder:
    """Observer for :func:`run_closed_loop`: one record per blind-tile traversal of the true state.

    A traversal starts when the true state enters a blind tile (or the run starts in one: unknown
    entry) and ends when it leaves it. The entry facet is the one facing the tile the state came
    from; the action is the one the policy plays for that entry (``Policy.entry_actions``, else the
    unknown-entry action); ``on_schedule`` is False once an earlier tile of the same blind stretch was
    left for another tile than intended (the open-loop schedule then plays another tile's leg).
    ``keep_abstractions``: also keep every abstraction version seen (``abstractions``).
    """

    def __init__(self, keep_abstractions: bool = False):
        self.records: list[dict] = []
        self.abstractions: dict[int, Abstraction] = {}
        self.unpredicted = 0   # blind tiles entered without a policy action for them
        self._keep = keep_abstractions
        self._cur: dict | None = None
        self._prev_x: np.ndarray | None = None
        self._started = False

    def __call__(self, t_ns: int, x_true, observed: bool, abstraction: Abstraction | None,
                 policy: Policy | None) -> None:
        x = np.array(x_true, dtype=float)
        prev_x, self._prev_x = self._prev_x, x
        if abstraction is None:
            return
        if self._keep:
            self.abstractions.setdefault(abstraction.version, abstraction)
        tile = abstraction.locate(x)
        prev_tile = abstraction.locate(prev_x) if prev_x is not None else None
        cur, finished = self._cur, None
        if cur is not None and tile != cur["tile"]:
            k = crossed_facet(Box(np.array(cur["lo"]), np.array(cur["hi"])), prev_x, x)
            cur.update(observed_facet=k, actual=tile, t_exit=t_ns * 1e-9, hit=k == cur["exit_facet"])
            self.records.append(cur)
            self._cur, finished = None, cur
        first = not self._started
        self._started = True
        if self._cur is not None or tile is None or not abstraction.tiles[tile].blind or \
                (tile == prev_tile and not first):
            return
        entry = None if first or prev_tile is None or prev_tile not in abstraction.tiles \
            else abstraction.facing_facet(tile, prev_tile)
        info = abstraction.tiles[tile]
        act = blind_action_of(policy, tile, entry) if policy is not None else None
        match = [b for b in info.blind_actions if act is not None and (b.facet, b.successor) == tuple(act)]
        if not match:
            self.unpredicted += 1
            return
        came_blind = prev_tile is not None and abstraction.tiles[prev_tile].blind
        on_schedule = not came_blind or (finished is not None and finished["on_schedule"]
                                         and finished["actual"] == finished["intended"])
        self._cur = {"tile": tile, "lo": info.box.lo.tolist(), "hi": info.box.hi.tolist(),
                     "exit_facet": match[0].facet, "intended": match[0].successor, "entry_facet": entry,
                     **predicted_exit(abstraction, tile, match[0], entry), "t_enter": t_ns * 1e-9,
                     "entry_point": x.tolist(), "version": abstraction.version, "on_schedule": bool(on_schedule)}


# --------------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------------


def bin_index(p, n_bins: int = N_BINS) -> np.ndarray:
    """Bin of each probability in ``n_bins`` equal bins of [0, 1] (``[i/n, (i+1)/n)``, 1.0 in the last)."""
    p = np.asarray(p, dtype=float)
    return np.clip(np.floor(p * n_bins).astype(int), 0, n_bins - 1)


def reliability_table(p, hit, n_bins: int = N_BINS) -> list[dict]:
    """Per non-empty bin: ``lo``, ``hi``, ``count``, ``mean_predicted``, ``observed`` (frequency), ``gap``
    (their absolute difference)."""
    p, hit = np.asarray(p, dtype=float), np.asarray(hit, dtype=float)
    idx = bin_index(p, n_bins)
    rows = []
    for b in range(n_bins):
        sel = idx == b
        if np.any(sel):
            mp, obs = float(p[sel].mean()), float(hit[sel].mean())
            rows.append({"bin": b, "lo": b / n_bins, "hi": (b + 1) / n_bins, "count": int(sel.sum()),
                         "mean_predicted": mp, "observed": obs, "gap": abs(mp - obs)})
    return rows


def brier(p, hit) -> float:
    """Brier score ``mean((p - hit)^2)`` of the binary event (NaN without data)."""
    p, hit = np.asarray(p, dtype=float), np.asarray(hit, dtype=float)
    return float(np.mean((p - hit) ** 2)) if p.size else float("nan")


def target_check(table: list[dict], min_count: int = MIN_BIN_COUNT, max_gap: float = TARGET_GAP) -> dict:
    """Whether every bin with at least ``min_count`` traversals has ``gap <= max_gap`` (not met when no
    bin has that many): ``{"met", "bins_checked", "failing"}``."""
    checked = [r for r in table if r["count"] >= min_count]
    failing = [r["bin"] for r in checked if r["gap"] > max_gap + 1e-12]
    return {"met": bool(checked) and not failing, "bins_checked": len(checked), "failing": failing,
            "min_count": min_count, "max_gap": max_gap}


def bootstrap_brier(p_ours, p_paper, hit, clusters, n_boot: int = N_BOOTSTRAP, seed: int = BOOTSTRAP_SEED) -> dict:
    """95 % percentile intervals of the Brier scores of both estimators and of their difference (ours -
    paper), resampling whole clusters (traversals that share a run or a replayed action) with replacement."""
    hit = np.asarray(hit, dtype=float)
    se = {"ours": (np.asarray(p_ours, dtype=float) - hit) ** 2, "paper": (np.asarray(p_paper, dtype=float) - hit) ** 2}
    _, cid = np.unique(np.asarray(clusters, dtype=str), return_inverse=True)
    n_c = int(cid.max()) + 1 if cid.size else 0
    if n_c == 0:
        return {}
    counts = np.bincount(cid, minlength=n_c)
    sums = {k: np.bincount(cid, weights=v, minlength=n_c) for k, v in se.items()}
    rng = np.random.default_rng(seed)
    b = {k: np.empty(n_boot) for k in sums}
    for i in range(n_boot):
        d = rng.integers(0, n_c, size=n_c)
        n = counts[d].sum()
        for k, s in sums.items():
            b[k][i] = s[d].sum() / n
    b["diff"] = b["ours"] - b["paper"]
    return {k: [float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5))] for k, v in b.items()} | \
        {"clusters": n_c, "resamples": n_boot}


# --------------------------------------------------------------------------------------------------
# Closed loops and replays (worker functions: top level, picklable arguments)
# --------------------------------------------------------------------------------------------------


@lru_cache(maxsize=16)
def _scenario(path: str, overrides: tuple[str, ...]) -> Scenario:
    return Scenario.load(path, list(overrides))


def run_overrides(start, lam: float, seed: int, extra=(), gate_noise: float = 0.0) -> tuple[str, ...]:
    """The overrides of one closed loop: start, lambda, seed (:data:`~blind_planner.run.sweep.SEED_KEYS`),
    ``gate.noise_std = gate_noise`` for a seed >= 1, then ``extra`` (``--set``)."""
    noise = (f"gate.noise_std={float(gate_noise)!r}",) if seed >= 1 and gate_noise > 0 else ()
    return (f"start={[float(v) for v in start]}", f"risk.lambda={float(lam)!r}",
            *(f"{k}={int(seed)}" for k in SEED_KEYS), *noise, *extra)


def spec_overrides(spec: dict) -> tuple[str, ...]:
    """:func:`run_overrides` of a run of :func:`plan_runs`."""
    return run_overrides(spec["start"], spec["lambda"], spec["seed"], spec["extra"], spec["gate_noise"])


def neighbour_facets(abstraction: Abstraction, tile: int) -> list[int]:
    """The facets of ``tile`` with a neighbour tile across them (where it can be entered)."""
    faces = {abstraction.facing_facet(tile, s) for s in abstraction.tiles if s != tile}
    return sorted(j for j in faces if j is not None)


def replay_groups(abstractions, scenario: Scenario, meta: dict) -> list[dict]:
    """One group per distinct (blind action, entry facet) of ``abstractions``: what a replay needs (box,
    action, entry, predictions) and a ``key`` that names its played schedule and predictions."""
    robust = scenario["risk.schedule"] == "robust"
    groups, seen = [], set()
    for a in abstractions:
        for tid in sorted(a.tiles):
            info = a.tiles[tid]
            faces = neighbour_facets(a, tid) if info.blind and info.blind_actions else []
            for act in info.blind_actions if info.blind else ():
                for j in (j for j in faces if j != act.facet):
                    pred = predicted_exit(a, tid, act, j)
                    d = act.to_dict()
                    text = json.dumps([meta["scenario"], scenario.dt, robust, info.box.lo.tolist(),
                                       info.box.hi.tolist(), act.facet, j, d["nominal"], d["vertex_inputs"],
                                       round(pred["p_ours"], 12), round(pred["p_paper"], 12)])
                    key = hashlib.sha1(text.encode()).hexdigest()
                    if key not in seen:
                        seen.add(key)
                        groups.append({**meta, "key": key, "version": a.version, "tile": tid, "box": info.box,
                                       "action": act, "entry_facet": j, **pred})
    return groups


def closed_loop_task(spec: dict) -> dict:
    """One closed loop (``spec``: scenario path and name, start, lambda, seed, extra overrides, quick):
    its scored traversals and the replay groups of the abstraction versions it built."""
    overrides = spec_overrides(spec)
    scenario = _scenario(spec["path"], overrides)
    rec = BlindExitRecorder(keep_abstractions=True)
    t0 = time.perf_counter()
    res = run_closed_loop(scenario, observer=rec)
    wall = time.perf_counter() - t0
    recover = [r.t_ns * 1e-9 for r in res.rows if r.mode == "RECOVER"]
    meta = {k: spec[k] for k in ("scenario", "path", "seed", "lambda", "start", "run")} | {"overrides": overrides}
    rows = []
    for r in rec.records:
        during_recover = any(r["t_enter"] <= t < r["t_exit"] for t in recover)
        rows.append({**meta, "source": "closed_loop", "version": r["version"], "tile": r["tile"],
                     "exit_facet": r["exit_facet"], "entry_facet": r["entry_facet"], "basis": r["basis"],
                     "p_ours": r["p_ours"], "p_paper": r["p_paper"], "observed_facet": r["observed_facet"],
                     "hit": bool(r["hit"]), "exit_time_s": r["t_exit"] - r["t_enter"],
                     "entry_point": r["entry_point"],
                     "entry_offset": None if r["entry_facet"] is None else entry_offset(
                         Box(np.array(r["lo"]), np.array(r["hi"])), r["entry_facet"], r["entry_point"]),
                     "recover": during_recover, "scored": bool(r["on_schedule"] and not during_recover),
                     "group": f"run:{spec['run']}"})
    versions = [rec.abstractions[v] for v in sorted(rec.abstractions)]
    if spec.get("quick") and versions:
        versions = versions[-1:]
    groups = replay_groups(versions, scenario, meta)
    return {"run": spec["run"], "scenario": spec["scenario"], "start": spec["start"], "lambda": spec["lambda"],
            "seed": spec["seed"], "result": res.result.value, "traversal_time_s": res.metrics.get("traversal_time_s"),
            "blind_tiles_entered": res.metrics.get("blind_tiles_entered"), "versions": len(rec.abstractions),
            "unpredicted": rec.unpredicted, "wall_s": wall, "traversals": rows, "groups": groups}


def random_facet_points(box: Box, facet: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, dim)`` points uniform on ``facet`` of ``box``, moved ``ENTRY_INSET`` (relative) inside."""
    axis, side = facet_axis_side(int(facet))
    x = box.lo + rng.random((n, box.n)) * box.size
    x[:, axis] = box.hi[axis] if side else box.lo[axis]
    return x + ENTRY_INSET * (box.center - x)


def replay_action(scenario: Scenario, box: Box, action: BlindAction, entry: int, n: int,
                  rng: np.random.Generator) -> list[dict]:
    """Replay the schedule the controller plays for ``action`` (one leg: the builder's inputs when
    ``action.played``, as :mod:`~blind_planner.cores.blind_route` plays them; otherwise robust inputs with
    ``risk.schedule: robust``) under the scenario's TRUE dynamics from ``n`` random points of facet
    ``entry``: per point ``{"entry_point", "entry_offset", "observed_facet" (-1: none within
    blind_times.TIME_CAP_S), "exit_time_s"}``."""
    legs = [Leg(box, action.facet, action.nominal, action.vertex_inputs, fixed=action.played)]
    if scenario["risk.schedule"] == "robust":   # older documents: the controller re-chooses the inputs
        legs = robust_legs(legs, scenario.input_box)   # a fixed (played) leg keeps its inputs
    out = []
    for x0 in random_facet_points(box, entry, n, rng):
        played = build_schedule(x0, legs, scenario.dt, MAX_SCHEDULE_TIME_S)
        facet, t_exit = true_exit_time(scenario, box, played, x0)
        out.append({"entry_point": x0.tolist(), "entry_offset": entry_offset(box, entry, x0),
                    "observed_facet": int(facet), "exit_time_s": float(t_exit)})
    return out


def replay_task(job: tuple[dict, int]) -> list[dict]:
    """The K replays of one group (:func:`replay_groups`) as traversal rows."""
    g, k = job
    rng = np.random.default_rng([REPLAY_SEED, int(g["key"][:15], 16)])
    rows = []
    for r in replay_action(_scenario(g["path"], g["overrides"]), g["box"], g["action"], g["entry_facet"], k, rng):
        rows.append({**{c: g[c] for c in ("scenario", "path", "seed", "lambda", "start", "run", "version", "tile",
                                          "entry_facet", "basis", "p_ours", "p_paper")},
                     "source": "replay", "exit_facet": g["action"].facet, **r,
                     "hit": r["observed_facet"] == g["action"].facet, "recover": False, "scored": True,
                     "group": g["key"][:12]})
    return rows


def _map(fn, items: list, jobs: int, chunksize: int = 1) -> list:
    if jobs <= 1 or len(items) <= 1:
        return [fn(i) for i in items]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(fn, items, chunksize=chunksize))


# --------------------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------------------


def plan_runs(scenarios: list[tuple[str, Scenario]], seeds: int, quick: bool, extra=(),
              gate_noise: float = DEFAULT_GATE_NOISE_M) -> list[dict]:
    """The closed loops: every start (quick: the first) x lambda (quick: 1) x seed 0..seeds-1 per scenario
    (seeds >= 1 with pose noise ``gate_noise``)."""
    specs = []
    for path, s in scenarios:
        name = str(s["name"])
        starts = STARTS.get(name, (tuple(s.data["start"]),))
        for start in starts[:1] if quick else starts:
            for lam in LAMBDAS[:1] if quick else LAMBDAS:
                for seed in range(seeds):
                    specs.append({"path": path, "scenario": name, "start": [float(v) for v in start],
                                  "lambda": lam, "seed": seed, "extra": tuple(extra), "quick": quick,
                                  "gate_noise": float(gate_noise),
                                  "run": f"{name}/start{list(start)}/lam{lam:g}/seed{seed}"})
    return specs


def check_arguments(scenario_paths, seeds: int, replays: int, jobs: int, extra=(),
                    gate_noise: float = DEFAULT_GATE_NOISE_M) -> list[tuple[str, Scenario]]:
    """The loaded scenarios; ConfigError naming the argument at fault (``--seeds``, ``--replays-per-action``,
    ``--jobs``, ``--gate-noise``, ``--scenarios``, or the scenario key) before anything runs."""
    if seeds < 1:
        raise ConfigError("--seeds", f"must be at least 1, got {seeds}")
    if replays < 0:
        raise ConfigError("--replays-per-action", f"must be at least 0, got {replays}")
    if jobs < 1:
        raise ConfigError("--jobs", f"must be at least 1, got {jobs}")
    if not np.isfinite(gate_noise) or gate_noise < 0:
        raise ConfigError("--gate-noise", f"must be a non-negative number of metres, got {gate_noise}")
    scenarios = []
    for p in scenario_paths:
        if not Path(p).is_file():
            raise ConfigError("--scenarios", f"{p}: no such scenario file")
        scenarios.append((str(p), Scenario.load(p, list(extra))))
    return scenarios


def study(scenario_paths, seeds: int = DEFAULT_SEEDS, replays: int = DEFAULT_REPLAYS, jobs: int = 1,
          quick: bool = False, extra=(), log=None, gate_noise: float = DEFAULT_GATE_NOISE_M) -> dict:
    """Run the closed loops, then the replays; ``{"runs", "rows", "groups", "wall_s"}``. Raises
    ConfigError naming the argument at fault (:func:`check_arguments`)."""
    scenarios = check_arguments(scenario_paths, seeds, replays, jobs, extra, gate_noise)
    t0 = time.perf_counter()
    specs = plan_runs(scenarios, seeds, quick, extra, gate_noise)
    for spec in specs:   # every run's overrides are valid before the first starts
        _scenario(spec["path"], spec_overrides(spec))
    say = log or (lambda text: None)
    say(f"{len(specs)} closed loops on {jobs} process(es)")
    runs = _map(closed_loop_task, specs, jobs)
    rows = [r for run in runs for r in run["traversals"]]
    groups, seen = [], set()
    for run in runs:
        for g in run.pop("groups"):
            if g["key"] not in seen:
                seen.add(g["key"])
                groups.append(g)
    say(f"closed loops done in {time.perf_counter() - t0:.0f} s: {len(rows)} traversals; "
        f"replaying {len(groups)} actions x entries x {replays}")
    if replays:
        for chunk in _map(replay_task, [(g, replays) for g in groups], jobs, chunksize=8):
            rows.extend(chunk)
    for r in runs:
        r.pop("traversals")
    return {"runs": runs, "rows": rows, "groups": len(groups), "replays_per_action": replays,
            "lambdas": sorted({s["lambda"] for s in specs}), "seeds": seeds, "gate_noise": gate_noise,
            "wall_s": time.perf_counter() - t0}


def summarise(rows: list[dict]) -> dict:
    """Reliability tables, Brier scores (with cluster-bootstrap intervals) and the target check of the
    scored traversals, overall and per source; counts by source and exit direction."""
    scored = [r for r in rows if r["scored"]]

    def part(sel: list[dict]) -> dict:
        p_o = np.array([r["p_ours"] for r in sel], dtype=float)
        p_p = np.array([r["p_paper"] for r in sel], dtype=float)
        hit = np.array([r["hit"] for r in sel], dtype=float)
        ours, paper = reliability_table(p_o, hit), reliability_table(p_p, hit)
        return {"count": len(sel), "observed": float(hit.mean()) if sel else float("nan"),
                "bins": {"ours": ours, "paper": paper},
                "brier": {"ours": brier(p_o, hit), "paper": brier(p_p, hit)},
                "brier_95": bootstrap_brier(p_o, p_p, hit, [r["group"] for r in sel]),
                "target": {"ours": target_check(ours), "paper": target_check(paper)}}

    def counts(key) -> list[dict]:
        out = {}
        for r in rows:
            c = out.setdefault(key(r), {"count": 0, "scored": 0, "hits": 0, "p_ours": 0.0, "p_paper": 0.0})
            c["count"] += 1
            if r["scored"]:
                c["scored"] += 1
                c["hits"] += int(r["hit"])
                c["p_ours"] += r["p_ours"]
                c["p_paper"] += r["p_paper"]
        res = []
        for k, c in sorted(out.items()):
            n = max(c["scored"], 1)
            res.append({"key": list(k), "count": c["count"], "scored": c["scored"], "hits": c["hits"],
                        "observed": c["hits"] / n, "mean_p_ours": c["p_ours"] / n, "mean_p_paper": c["p_paper"] / n})
        return res

    seeds = sorted({int(r["seed"]) for r in scored})
    return {"all": part(scored), "by_source": {s: part([r for r in scored if r["source"] == s])
                                               for s in ("closed_loop", "replay")},
            "by_seed": {str(k): part([r for r in scored if int(r["seed"]) == k]) for k in seeds},
            "by_direction": counts(lambda r: (r["source"], facet_name(r["exit_facet"]))),
            "by_exit_and_entry": counts(lambda r: (r["source"], facet_name(r["exit_facet"]),
                                                   facet_name(r["entry_facet"]))),
            "by_entry_offset": counts(lambda r: (r["source"], "unknown" if r["entry_offset"] is None else
                                                 "central" if r["entry_offset"] <= ENTRY_SPREAD + 1e-12 else "outer")),
            "unscored": len(rows) - len(scored), "unscored_closed_loop": {
                reason: {"count": len(sel), "hits": sum(bool(r["hit"]) for r in sel),
                         "mean_p_ours": float(np.mean([r["p_ours"] for r in sel])) if sel else float("nan")}
                for reason, sel in (("recover", [r for r in rows if not r["scored"] and r["recover"]]),
                                    ("off_schedule", [r for r in rows if not r["scored"] and not r["recover"]]))}}


def write_csv(path: Path, rows: list[dict]) -> None:
    """traversals.csv: one row per traversal (:data:`COLUMNS`)."""
    def cell(r: dict, c: str):
        v = r.get(c)
        if c in ("exit_dir", "entry_dir"):
            return facet_name(r[c.replace("_dir", "_facet")])
        if c in ("start", "entry_point"):
            return ";".join(f"{x:.6g}" for x in v)
        if c in ("hit", "recover", "scored"):
            return int(bool(v))
        if isinstance(v, float):
            return f"{v:.6g}"
        return "" if v is None else v

    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for r in rows:
            w.writerow([cell(r, c) for c in COLUMNS])


def plot_reliability(path: Path, summary: dict, title: str) -> None:
    """reliability.png: observed frequency against mean predicted probability per bin, both estimators,
    the diagonal, and the bin counts."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, (ax, axc) = plt.subplots(2, 1, figsize=(6.4, 7.2), gridspec_kw={"height_ratios": [3, 1]}, sharex=True)
    ax.plot([0, 1], [0, 1], "--", color="0.6", lw=1, label="perfect calibration")
    ax.fill_between([0, 1], [-TARGET_GAP, 1 - TARGET_GAP], [TARGET_GAP, 1 + TARGET_GAP], color="0.85", alpha=0.6,
                    label=f"target +/- {TARGET_GAP:g} (filled markers: bins with >= {MIN_BIN_COUNT})")
    width = 1.0 / N_BINS
    for i, (name, label, marker, colour) in enumerate((("ours", "ours (rollout, per entry)", "o", "tab:blue"),
                                                       ("paper", "paper (volume ratio)", "s", "tab:red"))):
        table = summary["all"]["bins"][name]
        if not table:
            continue
        mp = [r["mean_predicted"] for r in table]
        ob = [r["observed"] for r in table]
        b = summary["all"]["brier"][name]
        ax.plot(mp, ob, marker=marker, color=colour, label=f"{label}, Brier {b:.3f}",
                markerfacecolor="white", zorder=3)
        full = [r["count"] >= MIN_BIN_COUNT for r in table]   # filled: a bin the target applies to
        ax.plot(np.array(mp)[full], np.array(ob)[full], linestyle="none", marker=marker, color=colour, zorder=4)
        for r in table:
            ax.annotate(str(r["count"]), (r["mean_predicted"], r["observed"]), textcoords="offset points",
                        xytext=(5, -10 if name == "paper" else 5), fontsize=7, color=colour)
        axc.bar([r["lo"] + width * (0.3 + 0.4 * i) for r in table], [r["count"] for r in table], width=0.38 * width,
                color=colour, label=name)
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("observed frequency of the intended exit")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    axc.set_yscale("log")
    axc.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    axc.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    axc.set_xlabel("predicted probability of the intended exit (bin)")
    axc.set_ylabel("traversals")
    axc.set_xticks(np.linspace(0, 1, N_BINS + 1))
    axc.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _bins_md(table: list[dict]) -> list[str]:
    lines = ["| bin | traversals | mean predicted | observed frequency | abs gap (beyond the target: which way) |",
             "|---|---|---|---|---|"]
    for r in table:
        side = "over-predicted" if r["mean_predicted"] > r["observed"] else "under-predicted"
        mark = "" if r["count"] < MIN_BIN_COUNT else (" (ok)" if r["gap"] <= TARGET_GAP + 1e-12 else f" ({side})")
        lines.append(f"| [{r['lo']:.1f}, {r['hi']:.1f}{']' if r['bin'] == N_BINS - 1 else ')'} | {r['count']} | "
                     f"{r['mean_predicted']:.4f} | {r['observed']:.4f} | {r['gap']:.4f}{mark} |")
    return lines


def _counts_md(entries: list[dict], heads: tuple[str, ...]) -> list[str]:
    lines = ["| " + " | ".join(heads) + " | traversals | scored | observed | mean p ours | mean p paper |",
             "|" + "---|" * (len(heads) + 5)]
    for e in entries:
        lines.append("| " + " | ".join(e["key"]) + f" | {e['count']} | {e['scored']} | {e['hits']}/{e['scored']} = "
                     f"{e['observed']:.3f} | {e['mean_p_ours']:.3f} | {e['mean_p_paper']:.3f} |")
    return lines


def report_md(result: dict, summary: dict, command: str) -> str:
    """report.md: settings, runs, counts, per-bin tables, Brier scores, the target."""
    a = summary["all"]
    tgt = a["target"]["ours"]
    ci = a["brier_95"]
    un = summary["unscored_closed_loop"]

    def interval(k: str) -> str:
        return f"[{ci[k][0]:.3f}, {ci[k][1]:.3f}]" if k in ci else "-"

    lines = ["# Calibration of the blind-tile exit probabilities", "",
             f"Reproduce: `{command}` ({result['wall_s']:.0f} s wall).", "",
             f"{len(result['runs'])} closed loops ({', '.join(sorted({r['scenario'] for r in result['runs']}))}; "
             f"starts x lambda {', '.join(f'{v:g}' for v in result['lambdas'])} x seeds 0..{result['seeds'] - 1}, "
             f"seeds >= 1 with {result['gate_noise']:g} m pose noise); "
             f"{result['groups']} distinct (blind action, entry facet) pairs of their abstraction versions, "
             f"{result['replays_per_action']} replays each.", "",
             "Event: the true state leaves the blind tile first through the intended facet k. Ours: the "
             "rollout estimate of the entry facet's outcome (pooled for an unknown entry; `basis`); paper: "
             "the volume ratio. Closed loops score every blind tile the true state crossed on its schedule "
             "(not after an earlier unintended exit of the same blind stretch, not during RECOVER); replays: "
             f"every admissible blind action x entry facet of every abstraction version the runs built "
             f"(identified models), its played schedule under the true dynamics from random points of the entry "
             f"facet (no exit within {TIME_CAP_S:g} s: a miss).", "",
             f"## Target: {'met' if tgt['met'] else 'NOT met'}", "",
             f"|mean predicted - observed| <= {TARGET_GAP} in every bin with >= {MIN_BIN_COUNT} traversals "
             f"(ours): {tgt['bins_checked']} bins checked, failing: "
             f"{', '.join(str(b) for b in tgt['failing']) or 'none'}.", "",
             "## Brier score (intended-exit event, all scored traversals)", "",
             f"| estimator | Brier | 95 % cluster bootstrap ({ci.get('clusters', 0)} clusters) |", "|---|---|---|",
             f"| ours | {a['brier']['ours']:.4f} | {interval('ours')} |",
             f"| paper | {a['brier']['paper']:.4f} | {interval('paper')} |",
             f"| ours - paper | {a['brier']['ours'] - a['brier']['paper']:+.4f} | {interval('diff')} |", "",
             f"{a['count']} scored traversals, observed frequency {a['observed']:.3f}. Recorded in closed loop, "
             f"not scored: {un['recover']['count']} during RECOVER ({un['recover']['hits']} left through k), "
             f"{un['off_schedule']['count']} after an unintended exit ({un['off_schedule']['hits']} through k).", "",
             "## Reliability, ours", "", *_bins_md(a["bins"]["ours"]), "",
             "## Reliability, paper", "", *_bins_md(a["bins"]["paper"]), "",
             "## By source", "",
             "| source | scored | Brier ours | Brier paper | target (ours) |", "|---|---|---|---|---|"]
    for s, part in summary["by_source"].items():
        t = part["target"]["ours"]
        lines.append(f"| {s} | {part['count']} | {part['brier']['ours']:.4f} | {part['brier']['paper']:.4f} | "
                     f"{'met' if t['met'] else 'not met'} ({t['bins_checked']} bins checked) |")
    lines += ["", "## By seed (seed 0: the shipped scenarios; seeds >= 1: pose noise, other gate draws)", "",
              "| seed | scored | observed | Brier ours | Brier paper | target (ours) | failing bins |",
              "|---|---|---|---|---|---|---|"]
    for k, part in summary["by_seed"].items():
        t = part["target"]["ours"]
        lines.append(f"| {k} | {part['count']} | {part['observed']:.3f} | {part['brier']['ours']:.4f} | "
                     f"{part['brier']['paper']:.4f} | {'met' if t['met'] else 'not met'} ({t['bins_checked']} bins "
                     f"checked) | {', '.join(str(b) for b in t['failing']) or '-'} |")
    lines += ["", "Closed loops alone, ours:", "", *_bins_md(summary["by_source"]["closed_loop"]["bins"]["ours"]), "",
              "## Traversals by source and intended exit", "",
              *_counts_md(summary["by_direction"], ("source", "exit")), "",
              "## By intended exit and entry facet", "",
              *_counts_md(summary["by_exit_and_entry"], ("source", "exit", "entry")), "",
              f"## By entry point (central: within {ENTRY_SPREAD} of the facet centre, where the estimator enters with "
              "risk.entry_states: central)",
              "", *_counts_md(summary["by_entry_offset"], ("source", "entry point")), "",
              "## Closed loops", "",
              "| run | result | traversal [s] | blind tiles | abstraction versions | wall [s] |",
              "|---|---|---|---|---|---|"]
    for r in result["runs"]:
        t = r["traversal_time_s"]
        lines.append(f"| {r['run']} | {r['result']} | {'-' if t is None else f'{t:.2f}'} | "
                     f"{r['blind_tiles_entered']} | {r['versions']} | {r['wall_s']:.1f} |")
    lines += ["", "Files: [traversals.csv](traversals.csv), [calibration.json](calibration.json), "
              "![reliability](reliability.png)", ""]
    return "\n".join(lines)


def command_line(args: argparse.Namespace) -> str:
    """The one command that reproduces a study with these arguments."""
    def shown(p: Path) -> str:   # relative to the working folder when inside it
        try:
            return str(Path(p).resolve().relative_to(Path.cwd().resolve()))
        except ValueError:
            return str(p)

    parts = ["blind-planner calibrate", "--out", str(args.out), "--scenarios", *[shown(p) for p in args.scenarios],
             "--seeds", str(args.seeds), "--replays-per-action", str(args.replays_per_action), "--jobs", str(args.jobs)]
    parts += ["--gate-noise", f"{args.gate_noise:g}"] if args.gate_noise != DEFAULT_GATE_NOISE_M else []
    parts += ["--quick"] if args.quick else []
    for s in args.overrides:
        parts += ["--set", s]
    return " ".join(parts)


def build_parser() -> argparse.ArgumentParser:
    """The arguments of ``blind-planner calibrate`` (also ``python -m blind_planner.tools.calibration``)."""
    rel = [str(p.relative_to(CONFIG.parent)) for p in DEFAULT_SCENARIOS]
    ap = argparse.ArgumentParser(prog="blind-planner calibrate", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (created)")
    ap.add_argument("--scenarios", nargs="+", type=Path, default=list(DEFAULT_SCENARIOS), metavar="FILE",
                    help=f"scenario files (default: {' '.join(rel)})")
    ap.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, metavar="N",
                    help=f"seeds per start and lambda; seed s sets {', '.join(SEED_KEYS)} (default {DEFAULT_SEEDS})")
    ap.add_argument("--replays-per-action", type=int, default=DEFAULT_REPLAYS, metavar="K",
                    help=f"random entry points per blind action and entry facet (default {DEFAULT_REPLAYS}; 0: none)")
    ap.add_argument("--jobs", type=int, default=1, metavar="J", help="worker processes (default 1)")
    ap.add_argument("--gate-noise", type=float, default=DEFAULT_GATE_NOISE_M, metavar="M",
                    help=f"gate.noise_std (m) of the runs with seed >= 1 (default {DEFAULT_GATE_NOISE_M:g}; 0: "
                         "noise-free, the seed then only sets the Monte-Carlo seed)")
    ap.add_argument("--quick", action="store_true",
                    help="first start per scenario, lambda 1, one seed, one replay, the last abstraction version only")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                    help="scenario override for every run (repeatable)")
    return ap


def main(argv=None) -> int:
    """Run the study and write its files; 0 done, 2 bad arguments (the message names the argument)."""
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    try:
        if out.exists() and not out.is_dir():
            raise ConfigError("--out", f"{out} exists and is not a folder")
        check_arguments(args.scenarios, args.seeds, args.replays_per_action, args.jobs, args.overrides,
                        args.gate_noise)
        if args.quick:
            args.seeds, args.replays_per_action = 1, min(args.replays_per_action, 1)
        result = study(args.scenarios, args.seeds, args.replays_per_action, args.jobs, args.quick, args.overrides,
                       gate_noise=args.gate_noise,
                       log=lambda text: print(text, file=sys.stderr, flush=True))
    except ConfigError as exc:
        print(f"calibrate: {exc}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(result["rows"])
    command = command_line(args)
    write_csv(out / "traversals.csv", result["rows"])
    a = summary["all"]
    plot_reliability(out / "reliability.png", summary,
                     f"{a['count']} blind-tile traversals ({summary['by_source']['closed_loop']['count']} closed loop, "
                     f"{summary['by_source']['replay']['count']} replays)")
    doc = {"command": command, "wall_s": result["wall_s"], "settings": {
        "scenarios": [str(p) for p in args.scenarios], "seeds": args.seeds, "lambdas": list(LAMBDAS[:1] if args.quick
                                                                                            else LAMBDAS),
        "replays_per_action": args.replays_per_action, "quick": args.quick, "overrides": args.overrides,
        "gate_noise_m": args.gate_noise,
        "bins": N_BINS, "target_gap": TARGET_GAP, "min_bin_count": MIN_BIN_COUNT, "replay_time_cap_s": TIME_CAP_S},
        "runs": result["runs"], "replay_groups": result["groups"], "traversals": len(result["rows"]), **summary}
    (out / "calibration.json").write_text(json.dumps(doc, indent=1, default=float))
    (out / "report.md").write_text(report_md(result, summary, command))
    t = a["target"]["ours"]
    print(f"{a['count']} scored traversals; Brier ours {a['brier']['ours']:.4f}, paper {a['brier']['paper']:.4f}; "
          f"target {'met' if t['met'] else 'not met'} ({t['bins_checked']} bins checked, failing {t['failing']}); "
          f"{out / 'report.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
