"""``blind-planner replay BAG``: re-publish a recorded run so that RViz, Foxglove or a test can watch it.

BAG is a rosbag2 folder or a run folder (then its ``bag/``). Every recorded topic gets a publisher of
its recorded type with the recorded offered QoS (latched topics transient local, depth 1: a viewer
that joins late still gets the last abstraction, policy, plan and markers; the others reliable and
volatile), and the messages go out byte for byte in log-time order. The bag's log times are sim time
(docs/ARCHITECTURE.md §6), so they pace the replay: at ``--rate R`` a sim second takes 1/R wall
seconds; ``--rate 0`` publishes as fast as the subscribers acknowledge. The recorded ``/clock`` goes
out with the rest (a bag without one gets a ``/clock`` at each log time), so ``use_sim_time`` viewers
follow the run's time.

Before the first message, the replay waits up to ``--wait`` seconds for the subscribers to match (it
goes on, after :data:`SETTLE_S`, as soon as every topic has one). Nothing is lost for a subscriber
that keeps up: volatile topics are published with a history as deep as their message count (the
writer keeps every sample until it is acknowledged), a latched message is acknowledged before the
next one on its topic replaces it, and at the end the replay waits for every acknowledgement.
rclpy is imported only when a replay runs (``blind-planner --help`` stays light).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
#: Longest wait for the subscribers' acknowledgement of a latched message before the next one on its
#: topic replaces it (depth 1), and of everything at the end.
ACK_TIMEOUT_S = 5.0
#: After every publisher has matched a subscriber: time for the subscribers to match the publishers
#: too (a volatile subscriber drops what was sent before its side of the match).
SETTLE_S = 1.0


#: Largest ROS domain id (DDS: 0..232 with the default port mapping).
MAX_DOMAIN_ID = 232

def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``replay`` to the ``blind-planner`` parser."""
    p = subparsers.add_parser("replay", help="re-publish a recorded run (its bag) in sim time, with /clock")
    p.add_argument("bag", metavar="BAG", help="a run folder (its bag/) or a rosbag2 folder")
    p.add_argument("--rate", type=float, default=1.0, metavar="R",
                   help="sim seconds per wall second (default 1; 0: as fast as the subscribers take them)")
    p.add_argument("--domain-id", type=int, default=None, metavar="N", help="ROS domain id (default: ROS_DOMAIN_ID)")
    p.add_argument("--wait", type=float, default=2.0, metavar="S",
                   help="seconds to wait for subscribers before the first message (default 2; "
                        "ends early once every topic has one)")
    p.add_argument("--quiet", action="store_true", help="no per-topic summary at the end")
    return p


def bag_folder(path: str | Path) -> Path:
    """The rosbag2 folder of a run folder or bag folder argument."""
    path = Path(path)
    if (path / "bag").is_dir() and not (path / "metadata.yaml").exists():
        return path / "bag"
    return path


def qos_from_bag(profiles, count: int = 0):
    """rclpy QoSProfile from a connection's recorded offered QoS (rosbags ``Qos`` list); a volatile
    topic's depth is raised to its ``count`` of messages (see the module docstring)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    if not profiles:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(200, count),
                          reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
    q = profiles[0]
    latched = q.durability.name == "TRANSIENT_LOCAL"
    keep_all = q.history.name == "KEEP_ALL"
    return QoSProfile(history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
                      depth=max(1, int(q.depth or 1)) if latched else max(1, int(q.depth or 1), count),
                      reliability=ReliabilityPolicy.BEST_EFFORT if q.reliability.name == "BEST_EFFORT"
                      else ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def replay(bag: str | Path, rate: float = 1.0, domain_id: int | None = None, wait_s: float = 2.0,
           out=None) -> dict[str, int]:
    """Publish the bag (see the module docstring); return the messages published per topic."""
    import rclpy
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from rosbags.rosbag2 import Reader
    from rosgraph_msgs.msg import Clock

    from blind_planner.run.topics_cli import import_message
    from msg_adapters.stamps import ns_to_stamp

    bag = bag_folder(bag)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    node = Node("blind_planner_replay", context=ctx)
    published: dict[str, int] = {}
    try:
        with Reader(bag) as reader:
            pubs, latched = {}, set()
            counts: dict[str, int] = {}
            for conn in reader.connections:
                counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
            for conn in reader.connections:
                if conn.topic in pubs:
                    continue
                qos = qos_from_bag(conn.ext.offered_qos_profiles, counts[conn.topic])
                pubs[conn.topic] = node.create_publisher(import_message(conn.msgtype), conn.topic, qos)
                if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL:
                    latched.add(conn.topic)
                published[conn.topic] = 0
            clock_pub = None
            if "/clock" not in pubs:
                clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(
                    depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
            every = list(pubs.values()) + ([clock_pub] if clock_pub is not None else [])
            deadline = time.monotonic() + max(0.0, wait_s)
            while time.monotonic() < deadline and not all(p.get_subscription_count() > 0 for p in every):
                time.sleep(0.05)
            if any(p.get_subscription_count() > 0 for p in every):
                time.sleep(SETTLE_S)   # the subscribers' side of the match

            ack = Duration(seconds=ACK_TIMEOUT_S)
            t_start = time.monotonic()
            t_first = None
            last_clock = None
            for conn, log_time, raw in reader.messages():
                if t_first is None:
                    t_first = log_time
                if rate > 0:
                    delay = t_start + (log_time - t_first) * 1e-9 / rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                if clock_pub is not None and log_time != last_clock:
                    clock_pub.publish(Clock(clock=ns_to_stamp(log_time)))
                    last_clock = log_time
                pub = pubs[conn.topic]
                if conn.topic in latched and published[conn.topic]:
                    pub.wait_for_all_acked(ack)   # depth 1: delivered before the next one replaces it
                pub.publish(bytes(raw))
                published[conn.topic] += 1
            for p in every:
                p.wait_for_all_acked(ack)
            wall = time.monotonic() - t_start
        if out is not None:
            total = sum(published.values())
            span = 0.0 if t_first is None else (log_time - t_first) * 1e-9
            print(f"replayed {total} messages on {len(published)} topics: {span:.2f} sim s in {wall:.2f} wall s",
                  file=out, flush=True)
    finally:
        node.destroy_node()
        ctx.try_shutdown()
    return published


def run(args: argparse.Namespace, out=None) -> int:
    """``blind-planner replay``: 0 when the bag was replayed, 1 when it cannot be read."""
    from blind_planner.run.bag_repair import bag_problem

    out = out if out is not None else sys.stdout
    if args.rate < 0:
        print(f"--rate must be >= 0, got {args.rate:g}", file=sys.stderr)
        return EXIT_USAGE
    if args.domain_id is not None and not 0 <= args.domain_id <= MAX_DOMAIN_ID:
        print(f"--domain-id must be between 0 and {MAX_DOMAIN_ID}, got {args.domain_id}", file=sys.stderr)
        return EXIT_USAGE
    bag = bag_folder(args.bag)
    problem = bag_problem(bag)
    if problem is not None:
        hint = bag.parent if bag.name == "bag" else bag
        print(f"cannot replay {bag}: {problem}\n(a run that was killed: `blind-planner repair {hint}` rebuilds "
              f"its bag)", file=sys.stderr)
        return EXIT_FAILED
    published = replay(bag, rate=args.rate, domain_id=args.domain_id, wait_s=args.wait, out=out)
    if not args.quiet:
        for topic, n in sorted(published.items()):
            print(f"  {topic}: {n}", file=out)
    return EXIT_OK
