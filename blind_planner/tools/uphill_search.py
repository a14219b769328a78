"""How config/uphill.yaml's route was chosen with the oracle (issue 11 item 4; docs/ARCHITECTURE.md §7.6).

``python -m blind_planner.tools.uphill_search [--base config/case_study.yaml] [--json]``: for the base
scenario's dynamics and constants, every start on ``x2 = lo + 1.5`` and target on ``x2 = hi - 1.5`` with
``x1`` on the grid ``lo + 1.5, lo + 2.5, ..., hi - 1.5`` (the second axis, against the case-study drift),
one ``2 x 2`` m blind box at the midpoint snapped to the 1 m grid. With the evaluation oracle's true-model
tile certificates (:mod:`blind_planner.tools.oracle`; never used by the planner) each candidate gets its
best tile path, whether that path crosses a blind tile (``through``), and the best tile path with every
blind tile's facets removed (``around``). The pick: the longest route with both.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np

from blind_planner.errors import ConfigError
from blind_planner.scenario.config import Scenario, read_yaml
from blind_planner.tools.oracle import certify_true_tiles, scenario_partition, tile_path

BASE = Path(__file__).resolve().parents[2] / "config" / "case_study.yaml"
#: Distance (m) of the start row and the target row from the lower and upper walls.
ROW_MARGIN = 1.5
#: Side (m) of the blind box at the midpoint.
BOX_SIDE = 2.0


def candidates(base_raw: dict) -> list[dict]:
    """Every candidate with its oracle figures (path time bounds in s, None without a path)."""
    base = Scenario.from_dict(copy.deepcopy(base_raw))
    lo, hi = base.workspace.lo, base.workspace.hi
    xs = np.arange(lo[0] + ROW_MARGIN, hi[0] - ROW_MARGIN + 1e-9, 1.0)
    out = []
    for sx, tx in itertools.product(xs, xs):
        start, target = np.array([sx, lo[1] + ROW_MARGIN]), np.array([tx, hi[1] - ROW_MARGIN])
        box_lo = np.round((start + target) / 2 - BOX_SIDE / 2)
        box = [[float(a), float(a + BOX_SIDE)] for a in box_lo]
        raw = copy.deepcopy(base_raw)
        raw.update(start=start.tolist(), target=target.tolist(), blind_regions=[box])
        try:
            sc = Scenario.from_dict(raw)
        except ConfigError:
            continue
        part = scenario_partition(sc)
        cert = certify_true_tiles(sc, part)
        s_tile, t_tile = part.locate(sc.start), part.locate(sc.target)
        best = tile_path(cert, s_tile, t_tile)
        seen = cert.feasible & ~cert.blind[:, None]
        avoid = tile_path(dataclasses.replace(cert, feasible=seen, time_bound=np.where(seen, cert.time_bound, np.inf)),
                          s_tile, t_tile)
        out.append({"start": start.tolist(), "target": target.tolist(), "blind_box": box,
                    "length_m": float(np.linalg.norm(target - start)), "feasible": best.feasible,
                    "through": best.feasible and any(step["blind"] for step in best.path),
                    "path_time_bound_s": best.path_time_bound_s if best.feasible else None,
                    "around": avoid.feasible,
                    "around_time_bound_s": avoid.path_time_bound_s if avoid.feasible else None})
    return out


def pick(cands: list[dict]) -> dict | None:
    """The longest candidate whose best tile path crosses the box while one around it exists."""
    ok = [c for c in cands if c["through"] and c["around"]]
    return max(ok, key=lambda c: (c["length_m"], -c["start"][0])) if ok else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m blind_planner.tools.uphill_search", description=__doc__.split("\n")[0])
    ap.add_argument("--base", default=str(BASE), metavar="FILE")
    ap.add_argument("--json", action="store_true", help="print every candidate as JSON")
    args = ap.parse_args(argv)
    cands = candidates(read_yaml(args.base))
    best = pick(cands)
    if args.json:
        print(json.dumps({"candidates": cands, "pick": best}, indent=2))
        return 0
    for c in sorted(cands, key=lambda c: -c["length_m"]):
        t = c["path_time_bound_s"]
        a = c["around_time_bound_s"]
        print(f"start {c['start']} target {c['target']} box {c['blind_box']} {c['length_m']:.1f} m: "
              f"path {'none' if t is None else f'{t:.2f} s'}{' through' if c['through'] else ''}, around "
              f"{'none' if a is None or not math.isfinite(a) else f'{a:.2f} s'}")
    print("pick:", json.dumps(best))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
