"""The rclpy side of the lockstep step nodes (docs/ARCHITECTURE.md §3 "Time protocol (lockstep)").

The protocol itself (which inputs make step k ready, pruning, answering repeats) is the ROS-free
:class:`blind_planner.cores.lockstep.StepJoiner`; :class:`StepNode` only decodes messages, feeds
the node's joiner and publishes.
"""

from __future__ import annotations

import collections
import queue
import time

from blind_planner.cores.lockstep import StepJoiner
from blind_planner.cores.realtime import LatencyStats

#: The first LOG_FIRST rejections per topic are logged in full, later ones at most once per
#: LOG_THROTTLE_S per topic (with the running count), so a flood cannot flood the log.
LOG_FIRST = 10
LOG_THROTTLE_S = 2.0
#: Rejection / pose-conflict counters go out on status at most this often (and at the next check).
COUNTERS_PERIOD_S = 1.0


class StepNode:
    """Mixin for the nodes that process lockstep steps in stamp order (identification, planner,
    controller): scenario, step period, tolerant decoding, status, and feeding ``self.joiner``.

    Subclasses (which also derive from ``rclpy.node.Node``) call :meth:`init_step_node` from
    ``__init__``, set ``self.joiner`` (a :class:`~blind_planner.cores.lockstep.StepJoiner`) and
    implement ``_advance()``, which processes every step ``self.joiner.ready()`` yields.
    """

    joiner: StepJoiner

    def init_step_node(self) -> None:
        from std_msgs.msg import String

        from blind_planner.nodes.common import RECORD_QOS, load_scenario_parameter
        from blind_planner.topics import STATUS

        self.scenario = load_scenario_parameter(self)
        self.dt_ns = self.scenario.period_ns
        self.n, self.m = self.scenario.n, self.scenario.m
        # Lockstep (the default) or real time (docs/ARCHITECTURE.md §3), as the simulator decides it:
        # real time exactly when sim.real_time_factor > 0.
        self.real_time_factor = float(self.scenario["sim.real_time_factor"])
        self.declare_parameter("lockstep", bool(self.scenario["sim.lockstep"]) and self.real_time_factor == 0.0)
        self.lockstep = bool(self.get_parameter("lockstep").value)
        self.status_pub = self.create_publisher(String, STATUS, RECORD_QOS)
        #: Messages dropped as invalid, per topic (reported on status, summed into metrics.json).
        self.rejections: collections.Counter = collections.Counter()
        self._rejection_logged: dict[str, float] = {}
        self._counters_reported: tuple = ((), 0)
        self._counters_wall = -float("inf")
        self.create_timer(COUNTERS_PERIOD_S, self._report_counters)
        #: wall seconds per processed step (the controller: per control period), reported once a second
        self.latency = LatencyStats()
        self._latency_reported: dict | None = None
        from rclpy.clock import Clock, ClockType

        self.create_timer(COUNTERS_PERIOD_S, self._report_latency, clock=Clock(clock_type=ClockType.STEADY_TIME))
        #: work handed from worker threads to the executor's thread (publishing, docs/ARCHITECTURE.md §3
        #: "Real time"): rclpy entities are used from one thread only; a guard condition wakes the executor
        self._outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._outbox_guard = self.create_guard_condition(self._drain_outbox)

    def post(self, fn) -> None:
        """Run ``fn()`` on the executor's thread (thread-safe; from a worker)."""
        self._outbox.put(fn)
        self._outbox_guard.trigger()

    def _drain_outbox(self) -> None:
        while True:
            try:
                fn = self._outbox.get_nowait()
            except queue.Empty:
                return
            fn()

    def latency_payload(self) -> dict:
        """The ``event: latency`` status fields (per-step latency summary and the steps given up as lost
        in real time; the controller has its own counters)."""
        return {**self.latency.summary(), "lost_steps": self.joiner.lost_steps, "real_time": not self.lockstep}

    def _report_latency(self) -> None:
        """``event: latency`` status when it changed (metrics.json ``step_latency``)."""
        data = self.latency_payload()
        if data == self._latency_reported or not data["periods"]:
            return
        self._latency_reported = data
        self.publish_status("ok", event="latency", **data)

    def reject(self, topic: str, what: str, exc: Exception) -> None:
        """Count and log (throttled per topic) a message dropped as invalid."""
        self.rejections[topic] += 1
        count, now = self.rejections[topic], time.monotonic()
        if count <= LOG_FIRST or now - self._rejection_logged.get(topic, -float("inf")) >= LOG_THROTTLE_S:
            self._rejection_logged[topic] = now
            more = "" if count <= LOG_FIRST else f" (log throttled: {count} dropped on {topic} so far)"
            self.get_logger().error(f"dropped {what}: {exc}{more}")
        self._report_counters(soon=True)

    def _report_counters(self, soon: bool = False) -> None:
        """Publish the rejection and pose-conflict counts when they changed (at most every
        COUNTERS_PERIOD_S when called for a new rejection; the timer sends what is left)."""
        for first, resumed in self.joiner.take_lost() if hasattr(self, "joiner") else ():
            last = resumed - self.dt_ns
            span = f"t = {first / 1e9:g} s" if last == first else f"t = {first / 1e9:g} s to {last / 1e9:g} s"
            self.get_logger().warning(f"step(s) {span} lost (their inputs never arrived; a subscription that "
                                      f"matched late?): resumed at t = {resumed / 1e9:g} s, real time does not "
                                      f"wait for them [{self.joiner.lost_steps} lost so far]",
                                      throttle_duration_sec=LOG_THROTTLE_S)
        for stamp, used, other in self.joiner.take_conflicts() if hasattr(self, "joiner") else ():
            self.get_logger().error(f"pose conflict at stamp {stamp} ns: the gate's pose is "
                                    f"{None if used is None else list(map(float, used))}, another publisher "
                                    f"sent {list(map(float, other))} (ignored; a second publisher on pose?) "
                                    f"[{self.joiner.pose_conflicts} conflicts so far]",
                                    throttle_duration_sec=LOG_THROTTLE_S)
        conflicts = self.joiner.pose_conflicts if hasattr(self, "joiner") else 0
        counters = (tuple(sorted(self.rejections.items())), conflicts)
        now = time.monotonic()
        if counters == self._counters_reported or (soon and now - self._counters_wall < COUNTERS_PERIOD_S):
            return
        self._counters_reported, self._counters_wall = counters, now
        self.publish_status("warn", event="counters", rejected=dict(self.rejections), pose_conflicts=conflicts)

    def decode(self, msg, schema: str, topic: str) -> dict | None:
        """Decode a JSON document; log and drop it (None) when it is invalid."""
        from msg_adapters import decode_json
        from msg_adapters.errors import MessageError

        try:
            return decode_json(msg, schema, topic)
        except MessageError as exc:
            self.reject(topic, "a bad message", exc)
            return None

    def decode_tick(self, msg, topic: str, required: tuple = ()) -> dict | None:
        """Decode a lockstep tick with :func:`msg_adapters.ticks.decode_tick` (``required`` keys typed,
        ``excitation_u`` null or m finite numbers) and check its stamp is a step of the run
        (:func:`~blind_planner.cores.lockstep.tick_stamp_problem`); None (logged) when it is invalid."""
        from blind_planner.cores.lockstep import tick_stamp_problem
        from msg_adapters import decode_tick
        from msg_adapters.errors import MessageError

        try:
            tick = decode_tick(msg, topic, required, self.m, self.n)
            problem = tick_stamp_problem(int(tick["stamp_ns"]), self.dt_ns, self.scenario.max_stamp_ns)
            if problem is not None:
                raise MessageError(problem, topic)
            return tick
        except MessageError as exc:
            self.reject(topic, "a bad tick", exc)
            return None

    def publish_status(self, level: str, **fields) -> None:
        from msg_adapters import encode_json

        self.status_pub.publish(encode_json("blind_planner/status", {"node": self.get_name(), "level": level,
                                                                     **fields}))

    def on_pose(self, msg) -> None:
        from blind_planner.topics import POSE
        from msg_adapters import pose_to_state
        from msg_adapters.errors import MessageError

        try:
            x, stamp = pose_to_state(msg, self.n, topic=POSE)
        except MessageError as exc:
            self.reject(POSE, "a bad pose", exc)
            return
        before = self.joiner.pose_conflicts
        if self.joiner.add_pose(stamp, x):
            self._advance()
        if self.joiner.pose_conflicts != before:
            self._report_counters(soon=True)

    def decode_versioned(self, msg, schema: str, topic: str, cls, kind: str) -> bool:
        """Decode a latched, versioned document into ``cls`` and give it to the joiner as ``kind``.

        False (logged) when it is invalid or malformed.
        """
        from blind_planner.abstraction.document import decode_document
        from msg_adapters.errors import MessageError

        d = self.decode(msg, schema, topic)
        if d is None:
            return False
        try:
            doc = decode_document(cls, d, topic)
        except MessageError as exc:
            self.reject(topic, f"a malformed {schema}", exc)
            return False
        self.joiner.add_document(kind, doc.version, doc)
        return True

    def on_abstraction(self, msg) -> None:
        from blind_planner.abstraction.document import Abstraction
        from blind_planner.topics import ABSTRACTION

        if self.decode_versioned(msg, "blind_planner/abstraction", ABSTRACTION, Abstraction, "abstraction"):
            self._advance()

    def feed_tick(self, stream: str, tick: dict | None, repeat_publisher=None) -> None:
        """Give a decoded tick (None: dropped) to the joiner and process what became ready.

        A tick of an already processed step is a resend: answered from the cache on
        ``repeat_publisher``, or ignored when that is None.
        """
        if tick is None:
            return
        stamp = int(tick["stamp_ns"])
        if self.joiner.add_tick(stream, stamp, tick):
            self._advance()
        elif repeat_publisher is not None:
            self.republish(stamp, repeat_publisher)

    def republish(self, stamp: int, publisher) -> None:
        """Answer a repeated (already processed) stamp: re-send its cached outputs (§3 "Resend")."""
        for m in self.joiner.repeated(stamp):
            publisher.publish(m)

    def _advance(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError
