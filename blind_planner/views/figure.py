"""The paper's Fig. 1 from run folders: one row per run, one panel per sim-time instant.

Each panel shows what the planner knew at that instant (views.jsonl): the partition, blind tiles
shaded, the start tile yellow, the target tile green, certified (blue), explorable (orange,
docs/ARCHITECTURE.md §4.11) and excluded (red) facet reachability arrows, the policy's nominal route
(red line), and the true trajectory so far (black).
Pure functions of the parsed folders (:mod:`blind_planner.views.run_folder`) returning a matplotlib
:class:`~matplotlib.figure.Figure` drawn on the Agg canvas (no pyplot, no display). States of more
than two dimensions are drawn in their first two coordinates.

Artists carry a ``gid`` saying what they are (``tile:<role>:<id>`` with role start, target, blind or
observed; ``certified``, ``explorable``, ``excluded``, ``route``, ``trajectory``, ``position``,
``blind_region``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from blind_planner.abstraction.document import CERTIFIED, EXCLUDED, EXPLORABLE
from blind_planner.geometry.boxes import facet_axis_side
from blind_planner.views.run_folder import RunData, RunFolderError, load_run

START_COLOR = "#ffe14d"       # yellow
TARGET_COLOR = "#6cc56c"      # green
BLIND_COLOR = "#bdbdbd"       # shaded
OBSERVED_COLOR = "#ffffff"
TILE_EDGE = "#5f5f5f"
CERTIFIED_COLOR = "#1f4fd1"   # blue
EXCLUDED_COLOR = "#d62728"    # red
EXPLORABLE_COLOR = "#ff8c1a"  # orange
ROUTE_COLOR = "red"
TRAJECTORY_COLOR = "black"
FORMATS = (".png", ".svg", ".pdf")
PANEL_INCHES = 4.0


def default_times(run: RunData) -> list[tuple[float, str]]:
    """Three instants from the run's own record: its start, its first blind entry (the first sight
    lost that is not a dropout, else the first blind tile entered) or, on a run that never goes
    blind, the decision point (the closest approach to a blind region), and its end."""
    start = float(run.t[0]) if len(run.t) else 0.0
    end = run.end_time
    entry = run.first_event("sight_lost", dropped=False) or run.first_event("tile_entered", blind=True)
    if entry is not None:
        return [(start, "start"), (float(entry["t"]), "blind entry"), (end, "end")]
    return [(start, "start"), (decision_point(run), "decision point"), (end, "end")]


def decision_point(run: RunData) -> float:
    """Sim time of the trajectory's closest approach to a blind region (mid-run without one, or when
    that approach is at the very start or end)."""
    start = float(run.t[0]) if len(run.t) else 0.0
    end = run.end_time
    middle = 0.5 * (start + end)
    if not run.blind_regions or len(run.t) == 0:
        return middle
    dist = np.full(len(run.t), np.inf)
    for lo, hi in run.blind_regions:
        gap = np.maximum(np.maximum(lo - run.x, run.x - hi), 0.0)
        dist = np.minimum(dist, np.linalg.norm(gap, axis=1))
    t = float(run.t[int(np.argmin(dist))])
    margin = 0.05 * (end - start)
    return t if start + margin < t < end - margin else middle


def _locate(tiles: list[dict], x: np.ndarray) -> int | None:
    """Tile containing ``x`` (half-open boxes first, as ``Abstraction.locate``)."""
    closed = None
    for tile in tiles:
        lo, hi = np.asarray(tile["lo"]), np.asarray(tile["hi"])
        if np.all(x >= lo) and np.all(x < hi):
            return tile["id"]
        if closed is None and np.all(x >= lo) and np.all(x <= hi):
            closed = tile["id"]
    return closed


def _facet_center(tile: dict, k: int) -> np.ndarray:
    lo, hi = np.asarray(tile["lo"], dtype=float), np.asarray(tile["hi"], dtype=float)
    axis, side = facet_axis_side(k)
    c = 0.5 * (lo + hi)
    c[axis] = hi[axis] if side else lo[axis]
    return c


def route_points(tiles: dict[int, dict], policy: dict) -> np.ndarray:
    """Tile centres and exit-facet midpoints along the policy's route, ``(k, 2)``."""
    pts = []
    facets = list(policy.get("route_facets") or [])
    for i, tid in enumerate(policy["route"]):
        tile = tiles.get(tid)
        if tile is None:
            break
        pts.append(0.5 * (np.asarray(tile["lo"], dtype=float) + np.asarray(tile["hi"], dtype=float)))
        if i < len(facets) and facets[i] is not None:
            pts.append(_facet_center(tile, int(facets[i])))
    return np.asarray(pts, dtype=float)[:, :2] if pts else np.zeros((0, 2))


