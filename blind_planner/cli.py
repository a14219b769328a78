"""The ``blind-planner`` command: validate a scenario, run it, compare lambdas, inspect topics.

Exit status: 0 success, 1 a run failed (or was interrupted), 2 a bad scenario or bad arguments
(argparse's own errors included). Scenarios are validated before any process starts.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from blind_planner.errors import ConfigError
from blind_planner.run.recording import write_json_atomic
from blind_planner.scenario.config import Scenario

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", required=True, metavar="FILE", help="scenario YAML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                   help="override one scenario value (YAML syntax), e.g. --set risk.lambda=300; repeatable")


def _add_run_args(p: argparse.ArgumentParser) -> None:
    from blind_planner.run.orchestrator import DEFAULT_STARTUP_TIMEOUT_S, DEFAULT_WALL_LIMIT_S
    from blind_planner.run.processes import LAUNCHERS

    p.add_argument("--out", required=True, metavar="DIR", help="run folder (created; files are overwritten)")
    p.add_argument("--no-progress", action="store_true", help="no progress line (it only shows on a terminal)")
    p.add_argument("--record", action=argparse.BooleanOptionalAction, default=True,
                   help="write a rosbag2 (MCAP) recording to DIR/bag (default: on)")
    p.add_argument("--wall-limit", type=float, default=DEFAULT_WALL_LIMIT_S, metavar="S",
                   help=f"end the run as timeout after S wall seconds (0: no limit; default {DEFAULT_WALL_LIMIT_S:g})")
    p.add_argument("--startup-timeout", type=float, default=DEFAULT_STARTUP_TIMEOUT_S, metavar="S",
                   help=f"seconds the nodes get to join the ROS graph (default {DEFAULT_STARTUP_TIMEOUT_S:g})")
    p.add_argument("--launcher", choices=LAUNCHERS, default="auto",
                   help="node executables: installed (lib/blind_planner), module (python -m), or auto "
                        "(installed when present)")
    p.add_argument("--in-process", action="store_true",
                   help="run the same per-step logic in this process without ROS (fast; no bag, no node logs)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``blind-planner`` (all subcommands)."""
    from blind_planner.run import topics_cli
    from blind_planner.views import plot_cli

    parser = argparse.ArgumentParser(
        prog="blind-planner",
        description="Risk-aware motion planning under unknown dynamics with hybrid observations.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("validate", help="validate a scenario and print it resolved (defaults filled in)")
    _add_scenario_args(p)

    p = sub.add_parser("run", help="run the closed loop once and record it")
    _add_scenario_args(p)
    _add_run_args(p)

    p = sub.add_parser("compare", help="one run per risk.lambda value, then a comparison table")
    _add_scenario_args(p)
    p.add_argument("--lambdas", type=float, nargs="+", required=True, metavar="L", help="risk.lambda values")
    _add_run_args(p)

    p = sub.add_parser("sweep", help="a grid of runs (lambdas x seeds x --vary values) in parallel, sweep.csv, a plot")
    _add_scenario_args(p)
    p.add_argument("--lambdas", type=float, nargs="+", required=True, metavar="L", help="risk.lambda values")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="seeds per point (default 1): seed s sets risk.seed, sim.seed and gate.seed to s")
    p.add_argument("--first-seed", type=int, default=0, metavar="S", help="first seed (default 0): seeds S..S+N-1")
    p.add_argument("--vary", action="append", default=[], metavar="KEY.PATH=V1,V2,...",
                   help="also sweep this scenario key over these values (YAML each); repeatable (a product)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="local worker processes (default and at most: one per core); ignored with --scheduler")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on a Dask distributed cluster, e.g. tcp://host:8786 (instead of local processes)")
    _add_run_args(p)

    # Declared by the tool (blind_planner/tools/calibration.py), which parses every argument after the
    # command name; cli.py does not import tools (docs/ARCHITECTURE.md §0), so it runs it as a child process.
    sub.add_parser("calibrate", add_help=False,
                   help="calibration study of the blind-tile exit probabilities: seeded closed loops and "
                        "true-dynamics replays -> traversals.csv, reliability.png, report.md (--help for options)")

    topics_cli.add_parser(sub)
    plot_cli.add_parser(sub)
    from blind_planner.run import bag_repair, replay  # neither imports rclpy here
    replay.add_parser(sub)
    bag_repair.add_parser(sub)
    return parser


def _load(args: argparse.Namespace, extra: Sequence[str] = ()) -> Scenario:
    """The scenario of ``--scenario`` with the ``--set`` overrides (and ``extra`` ones).

    Raises ConfigError; :func:`main` turns it into exit status 2.
    """
    return Scenario.load(args.scenario, list(args.overrides) + list(extra))


