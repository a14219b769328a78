"""The simulator's stepping state machine without ROS and without sleeping (docs/ARCHITECTURE.md §3)."""

import numpy as np
import pytest

from blind_planner.cores.sim_stepper import (
    IGNORED_NEWER,
    IGNORED_NOT_STARTED,
    IGNORED_OLDER,
    STARTUP_LOG_PERIOD_S,
    ApplyCommand,
    Finish,
    IgnoreCommand,
    PublishStep,
    SimStepper,
    Started,
    StoreCommand,
    Waiting,
)

P = 50_000_000   # ns
DT = P * 1e-9


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def lockstep(final_step: int = 10, **kw) -> tuple[SimStepper, FakeClock]:
    clock = FakeClock()
    kw.setdefault("startup_settle_s", 0.5)
    return SimStepper(P, final_step, 2, lockstep=True, clock=clock, **kw), clock


def real_time(final_step: int = 1000, rtf: float = 1.0, **kw) -> tuple[SimStepper, FakeClock]:
    clock = FakeClock()
    return SimStepper(P, final_step, 2, lockstep=False, real_time_factor=rtf, clock=clock, **kw), clock


def kinds(actions) -> list[type]:
    return [type(a) for a in actions]


def u(*v) -> np.ndarray:
    return np.array(v, dtype=float)


def test_startup_waits_for_peers_then_settles():
    st, clock = lockstep(min_pose_subscribers=2)
    assert kinds(st.check_startup(0, 0)) == [Waiting]                 # reported at once, then throttled
    clock.t += 1.0
    assert st.check_startup(1, 1) == []                               # one pose subscriber of the two
    clock.t += STARTUP_LOG_PERIOD_S
    (w,) = st.check_startup(2, 0)                                     # no cmd_vel publisher yet
    assert isinstance(w, Waiting) and (w.pose_subscribers, w.cmd_publishers) == (2, 0)
    assert w.waited_s == pytest.approx(1.0 + STARTUP_LOG_PERIOD_S)
    assert st.check_startup(2, 1) == [] and not st.started            # ready: settling starts now
    clock.t += 0.3
    assert st.check_startup(2, 1) == []
    clock.t += 0.1
    assert st.check_startup(1, 1) == []                               # a peer vanished: the settle restarts
    clock.t += 0.1
    assert st.check_startup(2, 1) == []
    clock.t += 0.49
    assert st.check_startup(2, 1) == []
    clock.t += 0.01
    actions = st.check_startup(2, 1)
    assert actions == [Started(2, 1), PublishStep(0, 0, False)] and st.started
    assert st.check_startup(2, 1) == []                               # once


def test_real_time_start_needs_a_controller_to_arm_step_0():
    st, clock = real_time(startup_settle_s=0.0)
    assert kinds(st.check_startup(1, 0)) == [Waiting]                 # no cmd_vel publisher: not started
    assert kinds(st.check_startup(1, 1)) == [Started, PublishStep]


def test_commands_before_start_are_ignored():
    st, _ = lockstep()
    called = []
    (a,) = st.on_command(0, lambda: called.append(1) or u(0, 0))
    assert a == IgnoreCommand(0, IGNORED_NOT_STARTED, 0) and not called and st.k == 0


def test_lockstep_waits_for_the_command_of_the_current_step():
    st, clock = lockstep()
    st.start()
    for _ in range(5):                                                # no command: no step, however long
        clock.t += 0.1
        assert st.on_wall_time() == []
    assert st.k == 0
    actions = st.on_command(0, u(1, 2))
    assert kinds(actions) == [ApplyCommand, PublishStep]
    apply, publish = actions
    assert (apply.k, apply.stamp_ns, apply.integrate, apply.stale) == (0, 0, True, False)
    np.testing.assert_array_equal(apply.u, [1, 2])
    assert publish == PublishStep(1, P, False) and st.k == 1 and st.t_ns == P


