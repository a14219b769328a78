"""report.md: a run folder's scenario, metrics, key events and files, and a folder summary of many runs.

:func:`run_report` reads metrics.json, events.jsonl and the resolved scenario of one run folder
(both kinds of run write it at their end, failed and interrupted ones too, via
:func:`try_run_report`); :func:`summary_report` summarises a list of run folders into a parent
folder (compare, sweep); :func:`compare_report` does so for a compare folder from its
compare.json. Only reads files (no rclpy, no matplotlib).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from blind_planner.files import write_text_atomic
from blind_planner.views.run_folder import compare_run_dirs, read_events_file, read_scenario

REPORT_FILE = "report.md"
FIGURE_FILE = "figure.png"
#: Events listed in a run report (besides blind tile entries and blind modes); the others are routine.
KEY_EVENTS = ("goal_accepted", "goal_applied", "goal_rejected", "sight_lost", "sight_regained", "replanned",
              "unintended_transition", "dropout", "status_error", "node_died", "message_rejected",
              "pose_conflict", "recorder_unmatched", "target_reached", "run_end_decided")
BLIND_MODES = ("BLIND_OPEN_LOOP", "RECOVER")
#: Longest event list in a report: the first ones and the last ones, the middle elided.
MAX_EVENTS = 40
_TAIL_EVENTS = 10

#: (metrics.json key, row label, unit) of the metrics table.
METRIC_ROWS = (
    ("result", "result", ""),
    ("failure_reason", "failure reason", ""),
    ("traversal_time_s", "traversal time", "s"),
    ("blind_time_s", "blind time", "s"),
    ("blind_tiles_entered", "blind tiles entered", ""),
    ("blind_region_entries", "blind region entries", ""),
    ("tiles_visited", "tiles visited", ""),
    ("replans", "replans", ""),
    ("identified_tiles", "identified tiles", ""),
    ("tiles_crossed_on_prediction", "tiles crossed on their prediction", ""),
    ("dropouts", "pose dropouts", ""),
    ("unintended_transitions", "unintended transitions", ""),
    ("status_errors", "status errors", ""),
    ("rejected_messages", "rejected messages", ""),
    ("final_error_m", "final distance to the goal", "m"),
    ("sim_time_s", "sim time at the end", "s"),
    ("steps", "control steps", ""),
    ("wall_time_s", "wall time", "s"),
    ("real_time_factor", "real-time factor", ""),
)


def _fmt(value: Any, unit: str = "") -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        text = f"{value:.3f}".rstrip("0").rstrip(".") if abs(value) < 1e6 else f"{value:.3g}"
    elif isinstance(value, list):
        text = " → ".join(str(v) for v in value[:12]) + (f" … ({len(value)} in all)" if len(value) > 12 else "")
    else:
        text = str(value)
    return f"{text} {unit}".strip() if unit else text


def _cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _box(bounds: Any) -> str:
    return " × ".join(f"[{lo:g}, {hi:g}]" for lo, hi in bounds)


def _point(p: Any) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


def scenario_lines(s: dict) -> list[str]:
    """The scenario in a few lines (workspace, start and target, blind regions, risk, time limit)."""
    risk, control, sim, gate = (s.get(k) or {} for k in ("risk", "control", "sim", "gate"))
    blind = s.get("blind_regions") or []
    lines = [f"- scenario `{s.get('name', '?')}`, dynamics `{s.get('dynamics', '?')}`, "
             f"workspace {_box(s['workspace'])}" if "workspace" in s else f"- scenario `{s.get('name', '?')}`",
             f"- start {_point(s.get('start', []))} → target {_point(s.get('target', []))} "
             f"(tolerance {s.get('target_tolerance', '?')} m)",
             f"- blind regions: {'; '.join(_box(b) for b in blind) if blind else 'none'}",
             f"- risk: λ = {risk.get('lambda', '?')}, cost model `{risk.get('cost_model', '?')}`, "
             f"estimator `{risk.get('estimator', '?')}`, schedule `{risk.get('schedule', '?')}`",
             f"- control at {control.get('rate_hz', '?')} Hz, sim time limit {sim.get('max_sim_time', '?')} s, "
             f"lockstep {'on' if sim.get('lockstep') else 'off'}"]
    if float(gate.get("drop_probability") or 0) > 0 or float(gate.get("noise_std") or 0) > 0:
        lines.append(f"- gate: drop probability {gate.get('drop_probability')}, noise {gate.get('noise_std')} m, "
                     f"dropouts bridged up to {control.get('max_dropout_steps', 0)} steps")
    for change in s.get("goal_changes") or []:
        lines.append(f"- goal change at {change.get('at_s')} s to {_point(change.get('goal', []))}")
    return lines


def metrics_table(metrics: dict) -> list[str]:
    """Markdown table of the main metrics."""
    rows = ["| metric | value |", "|---|---|"]
    for key, label, unit in METRIC_ROWS:
        if key in metrics:
            rows.append(f"| {label} | {_cell(_fmt(metrics[key], unit))} |")
    rows.append(f"| kind of run | {'in process' if metrics.get('mode_of_run') == 'in_process' else 'ROS nodes'} |")
    return rows


def key_events(events: Sequence[dict]) -> list[dict]:
    """The events that mattered: goals, sight lost and regained, replans, unintended transitions,
    dropouts, errors, blind tiles entered, blind modes, the target and the run's end."""
    out = []
    for e in events:
        name = e.get("event")
        if name in KEY_EVENTS or (name == "tile_entered" and e.get("blind")) or (
                name == "mode_changed" and e.get("mode") in BLIND_MODES):
            out.append(e)
    return out


