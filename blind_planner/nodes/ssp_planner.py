"""`ssp_planner` node: the stochastic transition system and its SSP policy (paper §IV-B/C).

Wraps :class:`blind_planner.cores.planner.PlannerCore`. Step k runs once it has identification tick
k, pose k when observed, and the abstraction version that tick names. It replans on each tile entry
with a pose and on each new abstraction, then publishes the policy
(``blind_planner/policy``, latched JSON), the nominal route (``plan``, nav_msgs/Path through tile
centres and facet midpoints), tile markers, and its tick ``blind_planner/planner_tick``
``{stamp_ns, policy_version}``. A goal on ``goal_pose`` is checked (outside the workspace or in a
blind region: rejected with a logged reason and a status ``event: goal_rejected``, not planned);
an accepted goal (status ``goal_accepted`` with the stamp it holds from) is planned for from the
step its header stamp names (stamp 0 or wall-clock: the next step; see
:mod:`blind_planner.scenario.goals`), and the policy
carries it to the controller. A stamped goal sent ahead of its time keeps a lockstep run
deterministic.

Real time (``sim.real_time_factor`` > 0, docs/ARCHITECTURE.md §3 "Real time"): a step does not wait
for the abstraction version its tick names (the newest one held stands in), the tick goes out at
once, and the replan runs on a worker thread for the newest step
(:class:`~blind_planner.nodes.worker.LatestJobWorker`); the controller takes the new policy at its
next period.
"""

from __future__ import annotations

import threading
import time

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rclpy.node import Node
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from blind_planner.cores.lockstep import StepJoiner
from blind_planner.cores.planner import PlannerCore, status_level
from blind_planner.nodes.common import DOCUMENT_QOS, LATCHED_QOS, STEP_QOS, run_node, subscribe_goal
from blind_planner.nodes.lockstep import StepNode
from blind_planner.nodes.worker import LatestJobWorker
from blind_planner.topics import ABSTRACTION, GOAL_POSE, IDENTIFICATION_TICK, MARKERS, PLAN, PLANNER_TICK, POLICY, POSE
from msg_adapters import encode_json, encode_planner_tick, pose_to_state, route_to_path
from msg_adapters.errors import MessageError
from msg_adapters.markers import abstraction_markers

NODE_NAME = "ssp_planner"


