"""quadrotor_sim node: dynamics vs the ODE reference, lockstep clock, bad commands, workspace exit,
resend and start-up wait, determinism under CPU load, real-time mode."""

import contextlib
import math
import time

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry
from node_process import (  # noqa: F401  (pytest fixtures)
    RosHarness,
    ScriptedController,
    cpu_hogs,
    node_processes,
    ros_harness,
    write_node_params,
)
from rosgraph_msgs.msg import Clock
from scipy.integrate import solve_ivp
from std_msgs.msg import String

from blind_planner.cores.sim import VELOCITY_BANDWIDTH_RAD_S
from blind_planner.models.true_dynamics import ControlAffineDynamics
from blind_planner.nodes.common import STATUS_QOS
from blind_planner.scenario.config import Scenario
from blind_planner.topics import APPLIED_CMD, GROUND_TRUTH_ODOM, STATUS
from msg_adapters import decode_json, input_to_twist, pose_to_state, stamp_to_ns, twist_to_input

SIM = "blind_planner.nodes.quadrotor_sim"
PERIOD_NS = 50_000_000
DT = PERIOD_NS * 1e-9
CASE = ControlAffineDynamics.case_study()

pytestmark = [pytest.mark.ros]


def scenario(start=(0.5, -0.5), max_sim_time=10.0, **sim) -> dict:
    return {"workspace": [[-8, 8], [-8, 8]], "input_bounds": [[-5, 5], [-5, 5]], "dynamics": "case_study",
            "start": list(start), "target": [6.5, 6.5], "control": {"rate_hz": 20.0},
            "sim": {"max_sim_time": max_sim_time, **sim}}


def sim_params(tmp_path, raw: dict, **extra):
    return write_node_params(raw, tmp_path / "params", {"quadrotor_sim": extra})["quadrotor_sim"]


def step_reference(x, u, dyn=CASE) -> np.ndarray:
    sol = solve_ivp(lambda t, y: dyn.velocity(y, np.asarray(u, float)), (0.0, DT), np.asarray(x, float),
                    method="DOP853", rtol=1e-12, atol=1e-13)
    return sol.y[:, -1]


def statuses(msgs) -> list[dict]:
    return [d for d in (decode_json(m, "blind_planner/status") for m in msgs) if d["node"] == "quadrotor_sim"]


def applied_by_stamp(msgs) -> dict[int, tuple]:
    out = {}
    for m in msgs:
        u, stamp = twist_to_input(m, 2)
        out.setdefault(stamp, tuple(u.tolist()))
    return out


def run_lockstep(harness, policy, final_step: int, timeout: float = 60.0) -> tuple[ScriptedController, float]:
    """Drive the sim with ``policy`` until step ``final_step`` is in; returns (controller, steps per second)."""
    ctl = ScriptedController(harness, policy)
    assert harness.spin_until(lambda: 0 in ctl.poses, 30), "no step 0 from the simulator"
    t0 = time.monotonic()
    assert harness.spin_until(lambda: ctl.last_stamp >= final_step * PERIOD_NS, timeout), \
        f"stuck at stamp {ctl.last_stamp}"
    return ctl, final_step / (time.monotonic() - t0)


def wobble(stamp: int, x) -> tuple:
    t = stamp * 1e-9
    return 4.5 + 0.5 * math.sin(t), -4.5 + 0.5 * math.cos(t)


