"""Evaluation oracle: what the simulator's TRUE dynamics allow in a scenario (never used by the planner).

``python -m blind_planner.tools.oracle --scenario FILE [--set KEY=VALUE ...] [--partition initial|finest]
[--cells N] [--lp-cells N] [--json]`` answers two questions that tell a planner failure from an impossible scenario
(docs/ARCHITECTURE.md §7.4):

(a) **Does the tile abstraction admit a path from the start tile to the target tile?** Every facet of
    every tile of the scenario's initial partition (``--partition finest``: every tile refined to
    ``partition.h_min``, the finest partition the planner can reach) is certified with the true
    linearisation at the tile centre by the planner's own machinery for identified tiles (paper eqs.
    reachOriginal1-4, :func:`blind_planner.reach.facet.facet_reachability` with the scenario's margins
    and the within-tile remainder, as :class:`~blind_planner.abstraction.builder.AbstractionBuilder`
    does), reusing :func:`blind_planner.tools.reachability_map.case_study_models`. Blind tiles are
    certified the same way with the exit margin ``risk.blind_exit_margin``: with the model known exactly
    Theta of eq. bigOptimization shrinks to one model (radii 0) and its vertex conditions are these
    (the open-loop execution is taken to follow the certificate, as the planner's nominal model does).
    A Dijkstra search over certified facets (weights: the exit-time bounds of paper §III-C) gives the
    path; without one, the *blocking facets* are the uncertified facets from the tiles reachable from
    the start to tiles that are not, those leading to a tile from which the target is reachable first.
(b) **A lower bound on the continuous minimum time** from the start into the target tolerance ball,
    from the true velocity sets ``V(x) = {f(x) + g(x) u : u in the input box}``
    (:func:`min_time_lower_bound`; why it is a lower bound is in its docstring), and an upper bound
    from a trajectory of the true dynamics (:func:`achievable_time`) that brackets it.
(c) **Can a learner keep the start?** Whether the drift alone over the first ``m`` control periods
    (the periods before any method that does not know ``g`` can be sure its input opposes the drift)
    keeps the robot in the workspace (:func:`start_learnability`; the argument is in its docstring).
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import math
import sys
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linprog
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.errors import ConfigError, ShapeError
from blind_planner.geometry.boxes import Box, kuhn_permutations, unit_barycentric_weights
from blind_planner.geometry.partition import Partition
from blind_planner.models.ode import rk4
from blind_planner.models.true_dynamics import ControlAffineDynamics, true_affine_linearisation
from blind_planner.reach.edge_weights import certified_time_bound
from blind_planner.reach.facet import facet_reachability, input_norm_max, tile_remainder
from blind_planner.scenario.config import Scenario
from blind_planner.tools.reachability_map import case_study_models

PARTITIONS = ("initial", "finest")
#: Grid cells along the longest workspace axis for the time bound (n <= 2; n = 3 uses a third of it):
#: 160 cells put a node every 5 cm on ci_small and every 10 cm on the case study (about a second).
DEFAULT_CELLS = 160
#: Level bands of the potential in the time bound: refining them can only raise the bound
#: (:func:`min_time_lower_bound`); 1000 leaves it within a fraction of a percent of the limit.
DEFAULT_BANDS = 1000
#: Speed (m/s) below which a grid edge of the potential's Dijkstra graph counts as this slow: keeps every
#: node reachable (a finite, continuous potential); regions that need it add nothing to the bound
#: since their velocity along the potential's gradient is at most this.
SPEED_FLOOR = 1e-3
#: Grid cells along the longest axis of the linear programme's potential (:func:`lp_potential`; 0: none).
#: 40 (nodes 0.4 m apart on the case study) solve in about 7 s there with HiGHS' interior point method and
#: give 1.6-1.9x the Dijkstra potential's bound on routes against the drift (docs/ARCHITECTURE.md §7.4);
#: 80 give about 10 % more in about 20x the time.
DEFAULT_LP_CELLS = 40
#: Box on the linear programme's node values (s): keeps it bounded when the target cannot be reached.
LP_PHI_MAX = 1.0e5


def identify_with_true_models(builder: AbstractionBuilder, dynamics: ControlAffineDynamics,
                              tiles=None) -> list[int]:
    """Oracle identification, for evaluation and tests only: each of ``tiles`` (default every observed
    tile of the builder's partition) gets the true linearisation at its centre, as a perfect
    identification would; returns the tiles."""
    p = builder.partition
    chosen = [t for t in p.tile_ids() if not p.is_blind(t)] if tiles is None else list(tiles)
    for t in chosen:
        builder.add_identified(t, true_affine_linearisation(dynamics, p.box(t).center))
    return chosen


def facet_name(k: int) -> str:
    """``-x1``, ``+x1``, ``-x2``, ... for facet ``k = 2 axis + side``."""
    return f"{'-+'[k % 2]}x{k // 2 + 1}"


# --------------------------------------------------------------------------------------------
# (a) the tile abstraction under the true dynamics
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrueTileCertificates:
    """Facet certificates of every tile under the true linearisation (shapes: T tiles, 2n facets).

    ``feasible`` (T, 2n): certified; ``robustness`` (T, 2n): the worst vertex's max-min slack ``t*``
    beyond the margins (m/s; negative: the facet fails by that much); ``time_bound`` (T, 2n): the exit-time
    bound (s, inf where not certified); ``blind`` (T,): blind tiles.
    """

    partition: Partition
    ids: list[int]
    feasible: np.ndarray
    robustness: np.ndarray
    time_bound: np.ndarray
    blind: np.ndarray

    def row(self, tile_id: int) -> int:
        return self.ids.index(tile_id)


def scenario_partition(scenario: Scenario, which: str = "initial") -> Partition:
    """The planner's initial partition (coarse grid, blind boxes and the start-target segment refined),
    or with ``which="finest"`` every tile refined to ``partition.h_min``."""
    if which not in PARTITIONS:
        raise ConfigError("--partition", f"expected one of {PARTITIONS}, got {which!r}")
    partition = AbstractionBuilder(scenario).partition
    if which == "finest":
        partition.refine_regions([scenario.workspace], float(scenario["partition.h_min"]))
    return partition


def certify_true_tiles(scenario: Scenario, partition: Partition,
                       dynamics: ControlAffineDynamics | None = None) -> TrueTileCertificates:
    """Certify every facet of every tile with the true linearisation at its centre (paper eqs.
    reachOriginal1-4; the builder's margins and remainder; blind tiles with ``risk.blind_exit_margin``)."""
    dyn = scenario.dynamics() if dynamics is None else dynamics
    ids = partition.tile_ids()
    lo = np.array([partition.box(t).lo for t in ids])
    hi = np.array([partition.box(t).hi for t in ids])
    blind = np.array([partition.is_blind(t) for t in ids], dtype=bool)
    models = case_study_models(lo, hi, dyn)      # the true linearisations at the tile centres
    input_box = scenario.input_box
    rem = tile_remainder(lo, hi, models.x_ref, input_box, float(scenario["lipschitz.L_df"]),
                         float(scenario["lipschitz.L_g"]))
    exit_margin = np.where(blind, float(scenario["risk.blind_exit_margin"]),
                           float(scenario["reachability.exit_margin"]))
    fr = facet_reachability(lo, hi, models, input_box, exit_margin=exit_margin,
                            side_margin=float(scenario["reachability.side_margin"]), remainder=rem)
    times = certified_time_bound(lo, hi, fr.exit_speed_guaranteed)
    return TrueTileCertificates(partition, ids, fr.feasible, np.min(fr.vertex_robustness, axis=-1),
                                np.where(fr.feasible, times, np.inf), blind)


def _edges(cert: TrueTileCertificates):
    """``(tile, facet, neighbour, certified)`` for every facet with a neighbour."""
    p = cert.partition
    for i, t in enumerate(cert.ids):
        for k in range(2 * p.n):
            for nb in p.neighbors(t, k):
                yield t, k, nb.tile_id, bool(cert.feasible[i, k])


def _closure(seeds: set[int], step: dict[int, set[int]]) -> set[int]:
    seen, todo = set(seeds), list(seeds)
    while todo:
        for nxt in step.get(todo.pop(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


@dataclass
class TilePathResult:
    """(a): ``path`` (tile, facet taken, next tile, time bound) from start to target, or the blocking facets."""

    start_tile: int
    target_tile: int
    feasible: bool
    path: list[dict] = field(default_factory=list)
    path_time_bound_s: float = math.inf
    blocking_facets: list[dict] = field(default_factory=list)


def tile_path(cert: TrueTileCertificates, start_tile: int, target_tile: int) -> TilePathResult:
    """Dijkstra over certified facets (weights: exit-time bounds); the blocking facets when no path exists.

    Every certified facet leads to each neighbour across it (optimistic where a facet faces several:
    the abstraction treats those as uncertain, paper §III-C). Blocking facets: uncertified facets from a
    tile reachable from the start to one that is not, sorted by whether the target is reachable from the
    neighbour, then by how little they fail.
    """
    p = cert.partition
    res = TilePathResult(start_tile, target_tile, start_tile == target_tile)
    if res.feasible:
        res.path_time_bound_s = 0.0
        return res
    fwd: dict[int, set[int]] = {}
    back: dict[int, set[int]] = {}
    out: dict[int, list[tuple[float, int, int]]] = {}
    all_edges = list(_edges(cert))
    for t, k, nb, ok in all_edges:
        if ok:
            fwd.setdefault(t, set()).add(nb)
            back.setdefault(nb, set()).add(t)
            out.setdefault(t, []).append((float(cert.time_bound[cert.row(t), k]), k, nb))
    dist = {start_tile: 0.0}
    prev: dict[int, tuple[int, int]] = {}
    heap = [(0.0, start_tile)]
    while heap:
        d, t = heapq.heappop(heap)
        if d > dist.get(t, math.inf) or t == target_tile:
            continue
        for w, k, nb in sorted(out.get(t, [])):
            if d + w < dist.get(nb, math.inf):
                dist[nb], prev[nb] = d + w, (t, k)
                heapq.heappush(heap, (d + w, nb))
    if target_tile in dist:
        steps, t = [], target_tile
        while t != start_tile:
            src, k = prev[t]
            steps.append({"tile": src, "box": p.box(src).bounds(), "facet": facet_name(k), "to": t,
                          "blind": bool(cert.blind[cert.row(src)]),
                          "time_bound_s": float(cert.time_bound[cert.row(src), k])})
            t = src
        res.feasible, res.path, res.path_time_bound_s = True, steps[::-1], float(dist[target_tile])
        return res
    reach = _closure({start_tile}, fwd)
    coreach = _closure({target_tile}, back)
    blocking = {}
    for t, k, nb, ok in all_edges:
        if ok or t not in reach or nb in reach:
            continue
        key = (t, k)
        entry = blocking.setdefault(key, {
            "tile": t, "box": p.box(t).bounds(), "facet": facet_name(k), "neighbours": [],
            "fails_by_mps": float(-cert.robustness[cert.row(t), k]), "leads_to_target": False})
        entry["neighbours"].append(nb)
        entry["leads_to_target"] = entry["leads_to_target"] or nb in coreach
    res.blocking_facets = sorted(blocking.values(), key=lambda b: (not b["leads_to_target"], b["fails_by_mps"],
                                                                   b["tile"], b["facet"]))
    return res


# --------------------------------------------------------------------------------------------
# (b) a lower bound on the continuous minimum time
# --------------------------------------------------------------------------------------------


def support(F: np.ndarray, G: np.ndarray, p: np.ndarray, input_box: Box) -> np.ndarray:
    """``max_u p . (f + g u)`` over the input box: ``p . f + sum_j max(q_j lo_j, q_j hi_j)``, ``q = g^T p``.

    ``F`` (..., n), ``G`` (..., n, m), ``p`` (..., n) broadcast together; the support function of the
    velocity set (for a unit ``p``: the largest speed along ``p``).
    """
    q = np.einsum("...ij,...i->...j", G, p)
    return np.einsum("...i,...i->...", F, p) + np.sum(np.maximum(q * input_box.lo, q * input_box.hi), axis=-1)


def speed_along(F: np.ndarray, G: np.ndarray, d: np.ndarray, input_box: Box) -> np.ndarray:
    """Largest ``s`` with ``s d`` in the velocity set ``{f + g u : u in the input box}`` (m/s; ``-inf`` if none).

    ``F`` (P, n), ``G`` (P, n, m), ``d`` (P, n) unit directions. For a square, well-conditioned ``g``:
    ``u(s) = g^-1 (s d - f)`` is affine in ``s``, so the box gives an interval of ``s``. Elsewhere the
    support function along ``d`` (:func:`support`, never smaller) stands in: the potential it gives is
    still a valid one for :func:`min_time_lower_bound`, only the bound is looser.
    """
    out = support(F, G, d, input_box)
    if G.shape[-1] != G.shape[-2]:
        return out
    ok = np.linalg.cond(G) < 1e12
    if not np.any(ok):
        return out
    a = np.linalg.solve(G[ok], d[ok][..., None])[..., 0]       # du/ds
    b = np.linalg.solve(G[ok], F[ok][..., None])[..., 0]       # u = s a - b
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = (input_box.lo + b) / a
        t_hi = (input_box.hi + b) / a
    upper = np.where(a > 0, t_hi, np.where(a < 0, t_lo, np.inf))
    lower = np.where(a > 0, t_lo, np.where(a < 0, t_hi, -np.inf))
    inside = np.all((a != 0) | ((input_box.lo <= -b) & (-b <= input_box.hi)), axis=-1)
    s_max = np.min(upper, axis=-1)
    s_min = np.max(lower, axis=-1)
    out[ok] = np.where(inside & (s_min <= s_max), s_max, -np.inf)
    return out


@dataclass(frozen=True)
class TimeBound:
    """(b): ``lower_bound_s``, the largest of the potentials' and the directions' bounds (inf: no trajectory).

    ``potential_bound_s`` from the Dijkstra potential, ``lp_bound_s`` from the linear programme's potential
    (:func:`lp_potential`; 0 when not computed), ``direction_bound_s`` from the best linear potential
    ``d . x`` (``direction`` d); ``blocked_level_s``: the Dijkstra potential's first band that cannot be
    crossed.
    """

    lower_bound_s: float
    potential_bound_s: float
    direction_bound_s: float
    direction: list[float]
    grid_h: list[float]
    nodes: int
    bands: int
    potential_start_s: float
    potential_end_s: float
    blocked_level_s: float | None
    lp_bound_s: float = 0.0
    lp_nodes: int = 0
    #: the linear programme's potential (for :func:`achievable_time`); None when not computed
    potential: GridPotential | None = field(default=None, repr=False, compare=False)


def _grid(workspace: Box, cells: int) -> tuple[list[np.ndarray], np.ndarray]:
    n = workspace.n
    longest = float(np.max(workspace.size))
    per_axis = max(2, cells if n <= 2 else max(2, cells // 3))
    counts = [max(2, int(math.ceil(per_axis * s / longest)) + 1) for s in workspace.size]
    axes = [np.linspace(lo, hi, c) for lo, hi, c in zip(workspace.lo, workspace.hi, counts)]
    return axes, np.array([a[1] - a[0] for a in axes])


def _band_sum(levels: np.ndarray, sup: np.ndarray) -> tuple[float, int | None]:
    """``sum_k (l_{k+1} - l_k) / S_k`` and the first band with ``S_k <= 0`` (then the sum is inf)."""
    bad = np.flatnonzero(~(sup > 0))
    if bad.size:
        return math.inf, int(bad[0])
    return float(np.sum(np.diff(levels) / sup)), None


def _directions(n: int, start: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Unit directions of the linear potentials: every 5 degrees in the plane, else the axes and 64 seeded
    random ones; the start-to-target direction always."""
    if n == 1:
        dirs = np.array([[1.0], [-1.0]])
    elif n == 2:
        ang = np.deg2rad(np.arange(0.0, 360.0, 5.0))
        dirs = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    else:
        rnd = np.random.default_rng(0).normal(size=(64, n))
        dirs = np.vstack([np.eye(n), -np.eye(n), rnd / np.linalg.norm(rnd, axis=1, keepdims=True)])
    seg = target - start
    if np.linalg.norm(seg) > 0:
        dirs = np.vstack([dirs, seg / np.linalg.norm(seg)])
    return dirs


def min_time_lower_bound(dynamics: ControlAffineDynamics, workspace: Box, input_box: Box, start, target,
                         tolerance: float, L_df: float, L_g: float, cells: int = DEFAULT_CELLS,
                         bands: int = DEFAULT_BANDS, lp_cells: int = DEFAULT_LP_CELLS) -> TimeBound:
    """A lower bound on the time any trajectory of ``xdot = f(x) + g(x) u`` (u in the input box) that
    stays in ``workspace`` needs from ``start`` into the ball of radius ``tolerance`` about ``target``.

    Why it is a lower bound. Let ``phi`` be any continuous function on the workspace, affine on each
    cell ``S`` of some subdivision (gradient ``p_S``). Along a trajectory, ``d/dt phi(x(t)) <= max_S
    p_S . xdot <= max_S sigma_S`` a.e., with ``sigma_S`` an upper bound of ``max_{x in S, u} p_S . (f(x) +
    g(x) u)`` over the cells ``S`` containing ``x(t)``. Cut the values between ``phi(start)`` and
    ``phi_end <= min of phi over the ball`` into bands ``[l_k, l_{k+1}]``. To end in the ball the
    trajectory crosses every band, and between its last visit of level ``l_k`` before first reaching
    ``l_{k+1}`` and that first visit it stays inside band ``k``; these intervals are disjoint, and each
    lasts at least ``(l_{k+1} - l_k) / S_k`` with ``S_k`` the largest ``sigma_S`` over cells meeting the
    band (if ``S_k <= 0`` the band cannot be crossed: the bound is infinite). Summing gives
    ``T >= sum_k (l_{k+1} - l_k) / S_k`` for every such ``phi``; refining the bands only raises it, and
    it is tight when ``phi`` is near the minimum-time function (``sigma_S`` near 1). Three families:

    * the *potential*: a Dijkstra approximation of the minimum-time function from the start on a grid
      (16-neighbour stencil in the plane, 26 in space; each edge at the smaller of its end points'
      speeds along it, :func:`speed_along`, slower than :data:`SPEED_FLOOR` counted as that; a second
      potential takes the support function along the edge instead, the larger bound is kept),
      interpolated on the grid's Kuhn simplices. Its interpolation overshoots where the minimum-time
      function has kinks across the simplices, so its ``sigma_S`` reach 1.3-3 there;
    * the *programme's* potential (:func:`lp_potential`, on a grid of ``lp_cells``; 0 skips it): the best
      one on that grid under a sufficient condition for every ``sigma_S <= 1``, the largest of the three
      on routes against the drift (docs/ARCHITECTURE.md §7.4); computed only where the Dijkstra bound is
      finite;
    * *linear* potentials ``phi = d . x`` (:func:`_directions`), whose bands are slabs: exact for constant
      dynamics and near-exact for straight optimal paths.

    ``sigma_S``: the support function of the velocity set (:func:`support`) at the grid nodes of the cell
    (the simplex's vertices; for a slab every node within ``R`` of it) plus ``|p_S| (max ||Df|| + L_g
    max ||u||) R``, ``R`` half the cell diagonal (every point of a Kuhn simplex is that close to one of
    its vertices) and ``max ||Df||`` over the nodes plus ``L_df R``: rigorous given the scenario's
    Lipschitz constants. ``phi_end``: for the potential, the smallest node value within ``tolerance``
    plus a cell diagonal of the target (those nodes hold every vertex of every simplex meeting the
    ball); for ``d . x``, ``d . target - tolerance``. The result is the largest of the bounds.
    """
    start = np.asarray(start, dtype=float).reshape(-1)
    target = np.asarray(target, dtype=float).reshape(-1)
    n = workspace.n
    if start.shape != (n,) or target.shape != (n,):
        raise ShapeError(f"min_time_lower_bound: start and target must have shape ({n},), got "
                         f"{start.shape} and {target.shape}")
    axes, h, X, F, G, R, lip = _grid_data(dynamics, workspace, input_box, cells, L_df, L_g)
    pot, phi_start, phi_end, blocked = max(
        (_potential_bound(X, F, G, axes, h, input_box, start, target, tolerance, lip * R, bands, speed)
         for speed in (speed_along, support)), key=lambda r: r[0])
    best, best_d = -math.inf, np.zeros(n)
    for d in _directions(n, start, target):
        lb = _direction_bound(X, F, G, d, h, R, input_box, start, target, tolerance, lip * R)
        if lb > best:
            best, best_d = lb, d
    lp, lp_nodes, potential = 0.0, 0, None
    if lp_cells > 0 and math.isfinite(pot):
        axes_l, h_l, X_l, F_l, G_l, R_l, lip_l = _grid_data(dynamics, workspace, input_box, lp_cells, L_df, L_g)
        phi = lp_potential(X_l, F_l, G_l, axes_l, h_l, input_box, start, target, tolerance, lip_l * R_l)
        if phi is not None:
            lp = _band_bound(phi, X_l, F_l, G_l, axes_l, h_l, input_box, start, target, tolerance, lip_l * R_l,
                             bands)[0]
            potential = GridPotential(axes_l, h_l, phi)
        lp_nodes = X_l.shape[0]
    return TimeBound(float(max(pot, best, lp)), float(pot), float(best), best_d.tolist(), h.tolist(), X.shape[0],
                     bands, phi_start, phi_end, blocked, float(lp), lp_nodes, potential)


def _grid_data(dynamics: ControlAffineDynamics, workspace: Box, input_box: Box, cells: int, L_df: float,
               L_g: float):
    """The grid of :func:`_grid` with the true ``f``, ``g`` at its nodes, ``R`` (half a cell diagonal) and the
    Lipschitz rate ``lip`` of the velocity set (``max ||Df||`` over the nodes ``+ L_df R + L_g max ||u||``)."""
    n = workspace.n
    axes, h = _grid(workspace, cells)
    X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
    F, G = dynamics.f(X), dynamics.g(X)
    R = 0.5 * float(np.linalg.norm(h))
    jac = dynamics.jacobian_f(X)
    lip = float(np.max(np.linalg.norm(jac, ord=2, axis=(-2, -1)))) + L_df * R + L_g * input_norm_max(input_box)
    return axes, h, X, F, G, R, lip


def _direction_bound(X, F, G, d, h, R, input_box, start, target, tolerance, lip_r) -> float:
    """The band bound of ``phi = d . x``: slabs of width at least ``2 R``, each's sup over the nodes within
    ``R`` of it (every point of the slab is within ``R`` of such a node) plus ``lip_r``."""
    z0, z_end = float(d @ start), float(d @ target) - tolerance
    if z_end <= z0:
        return 0.0
    z = X @ d
    s = support(F, G, np.broadcast_to(d, X.shape), input_box) + lip_r
    width = max(2.0 * R, 1e-12)
    levels = np.linspace(z0, z_end, max(1, int(math.ceil((z_end - z0) / width))) + 1)
    order = np.argsort(z, kind="stable")
    z, s = z[order], s[order]
    lo = np.searchsorted(z, levels[:-1] - R, side="left")
    hi = np.searchsorted(z, levels[1:] + R, side="right")
    sup = np.array([np.max(s[a:b]) if b > a else -math.inf for a, b in zip(lo, hi)])
    return _band_sum(levels, sup)[0]


def _potential_bound(X, F, G, axes, h, input_box, start, target, tolerance, lip_r, bands, edge_speed=speed_along):
    """The band bound of the Dijkstra potential with edges at ``edge_speed``: ``(bound, phi(start), phi_end,
    blocked level or None)``."""
    n = X.shape[1]
    N = X.shape[0]
    counts = [a.size for a in axes]
    index = np.arange(N).reshape(counts)
    reach = 2 if n <= 2 else 1
    rows, cols, weights = [], [], []
    for off in itertools.product(range(-reach, reach + 1), repeat=n):
        o = np.array(off)
        if not np.any(o) or math.gcd(*np.abs(o).tolist()) != 1:
            continue
        src = index[tuple(slice(max(0, -v), c - max(0, v)) for v, c in zip(o, counts))].ravel()
        dst = index[tuple(slice(max(0, v), c - max(0, -v)) for v, c in zip(o, counts))].ravel()
        step = o * h
        length = float(np.linalg.norm(step))
        d = np.broadcast_to(step / length, (src.size, n))
        speed = np.minimum(edge_speed(F[src], G[src], d, input_box), edge_speed(F[dst], G[dst], d, input_box))
        rows.append(src)
        cols.append(dst)
        weights.append(length / np.maximum(speed, SPEED_FLOOR))
    graph = csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(N, N))
    source = int(np.argmin(np.linalg.norm(X - start, axis=1)))
    phi = dijkstra(graph, directed=True, indices=source)
    phi = np.where(np.isfinite(phi), phi, np.max(phi[np.isfinite(phi)]))
    return _band_bound(phi, X, F, G, axes, h, input_box, start, target, tolerance, lip_r, bands)


def _strides(counts) -> np.ndarray:
    """Node-index step per axis of a grid with ``counts`` nodes per axis (``meshgrid(indexing="ij")`` order)."""
    return np.array([int(np.prod(counts[a + 1:])) for a in range(len(counts))])


def _kuhn_simplices(counts) -> list[tuple[tuple[int, ...], np.ndarray]]:
    """Per Kuhn permutation, the node indices (cells, n+1) of its simplex in every cell of a grid with
    ``counts`` nodes per axis: vertices ``v_0 .. v_n`` along the permutation's axes."""
    n = len(counts)
    strides = _strides(counts)
    base = np.stack(np.meshgrid(*[np.arange(c - 1) for c in counts], indexing="ij"), -1).reshape(-1, n) @ strides
    out = []
    for perm in kuhn_permutations(n):
        verts = [base]
        for a in perm:
            verts.append(verts[-1] + strides[a])
        out.append((perm, np.stack(verts, axis=1)))
    return out


def _cell_weights(axes, h, x) -> tuple[np.ndarray, np.ndarray]:
    """The nodes (k, 2^n) of the grid cell holding each point ``x`` (k, n) (the boundary cell for points on
    or beyond the grid's edge) and their Kuhn barycentric weights (k, 2^n), vertex bit ``a`` set = ``+h``
    along axis ``a``: ``(weights * phi[nodes]).sum(1)`` interpolates node values ``phi``."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    counts = np.array([a.size for a in axes])
    lo = np.array([a[0] for a in axes])
    corner = np.clip(np.floor((x - lo) / h), 0, counts - 2).astype(int)
    n = x.shape[1]
    bits = np.array([[(j >> a) & 1 for a in range(n)] for j in range(2**n)])        # (2^n, n)
    nodes = (corner[:, None, :] + bits[None]) @ _strides(counts)                     # (k, 2^n)
    return nodes, unit_barycentric_weights((x - (lo + corner * h)) / h)


def _near_target(X, h, target, tolerance: float) -> np.ndarray:
    """(N,) bool: the nodes within ``tolerance`` plus a cell diagonal of the target, which hold every vertex
    of every simplex meeting the target ball."""
    return np.linalg.norm(X - target, axis=1) <= tolerance + float(np.linalg.norm(h)) + 1e-12


def _band_bound(phi, X, F, G, axes, h, input_box, start, target, tolerance, lip_r, bands):
    """The band bound of :func:`min_time_lower_bound` for any potential ``phi`` (N,) at the grid nodes,
    interpolated on the grid's Kuhn simplices: ``(bound, phi(start), phi_end, blocked level or None)``.
    Rigorous whatever ``phi`` is (a solver's inexact answer included): its ``sigma_S`` are computed here."""
    n = X.shape[1]
    nodes, weights = _cell_weights(axes, h, start)
    phi_start = float(weights[0] @ phi[nodes[0]])
    phi_end = float(np.min(phi[_near_target(X, h, target, tolerance)]))
    if phi_end <= phi_start:
        return 0.0, phi_start, phi_end, None
    vmin_all, vmax_all, sigma_all = [], [], []
    for perm, V in _kuhn_simplices([a.size for a in axes]):
        pv = phi[V]
        p = np.zeros((V.shape[0], n))
        for k, a in enumerate(perm):
            p[:, a] = (pv[:, k + 1] - pv[:, k]) / h[a]
        sig = np.max(support(F[V], G[V], p[:, None, :], input_box), axis=1) + np.linalg.norm(p, axis=1) * lip_r
        vmin_all.append(pv.min(axis=1))
        vmax_all.append(pv.max(axis=1))
        sigma_all.append(sig)
    vmin, vmax, sigma = (np.concatenate(a) for a in (vmin_all, vmax_all, sigma_all))
    keep = (vmax >= phi_start) & (vmin <= phi_end)
    order = np.argsort(vmin[keep], kind="stable")
    vmin, vmax, sigma = vmin[keep][order], vmax[keep][order], sigma[keep][order]
    levels = np.linspace(phi_start, phi_end, bands + 1)
    sup = np.full(bands, -math.inf)
    for k in range(bands):
        upto = np.searchsorted(vmin, levels[k + 1], side="right")
        meets = vmax[:upto] >= levels[k]
        if np.any(meets):
            sup[k] = float(np.max(sigma[:upto][meets]))
    total, bad = _band_sum(levels, sup)
    return total, phi_start, phi_end, None if bad is None else float(levels[bad])


def lp_potential(X, F, G, axes, h, input_box: Box, start, target, tolerance: float, lip_r: float) -> np.ndarray | None:
    """The grid potential ``phi`` (N,) with the largest ``phi_end - phi(start)`` (``phi_end`` the smallest
    value at the nodes within ``tolerance`` plus a cell diagonal of the target, as in :func:`_band_bound`)
    under a sufficient condition for every ``sigma_S <= 1`` (:func:`min_time_lower_bound`): a linear
    programme, solved with HiGHS.

    ``phi`` is affine on the grid's Kuhn simplices; on simplex ``S`` its gradient ``p_S`` is linear in the
    node values, and ``sigma_S <= 1`` holds if ``p_S . (f(v) + g(v) u_c) + lip_r ||p_S||_1 <= 1`` at the
    simplex's vertices ``v`` and the input box's corners ``u_c`` (the support function of a box's image is
    attained at a corner; ``||p||_1 >= ||p||_2`` through ``||p||_1 <= sum a_i``, ``a_i >= |p_i|``). Then
    ``phi`` is a subsolution of the minimum-time problem and the difference is a lower bound; the caller
    recomputes the bound from ``phi`` with :func:`_band_bound`, so it holds whatever the solver's accuracy.
    The Dijkstra potential is one guess of such a ``phi`` (its ``sigma_S`` reach 1.3-3 at its kinks); this
    is the best one under the condition. None if the solver returns no point. Rows: ``(n + 1) 2^m + 2n`` per simplex.
    """
    N, n = X.shape
    m = input_box.n
    corners = np.where(np.array([[(j >> a) & 1 for a in range(m)] for j in range(2**m)], bool),
                       input_box.hi, input_box.lo)                                   # (2^m, m)
    W = F[:, None, :] + np.einsum("pij,cj->pci", G, corners)                        # (N, 2^m, n)
    rows, cols, vals, rhs = [], [], [], []
    n_rows = 0
    n_aux = 0
    for perm, V in _kuhn_simplices([a.size for a in axes]):                         # V (C, n+1)
        C = V.shape[0]
        D = np.zeros((n, n + 1))                                                     # p = D phi[V]
        for k, a in enumerate(perm):
            D[a, k + 1], D[a, k] = 1.0 / h[a], -1.0 / h[a]
        aux = N + n_aux + np.arange(C)[:, None] * n + np.arange(n)[None, :]          # (C, n) columns of a
        n_aux += C * n
        for a in range(n):                                                          # +-p_a - a_a <= 0
            for sign in (1.0, -1.0):
                r = n_rows + np.arange(C)
                n_rows += C
                rows += [np.repeat(r, n + 1), r]
                cols += [V.ravel(), aux[:, a]]
                vals += [np.tile(sign * D[a], C), np.full(C, -1.0)]
                rhs.append(np.zeros(C))
        for j in range(n + 1):                                                      # p . w + lip_r sum a <= 1
            for c in range(2**m):
                r = n_rows + np.arange(C)
                n_rows += C
                coef = W[V[:, j], c] @ D                                             # (C, n+1)
                rows += [np.repeat(r, n + 1), np.repeat(r, n)]
                cols += [V.ravel(), aux.ravel()]
                vals += [coef.ravel(), np.full(C * n, lip_r)]
                rhs.append(np.ones(C))
    z = N + n_aux
    near = np.flatnonzero(_near_target(X, h, target, tolerance))
    r = n_rows + np.arange(near.size)
    n_rows += near.size
    rows += [r, r]
    cols += [np.full(near.size, z), near]
    vals += [np.ones(near.size), -np.ones(near.size)]
    rhs.append(np.zeros(near.size))
    A = csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_rows, z + 1))
    obj = np.zeros(z + 1)
    obj[z] = -1.0
    nodes, weights = _cell_weights(axes, h, start)
    np.add.at(obj, nodes[0], weights[0])
    bounds = [(-LP_PHI_MAX, LP_PHI_MAX)] * N + [(0.0, None)] * n_aux + [(None, None)]
    res = linprog(obj, A_ub=A, b_ub=np.concatenate(rhs), bounds=bounds, method="highs-ipm")
    return None if res.x is None else np.asarray(res.x[:N])


@dataclass(frozen=True)
class GridPotential:
    """A potential given by its values ``phi`` (N,) at the nodes of a grid (``axes``, spacing ``h``),
    affine on the grid's Kuhn simplices; calling it interpolates at points ``x`` (k, n) -> (k,)."""

    axes: list
    h: np.ndarray
    phi: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        nodes, weights = _cell_weights(self.axes, self.h, x)
        return np.sum(weights * self.phi[nodes], axis=1)


#: Control period (s) and input grid (points per input axis) of :func:`achievable_time`'s trajectories.
ACHIEVABLE_DT = 0.01
ACHIEVABLE_GRID = 11
#: A run of :func:`achievable_time` that gains nothing for this long (s) is abandoned.
ACHIEVABLE_STALL_S = 2.0


def achievable_time(dynamics: ControlAffineDynamics, workspace: Box, input_box: Box, start, target,
                    tolerance: float, potential: GridPotential | None = None, t_max: float = 300.0,
                    dt: float = ACHIEVABLE_DT, grid: int = ACHIEVABLE_GRID) -> float:
    """The time (s) a trajectory of the TRUE dynamics takes from ``start`` into the tolerance ball: an upper
    bound on the minimum time (``inf`` if no run arrives within ``t_max``), to bracket it with the lower bound.

    Inputs from a ``grid``-per-axis grid of the input box, held for ``dt`` (RK4), chosen each period by a
    one-step lookahead among those that stay in the workspace: the end point nearest the target
    (*greedy*), and, given ``potential`` (the linear programme's, :func:`lp_potential`), the largest
    potential until within four of its cell diagonals of the target, greedy from there (*ascent*: it
    follows the subsolution that gives the lower bound, so it finds the detours against the drift that
    greedy misses). The faster of the two; a run that gains nothing for :data:`ACHIEVABLE_STALL_S` is
    abandoned (the potential's maximum need not lie at the target, and greedy stalls behind walls of
    drift). The workspace is checked at the end of each period, arrival at each period's end, so the
    time reported is that of a real sampled trajectory or later. Sampled-data control with full
    knowledge of ``f`` and ``g``: evaluation only.
    """
    start = np.asarray(start, dtype=float).reshape(-1)
    target = np.asarray(target, dtype=float).reshape(-1)
    axes_u = [np.linspace(lo, hi, grid) for lo, hi in zip(input_box.lo, input_box.hi)]
    inputs = np.stack(np.meshgrid(*axes_u, indexing="ij"), -1).reshape(-1, input_box.n)
    near = 4.0 * float(np.linalg.norm(potential.h)) if potential is not None else math.inf

    def rhs(y: np.ndarray) -> np.ndarray:
        return dynamics.f(y) + np.einsum("kij,kj->ki", dynamics.g(y), inputs)

    def run(use_potential: bool) -> float:
        x, t = start.copy(), 0.0
        phase, best, best_t = None, -math.inf, 0.0
        while np.linalg.norm(x - target) > tolerance:
            if t >= t_max or t - best_t > ACHIEVABLE_STALL_S:
                return math.inf
            ascent = use_potential and np.linalg.norm(x - target) > near
            if ascent != phase:                       # a new phase measures its own progress
                phase, best, best_t = ascent, -math.inf, t
            ends = rk4(rhs, np.broadcast_to(x, (inputs.shape[0], x.size)), dt)
            inside = np.all((ends >= workspace.lo) & (ends <= workspace.hi), axis=1)
            if not np.any(inside):
                return math.inf
            value = potential(ends) if ascent else -np.linalg.norm(ends - target, axis=1)
            k = int(np.argmax(np.where(inside, value, -math.inf)))
            x, t = ends[k], t + dt
            if value[k] > best + 1e-9:
                best, best_t = float(value[k]), t
        return t

    return float(min([run(False)] + ([run(True)] if potential is not None else [])))


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


#: RK4 steps per control period when following the drift flow of :func:`start_learnability`.
DRIFT_SUBSTEPS = 20


@dataclass(frozen=True)
class StartLearnability:
    """Answer (c) of the module docstring: does the start survive the periods no learner can control?"""

    learnable: bool
    periods: int  # m control periods of drift that no learner can be sure to oppose
    duration_s: float  # periods / control rate
    clearance_m: float  # distance of the start from the workspace boundary
    drift_travel_m: float  # distance of the drift flow's end point (or exit point) from the start
    exit_s: float | None  # when the drift flow leaves the workspace; None if it stays in

    def to_dict(self) -> dict:
        return {"learnable": self.learnable, "periods": self.periods, "duration_s": self.duration_s,
                "clearance_m": self.clearance_m, "drift_travel_m": self.drift_travel_m, "exit_s": self.exit_s}


def start_learnability(dynamics: ControlAffineDynamics, workspace: Box, start, rate_hz: float,
                       periods: int | None = None) -> StartLearnability:
    """Whether the drift flow ``xdot = f(x)`` from ``start`` stays in ``workspace`` for ``m`` control periods.

    Why ``m`` periods (``m`` = input dimension) bound what ANY method can do that knows the input bounds and
    Lipschitz constants but not ``g``: the input ``u_k`` of period ``k`` is chosen from the poses up to its
    start, which show the effects of ``u_0 .. u_{k-1}`` only. Let ``w = g(start)^T f / |f|`` (how the inputs act
    along the drift). An adversary choosing ``g(start)`` as the learner goes (its value at a point is not
    constrained by ``L_g``) keeps ``w`` orthogonal to the inputs of periods ``0 .. m-2`` (they span at most
    ``m - 1`` dimensions) and picks its sign at period ``m - 1`` so that ``w . u_{m-1} >= 0``; ``w``'s length and
    the other rows of ``g`` stay free, so ``g`` can be invertible and hold the robot still inside the input
    bounds. Then the velocity along the drift is at least ``|f|`` in each of the periods ``0 .. m-1`` whatever
    the learner does, and the sideways velocity can be made as small as the adversary likes: the robot follows
    the drift flow for ``m dt``. A start from which that flow leaves the workspace is lost for some ``g``
    consistent with the learner's knowledge (``g`` varies by at most ``L_g`` times the distance travelled, which
    the argument neglects: under a metre, 0.03 on the case study); a learner may still survive it by luck. Our
    bootstrap (docs/ARCHITECTURE.md §4.3) spends period 0 on the drift alone, so its own worst case is one
    period longer. The family generator (§7.5) refuses starts that fail this test.
    """
    start = np.asarray(start, dtype=float).reshape(-1)
    if start.shape != (workspace.n,):
        raise ShapeError(f"start_learnability: start has shape {start.shape}, expected ({workspace.n},)")
    periods = dynamics.m if periods is None else int(periods)
    dt = 1.0 / float(rate_hz)
    clearance = float(np.min(np.minimum(start - workspace.lo, workspace.hi - start)))

    x = start.copy()
    h = dt / DRIFT_SUBSTEPS
    for k in range(periods * DRIFT_SUBSTEPS):
        x = rk4(dynamics.f, x, h)
        if not workspace.contains(x):
            return StartLearnability(False, periods, periods * dt, clearance,
                                     float(np.linalg.norm(x - start)), (k + 1) * h)
    return StartLearnability(True, periods, periods * dt, clearance, float(np.linalg.norm(x - start)), None)


def _finite(v: float) -> float | None:
    """JSON has no infinity: None stands for it."""
    return float(v) if math.isfinite(v) else None


def time_bracket(scenario: Scenario, dynamics: ControlAffineDynamics, cells: int = DEFAULT_CELLS,
                 bands: int = DEFAULT_BANDS, lp_cells: int = DEFAULT_LP_CELLS,
                 achievable: bool = True) -> tuple[TimeBound, float]:
    """Answer (b) for ``scenario`` under its true ``dynamics``: the lower bound and, with ``achievable`` and a
    finite bound, the achievable time (s; inf otherwise), between which the minimum time lies."""
    tol = float(scenario["target_tolerance"])
    tb = min_time_lower_bound(dynamics, scenario.workspace, scenario.input_box, scenario.start, scenario.target,
                              tol, float(scenario["lipschitz.L_df"]), float(scenario["lipschitz.L_g"]),
                              cells=cells, bands=bands, lp_cells=lp_cells)
    reach = math.inf
    if achievable and math.isfinite(tb.lower_bound_s):
        reach = achievable_time(dynamics, scenario.workspace, scenario.input_box, scenario.start, scenario.target,
                                tol, tb.potential)
    return tb, reach


def oracle(scenario: Scenario, partition: str = "initial", cells: int = DEFAULT_CELLS,
           bands: int = DEFAULT_BANDS, lp_cells: int = DEFAULT_LP_CELLS) -> dict:
    """Both answers for ``scenario`` as a JSON-ready dict (see the module docstring)."""
    dyn = scenario.dynamics()
    part = scenario_partition(scenario, partition)
    cert = certify_true_tiles(scenario, part, dyn)
    path = tile_path(cert, part.locate(scenario.start), part.locate(scenario.target))
    tb, reach = time_bracket(scenario, dyn, cells, bands, lp_cells)
    return {
        "scenario": scenario["name"], "partition": partition, "tiles": len(cert.ids),
        "certified_facets": int(cert.feasible.sum()),
        "start": scenario.start.tolist(), "target": scenario.target.tolist(),
        "start_tile": path.start_tile, "target_tile": path.target_tile,
        "feasible": path.feasible, "path": path.path,
        "path_time_bound_s": _finite(path.path_time_bound_s),
        "blocking_facets": path.blocking_facets,
        "min_time_lower_bound_s": _finite(tb.lower_bound_s),
        "achievable_time_s": _finite(reach),
        "time_bound": {"potential_bound_s": _finite(tb.potential_bound_s),
                       "direction_bound_s": _finite(tb.direction_bound_s), "direction": tb.direction,
                       "lp_bound_s": _finite(tb.lp_bound_s), "lp_nodes": tb.lp_nodes,
                       "grid_h": tb.grid_h, "nodes": tb.nodes, "bands": tb.bands,
                       "potential_start_s": tb.potential_start_s, "potential_end_s": tb.potential_end_s,
                       "blocked_at_level_s": tb.blocked_level_s},
        "start_learnability": start_learnability(dyn, scenario.workspace, scenario.start,
                                                 float(scenario["control.rate_hz"])).to_dict(),
    }


def format_report(rep: dict) -> str:
    """The human-readable table of :func:`oracle`'s result."""
    def box(b):
        return " x ".join(f"[{lo:g}, {hi:g}]" for lo, hi in b)

    lines = [f"oracle (true dynamics; evaluation only): {rep['scenario']}",
             f"partition {rep['partition']}: {rep['tiles']} tiles, {rep['certified_facets']} certified facets; "
             f"start tile {rep['start_tile']}, target tile {rep['target_tile']}",
             f"tile path: {'FEASIBLE' if rep['feasible'] else 'INFEASIBLE'}"]
    if rep["feasible"]:
        lines.append(f"  {len(rep['path'])} facets, sum of exit-time bounds {rep['path_time_bound_s']:.2f} s")
        lines.append(f"  {'tile':>5}  {'box':<28} {'facet':<5} {'to':>5}  {'T bound [s]':>11}")
        for s in rep["path"]:
            lines.append(f"  {s['tile']:>5}  {box(s['box']):<28} {s['facet']:<5} {s['to']:>5}  "
                         f"{s['time_bound_s']:>11.3f}{'  blind' if s['blind'] else ''}")
    else:
        lines.append(f"  blocking facets ({len(rep['blocking_facets'])}; first those whose neighbour reaches "
                     "the target):")
        lines.append(f"  {'tile':>5}  {'box':<28} {'facet':<5} {'fails by [m/s]':>14}  to target")
        for b in rep["blocking_facets"]:
            lines.append(f"  {b['tile']:>5}  {box(b['box']):<28} {b['facet']:<5} {b['fails_by_mps']:>14.3f}  "
                         f"{'yes' if b['leads_to_target'] else 'no'}")
    lb = rep["min_time_lower_bound_s"]
    tb = rep["time_bound"]
    def sec(v):
        return "inf" if v is None else f"{v:.3f} s"

    programme = "not computed" if not tb["lp_nodes"] else sec(tb["lp_bound_s"]) if tb["lp_bound_s"] else "no solution"
    lines.append(f"continuous minimum time >= {'inf (no trajectory)' if lb is None else sec(lb)} "
                 f"(potential {sec(tb['potential_bound_s'])}, programme {programme}, best direction "
                 f"({', '.join(f'{v:.2f}' for v in tb['direction'])}) {sec(tb['direction_bound_s'])}; "
                 f"grid h {', '.join(f'{v:.3f}' for v in tb['grid_h'])} m, {tb['nodes']} nodes)")
    lines.append(f"continuous minimum time <= {sec(rep['achievable_time_s'])} (a trajectory of the true dynamics, "
                 f"inputs held {ACHIEVABLE_DT:g} s)")
    sl = rep["start_learnability"]
    lines.append(f"start {'LEARNABLE' if sl['learnable'] else 'NOT LEARNABLE'}: the drift alone over the first "
                 f"{sl['periods']} control periods ({sl['duration_s']:.3f} s) "
                 + (f"carries the robot {sl['drift_travel_m']:.3f} m, out of the workspace at {sl['exit_s']:.3f} s"
                    if not sl["learnable"] else f"carries the robot {sl['drift_travel_m']:.3f} m and it stays in")
                 + f" (clearance {sl['clearance_m']:.3f} m)")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m blind_planner.tools.oracle", description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", required=True, metavar="FILE", help="scenario YAML file")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                        help="override one scenario value (YAML syntax); repeatable")
    parser.add_argument("--partition", choices=PARTITIONS, default="initial",
                        help="initial: the planner's initial partition (default); finest: every tile at h_min")
    parser.add_argument("--cells", type=int, default=DEFAULT_CELLS,
                        help=f"grid cells along the longest axis for the time bound (default {DEFAULT_CELLS})")
    parser.add_argument("--lp-cells", type=int, default=DEFAULT_LP_CELLS,
                        help="grid cells of the linear programme's potential (0: skip it; default "
                             f"{DEFAULT_LP_CELLS}, about 7 s on the case study)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    args = parser.parse_args(argv)
    if args.cells < 2 or args.lp_cells < 0:
        parser.error(f"--cells must be >= 2 and --lp-cells >= 0, got {args.cells} and {args.lp_cells}")
    try:
        scenario = Scenario.load(args.scenario, args.overrides)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    rep = oracle(scenario, args.partition, cells=args.cells, lp_cells=args.lp_cells)
    print(json.dumps(rep, indent=2) if args.json else format_report(rep))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
