"""ROS-free tests of the simulator core: integration accuracy, determinism, command checks, dynamic mode."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from blind_planner.cores.sim import (
    ALTITUDE_OMEGA_RAD_S,
    VELOCITY_BANDWIDTH_RAD_S,
    CommandFilter,
    SimCore,
    WorkspaceMonitor,
    compile_velocity_field,
    kinematic_substeps,
    rk4_integrate,
)
from blind_planner.errors import ConfigError, ShapeError
from blind_planner.geometry.boxes import Box
from blind_planner.models.true_dynamics import ControlAffineDynamics

DT = 0.05
#: A bounded flow (rotation at 0.2 rad/s plus the command): stays inside [-8, 8]^2 for 100 s.
ROTATION = {"f": ["-0.2*x2", "0.2*x1"], "g": [["1", "0"], ["0", "1"]]}


def reference(dyn, x0, u, t_end, t_eval=None):
    sol = solve_ivp(lambda t, x: dyn.velocity(x, np.asarray(u, dtype=float)), (0.0, t_end), np.asarray(x0, float),
                    method="DOP853", rtol=1e-10, atol=1e-12, t_eval=t_eval)
    assert sol.success
    return sol.y.T


@pytest.mark.parametrize("spec, x0, u", [
    ("case_study", (0.5, -0.5), (4.5, -4.5)),     # near the drift-cancelling point; no workspace limit applies
    ("case_study", (-6.5, -6.5), (4.0, -4.0)),
    (ROTATION, (5.0, 0.0), (0.1, -0.05)),         # stays inside the case-study workspace
])
def test_kinematic_100s_matches_solve_ivp_below_1mm(spec, x0, u):
    dyn = ControlAffineDynamics.from_spec(spec, 2)
    steps = int(round(100.0 / DT))
    every = 100
    t_eval = np.arange(every, steps + 1, every) * DT
    ref = reference(dyn, x0, u, 100.0, t_eval)
    with SimCore(dyn, x0, DT) as sim:
        got = []
        for k in range(1, steps + 1):
            sim.step(u)
            if k % every == 0:
                got.append(sim.x)
                # the PyBullet body is reset to the integrated state, at the flight altitude
                np.testing.assert_array_equal(sim.body_position(), [*sim.x, 1.0])
    err = np.linalg.norm(np.array(got) - ref, axis=1)
    assert err.max() < 1e-3, f"max position error {err.max():.3e} m over 100 s"
    assert err.max() < 1e-6  # what the default 10 RK4 substeps actually achieve (about 1e-8 m)
    if spec is ROTATION:
        assert Box.from_bounds([[-8, 8], [-8, 8]]).contains(ref[-1])


def test_velocity_field_matches_dynamics():
    dyn = ControlAffineDynamics.case_study()
    field = compile_velocity_field(dyn)
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, u = rng.uniform(-8, 8, 2), rng.uniform(-5, 5, 2)
        np.testing.assert_allclose(field(x, u), dyn.velocity(x, u), rtol=1e-13, atol=1e-13)


def test_rk4_is_exact_for_single_integrator_and_validates_substeps():
    field = compile_velocity_field(ControlAffineDynamics.from_spec("single_integrator_2d", 2))
    np.testing.assert_allclose(rk4_integrate(field, [1.0, 2.0], [0.5, -1.0], 0.05, 3), [1.025, 1.95], atol=1e-15)
    with pytest.raises(ValueError):
        rk4_integrate(field, [0.0, 0.0], [0.0, 0.0], 0.05, 0)
    assert kinematic_substeps(0.05) == 10 and kinematic_substeps(0.001) == 1


def test_same_commands_give_bit_identical_trajectories():
    dyn = ControlAffineDynamics.case_study()
    rng = np.random.default_rng(3)
    commands = rng.uniform(-5, 5, (200, 2))
    runs = []
    for _ in range(2):
        with SimCore(dyn, (-6.5, -6.5), DT) as sim:
            runs.append([tuple(sim.step(u)) for u in commands])
    assert runs[0] == runs[1]


def test_core_rejects_bad_arguments():
    dyn = ControlAffineDynamics.case_study()
    with pytest.raises(ConfigError):
        SimCore(dyn, (0, 0), DT, tracking="teleport")
    with pytest.raises(ShapeError):
        SimCore(dyn, (0, 0, 0), DT)
    with SimCore(dyn, (0, 0), DT) as sim, pytest.raises(ShapeError):
        sim.step([1.0, 2.0, 3.0])


def test_command_filter_clips_counts_and_rejects():
    filt = CommandFilter(Box.from_bounds([[-5, 5], [-2, 3]]))
    d = filt.apply([1.0, 2.0])
    assert not d.clipped and not d.rejected and d.u.tolist() == [1.0, 2.0]
    d = filt.apply([7.0, -9.0])
    assert d.clipped and d.u.tolist() == [5.0, -2.0] and filt.clipped_count == 1
    d = filt.apply([math.nan, 0.0])
    assert d.rejected and d.u.tolist() == [5.0, -2.0] and filt.rejected_count == 1  # last valid kept
    d = filt.apply([0.0, math.inf])
    assert d.rejected and filt.rejected_count == 2
    d = filt.apply([1.0])
    assert d.rejected and "shape" in d.reason
    d = filt.apply([5.0, 3.0])  # on the box boundary: not clipped
    assert not d.clipped and filt.clipped_count == 1
    assert CommandFilter(Box.from_bounds([[-1, 1]])).reject("x").u.tolist() == [0.0]  # initial: hover


def test_workspace_monitor_reports_exit_and_reentry_once():
    mon = WorkspaceMonitor(Box.from_bounds([[-8, 8], [-8, 8]]))
    assert mon.update([8.0, 0.0]) is None            # closed box: the boundary is inside
    assert mon.update([8.0 + 1e-9, 0.0]) == "left"
    assert mon.update([9.0, 0.0]) is None
    assert mon.update([7.0, 0.0]) == "reentered"
    assert mon.update([0.0, -8.5]) == "left" and mon.exits == 2


def test_urdf_quadrotor_is_about_one_kilogram():
    with SimCore(ControlAffineDynamics.case_study(), (0, 0), DT) as sim:
        assert sim.urdf.name == "quadrotor.urdf" and sim.urdf.is_file()
        assert 0.9 <= sim.mass <= 1.1
        lo, hi = sim._pb.getAABB(sim.body, -1, physicsClientId=sim.client)
        assert 0.35 <= hi[0] - lo[0] <= 0.7  # arm 0.2 m + rotor radius on each side


def test_dynamic_mode_velocity_loop_bandwidth_and_altitude_hold():
    dyn = ControlAffineDynamics.from_spec("single_integrator_2d", 2)
    with SimCore(dyn, (0.0, 0.0), DT, altitude=1.5, tracking="dynamic") as sim:
        v = []
        for _ in range(60):
            sim.step([2.0, -1.0])
            v.append(sim.velocity)
            assert abs(sim.body_position()[2] - 1.5) < 1e-2
        v = np.array(v)
        t = np.arange(1, 61) * DT
        # first-order step response with time constant 1 / K_v
        expected = np.outer(1.0 - np.exp(-VELOCITY_BANDWIDTH_RAD_S * t), [2.0, -1.0])
        assert np.abs(v - expected).max() < 0.05
        np.testing.assert_allclose(v[-1], [2.0, -1.0], atol=1e-3)
        # steady state: the position lags the ideal ramp by v / K_v
        lag = np.array([2.0, -1.0]) / VELOCITY_BANDWIDTH_RAD_S
        np.testing.assert_allclose(sim.x, np.array([2.0, -1.0]) * t[-1] - lag, atol=0.02)
    assert ALTITUDE_OMEGA_RAD_S > VELOCITY_BANDWIDTH_RAD_S / 2


def test_dynamic_mode_tracks_the_case_study_flow_and_is_deterministic():
    dyn = ControlAffineDynamics.case_study()
    x0, u = (0.0, 0.0), (3.0, -3.0)  # received velocity about (-1.5, -1.5) m/s
    runs = []
    for _ in range(2):
        with SimCore(dyn, x0, DT, tracking="dynamic") as sim:
            runs.append([tuple(sim.step(u)) for _ in range(100)])
    assert runs[0] == runs[1]
    ref = reference(dyn, x0, u, 5.0)[-1]
    # starting from rest, the body lags the flow by about |v| / K_v (0.27 m here), not more
    v0 = np.linalg.norm(dyn.velocity(np.array(x0), np.array(u)))
    lag = np.linalg.norm(np.array(runs[0][-1]) - ref)
    assert 0.5 * v0 / VELOCITY_BANDWIDTH_RAD_S < lag < 1.5 * v0 / VELOCITY_BANDWIDTH_RAD_S
