"""The simulator's stepping state machine, without ROS (docs/ARCHITECTURE.md §3 and §5).

Which step the simulator is at, and when it moves on, is decided here; integrating the dynamics
(:class:`~blind_planner.cores.sim.SimCore`) and publishing are the caller's. The ``quadrotor_sim``
node and the in-process loop (:mod:`blind_planner.run.in_process`) both drive a
:class:`SimStepper`, so the two paths step by the same rules:

* **start-up**: before step 0, wait for a ``ground_truth/pose`` subscriber (``min_pose_subscribers``)
  and a ``cmd_vel`` publisher, then ``startup_settle_s`` more wall seconds;
* **lockstep**: after publishing step k, wait for the command stamped exactly t_k (older stamps are
  dropped, newer ones are errors), apply it and publish step k+1; with no command for
  ``resend_period_s`` wall seconds, publish step k again;
* **real time** (``real_time_factor > 0``): step 0 is armed as in lockstep (published, resent every
  ``resend_period_s``, until the command stamped 0 arrives: the control chain is up, so the robot
  does not drift away while the nodes finish starting); from then on step every
  ``dt / real_time_factor`` wall seconds, never wait; apply the newest command at most
  ``command_timeout_s`` sim seconds older than t_k, else the zero command; a step whose applied
  command is not the one stamped t_k is a *deadline miss*;
* **finishing**: stop at step ``final_step`` (its command is echoed but not integrated).

Events go in (:meth:`SimStepper.check_startup`, :meth:`SimStepper.on_command`,
:meth:`SimStepper.on_wall_time`); actions come out, to be performed in order. Wall time is read
from the injected ``clock`` (seconds, monotonic), so all of it is testable without sleeping.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

#: Wall seconds between two start-up "waiting for peers" reports.
STARTUP_LOG_PERIOD_S = 3.0


@dataclass(frozen=True)
class PublishStep:
    """Publish step k (``/clock``, ``ground_truth/pose``, ``ground_truth/odom`` at t_k)."""

    k: int
    stamp_ns: int
    resend: bool = False     #: a repeat of step k: no command came within resend_period_s


@dataclass(frozen=True)
class ApplyCommand:
    """Echo ``u`` on ``applied_cmd`` stamped t_k and, when ``integrate``, integrate [t_k, t_{k+1})."""

    k: int
    stamp_ns: int
    u: np.ndarray
    integrate: bool          #: False at the final step: echoed, not integrated
    stale: bool = False      #: real time: no fresh command, the zero command is applied


@dataclass(frozen=True)
class Finish:
    """``final_step`` reached: stop stepping."""

    k: int
    stamp_ns: int


@dataclass(frozen=True)
class IgnoreCommand:
    """A command that is not used; ``reason`` is one of the ``IGNORED_*`` constants."""

    stamp_ns: int
    reason: str
    current_ns: int          #: t_k when it arrived


@dataclass(frozen=True)
class StoreCommand:
    """Real time: the command is now the newest one (applied at the next wall tick, if fresh)."""

    stamp_ns: int


@dataclass(frozen=True)
class Started:
    """The peers are present (and settled): step 0 follows."""

    pose_subscribers: int
    cmd_publishers: int


@dataclass(frozen=True)
class Waiting:
    """Still waiting for peers (reported at most every :data:`STARTUP_LOG_PERIOD_S`)."""

    pose_subscribers: int
    cmd_publishers: int
    waited_s: float


SimAction = PublishStep | ApplyCommand | Finish | IgnoreCommand | StoreCommand | Started | Waiting

IGNORED_NOT_STARTED = "not_started"   #: before step 0 was published
IGNORED_NEWER = "newer"               #: stamped after t_k: a controller must answer the step it was given
IGNORED_OLDER = "older"               #: lockstep: for an earlier step (or after the end); real time: not newer


class SimStepper:
    """Stepping state machine of the simulator; see the module docstring.

    ``period_ns`` step period, ``final_step`` the last step (``Scenario.max_steps``), ``m`` input
    dimension (for the zero command), ``lockstep`` False selects real time at ``real_time_factor``.
    ``command_timeout_s`` (sim seconds), ``resend_period_s`` and ``startup_settle_s`` (wall seconds)
    as the simulator parameters of docs/ARCHITECTURE.md §3. ``clock()`` returns wall seconds.
    """

    def __init__(self, period_ns: int, final_step: int, m: int, *, lockstep: bool = True,
                 real_time_factor: float = 0.0, command_timeout_s: float = 0.5, resend_period_s: float = 1.0,
                 startup_settle_s: float = 0.5, min_pose_subscribers: int = 1,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if period_ns <= 0:
            raise ValueError(f"SimStepper: period_ns must be positive, got {period_ns}")
        if not lockstep and not real_time_factor > 0:
            raise ValueError(f"SimStepper: real time needs real_time_factor > 0, got {real_time_factor}")
        self.period_ns = int(period_ns)
        self.final_step = int(final_step)
        self.m = int(m)
        self.lockstep = bool(lockstep)
        self.real_time_factor = float(real_time_factor)
        self.timeout_ns = int(round(command_timeout_s * 1e9))
        self.resend_period_s = float(resend_period_s)
        self.startup_settle_s = float(startup_settle_s)
        self.min_pose_subscribers = max(1, int(min_pose_subscribers))
        self.clock = clock

        self.k = 0
        self.started = False
        self.finished = False
        self.stale_count = 0       #: real time: steps that applied the zero command
        #: real time: steps whose applied command was not the one stamped t_k (late or missing): the
        #: controller missed the period's deadline (docs/ARCHITECTURE.md §3 "Real time")
        self.deadline_misses = 0
        self.resend_count = 0      #: lockstep: repeats of a step
        self.older_count = 0       #: commands dropped as older (or, in real time, not newer)
        self.newer_count = 0       #: commands stamped after the current step
        self.latest_cmd: tuple[int, np.ndarray] | None = None   #: real time: (stamp_ns, command)
        #: real time: step 0's command has come (before, step 0 is resent and nothing is integrated)
        self.armed = False
        self._last_publish = 0.0
        self._next_tick = math.inf
        self._startup_t0 = clock()
        self._startup_reported = -math.inf
        self._ready_since: float | None = None

    # -- read-only views ------------------------------------------------------------------------
    @property
    def t_ns(self) -> int:
        """Stamp of the current step, ``k * period_ns``."""
        return self.k * self.period_ns

    @property
    def wall_period_s(self) -> float:
        """Real time: wall seconds between two steps, ``dt / real_time_factor`` (lockstep: inf)."""
        return self.period_ns * 1e-9 / self.real_time_factor if not self.lockstep else math.inf

    # -- events ---------------------------------------------------------------------------------
    def check_startup(self, pose_subscribers: int, cmd_publishers: int) -> list[SimAction]:
        """Peer counts (polled by the caller): ``[Started, PublishStep(0)]`` once ready and settled."""
        if self.started:
            return []
        # real time too: step 0 is armed by a command, so a controller must be there to answer it
        ready = pose_subscribers >= self.min_pose_subscribers and cmd_publishers >= 1
        now = self.clock()
        if ready and self._ready_since is None:
            self._ready_since = now
        elif not ready:
            self._ready_since = None
        if ready and now - self._ready_since < self.startup_settle_s:
            return []   # peers just appeared: let discovery of their other endpoints finish
        if not ready:
            if now - self._startup_reported >= STARTUP_LOG_PERIOD_S:
                self._startup_reported = now
                return [Waiting(pose_subscribers, cmd_publishers, now - self._startup_t0)]
            return []
        return [Started(pose_subscribers, cmd_publishers), *self.start()]

    def start(self) -> list[SimAction]:
        """Start now, without a readiness check (the in-process loop has no peers to wait for)."""
        if self.started:
            return []
        self.started = True
        return [self._publish(resend=False)]   # real time too: step 0 waits for its command (armed)

    def on_command(self, stamp_ns: int, command: np.ndarray | Callable[[], np.ndarray]) -> list[SimAction]:
        """A command stamped ``stamp_ns`` arrived.

        ``command`` is the checked (clipped...) command, or a callable returning it, called only
        when the command is used (so that a dropped one is not checked or counted by the caller's
        filter). Lockstep: the command for t_k gives ``[ApplyCommand, PublishStep(k+1)]`` (or
        ``[ApplyCommand, Finish]`` at the final step). Real time: ``[StoreCommand]``.
        """
        if not self.started:
            return [IgnoreCommand(stamp_ns, IGNORED_NOT_STARTED, self.t_ns)]
        t = self.t_ns
        if stamp_ns > t:
            self.newer_count += 1
            return [IgnoreCommand(stamp_ns, IGNORED_NEWER, t)]
        if self.lockstep or not self.armed:
            if stamp_ns < t or self.finished:
                self.older_count += 1
                return [IgnoreCommand(stamp_ns, IGNORED_OLDER, t)]
            if not self.lockstep:   # real time: step 0 answered, the wall-clock grid starts now
                self.armed = True
                self._next_tick = self.clock() + self.wall_period_s
                self.latest_cmd = (stamp_ns, _value(command))
                return self._apply(self.latest_cmd[1], stale=False)
            return self._apply(_value(command), stale=False)
        if self.latest_cmd is not None and stamp_ns <= self.latest_cmd[0]:
            self.older_count += 1
            return [IgnoreCommand(stamp_ns, IGNORED_OLDER, t)]
        self.latest_cmd = (stamp_ns, _value(command))
        return [StoreCommand(stamp_ns)]

    def on_wall_time(self) -> list[SimAction]:
        """Wall time passed (the caller polls). Lockstep: resend step k when its command is
        ``resend_period_s`` overdue. Real time: take a step when one is due.

        Real-time steps are due on a fixed grid ``start + j * wall_period_s``, at most one per call;
        a call up to half a period early counts (so a periodic caller whose phase differs slightly
        from the grid never misses one), and steps missed by a late caller are skipped, not caught up.
        """
        if not self.started or self.finished:
            return []
        now = self.clock()
        if self.lockstep or not self.armed:
            if now - self._last_publish >= self.resend_period_s:
                self.resend_count += 1
                return [self._publish(resend=True)]
            return []
        period = self.wall_period_s
        if now < self._next_tick - 0.5 * period:
            return []
        self._next_tick += period
        if self._next_tick < now:   # more than a period late: skip the missed ticks
            self._next_tick += math.ceil((now - self._next_tick) / period) * period
        t = self.t_ns
        if self.latest_cmd is None or self.latest_cmd[0] != t:
            self.deadline_misses += 1
        if self.latest_cmd is not None and t - self.latest_cmd[0] <= self.timeout_ns:
            return self._apply(self.latest_cmd[1], stale=False)
        self.stale_count += 1
        return self._apply(np.zeros(self.m), stale=True)

    # -- transitions ----------------------------------------------------------------------------
    def _publish(self, resend: bool) -> PublishStep:
        self._last_publish = self.clock()
        return PublishStep(self.k, self.t_ns, resend)

    def _finish(self) -> Finish:
        self.finished = True
        return Finish(self.k, self.t_ns)

    def _apply(self, u: np.ndarray, stale: bool) -> list[SimAction]:
        """Apply ``u`` at step k: the final step ends the run, any other moves on to k+1."""
        k, t = self.k, self.t_ns
        if k >= self.final_step:
            return [ApplyCommand(k, t, u, integrate=False, stale=stale), self._finish()]
        self.k += 1
        actions: list[SimAction] = [ApplyCommand(k, t, u, integrate=True, stale=stale), self._publish(resend=False)]
        if not self.lockstep and self.k >= self.final_step:
            actions.append(self._finish())
        return actions


def _value(command: np.ndarray | Callable[[], np.ndarray]) -> np.ndarray:
    return command() if callable(command) else command
