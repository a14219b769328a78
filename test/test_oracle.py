"""The evaluation oracle (blind_planner.tools.oracle): tile feasibility and the minimum-time lower bound
under the true dynamics, on hand-made cases whose answers follow from the numbers, and on ci_small."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario
from blind_planner.tools import oracle

ROOT = Path(__file__).resolve().parents[1]
CELLS = 60     # a coarse grid keeps these tests fast; the bound stays a bound at any resolution


def constant_drift(drift, half_input, start, target, tolerance=0.2, extent=4.0) -> dict:
    """``xdot = drift + u``, ``|u_i| <= half_input``: the velocity set is a box about the drift."""
    return {"name": "constant_drift", "workspace": [[-extent, extent], [-extent, extent]],
            "input_bounds": [[-half_input, half_input], [-half_input, half_input]],
            "dynamics": {"f": [str(drift[0]), str(drift[1])], "g": [["1", "0"], ["0", "1"]]},
            "lipschitz": {"L_df": 0.0, "L_g": 0.0}, "start": list(start), "target": list(target),
            "target_tolerance": tolerance, "partition": {"coarse_size": 2.0, "h_min": 1.0},
            "sim": {"max_sim_time": 10.0}}


def box_minimum_time(drift, half_input, start, target, tolerance) -> float:
    """Minimum time into the ball when the velocity set is the box ``drift +- half_input`` and the target
    lies along one axis from the start: cover the distance less the tolerance at the top speed that way."""
    delta = np.asarray(target, float) - np.asarray(start, float)
    axis = int(np.flatnonzero(delta)[0])
    assert np.count_nonzero(delta) == 1
    top = drift[axis] + half_input if delta[axis] > 0 else half_input - drift[axis]
    return (abs(delta[axis]) - tolerance) / top


@pytest.mark.parametrize("drift, start, target", [
    ((1.0, 0.0), (2.0, 0.5), (-2.0, 0.5)),     # against the drift: 1 m/s at most
    ((1.0, 0.0), (-2.0, 0.5), (2.0, 0.5)),     # with it: 3 m/s
    ((0.0, -1.5), (0.5, -3.0), (0.5, 2.5)),    # upward against a downward drift: 0.5 m/s
])
def test_time_bound_is_the_hand_computed_minimum_time_for_constant_drift(drift, start, target):
    half, tol = 2.0, 0.2
    s = Scenario.from_dict(constant_drift(drift, half, start, target, tol))
    exact = box_minimum_time(drift, half, start, target, tol)
    tb = oracle.min_time_lower_bound(s.dynamics(), s.workspace, s.input_box, s.start, s.target, tol, 0.0, 0.0,
                                     cells=CELLS)
    assert tb.lower_bound_s <= exact + 1e-9                   # a lower bound ...
    assert tb.lower_bound_s >= exact - 1e-6                   # ... and here the exact one (a slab along the axis)
    assert tb.potential_bound_s <= exact + 1e-9               # the potential's bound is valid too, if looser
    assert tb.potential_bound_s > 0.4 * exact


def test_constant_drift_tile_path_runs_against_the_drift_along_the_row():
    s = Scenario.from_dict(constant_drift((1.0, 0.0), 2.0, (2.5, 0.5), (-2.5, 0.5)))
    rep = oracle.oracle(s, cells=CELLS)
    assert rep["feasible"] and rep["path"]
    assert all(step["facet"] == "-x1" for step in rep["path"])
    assert rep["path"][-1]["to"] == rep["target_tile"]
    assert not rep["blocking_facets"]
    # the path's time bounds cover the tiles at no more than the top speed (1 m/s against the drift)
    assert rep["path_time_bound_s"] >= rep["min_time_lower_bound_s"]


def test_drift_beyond_the_input_authority_is_infeasible_and_names_the_blocking_facets():
    # xdot1 = -3 + u1 with |u1| <= 1: nothing moves toward +x1, so the target on the right is out of reach.
    s = Scenario.from_dict(constant_drift((-3.0, 0.0), 1.0, (-2.5, 0.5), (2.5, 0.5)))
    part = oracle.scenario_partition(s)
    cert = oracle.certify_true_tiles(s, part)
    start_tile, target_tile = part.locate(s.start), part.locate(s.target)
    res = oracle.tile_path(cert, start_tile, target_tile)
    assert not res.feasible and not res.path
    blocking = {(b["tile"], b["facet"]) for b in res.blocking_facets}
    assert (start_tile, "+x1") in blocking
    for b in res.blocking_facets:
        k = 2 * (int(b["facet"][2:]) - 1) + (b["facet"][0] == "+")
        assert not cert.feasible[cert.row(b["tile"]), k]          # blocking facets are the uncertified ones
        assert b["fails_by_mps"] > 0
    # every +x1 facet fails by the authority gap: at least 3 - 1 = 2 m/s beyond the exit margin
    plus_x1 = [b for b in res.blocking_facets if b["facet"] == "+x1"]
    assert min(b["fails_by_mps"] for b in plus_x1) >= 2.0
    tb = oracle.min_time_lower_bound(s.dynamics(), s.workspace, s.input_box, s.start, s.target, 0.2, 0.0, 0.0,
                                     cells=CELLS)
    assert tb.lower_bound_s == np.inf


@pytest.mark.parametrize("clearance, learnable", [(0.14, False), (0.16, True)])
def test_start_learnability_is_the_hand_computed_drift_over_m_periods(clearance, learnable):
    # xdot = (0, -1.5) + u at 20 Hz, m = 2: two periods (0.1 s) of drift carry the robot 0.15 m downward
    s = Scenario.from_dict(constant_drift((0.0, -1.5), 2.0, (0.5, -4.0 + clearance), (0.5, 3.0)))
    res = oracle.start_learnability(s.dynamics(), s.workspace, s.start, float(s["control.rate_hz"]))
    assert res.periods == 2 and res.duration_s == pytest.approx(0.1)
    assert res.clearance_m == pytest.approx(clearance)
    assert res.learnable is learnable
    if learnable:
        assert res.exit_s is None and res.drift_travel_m == pytest.approx(0.15)
    else:   # out after clearance / 1.5 s, to the next RK4 substep
        assert clearance / 1.5 <= res.exit_s <= clearance / 1.5 + 0.1 / (2 * oracle.DRIFT_SUBSTEPS) + 1e-12
    rep = oracle.oracle(s, cells=20)
    assert rep["start_learnability"]["learnable"] is learnable


def _adversary(f: np.ndarray, u0: np.ndarray, u1: np.ndarray) -> np.ndarray:
    """The docstring's adversarial ``g`` for m = 2: ``w = g^T f/|f|`` orthogonal to ``u0``, its sign chosen once
    ``u1`` is played, long enough to cancel the drift; the other row small and orthogonal to ``w``."""
    fhat = f / np.linalg.norm(f)
    perp = np.array([-fhat[1], fhat[0]])
    w = np.array([-u0[1], u0[0]])                     # orthogonal to u0 (any w if u0 = 0)
    w = w if np.linalg.norm(w) > 1e-9 else np.array([1.0, 0.0])
    w *= 1.0 if w @ u1 >= 0 else -1.0
    w *= 2.0 * np.linalg.norm(f) / np.linalg.norm(w)
    sideways = 1e-3 * np.array([-w[1], w[0]])
    return np.outer(fhat, w) + np.outer(perp, sideways)


def test_the_adversary_of_start_learnability_defeats_any_first_m_inputs():
    # The docstring's argument for m = 2: whatever the learner's inputs u0, u1, some invertible g that can
    # hold the robot still inside the input bounds keeps the velocity along the drift >= |f| in both periods.
    rng = np.random.default_rng(0)
    f = np.array([-4.5, -4.5])
    fhat = f / np.linalg.norm(f)
    for _ in range(200):
        u0, u1 = rng.uniform(-5, 5, size=(2, 2))
        g = _adversary(f, u0, u1)
        assert abs(np.linalg.det(g)) > 1e-6
        hold = np.linalg.solve(g, -f)                      # the input that holds the robot still
        assert np.all(np.abs(hold) <= 5.0)
        for u in (u0, u1):
            assert fhat @ (f + g @ u) >= np.linalg.norm(f) - 1e-9


def test_every_start_called_unlearnable_is_lost_to_the_adversary():
    # xdot = (0, -1.5) + g u, |u_i| <= 2, 20 Hz: wherever start_learnability says NOT learnable, the adversary's
    # g (which can hold the robot still inside the bounds) carries it out of the workspace within the two
    # periods, whatever the learner plays; a verdict over more periods than m would fail here.
    rng = np.random.default_rng(1)
    f = np.array([0.0, -1.5])
    verdicts = []
    for clearance in np.linspace(0.02, 0.30, 15):
        s = Scenario.from_dict(constant_drift(tuple(f), 2.0, (0.5, -4.0 + clearance), (0.5, 3.0)))
        res = oracle.start_learnability(s.dynamics(), s.workspace, s.start, float(s["control.rate_hz"]))
        verdicts.append(res.learnable)
        if res.learnable:
            continue
        for k in range(50):
            u0, u1 = rng.uniform(-2, 2, size=(2, 2))
            if k == 0:
                u1 = u0        # a learner that repeats its input: the adversary's least displacement, m dt |f|
            g = _adversary(f, u0, u1)
            assert np.all(np.abs(np.linalg.solve(g, -f)) <= 2.0)
            x = np.array(s.start, dtype=float)
            for u in (u0, u1):
                x = x + s.dt * (f + g @ u)
            assert not s.workspace.contains(x)
    assert not all(verdicts) and any(verdicts)


def test_cli_prints_json_and_the_table(tmp_path, capsys):
    path = tmp_path / "drift.yaml"
    path.write_text(yaml.safe_dump(constant_drift((1.0, 0.0), 2.0, (2.5, 0.5), (-2.5, 0.5))))
    assert oracle.main(["--scenario", str(path), "--json", "--cells", "40"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["feasible"] is True and rep["min_time_lower_bound_s"] > 0
    assert oracle.main(["--scenario", str(path), "--cells", "40", "--set", "target=[2.5, 2.5]"]) == 0
    text = capsys.readouterr().out
    assert "tile path: FEASIBLE" in text and "continuous minimum time >=" in text and "start LEARNABLE" in text
    assert oracle.main(["--scenario", str(tmp_path / "missing.yaml")]) == 2
    with pytest.raises(SystemExit):
        oracle.main(["--scenario", str(path), "--lp-cells", "-1"])
    assert "--lp-cells" in capsys.readouterr().err


def test_ci_small_bound_is_below_the_closed_loop_time():
    s = Scenario.load(ROOT / "config" / "ci_small.yaml")
    run = run_closed_loop(s)
    assert run.result.success
    rep = oracle.oracle(s, cells=CELLS, lp_cells=16)
    assert rep["feasible"] and rep["time_bound"]["lp_nodes"] > 0
    assert 0 < rep["min_time_lower_bound_s"] <= run.metrics["traversal_time_s"]


def test_the_programme_potential_is_tight_on_a_diagonal_climb_and_any_potential_gives_a_bound():
    # xdot = (-1.5, -1.5) + u, |u_i| <= 2: 0.5 m/s at most along +x1 and along +x2, both at once. From
    # (-2, -2) to (1.5, 0.5) the fastest way covers 3.5 - 0.2 m of x1 (and the 2.5 m of x2 meanwhile):
    # 3.3 / 0.5 = 6.6 s.
    drift, half, tol = (-1.5, -1.5), 2.0, 0.2
    s = Scenario.from_dict(constant_drift(drift, half, (-2.0, -2.0), (1.5, 0.5), tol))
    exact = 3.3 / 0.5
    tb = oracle.min_time_lower_bound(s.dynamics(), s.workspace, s.input_box, s.start, s.target, tol, 0.0, 0.0,
                                     cells=CELLS, lp_cells=40)
    assert tb.lp_bound_s <= exact + 1e-9
    # the programme ends within a cell diagonal (0.28 m) beyond the ball: at most 0.28 / 0.5 s short
    assert tb.lp_bound_s >= exact - 0.3 / 0.5
    assert tb.lower_bound_s >= tb.lp_bound_s and tb.lp_nodes == 41 * 41
    # the band bound holds for any potential, a noisy or random one included (its sigma_S are recomputed)
    axes, h, X, F, G, R, lip = oracle._grid_data(s.dynamics(), s.workspace, s.input_box, 40, 0.0, 0.0)
    phi = oracle.lp_potential(X, F, G, axes, h, s.input_box, s.start, s.target, tol, lip * R)
    rng = np.random.default_rng(0)
    for candidate in (phi, phi + rng.normal(0.0, 0.3, phi.shape), rng.uniform(0.0, 20.0, phi.shape),
                      X @ np.array([1.0, 1.0])):
        bound = oracle._band_bound(candidate, X, F, G, axes, h, s.input_box, s.start, s.target, tol, lip * R,
                                   oracle.DEFAULT_BANDS)[0]
        assert bound <= exact + 1e-9


def _greedy_time(dynamics, input_box, start, target, tolerance, dt=0.01, t_max=200.0) -> float:
    """An achievable time under the true dynamics (so an upper bound on the minimum time): every ``dt`` the
    input on an 11 x 11 grid of the box whose RK4 step ends nearest the target, held for the step."""
    from blind_planner.models.ode import rk4

    grid = [np.linspace(lo, hi, 11) for lo, hi in zip(input_box.lo, input_box.hi)]
    inputs = np.stack(np.meshgrid(*grid, indexing="ij"), -1).reshape(-1, input_box.n)
    x, t = np.asarray(start, float), 0.0
    while np.linalg.norm(x - target) > tolerance:
        ends = rk4(lambda y: dynamics.f(y) + np.einsum("kij,kj->ki", dynamics.g(y), inputs),
                   np.broadcast_to(x, (inputs.shape[0], x.size)), dt)
        x = ends[int(np.argmin(np.linalg.norm(ends - target, axis=1)))]
        t += dt
        assert t < t_max
    return t


def test_on_the_case_study_dynamics_the_programme_raises_the_bound_and_stays_below_an_achievable_time():
    # A climb against the drift across most of the workspace (scenario family seed 0, scenario 000).
    s = Scenario.load(ROOT / "config" / "case_study.yaml", ["start=[-2.54, -5.421]", "target=[-0.745, 4.445]"])
    dyn = s.dynamics()
    tb = oracle.min_time_lower_bound(dyn, s.workspace, s.input_box, s.start, s.target, 0.2,
                                     float(s["lipschitz.L_df"]), float(s["lipschitz.L_g"]), lp_cells=30)
    assert tb.lp_bound_s > 1.5 * max(tb.potential_bound_s, tb.direction_bound_s)
    assert tb.lower_bound_s == tb.lp_bound_s
    greedy = _greedy_time(dyn, s.input_box, s.start, s.target, 0.2)
    assert tb.lower_bound_s <= greedy
    # the oracle's achievable time follows the programme's potential: a real trajectory, faster than greedy
    reach = oracle.achievable_time(dyn, s.workspace, s.input_box, s.start, s.target, 0.2, tb.potential)
    assert tb.lower_bound_s <= reach < 0.9 * greedy
    assert oracle.achievable_time(dyn, s.workspace, s.input_box, s.start, s.target, 0.2) == pytest.approx(greedy)


def test_achievable_time_is_the_hand_computed_minimum_time_for_constant_drift_to_a_period():
    # xdot = (1, 0) + u, |u_i| <= 2, from (2, 0.5) to (-2, 0.5): 1 m/s at most toward -x1, (4 - 0.2) / 1 s;
    # greedy meets it to one control period, and a real trajectory never beats the lower bound
    s = Scenario.from_dict(constant_drift((1.0, 0.0), 2.0, (2.0, 0.5), (-2.0, 0.5)))
    t = oracle.achievable_time(s.dynamics(), s.workspace, s.input_box, s.start, s.target, 0.2)
    assert 3.8 - 1e-9 <= t <= 3.8 + oracle.ACHIEVABLE_DT + 1e-9
    # with no authority toward the target the run stalls and reports no trajectory
    blocked = Scenario.from_dict(constant_drift((-3.0, 0.0), 1.0, (-2.5, 0.5), (2.5, 0.5)))
    assert oracle.achievable_time(blocked.dynamics(), blocked.workspace, blocked.input_box, blocked.start,
                                  blocked.target, 0.2) == np.inf
    # one input for two states (xdot = (1, 0) + (u, 0)): the same 3.8 s along x1
    raw = constant_drift((1.0, 0.0), 2.0, (2.0, 0.5), (-2.0, 0.5))
    raw.update(input_bounds=[[-2.0, 2.0]], dynamics={"f": ["1.0", "0.0"], "g": [["1"], ["0"]]})
    one = Scenario.from_dict(raw)
    t = oracle.achievable_time(one.dynamics(), one.workspace, one.input_box, one.start, one.target, 0.2)
    assert 3.8 - 1e-9 <= t <= 3.8 + oracle.ACHIEVABLE_DT + 1e-9


def test_grid_potential_interpolates_affine_functions_exactly():
    axes = [np.linspace(-1.0, 1.0, 5), np.linspace(0.0, 2.0, 3)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    pot = oracle.GridPotential(axes, np.array([0.5, 1.0]), X @ np.array([2.0, -1.0]) + 3.0)
    pts = np.random.default_rng(1).uniform([-1.0, 0.0], [1.0, 2.0], size=(50, 2))
    np.testing.assert_allclose(pot(pts), pts @ np.array([2.0, -1.0]) + 3.0, atol=1e-12)
