"""``blind-planner sweep``: a grid of closed-loop runs (lambda x seed x varied keys), in parallel.

The grid is ``--lambdas`` x ``--seeds`` (x the values of every ``--vary`` key). Every run is a normal
run folder ``DIR/lam_<x>/seed_<s>/`` (``DIR/lam_<x>/<key>_<v>/seed_<s>/`` with ``--vary``), made by
:func:`blind_planner.run.in_process.run_to_folder` (``--in-process``) or
:func:`blind_planner.run.orchestrator.run` (five node processes on a ROS domain leased for the run).

Seeds: seed ``s`` sets ``risk.seed``, ``sim.seed`` and ``gate.seed`` to ``s`` (:data:`SEED_KEYS`), so
the blind-tile Monte Carlo, the simulator and the observation gate's noise all vary with it.

Execution: one worker process per run, through the ``concurrent.futures`` interface only
(``submit`` / ``as_completed``), so both executors share one code path (:func:`run_pending`):

* locally a :class:`~concurrent.futures.ProcessPoolExecutor` with at most ``min(--jobs, cores)``
  workers, ``spawn`` start method and ``max_tasks_per_child=1`` (a fresh process for every run);
* with ``--scheduler ADDRESS`` a Dask ``distributed.Client``'s executor (``Client.get_executor``).
  Workers must import this same ``blind_planner`` and see the scenario file and ``DIR`` at the
  same paths (a shared file system). ROS runs set their domain and log folder on the worker
  process's environment, so a Dask worker must run one task at a time (``--nthreads 1``).

Resume: a run is skipped when its ``metrics.json`` holds a final result (anything but
``interrupted``) for exactly the scenario the grid asks of it (the resolved scenario stored in
metrics.json is compared); anything else (missing, interrupted, another scenario) is run again.
``sweep.csv`` is rebuilt from the grid's run folders after every sweep, so it covers earlier
sweeps' runs too. A run that fails, or whose worker raises or dies, is a row with
``success = false`` and the reason; it never stops the sweep.

``predicted_time_s`` is taken from metrics.json (the first policy's expected time to the target
under the time cost, docs/ARCHITECTURE.md §4.8); ``prediction_error_s`` is the realised traversal
time minus it. Both are empty for a run that reports none (no policy, or a run folder written
before the prediction existed).
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import math
import os
import re
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from blind_planner.errors import ConfigError
from blind_planner.files import write_text_atomic
from blind_planner.run.recording import write_json_atomic
from blind_planner.run.results import RunResult
from blind_planner.scenario.config import Scenario, parse_override

SWEEP_SCHEMA_VERSION = 1
#: The scenario keys one sweep seed sets (all to the same value).
SEED_KEYS = ("risk.seed", "sim.seed", "gate.seed")
LAMBDA_KEY = "risk.lambda"
#: Keys the sweep sets itself: ``--set`` / ``--vary`` may not name them.
RESERVED_KEYS = (LAMBDA_KEY, *SEED_KEYS)
SWEEP_JSON, SWEEP_CSV, SWEEP_PLOT = "sweep.json", "sweep.csv", "sweep.png"
#: Written by the worker into each run folder: pid, host, wall time, error (if it raised).
RUN_INFO = "sweep_run.json"
#: sweep.csv columns; the ``--vary`` keys come right after ``seed``.
LEADING_COLUMNS = ("lambda", "seed")
METRIC_COLUMNS = ("success", "result", "failure_reason", "traversal_time_s", "blind_time_s", "blind_tiles_entered",
                  "unintended_transitions", "predicted_time_s", "prediction_error_s", "replans", "final_error_m",
                  "wall_time_s", "pid", "host", "run_dir")
#: Results that end a run for good (a resumed sweep skips them).
FINAL_RESULTS = frozenset(r.value for r in RunResult if r is not RunResult.INTERRUPTED)
#: Seconds to wait for the Dask scheduler of ``--scheduler``.
CONNECT_TIMEOUT_S = 15
#: Run states (:func:`run_state`).
DONE, MISSING, UNFINISHED, STALE = "done", "missing", "unfinished", "stale"
#: ``result`` of a row whose run has no metrics.json (its worker raised or died) or was never run.
RESULT_ERROR, RESULT_NOT_RUN = "error", "not_run"


def value_label(value: float) -> str:
    """Folder-safe text of a lambda: 1.0 -> '1', 0.1 -> '0.1', 1e-05 -> '1e-05' (exact, else repr)."""
    text = f"{value:g}"
    return text if float(text) == value else repr(float(value))


def _path_label(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]", "_", text) or "_"


def split_values(text: str) -> list[str]:
    """``"0.1,[1, 2],x"`` -> ``["0.1", "[1, 2]", "x"]``: commas inside brackets or braces do not split."""
    parts, depth, cur = [], 0, []
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    parts.append("".join(cur).strip())
    return parts


def parse_vary(texts: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["gate.noise_std=0,0.05"]`` -> ``[("gate.noise_std", ["0", "0.05"])]``; ConfigError if malformed."""
    out: list[tuple[str, list[str]]] = []
    for text in texts:
        if "=" not in text:
            raise ConfigError("--vary", f"expected key.path=value1,value2,..., got {text!r}")
        key, values = text.split("=", 1)
        key = key.strip()
        parse_override(f"{key}=0")   # the key path's own checks
        vals = split_values(values)
        if not values.strip() or any(not v for v in vals):
            raise ConfigError("--vary", f"{key}: empty value in {text!r}")
        if len(set(vals)) != len(vals):
            raise ConfigError("--vary", f"{key}: a value is given twice in {text!r}")
        if key in RESERVED_KEYS:
            raise ConfigError("--vary", f"{key} is set by the sweep (use --lambdas / --seeds)")
        if key in (k for k, _ in out):
            raise ConfigError("--vary", f"{key} is varied twice")
        out.append((key, vals))
    return out


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid: its coordinates, its overrides on top of the scenario file, its folder."""

    lam: float
    seed: int
    vary: tuple[tuple[str, str], ...]
    overrides: tuple[str, ...]
    rel_dir: str

    def describe(self) -> str:
        extra = "".join(f" {k}={v}" for k, v in self.vary)
        return f"lambda={value_label(self.lam)} seed={self.seed}{extra}"


@dataclass
class SweepPlan:
    """The validated grid: every run's scenario was loaded (and validated) before anything runs."""

    scenario_path: str
    overrides: list[str]
    lambdas: list[float]
    seeds: list[int]
    vary: list[tuple[str, list[str]]]
    out: Path
    specs: list[RunSpec]
    #: The resolved scenario of each run (``rel_dir`` -> JSON-normalised ``Scenario.data``).
    expected: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def vary_keys(self) -> list[str]:
        return [k for k, _ in self.vary]

    def run_dir(self, spec: RunSpec) -> Path:
        return self.out / spec.rel_dir

    def columns(self) -> list[str]:
        return [*LEADING_COLUMNS, *self.vary_keys, *METRIC_COLUMNS]

    def describe(self) -> dict:
        return {"scenario": self.scenario_path, "overrides": list(self.overrides), "lambdas": list(self.lambdas),
                "seeds": list(self.seeds), "seed_keys": list(SEED_KEYS),
                "vary": {k: list(v) for k, v in self.vary}}


