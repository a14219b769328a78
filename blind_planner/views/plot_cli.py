"""``blind-planner plot RUN_DIR... [--out FILE] [--times T1 T2 T3]``: the paper's Fig. 1 from run folders.

One row per run folder (a compare folder stands for its runs), three panels at three sim-time
instants (by default each run's start, first blind entry or decision point, and end). PNG by
default, SVG or PDF by the extension of ``--out``. Afterwards the run folders' and the compare
folder's report.md are rewritten to link the figure. Bad input is exit status 2.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

EXIT_OK, EXIT_USAGE = 0, 2


def add_parser(sub) -> None:
    """Register ``plot`` on the CLI's subparsers."""
    p = sub.add_parser("plot", help="draw the paper's Fig. 1 (one row per run folder) into a PNG, SVG or PDF")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                   help="run folders (one row each); a compare folder stands for its runs")
    p.add_argument("--out", metavar="FILE",
                   help="figure file, .png (default), .svg or .pdf (default: figure.png in the run folder, or in "
                        "the folder holding the runs)")
    p.add_argument("--times", type=float, nargs=3, metavar=("T1", "T2", "T3"),
                   help="sim seconds of the three panels, for every row (default: each run's start, first "
                        "blind entry or decision point, end)")


def default_out(args_dirs: list[str], run_dirs: list[Path]) -> Path:
    """figure.png in the one folder given, else in the folder holding all the runs."""
    if len(args_dirs) == 1:
        return Path(args_dirs[0]) / "figure.png"
    return Path(os.path.commonpath([str(d.resolve()) for d in run_dirs])) / "figure.png"


def run(args: argparse.Namespace) -> int:
    """Draw and write the figure; 2 with a message naming the path on bad input."""
    from blind_planner.views.figure import check_format, plot_runs
    from blind_planner.views.report import compare_report, run_report
    from blind_planner.views.run_folder import RunFolderError, expand_run_dirs

    try:
        if args.times is not None:
            bad = [t for t in args.times if not math.isfinite(t) or t < 0]
            if bad:
                raise RunFolderError(f"--times: sim times must be finite and >= 0, got {bad}")
        for d in args.run_dirs:
            if not Path(d).is_dir():
                raise RunFolderError(f"{d}: no such run folder")
        run_dirs = expand_run_dirs(args.run_dirs)
        out = Path(args.out) if args.out else default_out(args.run_dirs, run_dirs)
        check_format(out)
        path = plot_runs(run_dirs, out, args.times)
    except RunFolderError as exc:
        print(f"plot: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for d in run_dirs:   # link the figure from the reports of the runs it shows
        if (d / "metrics.json").exists():
            near = path.resolve().parent in (d.resolve(), d.resolve().parent)
            run_report(d, path if near else None)
    if (path.parent / "compare.json").exists():
        compare_report(path.parent)
    print(f"figure: {path}")
    return EXIT_OK
