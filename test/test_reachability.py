"""Facet reachability (paper eqs. reachOriginal1-4): hand cases, HiGHS agreement, closed-loop simulation."""

import re

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box, barycentric_weights, incidence, unit_barycentric_weights, unit_normals
from blind_planner.models.affine import AffineModel
from blind_planner.models.ode import rk4
from blind_planner.models.true_dynamics import ControlAffineDynamics
from blind_planner.reach.facet import (
    ModelBatch,
    batched_lp_max,
    facet_reachability,
    input_cells,
    tile_facet_reachability,
    tile_remainder,
)
from blind_planner.tools.reachability_map import (
    case_study_models,
    grid_tiles,
    true_closed_loop_check,
    true_closed_loop_check_batch,
)
from blind_planner.tools.reachability_map import main as reachability_map_main

UNIT_INPUT = Box(np.array([-1.0, -1.0]), np.array([1.0, 1.0]))


def _single_integrator(c=(0.0, 0.0)) -> AffineModel:
    return AffineModel(np.zeros((2, 2)), np.eye(2), np.array(c, dtype=float), np.array([0.5, 0.5]))


# ------------------------------------------------------------------------------------------
# Hand-computed cases
# ------------------------------------------------------------------------------------------


def test_single_integrator_all_facets_max_exit():
    box = Box(np.zeros(2), np.ones(2))
    r = tile_facet_reachability(box, _single_integrator(), UNIT_INPUT, rule="max_exit")
    assert r.feasible.tolist() == [[True, True, True, True]]
    # Exit +x1 (facet 1): u1 = 1 at every vertex, exit speed 1, so c1 = 1.
    np.testing.assert_allclose(r.vertex_controls[0, 1, :, 0], 1.0)
    np.testing.assert_allclose(r.exit_speed_min[0], 1.0)
    # Sides of facet 1 are -x2 at vertices 0, 1 (u2 >= 0.05) and +x2 at vertices 2, 3 (u2 <= -0.05).
    assert np.all(r.vertex_controls[0, 1, [0, 1], 1] >= 0.05 - 1e-9)
    assert np.all(r.vertex_controls[0, 1, [2, 3], 1] <= -0.05 + 1e-9)
    np.testing.assert_allclose(r.side_slack_min[0], 0.05, atol=1e-9)


def test_single_integrator_balanced_keeps_side_robustness():
    box = Box(np.zeros(2), np.ones(2))
    r = tile_facet_reachability(box, _single_integrator(), UNIT_INPUT, rule="balanced", robust_fraction=0.5)
    # Stage 1: t* = min(1 - 0.05, 1 - 0.05) = 0.95 at every vertex, for every facet.
    np.testing.assert_allclose(r.vertex_robustness, 0.95, atol=1e-9)
    # Stage 2 keeps side slack >= 0.05 + 0.5 * 0.95 and still reaches the full exit speed 1.
    np.testing.assert_allclose(r.exit_speed_min[0], 1.0, atol=1e-9)
    assert np.all(r.side_slack_min[0] >= 0.05 + 0.475 - 1e-9)


def test_drift_makes_upstream_facet_unreachable():
    # xdot = u + (-3, 0) with |u| <= 1: +x1 needs xdot1 > 0, impossible; -x2/+x2 need xdot1 >= 0.05
    # on their -x1 side (vertices on x1 = 0), impossible too; only -x1 is reachable.
    box = Box(np.zeros(2), np.ones(2))
    r = tile_facet_reachability(box, _single_integrator((-3.0, 0.0)), UNIT_INPUT)
    assert r.feasible.tolist() == [[True, False, False, False]]
    assert np.all(np.isnan(r.vertex_controls[0, 1]))
    assert np.isnan(r.exit_speed_min[0, 1])
    # -x1 exit: xdot1 in [-4, -2], best 4 m/s; robustness t* = min(4 - 0.05, 1 - 0.05) (side-limited).
    np.testing.assert_allclose(r.exit_speed_min[0, 0], 4.0, atol=1e-9)
    np.testing.assert_allclose(r.vertex_robustness[0, 0], 0.95, atol=1e-9)
    # The threshold for -x2/+x2: max xdot1 = 1 + c1 must reach the side margin 0.05.
    r2 = tile_facet_reachability(box, _single_integrator((-0.98, 0.0)), UNIT_INPUT)
    assert not r2.feasible[0, 2] and not r2.feasible[0, 3]
    r3 = tile_facet_reachability(box, _single_integrator((-0.9, 0.0)), UNIT_INPUT)
    assert r3.feasible[0, 2] and r3.feasible[0, 3]


