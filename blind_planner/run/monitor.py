"""The run monitor: watches one closed-loop run, decides how it ended, and records it.

:class:`RunMonitor` is an rclpy node in the orchestrator process: it publishes the goal, subscribes
to the run's topics with ``raw=True`` (the CDR bytes go straight into the bag, exactly as
published), deserialises them and feeds a :class:`~blind_planner.run.tracker.RunTracker` (the
ROS-free bookkeeping that decides the outcome and writes the run's files).

The bag is in sim time (docs/ARCHITECTURE.md §6): each message is logged at its own stamp
(:class:`~blind_planner.run.recording.SimTimeline`), its ``custom_data`` holds the resolved scenario
and seeds, and a chunk goes to disk every :data:`~blind_planner.run.recording.BAG_FLUSH_PERIOD_S`
wall seconds. The monitor also publishes the vehicle marker (``blind_planner/vehicle_marker``, latched:
a sphere at the true position, red inside a blind region) and records it like the other topics.
"""

from __future__ import annotations

import copy
from pathlib import Path

from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from blind_planner import topics
from blind_planner.cores.gate import GateCore
from blind_planner.nodes import common as c
from blind_planner.run.recording import BagWriter, SimTimeline, scenario_custom_data
from blind_planner.run.tracker import RunTracker
from blind_planner.scenario.config import Scenario
from msg_adapters import (
    ControllerState,
    clock_to_ns,
    controller_state_from_payload,
    decode_controller_state,
    decode_gate_tick,
    decode_json,
    is_controller_state,
    pose_to_state,
    state_to_pose,
    twist_to_input,
)
from msg_adapters.errors import MessageError
from msg_adapters.markers import vehicle_marker


def msgtype_name(cls: type) -> str:
    """``geometry_msgs.msg.PoseStamped`` class -> ``geometry_msgs/msg/PoseStamped``."""
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


def _topic_table() -> list[tuple[str, type, str, str]]:
    """(topic, message class, qos name, role) of everything the monitor listens to."""
    return [
        (topics.CLOCK, Clock, "step", "clock"),
        (topics.GROUND_TRUTH_POSE, PoseStamped, "step", "ground_truth"),
        (topics.GROUND_TRUTH_ODOM, Odometry, "step", ""),
        (topics.POSE, PoseStamped, "step", ""),
        (topics.CMD_VEL, TwistStamped, "step", ""),
        (topics.APPLIED_CMD, TwistStamped, "record", "applied_cmd"),
        (topics.GOAL_POSE, PoseStamped, "goal", ""),
        (topics.PLAN, PathMsg, "latched", ""),
        (topics.ABSTRACTION, String, "latched", "abstraction"),
        (topics.POLICY, String, "latched", "policy"),
        (topics.MARKERS, MarkerArray, "latched", ""),
        (topics.VEHICLE_MARKER, Marker, "latched", ""),
        (topics.STATUS, String, "record", "status"),
        (topics.GATE_TICK, String, "record", "gate_tick"),
        (topics.IDENTIFICATION_TICK, String, "step", ""),
        (topics.PLANNER_TICK, String, "step", ""),
        (topics.CONTROLLER_STATE, String, "record", "controller_state"),
    ]


#: What a handler may raise on a bad message (decoding, or the tracker on a well-formed but odd
#: payload): the message is counted as rejected and logged, never the end of the orchestrator.
_REJECTED = (MessageError, LookupError, TypeError, ValueError, AttributeError, ArithmeticError)
#: goal_pose gets a volatile subscription beside the latched one: only it matches volatile publishers.
#: The run record's streams (status, controller_state, gate_tick, applied_cmd): volatile (any
#: publisher) and transient local (the history our nodes keep, RECORD_QOS).
#: Latched documents (abstraction, policy, plan): transient local like their publishers, with a deep
#: reader queue so that a busy monitor still gets every abstraction and policy version (views.jsonl).
_LATCHED_READER_QOS = copy.copy(c.LATCHED_QOS)
_LATCHED_READER_QOS.depth = 256
_QOS = {"step": c.STEP_QOS, "latched": _LATCHED_READER_QOS, "goal": c.GOAL_VOLATILE_QOS, "record": c.STEP_QOS}
#: Topics subscribed a second time, transient local: the goals, and the run record's event streams
#: (their publishers keep a history, so a late match loses nothing).
_SECOND_QOS = {"goal": c.GOAL_LATCHED_QOS, "record": c.RECORD_QOS}