class SspPlanner(StepNode, Node):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.init_step_node()
        self.declare_parameter("lambda", float(self.scenario["risk.lambda"]))
        lam = float(self.get_parameter("lambda").value)
        self.core = PlannerCore(self.scenario, lam=lam)
        # step k: identification tick k, pose k if observed, and the abstraction version it names
        self.joiner = StepJoiner(self.dt_ns, ("identification",), pose_in_tick=True,
                                 documents={"abstraction": ("identification", "abstraction_version")},
                                 wait_for_documents=self.lockstep, skip_lost=not self.lockstep)
        self.last_used_abstraction = 0
        #: real time: replans run on a worker thread (the newest step wins); the lock covers the core
        self.core_lock = threading.Lock()
        self.worker = None if self.lockstep else LatestJobWorker("replan", self._plan)
        self.policy_pub = self.create_publisher(String, POLICY, DOCUMENT_QOS)
        self.plan_pub = self.create_publisher(Path, PLAN, LATCHED_QOS)
        self.marker_pub = self.create_publisher(MarkerArray, MARKERS, LATCHED_QOS)
        self.tick_pub = self.create_publisher(String, PLANNER_TICK, STEP_QOS)
        self.create_subscription(String, IDENTIFICATION_TICK, self._on_tick, STEP_QOS)
        self.create_subscription(PoseStamped, POSE, self.on_pose, STEP_QOS)
        self.create_subscription(String, ABSTRACTION, self.on_abstraction, LATCHED_QOS)
        subscribe_goal(self, self._on_goal)
        for scheduled in self.core.goals.scheduled:   # the scenario's goal changes: the run record has
            self.get_logger().info(f"goal {scheduled.goal.tolist()} scheduled by the scenario from "   # them too
                                   f"t >= {scheduled.effective_ns / 1e9:g} s")
        self.get_logger().info(f"lambda = {lam:g}, cost model {self.scenario['risk.cost_model']}, "
                               f"estimator {self.scenario['risk.estimator']}")

    def _on_goal(self, msg: PoseStamped) -> None:
        try:
            goal, stamp = pose_to_state(msg, self.n, topic=GOAL_POSE)
        except MessageError as exc:
            self.get_logger().error(f"rejected goal: {exc}")
            self.publish_status("warn", event="goal_rejected", reason=str(exc))
            return
        with self.core_lock:
            reason, scheduled = self.core.request_goal(goal, stamp)
        if reason is not None:
            self.get_logger().error(f"rejected goal {goal.tolist()}: {reason}")
            self.publish_status("warn", event="goal_rejected", reason=reason, goal=goal.tolist())
            return
        if scheduled.duplicate:
            self.get_logger().debug(f"goal {goal.tolist()}: already scheduled by the scenario")
            return
        self._report_accepted(scheduled)

    def _report_accepted(self, scheduled) -> None:
        """Log and publish ``goal_accepted`` for a goal queued in the core's schedule."""
        goal, at = scheduled.goal, scheduled.effective_ns / 1e9
        if scheduled.late:
            self.get_logger().warning(f"goal {goal.tolist()} stamped t = {scheduled.requested_ns / 1e9:g} s arrived "
                                      f"late; it holds from step t = {at:g} s")
        elif scheduled.wall_clock:
            self.get_logger().warning(f"goal {goal.tolist()}: stamp {scheduled.requested_ns} ns is beyond "
                                      f"sim.max_sim_time (wall-clock time?); read as unset, it holds from "
                                      f"step t = {at:g} s")
        else:
            self.get_logger().info(f"goal {goal.tolist()} holds from step t >= {at:g} s")
        self.publish_status("warn" if scheduled.late or scheduled.wall_clock else "ok", event="goal_accepted",
                            goal=goal.tolist(), stamp_ns=scheduled.effective_ns,
                            requested_ns=scheduled.requested_ns, late=scheduled.late,
                            wall_clock=scheduled.wall_clock)

    def _on_tick(self, msg: String) -> None:
        self.feed_tick("identification", self.decode_tick(msg, IDENTIFICATION_TICK,
                                                          ("observed", "abstraction_version")), self.tick_pub)

    def _advance(self) -> None:
        if self.worker is not None:
            self.worker.raise_failure()   # a replan that crashed ends the node, as a callback would
        for step in self.joiner.ready():
            t0 = time.monotonic()
            stamp = step.stamp
            job = (stamp, step.pose, step.versions["abstraction"], step.documents["abstraction"])
            if self.worker is None:
                self._plan(job)
            else:
                self.worker.submit(job)
            version = self.core.policy.version if self.core.policy is not None else 0
            ptick = encode_planner_tick(NODE_NAME, stamp, version)
            self.tick_pub.publish(ptick)
            self.joiner.finish(step, [ptick])
            self.latency.add(time.monotonic() - t0)

    def _plan(self, job: tuple) -> None:
        """Step the core (replanning when it must) and publish a new policy with its route and markers.

        Lockstep: inline, before the step's tick; real time: on the worker, for the newest step.
        """
        stamp, pose, av, abstraction = job
        with self.core_lock:
            new_abstraction = av != self.last_used_abstraction
            self.last_used_abstraction = av
            out = self.core.step(stamp, pose, abstraction, new_abstraction)
            route = None if out.policy is None else self.core.route_points(abstraction, out.policy)

        def publish() -> None:
            if out.policy is not None:
                self.policy_pub.publish(encode_json("blind_planner/policy", out.policy.to_dict()))
                self.plan_pub.publish(route_to_path(route, stamp))
                self.marker_pub.publish(abstraction_markers(abstraction, out.policy, stamp))
            for e in out.events:
                self.publish_status(status_level(e), stamp_ns=stamp, **e)

        if self.worker is None:
            publish()
        else:
            self.post(publish)   # publishing stays on the executor's thread

    def destroy_node(self) -> None:
        if self.worker is not None:
            self.worker.close()
        super().destroy_node()


def main(args=None) -> int:
    return run_node(SspPlanner, args)


if __name__ == "__main__":
    raise SystemExit(main())