@pytest.mark.timeout(120)
def test_commands_follow_the_dynamics_and_clock_steps_one_period(node_processes, ros_harness, tmp_path):  # noqa: F811
    K = 200
    node_processes(SIM, sim_params(tmp_path, scenario(max_sim_time=K * DT)))
    h = ros_harness
    clocks = h.record("/clock", Clock)
    applied = h.record(APPLIED_CMD, TwistStamped)
    odom = h.record(GROUND_TRUTH_ODOM, Odometry)
    status = h.record(STATUS, String, STATUS_QOS)
    ctl, _ = run_lockstep(h, wobble, K)
    assert h.spin_until(lambda: any(s.get("event") == "max_sim_time" for s in statuses(status)), 10)
    h.spin_for(0.3)

    stamps = list(ctl.poses)
    assert stamps == [k * PERIOD_NS for k in range(K + 1)]       # every step once, in order, none past the end
    cmds = applied_by_stamp(applied)
    assert sorted(cmds) == stamps                                 # the final step's command is echoed too
    xs = np.array([ctl.poses[s] for s in stamps])
    np.testing.assert_array_equal(xs[0], [0.5, -0.5])
    for k in range(K):
        assert cmds[stamps[k]] == pytest.approx(wobble(stamps[k], None), abs=1e-15)
        np.testing.assert_allclose(xs[k + 1], step_reference(xs[k], cmds[stamps[k]]), rtol=0, atol=1e-9)
    # odometry at step k+1 carries the velocity received over step k, f(x_k) + g(x_k) u_k
    twists = {stamp_to_ns(o.header.stamp): (o.twist.twist.linear.x, o.twist.twist.linear.y) for o in odom}
    assert sorted(twists) == stamps
    for k in range(K):
        np.testing.assert_allclose(twists[stamps[k + 1]], CASE.velocity(xs[k], np.array(cmds[stamps[k]])),
                                   atol=1e-12)
    # chained reference from the start: no drift of the integration error either
    x = np.array([0.5, -0.5])
    for k in range(K):
        x = step_reference(x, cmds[stamps[k]])
    assert np.linalg.norm(x - xs[-1]) < 1e-6

    values = [stamp_to_ns(c.clock) for c in clocks]
    assert values == sorted(values)                               # never goes back
    distinct = sorted(set(values))
    assert distinct == stamps                                     # one period per step, no step skipped
    assert set(np.diff(distinct)) == {PERIOD_NS}
    final = statuses(status)[-1]
    assert final["event"] == "max_sim_time" and final["finished"] and final["step"] == K
    assert final["clipped"] == 0 and final["rejected"] == 0 and final["level"] == "ok"


@pytest.mark.timeout(120)
def test_final_step_is_the_scenarios_max_steps(node_processes, ros_harness, tmp_path):  # noqa: F811
    """max_sim_time not a multiple of the period: the node stops at Scenario.max_steps, the first step at
    or after the limit, like the in-process loop and the run tracker (test_closed_loop)."""
    raw = scenario(max_sim_time=2.4 * DT)
    final_step = Scenario.from_dict(raw).max_steps
    assert final_step == 3
    node_processes(SIM, sim_params(tmp_path, raw))
    h = ros_harness
    status = h.record(STATUS, String, STATUS_QOS)
    ctl, _ = run_lockstep(h, wobble, final_step)
    assert h.spin_until(lambda: any(s.get("event") == "max_sim_time" for s in statuses(status)), 10)
    h.spin_for(0.3)
    assert list(ctl.poses) == [k * PERIOD_NS for k in range(final_step + 1)]
    assert statuses(status)[-1]["step"] == final_step


def nasty(stamp: int, x) -> tuple:
    k = stamp // PERIOD_NS
    if k % 10 == 3:
        return math.nan, 1.0
    if k % 10 == 6:
        return (9.0, -7.5) if k % 20 == 6 else (9.0, math.inf)   # clipped / rejected
    return 4.0, -4.0


