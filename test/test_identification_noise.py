"""Noise-aware identification (paper §III-A; docs/ARCHITECTURE.md §4.3, §4.4; issue 13 item 3).

The truth (:func:`true_affine_linearisation`) is used here to judge the fit; the planner never sees it.
"""

from functools import partial

import numpy as np
import pytest

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import CERTIFIED
from blind_planner.geometry.boxes import Box, facet_axis_side
from blind_planner.models.affine import AffineModel
from blind_planner.models.identification import (
    DEFAULT_MAX_VELOCITY_ERROR,
    DEFAULT_REFERENCE_INPUT_DEVIATION,
    IdentificationError,
    OnlineIdentifier,
    identify_affine,
    identify_affine_positions,
    pose_segments,
)
from blind_planner.models.ode import rk4
from blind_planner.models.true_dynamics import ControlAffineDynamics, true_affine_linearisation
from blind_planner.reach.facet import tile_remainder
from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario

DT = 0.05
U_BOX = Box([-5.0, -5.0], [5.0, 5.0])
CASE = ControlAffineDynamics.case_study()
L_DF, L_G = 0.045, 0.03
CENTER = np.array([0.5, 2.5])


def fast_velocity(x, u):
    """The case-study truth (paper eq. dynamicsDrone) in plain numpy: the parsed one is ~50x slower."""
    x1, x2 = x
    f = np.array([-0.5 * np.sin(0.1 * x1 - 0.2 * x2) - 4.5, -0.2 * np.sin(0.3 * x1 - 0.1 * x2) - 4.5])
    g = np.array([[1 + 0.02 * x1, 0.02 * x2], [0.02 * x1, -1 + 0.02 * x2]])
    return f + g @ u


def truth_step(x, u):
    return rk4(partial(fast_velocity, u=u), x, DT, 4)


def neighbour_prior(center, rng, identification_error=(0.05, 0.02)):
    """A neighbour's model 1 m away (its linearisation at its holding input plus an identification error
    inside the given radii), re-centred at ``center``, and the radii it lies within of the truth there."""
    ref = np.asarray(center, dtype=float) + np.array([1.0, 0.0])
    lin0 = true_affine_linearisation(CASE, ref)
    lin = true_affine_linearisation(CASE, ref, np.linalg.solve(lin0.B, -lin0.c))
    dB = rng.normal(size=(2, 2))
    dB *= identification_error[0] * rng.uniform() / np.linalg.norm(dB)
    dc = rng.normal(size=2)
    dc *= identification_error[1] * rng.uniform() / np.linalg.norm(dc)
    prior = AffineModel(lin.A, lin.B + dB, lin.c + dc, ref).recentered(center)
    d = 1.0
    return prior, (L_G * d + identification_error[0], 0.5 * L_DF * d * d + identification_error[1])


def run_identifier(sigma, seed, prior=None, radii=None, noisy=False, max_steps=250, noise_model="auto",
                   stop_when_ready=True, center=CENTER):
    """Closed loop of one OnlineIdentifier from the tile centre with seeded Gaussian pose noise."""
    rng = np.random.default_rng(seed)
    tile = Box(np.asarray(center) - 0.5, np.asarray(center) + 0.5)
    ident = OnlineIdentifier(tile, U_BOX, DT, prior, noise_model=noise_model, noisy=noisy, prior_radii=radii)
    x, t = tile.center.copy(), 0.0
    inputs, truths, excursion = [], [x.copy()], 0.0
    for _ in range(max_steps):
        meas = x + rng.normal(0.0, sigma, 2) if sigma > 0 else x.copy()
        u = ident.next_input(meas, t)
        ident.add(t, meas, u)
        inputs.append(u)
        x = truth_step(x, u)
        truths.append(x.copy())
        t += DT
        excursion = max(excursion, float(np.max(np.abs(x - tile.center))))
        if stop_when_ready and ident.ready():
            break
    return ident, np.array(inputs), np.array(truths), excursion


#: Input deviations from u_ref at which the bound is checked (the vertex controls lie about this far).
TEST_DEVIATIONS = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.7, 0.7], [0.7, -0.7]])


def inside_bound(result, center=CENTER) -> np.ndarray:
    """(deviations, n) bool: ``|row_i of (dB du + dc0)| <= eps_B ||du|| + eps_c`` against the truth."""
    u_ref = result.error.u_ref
    truth = true_affine_linearisation(CASE, center, u_ref)
    dB = result.model.B - truth.B
    dc0 = result.model.c + result.model.B @ u_ref - truth.c - truth.B @ u_ref
    err = np.abs(TEST_DEVIATIONS @ dB.T + dc0)
    return err <= result.error.eps_B * np.linalg.norm(TEST_DEVIATIONS, axis=1)[:, None] + result.error.eps_c


