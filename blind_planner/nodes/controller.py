"""`controller` node: publishes ``cmd_vel`` each control step (modes in controller_core).

Step k runs once it has the planner's tick k, the identification tick k (observed flag and the
excitation request), pose k when observed, and the abstraction and policy versions those ticks
name. It publishes ``cmd_vel`` (TwistStamped, stamp t_k), its per-step state on
``blind_planner/controller_state`` and events (mode changes, sight lost/regained, unintended
transitions, the blind watchdog) on ``blind_planner/status``.
"""

from __future__ import annotations

import numpy as np
from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.node import Node
from std_msgs.msg import String

from blind_planner.abstraction.document import Policy
from blind_planner.cores.controller import ControllerCore, status_level
from blind_planner.nodes.common import LATCHED_QOS, RECORD_QOS, STEP_QOS, run_node
from blind_planner.nodes.lockstep import StampBuffer, StepNode
from blind_planner.topics import ABSTRACTION, CMD_VEL, CONTROLLER_STATE, IDENTIFICATION_TICK, PLANNER_TICK, POLICY, POSE
from msg_adapters import encode_json, input_to_twist

NODE_NAME = "controller"


class Controller(StepNode, Node):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.init_step_node()
        self.core = ControllerCore(self.scenario)
        self.ident_ticks, self.plan_ticks = StampBuffer(), StampBuffer()
        self.policies: dict[int, Policy] = {}
        self.cmd_pub = self.create_publisher(TwistStamped, CMD_VEL, STEP_QOS)
        self.state_pub = self.create_publisher(String, CONTROLLER_STATE, RECORD_QOS)
        self.create_subscription(String, IDENTIFICATION_TICK, self._on_ident_tick, STEP_QOS)
        self.create_subscription(String, PLANNER_TICK, self._on_plan_tick, STEP_QOS)
        self.create_subscription(PoseStamped, POSE, self.on_pose, STEP_QOS)
        self.create_subscription(String, ABSTRACTION, self.on_abstraction, LATCHED_QOS)
        self.create_subscription(String, POLICY, self._on_policy, LATCHED_QOS)

    def _on_ident_tick(self, msg: String) -> None:
        d = self.decode_tick(msg, IDENTIFICATION_TICK, ("observed", "abstraction_version", "excitation_u"))
        if d is not None and int(d["stamp_ns"]) >= self.next_stamp:
            self.ident_ticks.put(int(d["stamp_ns"]), d)
            self._advance()

    def _on_plan_tick(self, msg: String) -> None:
        d = self.decode_tick(msg, PLANNER_TICK, ("policy_version",))
        if d is None or self.resend(int(d["stamp_ns"]), self.cmd_pub):
            return
        self.plan_ticks.put(int(d["stamp_ns"]), d)
        self._advance()

    def _on_policy(self, msg: String) -> None:
        if self.decode_versioned(msg, "blind_planner/policy", POLICY, Policy, self.policies):
            self._advance()

    def _advance(self) -> None:
        while self.next_stamp in self.plan_ticks and self.next_stamp in self.ident_ticks:
            stamp = self.next_stamp
            itick, ptick = self.ident_ticks.get(stamp), self.plan_ticks.get(stamp)
            observed = bool(itick["observed"])
            if observed and stamp not in self.poses:
                return
            av, pv = int(itick["abstraction_version"]), int(ptick["policy_version"])
            if (av and av not in self.abstractions) or (pv and pv not in self.policies):
                return
            abstraction = self.abstractions.get(av)
            policy = self.policies.get(pv)
            exc_u = itick.get("excitation_u")
            x = self.poses.get(stamp) if observed else None
            out = self.core.step(stamp, x, abstraction, policy, None if exc_u is None else np.asarray(exc_u, float))
            cmd = input_to_twist(out.u, stamp)
            self.cmd_pub.publish(cmd)
            self.repeats.put(stamp, [cmd])
            self.state_pub.publish(encode_json("blind_planner/status", {
                "kind": "controller_state", "node": NODE_NAME, "stamp_ns": stamp, "mode": out.mode.value,
                "tile": out.tile, "tile_blind": bool(out.tile_blind)}))
            for e in out.events:
                self.publish_status(status_level(e), stamp_ns=stamp, mode=out.mode.value, **e)
            self.next_stamp = stamp + self.dt_ns
            for buf in (self.ident_ticks, self.plan_ticks, self.poses):
                buf.prune_before(self.next_stamp)


def main(args=None) -> int:
    return run_node(Controller, args)


if __name__ == "__main__":
    raise SystemExit(main())
