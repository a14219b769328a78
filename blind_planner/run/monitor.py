"""The run monitor: watches one closed-loop run, decides how it ended, and records it.

:class:`RunMonitor` is an rclpy node in the orchestrator process: it publishes the goal, subscribes
to the run's topics with ``raw=True`` (the CDR bytes go straight into the bag, exactly as
published), deserialises them and feeds a :class:`~blind_planner.run.tracker.RunTracker` (the
ROS-free bookkeeping that decides the outcome and writes the run's files).
"""

from __future__ import annotations

import time
from pathlib import Path

from geometry_msgs.msg import PoseStamped, TwistStamped
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from blind_planner import topics
from blind_planner.nodes import common as c
from blind_planner.run.recording import BagWriter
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
        (topics.ABSTRACTION, String, "latched", ""),
        (topics.POLICY, String, "latched", ""),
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
_QOS = {"step": c.STEP_QOS, "latched": c.LATCHED_QOS, "goal": c.GOAL_VOLATILE_QOS, "record": c.STEP_QOS}
#: Topics subscribed a second time, transient local: the goals, and the run record's event streams
#: (their publishers keep a history, so a late match loses nothing).
_SECOND_QOS = {"goal": c.GOAL_LATCHED_QOS, "record": c.RECORD_QOS}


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
            self.received[resolved] = 0
        self.bag = BagWriter(bag_path, bag_topics) if bag_path is not None else None

    def _make_callback(self, topic: str, cls: type, handler):
        def callback(data: bytes) -> None:
            self.received[topic] += 1
            if self.bag is not None:
                self.bag.write(topic, data, time.time_ns())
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