@pytest.mark.timeout(120)
def test_startup_resend_bad_commands_and_leaving_the_workspace(node_processes, ros_harness, tmp_path):  # noqa: F811
    K = 60
    sim = node_processes(SIM, sim_params(tmp_path, scenario(start=(-6.5, -6.5), max_sim_time=K * DT),
                                         resend_period_s=0.3))
    h = ros_harness
    clocks = h.record("/clock", Clock)
    applied = h.record(APPLIED_CMD, TwistStamped)
    status = h.record(STATUS, String, STATUS_QOS)
    early_poses = h.record("ground_truth/pose", PoseStamped)
    # start-up: with a pose subscriber but no cmd_vel publisher, nothing is stepped
    assert sim.wait_for_output("waiting for", 20), sim.output()
    assert h.wait_matched(["ground_truth/pose"], 20)
    h.spin_for(1.0)
    assert clocks == [] and early_poses == []
    # a controller that stays silent at first: step 0 gets re-sent every resend_period_s
    ctl = ScriptedController(h, nasty, answer=False)
    assert h.spin_until(lambda: 0 in ctl.poses, 20)
    assert h.spin_until(lambda: sum(stamp_to_ns(c.clock) == 0 for c in clocks) >= 3, 5)
    assert not applied
    # a command from the future is an error and is ignored
    ctl.pub.publish(input_to_twist([0.0, 0.0], 10 * PERIOD_NS))
    assert sim.wait_for_output("is newer than the current step", 10)
    ctl.answer = True
    assert h.spin_until(lambda: ctl.last_stamp >= K * PERIOD_NS, 30)
    assert h.spin_until(lambda: any(s.get("event") == "max_sim_time" for s in statuses(status)), 10)
    h.spin_for(0.3)

    cmds = applied_by_stamp(applied)
    stamps = sorted(ctl.poses)
    assert sorted(cmds) == stamps == [k * PERIOD_NS for k in range(K + 1)]
    last_valid = (0.0, 0.0)
    for s in stamps:
        raw = ctl.commands[s]
        if not all(math.isfinite(v) for v in raw):
            assert cmds[s] == last_valid                           # rejected: the last valid command is kept
        else:
            assert cmds[s] == tuple(float(np.clip(v, -5, 5)) for v in raw)
            last_valid = cmds[s]
    for k in range(K):                                             # the applied command is what moved it
        np.testing.assert_allclose(ctl.poses[stamps[k + 1]], step_reference(ctl.poses[stamps[k]], cmds[stamps[k]]),
                                   atol=1e-9)
    n_clipped = sum(1 for s in stamps if all(math.isfinite(v) for v in ctl.commands[s])
                    and any(abs(v) > 5 for v in ctl.commands[s]))
    n_rejected = sum(1 for s in stamps if not all(math.isfinite(v) for v in ctl.commands[s]))
    assert n_clipped == 3 and n_rejected == 9
    final = statuses(status)[-1]
    assert final["clipped"] == n_clipped and final["rejected"] == n_rejected
    assert final["ignored_newer"] == 1 and final["resends"] >= 2
    left = [s for s in statuses(status) if s.get("event") == "left_workspace"]
    assert len(left) == 1 and left[0]["level"] == "error"
    exit_step = next(k for k, s in enumerate(stamps) if not all(abs(v) <= 8 for v in ctl.poses[s]))
    assert left[0]["step"] == exit_step
    out = sim.output()
    assert "left the workspace" in out and "clipped so far" in out and "rejected command" in out


def circle_tracker(stamp: int, x) -> tuple:
    """Pose feedback to a moving point on a circle: any bit of difference in x changes the command."""
    t = stamp * 1e-9
    ref = np.array([3.0 * math.cos(0.3 * t), 3.0 * math.sin(0.3 * t)])
    drift = CASE.f(np.asarray(x)) * np.array([1.0, -1.0])  # roughly cancels f through g ~ diag(1, -1)
    u = 1.5 * (ref - np.asarray(x)) * np.array([1.0, -1.0]) - drift
    return tuple(np.clip(u, -5.0, 5.0).tolist())


@pytest.mark.timeout(180)
def test_lockstep_run_is_bit_identical_under_cpu_load(node_processes, tmp_path, capsys):  # noqa: F811
    K = 300
    params = sim_params(tmp_path, scenario(start=(3.0, 0.0), max_sim_time=K * DT))
    trajectories, rates = [], []
    for loaded in (False, True):
        with RosHarness(f"det_{int(loaded)}") as h, cpu_hogs(2) if loaded else contextlib.nullcontext():
            sim = node_processes(SIM, params)
            applied = h.record(APPLIED_CMD, TwistStamped)
            ctl, rate = run_lockstep(h, circle_tracker, K, timeout=120)
            h.spin_until(lambda a=applied: len(applied_by_stamp(a)) >= K + 1, 10)
            sim.stop()
            trajectories.append(([ctl.poses[s] for s in sorted(ctl.poses)], applied_by_stamp(applied)))
            rates.append(rate)
    (poses_a, cmds_a), (poses_b, cmds_b) = trajectories
    assert len(poses_a) == K + 1
    assert poses_a == poses_b                                         # exact float equality, every step
    assert cmds_a == cmds_b
    assert max(abs(v) for p in poses_a for v in p) < 8.0              # stayed in the workspace
    with capsys.disabled():
        print(f"\nlockstep steps/s with a scripted in-process controller: idle {rates[0]:.0f}, "
              f"2 CPU hogs {rates[1]:.0f}")


