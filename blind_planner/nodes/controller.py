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
from blind_planner.cores.lockstep import StepJoiner
from blind_planner.nodes.common import LATCHED_QOS, RECORD_QOS, STEP_QOS, run_node
from blind_planner.nodes.lockstep import StepNode
from blind_planner.topics import ABSTRACTION, CMD_VEL, CONTROLLER_STATE, IDENTIFICATION_TICK, PLANNER_TICK, POLICY, POSE
from msg_adapters import encode_controller_state, input_to_twist

NODE_NAME = "controller"


class Controller(StepNode, Node):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.init_step_node()
        self.core = ControllerCore(self.scenario)
        # step k: both ticks k, pose k if observed, and the abstraction and policy versions they name
        self.joiner = StepJoiner(self.dt_ns, ("identification", "planner"), observed_from="identification",
                                 pose_in_tick=True,
                                 documents={"abstraction": ("identification", "abstraction_version"),
                                            "policy": ("planner", "policy_version")})
        self.cmd_pub = self.create_publisher(TwistStamped, CMD_VEL, STEP_QOS)
        self.state_pub = self.create_publisher(String, CONTROLLER_STATE, RECORD_QOS)
        self.create_subscription(String, IDENTIFICATION_TICK, self._on_ident_tick, STEP_QOS)
        self.create_subscription(String, PLANNER_TICK, self._on_plan_tick, STEP_QOS)
        self.create_subscription(PoseStamped, POSE, self.on_pose, STEP_QOS)
        self.create_subscription(String, ABSTRACTION, self.on_abstraction, LATCHED_QOS)
        self.create_subscription(String, POLICY, self._on_policy, LATCHED_QOS)

    def _on_ident_tick(self, msg: String) -> None:
        # a repeat is answered once, on the planner tick that follows it
        self.feed_tick("identification", self.decode_tick(msg, IDENTIFICATION_TICK,
                                                          ("observed", "abstraction_version", "excitation_u")))

    def _on_plan_tick(self, msg: String) -> None:
        self.feed_tick("planner", self.decode_tick(msg, PLANNER_TICK, ("policy_version",)), self.cmd_pub)

    def _on_policy(self, msg: String) -> None:
        if self.decode_versioned(msg, "blind_planner/policy", POLICY, Policy, "policy"):
            self._advance()

    def _advance(self) -> None:
        for step in self.joiner.ready():
            stamp = step.stamp
            abstraction, policy = step.documents["abstraction"], step.documents["policy"]
            exc_u = step.ticks["identification"].get("excitation_u")
            out = self.core.step(stamp, step.pose, abstraction, policy,
                                 None if exc_u is None else np.asarray(exc_u, float))
            cmd = input_to_twist(out.u, stamp)
            self.cmd_pub.publish(cmd)
            self.state_pub.publish(encode_controller_state(NODE_NAME, stamp, out.mode.value, out.tile, out.tile_blind))
            for e in out.events:
                self.publish_status(status_level(e), stamp_ns=stamp, mode=out.mode.value, **e)
            self.joiner.finish(step, [cmd])


def main(args=None) -> int:
    return run_node(Controller, args)


if __name__ == "__main__":
    raise SystemExit(main())
