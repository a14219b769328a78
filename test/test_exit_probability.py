"""Exit-facet probabilities: the paper's volume ratios and open-loop rollouts (§IV-A, docs/ARCHITECTURE.md §9.6)."""

import json

import numpy as np
import pytest
from reference_rollouts import U2, case_study_plus_x1_case, first_exit_by_solve_ivp
from scipy.integrate import quad

from blind_planner.blind.exit_probability import (
    ExitProbabilities,
    _remainder_field,
    paper_exit_probabilities,
    reach_membership,
    rollout_exit_probabilities,
    rollout_first_exit,
    sample_model_set,
    tile_rollout_probabilities,
    wilson_halfwidth,
)
from blind_planner.blind.schedule import Leg, build_schedule
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel, ModelSet


def _within(est, exact, n, sigmas=5.0):
    """|est - exact| within ``sigmas`` binomial standard deviations (plus 1/n)."""
    sd = np.sqrt(max(exact * (1 - exact), 1e-12) / n)
    return abs(est - exact) <= sigmas * sd + 1.0 / n


def test_ball_sampling_is_uniform_and_inside():
    """Radial law of a uniform ball in R^d: P(r <= eps/2) = 2^-d; every sample is inside."""
    theta = ModelSet(AffineModel(np.eye(2), np.ones((2, 2)), np.zeros(2), np.zeros(2)), 0.3, 0.2, 0.1)
    N = 40_000
    A, B, c = sample_model_set(theta, N, seed=0)
    for X, centre, eps, d in ((A, np.eye(2), 0.3, 4), (B, np.ones((2, 2)), 0.2, 4), (c, np.zeros(2), 0.1, 2)):
        r = np.linalg.norm((X - centre).reshape(N, -1), axis=1)
        assert r.max() <= eps + 1e-12
        assert _within(np.mean(r <= eps / 2), 2.0**-d, N)
    # directions are isotropic: the mean is the centre
    assert np.allclose(A.mean(axis=0), np.eye(2), atol=0.01)
    # eps = 0 gives the centre exactly; same seed, same samples
    A0, _, _ = sample_model_set(ModelSet(theta.center, 0.0, 0.2, 0.1), 10, seed=1)
    assert np.all(A0 == np.eye(2))
    assert np.array_equal(sample_model_set(theta, 5, seed=9)[1], sample_model_set(theta, 5, seed=9)[1])


def test_1d_closed_form_with_only_c_uncertain():
    """Tile [0, 1], xdot = u + c, c ~ U[c* - e, c* + e]: facet 1 needs c > max(-u_0, -u_1), facet 0
    needs c < min(-u_0, -u_1) (vertex conditions in 1-D)."""
    box = Box([0.0], [1.0])
    theta = ModelSet(AffineModel([[0.0]], [[1.0]], [0.2], [0.5]), 0.0, 0.0, 0.5)
    U = np.array([[0.1], [-0.05]])
    N = 20_000
    res = paper_exit_probabilities(box, U, theta, N, seed=4)
    p1_exact = (0.7 - 0.05) / 1.0
    p0_exact = (-0.1 - (-0.3)) / 1.0
    assert _within(res.raw[1], p1_exact, N) and _within(res.raw[0], p0_exact, N)
    # the paper's renormalisation: divide by the sum when it is below one
    assert res.renormalised
    assert np.allclose(res.p, res.raw / res.raw.sum()) and res.p.sum() == pytest.approx(1.0)
    assert res.uncertified == pytest.approx(1 - res.raw.sum())
    # CI: Wilson half-width at the observed fraction, scaled like p
    assert np.allclose(res.ci_halfwidth, wilson_halfwidth(res.raw * N, N) / res.raw.sum())
    unnorm = paper_exit_probabilities(box, U, theta, N, seed=4, renormalise=False)
    assert np.array_equal(unnorm.p, unnorm.raw) and not unnorm.renormalised


def test_1d_with_A_and_c_uncertain_matches_quadrature():
    """xdot = A (x - 0.5) + u + c with (A, c) uniform on a rectangle (1-D Frobenius balls are intervals):
    P(facet 1) = (1/4ae) * integral over A of the c-length above max(0.5 A - u_0, -0.5 A - u_1)."""
    box = Box([0.0], [1.0])
    a, e, c0 = 0.8, 0.4, 0.1
    theta = ModelSet(AffineModel([[0.0]], [[1.0]], [c0], [0.5]), a, 0.0, e)
    u0, u1 = 0.05, -0.1
    U = np.array([[u0], [u1]])

    def length_up(A):
        lo = max(c0 - e, 0.5 * A - u0, -0.5 * A - u1)
        return max(0.0, c0 + e - lo)

    def length_down(A):
        hi = min(c0 + e, 0.5 * A - u0, -0.5 * A - u1)
        return max(0.0, hi - (c0 - e))

    p1 = quad(length_up, -a, a, points=[u0 - u1], limit=200)[0] / (4 * a * e)
    p0 = quad(length_down, -a, a, points=[u0 - u1], limit=200)[0] / (4 * a * e)
    N = 40_000
    res = paper_exit_probabilities(box, U, theta, N, seed=2)
    assert _within(res.raw[1], p1, N) and _within(res.raw[0], p0, N)