def test_remainder_shrinks_certified_set_and_formula():
    box = Box(np.zeros(2), np.ones(2))
    rem = tile_remainder(box.lo[None], box.hi[None], box.center[None], UNIT_INPUT, L_df=0.045, L_g=0.03)
    r_half = np.sqrt(0.5)
    np.testing.assert_allclose(rem, 0.5 * 0.045 * 0.5 + 0.03 * r_half * np.sqrt(2.0))
    model = _single_integrator((-0.92, 0.0))
    plain = tile_facet_reachability(box, model, UNIT_INPUT)
    robust = tile_facet_reachability(box, model, UNIT_INPUT, lipschitz=(0.045, 0.03))
    # Side slack available on the -x1 side is 1 - 0.92 = 0.08 < 0.05 + rem (0.041), so -x2/+x2 drop out.
    assert plain.feasible[0, 2] and not robust.feasible[0, 2]
    np.testing.assert_allclose(robust.remainder, rem)


def test_argument_validation():
    box = Box(np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match="exit_margin"):
        tile_facet_reachability(box, _single_integrator(), UNIT_INPUT, exit_margin=0.0)
    with pytest.raises(ValueError, match="rule"):
        tile_facet_reachability(box, _single_integrator(), UNIT_INPUT, rule="fastest")
    with pytest.raises(ShapeError, match="input_box"):
        tile_facet_reachability(box, _single_integrator(), Box(-np.ones(3), np.ones(3)))
    batch = ModelBatch.from_models([_single_integrator()])
    with pytest.raises(ShapeError, match="tiles_lo"):
        facet_reachability(np.zeros((2, 2)), np.ones((2, 2)), batch, UNIT_INPUT)


_GOOD = (np.eye(2), np.ones((2, 3)), np.zeros(2), np.zeros(2))   # A (n, n), B (n, m), c (n,), x_ref (n,)


@pytest.mark.parametrize("field, bad, single, batched", [
    ("A", np.eye(3), "A: expected (2, 2), got (3, 3)", "A: expected (4, 2, 2), got (4, 3, 3)"),
    ("B", np.ones(2), "B: expected (2, m), got (2,)", "B: expected (4, 2, m), got (4, 2)"),
    ("B", np.ones((3, 3)), "B: expected (2, m), got (3, 3)", "B: expected (4, 2, m), got (4, 3, 3)"),
    ("x_ref", np.zeros(3), "x_ref: expected (2,), got (3,)", "x_ref: expected (4, 2), got (4, 3)"),
])
def test_one_shape_rule_for_a_model_and_a_batch(field, bad, single, batched):
    """AffineModel and ModelBatch share one validator: the same bad array is rejected by both (the
    batch's message carries its leading axis T = 4)."""
    i = ("A", "B", "c", "x_ref").index(field)
    args = list(_GOOD)
    args[i] = bad
    with pytest.raises(ShapeError, match=re.escape(f"AffineModel.{single}")):
        AffineModel(*args)
    batch = [np.stack([a] * 4) for a in args]
    with pytest.raises(ShapeError, match=re.escape(f"ModelBatch.{batched}")):
        ModelBatch(*batch)
    model = AffineModel(*_GOOD)   # the good shapes pass both
    assert ModelBatch.from_models([model] * 4).model(3).to_dict() == model.to_dict()


def test_model_batch_needs_a_batch_axis():
    with pytest.raises(ShapeError, match=re.escape("ModelBatch.c: expected (T, n), got (2,)")):
        ModelBatch(*_GOOD)
    with pytest.raises(ShapeError, match="ModelBatch.x_ref"):
        ModelBatch(np.zeros((3, 2, 2)), np.zeros((3, 2, 1)), np.zeros((3, 2)), np.zeros((2, 2)))