def test_fast_truth_matches_the_scenario_dynamics():
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, u = rng.uniform(-8, 8, 2), rng.uniform(-5, 5, 2)
        assert np.allclose(fast_velocity(x, u), CASE.velocity(x, u), atol=1e-12)


# ---------------------------------------------------------------------------------------- the position fit
def test_pose_segments_split_at_gaps():
    t = np.arange(8) * DT
    X = np.zeros((8, 2))
    X[3] = np.nan
    U = np.ones((8, 2))
    U[5] = np.nan
    runs = pose_segments(t, X, U, DT)
    # pose 3 missing splits 0..2 from 4..; the missing input after pose 5 splits 4..5 from 6..7
    assert [r.tolist() for r in runs] == [[0, 1, 2], [4, 5], [6, 7]]


def test_position_fit_is_exact_on_an_affine_system_with_gaps():
    """Exactly affine truth, no noise: the integrated model recovers (A, B, c) and the noise is ~0."""
    A = np.array([[-0.2, 0.1], [0.05, -0.1]])
    B = np.array([[1.0, 0.1], [0.0, -1.0]])
    c = np.array([0.3, -0.2])
    x_ref = np.array([1.0, 2.0])
    rng = np.random.default_rng(1)
    x = x_ref.copy()
    T, X, U = [], [], []
    for k in range(40):
        u = rng.uniform(-1, 1, 2)
        T.append(k * DT)
        X.append(x.copy() if k != 17 else np.full(2, np.nan))   # one missing pose
        U.append(u)
        # forward Euler is what the integrated model assumes (x_j in the A term)
        x = x + DT * (A @ (x - x_ref) + B @ u + c)
    res = identify_affine_positions(np.array(T), np.array(X), np.array(U), x_ref, prior_weight_A=0.0)
    assert res.method == "positions" and res.n_samples == 40 - 1 - 2
    assert np.allclose(res.model.B, B, atol=1e-8) and np.allclose(res.model.c, c, atol=1e-8)
    assert np.allclose(res.model.A, A, atol=1e-6)
    assert res.error.noise_std < 1e-8 and res.error.eps_B < 1e-6
    # the operating input is the mean input of the steps fitted, the one the error bound is about
    assert res.operating_input is res.error.u_ref and np.all(np.abs(res.operating_input) < 1)


def _recorded_excitation(sigma, prior=None, radii=None, steps=None):
    """Inputs and true poses of one closed-loop position-fit identification (seed 0)."""
    ident, inputs, truths, _ = run_identifier(sigma, 0, prior, radii, noisy=True)
    if steps is not None:
        inputs, truths = inputs[:steps], truths[: steps + 1]
    return inputs, truths


@pytest.mark.parametrize("sigma", [0.01, 0.05])
@pytest.mark.parametrize("with_prior", [False, True])
def test_bound_covers_the_truth_in_90_percent_of_50_trials(sigma, with_prior):
    """One closed-loop excitation (until ready), 50 noise draws on its true trajectory: the velocity error
    of every row at every test deviation is inside the reported bound in >= 90 % of the trials (jointly
    over rows and deviations), and the bound is not vacuous; with a prior it is never looser than the
    prior's radius. Over a 60-step window the noise estimate is within 30 % of the truth every time."""
    rng = np.random.default_rng(7)
    prior, radii = neighbour_prior(CENTER, rng) if with_prior else (None, None)
    inputs, truths = _recorded_excitation(sigma, prior, radii)
    N = inputs.shape[0] + 1
    t = np.arange(N) * DT
    U = np.vstack([inputs, np.full((1, 2), np.nan)])
    inside, eps_c, eps_B = 0, [], []
    for seed in range(50):
        X = truths + np.random.default_rng(100 + seed).normal(0.0, sigma, truths.shape)
        res = identify_affine_positions(t, X, U, CENTER, prior, radii)
        inside += bool(np.all(inside_bound(res)))
        eps_c.append(res.error.eps_c)
        eps_B.append(res.error.eps_B)
    assert inside >= 45, inside
    # not vacuous: about what readiness accepts (eps_c + 0.5 eps_B <= 0.15 m/s)
    assert np.median(eps_c) < DEFAULT_MAX_VELOCITY_ERROR and np.median(eps_B) < 0.25, (np.median(eps_c),
                                                                                        np.median(eps_B))
    if with_prior:
        assert np.max(eps_B) <= radii[0] + 1e-9
    # the noise estimate, on a fixed 60-step window of the same kind of excitation
    _, inputs, truths, _ = run_identifier(sigma, 1, prior, radii, noisy=True, max_steps=60, stop_when_ready=False)
    U = np.vstack([inputs, np.full((1, 2), np.nan)])
    t = np.arange(U.shape[0]) * DT
    noise = [np.random.default_rng(200 + s).normal(0.0, sigma, truths.shape) for s in range(50)]
    sig = np.array([identify_affine_positions(t, truths + e, U, CENTER, prior, radii).error.noise_std for e in noise])
    assert np.all(np.abs(sig - sigma) <= 0.3 * sigma), (sig.min(), sig.max())


