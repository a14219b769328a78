"""`quadrotor_sim` node: owns sim time, integrates the true dynamics from ``cmd_vel``, publishes the truth.

The stepping rules (start-up, lockstep, resend, real time, finishing) are the ROS-free
:class:`blind_planner.cores.sim_stepper.SimStepper`, which the in-process loop drives too; this node
feeds it peer counts, commands and wall-clock ticks and performs the actions it returns.

Lockstep protocol, sim side (docs/ARCHITECTURE.md §3 "Time protocol (lockstep)"): for step k (sim time
``t_k = k * period_ns``) publish ``/clock`` = t_k, ``ground_truth/pose`` and ``ground_truth/odom``
stamped t_k, then wait for ``cmd_vel`` stamped exactly t_k; older stamps are dropped (debug log), newer
ones are errors (logged, ignored). The command is clipped to the input box (counted, throttled
warning) or, if not finite/decodable, replaced by the last valid command (logged, counted); it is
echoed on ``blind_planner/applied_cmd`` stamped t_k and held over [t_k, t_{k+1}). With no command
after ``resend_period_s`` wall seconds the step-k outputs are republished (downstream dedupes by
stamp). Before step 0 the node waits for a ``ground_truth/pose`` subscriber and a ``cmd_vel``
publisher, then ``startup_settle_s`` (default 0.5 s wall) more so that discovery of the peers' other
endpoints (``/clock``, ``applied_cmd`` readers...) completes before the first, volatile, step-0 messages.

Real-time mode (``real_time_factor`` > 0): steps on a steady wall timer of ``dt / real_time_factor``
and never waits; it applies the newest command whose stamp is at most ``command_timeout_s`` sim
seconds older than t_k, otherwise the zero command (``u = 0``, "no commanded velocity"; under the
case-study dynamics the drift f(x), about -4.5 m/s per axis, still moves the vehicle). At start-up
it waits only for a ``ground_truth/pose`` subscriber: a missing controller is what the stale-command
fallback is for.

Either mode stops stepping at the first step with ``t_k >= sim.max_sim_time`` (status event
``max_sim_time``). Leaving the workspace logs an error and publishes a status with event
``left_workspace`` (level error); the sim keeps going, the run's monitor decides.
"""

from __future__ import annotations

import math
import time

import numpy as np
from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import String

from blind_planner.cores.sim import TRACKING_MODES, CommandFilter, SimCore, WorkspaceMonitor
from blind_planner.cores.sim_stepper import (
    IGNORED_NEWER,
    IGNORED_OLDER,
    ApplyCommand,
    Finish,
    IgnoreCommand,
    PublishStep,
    SimAction,
    SimStepper,
    Started,
    Waiting,
)
from blind_planner.errors import ConfigError
from blind_planner.nodes.common import RECORD_QOS, STEP_QOS, load_scenario_parameter, run_node
from blind_planner.topics import APPLIED_CMD, CLOCK, CMD_VEL, GROUND_TRUTH_ODOM, GROUND_TRUTH_POSE, STATUS
from msg_adapters import (
    encode_json,
    input_to_twist,
    ns_to_clock,
    stamp_to_ns,
    state_to_odometry,
    state_to_pose,
    twist_to_input,
)
from msg_adapters.errors import MessageError

NODE_NAME = "quadrotor_sim"
#: Minimum wall seconds between two throttled warnings of the same kind.
WARN_THROTTLE_S = 5.0
#: Minimum wall seconds between two routine status messages (events are sent at once).
STATUS_PERIOD_S = 1.0