def test_batched_lp_against_highs_small():
    rng = np.random.default_rng(3)
    P, M, k = 300, 7, 3
    G = rng.normal(size=(P, M, k))
    G[:, :2 * k] = np.concatenate([np.eye(k), -np.eye(k)])[None]  # bounded box rows
    h = rng.normal(size=(P, M)) + 1.0
    obj = rng.normal(size=k)
    val, z = batched_lp_max(obj, G, h)
    for p in range(P):
        res = linprog(-obj, A_ub=G[p], b_ub=h[p], bounds=[(None, None)] * k, method="highs")
        if res.status == 2:
            assert val[p] == -np.inf
        else:
            assert res.status == 0
            assert val[p] == pytest.approx(-res.fun, abs=1e-7)
            assert np.all(G[p] @ z[p] <= h[p] + 1e-7)


def test_input_cells_are_sound_covers():
    rng = np.random.default_rng(0)
    for m in (1, 2, 3):
        box = Box(-rng.uniform(0.5, 3, m), rng.uniform(0.5, 3, m))
        u = box.lo + rng.uniform(size=(4000, m)) * box.size
        for bound, norm_ord in (("l2", 2), ("paper", 1)):
            cells = input_cells(box, bound, cells_per_axis=2)
            inside = np.all(np.einsum("sqm,pm->psq", cells.H, u) <= cells.g[None] + 1e-9, axis=-1)  # (P, S)
            assert np.all(inside.any(axis=1)), "cells must cover the input box"
            ell = cells.a[None] + u @ cells.w.T  # (P, S)
            norm = np.linalg.norm(u, ord=norm_ord, axis=1)
            assert np.all(ell[inside] >= np.broadcast_to(norm[:, None], ell.shape)[inside] - 1e-9)
            if bound == "l2":  # the piecewise-affine bound is tight at least 1 % of the box diagonal
                gap = np.min(np.where(inside, ell, np.inf), axis=1) - np.linalg.norm(u, axis=1)
                assert np.max(gap) < 0.25 * np.linalg.norm(box.size)


def test_unit_barycentric_weights_match_geometry():
    rng = np.random.default_rng(1)
    for n in (1, 2, 3, 4):
        box = Box(-rng.uniform(0.5, 2, n), rng.uniform(0.5, 2, n))
        x = box.lo - 0.1 + rng.uniform(size=(200, n)) * (box.size + 0.2)  # some points outside: clamped
        x[:5] = box.vertices[: min(5, 2**n)][np.arange(5) % 2**n]
        ref = np.array([barycentric_weights(box, xi) for xi in x])
        np.testing.assert_allclose(unit_barycentric_weights(box.normalized(x)), ref, atol=1e-12)


# ------------------------------------------------------------------------------------------
# Agreement with scipy HiGHS on >= 10,000 random facet problems, n = 2 and n = 3
# ------------------------------------------------------------------------------------------


def _random_problems(rng, n: int, m: int, T: int, c_scale: float = 2.0):
    """Random tiles, centred models and a shared input box, scaled so ~half the facets are feasible."""
    lo = rng.uniform(-5, 5, size=(T, n))
    hi = lo + rng.uniform(0.3, 2.0, size=(T, n))
    x_ref = 0.5 * (lo + hi) + rng.uniform(-0.2, 0.2, size=(T, n))
    A = rng.normal(scale=0.6, size=(T, n, n))
    B = rng.normal(scale=1.0, size=(T, n, m))
    c = rng.normal(scale=c_scale, size=(T, n))
    ubox = Box(-rng.uniform(0.5, 2.0, m), rng.uniform(0.5, 3.0, m))
    return lo, hi, ModelBatch(A, B, c, x_ref), ubox