@pytest.mark.parametrize("sigma,max_steps", [(0.01, 40), (0.05, 120)])
def test_readiness_in_bounded_steps_with_a_prior(sigma, max_steps):
    """Auto mode with a neighbour's prior: noise detected after min_samples steps, ready (by the bound,
    not the step limit) within ``max_steps``, the robot kept inside the tile, the bound covering the
    truth, on 5 seeds."""
    for seed in range(5):
        prior, radii = neighbour_prior(CENTER, np.random.default_rng(seed))
        ident, inputs, _, excursion = run_identifier(sigma, seed, prior, radii)
        res = ident.result()
        assert ident.noisy and res.ok and res.method == "positions"
        assert inputs.shape[0] <= max_steps, (seed, inputs.shape[0])
        assert res.error.velocity_bound(DEFAULT_REFERENCE_INPUT_DEVIATION) <= DEFAULT_MAX_VELOCITY_ERROR
        assert excursion < 0.5, (seed, excursion)
        assert abs(res.error.noise_std - sigma) <= 0.3 * sigma, (seed, res.error.noise_std)
        assert np.mean(inside_bound(res)) >= 0.8, (seed, inside_bound(res))


@pytest.mark.parametrize("sigma,max_steps", [(0.01, 60), (0.05, 160)])
def test_readiness_in_bounded_steps_without_a_prior(sigma, max_steps):
    """The start tile: no prior, probes first, then the position fit; ready by the bound."""
    for seed in range(3):
        ident, inputs, _, _ = run_identifier(sigma, seed)
        res = ident.result()
        assert ident.noisy and res.ok and inputs.shape[0] <= max_steps, (seed, inputs.shape[0], res.reason)
        assert res.error.velocity_bound(DEFAULT_REFERENCE_INPUT_DEVIATION) <= DEFAULT_MAX_VELOCITY_ERROR


def test_finite_differences_alone_never_get_ready_at_3_mm():
    """The issue: with 3 mm noise the residual rule never passes; auto mode is ready in time."""
    prior, radii = neighbour_prior(CENTER, np.random.default_rng(0))
    none, _, _, _ = run_identifier(0.003, 0, prior, radii, noise_model="none", max_steps=100)
    assert not none.ready() and not none.noisy
    auto, inputs, _, _ = run_identifier(0.003, 0, prior, radii, max_steps=100)
    assert auto.ready() and auto.noisy and inputs.shape[0] < 40


@pytest.mark.parametrize("with_prior", [False, True])
def test_noise_free_identification_is_unchanged_by_auto(with_prior):
    """Without noise, auto and none give the same inputs and the same finite-difference fit."""
    prior, radii = neighbour_prior(CENTER, np.random.default_rng(3)) if with_prior else (None, None)
    a, ua, _, _ = run_identifier(0.0, 0, prior, radii, noise_model="auto")
    b, ub, _, _ = run_identifier(0.0, 0, prior, radii, noise_model="none")
    assert not a.noisy and a.ready() and b.ready()
    assert np.array_equal(ua, ub)
    ra, rb = a.result(), b.result()
    assert ra.method == "finite_difference" and ra.error is None
    assert np.array_equal(ra.model.B, rb.model.B) and np.array_equal(ra.model.c, rb.model.c)


# ---------------------------------------------------------------------------------------- certification
def _facet_conditions(box: Box, model: AffineModel, k: int, controls: np.ndarray):
    """Per vertex: exit speed ``n_e^T xdot_j`` and the largest side speed ``max_i n_i^T xdot_j``."""
    axis, side = facet_axis_side(k)
    n_e = np.zeros(box.n)
    n_e[axis] = 1.0 if side else -1.0
    exit_speed, side_speed = [], []
    for v, u in zip(box.vertices, controls):
        xdot = model.velocity(v, u)
        exit_speed.append(float(n_e @ xdot))
        sides = []
        for a in range(box.n):
            if a == axis:
                continue
            upper = np.isclose(v[a], box.hi[a])
            sides.append(float(xdot[a] if upper else -xdot[a]))
        side_speed.append(max(sides))
    return np.array(exit_speed), np.array(side_speed)


