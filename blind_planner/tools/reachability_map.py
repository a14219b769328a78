"""Reachability map of the case study, and the true-closed-loop check of certified facets.

``python -m blind_planner.tools.reachability_map [--out DIR] [--figure]`` tiles the case-study
workspace into 1 m boxes, takes the *true* linearisation at each tile centre (this is an analysis
tool; the planner itself never sees the true dynamics), computes which facets are certified
(paper eqs. reachOriginal1-4, :mod:`blind_planner.reach.facet`), the exit-time bounds (paper
§III-C), and how often the true nonlinear closed loop under the certified piecewise-affine
controller really satisfies the reach conditions. It also compares predicted reachability
(paper §III-A) from the nearest identified tile against the intersection of all identified tiles.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from blind_planner.geometry.boxes import Box, barycentric_weights, unit_barycentric_weights
from blind_planner.models.true_dynamics import ControlAffineDynamics, true_affine_linearisation
from blind_planner.reach.edge_weights import certified_time_bound
from blind_planner.reach.facet import FacetReachability, ModelBatch, facet_reachability, tile_remainder

FACET_NAMES = ("-x1", "+x1", "-x2", "+x2")
FACET_LETTERS = ("L", "R", "D", "U")


# --------------------------------------------------------------------------------------------
# Vectorised piecewise-affine interpolation and the true-closed-loop check
# --------------------------------------------------------------------------------------------


def _unit_grid(n: int, g: int) -> np.ndarray:
    axes = np.meshgrid(*[np.linspace(0.0, 1.0, g)] * n, indexing="ij")
    return np.stack([a.ravel() for a in axes], axis=-1)


def _unit_facet_grid(n: int, k: int, g: int) -> np.ndarray:
    pts = _unit_grid(n - 1, g) if n > 1 else np.zeros((1, 0))
    axis, side = k // 2, k % 2
    return np.insert(pts, axis, float(side), axis=1)


@dataclass(frozen=True)
class ClosedLoopCheck:
    """Result of :func:`true_closed_loop_check_batch`, per checked tile/facet pair (shapes (P,)).

    ``max_side_velocity``: max over the other facets' grid points of ``n_i^T xdot`` (must be <= 0);
    ``min_exit_velocity``: min over the tile grid of ``n_e^T xdot`` (must be > 0); m/s.
    """

    ok: np.ndarray
    max_side_velocity: np.ndarray
    min_exit_velocity: np.ndarray


def true_closed_loop_check_batch(tiles_lo, tiles_hi, vertex_controls, exit_facets,
                                 dynamics: ControlAffineDynamics, grid: int = 21,
                                 facet_grid: int = 101) -> ClosedLoopCheck:
    """Evaluate the TRUE ``xdot = f(x) + g(x) u(x)`` with ``u(x)`` the piecewise-affine interpolation
    of the vertex controls, on a dense grid of each tile (``grid^n`` points) and of each of its
    facets other than the exit facet (``facet_grid^(n-1)`` points each).

    ``tiles_lo``/``tiles_hi`` (P, n), ``vertex_controls`` (P, 2^n, m), ``exit_facets`` (P,) ints.
    ``ok`` requires ``n_i^T xdot <= 0`` on every non-exit facet point and ``n_e^T xdot > 0``
    everywhere in the tile (paper §II-C reach conditions, checked on the truth).
    """
    lo = np.atleast_2d(np.asarray(tiles_lo, dtype=float))
    hi = np.atleast_2d(np.asarray(tiles_hi, dtype=float))
    U = np.asarray(vertex_controls, dtype=float).reshape(lo.shape[0], -1, dynamics.m)
    ex = np.asarray(exit_facets, dtype=int).reshape(-1)
    P, n = lo.shape
    size = hi - lo
    y_tile = _unit_grid(n, grid)
    w_tile = unit_barycentric_weights(y_tile)

    def velocity(y: np.ndarray, w: np.ndarray, rows: np.ndarray) -> np.ndarray:
        x = lo[rows, None, :] + y[None] * size[rows, None, :]
        u = np.einsum("nv,pvm->pnm", w, U[rows])
        return dynamics.velocity(x, u)

    rows = np.arange(P)
    v = velocity(y_tile, w_tile, rows)  # (P, N, n)
    sign = np.where(ex % 2 == 1, 1.0, -1.0)
    min_exit = np.min(sign[:, None] * np.take_along_axis(v, (ex // 2)[:, None, None], axis=2)[..., 0], axis=1)
    max_side = np.full(P, -np.inf)
    for k in range(2 * n):
        sel = np.flatnonzero(ex != k)
        if sel.size == 0:
            continue
        y_f = _unit_facet_grid(n, k, facet_grid)
        vf = velocity(y_f, unit_barycentric_weights(y_f), sel)
        nk = (1.0 if k % 2 else -1.0) * vf[..., k // 2]
        max_side[sel] = np.maximum(max_side[sel], np.max(nk, axis=1))
    ok = (max_side <= 0.0) & (min_exit > 0.0)
    return ClosedLoopCheck(ok=ok, max_side_velocity=max_side, min_exit_velocity=min_exit)


def true_closed_loop_check(box: Box, vertex_controls, exit_facet: int, dynamics: ControlAffineDynamics,
                           grid: int = 21, facet_grid: int = 101) -> ClosedLoopCheck:
    """:func:`true_closed_loop_check_batch` for one tile and exit facet (arrays of length 1)."""
    return true_closed_loop_check_batch(box.lo[None], box.hi[None], np.asarray(vertex_controls)[None],
                                        [exit_facet], dynamics, grid, facet_grid)


def pointwise_controls(box: Box, vertex_controls, x) -> np.ndarray:
    """Reference (slow) interpolation via :func:`geometry.barycentric_weights`, for cross-checks."""
    return np.array([barycentric_weights(box, xi) @ vertex_controls for xi in np.atleast_2d(x)])


# --------------------------------------------------------------------------------------------
# Case study
# --------------------------------------------------------------------------------------------


def grid_tiles(bounds, h: float) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """Uniform tiles of side ``h`` over ``bounds`` ([[lo, hi], ...]); x1 fastest. Returns lo, hi, shape."""
    b = np.asarray(bounds, dtype=float)
    counts = tuple(int(round((hi - lo) / h)) for lo, hi in b)
    idx = np.stack(np.meshgrid(*[np.arange(c) for c in counts[::-1]], indexing="ij")[::-1], axis=-1)
    lo = b[:, 0] + h * idx.reshape(-1, len(counts))
    return lo, lo + h, counts


def case_study_models(lo: np.ndarray, hi: np.ndarray, dyn: ControlAffineDynamics) -> ModelBatch:
    """True linearisations at the tile centres (analysis only)."""
    return ModelBatch.from_models([true_affine_linearisation(dyn, c) for c in 0.5 * (lo + hi)])


def certified_map_text(feasible: np.ndarray, counts: tuple[int, ...]) -> str:
    """Rows from the top (high x2) down; each tile shows ``LRDU`` for certified -x1, +x1, -x2, +x2."""
    nx, ny = counts
    lines = []
    for row in range(ny - 1, -1, -1):
        cells = []
        for col in range(nx):
            f = feasible[row * nx + col]
            cells.append("".join(ch if ok else "." for ch, ok in zip(FACET_LETTERS, f)))
        lines.append(" ".join(cells))
    return "\n".join(lines)


def time_bound_text(bounds: np.ndarray, counts: tuple[int, ...], facet: int) -> str:
    """One facet's exit-time bounds (s) as a grid, top row = high x2; '-' where not certified."""
    nx, ny = counts
    lines = []
    for row in range(ny - 1, -1, -1):
        vals = bounds[row * nx:(row + 1) * nx, facet]
        lines.append(" ".join(f"{v:5.2f}" if np.isfinite(v) and v < 10 else (f"{v:5.1f}" if np.isfinite(v) else
                                                                                "    -") for v in vals))
    return "\n".join(lines)


