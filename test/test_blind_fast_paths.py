"""The fast blind-tile paths against the implementations they replace (docs/ARCHITECTURE.md §4.7).

* nominal model: ``method="alternating"`` (sub-problems compiled once per shape, Clarabel called
  directly) against ``"alternating_reference"`` (a cvxpy Problem per facet, as before) on the
  case-study blind actions;
* the compiled problem against cvxpy's own solve of the same problem;
* centring LPs by enumeration of basic solutions against one HiGHS LP per vertex;
* rollouts of all entries in one time loop against one rollout per entry (bit for bit);
* the process-wide blind-facet cache of the builder.
"""

import numpy as np
import pytest

from blind_planner.abstraction import builder as builder_module
from blind_planner.abstraction.builder import AbstractionBuilder, clear_blind_facet_cache
from blind_planner.blind import exit_probability, schedule
from blind_planner.blind.compiled_conic import ClarabelSession, CompiledConic
from blind_planner.blind.nominal_model import _ALTERNATING_MAX_ROUNDS, _Problem, select_nominal_model
from blind_planner.geometry.boxes import Box
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.scenario.config import Scenario
from blind_planner.tools.blind_risk_report import INPUT_BOX, case_study_blind_tiles

MARGINS = {"side_margin": 0.05, "exit_margin": 0.1}


@pytest.fixture(scope="module")
def actions():
    """The 48 case-study blind actions of tools/blind_risk_report.py (Theta from the true
    linearisation at the nearest observed tile)."""
    return [(box, k, theta) for box, theta, _ in case_study_blind_tiles() for k in range(2 * box.n)]


@pytest.fixture(scope="module")
def solved(actions):
    """``[(new, reference)]`` solutions of every action, solved in this process."""
    return [(select_nominal_model(box, k, theta, INPUT_BOX, method="alternating", **MARGINS),
             select_nominal_model(box, k, theta, INPUT_BOX, method="alternating_reference", **MARGINS))
            for box, k, theta in actions]


def _feasible(box, k, theta, sol) -> bool:
    """The returned point satisfies the caller's constraints exactly (rows with margins, balls, bounds)."""
    p = _Problem(box, k, theta, INPUT_BOX, MARGINS["side_margin"], MARGINS["exit_margin"])
    c = theta.center
    CA, CB, Cc = sol.model.A - c.A, sol.model.B - c.B, sol.model.c - c.c
    # _Problem.violation checks the solver-tightened margins' base rows plus balls, rho and bounds
    return p.violation(CA, CB, Cc, sol.rho, sol.vertex_inputs) <= 1e-9


def test_alternating_matches_the_reference_on_the_case_study_actions(actions, solved):
    """Same admissibility; both solutions feasible; log-volume to 1e-6 wherever the reference converged.

    The optimum is not unique in the inputs: the volume fixes the model and the radii, and the exit-speed
    polish only the inputs of the binding vertex, so the others (and, to ~1e-6, the model) depend on the
    last bits of the solver's data: the reference itself moves its inputs by up to 1.9 m/s under a 1e-15
    relative change of Theta. Where the reference stops at its round cap (not converged), its own
    log-volume moves by up to 5e-5 under such a change; there the two must agree to the method's
    stopping tolerance (1e-4).
    """
    n_exact = n_objective = 0
    for (box, k, theta), (new, ref) in zip(actions, solved):
        assert new.admissible == ref.admissible
        if not ref.admissible:
            continue
        assert _feasible(box, k, theta, new) and _feasible(box, k, theta, ref)
        converged = len(ref.details["objective_history"]) < _ALTERNATING_MAX_ROUNDS
        assert abs(new.log_volume_ratio - ref.log_volume_ratio) <= (1e-6 if converged else 1e-4)
        same_model = max(np.max(np.abs(new.model.A - ref.model.A)), np.max(np.abs(new.model.B - ref.model.B)),
                         np.max(np.abs(new.model.c - ref.model.c)))
        assert same_model <= 1e-4
        if same_model <= 1e-6 and np.max(np.abs(new.vertex_inputs - ref.vertex_inputs)) <= 1e-6:
            n_exact += 1
        else:
            n_objective += 1
    assert n_exact + n_objective == sum(ref.admissible for _, ref in solved)


def test_alternating_is_deterministic(actions):
    box, k, theta = actions[27]   # one that runs all 20 rounds
    a = select_nominal_model(box, k, theta, INPUT_BOX, **MARGINS)
    b = select_nominal_model(box, k, theta, INPUT_BOX, **MARGINS)
    assert a.log_volume_ratio == b.log_volume_ratio
    assert np.array_equal(a.vertex_inputs, b.vertex_inputs) and np.array_equal(a.model.B, b.model.B)