def out_dir(path: str | Path, key: str = "--out") -> Path:
    """The run or comparison folder ``path``, created; ConfigError (exit 2) naming ``key`` when it
    names an existing file or cannot be created."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(key, f"{path} exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(key, f"cannot create the folder {path}: {exc.strerror}") from None
    return path


def cmd_validate(args: argparse.Namespace) -> int:
    import yaml

    scenario = _load(args)
    sys.stdout.write(yaml.safe_dump(scenario.data, sort_keys=False))
    return EXIT_OK


def _run_one(scenario: Scenario, out: Path, args: argparse.Namespace):
    from blind_planner.run import orchestrator

    if getattr(args, "in_process", False):
        from blind_planner.run.in_process import run_to_folder
        return run_to_folder(scenario, out)

    return orchestrator.run(scenario, out, record=args.record, progress=not args.no_progress,
                            wall_limit_s=args.wall_limit or None, startup_timeout_s=args.startup_timeout,
                            launcher=args.launcher)


def cmd_run(args: argparse.Namespace) -> int:
    from blind_planner.run.orchestrator import summary_line

    scenario = _load(args)
    outcome = _run_one(scenario, out_dir(args.out), args)
    print(summary_line(outcome.metrics))
    print(f"run folder: {args.out}")
    return EXIT_OK if outcome.success else EXIT_FAILED


def lambda_label(value: float) -> str:
    """Folder-safe text of a lambda value: 1.0 -> '1', 300.0 -> '300', 0.5 -> '0.5'."""
    return f"{value:g}"


def yaml_float(value: float) -> str:
    """Float text that YAML 1.1 (PyYAML) reads back as a float: 1e-05 -> '1.0e-05'."""
    text = repr(float(value))
    if "e" in text:
        mantissa, exp = text.split("e")
        text = f"{mantissa if '.' in mantissa else mantissa + '.0'}e{exp if exp[0] in '+-' else '+' + exp}"
    return text


def compare_entry(lam: float, run_dir: Path, metrics: dict) -> dict:
    """One compare.json entry: the run's metrics without the scenario, plus lambda and folder."""
    entry = {k: v for k, v in metrics.items() if k != "scenario"}
    entry["lambda"] = lam
    entry["run_dir"] = str(run_dir)
    return entry


def compare_table(entries: Sequence[dict]) -> str:
    """Text table: lambda, route (through the blind region or around it), times, result."""
    def num(v):
        return "-" if v is None else f"{v:.2f}"

    header = ("lambda", "route", "traversal [s]", "blind [s]", "blind tiles", "result")
    rows = [header]
    for e in entries:
        route = "through blind region" if (e.get("blind_tiles_entered") or 0) > 0 else "around blind region"
        rows.append((lambda_label(e["lambda"]), route, num(e.get("traversal_time_s")), num(e.get("blind_time_s")),
                     str(e.get("blind_tiles_entered")), e.get("result", "?")))
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def cmd_compare(args: argparse.Namespace) -> int:
    from blind_planner.run.progress import RunsProgress
    from blind_planner.run.results import RunResult
    from blind_planner.views.report import try_compare_report

    # every scenario is validated before the first run starts
    scenarios = [(lam, _load(args, [f"risk.lambda={yaml_float(lam)}"])) for lam in args.lambdas]
    out = out_dir(args.out)
    entries: list[dict] = []
    all_ok = True
    progress = RunsProgress(len(scenarios), enabled=not args.no_progress)   # runs done and ETA, on a terminal
    for lam, scenario in scenarios:
        run_dir = out / f"lambda_{lambda_label(lam)}"
        print(f"== lambda = {lambda_label(lam)} -> {run_dir}", flush=True)
        outcome = _run_one(scenario, run_dir, args)
        entries.append(compare_entry(lam, run_dir, outcome.metrics))
        write_json_atomic(out / "compare.json", entries)
        try_compare_report(out)   # out/report.md: a summary of the runs so far
        progress.done(len(entries))
        all_ok = all_ok and outcome.success
        if outcome.result is RunResult.INTERRUPTED:
            print("interrupted: the remaining runs are skipped", file=sys.stderr)
            all_ok = False
            break
    print(compare_table(entries))
    print(f"comparison: {out / 'compare.json'}")
    return EXIT_OK if all_ok and len(entries) == len(scenarios) else EXIT_FAILED