def _converging_inputs(box, K):
    """Vertex inputs pulling toward the tile centre: u_j = -K (v_j - centre)."""
    return -K * (box.vertices - box.center)


def test_2d_symmetric_case_and_disjointness():
    """Single integrator, c uniform in a unit disc, u_j = -K w_j with K h / 2 = 0.3: Theta^k for the
    +x1 facet is {c_1 > 0.3, |c_2| <= 0.3} (and its rotations); no sample is in two sets."""
    box = Box([-0.5, -0.5], [0.5, 0.5])
    theta = ModelSet(AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), np.zeros(2)), 0.0, 0.0, 1.0)
    U = _converging_inputs(box, 0.6)
    N = 40_000
    res = paper_exit_probabilities(box, U, theta, N, seed=1, renormalise=False)

    def chord(c1):  # length of |c2| <= 0.3 inside the unit disc at c1
        return 2 * min(0.3, np.sqrt(max(0.0, 1 - c1 * c1)))

    exact = quad(chord, 0.3, 1.0)[0] / np.pi
    for k in range(4):
        assert _within(res.raw[k], exact, N)
    # disjointness, also with A and B uncertain (sets overlap in no sample)
    theta2 = ModelSet(theta.center, 0.5, 0.5, 1.0)
    A, B, c = sample_model_set(theta2, N, seed=7)
    member = reach_membership(box, U, A, B, c, np.zeros(2))
    assert member.sum(axis=1).max() <= 1
    assert member.any(axis=0).sum() == 4  # every facet is certified for some sample


def test_ci_shrinks_like_one_over_sqrt_n():
    box = Box([-0.5, -0.5], [0.5, 0.5])
    theta = ModelSet(AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), np.zeros(2)), 0.0, 0.0, 1.0)
    U = _converging_inputs(box, 0.6)
    small = paper_exit_probabilities(box, U, theta, 5_000, seed=1, renormalise=False)
    big = paper_exit_probabilities(box, U, theta, 20_000, seed=2, renormalise=False)
    ratio = small.ci_halfwidth / big.ci_halfwidth
    assert np.all(np.abs(ratio - 2.0) < 0.15)
    # the estimates agree within the CIs
    assert np.all(np.abs(small.raw - big.raw) <= small.ci_halfwidth + big.ci_halfwidth)


@pytest.fixture(scope="module")
def case():
    """Case-study blind tile [-2,-1]x[2,3] (Theta from the truth at (-2.5, 2.5)), action +x1."""
    return case_study_plus_x1_case()


def _brute_force_first_exit(box, schedule, model, entry, time_cap, t_start=None):
    """solve_ivp period by period (input held), terminal events on every facet."""
    return first_exit_by_solve_ivp(box, schedule, model.velocity, entry, time_cap, t_start)


def test_rollout_matches_brute_force_solve_ivp(case):
    box, theta, sol, entry, schedule = case
    A, B, c = sample_model_set(theta, 20, seed=21)
    cap = 3 * (schedule.end_time - schedule.t0)
    labels, times, points = rollout_first_exit(box, schedule, A, B, c, theta.center.x_ref, entry, time_cap=cap)
    assert len(set(labels.tolist())) >= 2  # the check exercises more than one outcome
    for s in range(len(c)):
        f, te = _brute_force_first_exit(box, schedule, AffineModel(A[s], B[s], c[s], theta.center.x_ref),
                                        entry, cap)
        assert labels[s] == f
        if f >= 0:
            assert times[s] == pytest.approx(te, abs=1e-3)
            assert box.contains(points[s], tol=1e-6)


def test_rollout_from_off_grid_start_time_matches_brute_force(case):
    """Starting between control instants (as a later leg of a multi-tile schedule does)."""
    box, theta, sol, entry, schedule = case
    t_start = schedule.t0 + 2.37 * schedule.dt
    start = box.center
    A, B, c = sample_model_set(theta, 6, seed=8)
    labels, times, _ = rollout_first_exit(box, schedule, A, B, c, theta.center.x_ref, start, t_start=t_start,
                                          time_cap=20.0)
    for s in range(len(c)):
        f, te = _brute_force_first_exit(box, schedule, AffineModel(A[s], B[s], c[s], theta.center.x_ref),
                                        start, 20.0, t_start)
        assert labels[s] == f and (f < 0 or times[s] == pytest.approx(te, abs=1e-3))


