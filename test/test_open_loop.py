"""Open-loop schedules across blind tiles (paper eq. openLoopcontroller; docs/ARCHITECTURE.md §9.1, §9.6)."""

import json
from functools import partial

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from blind_planner.blind.exit_probability import rollout_exit_probabilities
from blind_planner.blind.nominal_model import phase_one, select_nominal_model
from blind_planner.blind.schedule import (
    Leg,
    OpenLoopSchedule,
    build_schedule,
    expm_small,
    propagate_constant_input,
    robust_legs,
    robust_vertex_inputs,
)
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel, predicted_model_set
from blind_planner.models.ode import rk4
from blind_planner.models.true_dynamics import ControlAffineDynamics, true_affine_linearisation

U2 = Box([-5.0, -5.0], [5.0, 5.0])
DT = 0.05


def _replay(schedule: OpenLoopSchedule, legs):
    """Independent replay: solve_ivp per control period with the held input; the model switches at
    terminal events on the current leg's facets. Returns states at the control instants and the
    sequence of (leg, facet crossed)."""
    x = schedule.nominal_states[0].copy()
    leg_i = 0
    states = [x.copy()]
    crossings = []
    done = False
    for k in range(schedule.n_steps):
        u = schedule.inputs[k]
        t, t_end = schedule.t0 + k * schedule.dt, schedule.t0 + (k + 1) * schedule.dt
        while t < t_end - 1e-14:
            leg = legs[leg_i]
            events = []
            for f in range(2 * leg.box.n):
                def ev(s, y, f=f, box=leg.box):
                    return box.normals[f] @ y - box.offsets[f]
                ev.terminal, ev.direction = (not done), 1
                events.append(ev)
            res = solve_ivp(lambda s, y, m=leg.model, u=u: m.velocity(y, u), (t, t_end), x, events=events,
                            rtol=1e-12, atol=1e-13, method="DOP853")
            x = res.y[:, -1]
            hit = [f for f, te in enumerate(res.t_events) if len(te)] if not done else []
            if hit and res.status == 1:
                f = hit[0]
                crossings.append((leg_i, f))
                t = float(res.t_events[f][0])
                x = res.y_events[f][0]
                if leg_i == len(legs) - 1:
                    done = True
                else:
                    leg_i += 1
                continue
            t = t_end
        states.append(x.copy())
    return np.array(states), crossings


def test_expm_small_matches_scipy():
    rng = np.random.default_rng(0)
    for scale in (1e-3, 0.2, 5.0):
        M = rng.normal(size=(20, 4, 4)) * scale
        assert np.allclose(expm_small(M), expm(M), rtol=1e-12, atol=1e-12 * max(1.0, np.abs(expm(M)).max()))


def test_1d_constant_speed_exact_exit_time():
    """xdot = u, u = 0.3 m/s at both vertices of [0, 1], entry 0.11: exit at t = 0.89 / 0.3 s."""
    box = Box([0.0], [1.0])
    leg = Leg(box, 1, AffineModel([[0.0]], [[1.0]], [0.0], [0.5]), np.array([[0.3], [0.3]]))
    sch = build_schedule([0.11], [leg], DT, 10.0, t0=2.0)
    t_exit = 0.89 / 0.3
    assert sch.completed and sch.switch_times == [pytest.approx(2.0 + t_exit, abs=1e-12)]
    assert sch.exit_time == pytest.approx(2.0 + t_exit, abs=1e-12)
    K = int(np.ceil(t_exit / DT))
    assert sch.n_steps == K and np.allclose(sch.inputs, 0.3)
    assert np.allclose(sch.nominal_states[:, 0], 0.11 + 0.3 * DT * np.arange(K + 1), atol=1e-12)
    assert sch.tile_sequence == [0]


def test_1d_affine_sampled_system_is_exact():
    """xdot = a (x - x_ref) + u + c with the law interpolated between the vertices and held per
    period: x_{k+1} = e^{a dt} x_k + (e^{a dt} - 1)/a (u_k + c - a x_ref) exactly."""
    box = Box([0.0], [2.0])
    a, c, x_ref = 0.4, 0.1, 1.0
    U = np.array([[0.8], [0.2]])
    leg = Leg(box, 1, AffineModel([[a]], [[1.0]], [c], [x_ref]), U)
    sch = build_schedule([0.0], [leg], DT, 30.0, substeps=25)
    x = 0.0
    for k in range(sch.n_steps - 1):
        u = U[0, 0] + (U[1, 0] - U[0, 0]) * x / 2.0
        assert sch.inputs[k, 0] == pytest.approx(u, abs=1e-12)
        x = np.exp(a * DT) * x + (np.exp(a * DT) - 1) / a * (u + c - a * x_ref)
        assert sch.nominal_states[k + 1, 0] == pytest.approx(x, abs=1e-10)
    assert sch.completed


