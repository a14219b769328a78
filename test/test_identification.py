"""Tests of blind_planner.models.identification: hand cases, exact affine systems, and the true case-study dynamics."""

from functools import partial

import numpy as np
import pytest

from blind_planner.errors import ShapeError
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel
from blind_planner.models.identification import (
    ExcitationPlan,
    OnlineIdentifier,
    drift_cancelling_input,
    excitation_inputs,
    finite_difference_samples,
    identify_affine,
)
from blind_planner.models.ode import rk4
from blind_planner.models.true_dynamics import ControlAffineDynamics, true_affine_linearisation

DT = 0.05  # 20 Hz control
U_BOX = Box([-5.0, -5.0], [5.0, 5.0])
CASE = ControlAffineDynamics.case_study()


def run_online(dyn, tile: Box, input_box: Box, prior=None, max_steps: int = 40, drop=(), **kw):
    """Closed loop of OnlineIdentifier from the tile centre; returns (steps, identifier, max excursion, x)."""
    ident = OnlineIdentifier(tile, input_box, DT, prior, **kw)
    x = tile.center.copy()
    t = 0.0
    excursion = 0.0
    steps = 0
    while not ident.ready() and steps < max_steps:
        meas = None if steps in drop else x
        u = ident.next_input(meas)
        assert input_box.contains(u, tol=1e-12)
        ident.add(t, meas, u)
        x = rk4(partial(dyn.velocity, u=u), x, DT, 10)   # the truth: fine RK4, input held
        t += DT
        steps += 1
        excursion = max(excursion, float(np.max(np.abs(x - tile.center))))
    return steps, ident, excursion, x


def unit_tile(center) -> Box:
    c = np.asarray(center, dtype=float)
    return Box(c - 0.5, c + 0.5)


def errors_vs_truth(dyn, result, center) -> tuple[float, float]:
    truth = true_affine_linearisation(dyn, center)
    return (float(np.linalg.norm(result.model.B - truth.B)), float(np.linalg.norm(result.model.c - truth.c)))


# ------------------------------------------------------------------------------------- finite differences
def test_finite_difference_hand_case_and_midpoint():
    times = np.array([0.0, 0.1, 0.2])
    states = np.array([[0.0, 0.0], [0.1, -0.2], [0.3, -0.2]])
    inputs = np.array([[1.0, 2.0], [3.0, 4.0], [9.0, 9.0]])
    X, U, Xdot = finite_difference_samples(times, states, inputs)
    assert np.allclose(Xdot, [[1.0, -2.0], [2.0, 0.0]])
    assert np.allclose(X, [[0.05, -0.1], [0.2, -0.2]])
    assert np.allclose(U, [[1.0, 2.0], [3.0, 4.0]])  # the last input is never used


def test_finite_difference_is_second_order_at_midpoint():
    """For xdot = a x + b u (exact solution) the midpoint pairing has error O(dt^2); a start-point pairing O(dt)."""
    a, b, u, x0 = -0.8, 1.5, 2.0, 1.0
    errs_mid, errs_start = [], []
    for h in (0.1, 0.05, 0.025):
        x1 = np.exp(a * h) * x0 + (np.exp(a * h) - 1.0) / a * b * u
        X, U, Xdot = finite_difference_samples([0.0, h], [[x0], [x1]], [[u], [u]])
        errs_mid.append(abs(Xdot[0, 0] - (a * X[0, 0] + b * u)))
        errs_start.append(abs(Xdot[0, 0] - (a * x0 + b * u)))
    assert errs_mid[0] / errs_mid[1] == pytest.approx(4.0, rel=0.05)
    assert errs_mid[1] / errs_mid[2] == pytest.approx(4.0, rel=0.05)
    assert errs_start[0] / errs_start[1] == pytest.approx(2.0, rel=0.1)