def expand_grid(lambdas: Sequence[float], seeds: Sequence[int], overrides: Sequence[str] = (),
                vary: Sequence[tuple[str, Sequence[str]]] = ()) -> list[RunSpec]:
    """Every (lambda, varied values, seed) of the grid, in that nesting order; nothing is loaded."""
    if not lambdas:
        raise ConfigError("--lambdas", "give at least one value")
    labels = [value_label(float(lam)) for lam in lambdas]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ConfigError("--lambdas", f"value given twice: {', '.join(dup)}")
    if not seeds:
        raise ConfigError("--seeds", "the grid needs at least one seed")
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ConfigError("--seeds", f"seeds must be distinct non-negative integers, got {list(seeds)}")
    for text in overrides:
        key, _ = parse_override(text)
        if key in RESERVED_KEYS:
            raise ConfigError("--set", f"{key} is set by the sweep (use --lambdas / --seeds)")
    keys = [k for k, _ in vary]
    specs: list[RunSpec] = []
    seen: dict[str, str] = {}
    for lam, label in zip(lambdas, labels):
        for combo in itertools.product(*(vals for _, vals in vary)):
            pairs = tuple(zip(keys, combo))
            middle = "/".join(f"{_path_label(k)}_{_path_label(v)}" for k, v in pairs)
            for seed in seeds:
                rel = "/".join(p for p in (f"lam_{label}", middle, f"seed_{seed}") if p)
                if rel in seen:
                    raise ConfigError("--vary", f"values {seen[rel]!r} and {pairs!r} share the folder {rel}")
                seen[rel] = repr(pairs)
                ovr = (*overrides, *(f"{k}={v}" for k, v in pairs), f"{LAMBDA_KEY}={float(lam)!r}",
                       *(f"{k}={int(seed)}" for k in SEED_KEYS))
                specs.append(RunSpec(float(lam), int(seed), pairs, ovr, rel))
    return specs


