"""`identification` node: per-tile affine identification, reachability and blind-tile risk.

Wraps :class:`blind_planner.cores.identification.IdentificationCore`. Step k is processed once it
has gate tick k, pose k (when the tick says observed) and, in lockstep, ``cmd_vel`` k-1 (the
command whose effect pose k shows). It then publishes the abstraction on
``blind_planner/abstraction`` (latched, versioned JSON, only when it changed) and its own tick
``blind_planner/identification_tick`` ``{stamp_ns, observed, abstraction_version, excitation_u,
tile}`` that the planner and controller wait for.
"""

from __future__ import annotations

from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.node import Node
from std_msgs.msg import String

from blind_planner.cores.identification import STATUS_EVENTS, IdentificationCore
from blind_planner.cores.lockstep import StepJoiner
from blind_planner.nodes.common import DOCUMENT_QOS, STEP_QOS, run_node, subscribe_goal
from blind_planner.nodes.lockstep import StepNode
from blind_planner.topics import ABSTRACTION, CMD_VEL, GATE_TICK, GOAL_POSE, IDENTIFICATION_TICK, POSE
from msg_adapters import encode_identification_tick, encode_json, pose_to_state, twist_to_input
from msg_adapters.errors import MessageError

NODE_NAME = "identification"


class Identification(StepNode, Node):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.init_step_node()
        self.declare_parameter("lockstep", bool(self.scenario["sim.lockstep"]) and
                               float(self.scenario["sim.real_time_factor"]) == 0.0)
        self.lockstep = bool(self.get_parameter("lockstep").value)
        self.core = IdentificationCore(self.scenario)
        # step k: gate tick k, pose k if observed, and cmd_vel k-1 (waited for in lockstep only)
        self.joiner = StepJoiner(self.dt_ns, ("gate",), previous_input=True, wait_for_previous=self.lockstep,
                                 pose_in_tick=True)
        self.abstraction_pub = self.create_publisher(String, ABSTRACTION, DOCUMENT_QOS)
        self.tick_pub = self.create_publisher(String, IDENTIFICATION_TICK, STEP_QOS)
        self.create_subscription(String, GATE_TICK, self._on_tick, STEP_QOS)
        self.create_subscription(PoseStamped, POSE, self.on_pose, STEP_QOS)
        self.create_subscription(TwistStamped, CMD_VEL, self._on_cmd, STEP_QOS)
        subscribe_goal(self, self._on_goal)
        self.get_logger().info(f"{len(self.core.builder.partition)} tiles, "
                               f"{len(self.core.builder.partition.blind_ids())} blind; lockstep={self.lockstep}")

    # -- inputs ---------------------------------------------------------------------------------
    def _on_tick(self, msg: String) -> None:
        self.feed_tick("gate", self.decode_tick(msg, GATE_TICK, ("observed",)), self.tick_pub)

    def _on_goal(self, msg: PoseStamped) -> None:
        """A goal: refine toward it from the step its stamp names (the planner reports rejections)."""
        try:
            goal, stamp = pose_to_state(msg, self.n, topic=GOAL_POSE)
        except MessageError as exc:
            self.get_logger().info(f"ignored goal: {exc}")
            return
        reason, scheduled = self.core.request_goal(goal, stamp)
        if reason is not None:
            self.get_logger().info(f"ignored goal {goal.tolist()}: {reason}")
        elif not scheduled.duplicate:
            self.get_logger().info(f"goal {goal.tolist()}: the partition is refined toward it from the first "
                                   f"step with a pose at t >= {scheduled.effective_ns / 1e9:g} s")

    def _on_cmd(self, msg: TwistStamped) -> None:
        try:
            u, stamp = twist_to_input(msg, self.m, topic=CMD_VEL)
        except MessageError as exc:
            self.reject(CMD_VEL, "a bad command", exc)
            return
        self.joiner.add_input(stamp, u)
        self._advance()

    # -- the step -------------------------------------------------------------------------------
    def _advance(self) -> None:
        for step in self.joiner.ready():
            stamp, observed = step.stamp, step.observed
            out = self.core.step(stamp, step.pose, step.previous)
            if out.abstraction is not None:
                self.abstraction_pub.publish(encode_json("blind_planner/abstraction", out.abstraction.to_dict()))
            version = self.core.abstraction.version if self.core.abstraction is not None else 0
            tick = encode_identification_tick(NODE_NAME, stamp, observed, version, out.excitation_u, out.tile,
                                              step.pose)
            self.tick_pub.publish(tick)
            for e in out.events:
                if e.get("event") in STATUS_EVENTS:
                    self.publish_status("ok", stamp_ns=stamp, **e)
            self.joiner.finish(step, [tick])


def main(args=None) -> int:
    return run_node(Identification, args)


if __name__ == "__main__":
    raise SystemExit(main())