@pytest.fixture(scope="module")
def case_legs():
    """Three case-study blind tiles crossed -x1, -x1 then +x2 ... and a turn: (0.5,1.5) -> (-0.5,1.5)
    -> (-1.5,1.5) -> up into (-1.5,2.5) -> up (+x2) into the observed tile (-1.5,3.5)."""
    dyn = ControlAffineDynamics.case_study()
    specs = [((0.5, 1.5), (1.5, 1.5), 0), ((-0.5, 1.5), (-2.5, 1.5), 0), ((-1.5, 1.5), (-2.5, 1.5), 3),
             ((-1.5, 2.5), (-2.5, 2.5), 3)]
    legs, thetas = [], []
    for centre, src, k in specs:
        box = Box(np.array(centre) - 0.5, np.array(centre) + 0.5)
        theta = predicted_model_set(true_affine_linearisation(dyn, src), box.center, 0.045, 0.03)
        sol = select_nominal_model(box, k, theta, U2)
        assert sol.admissible
        legs.append(Leg(box, k, sol.model, sol.vertex_inputs, tile_id=f"t{centre}"))
        thetas.append(theta)
    return legs, thetas


@pytest.mark.parametrize("robust", [False, True])
def test_schedule_reproduces_the_nominal_path_under_an_independent_integrator(case_legs, robust):
    legs, _ = case_legs
    entry = legs[0].box.facet_center(1) - np.array([1e-9, 0.0])  # enters from +x1
    sch = build_schedule(entry, legs, DT, 60.0, robust=robust, input_box=U2)
    assert sch.completed, sch.message
    assert sch.tile_sequence == [leg.tile_id for leg in legs]
    assert len(sch.switch_times) == len(legs) and np.all(np.diff(sch.switch_times) > 0)
    used = robust_legs(legs, U2) if robust else legs
    states, crossings = _replay(sch, used)
    assert np.max(np.abs(states - sch.nominal_states)) < 1e-6
    assert crossings == [(i, leg.exit_facet) for i, leg in enumerate(legs)]
    # inputs are admissible and the last state is in the first observed tile (-1.5, 3.5)
    assert np.all(np.abs(sch.inputs) <= 5 + 1e-12)
    assert sch.nominal_states[-1][1] > 3.0 and -2.0 <= sch.nominal_states[-1][0] <= -1.0


def test_three_dimensional_schedule():
    box1, box2 = Box([0, 0, 0], [1, 1, 1]), Box([0, 0, 1], [1, 1, 2])
    model = AffineModel(0.05 * np.eye(3), np.eye(3), np.array([0.0, 0.0, 0.2]), np.array([0.5, 0.5, 0.5]))
    U3 = Box([-1.0] * 3, [1.0] * 3)
    legs = []
    for box in (box1, box2):
        m = model.recentered(box.center)
        U, s = phase_one(box, 5, m, U3, 0.05, 0.1)
        assert np.all(s > 0)
        legs.append(Leg(box, 5, m, U))
    sch = build_schedule([0.3, 0.6, 0.0], legs, DT, 20.0)
    assert sch.completed
    states, crossings = _replay(sch, legs)
    assert np.max(np.abs(states - sch.nominal_states)) < 1e-6 and crossings == [(0, 5), (1, 5)]


def test_unintended_exit_and_max_time_are_reported():
    box = Box([0.0], [1.0])
    back = Leg(box, 1, AffineModel([[0.0]], [[1.0]], [0.0], [0.5]), np.array([[-0.3], [-0.3]]))
    sch = build_schedule([0.5], [back], DT, 10.0)
    assert not sch.completed and "facet 0" in sch.message and "not the intended facet 1" in sch.message
    assert np.isnan(sch.exit_time)
    slow = Leg(box, 1, AffineModel([[0.0]], [[1.0]], [0.0], [0.5]), np.array([[0.01], [0.01]]))
    sch = build_schedule([0.0], [slow], DT, 1.0)
    assert not sch.completed and "max_time" in sch.message and sch.n_steps == 20
    with pytest.raises(ValueError, match="entry_state"):
        build_schedule([1.5], [slow], DT, 1.0)


def test_input_at_and_json_roundtrip():
    box = Box([0.0], [1.0])
    leg = Leg(box, 1, AffineModel([[0.0]], [[1.0]], [0.0], [0.5]), np.array([[0.2], [0.6]]))
    sch = build_schedule([0.0], [leg], DT, 10.0, t0=5.0)
    k = 7
    assert np.array_equal(sch.input_at(5.0 + k * DT), sch.inputs[k])
    assert np.array_equal(sch.input_at(5.0 + (k + 0.999) * DT), sch.inputs[k])
    assert sch.input_at(sch.end_time) is None
    assert np.array_equal(sch.input_at(sch.end_time + 1.0, hold=True), sch.inputs[-1])
    with pytest.raises(ValueError, match="before the schedule start"):
        sch.input_at(4.9)
    back = OpenLoopSchedule.from_dict(json.loads(json.dumps(sch.to_dict())))
    assert np.array_equal(back.inputs, sch.inputs) and np.array_equal(back.nominal_states, sch.nominal_states)
    assert back.switch_times == sch.switch_times and back.completed and back.t0 == 5.0


