"""A run folder, parsed: scenario, metrics, trajectory, events and the abstraction/policy history.

Only reads files (no rclpy, no matplotlib). :func:`load_run` raises :class:`RunFolderError`, whose
message names the path at fault, when the folder cannot be shown.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from blind_planner.errors import BlindPlannerError
from blind_planner.views.history import VIEWS_FILE, ViewHistory, read_views


class RunFolderError(BlindPlannerError):
    """A folder is missing or is not a (readable) run folder; the message names the path."""


@dataclass
class RunData:
    """What :func:`load_run` reads from one run folder."""

    path: Path
    scenario: dict
    metrics: dict | None
    t: np.ndarray                     # (N,) sim seconds
    x: np.ndarray                     # (N, n) true states
    observed: np.ndarray              # (N,) bool, the gate sent the pose
    events: list[dict] = field(default_factory=list)
    views: ViewHistory = field(default_factory=ViewHistory)

    @property
    def lam(self) -> float | None:
        """The run's ``risk.lambda``."""
        value = (self.scenario.get("risk") or {}).get("lambda")
        return None if value is None else float(value)

    @property
    def start(self) -> np.ndarray:
        return np.asarray(self.scenario["start"], dtype=float)

    @property
    def target(self) -> np.ndarray:
        return np.asarray(self.scenario["target"], dtype=float)

    @property
    def blind_regions(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """``(lo, hi)`` of each blind box."""
        out = []
        for bounds in self.scenario.get("blind_regions") or []:
            b = np.asarray(bounds, dtype=float)
            out.append((b[:, 0], b[:, 1]))
        return out

    @property
    def workspace(self) -> tuple[np.ndarray, np.ndarray]:
        b = np.asarray(self.scenario["workspace"], dtype=float)
        return b[:, 0], b[:, 1]

    @property
    def end_time(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    def first_event(self, name: str, **match: Any) -> dict | None:
        """The first event called ``name`` whose fields equal ``match`` (and that has a time)."""
        for e in self.events:
            if e.get("event") == name and e.get("t") is not None and all(e.get(k) == v for k, v in match.items()):
                return e
        return None


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise RunFolderError(f"{path}: cannot be read as JSON ({exc})") from None


def read_events_file(path: Path) -> list[dict]:
    """events.jsonl lines (a torn last line, from a killed run, is ignored; a missing file is empty)."""
    if not path.exists():
        return []
    out = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for i, text in enumerate(lines):
        if not text.strip():
            continue
        try:
            out.append(json.loads(text))
        except json.JSONDecodeError:
            if i < len(lines) - 1:
                raise RunFolderError(f"{path}: line {i + 1} is not JSON") from None
    return out


def read_scenario(folder: Path, metrics: dict | None) -> dict:
    """The resolved scenario: metrics.json's copy, else scenario.resolved.yaml."""
    if metrics is not None and isinstance(metrics.get("scenario"), dict):
        return metrics["scenario"]
    path = folder / "scenario.resolved.yaml"
    if not path.exists():
        raise RunFolderError(f"{folder}: neither metrics.json nor scenario.resolved.yaml gives the scenario")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise RunFolderError(f"{path}: cannot be read ({exc})") from None
    if not isinstance(data, dict):
        raise RunFolderError(f"{path}: not a scenario mapping")
    return data


def read_trajectory_file(path: Path, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, x, observed)`` from trajectory.csv; rows without a state are skipped."""
    ts, xs, obs = [], [], []
    try:
        with open(path, newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                try:
                    x = [float(row[f"x{i + 1}"]) for i in range(n)]
                    t = float(row["t"])
                except (KeyError, TypeError, ValueError):
                    continue
                ts.append(t)
                xs.append(x)
                obs.append(row.get("observed") == "1")
    except OSError as exc:
        raise RunFolderError(f"{path}: cannot be read ({exc})") from None
    return np.asarray(ts, dtype=float), np.asarray(xs, dtype=float).reshape(-1, n), np.asarray(obs, dtype=bool)


def load_run(path: str | Path) -> RunData:
    """Parse a run folder; RunFolderError when it is missing or has no trajectory.csv."""
    folder = Path(path)
    if not folder.is_dir():
        raise RunFolderError(f"{folder}: no such run folder")
    traj = folder / "trajectory.csv"
    if not traj.is_file():
        raise RunFolderError(f"{folder}: no trajectory.csv (not a run folder?)")
    metrics = _read_json(folder / "metrics.json") if (folder / "metrics.json").exists() else None
    scenario = read_scenario(folder, metrics)
    for key in ("workspace", "start", "target"):
        if key not in scenario:
            raise RunFolderError(f"{folder}: the scenario has no {key!r}")
    n = len(scenario["start"])
    t, x, observed = read_trajectory_file(traj, n)
    views_path = folder / VIEWS_FILE
    views = read_views(views_path) if views_path.exists() else ViewHistory()
    return RunData(folder, scenario, metrics, t, x, observed, read_events_file(folder / "events.jsonl"), views)


def compare_run_dirs(folder: str | Path) -> list[Path]:
    """The run folders a compare folder's compare.json lists (resolved inside ``folder`` when moved)."""
    folder = Path(folder)
    entries = _read_json(folder / "compare.json")
    if not isinstance(entries, list):
        raise RunFolderError(f"{folder / 'compare.json'}: not a list of runs")
    out = []
    for e in entries:
        recorded = Path(str(e.get("run_dir", ""))) if isinstance(e, dict) else Path()
        local = folder / recorded.name
        out.append(local if local.is_dir() else recorded)
    return out


def expand_run_dirs(paths: list[str | Path]) -> list[Path]:
    """Run folders from the command line: a compare folder (compare.json, no trajectory.csv) stands for its runs."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / "trajectory.csv").exists() and (p / "compare.json").exists():
            out.extend(compare_run_dirs(p))
        else:
            out.append(p)
    return out
