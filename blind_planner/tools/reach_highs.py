"""Facet labelling by one HiGHS LP per facet: the baseline of the labelling benchmark and its test.

:mod:`blind_planner.reach.facet` and :mod:`blind_planner.reach.predicted` label every facet of a
partition at once by batched vertex enumeration. Here the same conditions are written out directly,
facet by facet, as one ``scipy.optimize.linprog`` (HiGHS) problem each, so that the vectorised
labels can be checked against a general LP solver (test/test_bench_equalities.py) and timed
against it (``python -m blind_planner.tools.bench --only reach_labelling``).

The conditions (paper eqs. reachOriginal1-4; reachableCondition / nonreachableCondition for a model
set Theta; docs/ARCHITECTURE.md §4.4, §4.5, §9.4): for exit facet ``F_e`` (outward normal ``n_e``)
and every vertex ``v_j`` of the box, ``w_j = v_j - x_ref``, a vertex input ``u_j`` with

* exit: ``n_e^T (A w_j + B u_j + c) - kappa r_j(u_j) >= exit_margin + remainder``;
* every facet ``i`` of ``W_j`` other than ``e`` (one per axis; on the exit axis the facet opposite
  ``F_e`` for the vertices not on ``F_e``): ``-n_i^T (A w_j + B u_j + c) - kappa r_j(u_j) >= side_margin
  + remainder``;

where ``r_j(u) = eps_A ||w_j|| + eps_B ||u||_2 + eps_c`` is the worst case over the Frobenius balls
(``kappa = +1``: certify, for every model; ``kappa = -1``: the expanded set, for some model per row).
``||u||_2`` is bounded above on each cell ``s`` of :func:`reach.facet.input_cells` by the affine
``a_s + w_s^T u``, the same sound relaxation the vectorised code uses (it keeps both labels sound), so
each vertex may use any cell. One LP per facet holds a block ``(u_js, t_js)`` per vertex and cell:
maximise ``sum t_js`` subject to ``exit slack >= t_js``, ``side slacks >= gamma t_js``, ``u_js`` in
cell ``s``. The blocks share no variable, so at the optimum each ``t_js`` is its own maximum, and
vertex ``j`` is satisfiable iff ``max_s t_js >= -TOL``: a facet is feasible (certified) iff that holds
at every vertex, excluded iff the expanded set fails it at some vertex. Labels then follow
:func:`reach.predicted.predicted_reachability`: references nearest first, the expanded test before
the certificate, a decided facet not tested again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from blind_planner.geometry.boxes import Box, vertex_bits
from blind_planner.models.affine import AffineModel, predicted_model_set
from blind_planner.reach.facet import DEFAULT_GAMMA, TOL, InputCells, input_cells, tile_remainder
from blind_planner.reach.predicted import MAX_REFERENCES

#: Labels as :mod:`blind_planner.abstraction.document` spells them.
CERTIFIED, UNCERTAIN, EXCLUDED = "certified", "uncertain", "excluded"

#: A small 3-D scenario (none ships): the case-study drift and input matrix with a third, weakly
#: nonlinear axis and a third input; an 8 m cube of 4 m coarse tiles refined to 2 m about a 2 m blind
#: cube and along the start-target diagonal across it (22 tiles: 3-D labelling costs ~100x a 2-D tile, so
#: it is kept small). The Lipschitz constants bound the Hessian of f and the variation of g (Frobenius).
SCENARIO_3D = {
    "name": "bench_3d",
    "workspace": [[-4, 4], [-4, 4], [-4, 4]],
    "input_bounds": [[-5, 5], [-5, 5], [-5, 5]],
    "dynamics": {"f": ["-0.5*sin(0.1*x1 - 0.2*x2) - 4.5", "-0.2*sin(0.3*x1 - 0.1*x2) - 4.5",
                       "-0.3*sin(0.2*x3) - 1.0"],
                 "g": [["1 + 0.02*x1", "0.02*x2", "0"], ["0.02*x1", "-1 + 0.02*x2", "0"],
                       ["0", "0", "1 + 0.01*x3"]]},
    "lipschitz": {"L_df": 0.045, "L_g": 0.03},
    "blind_regions": [[[0, 2], [0, 2], [0, 2]]],
    "start": [3.0, 3.0, 3.0],
    "target": [-3.0, -3.0, -3.0],
    "partition": {"coarse_size": 4.0, "h_min": 2.0},
}


@dataclass(frozen=True)
class FacetLP:
    """One facet's LP outcome: ``t_min`` = min over vertices of the best cell's ``t*`` (m/s; >= -TOL iff
    every vertex is satisfiable; -inf if HiGHS did not solve it), ``status`` linprog's status (0: optimal)."""

    t_min: float
    status: int


