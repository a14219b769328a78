"""The sweep figure: traversal time, blind exposure and unintended exits against lambda.

Three panels over a logarithmic lambda axis (symlog when a lambda is 0): the median over seeds as a
line, the min-max range over seeds as a band, and every run as a dot. Traversal time exists only for
successful runs, so its panel shows those; the number of successful runs per lambda is written under
its points. With ``--vary`` keys each combination of their values is its own line. Built on a bare
:class:`matplotlib.figure.Figure` with the Agg canvas (no pyplot state: safe in any thread).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

#: (row key, y label, title) of the three panels, left to right.
PANELS = (
    ("traversal_time_s", "traversal time [s]", "traversal time (successful runs)"),
    ("blind_time_s", "blind time [s]", "blind exposure"),
    ("unintended_transitions", "unintended transitions", "unintended exits"),
)
X_LABEL = "risk.lambda (λ)"


def _finite(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def _median(values: Sequence[float]) -> float:
    s = sorted(values)
    mid = len(s) // 2
    return s[mid] if len(s) % 2 else 0.5 * (s[mid - 1] + s[mid])


def spread(rows: Sequence[dict], key: str) -> list[tuple[float, float, float, float, list[float]]]:
    """Per lambda (ascending) with at least one value: ``(lambda, median, min, max, values)``."""
    by_lam: dict[float, list[float]] = {}
    for r in rows:
        by_lam.setdefault(float(r["lambda"]), [])
        v = _finite(r.get(key))
        if v is not None:
            by_lam[float(r["lambda"])].append(v)
    return [(lam, _median(v), min(v), max(v), v) for lam, v in sorted(by_lam.items()) if v]


def _groups(rows: Sequence[dict], vary_keys: Sequence[str]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in rows:
        label = ", ".join(f"{k}={r.get(k)}" for k in vary_keys)
        out.setdefault(label, []).append(r)
    return out


def sweep_figure(rows: Sequence[dict], vary_keys: Sequence[str] = (), title: str | None = None):
    """The figure (3 axes) of sweep rows (dicts with ``lambda``, ``success`` and the panel keys)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    fig = Figure(figsize=(14, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(PANELS))
    lambdas = sorted({float(r["lambda"]) for r in rows})
    positive = [x for x in lambdas if x > 0]
    groups = _groups(rows, vary_keys)
    colours = [f"C{i % 10}" for i in range(len(groups))]
    for ax, (key, ylabel, panel_title) in zip(axes, PANELS):
        if lambdas and len(positive) == len(lambdas):
            ax.set_xscale("log")
        elif lambdas:
            ax.set_xscale("symlog", linthresh=min(positive) if positive else 1.0)
        any_data = False
        for (label, grows), colour in zip(groups.items(), colours):
            stats = spread([r for r in grows if r.get("success")] if key == "traversal_time_s" else grows, key)
            if not stats:
                continue
            any_data = True
            xs = [s[0] for s in stats]
            ax.fill_between(xs, [s[2] for s in stats], [s[3] for s in stats], color=colour, alpha=0.2, linewidth=0)
            ax.plot(xs, [s[1] for s in stats], marker="o", color=colour, label=label or "median over seeds")
            for lam, _, _, _, vals in stats:
                ax.scatter([lam] * len(vals), vals, s=10, color=colour, alpha=0.6, zorder=3)
            if key == "traversal_time_s":
                for lam in xs:
                    n_all = sum(1 for r in grows if float(r["lambda"]) == lam)
                    n_ok = sum(1 for r in grows if float(r["lambda"]) == lam and r.get("success"))
                    ax.annotate(f"{n_ok}/{n_all}", (lam, 0), xycoords=("data", "axes fraction"),
                                xytext=(0, 3), textcoords="offset points", ha="center", fontsize=7, color=colour)
        if not any_data:
            ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", color="grey")
        if lambdas:
            ax.set_xticks(lambdas, [f"{x:g}" for x in lambdas])
            ax.minorticks_off()
        ax.set_xlabel(X_LABEL)
        ax.set_ylabel(ylabel)
        ax.set_title(panel_title)
        ax.grid(True, alpha=0.3)
        if key != "traversal_time_s":   # counts and exposure start at 0
            top = max((v for r in rows if (v := _finite(r.get(key))) is not None), default=0.0)
            ax.set_ylim(0.0, max(top * 1.1, 1.0 if key == "unintended_transitions" else 0.1))
        if key == "unintended_transitions":
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    if len(groups) > 1 or (groups and next(iter(groups))):
        axes[0].legend(fontsize=7)
    note = "median over seeds (line), min-max over seeds (band), single runs (dots)"
    fig.suptitle(f"{title}: {note}" if title else note, fontsize=10)
    return fig


def write_sweep_plot(rows: Sequence[dict], path: str | Path, vary_keys: Sequence[str] = (),
                     title: str | None = None) -> Path:
    """Render :func:`sweep_figure` to ``path`` (PNG, or any format matplotlib infers from the suffix)."""
    path = Path(path)
    fig = sweep_figure(rows, vary_keys, title)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)
    return path
