"""One relay of the messaging floor (:mod:`blind_planner.tools.messaging_floor`): rclpy, so it lives in ``run``.

Relay ``i`` of the five takes hop ``i - 1``'s message of step ``k`` and publishes hop ``i``'s, stamped ``k``;
the hops and message types are those of one lockstep step (docs/ARCHITECTURE.md §3): ``ground_truth/pose``
(PoseStamped), ``gate_tick``, ``identification_tick``, ``planner_tick`` (String, a tick-sized JSON document
each relay parses for the stamp) and ``cmd_vel`` (TwistStamped), with the step topics' QoS (reliable,
volatile, depth 200). Relay 0 starts step ``k + 1`` when ``cmd_vel`` ``k`` comes back, times each round
trip and writes them (JSON) to ``--result`` once ``--warmup`` + ``--steps`` are done; until the ring first
answers (discovery) it resends step 0 every :data:`PROBE_S`. The others relay until SIGINT / SIGTERM.

``python -m blind_planner.run.floor_relay --index I --steps N --warmup W [--result PATH]``
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from blind_planner import topics

N_RELAYS = 5
#: Hop ``i`` (relay i -> relay i+1): message kind and topic, in the order of a lockstep step.
HOPS = (("pose", topics.GROUND_TRUTH_POSE), ("tick", topics.GATE_TICK), ("tick", topics.IDENTIFICATION_TICK),
        ("tick", topics.PLANNER_TICK), ("twist", topics.CMD_VEL))
#: Sim period (ns) the stamps step by (20 Hz, as the scenarios).
PERIOD_NS = 50_000_000
#: Seconds between the first step's resends until the ring answers (discovery is still matching).
PROBE_S = 0.2


def relay(index: int, steps: int, warmup: int, result: Path | None) -> int:
    """Run relay ``index`` of the ring until stopped (relay 0: until its round trips are timed); exit code."""
    import rclpy
    from geometry_msgs.msg import PoseStamped, TwistStamped
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.task import Future
    from std_msgs.msg import String

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
    types = {"pose": PoseStamped, "tick": String, "twist": TwistStamped}

    def make(kind: str, k: int):
        ns = k * PERIOD_NS
        if kind == "tick":
            doc = {"schema": "blind_planner/tick", "version": 1,
                   "data": {"stamp_ns": ns, "observed": True, "abstraction_version": 1, "policy_version": 1,
                            "tile": 42, "excitation_u": [0.0, 0.0], "pose": [0.5, 3.0]}}
            return String(data=json.dumps(doc))
        msg = types[kind]()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 1_000_000_000)
        msg.header.frame_id = "map"
        return msg

    def stamp_of(kind: str, msg) -> int:
        if kind == "tick":
            return int(json.loads(msg.data)["data"]["stamp_ns"]) // PERIOD_NS
        return (msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec) // PERIOD_NS

    rclpy.init()
    node = Node(f"messaging_floor_{index}")
    in_kind, in_topic = HOPS[(index - 1) % N_RELAYS]
    out_kind, out_topic = HOPS[index]
    pub = node.create_publisher(types[out_kind], out_topic, qos)
    done = Future()
    state = {"k": 0, "sent": 0.0, "times": [], "answered": False}

    def send(k: int) -> None:
        state["sent"] = time.perf_counter()
        pub.publish(make(out_kind, k))

    def forward(msg) -> None:
        pub.publish(make(out_kind, stamp_of(in_kind, msg)))

    def back(msg) -> None:          # relay 0: cmd_vel k closes step k
        k = stamp_of(in_kind, msg)
        if k != state["k"] or done.done():
            return                  # a resent first step answered twice
        state["answered"] = True
        state["times"].append(time.perf_counter() - state["sent"])
        state["k"] += 1
        if state["k"] >= warmup + steps:
            done.set_result(True)
        else:
            send(state["k"])

    def probe() -> None:
        if not state["answered"]:
            send(0)

    try:
        node.create_subscription(types[in_kind], in_topic, back if index == 0 else forward, qos)
        if index == 0:
            node.create_timer(PROBE_S, probe)
            rclpy.spin_until_future_complete(node, done)
            if done.done() and result is not None:
                times = state["times"][warmup:]
                result.write_text(json.dumps({"round_trip_s": times, "warmup": warmup}))
        else:
            rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.try_shutdown()
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--index", type=int, required=True, help=f"relay 0..{N_RELAYS - 1}")
    ap.add_argument("--steps", type=int, required=True, help="timed round trips (relay 0)")
    ap.add_argument("--warmup", type=int, default=20, help="untimed round trips first (relay 0)")
    ap.add_argument("--result", type=Path, default=None, help="where relay 0 writes the round trips (JSON)")
    a = ap.parse_args(argv)
    if not 0 <= a.index < N_RELAYS:
        ap.error(f"--index must be in 0..{N_RELAYS - 1}")
    return relay(a.index, a.steps, a.warmup, a.result)


if __name__ == "__main__":
    raise SystemExit(main())