def facet_lp(box: Box, model: AffineModel, eps, cells: InputCells, facet: int, *, kappa: float,
             exit_margin: float, side_margin: float, remainder: float,
             gamma: float = DEFAULT_GAMMA) -> FacetLP:
    """Solve the vertex conditions of one facet as one HiGHS LP (module docstring); returns its ``t_min``."""
    n, m = model.n, model.m
    eA, eB, ec = (float(v) for v in eps)
    axis, sign = facet // 2, (1.0 if facet % 2 == 1 else -1.0)
    bits = vertex_bits(n).astype(bool)
    verts = np.where(bits, box.hi, box.lo)
    S, q = cells.S, cells.H.shape[1]
    rows, cols, vals, rhs = [], [], [], []
    r = 0
    blocks = 0
    for v in verts:
        w = v - model.x_ref
        drift = model.A @ w + model.c
        base = eA * np.linalg.norm(w) + ec
        # facets of W_j other than e: (normal, margin); one per axis, the exit axis only off F_e
        on_exit = (v[axis] == box.hi[axis]) if sign > 0 else (v[axis] == box.lo[axis])
        sides = []
        for d in range(n):
            if d == axis and on_exit:
                continue
            nd = np.zeros(n)
            nd[d] = 1.0 if v[d] == box.hi[d] else -1.0
            sides.append(nd)
        ne = np.zeros(n)
        ne[axis] = sign
        for s in range(S):
            col_u, col_t = blocks * (m + 1), blocks * (m + 1) + m
            # exit: -(n_e^T B - kappa eB w_s) u + t <= n_e^T drift - kappa (base + eB a_s) - margin
            coef = -(ne @ model.B - kappa * eB * cells.w[s])
            rows += [r] * (m + 1)
            cols += list(range(col_u, col_u + m)) + [col_t]
            vals += list(coef) + [1.0]
            rhs.append(ne @ drift - kappa * (base + eB * cells.a[s]) - exit_margin - remainder)
            r += 1
            for ni in sides:
                # side: (n_i^T B + kappa eB w_s) u + gamma t <= -n_i^T drift - kappa (base + eB a_s) - margin
                coef = ni @ model.B + kappa * eB * cells.w[s]
                rows += [r] * (m + 1)
                cols += list(range(col_u, col_u + m)) + [col_t]
                vals += list(coef) + [gamma]
                rhs.append(-(ni @ drift) - kappa * (base + eB * cells.a[s]) - side_margin - remainder)
                r += 1
            for k in range(q):
                rows += [r] * m
                cols += list(range(col_u, col_u + m))
                vals += list(cells.H[s, k])
                rhs.append(cells.g[s, k])
                r += 1
            blocks += 1
    nv = blocks * (m + 1)
    A_ub = sparse.csr_matrix((vals, (rows, cols)), shape=(r, nv))
    obj = np.zeros(nv)
    obj[m::m + 1] = -1.0
    res = linprog(obj, A_ub=A_ub, b_ub=np.array(rhs), bounds=(None, None), method="highs")
    if res.status != 0:
        return FacetLP(float("-inf"), int(res.status))
    t = res.x[m::m + 1].reshape(len(verts), S)
    return FacetLP(float(np.min(np.max(t, axis=1))), 0)


def identified_labels(box: Box, model: AffineModel, input_box: Box, *, exit_margin: float, side_margin: float,
                      L_df: float, L_g: float) -> tuple[list[str], list[float]]:
    """Labels of an identified tile (known model plus the within-tile remainder): certified or excluded per
    facet; and each facet's ``t_min``."""
    rem = float(tile_remainder(box.lo[None], box.hi[None], model.x_ref[None], input_box, L_df, L_g)[0])
    cells = input_cells(input_box, "none")
    labels, ts = [], []
    for k in range(2 * box.n):
        lp = facet_lp(box, model, (0.0, 0.0, 0.0), cells, k, kappa=1.0, exit_margin=exit_margin,
                      side_margin=side_margin, remainder=rem)
        labels.append(CERTIFIED if lp.t_min >= -TOL else EXCLUDED)
        ts.append(lp.t_min)
    return labels, ts