def test_facets_of_a_noisy_tile_are_certified_for_every_model_in_the_bound():
    """Builder: a tile with an identification error bound keeps only facets whose vertex controls satisfy
    eqs. reachOriginal1-4 (margins + remainder) for models sampled in the bound; a larger bound
    certifies no more facets; a huge one none."""
    scenario = Scenario.load("config/ci_small.yaml")
    builder = AbstractionBuilder(scenario)
    tile = builder.partition.locate(scenario.start)
    box = builder.partition.box(tile)
    truth = true_affine_linearisation(CASE, box.center)
    u_ref = np.linalg.solve(truth.B, -truth.c)     # the input that holds the robot at the centre

    def certified(error):
        builder.add_identified(tile, truth, error)
        info = builder.build().tiles[tile]
        return {a.facet: a.vertex_controls for a in info.observed_actions if a.label == CERTIFIED}

    exact = certified(None)
    small = certified(IdentificationError(0.1, 0.03, u_ref, 0.01))
    large = certified(IdentificationError(0.3, 0.1, u_ref, 0.05))
    huge = certified(IdentificationError(1.0, 1.0, u_ref, 0.05))
    assert exact and set(small) <= set(exact) and set(large) <= set(small) and not huge
    assert set(small), "a moderate bound should still certify a facet"
    rem = float(tile_remainder(box.lo[None], box.hi[None], box.center[None], scenario.input_box, L_DF, L_G)[0])
    rng = np.random.default_rng(0)
    margin = 0.05 + rem
    for k, controls in small.items():
        for _ in range(200):
            dB = rng.normal(size=(2, 2))
            dB *= 0.1 * rng.uniform() ** 0.25 / np.linalg.norm(dB)
            dc0 = rng.normal(size=2)
            dc0 *= 0.03 * rng.uniform() ** 0.5 / np.linalg.norm(dc0)
            # B + dB with the drift at u_ref moved by dc0: c = c + dc0 - dB u_ref
            model = AffineModel(truth.A, truth.B + dB, truth.c + dc0 - dB @ u_ref, truth.x_ref)
            exit_speed, side_speed = _facet_conditions(box, model, k, controls)
            assert np.all(exit_speed >= margin - 1e-9) and np.all(side_speed <= -margin + 1e-9)


# ---------------------------------------------------------------------------------------- closed loop
@pytest.mark.slow
@pytest.mark.parametrize("noise,seed", [(0.01, 0), (0.05, 1)])
def test_ci_small_closed_loop_succeeds_with_noise(noise, seed):
    """The in-process loop (identical to a ROS run) on ci_small with centimetres of pose noise."""
    scenario = Scenario.load("config/ci_small.yaml", [f"gate.noise_std={noise}", f"gate.seed={seed}",
                                                      f"sim.seed={seed}"])
    res = run_closed_loop(scenario)
    names = [e["event"] for e in res.events]
    assert res.result.success, res.failure_reason
    assert "noise_detected" in names
    noisy = [e for e in res.events if e["event"] == "tile_identified" and "noise_std" in e]
    assert noisy and all(abs(e["noise_std"] - noise) <= 0.3 * noise for e in noisy)


# ------------------------------------------------------------------------------------ the bootstrap
def test_a_prior_less_fit_keeps_a_residual_degree_of_freedom():
    """With ``identification.min_samples`` 4 a tile's fit leans on its prior; the prior-less bootstrap's A is
    nearly free (n + m + 1 parameters per row), so it needs n + m + 2 samples for its residual to show noise
    (docs/ARCHITECTURE.md §4.3)."""
    tile = Box(np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    inputs = Box(np.array([-5.0, -5.0]), np.array([5.0, 5.0]))
    prior = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), tile.center)
    assert OnlineIdentifier(tile, inputs, 0.05, min_samples=4).min_samples == 6
    assert OnlineIdentifier(tile, inputs, 0.05, prior=prior, min_samples=4).min_samples == 4
    rng = np.random.default_rng(0)
    A, B, c = np.array([[0.02, 0.0], [0.0, -0.03]]), np.array([[1.0, 0.1], [0.0, 0.9]]), np.array([-2.0, -4.0])

    def noise_free_passes(count: int) -> float:
        """How often a fit of ``count`` noisy samples (0.1 m/s of velocity noise) passes as noise-free."""
        passes = 0
        for _ in range(500):
            X, U = rng.uniform(-0.3, 0.3, (count, 2)), rng.uniform(-1.0, 1.0, (count, 2))
            Xdot = X @ A.T + U @ B.T + c + rng.normal(0.0, 0.1, (count, 2))
            passes += identify_affine(X, U, Xdot, np.zeros(2), None, min_samples=count, max_residual=0.05).ok
        return passes / 500

    assert noise_free_passes(4) > 0.9 and noise_free_passes(6) < 0.5   # 4 samples cannot show the noise
