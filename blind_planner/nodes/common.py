"""Shared plumbing for the five nodes: QoS profiles, goal subscription, scenario loading, ``main`` runner.

Topic names are in :mod:`blind_planner.topics`.

Nodes stay thin: they decode messages with ``msg_adapters``, call the ROS-free algorithm modules,
and encode the results.
"""

from __future__ import annotations

import collections
import sys
import time
from collections.abc import Callable

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message

from blind_planner.errors import BlindPlannerError
from blind_planner.scenario.config import Scenario
from blind_planner.topics import GOAL_POSE

#: Per-step data (poses, commands, lockstep ticks): reliable, deep enough that no step is lost.
STEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
#: Latched documents (abstraction, policy, plan, markers): late joiners get the latest one.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Publishing the versioned documents (abstraction, policy): latched too, but the writer keeps the
#: last 64 versions for reliable retransmission, so a subscriber that lags (the run monitor is not in
#: the lockstep chain) still receives every version for views.jsonl and the bag. Subscribers use
#: LATCHED_QOS (compatible: history depth is not a matched policy).
DOCUMENT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=64, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Subscribing status (volatile: matches every publisher; ours publish with RECORD_QOS).
STATUS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
#: The run record's streams (status, controller_state, gate_tick, applied_cmd): kept for late
#: joiners, so that a monitor whose subscription matches after the first steps (discovery under CPU
#: load) still gets them.
RECORD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: goal_pose keeps up to this many goals for late joiners: the scenario's target and its goal changes.
GOAL_DEPTH = 64
#: goal_pose from latched publishers (the orchestrator: the target and every scheduled goal change).
GOAL_LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=GOAL_DEPTH,
                              reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: goal_pose from volatile publishers (RViz's "2D Goal Pose", a default-QoS ``ros2 topic pub``): a
#: TRANSIENT_LOCAL subscription does not match them (DDS durability rule), so goals get two.
GOAL_VOLATILE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=GOAL_DEPTH,
                               reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def once_per_message(callback: Callable, remember: int = GOAL_DEPTH) -> Callable:
    """Wrap a one-argument ``callback`` for one topic subscribed twice (transient local and volatile).

    A transient-local publisher's message reaches both subscriptions; it is passed on once. A sample
    is known by its source timestamp, publication sequence number and bytes (rclpy's message info),
    so the same content published again later is a new message and is passed on. ``remember``: how
    many recent samples are kept to compare with.
    """
    recent: collections.deque = collections.deque(maxlen=remember)

    def deduplicated(msg, info) -> None:
        data = msg if isinstance(msg, bytes) else serialize_message(msg)
        key = (info.get("source_timestamp"), info.get("publication_sequence_number"), data)
        if key in recent:
            return
        recent.append(key)
        callback(msg)
    return deduplicated


def subscribe_goal(node: Node, callback: Callable) -> None:
    """Subscribe ``goal_pose`` for latched and volatile publishers alike, each message once."""
    once = once_per_message(callback)
    node.create_subscription(PoseStamped, GOAL_POSE, once, GOAL_LATCHED_QOS)
    node.create_subscription(PoseStamped, GOAL_POSE, once, GOAL_VOLATILE_QOS)


def load_scenario_parameter(node: Node) -> Scenario:
    """Declare and read the ``scenario_file`` parameter; raise ConfigError with the path at fault."""
    node.declare_parameter("scenario_file", "")
    path = node.get_parameter("scenario_file").get_parameter_value().string_value
    if not path:
        from blind_planner.errors import ConfigError
        raise ConfigError("scenario_file", "parameter is required (path of a scenario YAML file)")
    return Scenario.load(path)


#: How long an exception in spin() waits for a racing signal's context shutdown (s, wall clock).
SHUTDOWN_RACE_GRACE_S = 3.0


def _shutting_down_within(grace_s: float) -> bool:
    """Whether the default context is shut down now or within ``grace_s`` seconds."""
    deadline = time.monotonic() + grace_s
    while rclpy.ok():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
    return True


def run_node(factory: Callable[[], Node], args=None) -> int:
    """Create the node, spin until Ctrl-C / SIGTERM / external shutdown, always shut down cleanly.

    Returns the process exit code: 0 on a clean stop, 2 on a configuration error.
    """
    # rclpy's default signal handlers turn SIGINT and SIGTERM into a context shutdown, which ends
    # spin() with ExternalShutdownException (or KeyboardInterrupt for SIGINT).
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = factory()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except BlindPlannerError as exc:
        print(f"[{getattr(node, 'get_name', lambda: 'node')()}] error: {exc}", file=sys.stderr, flush=True)
        code = 2
    except Exception:
        # A shutdown that races a callback is still a clean stop: SIGINT can interrupt the Python
        # half of rclpy's take_message (which then raises RuntimeError "Unable to convert call
        # argument") before rclpy's signal thread has shut the context down, so the shutdown is
        # given SHUTDOWN_RACE_GRACE_S to arrive. An exception with the context still up after
        # that is a bug and ends the process with its traceback.
        if not _shutting_down_within(SHUTDOWN_RACE_GRACE_S):
            raise
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.try_shutdown()
    return code