def test_stale_and_future_stamps_are_dropped_and_counted():
    st, _ = lockstep()
    st.start()
    st.on_command(0, u(0, 0))
    st.on_command(P, u(0, 0))                                         # now at step 2
    checked = []

    def command():
        checked.append(1)
        return u(1, 1)

    assert st.on_command(P, command) == [IgnoreCommand(P, IGNORED_OLDER, 2 * P)]        # a duplicate
    assert st.on_command(0, command) == [IgnoreCommand(0, IGNORED_OLDER, 2 * P)]
    assert st.on_command(3 * P, command) == [IgnoreCommand(3 * P, IGNORED_NEWER, 2 * P)]  # from the future
    assert checked == [] and st.k == 2                                # never checked, never applied
    assert (st.older_count, st.newer_count) == (2, 1)
    assert kinds(st.on_command(2 * P, command)) == [ApplyCommand, PublishStep] and checked == [1]


def test_resend_after_the_resend_period_and_not_before():
    st, clock = lockstep(resend_period_s=1.0)
    st.start()
    clock.t += 0.99
    assert st.on_wall_time() == []
    clock.t += 0.01
    assert st.on_wall_time() == [PublishStep(0, 0, True)] and st.resend_count == 1
    clock.t += 0.5
    assert st.on_wall_time() == []                                    # the resend restarted the wait
    clock.t += 0.5
    assert st.on_wall_time() == [PublishStep(0, 0, True)] and st.resend_count == 2
    clock.t += 0.7
    st.on_command(0, u(0, 0))                                         # publishing step 1 restarts it too
    clock.t += 0.7
    assert st.on_wall_time() == []
    clock.t += 0.3
    assert st.on_wall_time() == [PublishStep(1, P, True)] and st.resend_count == 3


def test_lockstep_finishes_at_the_final_step_without_integrating_it():
    st, clock = lockstep(final_step=2)
    st.start()
    assert kinds(st.on_command(0, u(0, 0))) == [ApplyCommand, PublishStep]
    assert kinds(st.on_command(P, u(0, 0))) == [ApplyCommand, PublishStep]
    actions = st.on_command(2 * P, u(3, 3))
    assert kinds(actions) == [ApplyCommand, Finish]
    assert actions[0].integrate is False and actions[1] == Finish(2, 2 * P)
    assert st.finished and st.k == 2
    assert st.on_command(2 * P, u(0, 0)) == [IgnoreCommand(2 * P, IGNORED_OLDER, 2 * P)]   # after the end
    clock.t += 10.0
    assert st.on_wall_time() == []                                    # no resend after the end


def armed(st: SimStepper, clock) -> float:
    """Start a real-time stepper and answer step 0 (arming it); returns the wall time of arming."""
    st.start()
    assert kinds(st.on_command(0, u(0, 0))) == [ApplyCommand, PublishStep] and st.k == 1
    return clock.t


def test_real_time_arms_on_the_first_command_resending_step_0_until_then():
    st, clock = real_time()
    t0 = clock.t
    assert st.start() == [PublishStep(0, 0, False)]
    clock.t = t0 + 0.5
    assert st.on_wall_time() == [] and st.k == 0                      # no wall-clock steps before arming
    clock.t = t0 + 1.0
    assert st.on_wall_time() == [PublishStep(0, 0, True)]             # step 0 resent, nothing integrated
    assert st.on_command(P, u(1, 1)) == [IgnoreCommand(P, IGNORED_NEWER, 0)]
    actions = st.on_command(0, u(2, 2))                               # armed: step 0 applied, step 1 out
    assert kinds(actions) == [ApplyCommand, PublishStep] and actions[0].u.tolist() == [2.0, 2.0]
    assert st.armed and st.deadline_misses == 0
    clock.t += DT
    (a, _) = st.on_wall_time()                                        # the grid starts at arming
    assert a.k == 1 and a.u.tolist() == [2.0, 2.0] and st.deadline_misses == 1   # step 1's command late