def test_finite_difference_skips_gaps_nan_and_jitter():
    dt = 0.05
    times = np.array([0.0, 0.05, 0.10, 0.20, 0.25, 0.30, 0.35, 0.4 + 0.004])
    states = np.arange(16, dtype=float).reshape(8, 2)
    states[5] = np.nan  # missing pose (blind)
    inputs = np.ones((8, 1))
    inputs[1] = np.nan
    X, U, Xdot = finite_difference_samples(times, states, inputs, dt=dt)
    # pairs: 0-1 ok; 1-2 bad input; 2-3 gap of 2 dt; 3-4 ok; 4-5, 5-6 missing pose; 6-7 jitter 8 % > 5 %
    assert X.shape == (2, 2) and U.shape == (2, 1)
    assert np.allclose(X, [[1.0, 2.0], [7.0, 8.0]])
    assert np.allclose(Xdot, 2.0 / 0.05)
    X2, *_ = finite_difference_samples(times, states, inputs, dt=dt, rel_tol=0.1)
    assert X2.shape == (3, 2)  # the jittered pair is accepted with a 10 % tolerance
    with pytest.raises(ValueError, match="increasing"):
        finite_difference_samples([0.0, 0.0], np.zeros((2, 1)), np.zeros((2, 1)))
    with pytest.raises(ShapeError, match="inputs"):
        finite_difference_samples([0.0, 1.0], np.zeros((2, 1)), np.zeros((3, 1)))


# ------------------------------------------------------------------------------------- least squares
def _random_affine(rng, n, m):
    return rng.normal(size=(n, n)) * 0.3, rng.normal(size=(n, m)), rng.normal(size=n)


@pytest.mark.parametrize("n,m", [(2, 2), (3, 2), (3, 3)])
def test_exact_recovery_of_affine_system(n, m):
    rng = np.random.default_rng(10 + n + m)
    A, B, c = _random_affine(rng, n, m)
    x_ref = rng.normal(size=n)
    X = x_ref + rng.uniform(-0.5, 0.5, (20, n))
    U = rng.uniform(-5, 5, (20, m))
    Xdot = (X - x_ref) @ A.T + U @ B.T + c
    res = identify_affine(X, U, Xdot, x_ref, prior_weight_A=0.0)
    assert res.ok and res.reason == "" and res.n_samples == 20
    assert np.allclose(res.model.A, A, atol=1e-9) and np.allclose(res.model.B, B, atol=1e-9)
    assert np.allclose(res.model.c, c, atol=1e-9) and np.allclose(res.model.x_ref, x_ref)
    assert res.residual_rms < 1e-10 and np.isfinite(res.condition_number)
    # the ridge toward the true A leaves the exact solution unchanged
    prior = AffineModel(A, np.zeros((n, m)), np.zeros(n), np.zeros(n))
    res2 = identify_affine(X, U, Xdot, x_ref, prior=prior, prior_weight_A=1.0)
    assert np.allclose(res2.model.B, B, atol=1e-9) and np.allclose(res2.model.c, c, atol=1e-9)


def test_ridge_pulls_poorly_excited_A_to_prior_but_not_B_c():
    rng = np.random.default_rng(4)
    A, B, c = _random_affine(rng, 2, 2)
    x_ref = np.array([1.0, -2.0])
    X = x_ref + rng.uniform(-1e-4, 1e-4, (8, 2))  # the robot barely moves: A unexcited
    U = rng.uniform(-5, 5, (8, 2))
    Xdot = (X - x_ref) @ A.T + U @ B.T + c
    A_prior = A + 0.05
    prior = AffineModel(A_prior, B * 0, c * 0, np.zeros(2))
    res = identify_affine(X, U, Xdot, x_ref, prior=prior)
    assert res.ok
    assert np.allclose(res.model.A, A_prior, atol=1e-3)
    assert np.allclose(res.model.B, B, atol=1e-4) and np.allclose(res.model.c, c, atol=1e-4)
    res0 = identify_affine(X, U, Xdot, x_ref)  # no prior: A toward zero
    assert np.abs(res0.model.A).max() < 1e-3
    assert np.allclose(res0.model.B, B, atol=1e-3)