def _arrows(tiles: list[dict], label: str) -> tuple[np.ndarray, np.ndarray]:
    """Arrow tails and vectors (inside each tile, centre toward the facet) of the facets labelled ``label``."""
    tails, vecs = [], []
    for tile in tiles:
        lo, hi = np.asarray(tile["lo"], dtype=float)[:2], np.asarray(tile["hi"], dtype=float)[:2]
        c, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        for k, lab in enumerate(tile.get("facets", [])):
            axis, side = facet_axis_side(k)
            if lab != label or axis >= 2:
                continue
            d = np.zeros(2)
            d[axis] = 1.0 if side else -1.0
            tails.append(c + 0.15 * half[axis] * d)
            vecs.append(0.6 * half[axis] * d)
    return np.asarray(tails).reshape(-1, 2), np.asarray(vecs).reshape(-1, 2)


def view_limits(runs: Sequence[RunData], margin_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)`` of the part of the workspace that matters (trajectories, start and target tiles,
    goals, blind regions, with ``margin_m`` around them), the same for every panel so that they compare."""
    pts = []
    for run in runs:
        pts += [run.x[:, :2], run.start[None, :2], run.target[None, :2]]
        last = run.views.abstractions[-1] if run.views.abstractions else None
        if last is not None:
            ends = {_locate(last["tiles"], run.start), last.get("target_tile")}
            pts += [np.asarray([t["lo"][:2], t["hi"][:2]], dtype=float) for t in last["tiles"] if t["id"] in ends]
        pts += [np.stack([lo[:2], hi[:2]]) for lo, hi in run.blind_regions]
        pts += [np.asarray(p["goal"], dtype=float)[None, :2] for p in run.views.policies if p.get("goal")]
    pts = np.concatenate([p for p in pts if len(p)])
    ws_lo = np.max([r.workspace[0][:2] for r in runs], axis=0)
    ws_hi = np.min([r.workspace[1][:2] for r in runs], axis=0)
    lo = np.maximum(pts.min(axis=0) - margin_m, ws_lo)
    hi = np.minimum(pts.max(axis=0) + margin_m, ws_hi)
    return lo, hi


def draw_panel(ax, run: RunData, t_s: float, title: str,
               limits: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """One panel: the run as known at sim time ``t_s`` (``limits``: the view box, default the workspace)."""
    stamp = int(round(t_s * 1e9))
    abstraction = run.views.abstraction_at(stamp)
    policy = run.views.policy_at(stamp)
    if abstraction is not None:
        tiles = abstraction["tiles"]
        start_tile = _locate(tiles, run.start)
        target_tile = abstraction.get("target_tile")
        for tile in tiles:
            lo, hi = np.asarray(tile["lo"], dtype=float)[:2], np.asarray(tile["hi"], dtype=float)[:2]
            if tile["id"] == start_tile:
                role, color = "start", START_COLOR
            elif tile["id"] == target_tile:
                role, color = "target", TARGET_COLOR
            elif tile["blind"]:
                role, color = "blind", BLIND_COLOR
            else:
                role, color = "observed", OBSERVED_COLOR
            ax.add_patch(Rectangle(tuple(lo), *(hi - lo), facecolor=color, edgecolor=TILE_EDGE, linewidth=0.6,
                                   gid=f"tile:{role}:{tile['id']}", zorder=1))
        for label, color in ((CERTIFIED, CERTIFIED_COLOR), (EXPLORABLE, EXPLORABLE_COLOR), (EXCLUDED, EXCLUDED_COLOR)):
            tails, vecs = _arrows(tiles, label)
            if len(tails):
                ax.quiver(tails[:, 0], tails[:, 1], vecs[:, 0], vecs[:, 1], color=color, angles="xy",
                          scale_units="xy", scale=1.0, width=0.004, headwidth=4.0, headlength=4.0,
                          headaxislength=3.5, gid=label, zorder=3)
    else:
        ax.text(0.5, 0.5, "no abstraction yet", transform=ax.transAxes, ha="center", va="center", color="0.4")
    for lo, hi in run.blind_regions:
        ax.add_patch(Rectangle(tuple(lo[:2]), *(hi[:2] - lo[:2]), fill=False, edgecolor="0.25", linestyle="--",
                               linewidth=1.0, gid="blind_region", zorder=2))
    if policy is not None:
        source = run.views.abstraction_version(policy["abstraction_version"]) or abstraction
        if source is not None:
            pts = route_points({t["id"]: t for t in source["tiles"]}, policy)
            if len(pts):
                ax.plot(pts[:, 0], pts[:, 1], color=ROUTE_COLOR, linewidth=2.2, gid="route", zorder=4)
    goal = policy.get("goal") if policy is not None else None
    goal = run.target if goal is None else np.asarray(goal, dtype=float)
    ax.plot([goal[0]], [goal[1]], marker="*", markersize=11, color="#1b7a1b", markeredgecolor="black",
            markeredgewidth=0.5, linestyle="none", gid="goal", zorder=6)
    shown = run.t <= t_s + 1e-9
    if np.any(shown):
        xs = run.x[shown]
        ax.plot(xs[:, 0], xs[:, 1], color=TRAJECTORY_COLOR, linewidth=1.5, gid="trajectory", zorder=5)
        ax.plot([xs[-1, 0]], [xs[-1, 1]], marker="o", markersize=4, color=TRAJECTORY_COLOR, linestyle="none",
                gid="position", zorder=6)
    lo, hi = run.workspace if limits is None else limits
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    ax.set_title(title, fontsize=9)


def run_label(run: RunData) -> str:
    """``λ = 300`` (the folder's name when the scenario has no lambda)."""
    return run.path.name if run.lam is None else f"λ = {run.lam:g}"


def _legend_handles() -> list:
    return [Patch(facecolor=START_COLOR, edgecolor=TILE_EDGE, label="start tile"),
            Patch(facecolor=TARGET_COLOR, edgecolor=TILE_EDGE, label="target tile"),
            Patch(facecolor=BLIND_COLOR, edgecolor=TILE_EDGE, label="blind tile"),
            Line2D([], [], color=CERTIFIED_COLOR, marker=">", label="certified facet"),
            Line2D([], [], color=EXPLORABLE_COLOR, marker=">", label="explorable facet"),
            Line2D([], [], color=EXCLUDED_COLOR, marker=">", label="excluded facet"),
            Line2D([], [], color=ROUTE_COLOR, linewidth=2.2, label="policy route"),
            Line2D([], [], color=TRAJECTORY_COLOR, linewidth=1.5, label="trajectory")]


def run_figure(runs: Sequence[RunData], times: Sequence[float] | None = None, whole_workspace: bool = False) -> Figure:
    """The figure: a row per run, a panel per instant (``times`` in sim seconds for every row, or
    each run's :func:`default_times`). A time past a run's end shows that run's end. Every panel
    shows :func:`view_limits` (the whole workspace with ``whole_workspace``)."""
    if not runs:
        raise ValueError("run_figure: no runs")
    cols = 3 if times is None else len(times)
    limits = None if whole_workspace else view_limits(runs)
    lo, hi = runs[0].workspace if limits is None else limits
    aspect = float(np.clip((hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-9), 0.4, 1.5))
    fig = Figure(figsize=(PANEL_INCHES * cols, PANEL_INCHES * aspect * len(runs) + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(runs), cols, squeeze=False)
    for row, run in enumerate(runs):
        instants = default_times(run) if times is None else [(float(t), "") for t in times]
        for col, (t, why) in enumerate(instants):
            shown = min(t, run.end_time)
            note = why or ("end" if t > run.end_time + 1e-9 else "")
            title = f"{run_label(run)}, t = {t:.2f} s" + (f" ({note})" if note else "")
            draw_panel(axes[row][col], run, shown, title, limits)
    fig.legend(handles=_legend_handles(), loc="outside lower center", ncol=7, fontsize=8, frameon=False)
    return fig


def check_format(path: str | Path) -> str:
    """The figure format of ``path`` from its extension (png, svg, pdf); RunFolderError otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise RunFolderError(f"{path}: unsupported figure format {suffix or '(none)'!r}; use .png, .svg or .pdf")
    return suffix[1:]


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` to ``path`` in the format its extension names (png by default elsewhere)."""
    path = Path(path)
    fmt = check_format(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format=fmt, dpi=130 if fmt == "png" else None)
    return path


def plot_runs(run_dirs: Sequence[str | Path], out: str | Path, times: Sequence[float] | None = None) -> Path:
    """Load the run folders, draw the figure, write it to ``out``; RunFolderError on bad input."""
    check_format(out)
    runs = [load_run(d) for d in run_dirs]
    return save_figure(run_figure(runs, times), out)