def test_robust_inputs_centre_the_nominal_path_exactly():
    """Lateral nominal velocity is -gain (x - centre) everywhere in the tile (affine per simplex)."""
    dyn = ControlAffineDynamics.case_study()
    box = Box([-2.0, 2.0], [-1.0, 3.0])
    theta = predicted_model_set(true_affine_linearisation(dyn, [-2.5, 2.5]), box.center, 0.045, 0.03)
    model = theta.center
    U, gain = robust_vertex_inputs(box, 1, model, U2)
    assert U is not None and gain > 0
    leg = Leg(box, 1, model, U)
    rng = np.random.default_rng(0)
    for x in rng.uniform(box.lo, box.hi, size=(50, 2)):
        v = model.velocity(x, leg.law(x))
        assert v[1] == pytest.approx(-gain * (x[1] - box.center[1]), abs=1e-9)
        assert v[0] > 0
    # from the lower corner of the entry facet the path ends near the middle of the exit facet
    sch = build_schedule(box.lo + 1e-9, [leg], DT, 30.0)
    assert sch.completed
    final = sch.nominal_states[-1]  # one control period after the crossing; lateral speed ~ 0 there
    assert abs(final[1] - box.center[1]) < 0.5 * np.exp(-gain * (sch.exit_time - sch.t0)) + 0.02


def test_robust_schedule_hits_the_intended_facet_more_often(case_legs):
    """On the slow +x2 leg (-1.5, 2.5), entering from below: rollout hit rate, paper vs robust."""
    legs, thetas = case_legs
    leg, theta = legs[3], thetas[3]
    entry = leg.box.facet_center(2) + np.array([0.0, 1e-9])
    hits = {}
    for robust in (False, True):
        sch = build_schedule(entry, [leg], DT, 60.0, robust=robust, input_box=U2)
        r = rollout_exit_probabilities(leg.box, sch, theta, entry, n_samples=2000, seed=1)
        hits[robust] = r.p[3]
    print(f"\n+x2 leg hit rate: paper schedule {hits[False]:.3f}, robust {hits[True]:.3f}")
    assert hits[True] > hits[False] + 0.1


def test_drift_under_the_true_dynamics_is_bounded(case_legs):
    """Play the multi-tile schedule open loop on the TRUE nonlinear dynamics (RK4, 5 ms): report the
    drift from the nominal path (measured 0.35 m paper, 0.61 m robust over ~8 s blind, the slow +x2
    legs dominating); loose bound 1 m. Theta is built from the truth at the neighbours."""
    legs, _ = case_legs
    dyn = ControlAffineDynamics.case_study()
    entry = legs[0].box.facet_center(1) - np.array([1e-9, 0.0])
    out = {}
    for robust in (False, True):
        sch = build_schedule(entry, legs, DT, 60.0, robust=robust, input_box=U2)
        x = sch.nominal_states[0].copy()
        dev = 0.0
        for k in range(sch.n_steps):
            x = rk4(partial(dyn.velocity, u=sch.inputs[k]), x, DT, 10)
            dev = max(dev, float(np.linalg.norm(x - sch.nominal_states[k + 1])))
        out[robust] = (dev, x)
    print(f"\ntrue-dynamics drift: paper schedule {out[False][0]:.3f} m, robust {out[True][0]:.3f} m; "
          f"final states {np.round(out[False][1], 3)}, {np.round(out[True][1], 3)}")
    for dev, x_end in out.values():
        assert dev < 1.0
        assert np.linalg.norm(x_end - np.array([-1.5, 3.0])) < 1.0  # near the intended hand-over point


def test_propagate_detects_the_first_crossing_exactly():
    box = Box([0.0, 0.0], [1.0, 1.0])
    model = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), box.center)
    x, tau, f = propagate_constant_input(model, box, [0.5, 0.5], [1.0, 2.0], 1.0, 20)
    assert f == 3 and tau == pytest.approx(0.25, abs=1e-12) and np.allclose(x, [0.75, 1.0])
    x, tau, f = propagate_constant_input(model, box, [0.5, 0.5], [0.1, 0.1], 1.0, 20)
    assert f is None and tau == 1.0 and np.allclose(x, [0.6, 0.6])


def test_leg_validation():
    box = Box([0.0, 0.0], [1.0, 1.0])
    model = AffineModel(np.zeros((2, 2)), np.eye(2), np.zeros(2), box.center)
    with pytest.raises(ValueError, match="vertex_inputs"):
        Leg(box, 1, model, np.zeros((3, 2)))
    with pytest.raises(ValueError, match="exit_facet"):
        Leg(box, 4, model, np.zeros((4, 2)))
