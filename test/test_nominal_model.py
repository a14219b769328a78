"""Blind-tile nominal model selection (paper eq. bigOptimization; docs/ARCHITECTURE.md §9.1, §9.5, §9.8)."""

import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from blind_planner.blind.exit_probability import reach_membership, sample_model_set
from blind_planner.blind.nominal_model import (
    NominalSolution,
    certified_slack,
    exit_time_bound,
    phase_one,
    reach_rows,
    select_nominal_model,
    worst_case_exit_time,
)
from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box, interpolate_vertex_values
from blind_planner.models.affine import AffineModel, ModelSet, predicted_model_set
from blind_planner.models.true_dynamics import ControlAffineDynamics, true_affine_linearisation

U2 = Box([-5.0, -5.0], [5.0, 5.0])
METHODS = ("alternating", "slsqp")


@pytest.fixture(scope="module")
def case_tile():
    """Blind tile [-2,-1]x[2,3] with Theta predicted from the true model at the observed (-2.5, 2.5)."""
    dyn = ControlAffineDynamics.case_study()
    box = Box([-2.0, 2.0], [-1.0, 3.0])
    theta = predicted_model_set(true_affine_linearisation(dyn, [-2.5, 2.5]), box.center, 0.045, 0.03)
    return box, theta


@pytest.fixture(scope="module")
def solved(case_tile):
    """Cached ``(facet, method) -> NominalSolution`` on the case tile with margins 0.05 / 0.1."""
    box, theta = case_tile
    cache = {}

    def get(k, method="alternating"):
        if (k, method) not in cache:
            cache[k, method] = select_nominal_model(box, k, theta, U2, method=method, side_margin=0.05,
                                                    exit_margin=0.1)
        return cache[k, method]

    return get


def _single_integrator(n, m=None, c=None, x_ref=None):
    m = n if m is None else m
    return AffineModel(np.zeros((n, n)), np.eye(n, m), np.zeros(n) if c is None else c,
                       np.zeros(n) if x_ref is None else x_ref)


def test_reach_rows_match_paper_vertex_conditions():
    """Rows per vertex: W_j \\ {e} side rows plus one exit row (paper eqs. reachOriginal1-4)."""
    box = Box([0, 0], [1, 1])
    rows = reach_rows(box, 1, side_margin=0.2, exit_margin=0.3)  # exit +x1
    # vertices 1, 3 are on the exit facet: 1 side row (x2) + exit; vertices 0, 2: 2 side rows + exit
    counts = np.bincount(rows.vertex, minlength=4)
    assert counts.tolist() == [3, 2, 3, 2]
    ex = rows.is_exit
    assert np.allclose(rows.h[ex], [[-1, 0]] * 4) and np.allclose(rows.margin[ex], 0.3)
    assert np.allclose(rows.margin[~ex], 0.2)


def test_phase_one_matches_brute_force_grid(case_tile):
    """Per-vertex max slack from the LP >= the best of a 0.05 m/s input grid, and within its resolution."""
    box, theta = case_tile
    c = theta.center
    g = np.linspace(-5, 5, 201)
    UU = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    for k in range(4):
        U, s = phase_one(box, k, c, U2, 0.05, 0.1)
        rows = reach_rows(box, k, 0.05, 0.1)
        for j in range(4):
            sel = rows.vertex == j
            vel = c.velocity(box.vertices[j], UU)  # (G, 2)
            slack = np.min(-rows.margin[sel][None] - vel @ rows.h[sel].T, axis=1)
            grid_best = float(slack.max())
            assert s[j] >= grid_best - 1e-9
            assert s[j] - grid_best <= 0.05 * np.sqrt(2) * np.linalg.norm(c.B, 2) + 1e-9
            # the LP's input reaches its own slack
            own = np.min(-rows.margin[sel] - rows.h[sel] @ c.velocity(box.vertices[j], U[j]))
            assert own == pytest.approx(min(s[j], 1e3), abs=1e-7)


@pytest.mark.parametrize("method", METHODS)
def test_infeasible_action_is_inadmissible_not_an_exception(method):
    """Drift -6 m/s on x1 with |u| <= 5: the +x1 facet cannot be reached (docs/ARCHITECTURE.md §9.5)."""
    box = Box([0, 0], [1, 1])
    theta = ModelSet(_single_integrator(2, c=np.array([-6.0, 0.0]), x_ref=box.center), 0.01, 0.01, 0.01)
    sol = select_nominal_model(box, 1, theta, U2, method=method)
    assert not sol.admissible
    assert sol.model is None and sol.vertex_inputs is None
    assert sol.log_volume_ratio == float("-inf")
    assert "phase one infeasible" in sol.message and sol.phase_one_slack < 0
    assert worst_case_exit_time(box, 1, sol) == float("inf")
    # the opposite facet is easy
    assert select_nominal_model(box, 0, theta, U2, method=method).admissible