def _normalised(data: Any) -> Any:
    """What ``data`` looks like after a JSON round trip (how metrics.json stores the scenario)."""
    return json.loads(json.dumps(data))


def plan_sweep(scenario_path: str | Path, lambdas: Sequence[float], n_seeds: int, out: str | Path, *,
               first_seed: int = 0, overrides: Sequence[str] = (), vary_texts: Sequence[str] = ()) -> SweepPlan:
    """Validate the arguments and every run's scenario; ConfigError (exit status 2) names what is wrong."""
    if n_seeds < 1:
        raise ConfigError("--seeds", f"must be a positive number of seeds, got {n_seeds}")
    if first_seed < 0:
        raise ConfigError("--first-seed", f"must be non-negative, got {first_seed}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError("--out", f"{out} exists and is not a folder")
    vary = parse_vary(vary_texts)
    seeds = list(range(first_seed, first_seed + n_seeds))
    specs = expand_grid(list(lambdas), seeds, list(overrides), vary)
    expected = {}
    for spec in specs:   # every scenario is validated before the first run starts
        try:
            expected[spec.rel_dir] = _normalised(Scenario.load(scenario_path, list(spec.overrides)).data)
        except ConfigError as exc:
            raise ConfigError("", f"{exc}\n  (the sweep's run {spec.describe()})") from None
    return SweepPlan(str(Path(scenario_path).resolve()), list(overrides), [float(x) for x in lambdas], seeds,
                     vary, out.resolve(), specs, expected)


def read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_state(run_dir: Path, expected: Any) -> str:
    """DONE (final metrics for this scenario), MISSING, UNFINISHED (interrupted / unreadable), STALE."""
    metrics = read_json(run_dir / "metrics.json")
    if metrics is None:
        return MISSING if not (run_dir / "metrics.json").exists() else UNFINISHED
    if not isinstance(metrics, dict) or metrics.get("result") not in FINAL_RESULTS:
        return UNFINISHED
    if metrics.get("scenario") != expected:
        return STALE
    info = read_json(run_dir / RUN_INFO)
    if isinstance(info, dict) and info.get("result") == RESULT_ERROR:   # the loop raised after writing metrics
        return UNFINISHED
    return DONE


def pending_runs(plan: SweepPlan) -> tuple[list[RunSpec], dict[str, str]]:
    """The runs still to do, and every run's state before the sweep."""
    states = {spec.rel_dir: run_state(plan.run_dir(spec), plan.expected[spec.rel_dir]) for spec in plan.specs}
    return [s for s in plan.specs if states[s.rel_dir] != DONE], states


# -- the worker -------------------------------------------------------------------------------

@dataclass(frozen=True)
class RunOptions:
    """How each run is executed (plain data: it travels to the worker process)."""

    in_process: bool = False
    record: bool = True
    wall_limit_s: float | None = None
    startup_timeout_s: float = 60.0
    launcher: str = "auto"


def run_task(plan: SweepPlan, spec: RunSpec, options: RunOptions) -> dict:
    """The worker's argument for one run: plain, picklable data."""
    return {"scenario": plan.scenario_path, "overrides": list(spec.overrides), "run_dir": str(plan.run_dir(spec)),
            "in_process": options.in_process, "record": options.record, "wall_limit_s": options.wall_limit_s,
            "startup_timeout_s": options.startup_timeout_s, "launcher": options.launcher}


def execute_run(task: dict) -> dict:
    """Run one grid point into its folder (in the worker process) and return what happened.

    Top-level and fed plain data (:func:`run_task`), so a process pool or a Dask worker can import
    it. A ROS run goes through :func:`blind_planner.run.orchestrator.run`, which leases a ROS domain
    of its own and isolates discovery and logs; ``--in-process`` runs the loop right here. Whatever
    happens, the returned record (also written to ``<run>/sweep_run.json``) has ``pid``, ``host``,
    ``wall_s``, ``result``, ``success``, ``failure_reason`` and ``error`` (the traceback tail if the
    run raised); it never raises.
    """
    out = Path(task["run_dir"])
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("metrics.json", RUN_INFO):   # a rerun must not show the previous outcome
        (out / stale).unlink(missing_ok=True)
    info: dict[str, Any] = {"pid": os.getpid(), "host": socket.gethostname(), "started_unix": time.time(),
                            "in_process": bool(task["in_process"]), "error": None}
    t0 = time.perf_counter()
    try:
        scenario = Scenario.load(task["scenario"], list(task["overrides"]))
        if task["in_process"]:
            from blind_planner.run.in_process import run_to_folder
            metrics = run_to_folder(scenario, out).metrics
        else:
            from blind_planner.run import orchestrator
            with open(out / "sweep_worker.log", "w") as log:   # parallel runs must not share a terminal
                metrics = orchestrator.run(scenario, out, record=bool(task["record"]), progress=False, stream=log,
                                           err=log, wall_limit_s=task["wall_limit_s"] or None,
                                           startup_timeout_s=float(task["startup_timeout_s"]),
                                           launcher=task["launcher"]).metrics
        info.update(result=metrics["result"], success=bool(metrics["success"]),
                    failure_reason=metrics.get("failure_reason"))
    except KeyboardInterrupt:
        info.update(result=RunResult.INTERRUPTED.value, success=False, failure_reason="worker interrupted")
    except Exception as exc:   # noqa: BLE001 - recorded: the row of this run carries it
        info.update(result=RESULT_ERROR, success=False, failure_reason=f"{type(exc).__name__}: {exc}",
                    error="".join(traceback.format_exception(exc))[-4000:])
    info["wall_s"] = time.perf_counter() - t0
    write_json_atomic(out / RUN_INFO, info)
    return info


def worker_failure(exc: BaseException, run_dir: Path) -> dict:
    """The record of a run whose worker raised or died (the executor's exception), also written down."""
    info = {"pid": None, "host": None, "result": RESULT_ERROR, "success": False,
            "failure_reason": f"worker failed: {type(exc).__name__}: {exc}", "error": repr(exc), "wall_s": None}
    with contextlib.suppress(OSError):
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(run_dir / RUN_INFO, info)
    return info


# -- executors: one code path --------------------------------------------------------------------

def local_workers(jobs: int, n_runs: int) -> int:
    """Worker processes of the local pool: at most one per core, never more than runs to do."""
    return max(1, min(jobs, os.cpu_count() or 1, n_runs))


@contextlib.contextmanager
def open_executor(jobs: int, n_runs: int, scheduler: str | None = None) -> Iterator[Executor]:
    """A ``concurrent.futures`` executor: the local process pool, or a Dask cluster's for ``scheduler``."""
    if scheduler:
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - a pinned dependency
            raise ConfigError("--scheduler", f"needs the 'distributed' package ({exc})") from None
        try:
            client = Client(scheduler, set_as_default=False, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ConfigError("--scheduler", f"cannot connect to {scheduler}: {exc}") from None
        executor = client.get_executor(pure=False)
        try:
            yield executor
        finally:
            executor.shutdown(wait=False)
            client.close()
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # spawn: no fork of a process that may hold threads (rclpy, matplotlib); one process per run
        executor = ProcessPoolExecutor(max_workers=local_workers(jobs, n_runs),
                                       mp_context=multiprocessing.get_context("spawn"), max_tasks_per_child=1)
        try:
            yield executor
        finally:
            executor.shutdown(wait=True, cancel_futures=True)


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While the sweep runs, SIGTERM (``timeout``, a batch system) stops it like Ctrl-C (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_pending(plan: SweepPlan, specs: Sequence[RunSpec], executor: Executor, options: RunOptions,
                worker: Callable[[dict], dict] = execute_run,
                on_done: Callable[[RunSpec, dict], None] | None = None) -> dict[str, dict]:
    """Submit every run to ``executor`` and collect the records as they finish (``rel_dir`` -> record).

    A future that raises (the worker died, the cluster lost it) becomes a failed record. A
    KeyboardInterrupt cancels the runs not started yet and propagates.
    """
    futures = {executor.submit(worker, run_task(plan, spec, options)): spec for spec in specs}
    done: dict[str, dict] = {}
    try:
        for fut in as_completed(futures):
            spec = futures[fut]
            try:
                info = fut.result()
            except Exception as exc:   # noqa: BLE001 - the sweep goes on; the row carries the reason
                info = worker_failure(exc, plan.run_dir(spec))
            done[spec.rel_dir] = info
            if on_done is not None:
                on_done(spec, info)
    except KeyboardInterrupt:
        for fut in futures:
            fut.cancel()
        raise
    return done


# -- rows, csv, sweep.json ---------------------------------------------------------------------

def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return value


def run_row(plan: SweepPlan, spec: RunSpec) -> dict:
    """The sweep.csv row of one run, from its folder (metrics.json and sweep_run.json)."""
    run_dir = plan.run_dir(spec)
    info = read_json(run_dir / RUN_INFO) or {}
    metrics = read_json(run_dir / "metrics.json")
    row: dict[str, Any] = {"lambda": spec.lam, "seed": spec.seed, **dict(spec.vary)}
    row.update({c: None for c in METRIC_COLUMNS})
    row.update(run_dir=spec.rel_dir, pid=info.get("pid"), host=info.get("host"), success=False)
    if isinstance(metrics, dict) and metrics.get("scenario") == plan.expected[spec.rel_dir]:
        traversal, predicted = _num(metrics.get("traversal_time_s")), _num(metrics.get("predicted_time_s"))
        row.update(success=bool(metrics.get("success")), result=metrics.get("result"),
                   failure_reason=metrics.get("failure_reason"), traversal_time_s=traversal,
                   blind_time_s=_num(metrics.get("blind_time_s")),
                   blind_tiles_entered=_num(metrics.get("blind_tiles_entered")),
                   unintended_transitions=_num(metrics.get("unintended_transitions")), predicted_time_s=predicted,
                   prediction_error_s=None if traversal is None or predicted is None else traversal - predicted,
                   replans=_num(metrics.get("replans")), final_error_m=_num(metrics.get("final_error_m")),
                   wall_time_s=_num(metrics.get("wall_time_s")))
        if info.get("result") == RESULT_ERROR:   # the worker's own record of the latest attempt wins
            row.update(success=False, result=RESULT_ERROR, failure_reason=info.get("failure_reason"))
    elif info.get("result") == RESULT_ERROR:
        row.update(result=RESULT_ERROR, failure_reason=info.get("failure_reason"))
    else:
        row.update(result=RESULT_NOT_RUN, failure_reason="not run (or run for another scenario)", pid=None,
                   host=None)
    return row


def collect_rows(plan: SweepPlan) -> list[dict]:
    """One row per run of the grid, rebuilt from the run folders (grid order)."""
    return [run_row(plan, spec) for spec in plan.specs]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def csv_text(rows: Sequence[dict], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for row in rows:
        w.writerow([_cell(row.get(c)) for c in columns])
    return buf.getvalue()


def write_csv(plan: SweepPlan, rows: Sequence[dict]) -> Path:
    return write_text_atomic(plan.out / SWEEP_CSV, csv_text(rows, plan.columns()))


def _json_ready(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` returns (the CLI prints it and plots the rows)."""

    plan: SweepPlan
    rows: list[dict]
    states_before: dict[str, str]
    executed: dict[str, dict]
    interrupted: bool = False

    @property
    def skipped(self) -> int:
        return sum(1 for s in self.states_before.values() if s == DONE)

    @property
    def complete(self) -> bool:
        """Every run has a final result (successful or not): nothing errored, was interrupted or left out."""
        return not self.interrupted and all(r["result"] in FINAL_RESULTS for r in self.rows)


def _written_since(path: Path, since: float) -> bool:
    try:
        return path.stat().st_mtime >= since
    except OSError:
        return False


def write_sweep_json(outcome: SweepOutcome, extra: dict) -> Path:
    plan = outcome.plan
    since = float(extra.get("started_unix", 0.0))
    runs = []
    for spec, row in zip(plan.specs, outcome.rows):
        info = outcome.executed.get(spec.rel_dir)
        if outcome.states_before.get(spec.rel_dir) == DONE:
            state = "skipped"
        else:   # ran in this sweep (also when it ended after the sweep stopped waiting for it) or not
            state = "ran" if info is not None or _written_since(plan.run_dir(spec) / RUN_INFO, since) else "not_run"
        runs.append({"lambda": spec.lam, "seed": spec.seed, "vary": dict(spec.vary), "run_dir": spec.rel_dir,
                     "state": state, "result": row["result"], "success": row["success"],
                     "failure_reason": row["failure_reason"], "pid": row["pid"], "host": row["host"],
                     "worker_wall_s": _json_ready((info or {}).get("wall_s"))})
    data = {"schema_version": SWEEP_SCHEMA_VERSION, **plan.describe(), **extra, "runs": runs,
            "n_runs": len(runs), "skipped": outcome.skipped, "executed": len(outcome.executed),
            "complete": outcome.complete, "interrupted": outcome.interrupted, "csv": SWEEP_CSV}
    return write_json_atomic(plan.out / SWEEP_JSON, data)


def progress_line(k: int, n: int, spec: RunSpec, info: dict) -> str:
    wall = info.get("wall_s")
    where = f"pid {info.get('pid')}" if info.get("pid") is not None else "no worker"
    reason = f" ({info['failure_reason']})" if info.get("failure_reason") and not info.get("success") else ""
    return (f"[{k}/{n}] {spec.describe()}: {info.get('result')}{reason}; {where}"
            + (f", {wall:.1f} s" if isinstance(wall, (int, float)) else ""))


def run_sweep(plan: SweepPlan, options: RunOptions, *, jobs: int, scheduler: str | None = None,
              executor: Executor | None = None, worker: Callable[[dict], dict] = execute_run,
              stream=None, on_done: Callable[[RunSpec, dict], None] | None = None) -> SweepOutcome:
    """Run the grid's pending runs, then rebuild sweep.csv and sweep.json from the run folders.

    ``executor`` (tests) replaces the pool / cluster of ``open_executor``; ``worker`` the run
    function. sweep.json is rewritten after every finished run. A Ctrl-C cancels the runs not
    started (the running ones end as ``interrupted``) and still writes both files.
    """
    stream = stream if stream is not None else sys.stdout
    plan.out.mkdir(parents=True, exist_ok=True)
    pending, states = pending_runs(plan)
    extra = {"mode": "in_process" if options.in_process else "ros", "scheduler": scheduler,
             "jobs": None if scheduler else local_workers(jobs, max(1, len(pending))),
             "started_unix": time.time()}
    outcome = SweepOutcome(plan, collect_rows(plan), states, {})
    write_sweep_json(outcome, extra)
    where = f"on the Dask cluster at {scheduler}" if scheduler else f"on {extra['jobs']} worker process(es)"
    print(f"sweep: {len(plan.specs)} runs, {len(plan.specs) - len(pending)} already done, {len(pending)} to run "
          f"{where}", file=stream, flush=True)
    n_done = 0
    index = {s.rel_dir: i for i, s in enumerate(plan.specs)}

    def finished(spec: RunSpec, info: dict) -> None:
        nonlocal n_done
        n_done += 1
        outcome.executed[spec.rel_dir] = info
        print(progress_line(n_done, len(pending), spec, info), file=stream, flush=True)
        outcome.rows[index[spec.rel_dir]] = run_row(plan, spec)
        write_sweep_json(outcome, extra)
        if on_done is not None:
            on_done(spec, info)

    try:
        if pending:
            with sigterm_as_interrupt():
                _run_all(plan, pending, options, jobs, scheduler, executor, worker, finished)
    except KeyboardInterrupt:
        outcome.interrupted = True
        print("sweep interrupted: runs not started are left for a resumed sweep", file=sys.stderr)
    outcome.rows = collect_rows(plan)
    write_csv(plan, outcome.rows)
    extra["finished_unix"] = time.time()
    write_sweep_json(outcome, extra)
    return outcome


def _run_all(plan: SweepPlan, pending: Sequence[RunSpec], options: RunOptions, jobs: int, scheduler: str | None,
             executor: Executor | None, worker: Callable[[dict], dict], finished) -> None:
    if executor is not None:
        run_pending(plan, pending, executor, options, worker, finished)
    else:
        with open_executor(jobs, len(pending), scheduler) as ex:
            run_pending(plan, pending, ex, options, worker, finished)


def summary_table(rows: Sequence[dict], vary_keys: Sequence[str] = ()) -> str:
    """Text table per (lambda, varied values): successes, median traversal / blind time, unintended exits."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["lambda"], *(r.get(k) for k in vary_keys)), []).append(r)

    def med(values):
        vals = sorted(v for v in values if v is not None)
        if not vals:
            return "-"
        mid = len(vals) // 2
        return f"{(vals[mid] if len(vals) % 2 else (vals[mid - 1] + vals[mid]) / 2):.2f}"

    header = ("lambda", *vary_keys, "succeeded", "traversal [s] (median)", "blind [s] (median)",
              "unintended (median)")
    table = [header]
    for key, rs in groups.items():
        ok = sum(bool(r["success"]) for r in rs)
        table.append((value_label(key[0]), *(str(v) for v in key[1:]), f"{ok}/{len(rs)}",
                      med(r["traversal_time_s"] for r in rs), med(r["blind_time_s"] for r in rs),
                      med(r["unintended_transitions"] for r in rs)))
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in table]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