def _short(value: Any) -> str:
    """Compact text of an event field: floats to 4 significant digits, lists and dicts inline."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_short(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{_short(v)}" for k, v in value.items()) + "}"
    return str(value)


def _details(e: dict) -> str:
    skip = {"event", "t", "stamp_ns", "node", "message", "solve_time_s"}   # wall-clock fields say little here
    parts = [str(e["message"])] if e.get("message") else []
    parts += [f"{k}={_short(v)}" for k, v in sorted(e.items()) if k not in skip and v is not None]
    text = "; ".join(parts)
    if e.get("node"):
        text = f"{e['node']}: {text}" if text else str(e["node"])
    return text if len(text) <= 140 else text[:137] + "..."


def events_table(events: Sequence[dict]) -> list[str]:
    """Markdown table of ``events`` (the middle elided beyond :data:`MAX_EVENTS`)."""
    if not events:
        return ["(none recorded)"]
    rows = ["| t [s] | event | details |", "|---|---|---|"]
    shown = list(events)
    elided = 0
    if len(shown) > MAX_EVENTS:
        elided = len(shown) - MAX_EVENTS
        shown = shown[:MAX_EVENTS - _TAIL_EVENTS] + [None] + shown[-_TAIL_EVENTS:]
    for e in shown:
        if e is None:
            rows.append(f"| … | {elided} more | |")
            continue
        t = "–" if e.get("t") is None else f"{float(e['t']):.2f}"
        rows.append(f"| {t} | {_cell(e.get('event'))} | {_cell(_details(e))} |")
    return rows


def _rel(path: Path, base: Path) -> str:
    return Path(os.path.relpath(path, base)).as_posix()


def find_figure(run_dir: Path) -> Path | None:
    """The figure showing this run: ``figure.png`` in the run folder, else in its parent (compare, sweep)."""
    for candidate in (run_dir / FIGURE_FILE, run_dir.parent / FIGURE_FILE):
        if candidate.is_file():
            return candidate
    return None


def run_markdown(run_dir: str | Path, figure: str | Path | None = None) -> str:
    """The text of a run folder's report.md."""
    run_dir = Path(run_dir)
    metrics_path = run_dir / "metrics.json"
    metrics = json.loads(metrics_path.read_text(encoding="utf-8")) if metrics_path.exists() else None
    try:
        scenario = read_scenario(run_dir, metrics)
    except Exception:   # noqa: BLE001 - a report says what it lacks rather than fail
        scenario = None
    events = read_events_file(run_dir / "events.jsonl")
    result = "unfinished" if metrics is None else metrics.get("result", "?")
    name = scenario.get("name", run_dir.name) if scenario else run_dir.name
    out = [f"# Run report: {name} — {result}", "", f"Run folder `{run_dir.name}`.", "", "## Scenario", ""]
    out += scenario_lines(scenario) if scenario else ["(no resolved scenario in the folder)"]
    out += ["", "## Metrics", ""]
    out += metrics_table(metrics) if metrics else ["metrics.json is missing: the run did not finish its record."]
    important = key_events(events)
    out += ["", f"## Events that mattered ({len(important)} of {len(events)}; all in [events.jsonl](events.jsonl))",
            ""]
    out += events_table(important)
    figure = Path(figure) if figure is not None else find_figure(run_dir)
    out += ["", "## Files", ""]
    if figure is not None:
        out.append(f"- figure: [{figure.name}]({_rel(figure, run_dir)})")
    else:
        out.append(f"- figure: not drawn yet (`blind-planner plot {run_dir}` writes `{FIGURE_FILE}` here)")
    if (run_dir / "bag").is_dir():
        out.append("- bag: [bag/](bag/) (rosbag2, MCAP: `ros2 bag info`, Foxglove)")
    elif metrics is not None and metrics.get("mode_of_run") == "in_process":
        out.append("- bag: none (in-process run)")
    else:
        out.append("- bag: none (recorded without `--record`)")
    for name, what in (("trajectory.csv", "one row per control step"), ("events.jsonl", "every event"),
                       ("views.jsonl", "abstraction and policy versions"), ("metrics.json", "all metrics"),
                       ("scenario.resolved.yaml", "the resolved scenario")):
        if (run_dir / name).exists():
            out.append(f"- [{name}]({name}): {what}")
    return "\n".join(out) + "\n"


