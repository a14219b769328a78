"""`identification` node: per-tile affine identification, reachability and blind-tile risk.

Wraps :class:`blind_planner.cores.identification.IdentificationCore`. Step k is processed once it
has gate tick k, pose k (when the tick says observed) and, in lockstep, ``cmd_vel`` k-1 (the
command whose effect pose k shows). It then publishes the abstraction on
``blind_planner/abstraction`` (latched, versioned JSON, only when it changed) and its own tick
``blind_planner/identification_tick`` ``{stamp_ns, observed, abstraction_version, excitation_u,
tile}`` that the planner and controller wait for.

Real time (``sim.real_time_factor`` > 0, docs/ARCHITECTURE.md §3 "Real time"): the per-step part
(samples, identification, refinement, the excitation request) runs in the callbacks, so the tick
goes out within milliseconds; abstraction builds run on snapshots of the builder, driven by two
worker threads (:class:`~blind_planner.nodes.worker.LatestJobWorker`: the newest request wins): a
quick build on the thread, a full build in a niced child process
(:class:`~blind_planner.nodes.build_process.BuildProcess`); the ticks name the newest published
abstraction.
"""

from __future__ import annotations

import threading
import time

from geometry_msgs.msg import PoseStamped, TwistStamped
from rclpy.node import Node
from std_msgs.msg import String

from blind_planner.cores.identification import STATUS_EVENTS, IdentificationCore, abstraction_event
from blind_planner.cores.lockstep import StepJoiner
from blind_planner.nodes.build_process import BuildProcess
from blind_planner.nodes.common import DOCUMENT_QOS, STEP_QOS, run_node, subscribe_goal
from blind_planner.nodes.lockstep import StepNode
from blind_planner.nodes.worker import LatestJobWorker
from blind_planner.topics import ABSTRACTION, CMD_VEL, GATE_TICK, GOAL_POSE, IDENTIFICATION_TICK, POSE
from msg_adapters import encode_identification_tick, encode_json, pose_to_state, twist_to_input
from msg_adapters.errors import MessageError

NODE_NAME = "identification"


class Identification(StepNode, Node):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.init_step_node()
        self.core = IdentificationCore(self.scenario, deferred_build=not self.lockstep)
        #: real time: builds run on a worker thread on snapshots of the builder; the lock covers the
        #: core between the step callbacks and the worker taking its snapshot
        self.core_lock = threading.Lock()
        #: real time: a quick build (observed tiles; blind tiles copied from the newest full build) and a
        #: full build, each on its own worker (docs/ARCHITECTURE.md §3 "Real time")
        self.quick_worker = None if self.lockstep else LatestJobWorker("quick abstraction build", self._build_quick)
        self.full_worker = None if self.lockstep else LatestJobWorker("full abstraction build", self._build_full)
        self.last_full = None
        #: real time: full builds run in a niced child process (the quick ones on the thread)
        self.build_process = None if self.lockstep else BuildProcess(self.scenario.data)
        # step k: gate tick k, pose k if observed, and cmd_vel k-1 (waited for in lockstep only)
        self.joiner = StepJoiner(self.dt_ns, ("gate",), previous_input=True, wait_for_previous=self.lockstep,
                                 pose_in_tick=True, skip_lost=not self.lockstep)
        self._lost_told = 0   # the joiner's lost steps the core has been told of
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
        with self.core_lock:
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
        for worker in (self.quick_worker, self.full_worker):
            if worker is not None:
                worker.raise_failure()   # a build that crashed ends the node, as a callback would
        for step in self.joiner.ready():
            t0 = time.monotonic()
            stamp, observed = step.stamp, step.observed
            pose = step.pose   # one outside the workspace is the core's to handle (noise at a wall)
            with self.core_lock:
                if self.joiner.lost_steps > self._lost_told:   # real time: steps given up before this one
                    self.core.note_lost_steps(self.joiner.lost_steps - self._lost_told)
                    self._lost_told = self.joiner.lost_steps
                out = self.core.step(stamp, pose, step.previous)
                build = self.core.take_build_request()
                # real time: the current tile's model goes with the tick, ahead of the abstraction
                model = None if self.lockstep else self.core.builder.models.get(self.core.tile)
            if out.abstraction is not None:
                self.abstraction_pub.publish(encode_json("blind_planner/abstraction", out.abstraction.to_dict()))
            if build:
                self.quick_worker.submit(stamp)
                self.full_worker.submit(stamp)
            version = self.core.abstraction.version if self.core.abstraction is not None else 0
            tick = encode_identification_tick(NODE_NAME, stamp, observed, version, out.excitation_u, out.tile,
                                              step.pose, None if model is None else model.to_dict())
            self.tick_pub.publish(tick)
            for e in out.events:
                if e.get("event") in STATUS_EVENTS:
                    self.publish_status("ok", stamp_ns=stamp, **e)
            self.joiner.finish(step, [tick])
            self.latency.add(time.monotonic() - t0)

    def _build_quick(self, stamp: int) -> None:
        """Real time, quick worker: the observed tiles now, the blind ones from the newest full build."""
        with self.core_lock:
            snapshot = self.core.builder.snapshot()
        self._publish_build(stamp, snapshot, snapshot.build(stamp, solve_blind=False, blind_from=self.last_full),
                            "quick")

    def _build_full(self, stamp: int) -> None:
        """Real time, full worker: every tile solved. When quick builds overtook it meanwhile, the next
        quick build carries its blind solutions instead (it is not published as an older version:
        :meth:`_publish_build`)."""
        with self.core_lock:
            snapshot = self.core.builder.snapshot()
        abstraction, snapshot.stats = self.build_process.build(snapshot, stamp)
        self.last_full = abstraction
        self._publish_build(stamp, snapshot, abstraction, "full")

    def _publish_build(self, stamp: int, snapshot, abstraction, kind: str) -> None:
        """From a worker: publish a finished build and make it current, on the executor's thread (so a
        tick never names a version before its document is out, and rclpy is used from one thread)."""
        encoded = encode_json("blind_planner/abstraction", abstraction.to_dict())
        event = {"build": kind, **snapshot.stats.details, **abstraction_event(abstraction, snapshot.stats)}

        def publish() -> None:
            with self.core_lock:
                current = self.core.abstraction
                if current is not None and abstraction.version <= current.version:
                    if kind == "full":   # overtaken meanwhile: the next quick build carries its blind tiles
                        self.quick_worker.submit(stamp)
                    return
                self.abstraction_pub.publish(encoded)
                self.core.install(abstraction)
            self.publish_status("ok", stamp_ns=stamp, **event)

        self.post(publish)

    def destroy_node(self) -> None:
        if self.build_process is not None:
            self.build_process.close()     # first: a full build in progress is abandoned
        for worker in (self.quick_worker, self.full_worker):
            if worker is not None:
                worker.close()
        super().destroy_node()


def main(args=None) -> int:
    return run_node(Identification, args)


if __name__ == "__main__":
    raise SystemExit(main())
