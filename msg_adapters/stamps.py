"""builtin_interfaces/Time and rosgraph_msgs/Clock <-> integer nanoseconds (exact, so stamps can key
lockstep steps)."""

from builtin_interfaces.msg import Time
from rosgraph_msgs.msg import Clock

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    if ns < 0:
        raise ValueError(f"ns_to_stamp: time must be non-negative, got {ns}")
    return Time(sec=int(ns // NS_PER_S), nanosec=int(ns % NS_PER_S))


def ns_to_clock(ns: int) -> Clock:
    """Sim time ``ns`` -> a ``/clock`` message."""
    return Clock(clock=ns_to_stamp(ns))


def clock_to_ns(msg: Clock) -> int:
    return stamp_to_ns(msg.clock)


def ns_to_s(ns: int) -> float:
    return ns / NS_PER_S


def s_to_ns(seconds: float) -> int:
    return int(round(seconds * NS_PER_S))
