"""``blind-planner topics list|echo|hz``: a small topic inspector on rclpy's graph API (no ros2 CLI here).

Runs are isolated in their own ROS domain: ``--run DIR`` joins the domain of the run in DIR (from
its run.json), ``--domain-id N`` a given one; otherwise ROS_DOMAIN_ID applies. The inspector's own
node is hidden (leading underscore) and its endpoints are left out of the counts.
"""

from __future__ import annotations

import argparse
import array
import contextlib
import importlib
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``topics`` command (with list / echo / hz) to the ``blind-planner`` parser."""
    common = argparse.ArgumentParser(add_help=False)
    where = common.add_mutually_exclusive_group()
    where.add_argument("--run", metavar="DIR", help="join the ROS domain of the run in DIR (its run.json)")
    where.add_argument("--domain-id", type=int, metavar="N", help="ROS domain id (default: ROS_DOMAIN_ID)")
    common.add_argument("--wait", type=float, default=1.0, metavar="S",
                        help="seconds to let discovery settle before reading the graph (default 1)")
    p = subparsers.add_parser("topics", help="list topics, print their messages, or measure their rate")
    sub = p.add_subparsers(dest="topics_command", required=True, metavar="ACTION")
    sub.add_parser("list", parents=[common], help="topics with type, publisher and subscriber counts")
    e = sub.add_parser("echo", parents=[common], help="print the messages of a topic")
    e.add_argument("topic")
    e.add_argument("-n", "--count", type=int, default=0, metavar="N", help="stop after N messages (0: never)")
    e.add_argument("--timeout", type=float, default=0.0, metavar="S",
                   help="give up after S seconds without the topic or the N messages (0: never)")
    h = sub.add_parser("hz", parents=[common], help="message rate of a topic over a window")
    h.add_argument("topic")
    h.add_argument("--window", type=float, default=5.0, metavar="S", help="measuring window in seconds (default 5)")
    h.add_argument("--windows", type=int, default=1, metavar="K", help="windows to report (0: until Ctrl-C)")
    h.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for the topic to appear (default 10)")
    return p


# -- message import and formatting --------------------------------------------------------------

def import_message(type_name: str) -> type:
    """Message class from ``pkg/msg/Type`` (or ``pkg/Type``); ImportError names what is missing."""
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        get_message = None
    if get_message is not None:
        return get_message(type_name)
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ImportError(f"bad message type name {type_name!r} (expected pkg/msg/Type)")
    pkg, kind, name = parts
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise ImportError(f"message type {type_name} is not installed (no {name} in Python module {pkg}.{kind})"
                          ) from None


def _is_message(value: Any) -> bool:
    return hasattr(type(value), "get_fields_and_field_types")


def _scalar(value: Any) -> str:
    if type(value).__module__ == "numpy" and hasattr(value, "item"):  # numpy scalar (float64 is a float)
        value = value.item()
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return "'" + value.replace("'", "''") + "'"
    if isinstance(value, bytes):
        return str(value[0]) if len(value) == 1 else "[" + ", ".join(str(b) for b in value) + "]"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else (".nan" if math.isnan(value) else
                                                          (".inf" if value > 0 else "-.inf"))
    return str(value)


def _is_sequence(value: Any) -> bool:
    return isinstance(value, (list, tuple, array.array)) or type(value).__name__ == "ndarray"


def format_message(msg: Any, indent: int = 0) -> str:
    """A readable YAML-like dump of a message: nested messages indented, sequences as lists."""
    return "\n".join(_field_lines(msg, indent))


def _field_lines(msg: Any, indent: int) -> list[str]:
    pad = " " * indent
    lines: list[str] = []
    for field in msg.get_fields_and_field_types():
        value = getattr(msg, field)
        if _is_message(value):
            lines.append(f"{pad}{field}:")
            lines += _field_lines(value, indent + 2)
        elif _is_sequence(value):
            items = list(value)
            if not items:
                lines.append(f"{pad}{field}: []")
            elif _is_message(items[0]):
                lines.append(f"{pad}{field}:")
                for item in items:
                    sub = _field_lines(item, indent + 4)
                    if sub:
                        sub[0] = f"{pad}  - " + sub[0].lstrip()
                    else:
                        sub = [f"{pad}  - {{}}"]
                    lines += sub
            else:
                lines.append(f"{pad}{field}: [" + ", ".join(_scalar(v) for v in items) + "]")
        else:
            lines.append(f"{pad}{field}: {_scalar(value)}")
    return lines


# -- ROS plumbing ------------------------------------------------------------------------------

def resolve_domain(args: argparse.Namespace) -> int | None:
    """Domain id from --run DIR (run.json), --domain-id, or None (ROS_DOMAIN_ID / default)."""
    if getattr(args, "run", None):
        info_path = Path(args.run) / "run.json"
        try:
            info = json.loads(info_path.read_text())
            return int(info["domain_id"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"cannot read the run's domain id from {info_path}: {exc}") from None
    return getattr(args, "domain_id", None)


@contextlib.contextmanager
def graph_node(domain_id: int | None) -> Iterator[tuple[Any, Any]]:
    """A hidden rclpy node in a context of its own, with an executor; shut down on exit."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    node = executor = None
    try:
        node = Node(f"_blind_planner_topics_{os.getpid()}", context=ctx, enable_rosout=False,
                    start_parameter_services=False)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        yield node, executor
    finally:
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.destroy_node()
        ctx.try_shutdown()