def test_ill_conditioned_and_too_few_samples_give_reasons():
    rng = np.random.default_rng(5)
    A, B, c = _random_affine(rng, 2, 2)
    X = rng.uniform(-0.5, 0.5, (10, 2))
    U = np.tile([1.0, -2.0], (10, 1))  # never excited: B and c not separable
    Xdot = X @ A.T + U @ B.T + c
    res = identify_affine(X, U, Xdot, np.zeros(2))
    assert not res.ok and "ill-conditioned" in res.reason
    U2 = np.tile([1.0, -2.0], (10, 1))
    U2[:, 0] += np.linspace(-1, 1, 10)  # excited along u1 only
    res = identify_affine(X, U2, X @ A.T + U2 @ B.T + c, np.zeros(2))
    assert not res.ok and "ill-conditioned" in res.reason
    res = identify_affine(X[:3], rng.uniform(-5, 5, (3, 2)), Xdot[:3], np.zeros(2))
    assert not res.ok and "too few samples: 3 < 4" in res.reason
    res = identify_affine(X[:5], rng.uniform(-5, 5, (5, 2)), Xdot[:5], np.zeros(2), prior_weight_A=0.0)
    assert not res.ok and "too few samples: 5 < 6" in res.reason
    res = identify_affine(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(2))
    assert not res.ok and res.reason == "no samples"
    res = identify_affine(X, rng.uniform(-5, 5, (10, 2)), Xdot + rng.normal(0, 1.0, (10, 2)), np.zeros(2),
                          max_residual=0.1)
    assert not res.ok and "residual" in res.reason
    with pytest.raises(ShapeError, match="Xdot"):
        identify_affine(X, U, Xdot[:, :1], np.zeros(2))
    with pytest.raises(ValueError, match="non-finite"):
        identify_affine(X * np.nan, U, Xdot, np.zeros(2))


# ------------------------------------------------------------------------------------- inputs
def test_excitation_inputs_deterministic_and_inside_box():
    u = excitation_inputs([0.0, 0.0], U_BOX, 8, 1.0)
    assert np.allclose(u, [[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, 1], [1, -1], [-1, -1]])
    assert np.array_equal(u, excitation_inputs([0.0, 0.0], U_BOX, 8, 1.0))
    assert np.allclose(excitation_inputs([0.0, 0.0], U_BOX, 10, 1.0)[8:], u[:2])  # cyclic
    # base on a bound: the offset that would leave the box is mirrored, so every input still excites
    edge = excitation_inputs([5.0, -4.8], U_BOX, 8, 1.0)
    assert np.all(edge >= U_BOX.lo) and np.all(edge <= U_BOX.hi)
    assert np.all(np.any(np.abs(edge - [5.0, -4.8]) > 0.1, axis=1))
    plan = ExcitationPlan(np.array([5.0, -4.8]), U_BOX, 1.0)
    assert np.allclose(plan.input(3), edge[3]) and plan.inputs(0).shape == (0, 2)
    with pytest.raises(ShapeError, match="base_u"):
        excitation_inputs([0.0], U_BOX, 3, 1.0)


def test_drift_cancelling_input_against_grid():
    model = AffineModel([[0.1, 0.0], [0.0, -0.1]], [[1.0, 0.1], [0.05, -1.0]], [-4.5, -4.5], [0.0, 0.0])
    x = np.array([0.3, -0.2])
    u = drift_cancelling_input(model, x, U_BOX)
    assert np.linalg.norm(model.velocity(x, u)) < 1e-6  # interior solution: exact cancellation
    # saturated: drift too strong for the bounds; compare with a dense grid search
    strong = AffineModel(np.zeros((2, 2)), [[1.0, 0.0], [0.0, -0.8]], [-4.5, -4.7], [0.0, 0.0])
    u = drift_cancelling_input(strong, x, U_BOX)
    g = np.linspace(-5, 5, 401)
    G = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    best = np.min(np.sum(strong.velocity(x, G) ** 2, axis=1))
    assert np.sum(strong.velocity(x, u) ** 2) <= best + 1e-9
    assert U_BOX.contains(u) and u[1] == pytest.approx(-5.0)
    # with a target velocity
    v = np.array([-0.5, -0.2])
    u = drift_cancelling_input(model, x, U_BOX, target_velocity=v)
    assert np.allclose(model.velocity(x, u), v, atol=1e-6)


# ------------------------------------------------------------------------------------- online, case study
# Tiles across the workspace: the four corner tiles and three interior ones.
CASE_TILES = [(-7.5, -7.5), (7.5, -7.5), (7.5, 7.5), (-7.5, 7.5), (0.5, 0.5), (-3.5, 4.5), (2.5, -5.5)]
READY_STEPS = 7  # 2 (m + 1) = 6 samples need 7 poses: 0.35 s at 20 Hz


def _neighbour_prior(center):
    """The prior a node would have: the model identified (without a prior) in the left/right neighbour."""
    nb = (center[0] - 1.0, center[1]) if center[0] > -7.0 else (center[0] + 1.0, center[1])
    _, ident, _, _ = run_online(CASE, unit_tile(nb), U_BOX)
    assert ident.ready()
    return ident.result().model