def _vertex_rows(lo, hi, models: ModelBatch, em: float, sm: float):
    """Independent construction of every vertex problem's rows ``a u + coef_t t <= b``.

    Returns per problem (T, 2n, 2^n): exit row (a_e, b_e) and side rows (a_s, b_s) (n-1 each),
    with normals from geometry.unit_normals and W_j from geometry.incidence.
    """
    T, n = lo.shape
    normals = unit_normals(n)
    inc = incidence(n)
    V = 2**n
    verts = np.stack([Box(lo[t], hi[t]).vertices for t in range(T)])  # (T, V, n)
    d = np.einsum("tab,tvb->tva", models.A, verts - models.x_ref[:, None]) + models.c[:, None]  # (T, V, n)
    nB = np.einsum("kn,tnm->tkm", normals, models.B)  # (T, 2n, m)
    nd = np.einsum("kn,tvn->tvk", normals, d)  # (T, V, 2n)
    a_e = np.broadcast_to(nB[:, :, None, :], (T, 2 * n, V, models.m))
    b_e = nd.transpose(0, 2, 1) - em  # exit slack = b_e + a_e u  (>= t)
    side_idx = np.zeros((2 * n, V, n - 1), dtype=int)
    for e in range(2 * n):
        for j in range(V):
            side_idx[e, j] = [i for i in np.flatnonzero(inc[j]) if i != e and i // 2 != e // 2]
    a_s = -nB[:, side_idx]  # (T, 2n, V, n-1, m): side slack = b_s + a_s u (>= gamma t)
    b_s = -np.take_along_axis(nd[:, None, :, :], side_idx[None], axis=3) - sm
    return a_e, b_e, a_s, b_s


def _block_linprog(obj, A, b, lb, ub, chunk=4000):
    """Many independent LPs ``max obj.z s.t. A z <= b, lb <= z <= ub`` as block-diagonal HiGHS LPs."""
    P, R, k = A.shape
    z = np.full((P, k), np.nan)
    for s in range(0, P, chunk):
        p = min(chunk, P - s)
        rows = (np.arange(p)[:, None, None] * R + np.arange(R)[None, :, None]) * np.ones((1, 1, k))
        cols = (np.arange(p)[:, None, None] * k + np.arange(k)[None, None, :]) * np.ones((1, R, 1))
        Asp = sp.csr_matrix((A[s:s + p].ravel(), (rows.ravel(), cols.ravel())), shape=(p * R, p * k))
        bounds = np.stack([lb[s:s + p].ravel(), ub[s:s + p].ravel()], axis=1)
        bounds = [(None if not np.isfinite(a) else a, None if not np.isfinite(c) else c) for a, c in bounds]
        res = linprog(-obj[s:s + p].ravel(), A_ub=Asp, b_ub=b[s:s + p].ravel(), bounds=bounds, method="highs")
        assert res.status == 0, res.message
        z[s:s + p] = res.x.reshape(p, k)
    return z


@pytest.mark.parametrize("n,m,T,c_scale,seed", [(2, 2, 2500, 2.0, 11), (3, 3, 1667, 1.0, 12), (3, 2, 300, 0.4, 13)])
def test_agreement_with_highs(n, m, T, c_scale, seed):
    """10,000 facet problems (2^n vertex LPs each) for n = 2 and n = 3; HiGHS in block-diagonal batches."""
    rng = np.random.default_rng(seed)
    lo, hi, models, ubox = _random_problems(rng, n, m, T, c_scale)
    em, sm, gamma, phi = 0.05, 0.03, 1.0, 0.5
    r = facet_reachability(lo, hi, models, ubox, exit_margin=em, side_margin=sm, gamma=gamma, robust_fraction=phi)
    a_e, b_e, a_s, b_s = _vertex_rows(lo, hi, models, em, sm)
    E, V = 2 * n, 2**n
    P = T * E * V
    # Stage 1: max t  s.t.  -(a_e u) + t <= b_e,  -(a_s u) + gamma t <= b_s,  u in box.
    A1 = np.zeros((T, E, V, n, m + 1))
    b1 = np.zeros((T, E, V, n))
    A1[..., 0, :m], A1[..., 0, m], b1[..., 0] = -a_e, 1.0, b_e
    A1[..., 1:, :m], A1[..., 1:, m], b1[..., 1:] = -a_s, gamma, b_s
    lb = np.concatenate([np.broadcast_to(ubox.lo, (P, m)), np.full((P, 1), -np.inf)], axis=1)
    ub = np.concatenate([np.broadcast_to(ubox.hi, (P, m)), np.full((P, 1), np.inf)], axis=1)
    obj1 = np.zeros((P, m + 1))
    obj1[:, m] = 1.0
    z1 = _block_linprog(obj1, A1.reshape(P, n, m + 1), b1.reshape(P, n), lb, ub)
    t_lp = z1[:, m].reshape(T, E, V)
    np.testing.assert_allclose(r.vertex_robustness, t_lp, atol=1e-6, rtol=1e-6)
    feas_lp = np.all(t_lp >= 0, axis=-1)
    borderline = np.min(np.abs(t_lp), axis=-1) < 1e-6
    assert np.array_equal(r.feasible[~borderline], feas_lp[~borderline])
    assert 0.05 < feas_lp.mean() < 0.95, "random problems should mix feasible and infeasible facets"
    # Stage 2 on feasible facets: max exit slack s.t. exit slack >= phi t*, side slack >= phi gamma t*.
    tf, ef = np.nonzero(feas_lp & r.feasible)
    # The rule's requirement phi * t* (t* just agreed with HiGHS above; 1e-9 relative back-off as documented).
    t_star = r.vertex_robustness[tf, ef]
    treq = phi * np.maximum(t_star - 1e-9 * (1 + np.abs(t_star)), 0.0)  # (F, V)
    F = tf.size
    A2 = np.concatenate([-a_e[tf, ef][:, :, None, :], -a_s[tf, ef]], axis=2)  # (F, V, n, m)
    b2 = np.concatenate([(b_e[tf, ef] - treq)[..., None], b_s[tf, ef] - gamma * treq[..., None]], axis=2)
    z2 = _block_linprog(a_e[tf, ef].reshape(F * V, m), A2.reshape(F * V, n, m), b2.reshape(F * V, n),
                        np.broadcast_to(ubox.lo, (F * V, m)), np.broadcast_to(ubox.hi, (F * V, m)))
    best_exit_lp = (b_e[tf, ef] + em) + np.einsum("fvm,fvm->fv", a_e[tf, ef], z2.reshape(F, V, m))
    u = r.vertex_controls[tf, ef]  # (F, V, m)
    exit_mine = (b_e[tf, ef] + em) + np.einsum("fvm,fvm->fv", a_e[tf, ef], u)
    np.testing.assert_allclose(exit_mine, best_exit_lp, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(r.exit_speed_min[tf, ef], best_exit_lp.min(axis=1), atol=1e-6, rtol=1e-6)
    # The returned controls satisfy the vertex conditions with the margins, inside the input box.
    assert np.all(exit_mine >= em - 1e-7)
    side_mine = b_s[tf, ef] + np.einsum("fvim,fvm->fvi", a_s[tf, ef], u)
    assert np.all(side_mine >= -1e-7)
    assert np.all((u >= ubox.lo - 1e-9) & (u <= ubox.hi + 1e-9))


# ------------------------------------------------------------------------------------------
# Property: the certified affine closed loop leaves through the target facet within the bound
# ------------------------------------------------------------------------------------------


def _simulate_exit(box: Box, model: AffineModel, U: np.ndarray, x0: np.ndarray, dt: float, steps: int):
    """RK4 of ``xdot = A (x - x_ref) + B u(x) + c`` with the piecewise-affine ``u``; per start point the
    exit time and the facet violated most when it first leaves the box (-1 if it never leaves)."""
    def rhs(x):
        u = unit_barycentric_weights(box.normalized(x)) @ U
        return model.velocity(x, u)

    x = x0.copy()
    alive = np.ones(len(x), dtype=bool)
    t_exit = np.full(len(x), np.inf)
    facet = np.full(len(x), -1)
    other_violation = np.zeros(len(x))
    for s in range(steps):
        xa = rk4(rhs, x[alive], dt)
        x[alive] = xa
        viol = np.stack([box.lo - xa, xa - box.hi], axis=-1).reshape(len(xa), -1)  # facet order 2d+side
        out = np.any(viol > 0, axis=1)
        idx = np.flatnonzero(alive)[out]
        facet[idx] = np.argmax(viol[out], axis=1)
        srt = np.sort(viol[out], axis=1)
        other_violation[idx] = srt[:, -2] if viol.shape[1] > 1 else 0.0
        t_exit[idx] = (s + 1) * dt
        alive[idx] = False
        if not alive.any():
            break
    return t_exit, facet, other_violation


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n=st.sampled_from([2, 3]), m_extra=st.sampled_from([0, 1]))
def test_certified_closed_loop_exits_through_target(seed, n, m_extra):
    rng = np.random.default_rng(seed)
    m = n + m_extra - (1 if (n == 3 and m_extra == 0 and seed % 2) else 0)
    for _ in range(30):
        box = Box(rng.uniform(-2, 0, n), rng.uniform(0.5, 2.5, n))
        model = AffineModel(rng.normal(scale=0.5, size=(n, n)), rng.normal(size=(n, m)) + 1.5 * np.eye(n, m),
                            rng.normal(scale=1.0, size=n), box.center + rng.uniform(-0.3, 0.3, n))
        ubox = Box(-rng.uniform(1, 3, m), rng.uniform(1, 3, m))
        r = tile_facet_reachability(box, model, ubox, exit_margin=0.05, side_margin=0.05)
        if r.feasible.any():
            break
    certified = np.flatnonzero(r.feasible[0])
    assert certified.size > 0
    e = int(rng.choice(certified))
    U = r.vertex_controls[0, e]
    alpha_beta = box.size[e // 2]  # beta - alpha for the exit normal of a box
    t_bound = alpha_beta / r.exit_speed_min[0, e]
    vmax = np.max(np.abs(model.velocity(box.vertices, U)))
    dt = min(t_bound / 400, 0.01 * np.min(box.size) / vmax)
    steps = int(np.ceil(1.02 * t_bound / dt)) + 2
    x0 = box.lo + rng.uniform(size=(40, n)) * box.size
    x0[:2**n] = box.vertices  # the corners too
    t_exit, facet, other = _simulate_exit(box, model, U, x0, dt, steps)
    assert np.all(np.isfinite(t_exit)), "every trajectory must leave the tile"
    assert np.all(facet == e), f"left through facets {set(facet.tolist())}, expected {e}"
    assert np.all(other <= 1e-9), "no other facet may be crossed"
    assert np.all(t_exit <= t_bound + 2 * dt), "exit time must respect T <= (beta - alpha) / c1"


def test_true_closed_loop_check_flags_leaks():
    """The truth check passes a controller with a clear margin and flags one riding a side facet."""
    dyn = ControlAffineDynamics.from_spec({"f": ["0.2*x2", "0"], "g": [["1", "0"], ["0", "1"]]}, 2)
    box = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    good = np.array([[1.0, 0.5], [1.0, 0.5], [1.0, -0.5], [1.0, -0.5]])  # exit +x1, sides clearly inward
    assert true_closed_loop_check(box, good, 1, dyn).ok[0]
    # Exit -x2 with xdot1 = 0.2 x2 + u1 and u1 = 0 at the vertices: leaks through +x1 at the top.
    leak = np.array([[0.0, -1.0], [0.0, -1.0], [0.0, -1.0], [0.0, -1.0]])
    chk = true_closed_loop_check(box, leak, 2, dyn)
    assert not chk.ok[0]
    assert chk.max_side_velocity[0] == pytest.approx(0.2)
    assert chk.min_exit_velocity[0] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------
# Case study (true dynamics): the certificate vs the true nonlinear closed loop, and the tool
# ------------------------------------------------------------------------------------------


def test_case_study_true_closed_loop_agreement():
    dyn = ControlAffineDynamics.case_study()
    lo, hi, _ = grid_tiles([[-8, 8], [-8, 8]], 1.0)
    models = case_study_models(lo, hi, dyn)
    ubox = Box(np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
    rem = tile_remainder(lo, hi, models.x_ref, ubox, 0.045, 0.03)
    fractions = {}
    for name, kw in {"balanced": {}, "remainder": {"remainder": rem}, "max_exit": {"rule": "max_exit"}}.items():
        r = facet_reachability(lo, hi, models, ubox, **kw)
        t, e = np.nonzero(r.feasible)
        chk = true_closed_loop_check_batch(lo[t], hi[t], r.vertex_controls[t, e], e, dyn, grid=11, facet_grid=41)
        fractions[name] = chk.ok.mean()
    assert fractions["balanced"] >= 0.95
    assert fractions["remainder"] == 1.0  # the remainder margin makes the certificate a proof for the truth
    assert fractions["max_exit"] < 0.8  # riding the side constraints leaks (docs/ARCHITECTURE.md §4.4, §7.1)


def test_reachability_map_tool_runs(tmp_path, capsys):
    assert reachability_map_main(["--h", "2", "--identified", "4", "--out", str(tmp_path), "--figure"]) == 0
    text = capsys.readouterr().out
    assert "Certified facets" in text and "fraction" in text
    assert (tmp_path / "reachability_map.png").stat().st_size > 0
    import json

    summary = json.loads((tmp_path / "reachability_map.json").read_text())
    assert summary["tiles"] == 64
    assert summary["settings"]["balanced+remainder"]["fraction"] == 1.0
    assert summary["predicted"]["intersection"]["definite"] >= summary["predicted"]["nearest"]["definite"]