def cmd_sweep(args: argparse.Namespace) -> int:
    """``blind-planner sweep``: see blind_planner/run/sweep.py; exit 0 when every run has a final result
    (successful or not), 1 when a run errored, was interrupted or is missing, 2 for bad input."""
    import os

    from blind_planner.run import sweep
    from blind_planner.run.progress import RunsProgress
    from blind_planner.views.sweep_plot import write_sweep_plot

    if args.jobs is not None and args.jobs < 1:
        raise ConfigError("--jobs", f"must be at least 1, got {args.jobs}")
    plan = sweep.plan_sweep(args.scenario, args.lambdas, args.seeds, args.out, first_seed=args.first_seed,
                            overrides=args.overrides, vary_texts=args.vary)
    options = sweep.RunOptions(in_process=args.in_process, record=args.record, wall_limit_s=args.wall_limit or None,
                               startup_timeout_s=args.startup_timeout, launcher=args.launcher)
    progress = RunsProgress(len(sweep.pending_runs(plan)[0]), enabled=not args.no_progress)  # on a terminal
    outcome = sweep.run_sweep(plan, options, jobs=args.jobs or os.cpu_count() or 1, scheduler=args.scheduler,
                              on_done=lambda spec, info: progress.done(progress.count + 1))
    name = plan.expected[plan.specs[0].rel_dir].get("name", Path(args.scenario).stem)
    ok = outcome.complete
    try:
        plot = write_sweep_plot(outcome.rows, plan.out / sweep.SWEEP_PLOT, plan.vary_keys, title=f"sweep: {name}")
        print(f"plot: {plot}")
    except Exception as exc:   # noqa: BLE001 - the sweep's data is written; say what went wrong
        print(f"could not draw {plan.out / sweep.SWEEP_PLOT}: {type(exc).__name__}: {exc}", file=sys.stderr)
        ok = False
    try:
        from blind_planner.views.report import summary_report
        summary_report(plan.out, [plan.run_dir(s) for s in plan.specs], f"Sweep: {name}")
    except Exception as exc:   # noqa: BLE001
        print(f"warning: could not write {plan.out / 'report.md'}: {type(exc).__name__}: {exc}", file=sys.stderr)
    print(sweep.summary_table(outcome.rows, plan.vary_keys))
    print(f"sweep: {plan.out / sweep.SWEEP_CSV} ({len(outcome.rows)} runs, {outcome.skipped} resumed), "
          f"{plan.out / sweep.SWEEP_JSON}")
    return EXIT_OK if ok else EXIT_FAILED


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``blind-planner``; returns the exit status."""
    parser = build_parser()
    try:
        args, rest = parser.parse_known_args(argv)
        if rest and args.command != "calibrate":   # calibrate's arguments are the tool's (cmd_calibrate)
            parser.error(f"unrecognized arguments: {' '.join(rest)}")
    except SystemExit as exc:  # argparse: 2 on a usage error, 0 for --help
        return int(exc.code) if isinstance(exc.code, int) else EXIT_USAGE
    args.tool_args = rest
    commands = {"validate": cmd_validate, "run": cmd_run, "compare": cmd_compare, "topics": _cmd_topics,
                "plot": _cmd_plot, "sweep": cmd_sweep, "calibrate": cmd_calibrate}
    commands.update(replay=_cmd_replay, repair=_cmd_repair)
    try:
        return commands[args.command](args)
    except ConfigError as exc:   # a bad scenario or override, in any subcommand: the one place for status 2
        print(exc, file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:  # before the orchestrator took over the signals, or in a tool
        print("interrupted", file=sys.stderr)
        return EXIT_FAILED


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``blind-planner calibrate``: ``python -m blind_planner.tools.calibration`` with the same arguments, in a
    child process (cli.py imports no tools, docs/ARCHITECTURE.md §0); its exit status: 0 done, 2 bad
    arguments (its message names the argument)."""
    import subprocess

    return subprocess.call([sys.executable, "-m", "blind_planner.tools.calibration", *args.tool_args])


def _cmd_replay(args: argparse.Namespace) -> int:
    from blind_planner.run import replay

    return replay.run(args)


def _cmd_repair(args: argparse.Namespace) -> int:
    from blind_planner.run import bag_repair

    return bag_repair.run(args)


def _cmd_topics(args: argparse.Namespace) -> int:
    from blind_planner.run import topics_cli

    return topics_cli.run(args)


def _cmd_plot(args: argparse.Namespace) -> int:
    from blind_planner.views import plot_cli

    return plot_cli.run(args)


if __name__ == "__main__":
    raise SystemExit(main())