@pytest.mark.parametrize("center", CASE_TILES)
def test_online_with_neighbour_prior_stays_inside_and_matches_truth(center):
    prior = _neighbour_prior(center)
    tile = unit_tile(center)
    steps, ident, excursion, x = run_online(CASE, tile, U_BOX, prior)
    res = ident.result()
    eB, ec = errors_vs_truth(CASE, res, center)
    print(f"prior {center}: steps {steps} excursion {excursion:.3f} |dB|_F {eB:.4f} |dc| {ec:.4f} "
          f"cond {res.condition_number:.1f} rms {res.residual_rms:.4f}")
    assert ident.ready() and steps <= READY_STEPS
    assert tile.contains(x) and excursion < 0.5  # inside the tile the whole time (measured <= 0.41 m)
    assert eB < 0.05 and ec < 0.05  # measured <= 0.008 and <= 0.041 (upper-left wedge, no hover possible)


@pytest.mark.parametrize("center", CASE_TILES)
def test_online_without_prior_identifies_fast_but_may_leave_tile(center):
    """No prior: ready after 7 steps and accurate, but the robot is ~0.7 m from the centre (documented limit)."""
    tile = unit_tile(center)
    steps, ident, excursion, x = run_online(CASE, tile, U_BOX)
    res = ident.result()
    eB, ec = errors_vs_truth(CASE, res, center)
    print(f"no prior {center}: steps {steps} excursion {excursion:.3f} |dB|_F {eB:.4f} |dc| {ec:.4f} "
          f"cond {res.condition_number:.1f} rms {res.residual_rms:.4f}")
    assert ident.ready() and steps <= READY_STEPS
    assert excursion < 1.05  # measured 0.70-0.98 m: within the neighbouring tiles
    assert eB < 0.05 and ec < 0.05  # measured <= 0.025 and <= 0.005


def test_online_skips_missing_pose():
    center = (0.5, -2.5)
    prior = _neighbour_prior(center)
    tile = unit_tile(center)
    steps, ident, excursion, _ = run_online(CASE, tile, U_BOX, prior, drop=(3,))
    X, _, _ = ident.samples()
    assert ident.ready() and steps == READY_STEPS + 2  # the dropped pose costs its two samples
    assert X.shape[0] == steps - 1 - 2
    eB, ec = errors_vs_truth(CASE, ident.result(), center)
    assert eB < 0.05 and ec < 0.05 and excursion < 0.5


def test_online_rejects_bad_arguments():
    ident = OnlineIdentifier(unit_tile((0.5, 0.5)), U_BOX, DT)
    with pytest.raises(ShapeError, match="u"):
        ident.add(0.0, [0.5, 0.5], [1.0])
    ident.add(0.0, [0.5, 0.5], [0.0, 0.0])
    with pytest.raises(ValueError, match="increase"):
        ident.add(0.0, [0.5, 0.5], [0.0, 0.0])
    assert not ident.ready() and "no samples" in ident.result().reason
    with pytest.raises(ValueError, match="dt"):
        OnlineIdentifier(unit_tile((0.5, 0.5)), U_BOX, 0.0)


# ------------------------------------------------------------------------------------- online, 3-D
def test_online_3d_matches_truth():
    dyn = ControlAffineDynamics.from_spec(
        {
            "f": ["-2 + 0.3*sin(0.2*x2)", "1.5 - 0.05*x1*x3", "-1 + 0.2*cos(0.1*x1 + 0.1*x3)"],
            "g": [["1 + 0.02*x1", "0.01*x2", "0"], ["0", "-1 + 0.02*x3", "0.01*x1"], ["0.01*x3", "0", "0.8"]],
        },
        3,
    )
    u_box = Box([-5.0, -5.0, -5.0], [5.0, 5.0, 5.0])
    center = np.array([0.5, -1.5, 2.5])
    tile = unit_tile(center)
    steps, ident, excursion, x = run_online(dyn, tile, u_box)
    res = ident.result()
    eB, ec = errors_vs_truth(dyn, res, center)
    assert ident.ready() and steps <= 2 * (3 + 1) + 1
    assert tile.contains(x) and excursion < 0.5
    assert eB < 0.05 and ec < 0.05