@pytest.mark.parametrize("method", METHODS)
def test_hand_computed_optimum_with_only_c_uncertain(method):
    """Single integrator, eps_A = eps_B = 0, eps_c = 10, |u_i| <= 5, exit +x1, margins 0.05 / 0.1.

    The x2 side rows force rho_c eps_c <= 5 - 0.05 whatever C_c does; the exit rows can be helped
    by shifting C_c toward +x1 (5 + a - 0.1 >= r, r <= 10 - a), so the optimum is rho_c = 0.495.
    Zero-radius components report rho = 1 and stay out of the objective.
    """
    box = Box([-0.5, -0.5], [0.5, 0.5])
    theta = ModelSet(_single_integrator(2), 0.0, 0.0, 10.0)
    sol = select_nominal_model(box, 1, theta, U2, method=method, side_margin=0.05, exit_margin=0.1)
    assert sol.admissible
    assert sol.rho[2] == pytest.approx(0.495, abs=2e-4)
    assert sol.rho[0] == 1.0 and sol.rho[1] == 1.0
    assert sol.log_volume_ratio == pytest.approx(2 * np.log(0.495), abs=1e-3)
    assert np.allclose(sol.model.A, 0) and np.allclose(sol.model.B, np.eye(2))


@pytest.mark.parametrize("method", METHODS)
def test_hand_computed_optimum_1d_with_bilinear_B_terms(method):
    """n = m = 1, tile [-0.5, 0.5], B* = 1, eps_B = 2, exit upper, u in [-5, 5].

    Worst case of the exit rows: 5 (1 + C_B) - 5 rho eps_B >= 0.1 and |C_B| + rho eps_B <= 2, so
    the optimum is C_B = 0.51, rho_B eps_B = 1.49, rho_B = 0.745 (u = 5 at both vertices).
    """
    box = Box([-0.5], [0.5])
    theta = ModelSet(AffineModel([[0.0]], [[1.0]], [0.0], [0.0]), 0.0, 2.0, 0.0)
    sol = select_nominal_model(box, 1, theta, Box([-5.0], [5.0]), method=method, side_margin=0.05, exit_margin=0.1)
    assert sol.admissible
    assert sol.rho[1] == pytest.approx(0.745, abs=5e-4)
    assert sol.model.B[0, 0] == pytest.approx(1.51, abs=2e-3)
    assert np.allclose(sol.vertex_inputs, 5.0, atol=1e-3)


@pytest.mark.parametrize("method", METHODS)
def test_certified_set_is_sound_by_monte_carlo(case_tile, solved, method):
    """Every model sampled in Theta_reach meets the vertex conditions with the margins and lies in Theta."""
    box, theta = case_tile
    side, ex = 0.05, 0.1
    for k in (1, 3):  # the two slow (+x) facets, where rho < 1
        sol = solved(k, method)
        assert sol.admissible and sol.log_volume_ratio < 0
        cs = sol.certified
        A, B, c = sample_model_set(cs, 4000, seed=3)
        # inside Theta
        c0 = theta.center
        assert np.all(np.linalg.norm(A - c0.A, axis=(1, 2)) <= theta.eps_A + 1e-12)
        assert np.all(np.linalg.norm(B - c0.B, axis=(1, 2)) <= theta.eps_B + 1e-12)
        assert np.all(np.linalg.norm(c - c0.c, axis=1) <= theta.eps_c + 1e-12)
        # vertex conditions with margins, evaluated directly per sample
        rows = reach_rows(box, k, side, ex)
        W = box.vertices - c0.x_ref
        vel = np.einsum("sij,vj->svi", A, W) + np.einsum("sij,vj->svi", B, sol.vertex_inputs) + c[:, None]
        lhs = np.einsum("ri,sri->sr", rows.h, vel[:, rows.vertex])
        assert np.all(lhs <= -rows.margin[None] + 1e-9)
        assert np.all(reach_membership(box, sol.vertex_inputs, A, B, c, c0.x_ref)[:, k])
        # and the analytic worst case is attained up to sampling: the binding rows are tight
        slack = certified_slack(box, k, cs.center, sol.vertex_inputs, (cs.eps_A, cs.eps_B, cs.eps_c), side, ex)
        assert slack.min() >= -1e-9 and slack.min() <= 1e-5


def test_methods_agree_on_the_case_tile_and_beat_the_start(solved):
    """Both methods find the same certified volume (within 0.05 in log) on the hard +x facets, and
    the alternating ascent never decreases its objective."""
    for k in (1, 3):
        a, s = solved(k, "alternating"), solved(k, "slsqp")
        assert abs(a.log_volume_ratio - s.log_volume_ratio) < 0.05
        hist = np.array(a.details["objective_history"])
        assert np.all(np.diff(hist) >= -1e-12)
        assert a.log_volume_ratio >= hist[0] - 1e-12
        assert not a.details.get("solver_failed") and not s.details.get("solver_failed")