def _spin_for(executor, seconds: float) -> None:
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        executor.spin_once(timeout_sec=min(0.05, left))


def normalize_topic(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def endpoint_counts(node, topic: str) -> tuple[int, int]:
    """(publishers, subscribers) on ``topic``, not counting ``node``'s own endpoints."""
    me = node.get_name()
    pubs = [i for i in node.get_publishers_info_by_topic(topic) if i.node_name != me]
    subs = [i for i in node.get_subscriptions_info_by_topic(topic) if i.node_name != me]
    return len(pubs), len(subs)


def topic_types(node, topic: str) -> list[str]:
    for name, types in node.get_topic_names_and_types():
        if name == topic:
            return list(types)
    return []


def compatible_qos(node, topic: str, depth: int = 100):
    """A subscription QoS every current publisher can serve (reliable / transient-local when all offer it)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    infos = [i for i in node.get_publishers_info_by_topic(topic) if i.node_name != node.get_name()]
    reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
    latched = bool(infos) and all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _wait_for_type(node, executor, topic: str, timeout_s: float) -> str | None:
    start = time.monotonic()
    while True:
        types = topic_types(node, topic)
        if types:
            return types[0]
        if timeout_s and time.monotonic() - start >= timeout_s:
            return None
        executor.spin_once(timeout_sec=0.05)


# -- actions -----------------------------------------------------------------------------------

def _foreign_topics(node) -> list[tuple[str, tuple[int, int]]]:
    return [(name, counts) for name, _ in sorted(node.get_topic_names_and_types())
            if (counts := endpoint_counts(node, name)) != (0, 0)]


def _settle(node, executor, wait_s: float, quiet_s: float = 0.5, extra_s: float = 4.0) -> None:
    """Spin at least ``wait_s``; then, up to ``extra_s`` more, until other participants' topics are
    seen and unchanged for ``quiet_s`` (discovery occasionally takes a few seconds under Fast DDS)."""
    _spin_for(executor, wait_s)
    cap = time.monotonic() + extra_s
    last = _foreign_topics(node)
    changed = time.monotonic()
    while time.monotonic() < cap:
        if last and time.monotonic() - changed >= quiet_s:
            return
        _spin_for(executor, 0.1)
        now = _foreign_topics(node)
        if now != last:
            last, changed = now, time.monotonic()


def do_list(args: argparse.Namespace, node, executor, out) -> int:
    _settle(node, executor, args.wait)
    rows = []
    for name, types in sorted(node.get_topic_names_and_types()):
        pubs, subs = endpoint_counts(node, name)
        if pubs == 0 and subs == 0:
            continue
        rows.append((name, ", ".join(types), f"{pubs} publisher{'s' if pubs != 1 else ''}",
                     f"{subs} subscriber{'s' if subs != 1 else ''}"))
    if not rows:
        print("no topics", file=out)
        return EXIT_OK
    widths = [max(len(r[i]) for r in rows) for i in range(2)]
    for r in rows:
        print(f"{r[0].ljust(widths[0])}  {r[1].ljust(widths[1])}  {r[2]}, {r[3]}", file=out)
    return EXIT_OK


def _message_class_of(node, executor, topic: str, timeout: float):
    """Wait for ``topic`` to appear and import its message class; None (reason on stderr) if not."""
    type_name = _wait_for_type(node, executor, topic, timeout)
    if type_name is None:
        print(f"topic {topic} did not appear within {timeout:g} s", file=sys.stderr)
        return None
    try:
        return import_message(type_name)
    except ImportError as exc:
        print(exc, file=sys.stderr)
        return None


def do_echo(args: argparse.Namespace, node, executor, out) -> int:
    topic = normalize_topic(args.topic)
    start = time.monotonic()
    cls = _message_class_of(node, executor, topic, args.timeout)
    if cls is None:
        return EXIT_FAILED
    _spin_for(executor, min(args.wait, 0.5))  # let the other publishers of the topic show up
    received: list[Any] = []
    node.create_subscription(cls, topic, received.append, compatible_qos(node, topic))
    printed = 0
    while not args.count or printed < args.count:
        if args.timeout and time.monotonic() - start >= args.timeout:
            print(f"timeout: {printed} message(s) on {topic} within {args.timeout:g} s", file=sys.stderr)
            return EXIT_FAILED
        executor.spin_once(timeout_sec=0.05)
        while received and (not args.count or printed < args.count):
            print(format_message(received.pop(0)), file=out)
            print("---", file=out, flush=True)
            printed += 1
    return EXIT_OK


def rate_stats(times: list[float]) -> dict | None:
    """Rate and interval statistics of arrival times (seconds); None with fewer than two."""
    if len(times) < 2:
        return None
    gaps = [b - a for a, b in zip(times, times[1:])]
    return {"rate_hz": (len(times) - 1) / (times[-1] - times[0]) if times[-1] > times[0] else math.inf,
            "min_s": min(gaps), "max_s": max(gaps), "std_s": statistics.pstdev(gaps), "count": len(times)}


def do_hz(args: argparse.Namespace, node, executor, out) -> int:
    topic = normalize_topic(args.topic)
    cls = _message_class_of(node, executor, topic, args.timeout)
    if cls is None:
        return EXIT_FAILED
    times: list[float] = []
    node.create_subscription(cls, topic, lambda _data: times.append(time.monotonic()),
                             compatible_qos(node, topic), raw=True)
    any_messages = False
    done = 0
    while not args.windows or done < args.windows:
        times.clear()
        _spin_for(executor, args.window)
        stats = rate_stats(list(times))
        if stats is None:
            print(f"{topic}: {len(times)} message(s) in {args.window:g} s, rate unknown", file=out, flush=True)
        else:
            any_messages = True
            print(f"{topic}: average rate {stats['rate_hz']:.3f} Hz  min {stats['min_s']:.4f} s  "
                  f"max {stats['max_s']:.4f} s  std dev {stats['std_s']:.5f} s  window {stats['count']}",
                  file=out, flush=True)
        done += 1
    return EXIT_OK if any_messages else EXIT_FAILED


def run(args: argparse.Namespace, out=None) -> int:
    """Run ``topics <action>``; Ctrl-C ends it quietly with status 0."""
    out = out if out is not None else sys.stdout
    try:
        domain = resolve_domain(args)
    except ValueError as exc:
        print(exc, file=sys.stderr)
        return EXIT_USAGE
    if getattr(args, "run", None):  # runs discover on localhost only; match them
        from blind_planner.run.ros_env import PROFILE_FILE_NAME
        from blind_planner.run.run_state import mark_stale

        profile = Path(args.run) / "ros_log" / PROFILE_FILE_NAME   # the run's UDP-only transport, if it has one
        if profile.exists() and os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") == "rmw_fastrtps_cpp":
            os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile.resolve())
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        else:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

        stale = mark_stale(args.run)
        if stale is not None:
            print(f"warning: the run in {args.run} was killed (orchestrator pid {stale.get('pid')} is gone; run.json "
                  f"marked stale): its domain may now belong to another run", file=sys.stderr)
    action = {"list": do_list, "echo": do_echo, "hz": do_hz}[args.topics_command]
    try:
        with graph_node(domain) as (node, executor):
            return action(args, node, executor, out)
    except KeyboardInterrupt:
        return EXIT_OK