#: Wall seconds between the timer's bag flushes (writes flush too, see BagWriter.flush_period_s).
BAG_FLUSH_TIMER_S = 0.5


def _stamp_kind(cls: type, qos_name: str) -> str:
    """How the sim time of a message of ``cls`` is found (:meth:`SimTimeline.log_time`)."""
    if qos_name == "goal":
        return "goal"
    if cls is Clock:
        return "clock"
    if cls is String:
        return "json"
    if cls is MarkerArray:
        return "markers"
    return "header"   # every other recorded type starts with a std_msgs/Header


def _marker_stamp(arr: MarkerArray) -> int | None:
    """The step a marker array was drawn for: the stamp of its first marker that is not DELETEALL."""
    for m in arr.markers:
        if m.action != Marker.DELETEALL:
            return m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
    return None


class RunMonitor(Node):
    """rclpy node of the orchestrator: goal publisher, recorder (bag), feeder of the tracker.

    Without ``bag_path`` only the topics the tracker needs are subscribed.
    """

    def __init__(self, scenario: Scenario, tracker: RunTracker, bag_path: str | Path | None = None,
                 context=None, name: str = "blind_planner_run_monitor"):
        super().__init__(name, context=context)
        self.scenario = scenario
        self.tracker = tracker
        self.received: dict[str, int] = {}
        self._goal_pub = self.create_publisher(PoseStamped, topics.GOAL_POSE, c.GOAL_LATCHED_QOS)
        self._vehicle_pub = self.create_publisher(Marker, topics.VEHICLE_MARKER, c.LATCHED_QOS)
        self._vehicle_stamp = -1
        self._blind = GateCore(scenario.blind_regions)
        self.timeline = SimTimeline(scenario.max_stamp_ns)
        self._stamp_kinds: dict[str, str] = {}
        self._subs = {}
        bag_topics: dict[str, tuple[str, bool]] = {}
        for topic, cls, qos_name, role in _topic_table():
            if bag_path is None and not role:
                continue
            resolved = self.resolve_topic_name(topic)
            handler = getattr(self, f"_on_{role}") if role else None
            callback = self._make_callback(resolved, cls, handler)
            if qos_name in _SECOND_QOS:   # transient-local and volatile publishers alike, each message once
                callback = c.once_per_message(callback, remember=1024)
                self.create_subscription(cls, topic, callback, _SECOND_QOS[qos_name], raw=True)
            self._subs[resolved] = self.create_subscription(cls, topic, callback, _QOS[qos_name], raw=True)
            bag_topics[resolved] = (msgtype_name(cls), qos_name in ("latched", "goal"))  # goals replay latched
            self._stamp_kinds[resolved] = _stamp_kind(cls, qos_name)
            self.received[resolved] = 0
        self.bag = None
        if bag_path is not None:
            self.bag = BagWriter(bag_path, bag_topics, custom_data=scenario_custom_data(scenario))
            self.create_timer(BAG_FLUSH_TIMER_S, self.bag.flush)   # the last chunk goes out when messages stop

    def _make_callback(self, topic: str, cls: type, handler):
        def callback(data: bytes) -> None:
            self.received[topic] += 1
            if self.bag is not None:
                self.bag.write(topic, data, self._log_time(topic, data))
            if handler is None:
                return
            try:
                handler(deserialize_message(data, cls), topic)
            except _REJECTED as exc:
                self.tracker.note_rejected(topic, str(exc))
                self.get_logger().warning(f"rejected a message on {topic}: {exc}", throttle_duration_sec=5.0)
        return callback

    # decoders -> tracker
    def _on_clock(self, msg: Clock, topic: str) -> None:
        self.tracker.on_clock(clock_to_ns(msg))

    def _on_ground_truth(self, msg: PoseStamped, topic: str) -> None:
        x, stamp = pose_to_state(msg, self.scenario.n, topic=topic)
        self.tracker.on_pose(stamp, x)
        if stamp > self._vehicle_stamp:   # once per step (not for the sim's resends)
            self._vehicle_stamp = stamp
            self._vehicle_pub.publish(vehicle_marker(x, stamp, self._blind.is_blind(x), msg.pose.position.z))

    def _log_time(self, topic: str, data: bytes) -> int:
        """Sim time at which a message goes into the bag (:class:`SimTimeline`)."""
        kind = self._stamp_kinds[topic]
        if kind == "markers":
            try:
                return self.timeline.log_time("given", data, _marker_stamp(deserialize_message(data, MarkerArray)))
            except Exception:  # an undecodable array: the latest step
                return self.timeline.log_time("given", data, None)
        return self.timeline.log_time(kind, data)

    def _on_applied_cmd(self, msg: TwistStamped, topic: str) -> None:
        u, stamp = twist_to_input(msg, self.scenario.m, topic=topic)
        self.tracker.on_cmd(stamp, u)

    def _on_gate_tick(self, msg: String, topic: str) -> None:
        tick = decode_gate_tick(msg, topic)
        self.tracker.on_tick(tick.stamp_ns, tick.observed, tick.dropped)

    def _on_controller_state(self, msg: String, topic: str) -> None:
        self._controller_state(decode_controller_state(msg, topic))

    def _controller_state(self, state: ControllerState) -> None:
        self.tracker.on_controller_state(state.stamp_ns, state.tile, state.mode, state.tile_blind)

    def _on_abstraction(self, msg: String, topic: str) -> None:
        self.tracker.on_abstraction(decode_json(msg, "blind_planner/abstraction", topic))

    def _on_policy(self, msg: String, topic: str) -> None:
        self.tracker.on_policy(decode_json(msg, "blind_planner/policy", topic))

    def _on_status(self, msg: String, topic: str) -> None:
        data = decode_json(msg, "blind_planner/status", topic)
        if is_controller_state(data):
            self._controller_state(controller_state_from_payload(data, topic))
        else:
            self.tracker.on_status(data)

    def publish_goal(self) -> None:
        """Latch the scenario target on goal_pose (frame map, stamp 0, z = flight altitude), then each
        of its ``goal_changes`` stamped with its time (it holds from that step, :mod:`blind_planner.scenario.goals`)."""
        z = float(self.scenario["sim.altitude"])
        self._goal_pub.publish(state_to_pose(self.scenario.target, 0, altitude=z))
        self.tracker.events.emit("goal_published", None, target=self.scenario.target.tolist())
        for stamp, goal in self.scenario.goal_changes:
            self._goal_pub.publish(state_to_pose(goal, stamp, altitude=z))
            self.tracker.events.emit("goal_published", None, target=goal.tolist(), at_ns=stamp)

    def unmatched_topics(self, required: tuple[str, ...] = ()) -> list[str]:
        """Topics whose publishers are not all matched to our subscriptions yet.

        A topic counts when the graph shows more publishers than are matched; ``required`` topics
        (relative names) count as long as none is matched, even before the graph shows them.
        """
        need = {self.resolve_topic_name(t) for t in required}
        out = []
        for t, sub in self._subs.items():
            matched = sub.get_publisher_count()
            if (t in need and matched == 0) or self.count_publishers(t) > matched:
                out.append(t)
        return out

    def close(self) -> dict[str, int]:
        """Close the bag; return the messages received per topic."""
        if self.bag is not None:
            self.bag.close()
        return dict(self.received)