def test_whole_theta_certified_when_easy():
    """Small radii and a fast facet: rho = 1 on every component (log volume 0)."""
    box = Box([0, 0], [1, 1])
    theta = ModelSet(_single_integrator(2, c=np.array([-1.0, 0.0]), x_ref=box.center), 0.01, 0.01, 0.01)
    for method in METHODS:
        sol = select_nominal_model(box, 0, theta, U2, method=method)
        assert sol.admissible and np.allclose(sol.rho, 1.0, atol=1e-6)
        assert sol.log_volume_ratio == pytest.approx(0.0, abs=1e-5)


def test_three_dimensional_tile_is_sound():
    box = Box([0, 0, 0], [1, 1, 1])
    model = AffineModel(0.05 * np.eye(3), np.eye(3), np.array([-0.5, 0.2, 0.0]), box.center)
    theta = ModelSet(model, 0.1, 0.1, 0.3)
    U3 = Box([-1.0] * 3, [1.0] * 3)
    sol = select_nominal_model(box, 5, theta, U3, method="alternating", side_margin=0.05, exit_margin=0.05)
    assert sol.admissible and sol.vertex_inputs.shape == (8, 3)
    assert np.all(sol.vertex_inputs >= -1 - 1e-9) and np.all(sol.vertex_inputs <= 1 + 1e-9)
    A, B, c = sample_model_set(sol.certified, 2000, seed=5)
    assert np.all(reach_membership(box, sol.vertex_inputs, A, B, c, box.center)[:, 5])


def test_worst_case_exit_time_bounds_sampled_closed_loops(case_tile, solved):
    """T = width / c1 over Theta_reach (docs/ARCHITECTURE.md §9.8) bounds the true exit time of the continuous
    piecewise-affine closed loop for models sampled in Theta_reach; the nominal bound is shorter."""
    box, theta = case_tile
    k = 1
    sol = solved(k)
    T = worst_case_exit_time(box, k, sol)
    T_nom = exit_time_bound(box, k, sol.model, sol.vertex_inputs)
    assert np.isfinite(T) and T_nom <= T
    # worst-case exit speed equals the exit margin at the binding vertex => T = 1 m / 0.1 m/s
    assert T == pytest.approx(10.0, rel=1e-3)
    A, B, c = sample_model_set(sol.certified, 6, seed=11)
    start = box.facet_center(0) + np.array([1e-6, 0.0])

    def exit_event(t, x):
        return x[0] - box.hi[0]

    exit_event.terminal = True
    for s in range(len(c)):
        model = AffineModel(A[s], B[s], c[s], box.center)

        def rhs(t, x, model=model):
            return model.velocity(x, interpolate_vertex_values(box, sol.vertex_inputs, x))

        res = solve_ivp(rhs, (0, 2 * T), start, events=exit_event, rtol=1e-8, atol=1e-10, max_step=0.05)
        assert res.status == 1  # exited
        t_exit = float(res.t_events[0][0])
        assert t_exit <= T
        assert np.all(res.y[1] >= box.lo[1] - 1e-9) and np.all(res.y[1] <= box.hi[1] + 1e-9)


def test_solution_json_roundtrip(case_tile, solved):
    box, theta = case_tile
    sol = solved(3)
    back = NominalSolution.from_dict(json.loads(json.dumps(sol.to_dict())))
    assert back.admissible and back.exit_facet == 3
    assert np.allclose(back.vertex_inputs, sol.vertex_inputs) and np.allclose(back.rho, sol.rho)
    assert np.allclose(back.model.B, sol.model.B) and back.certified.eps_B == pytest.approx(sol.certified.eps_B)
    bad = NominalSolution.from_dict(json.loads(json.dumps(
        select_nominal_model(box, 1, ModelSet(_single_integrator(2, c=np.array([-9.0, 0]), x_ref=box.center),
                                              0.01, 0.01, 0.01), U2).to_dict())))
    assert not bad.admissible and bad.log_volume_ratio == float("-inf")


def test_argument_errors_name_the_argument(case_tile):
    box, theta = case_tile
    with pytest.raises(ValueError, match="method"):
        select_nominal_model(box, 0, theta, U2, method="newton")
    with pytest.raises(ValueError, match="exit_facet"):
        select_nominal_model(box, 4, theta, U2)
    with pytest.raises(ShapeError, match="input_box"):
        select_nominal_model(box, 0, theta, Box([-1.0], [1.0]))
    with pytest.raises(ShapeError, match="vertex_inputs"):
        exit_time_bound(box, 0, theta.center, np.zeros((3, 2)))


def test_report_setup_is_the_representative_case():
    """The report's blind tiles: [-2,1]x[-1,3] in 1 m tiles, Theta from the nearest observed centre."""
    from blind_planner.tools.blind_risk_report import case_study_blind_tiles

    tiles = case_study_blind_tiles()
    assert len(tiles) == 12
    for box, theta, src in tiles:
        assert np.allclose(box.size, 1.0) and np.allclose(theta.center.x_ref, box.center)
        assert not (-2 < src[0] < 1 and -1 < src[1] < 3)  # source outside the blind region
        d = np.linalg.norm(src - box.center)
        assert d in (1.0, 2.0) and theta.eps_A == pytest.approx(0.045 * d)