class QuadrotorSim(Node):
    """PyBullet quadrotor driven by the true dynamics; see the module docstring for the protocol."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.scenario = load_scenario_parameter(self)
        s = self.scenario
        p = self._read_parameters()
        self.lockstep_mode = p["real_time_factor"] == 0.0
        if not p["lockstep"] and self.lockstep_mode:
            raise ConfigError("real_time_factor", "lockstep is false, so real_time_factor must be > 0 "
                                                  "(the real-time speed-up); got 0")
        if p["lockstep"] and not self.lockstep_mode:
            self.get_logger().warning(f"real_time_factor = {p['real_time_factor']} > 0 selects real-time mode; "
                                      "the lockstep parameter is ignored")
        self.params = p
        self.period_ns = int(round(1e9 / p["rate_hz"]))
        self.dt = self.period_ns * 1e-9
        self.final_step = s.max_steps   # the time limit's one rule (Scenario.max_steps)
        self.core = SimCore(s.dynamics(), s.start, self.dt, altitude=float(s["sim.altitude"]),
                            tracking=p["tracking"], gui=p["gui"])
        self.rng = np.random.default_rng(p["seed"])  # reserved: the simulator has no random element yet
        self.commands = CommandFilter(s.input_box)
        self.workspace = WorkspaceMonitor(s.workspace)
        self.m = s.m

        self.stepper = SimStepper(self.period_ns, self.final_step, self.m, lockstep=self.lockstep_mode,
                                  real_time_factor=p["real_time_factor"], command_timeout_s=p["command_timeout_s"],
                                  resend_period_s=p["resend_period_s"], startup_settle_s=p["startup_settle_s"],
                                  min_pose_subscribers=int(p["min_pose_subscribers"]), clock=time.monotonic)
        self._last_warn: dict[str, float] = {}
        self._status_dirty = True
        self._last_status_wall = -math.inf

        self.clock_pub = self.create_publisher(ClockMsg, CLOCK, STEP_QOS)
        self.pose_pub = self.create_publisher(PoseStamped, GROUND_TRUTH_POSE, STEP_QOS)
        self.odom_pub = self.create_publisher(Odometry, GROUND_TRUTH_ODOM, STEP_QOS)
        self.applied_pub = self.create_publisher(TwistStamped, APPLIED_CMD, RECORD_QOS)   # kept for a late monitor
        self.status_pub = self.create_publisher(String, STATUS, RECORD_QOS)
        self.cmd_sub = self.create_subscription(TwistStamped, CMD_VEL, self._on_cmd, STEP_QOS)

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._steady = steady
        self.startup_timer = self.create_timer(0.05, self._startup_check, clock=steady)
        self.resend_timer = None
        if self.lockstep_mode:
            self.resend_timer = self.create_timer(min(0.1, p["resend_period_s"] / 4.0), self._wall_tick,
                                                  clock=steady, autostart=False)
        self.step_timer = None
        self.status_timer = self.create_timer(STATUS_PERIOD_S / 2.0, self._status_tick, clock=steady)
        mode = "lockstep" if self.lockstep_mode else f"real-time x{p['real_time_factor']:g}"
        self.get_logger().info(
            f"{mode}, dt = {self.dt:g} s, tracking = {p['tracking']}, start = {s.start.tolist()}, "
            f"final step {self.final_step} (t = {self.final_step * self.dt:g} s), seed = {p['seed']}")

    # -- parameters ----------------------------------------------------------------------------
    def _read_parameters(self) -> dict:
        s = self.scenario
        defaults = {"rate_hz": float(s["control.rate_hz"]), "lockstep": bool(s["sim.lockstep"]),
                    "real_time_factor": float(s["sim.real_time_factor"]), "tracking": str(s["sim.tracking"]),
                    "seed": int(s["sim.seed"]), "command_timeout_s": float(s["sim.command_timeout_s"]),
                    "gui": bool(s["sim.gui"]), "resend_period_s": 1.0, "startup_settle_s": 0.5,
                    "min_pose_subscribers": 1}
        p = {}
        for name, default in defaults.items():
            self.declare_parameter(name, default)
            p[name] = self.get_parameter(name).value
        for name in ("rate_hz", "command_timeout_s", "resend_period_s", "startup_settle_s"):
            value = p[name]
            positive = name != "startup_settle_s"
            finite = isinstance(value, (int, float)) and math.isfinite(value)
            if not finite or value < 0 or (positive and value == 0):
                raise ConfigError(name, f"must be a {'positive' if positive else 'non-negative'} number, got {value!r}")
            p[name] = float(value)
        rtf = p["real_time_factor"]
        if not isinstance(rtf, (int, float)) or not math.isfinite(rtf) or rtf < 0:
            raise ConfigError("real_time_factor", f"must be a non-negative number, got {rtf!r}")
        p["real_time_factor"] = float(rtf)
        if p["tracking"] not in TRACKING_MODES:
            raise ConfigError("tracking", f"must be one of {list(TRACKING_MODES)}, got {p['tracking']!r}")
        return p

    # -- helpers -------------------------------------------------------------------------------
    def t_ns(self, k: int | None = None) -> int:
        return (self.stepper.k if k is None else k) * self.period_ns

    def _warn_throttled(self, kind: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(kind, -math.inf) >= WARN_THROTTLE_S:
            self._last_warn[kind] = now
            self.get_logger().warning(text)

    def _publish_step(self) -> None:
        """Publish /clock, ground_truth/pose and ground_truth/odom for the current step."""
        t = self.t_ns()
        self.clock_pub.publish(ns_to_clock(t))
        x = self.core.x
        z = self.core.altitude_now()
        pose = state_to_pose(x, t, "map", z)
        self.pose_pub.publish(pose)
        self.odom_pub.publish(state_to_odometry(x, self.core.velocity, t, "map", z))

    def _check_command(self, msg: TwistStamped) -> np.ndarray:
        """Decode, validate and clip one command; returns the command to apply (m,)."""
        try:
            u, _ = twist_to_input(msg, self.m, topic=CMD_VEL)
            decision = self.commands.apply(u)
        except MessageError as exc:
            decision = self.commands.reject(str(exc))
        if decision.rejected:
            self.get_logger().error(f"rejected command stamped {stamp_to_ns(msg.header.stamp)} ns: {decision.reason}; "
                                    f"keeping the last valid command {decision.u.tolist()} "
                                    f"({self.commands.rejected_count} rejected so far)")
        elif decision.clipped:
            self._warn_throttled("clip", f"{decision.reason}; {self.commands.clipped_count} command(s) clipped "
                                         "so far")
        self._status_dirty = True
        return decision.u

    # -- the stepper's actions --------------------------------------------------------------------
    def _perform(self, actions: list[SimAction]) -> None:
        """Carry out the stepper's actions, in order (StoreCommand needs nothing)."""
        for a in actions:
            if isinstance(a, PublishStep):
                if a.resend:
                    self.get_logger().info(f"no command for step {a.k} (t = {a.stamp_ns} ns) after "
                                           f"{self.params['resend_period_s']:g} s: republishing it "
                                           f"({self.stepper.resend_count} resend(s) so far)")
                self._publish_step()
                self._status_dirty = True
            elif isinstance(a, ApplyCommand):
                self._apply(a)
            elif isinstance(a, Finish):
                self._finish(a)
            elif isinstance(a, IgnoreCommand):
                self._log_ignored(a)
            elif isinstance(a, Started):
                self.startup_timer.cancel()
                self.get_logger().info(f"peers present ({a.pose_subscribers} pose subscriber(s), "
                                       f"{a.cmd_publishers} command publisher(s)); publishing step 0")
            elif isinstance(a, Waiting):
                need = (f"a {GROUND_TRUTH_POSE} subscriber (have {a.pose_subscribers}) and a {CMD_VEL} "
                        f"publisher (have {a.cmd_publishers})")
                self.get_logger().info(f"waiting for {need}; {a.waited_s:.0f} s so far")

    def _apply(self, a: ApplyCommand) -> None:
        """Echo the applied command for step k and, unless it is the last step, integrate [t_k, t_{k+1})."""
        if a.stale:
            latest = self.stepper.latest_cmd
            age = "none received" if latest is None else f"newest is {(a.stamp_ns - latest[0]) * 1e-9:.3f} s old"
            self._warn_throttled("stale", f"no command within command_timeout_s = "
                                          f"{self.params['command_timeout_s']:g} s ({age}): applying the zero "
                                          f"command; {self.stepper.stale_count} stale step(s)")
        self.applied_pub.publish(input_to_twist(a.u, a.stamp_ns))
        if not a.integrate:
            return
        x = self.core.step(a.u)
        t = (a.k + 1) * self.dt
        event = self.workspace.update(x)
        if event == "left":
            self.get_logger().error(f"left the workspace at t = {t:.3f} s, x = {x.tolist()}")
            self._publish_status(event="left_workspace")
        elif event == "reentered":
            self.get_logger().info(f"re-entered the workspace at t = {t:.3f} s, x = {x.tolist()}")
            self._publish_status(event="reentered_workspace")

    def _finish(self, a: Finish) -> None:
        for timer in (self.resend_timer, self.step_timer):
            if timer is not None:
                timer.cancel()
        self.get_logger().info(f"sim.max_sim_time reached at step {a.k} (t = {a.k * self.dt:g} s); "
                               "stopped stepping")
        self._publish_status(event="max_sim_time")

    def _log_ignored(self, a: IgnoreCommand) -> None:
        if a.reason == IGNORED_NEWER:
            self._status_dirty = True
            self.get_logger().error(f"command stamped {a.stamp_ns} ns is newer than the current step t_k = "
                                    f"{a.current_ns} ns: ignored (a controller must answer the step it was given)")
        elif a.reason == IGNORED_OLDER and self.lockstep_mode:
            self.get_logger().debug(f"command stamped {a.stamp_ns} ns is for an earlier step "
                                    f"(t_k = {a.current_ns} ns): dropped")
        elif a.reason == IGNORED_OLDER:
            self.get_logger().debug(f"command stamped {a.stamp_ns} ns is not newer than the latest one: dropped")
        else:
            self.get_logger().debug(f"command stamped {a.stamp_ns} ns before step 0 was published: ignored")

    # -- events ----------------------------------------------------------------------------------
    def _startup_check(self) -> None:
        actions = self.stepper.check_startup(self.pose_pub.get_subscription_count(),
                                             self.cmd_sub.get_publisher_count())
        self._perform(actions)
        if not any(isinstance(a, Started) for a in actions):
            return
        self._publish_status()
        if self.lockstep_mode:
            self.resend_timer.reset()
        else:
            self.step_timer = self.create_timer(self.stepper.wall_period_s, self._wall_tick, clock=self._steady)

    def _on_cmd(self, msg: TwistStamped) -> None:
        self._perform(self.stepper.on_command(stamp_to_ns(msg.header.stamp), lambda: self._check_command(msg)))

    def _wall_tick(self) -> None:
        """Lockstep: the resend check; real time: the step timer."""
        self._perform(self.stepper.on_wall_time())

    # -- status ----------------------------------------------------------------------------------
    def status_payload(self) -> dict:
        st = self.stepper
        if not self.workspace.inside:
            level, message = "error", "outside the workspace"
        elif self.commands.rejected_count or st.newer_count or st.stale_count or self.commands.clipped_count:
            level, message = "warn", "running; some commands were clipped, rejected, stale or out of step"
        else:
            level, message = "ok", "running"
        if not st.started:
            message = "waiting for peers"
        elif st.finished:
            message = "max_sim_time reached; stopped stepping"
        return {"node": NODE_NAME, "level": level, "message": message,
                "mode": "lockstep" if self.lockstep_mode else "real_time", "step": st.k,
                "stamp_ns": st.t_ns, "sim_time_s": st.k * self.dt, "x": self.core.x.tolist(),
                "clipped": self.commands.clipped_count, "rejected": self.commands.rejected_count,
                "stale": st.stale_count, "deadline_misses": st.deadline_misses,
                "resends": st.resend_count, "ignored_older": st.older_count,
                "ignored_newer": st.newer_count, "inside_workspace": self.workspace.inside,
                "workspace_exits": self.workspace.exits, "finished": st.finished}

    def _publish_status(self, event: str | None = None) -> None:
        data = self.status_payload()
        if event is not None:
            data["event"] = event
            if event == "left_workspace":
                data["level"], data["message"] = "error", "left the workspace"
        self.status_pub.publish(encode_json("blind_planner/status", data))
        self._status_dirty = False
        self._last_status_wall = time.monotonic()

    def _status_tick(self) -> None:
        if self._status_dirty and time.monotonic() - self._last_status_wall >= STATUS_PERIOD_S:
            self._publish_status()

    def destroy_node(self) -> None:
        self.core.close()
        super().destroy_node()


def main(args=None) -> int:
    return run_node(QuadrotorSim, args)


if __name__ == "__main__":
    raise SystemExit(main())