def agreement(lo, hi, result: FacetReachability, dyn: ControlAffineDynamics, grid: int = 21) -> dict:
    """Fraction of certified facets whose TRUE closed loop satisfies the reach conditions."""
    t, e = np.nonzero(result.feasible)
    chk = true_closed_loop_check_batch(lo[t], hi[t], result.vertex_controls[t, e], e, dyn, grid=grid)
    per_facet = {FACET_NAMES[k]: (int(chk.ok[e == k].sum()), int((e == k).sum())) for k in range(2 * lo.shape[1])}
    return {"certified": int(t.size), "true_loop_ok": int(chk.ok.sum()),
            "fraction": float(chk.ok.mean()) if t.size else float("nan"),
            "side_leaks": int(np.sum(chk.max_side_velocity > 0)),
            "exit_failures": int(np.sum(chk.min_exit_velocity <= 0)),
            "per_facet": per_facet}


def _figure(path: Path, lo, hi, feasible, bounds, truth_infeasible) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fig, ax = plt.subplots(figsize=(8, 8))
    centres = 0.5 * (lo + hi)
    size = hi - lo
    dirs = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=float)
    xs, ys, us, vs, cs = [], [], [], [], []
    for t in range(len(lo)):
        ax.add_patch(plt.Rectangle(lo[t], *size[t], fill=False, lw=0.3, color="0.6"))
        for k in range(4):
            if feasible[t, k]:
                xs.append(centres[t, 0])
                ys.append(centres[t, 1])
                us.append(0.38 * dirs[k, 0] * size[t, 0])
                vs.append(0.38 * dirs[k, 1] * size[t, 1])
                cs.append(bounds[t, k])
            elif truth_infeasible[t, k]:
                p = centres[t] + 0.3 * dirs[k] * size[t]
                ax.plot(*p, "x", color="red", ms=4)
    q = ax.quiver(xs, ys, us, vs, cs, angles="xy", scale_units="xy", scale=1, cmap="viridis",
                  norm=LogNorm(vmin=max(min(cs), 1e-2), vmax=max(cs)), width=0.003)
    fig.colorbar(q, ax=ax, label="exit-time bound (s)")
    ax.set_xlim(lo[:, 0].min(), hi[:, 0].max())
    ax.set_ylim(lo[:, 1].min(), hi[:, 1].max())
    ax.set_aspect("equal")
    ax.set_xlabel("x1 (m)")
    ax.set_ylabel("x2 (m)")
    ax.set_title("Certified facets (arrow colour: time bound); red x: infeasible for the truth", fontsize=10)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m blind_planner.tools.reachability_map",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=None, help="directory for reachability_map.json (and the figure)")
    parser.add_argument("--figure", action="store_true", help="also write reachability_map.png (matplotlib, Agg)")
    parser.add_argument("--h", type=float, default=1.0, help="tile side in m (default 1)")
    parser.add_argument("--exit-margin", type=float, default=0.05)
    parser.add_argument("--side-margin", type=float, default=0.05)
    parser.add_argument("--identified", type=int, default=20,
                        help="number of randomly identified tiles for the predicted-reachability comparison")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    dyn = ControlAffineDynamics.case_study()
    bounds = [[-8.0, 8.0], [-8.0, 8.0]]
    input_box = Box(np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
    L_df, L_g = 0.045, 0.03
    lo, hi, counts = grid_tiles(bounds, args.h)
    models = case_study_models(lo, hi, dyn)
    rem = tile_remainder(lo, hi, models.x_ref, input_box, L_df, L_g)
    margins = {"exit_margin": args.exit_margin, "side_margin": args.side_margin}
    settings = {
        "balanced": facet_reachability(lo, hi, models, input_box, **margins),
        "balanced+remainder": facet_reachability(lo, hi, models, input_box, remainder=rem, **margins),
        "max_exit": facet_reachability(lo, hi, models, input_box, rule="max_exit", **margins),
        "max_exit+remainder": facet_reachability(lo, hi, models, input_box, rule="max_exit", remainder=rem,
                                                 **margins),
    }
    zero = facet_reachability(lo, hi, models, input_box, exit_margin=1e-9, side_margin=0.0)
    main_res = settings["balanced"]
    tb = certified_time_bound(lo, hi, main_res.exit_speed_min)

    out = sys.stdout
    print(f"Case study: {len(lo)} tiles of {args.h} m over {bounds}, |u_i| <= 5, true linearisation at tile centres",
          file=out)
    print(f"margins exit {args.exit_margin} m/s, side {args.side_margin} m/s; remainder {rem.max():.4f} m/s",
          file=out)
    print("\nCertified facets (rule balanced; L=-x1 R=+x1 D=-x2 U=+x2; top row = high x2):", file=out)
    print(certified_map_text(main_res.feasible, counts), file=out)
    print("\nInfeasible for the truth even with zero margins (excluded facets):",
          {FACET_NAMES[k]: int((~zero.feasible[:, k]).sum()) for k in range(4)}, file=out)
    for k in range(4):
        fin = tb[:, k][np.isfinite(tb[:, k])]
        print(f"\nExit-time bound T <= (beta - alpha)/c1 (s), facet {FACET_NAMES[k]}: "
              f"certified {fin.size}, median {np.median(fin):.3f}, min {fin.min():.3f}, max {fin.max():.2f}", file=out)
        print(time_bound_text(tb, counts, k), file=out)
    summary = {"tiles": len(lo), "h": args.h, "margins": margins, "remainder_max": float(rem.max()),
               "truth_infeasible_zero_margin": {FACET_NAMES[k]: int((~zero.feasible[:, k]).sum()) for k in range(4)},
               "settings": {}}
    print("\nTrue nonlinear closed loop vs certificate (grid 21x21 per tile, 101 points per facet):", file=out)
    for name, res in settings.items():
        a = agreement(lo, hi, res, dyn)
        tbs = certified_time_bound(lo, hi, res.exit_speed_min)
        med = {FACET_NAMES[k]: float(np.median(tbs[:, k][np.isfinite(tbs[:, k])])) for k in range(4)}
        a["median_time_bound"] = med
        summary["settings"][name] = a
        print(f"  {name:20s} certified {a['certified']:4d}  true loop ok {a['true_loop_ok']:4d}  "
              f"fraction {a['fraction']:.4f}  (side leaks {a['side_leaks']}, exit failures {a['exit_failures']})  "
              f"median T {', '.join(f'{k} {v:.2f}' for k, v in med.items())}", file=out)

    from blind_planner.reach.predicted import UNCERTAIN, predicted_reachability

    rng = np.random.default_rng(args.seed)
    ident = rng.choice(len(lo), min(args.identified, len(lo)), replace=False)
    unident = np.setdiff1d(np.arange(len(lo)), ident)
    pred = {}
    print(f"\nPredicted reachability of the {unident.size} unidentified tiles from {ident.size} identified "
          f"(random, seed {args.seed}), L_df {L_df}, L_g {L_g}:", file=out)
    for ref in ("nearest", "intersection"):
        p = predicted_reachability(lo[unident], hi[unident], models.take(ident), input_box, L_df, L_g,
                                   reference=ref, **margins)
        wrong_c = int(np.sum((p.labels == 1) & ~settings["balanced"].feasible[unident]))
        wrong_e = int(np.sum((p.labels == -1) & zero.feasible[unident]))
        pred[ref] = dict(p.counts(), certified_but_truth_uncertifiable=wrong_c, excluded_but_truth_feasible=wrong_e,
                         definite=int(np.sum(p.labels != UNCERTAIN)))
        print(f"  {ref:12s} {pred[ref]}", file=out)
    gain = pred["intersection"]["definite"] - pred["nearest"]["definite"]
    print(f"  intersection gives {gain} more definite labels than nearest", file=out)
    summary["predicted"] = dict(pred, identified=ident.tolist(), definite_gain=gain)

    if args.out is not None or args.figure:
        out_dir = args.out if args.out is not None else Path(".")
        out_dir.mkdir(parents=True, exist_ok=True)
        if args.out is not None:
            (out_dir / "reachability_map.json").write_text(json.dumps(summary, indent=2))
            (out_dir / "reachability_map.txt").write_text(certified_map_text(main_res.feasible, counts) + "\n")
        if args.figure:
            _figure(out_dir / "reachability_map.png", lo, hi, main_res.feasible, tb, ~zero.feasible)
            print(f"\nfigure: {out_dir / 'reachability_map.png'}", file=out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