def run_report(run_dir: str | Path, figure: str | Path | None = None) -> Path:
    """Write ``run_dir/report.md`` (:func:`run_markdown`); return its path."""
    return write_text_atomic(Path(run_dir) / REPORT_FILE, run_markdown(run_dir, figure))


def try_run_report(run_dir: str | Path) -> Path | None:
    """:func:`run_report` for the end of a run: a failure is reported on stderr, never raised
    (the run's own record is already written)."""
    try:
        return run_report(run_dir)
    except Exception as exc:   # noqa: BLE001
        print(f"warning: could not write {Path(run_dir) / REPORT_FILE}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return None


def _flatten(d: Any, prefix: str = "") -> dict[str, str]:
    if isinstance(d, dict):
        out: dict[str, str] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: json.dumps(d, sort_keys=True)}


def varying_keys(scenarios: Sequence[dict | None], limit: int = 4) -> list[str]:
    """Dotted scenario keys whose values differ between the runs (what a compare or sweep varied)."""
    flat = [_flatten(s) for s in scenarios if s]
    if len(flat) < 2:
        return []
    keys = sorted(set().union(*flat))
    return [k for k in keys if len({f.get(k) for f in flat}) > 1][:limit]


def _route(metrics: dict) -> str:
    return "through blind region" if (metrics.get("blind_tiles_entered") or 0) > 0 else "around blind region"


def summary_markdown(folder: str | Path, run_dirs: Sequence[str | Path], title: str | None = None) -> str:
    """The text of a folder summary: one table row per run folder, linked to its report."""
    folder = Path(folder)
    runs = []
    for d in map(Path, run_dirs):
        m_path = d / "metrics.json"
        metrics = json.loads(m_path.read_text(encoding="utf-8")) if m_path.exists() else None
        runs.append((d, metrics, (metrics or {}).get("scenario")))
    keys = varying_keys([s for _, _, s in runs])
    done = sum(1 for _, m, _ in runs if m is not None)
    ok = sum(1 for _, m, _ in runs if m is not None and m.get("success"))
    out = [f"# {title or 'Summary of ' + folder.name}", "", f"{len(runs)} runs, {done} finished, {ok} succeeded.", ""]
    scen = next((s for _, _, s in runs if s), None)
    if scen:
        varied = f"; varied across the runs: {', '.join(f'`{k}`' for k in keys)}" if keys else ""
        out += [f"Scenario (as in the first run{varied}):", ""]
        out += scenario_lines(scen) + [""]
    header = ["run", *keys, "route", "result", "traversal [s]", "blind [s]", "blind tiles", "replans",
              "final error [m]"]
    out += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for d, m, s in runs:
        flat = _flatten(s) if s else {}
        report = d / REPORT_FILE
        link = f"[{d.name}]({_rel(report if report.exists() else d, folder)})"
        if m is None:
            cells = [link, *("–" for _ in keys), "–", "not finished", "–", "–", "–", "–", "–"]
        else:
            cells = [link, *(flat.get(k, "–") for k in keys), _route(m), str(m.get("result", "?")),
                     _fmt(m.get("traversal_time_s")), _fmt(m.get("blind_time_s")), _fmt(m.get("blind_tiles_entered")),
                     _fmt(m.get("replans")), _fmt(m.get("final_error_m"))]
        out.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    failed = [(d, m) for d, m, _ in runs if m is not None and not m.get("success")]
    if failed:
        out += ["", "Failures:", ""]
        out += [f"- `{d.name}`: {m.get('result')}: {m.get('failure_reason')}" for d, m in failed]
    figure = folder / FIGURE_FILE
    out += ["", f"Figure: [{FIGURE_FILE}]({FIGURE_FILE})" if figure.is_file() else
            f"Figure: not drawn yet (`blind-planner plot {folder}` writes `{FIGURE_FILE}` here)."]
    return "\n".join(out) + "\n"


def summary_report(folder: str | Path, run_dirs: Sequence[str | Path], title: str | None = None) -> Path:
    """Write ``folder/report.md`` summarising ``run_dirs`` (a compare or sweep folder); return its path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return write_text_atomic(folder / REPORT_FILE, summary_markdown(folder, run_dirs, title))


def compare_report(folder: str | Path) -> Path:
    """:func:`summary_report` for a compare folder, from its compare.json."""
    folder = Path(folder)
    return summary_report(folder, compare_run_dirs(folder), f"Comparison: {folder.name}")


def try_compare_report(folder: str | Path) -> Path | None:
    """:func:`compare_report` while a compare goes on: a failure is reported on stderr, never raised."""
    try:
        return compare_report(folder)
    except Exception as exc:   # noqa: BLE001
        print(f"warning: could not write {Path(folder) / REPORT_FILE}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return None