def test_real_time_ticks_at_the_period():
    for rtf, expected in ((1.0, 21), (2.0, 41), (0.5, 11)):
        st, clock = real_time(rtf=rtf)
        t0 = armed(st, clock)
        assert st.wall_period_s == pytest.approx(DT / rtf)
        step_times = []
        for i in range(1, 1001):                                      # poll every ms for one wall second
            clock.t = t0 + i * 1e-3
            if any(isinstance(a, ApplyCommand) for a in st.on_wall_time()):
                step_times.append(clock.t)
        assert st.k == expected == len(step_times) + 1                   # + step 0, applied at arming
        assert np.allclose(np.diff(step_times), DT / rtf, atol=1.5e-3)
        assert step_times[0] <= t0 + DT / rtf + 1e-9 and step_times[0] >= t0 + DT / rtf / 2 - 1e-9


def test_real_time_a_late_caller_skips_missed_steps():
    st, clock = real_time()
    t0 = armed(st, clock)
    clock.t = t0 + DT
    assert kinds(st.on_wall_time()) == [ApplyCommand, PublishStep]
    clock.t = t0 + 4.2 * DT                                           # three ticks late
    assert kinds(st.on_wall_time()) == [ApplyCommand, PublishStep] and st.k == 3   # one step, not three
    assert st.on_wall_time() == []
    clock.t = t0 + 5 * DT
    assert kinds(st.on_wall_time()) == [ApplyCommand, PublishStep] and st.k == 4   # back on the grid


def test_real_time_applies_the_newest_fresh_command_else_zero():
    st, clock = real_time(command_timeout_s=0.1)                      # two steps
    t0 = armed(st, clock)                                             # step 0 applied; step 1 current

    def tick(i: int) -> ApplyCommand:
        clock.t = t0 + i * DT
        return next(a for a in st.on_wall_time() if isinstance(a, ApplyCommand))

    assert st.on_command(P, u(1, 1)) == [StoreCommand(P)]             # for step 1, the current one
    assert st.on_command(2 * P, u(9, 9)) == [IgnoreCommand(2 * P, IGNORED_NEWER, P)]
    assert st.on_command(0, u(7, 7)) == [IgnoreCommand(0, IGNORED_OLDER, P)]   # not newer than the latest
    a = tick(1)
    assert a.k == 1 and not a.stale and a.u.tolist() == [1.0, 1.0] and st.deadline_misses == 0   # on time
    a = tick(2)                                                       # t = 2P, latest stamped P: 1 step old
    assert not a.stale and a.u.tolist() == [1.0, 1.0] and st.deadline_misses == 1   # reused: a miss
    a = tick(3)                                                       # 2 steps = command_timeout_s: still fresh
    assert not a.stale and st.deadline_misses == 2
    a = tick(4)                                                       # 3 steps old: stale
    assert a.stale and a.u.tolist() == [0.0, 0.0] and st.stale_count == 1
    assert st.deadline_misses == 3


def test_real_time_finishes_when_it_publishes_the_final_step():
    st, clock = real_time(final_step=2)
    t0 = armed(st, clock)                                             # step 0 applied, step 1 published
    clock.t = t0 + DT
    actions = st.on_wall_time()
    assert kinds(actions) == [ApplyCommand, PublishStep, Finish]
    assert actions[1] == PublishStep(2, 2 * P, False) and actions[2] == Finish(2, 2 * P) and st.finished
    clock.t = t0 + 3 * DT
    assert st.on_wall_time() == []


def test_a_zero_length_run_finishes_on_its_first_command():
    st, _ = lockstep(final_step=0)
    assert st.start() == [PublishStep(0, 0, False)]
    assert kinds(st.on_command(0, u(0, 0))) == [ApplyCommand, Finish]


def test_configuration_is_checked():
    with pytest.raises(ValueError, match="period_ns"):
        SimStepper(0, 10, 2)
    with pytest.raises(ValueError, match="real_time_factor"):
        SimStepper(P, 10, 2, lockstep=False, real_time_factor=0.0)
