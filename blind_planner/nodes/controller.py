"""`controller` node: publishes ``cmd_vel`` each control step (modes in controller_core).

Lockstep: step k runs once it has the planner's tick k, the identification tick k (observed flag and
the excitation request), pose k when observed, and the abstraction and policy versions those ticks
name. Real time (``sim.real_time_factor`` > 0, docs/ARCHITECTURE.md §3 "Real time"): the controller
never waits for the identification → planner chain; each period (begun by ``/clock`` = t_k) is
commanded as soon as the gate's tick k is in and, while identifying or in a tile the abstraction
has no model for, the identification's tick k, or at the latest ``control.realtime_wait_fraction``
of the wall period after it began, from the newest abstraction and policy it has
(:mod:`blind_planner.cores.realtime`).

Either way it publishes ``cmd_vel`` (TwistStamped, stamp t_k), its per-step state on
``blind_planner/controller_state`` and events (mode changes, sight lost/regained, unintended
transitions, the blind watchdog) on ``blind_planner/status``, and every second, when it changed, an
``event: latency`` status with the per-period latency (p50, p99, max) and the period counters.
"""

from __future__ import annotations

import time

import numpy as np
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import String

from blind_planner.abstraction.document import Policy
from blind_planner.cores.controller import ControllerCore, status_level
from blind_planner.cores.lockstep import StepJoiner
from blind_planner.cores.realtime import PeriodAssembler
from blind_planner.models.affine import AffineModel
from blind_planner.nodes.common import LATCHED_QOS, RECORD_QOS, STEP_QOS, run_node
from blind_planner.nodes.lockstep import StepNode
from blind_planner.topics import (
    ABSTRACTION,
    CLOCK,
    CMD_VEL,
    CONTROLLER_STATE,
    GATE_TICK,
    IDENTIFICATION_TICK,
    PLANNER_TICK,
    POLICY,
    POSE,
)
from msg_adapters import clock_to_ns, encode_controller_state, input_to_twist

NODE_NAME = "controller"