@pytest.mark.timeout(90)
def test_real_time_mode_wall_speed_and_zero_command_fallback(node_processes, ros_harness, tmp_path):  # noqa: F811
    node_processes(SIM, sim_params(tmp_path, scenario(lockstep=False, real_time_factor=1.0)))
    h = ros_harness
    arrivals: list[tuple[float, int]] = []
    h.node.create_subscription(Clock, "/clock", lambda m: arrivals.append((time.monotonic(), stamp_to_ns(m.clock))),
                               10)
    poses = h.record("ground_truth/pose", PoseStamped)
    applied = h.record(APPLIED_CMD, TwistStamped)
    status = h.record(STATUS, String, STATUS_QOS)
    # step 0 arms the flight: a controller answers it, then falls silent
    arming = ScriptedController(h, lambda stamp, x: (0.0, 0.0))
    assert h.spin_until(lambda: 0 in arming.commands, 30), "real-time sim did not publish step 0"
    arming.answer = False
    assert h.spin_until(lambda: any(s > PERIOD_NS for _, s in arrivals), 10), "not armed by the step-0 command"
    h.spin_for(3.5)
    flying = [(w, s) for w, s in arrivals if s > 0]
    wall, sim_t = np.array(flying[10:], dtype=float).T   # skip the first steps (discovery jitter)
    ratio = np.polyfit(wall - wall[0], (sim_t - sim_t[0]) * 1e-9, 1)[0]
    assert 0.8 < ratio < 1.15, f"sim/wall speed {ratio:.3f}"
    assert [s for _, s in flying] == sorted({s for _, s in flying})   # one clock per step, no waiting/resend
    assert set(np.diff([s for _, s in flying])) == {PERIOD_NS}
    # controller silent: every step applied u = 0 (or its zero commands) and the drift moved the vehicle
    assert applied and all(twist_to_input(m, 2)[0].tolist() == [0.0, 0.0] for m in applied)
    states = {stamp_to_ns(p.header.stamp): pose_to_state(p, 2)[0] for p in poses}
    ks = sorted(states)[:20]
    for a, b in zip(ks, ks[1:]):
        np.testing.assert_allclose(states[b], step_reference(states[a], [0.0, 0.0]), atol=1e-9)
    assert states[ks[-1]][0] < states[ks[0]][0] - 1.0   # about -4.5 m/s
    assert h.spin_until(lambda: any(s["stale"] > 10 for s in statuses(status)), 3)
    assert statuses(status)[-1]["mode"] == "real_time"
    # a controller that shows up late: its fresh commands are applied from then on
    ScriptedController(h, lambda stamp, x: (1.0, 1.0))

    def late_commands_applied() -> bool:
        tail = [twist_to_input(m, 2)[0].tolist() for m in applied[-10:]]
        return all(u == [1.0, 1.0] for u in tail)

    assert h.spin_until(late_commands_applied, 10)


@pytest.mark.timeout(60)
def test_dynamic_tracking_mode_in_the_node(node_processes, ros_harness, tmp_path):  # noqa: F811
    K = 60
    node_processes(SIM, sim_params(tmp_path, scenario(start=(0.0, 0.0), max_sim_time=K * DT, tracking="dynamic",
                                                      altitude=2.0)))
    truth = ros_harness.record("ground_truth/pose", PoseStamped)
    ctl, _ = run_lockstep(ros_harness, lambda stamp, x: (3.0, -3.0), K)
    assert all(abs(m.pose.position.z - 2.0) < 1e-2 for m in truth)   # altitude held
    sol = solve_ivp(lambda t, y: CASE.velocity(y, np.array([3.0, -3.0])), (0.0, K * DT), [0.0, 0.0],
                    rtol=1e-10, atol=1e-12)
    lag = np.linalg.norm(np.array(ctl.poses[K * PERIOD_NS]) - sol.y[:, -1])
    v0 = np.linalg.norm(CASE.velocity(np.zeros(2), np.array([3.0, -3.0])))
    assert 0.5 * v0 / VELOCITY_BANDWIDTH_RAD_S < lag < 1.5 * v0 / VELOCITY_BANDWIDTH_RAD_S  # finite bandwidth


@pytest.mark.timeout(60)
def test_config_error_exits_with_code_2(node_processes, tmp_path):  # noqa: F811
    # The scenario validator rejects this combination before any process starts (test_config); here
    # the node's own check is exercised by overriding its parameters directly.
    sim = node_processes(SIM, sim_params(tmp_path, scenario(), lockstep=False, real_time_factor=0.0))
    deadline = time.monotonic() + 30
    while sim.alive() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert sim.returncode == 2
    assert "real_time_factor" in sim.output()