def predicted_labels(box: Box, references: list[AffineModel], input_box: Box, *, exit_margin: float,
                     side_margin: float, L_df: float, L_g: float, reference: str = "intersection",
                     max_references: int | None = MAX_REFERENCES) -> tuple[list[str], list[float]]:
    """Labels of an unidentified tile from identified ``references`` (paper §III-A), facet by facet:
    visiting references nearest first (``"intersection"``, at most ``max_references``; ``"nearest"``:
    one), the expanded set infeasible -> excluded, else the certificate feasible -> certified, else the
    next reference; uncertain when none decides. Also each facet's deciding ``t_min`` (the last tested)."""
    centre = box.center
    dist = np.linalg.norm(centre[None, :] - np.array([r.x_ref for r in references]), axis=-1)
    order = np.argsort(dist, kind="stable")
    k = 1 if reference == "nearest" else (len(order) if max_references is None else min(len(order), max_references))
    rem = float(tile_remainder(box.lo[None], box.hi[None], centre[None], input_box, L_df, L_g)[0])
    cells = input_cells(input_box, "l2")
    thetas = [predicted_model_set(references[i], centre, L_df, L_g) for i in order[:k]]
    labels, ts = [], []
    for f in range(2 * box.n):
        label, t_last = UNCERTAIN, float("nan")
        for th in thetas:
            eps = (th.eps_A, th.eps_B, th.eps_c)
            expand = facet_lp(box, th.center, eps, cells, f, kappa=-1.0, exit_margin=0.0, side_margin=0.0,
                              remainder=0.0)
            t_last = expand.t_min
            if expand.t_min < -TOL:
                label = EXCLUDED
                break
            cert = facet_lp(box, th.center, eps, cells, f, kappa=1.0, exit_margin=exit_margin,
                            side_margin=side_margin, remainder=rem)
            t_last = cert.t_min
            if cert.t_min >= -TOL:
                label = CERTIFIED
                break
        labels.append(label)
        ts.append(t_last)
    return labels, ts


def route_identified_builder(scenario, max_identified: int = 8, samples: int = 400):
    """An :class:`abstraction.builder.AbstractionBuilder` of ``scenario`` whose observed tiles crossed by the
    start-target segment (the first ``max_identified`` from the start) carry the true linearisation at
    their centre, as after the robot's first identifications; the other observed tiles are predicted."""
    from blind_planner.abstraction.builder import AbstractionBuilder
    from blind_planner.models.true_dynamics import ControlAffineDynamics
    from blind_planner.tools.oracle import identify_with_true_models

    b = AbstractionBuilder(scenario)
    p = b.partition
    dyn = ControlAffineDynamics.from_spec(scenario["dynamics"], p.n)
    start, target = np.asarray(scenario["start"], dtype=float), np.asarray(scenario["target"], dtype=float)
    chosen: list[int] = []
    for a in np.linspace(0.0, 1.0, samples):
        t = p.locate(start + a * (target - start))
        if t not in chosen and not p.is_blind(t):
            chosen.append(t)
    identify_with_true_models(b, dyn, chosen[:max_identified])
    return b


def partition_labels(builder) -> tuple[dict[int, list[str]], dict[int, list[float]]]:
    """HiGHS labels of every observed tile of an :class:`abstraction.builder.AbstractionBuilder` (its
    identified models, noise-free; the rest predicted from them): ``({tile: labels}, {tile: t_min})``."""
    p = builder.partition
    s = builder.s
    em, sm = builder.exit_margin, builder.side_margin
    refs = [m for _, m in sorted(builder.models.items())]
    labels, ts = {}, {}
    for t in p.tile_ids():
        if p.is_blind(t):
            continue
        box = p.box(t)
        if t in builder.models:
            labels[t], ts[t] = identified_labels(box, builder.models[t], builder.input_box, exit_margin=em,
                                                 side_margin=sm, L_df=builder.L_df, L_g=builder.L_g)
        elif refs:
            labels[t], ts[t] = predicted_labels(box, refs, builder.input_box, exit_margin=em, side_margin=sm,
                                                L_df=builder.L_df, L_g=builder.L_g,
                                                reference=s["reachability.bounds_reference"])
        else:
            labels[t], ts[t] = [UNCERTAIN] * (2 * p.n), [float("nan")] * (2 * p.n)
    return labels, ts


def compare_labels(abstraction, labels: dict, t_min: dict) -> tuple[int, int, float]:
    """Facet labels of ``abstraction`` against the HiGHS ``labels`` on every facet with a neighbour:
    ``(facets compared, mismatches, smallest |t_min|)`` (how close the LP verdicts come to their threshold).

    Ours EXPLORABLE counts as EXCLUDED: it is a relabel of an EXCLUDED facet of an identified tile that
    the fit reaches under relaxed margins (docs/ARCHITECTURE.md §4.11), which the LP conditions here do
    not know; it is compared with HiGHS as the EXCLUDED label it replaced."""
    from blind_planner.abstraction.document import BOUNDARY, EXPLORABLE

    compared, mismatched, closest = 0, 0, float("inf")
    for t, lab in labels.items():
        ours = abstraction.tiles[t].facet_labels
        for k, ref in enumerate(lab):
            if ours[k] == BOUNDARY:
                continue
            compared += 1
            mismatched += (EXCLUDED if ours[k] == EXPLORABLE else ours[k]) != ref
            if np.isfinite(t_min[t][k]):
                closest = min(closest, abs(float(t_min[t][k])))
    return compared, mismatched, closest