class Controller(StepNode, Node):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.init_step_node()
        self.core = ControllerCore(self.scenario)
        # step k: both ticks k, pose k if observed, and the abstraction and policy versions they name
        # (real time: only the documents are kept here, the periods are the assembler's)
        self.joiner = StepJoiner(self.dt_ns, ("identification", "planner"), observed_from="identification",
                                 pose_in_tick=True,
                                 documents={"abstraction": ("identification", "abstraction_version"),
                                            "policy": ("planner", "policy_version")})
        self.cmd_pub = self.create_publisher(TwistStamped, CMD_VEL, STEP_QOS)
        self.state_pub = self.create_publisher(String, CONTROLLER_STATE, RECORD_QOS)
        self.create_subscription(String, ABSTRACTION, self.on_abstraction, LATCHED_QOS)
        self.create_subscription(String, POLICY, self._on_policy, LATCHED_QOS)
        self.periods: PeriodAssembler | None = None
        self._last_cmd: tuple[int, TwistStamped] | None = None
        if self.lockstep:
            self.create_subscription(String, IDENTIFICATION_TICK, self._on_ident_tick, STEP_QOS)
            self.create_subscription(String, PLANNER_TICK, self._on_plan_tick, STEP_QOS)
            self.create_subscription(PoseStamped, POSE, self.on_pose, STEP_QOS)
        else:
            wall_period_s = self.dt_ns * 1e-9 / self.real_time_factor
            wait_s = float(self.scenario["control.realtime_wait_fraction"]) * wall_period_s
            self.periods = PeriodAssembler(self.dt_ns, wait_s)
            self.latency = self.periods.latency
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self.deadline_timer = self.create_timer(wait_s, self._on_deadline, clock=steady, autostart=False)
            self.create_subscription(ClockMsg, CLOCK, self._on_clock, STEP_QOS)
            self.create_subscription(String, GATE_TICK, self._on_gate_tick_rt, STEP_QOS)
            self.create_subscription(String, IDENTIFICATION_TICK, self._on_ident_tick_rt, STEP_QOS)
            self.get_logger().info(f"real time x{self.real_time_factor:g}: each period waits at most "
                                   f"{wait_s * 1e3:.1f} ms for its ticks")

    # -- lockstep -------------------------------------------------------------------------------
    def _on_ident_tick(self, msg: String) -> None:
        # a repeat is answered once, on the planner tick that follows it
        self.feed_tick("identification", self.decode_tick(msg, IDENTIFICATION_TICK,
                                                          ("observed", "abstraction_version", "excitation_u")))

    def _on_plan_tick(self, msg: String) -> None:
        self.feed_tick("planner", self.decode_tick(msg, PLANNER_TICK, ("policy_version",)), self.cmd_pub)

    def _on_policy(self, msg: String) -> None:
        # (real time: no ticks reach the joiner, so _advance finds no step; the document is kept)
        if self.decode_versioned(msg, "blind_planner/policy", POLICY, Policy, "policy"):
            self._advance()

    def _advance(self) -> None:
        for step in self.joiner.ready():
            t0 = time.monotonic()
            exc_u = step.ticks["identification"].get("excitation_u")
            cmd = self._command(step.stamp, step.pose, step.documents["abstraction"], step.documents["policy"],
                                None if exc_u is None else np.asarray(exc_u, float))
            self.latency.add(time.monotonic() - t0)
            self.joiner.finish(step, [cmd])

    # -- real time ------------------------------------------------------------------------------
    def _on_clock(self, msg: ClockMsg) -> None:
        stamp = clock_to_ns(msg)
        if self.periods.begin(stamp):
            self.deadline_timer.reset()
        else:
            self._answer_resend(stamp)

    def _answer_resend(self, stamp: int) -> None:
        """The simulator resends step 0 until it has its command (arming): send it again."""
        if self._last_cmd is not None and self._last_cmd[0] == stamp:
            self.cmd_pub.publish(self._last_cmd[1])

    def _on_gate_tick_rt(self, msg: String) -> None:
        tick = self.decode_tick(msg, GATE_TICK, ("observed",))
        if tick is None:
            return
        stamp = int(tick["stamp_ns"])
        if self.periods.begin(stamp):
            self.deadline_timer.reset()
        self.periods.add_gate_tick(stamp, tick["observed"], tick.get("pose"))
        self._command_due()

    def _on_ident_tick_rt(self, msg: String) -> None:
        tick = self.decode_tick(msg, IDENTIFICATION_TICK, ("excitation_u",))
        if tick is None:
            return
        model = None
        if tick.get("tile_model") is not None:
            try:
                model = AffineModel.from_dict(tick["tile_model"])
                if model.A.shape != (self.n, self.n) or model.B.shape != (self.n, self.m) or not all(
                        np.all(np.isfinite(v)) for v in (model.A, model.B, model.c, model.x_ref)):
                    raise ValueError(f"A {model.A.shape}, B {model.B.shape} or non-finite entries")
            except (KeyError, TypeError, ValueError, AttributeError) as exc:
                self.reject(IDENTIFICATION_TICK, "a tick with a bad tile_model", exc)
                model = None
        self.periods.add_identification_tick(int(tick["stamp_ns"]), tick["excitation_u"], model)
        self._command_due()

    def _on_deadline(self) -> None:
        self.deadline_timer.cancel()
        self._command_due()

    def _command_due(self) -> None:
        """Command the current period if it is complete or its deadline passed (newest documents)."""
        period = self.periods.due(self._needs_identification)
        if period is None:
            return
        self.deadline_timer.cancel()
        _, abstraction = self.joiner.latest_document("abstraction")
        _, policy = self.joiner.latest_document("policy")
        self._command(period.stamp, period.pose, abstraction, policy, period.excitation_u, period.tile_model)
        self.periods.done(period)

    def _needs_identification(self, pose) -> bool:
        """Real time: wait for the identification's tick while it identifies, or when pose k lies in an
        observed tile the newest abstraction has no model for (an identification may start there)."""
        if self.periods.identifying:
            return True
        if pose is None:
            return False
        _, abstraction = self.joiner.latest_document("abstraction")
        tile = abstraction.locate(pose) if abstraction is not None else None
        info = abstraction.tiles.get(tile) if tile is not None else None
        return info is None or (not info.blind and info.model is None)

    # -- both -----------------------------------------------------------------------------------
    def _command(self, stamp: int, pose, abstraction, policy, excitation_u, tile_model=None) -> TwistStamped:
        """Run the core for step ``stamp`` and publish the command, the state and the events."""
        out = self.core.step(stamp, pose, abstraction, policy, excitation_u, tile_model)
        cmd = input_to_twist(out.u, stamp)
        self.cmd_pub.publish(cmd)
        self._last_cmd = (stamp, cmd)
        self.state_pub.publish(encode_controller_state(NODE_NAME, stamp, out.mode.value, out.tile, out.tile_blind))
        for e in out.events:
            self.publish_status(status_level(e), stamp_ns=stamp, mode=out.mode.value, **e)
        return cmd

    def latency_payload(self) -> dict:
        """Per-period latency with the real-time period counters (skipped, forced)."""
        counters = self.periods.counters() if self.periods is not None else {**self.latency.summary(),
                                                                              "skipped": 0, "forced": 0}
        return {**counters, "real_time": not self.lockstep}


def main(args=None) -> int:
    return run_node(Controller, args)


if __name__ == "__main__":
    raise SystemExit(main())