def test_rollout_under_the_nominal_model_hits_the_intended_facet(case):
    box, theta, sol, entry, schedule = case
    point = ModelSet(sol.model, 0.0, 0.0, 0.0)
    r = rollout_exit_probabilities(box, schedule, point, entry, n_samples=50, seed=0)
    assert r.p[1] == 1.0 and r.stuck == 0.0 and r.method == "rollout" and not r.renormalised
    # vertex-input form builds the same one-tile schedule
    r2 = rollout_exit_probabilities(box, sol.vertex_inputs, point, entry, n_samples=10, exit_facet=1,
                                    model=sol.model)
    assert r2.p[1] == 1.0


def test_paper_probability_overstates_the_open_loop_hit_rate(case):
    """docs/ARCHITECTURE.md §9.6: p_intended ~ 1 (renormalised) while the rollout hit rate is far lower."""
    box, theta, sol, entry, schedule = case
    paper = paper_exit_probabilities(box, sol.vertex_inputs, theta, 10_000, seed=0)
    roll = rollout_exit_probabilities(box, schedule, theta, entry, n_samples=4000, seed=0)
    assert paper.p[1] > 0.99
    assert roll.p[1] < 0.5
    assert roll.p.sum() + roll.stuck == pytest.approx(1.0)
    print(f"\npaper p_intended {paper.p[1]:.3f} (raw {paper.raw[1]:.3f}); rollout hit {roll.p[1]:.3f} "
          f"+- {roll.ci_halfwidth[1]:.3f}, p = {np.round(roll.p, 3)}, stuck {roll.stuck:.3f}")


def test_stuck_samples_are_reported_separately():
    box = Box([0.0, 0.0], [1.0, 1.0])
    model = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), box.center)
    theta = ModelSet(model, 0.0, 0.0, 0.0)
    leg = Leg(box, 1, AffineModel(np.zeros((2, 2)), np.eye(2), np.array([1.0, 0.0]), box.center), np.zeros((4, 2)))
    schedule = build_schedule(box.center, [leg], 0.05, 2.0)  # nominal drift 1 m/s, inputs 0
    r = rollout_exit_probabilities(box, schedule, theta, box.center, n_samples=20, seed=0, time_cap=2.0)
    assert r.stuck == 1.0 and r.p.sum() == 0.0  # the true model has no drift: never leaves


def test_remainder_field_is_bounded_and_changes_outcomes(case):
    box, theta, sol, entry, schedule = case
    rng = np.random.default_rng(0)
    d = _remainder_field(rng, 500, 2, box.size, 0.16)
    X = rng.uniform(box.lo, box.hi, size=(500, 2))
    assert np.linalg.norm(d(X, np.arange(500)), axis=1).max() <= 0.16 + 1e-12
    r0 = rollout_exit_probabilities(box, schedule, theta, entry, n_samples=1000, seed=3)
    r1 = rollout_exit_probabilities(box, schedule, theta, entry, n_samples=1000, seed=3, remainder=0.16)
    assert r1.p.sum() + r1.stuck == pytest.approx(1.0)
    assert not np.array_equal(r0.raw, r1.raw)


def test_tile_rollout_pools_entries_and_robust_schedule_helps(case):
    box, theta, sol, entry, schedule = case
    plain = tile_rollout_probabilities(box, 1, sol, theta, 0.05, n_samples=1500, seed=5)
    robust = tile_rollout_probabilities(box, 1, sol, theta, 0.05, n_samples=1500, seed=5, robust=True,
                                        input_box=U2)
    assert plain.n_samples == 1500 and plain.p.sum() + plain.stuck == pytest.approx(1.0)
    assert robust.method == "rollout_robust"
    assert robust.p[1] > plain.p[1] + 0.2
    print(f"\npooled hit rate: paper schedule {plain.p[1]:.3f}, robust schedule {robust.p[1]:.3f}")


def test_json_roundtrip():
    r = ExitProbabilities(np.array([0.1, 0.9]), np.array([0.01, 0.02]), np.array([0.1, 0.8]), 100, 0.1,
                          "rollout", False)
    back = ExitProbabilities.from_dict(json.loads(json.dumps(r.to_dict())))
    assert np.array_equal(back.p, r.p) and back.stuck == 0.1 and back.method == "rollout"