def test_compiled_conic_solves_what_cvxpy_solves():
    """Same data as cvxpy's CLARABEL interface, so the same solution as ``Problem.solve`` (first solve:
    a fresh solver on both sides)."""
    import cvxpy as cp

    rng = np.random.default_rng(3)
    G = cp.Parameter((6, 3))
    h = cp.Parameter(6)
    w = cp.Parameter(3, nonneg=True)
    x = cp.Variable(3)
    r = cp.Variable(nonneg=True)
    prob = cp.Problem(cp.Maximize(cp.log(r) - w @ cp.abs(x)),
                      [G @ x + r <= h, cp.norm(x, 2) + r <= 2.0, r <= 1])
    cc = CompiledConic(prob, [x, r])
    for _ in range(3):
        Gv, hv, wv = rng.normal(size=(6, 3)), rng.uniform(0.5, 2.0, 6), rng.uniform(0.1, 1.0, 3)
        for par, val in ((G, Gv), (h, hv), (w, wv)):
            par.value = val
            cc.set(par, val)
        fresh = cp.Problem(prob.objective, prob.constraints)
        fresh.solve(solver=cp.CLARABEL)
        assert cc.solve(ClarabelSession())
        assert np.allclose(cc.value(x), x.value, atol=1e-12) and abs(float(cc.value(r)) - float(r.value)) < 1e-12


def test_centring_lps_match_highs(actions):
    worst = 0.0
    for box, k, theta in actions[::3]:
        for gain in (0.0, 0.37, 1.0, 2.0):
            U, s = schedule._centring_lp(box, k, theta.center, INPUT_BOX, gain)
            U_ref, s_ref = schedule._centring_lp_reference(box, k, theta.center, INPUT_BOX, gain)
            assert np.array_equal(np.isfinite(s), np.isfinite(s_ref))
            fin = np.isfinite(s)
            if fin.any():
                worst = max(worst, float(np.max(np.abs(U[fin] - U_ref[fin]))),
                            float(np.max(np.abs(s[fin] - s_ref[fin]))))
    assert worst <= 1e-9


def test_centring_lp_batch_reports_infeasible_vertices():
    """Drift that no input in [-1, 1] can hold laterally: -inf speed, like HiGHS's infeasible status."""
    box = Box([0.0, 0.0], [1.0, 1.0])
    from blind_planner.models.affine import AffineModel

    model = AffineModel(np.zeros((2, 2)), np.eye(2), np.array([0.0, 3.0]), box.center)
    U, s = schedule._centring_lp(box, 1, model, Box([-1.0, -1.0], [1.0, 1.0]), 0.0)
    _, s_ref = schedule._centring_lp_reference(box, 1, model, Box([-1.0, -1.0], [1.0, 1.0]), 0.0)
    assert np.all(np.isneginf(s)) and np.all(np.isneginf(s_ref))


@pytest.mark.parametrize("robust", [True, False])
def test_batched_rollouts_equal_per_entry_rollouts(actions, solved, robust):
    for i, ((box, k, theta), (sol, _)) in enumerate(zip(actions, solved)):
        if not sol.admissible or i % 4:
            continue
        a = exit_probability.tile_rollout_probabilities(box, k, sol, theta, 0.05, n_samples=600, seed=11 + i,
                                                        robust=robust, input_box=INPUT_BOX)
        b = exit_probability.tile_rollout_probabilities(box, k, sol, theta, 0.05, n_samples=600, seed=11 + i,
                                                        robust=robust, input_box=INPUT_BOX, batched=False)
        assert np.array_equal(a.p, b.p) and a.stuck == b.stuck and np.array_equal(a.ci_halfwidth, b.ci_halfwidth)


def test_entry_rollouts_return_what_single_rollouts_return(actions, solved):
    """Labels, exit times and points of every sample, bit for bit, with a time cap inside a period."""
    box, k, theta = actions[1]
    sol = solved[1][0]
    leg = schedule.Leg(box, k, sol.model, sol.vertex_inputs)
    entries = exit_probability.default_entry_states(box, k)
    schedules = [schedule.build_schedule(e, [leg], 0.05, 0.33) for e in entries]   # ends mid-period
    samples = [exit_probability.sample_model_set(theta, 200, s) for s in range(len(entries))]
    batched = exit_probability.rollout_first_exit_entries(box, schedules, samples, theta.center.x_ref, entries)
    for sc, smp, e, got in zip(schedules, samples, entries, batched):
        want = exit_probability.rollout_first_exit(box, sc, *smp, theta.center.x_ref, e)
        for g, w in zip(got, want):
            assert np.array_equal(g, w, equal_nan=True)


def test_builder_reuses_blind_facets_solved_with_the_same_theta(monkeypatch):
    """A second builder on the same scenario solves no blind facet again (process-wide cache)."""
    s = Scenario.load("config/ci_small.yaml", ["risk.n_samples=300", "blind_regions=[[[0,1],[0,1]]]",
                                               "start=[-2.5,3.0]", "target=[-2.5,-3.0]"])
    clear_blind_facet_cache()
    calls = []
    real = AbstractionBuilder._solve_blind_facet_uncached

    def counting(self, *args):
        calls.append(args[:3])
        return real(self, *args)

    monkeypatch.setattr(AbstractionBuilder, "_solve_blind_facet_uncached", counting)
    docs = []
    for _ in range(2):
        b = AbstractionBuilder(s)
        west = b.partition.locate([-0.5, 0.5])
        b.add_identified(west, true_affine_linearisation(s.dynamics(), b.partition.box(west).center))
        docs.append(b.build(0))
    first = len(calls)
    assert first > 0 and len(builder_module._BLIND_FACET_CACHE) >= first
    assert len(calls) == first   # the second builder hit the cache for every facet
    for t, info in docs[0].tiles.items():
        assert [a.time_bound for a in info.blind_actions] == [a.time_bound for a in docs[1].tiles[t].blind_actions]
    clear_blind_facet_cache()
