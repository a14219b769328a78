"""Per-stamp buffering for the lockstep protocol (see docs/ARCHITECTURE.md, "Time protocol").

Each downstream node processes step k once every input it needs for stamp t_k has arrived, in
stamp order, whatever order DDS delivered them in. :class:`StampBuffer` keeps one value per stamp
and forgets stamps older than the last processed one; :class:`RepeatCache` remembers the outputs
of recent steps so a resent step is answered with exactly the same messages.
"""

from __future__ import annotations

import math
from collections import OrderedDict


class StampBuffer:
    """Values keyed by integer-nanosecond stamp; the first value for a stamp wins."""

    def __init__(self) -> None:
        self._data: dict[int, object] = {}

    def put(self, stamp_ns: int, value) -> bool:
        if stamp_ns in self._data:
            return False
        self._data[stamp_ns] = value
        return True

    def get(self, stamp_ns: int, default=None):
        return self._data.get(stamp_ns, default)

    def __contains__(self, stamp_ns: int) -> bool:
        return stamp_ns in self._data

    def latest_at_or_before(self, stamp_ns: int):
        keys = [k for k in self._data if k <= stamp_ns]
        return self._data[max(keys)] if keys else None

    def prune_before(self, stamp_ns: int) -> None:
        for k in [k for k in self._data if k < stamp_ns]:
            del self._data[k]

    def stamps(self) -> list[int]:
        return sorted(self._data)


class RepeatCache:
    """The messages published for the last ``size`` steps, to re-send on a repeat."""

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self._data: OrderedDict[int, list] = OrderedDict()

    def put(self, stamp_ns: int, messages: list) -> None:
        self._data[stamp_ns] = messages
        while len(self._data) > self.size:
            self._data.popitem(last=False)

    def get(self, stamp_ns: int) -> list | None:
        return self._data.get(stamp_ns)


class StepNode:
    """Mixin for the nodes that process lockstep steps in stamp order (identification, planner,
    controller): scenario, step period, pose and abstraction buffers, and tolerant decoding.

    Subclasses (which also derive from ``rclpy.node.Node``) call :meth:`init_step_node` from
    ``__init__`` and implement ``_advance()``, which processes every step whose inputs are complete.
    """

    #: How many older versions of a latched document are kept (lockstep needs at most one).
    KEEP_VERSIONS = 2

    def init_step_node(self) -> None:
        from std_msgs.msg import String

        from blind_planner.nodes.common import RECORD_QOS, load_scenario_parameter
        from blind_planner.topics import STATUS

        self.scenario = load_scenario_parameter(self)
        self.dt_ns = self.scenario.period_ns
        self.n, self.m = self.scenario.n, self.scenario.m
        self.poses = StampBuffer()
        self.abstractions: dict = {}
        self.next_stamp = 0
        self.repeats = RepeatCache()
        self.status_pub = self.create_publisher(String, STATUS, RECORD_QOS)

    def decode(self, msg, schema: str, topic: str) -> dict | None:
        """Decode a JSON document; log and drop it (None) when it is invalid."""
        from blind_planner.errors import MessageError
        from msg_adapters import decode_json

        try:
            return decode_json(msg, schema, topic)
        except MessageError as exc:
            self.get_logger().error(f"dropped a bad message: {exc}")
            return None

    def _tick_field_ok(self, key: str, value) -> bool:
        def nonneg_int(v):
            return isinstance(v, int) and not isinstance(v, bool) and v >= 0

        if key == "observed":
            return isinstance(value, bool)
        if key.endswith("_version"):
            return nonneg_int(value)
        if key == "excitation_u":
            return value is None or (isinstance(value, list) and len(value) == self.m and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value))
        return True

    def decode_tick(self, msg, topic: str, required: tuple = ()) -> dict | None:
        """Decode a lockstep tick; None (logged) unless ``stamp_ns`` is an integer >= 0 and every
        ``required`` key is present with the right type (``observed`` a bool, ``*_version`` an
        integer >= 0, ``excitation_u`` null or m finite numbers)."""
        d = self.decode(msg, "blind_planner/tick", topic)
        if d is None:
            return None
        stamp = d.get("stamp_ns")
        bad = [k for k in required if k not in d or not self._tick_field_ok(k, d[k])]
        if not isinstance(stamp, int) or isinstance(stamp, bool) or stamp < 0 or bad:
            self.get_logger().error(f"[{topic}] dropped a tick with an invalid stamp_ns or fields {bad}: {d!r}")
            return None
        return d

    def publish_status(self, level: str, **fields) -> None:
        from msg_adapters import encode_json

        self.status_pub.publish(encode_json("blind_planner/status", {"node": self.get_name(), "level": level,
                                                                     **fields}))

    def keep_version(self, store: dict, version: int, value) -> None:
        """Store a versioned document, forgetting versions older than KEEP_VERSIONS behind it."""
        for v in [v for v in store if v < version - self.KEEP_VERSIONS]:
            del store[v]
        store[version] = value

    def on_pose(self, msg) -> None:
        from blind_planner.errors import MessageError
        from blind_planner.topics import POSE
        from msg_adapters import pose_to_state

        try:
            x, stamp = pose_to_state(msg, self.n, topic=POSE)
        except MessageError as exc:
            self.get_logger().error(f"dropped a bad pose: {exc}")
            return
        if stamp >= self.next_stamp:
            self.poses.put(stamp, x)
            self._advance()

    def decode_versioned(self, msg, schema: str, topic: str, cls, store: dict) -> bool:
        """Decode a latched, versioned document into ``cls`` and keep it in ``store`` by version.

        False (logged) when it is invalid or malformed.
        """
        d = self.decode(msg, schema, topic)
        if d is None:
            return False
        try:
            doc = cls.from_dict(d)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
            self.get_logger().error(f"[{topic}] dropped a malformed {schema}: {exc!r}")
            return False
        self.keep_version(store, doc.version, doc)
        return True

    def on_abstraction(self, msg) -> None:
        from blind_planner.abstraction.document import Abstraction
        from blind_planner.topics import ABSTRACTION

        if self.decode_versioned(msg, "blind_planner/abstraction", ABSTRACTION, Abstraction, self.abstractions):
            self._advance()

    def resend(self, stamp: int, publisher) -> bool:
        """Re-send the cached outputs of an already processed step; True if ``stamp`` is old."""
        if stamp >= self.next_stamp:
            return False
        for m in self.repeats.get(stamp) or []:
            publisher.publish(m)
        return True

    def _advance(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError
