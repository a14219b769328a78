"""The rclpy side of the lockstep step nodes (docs/ARCHITECTURE.md §3 "Time protocol (lockstep)").

The protocol itself (which inputs make step k ready, pruning, answering repeats) is the ROS-free
:class:`blind_planner.cores.lockstep.StepJoiner`; :class:`StepNode` only decodes messages, feeds
the node's joiner and publishes.
"""

from __future__ import annotations

from blind_planner.cores.lockstep import StepJoiner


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
        self.status_pub = self.create_publisher(String, STATUS, RECORD_QOS)

    def decode(self, msg, schema: str, topic: str) -> dict | None:
        """Decode a JSON document; log and drop it (None) when it is invalid."""
        from msg_adapters import decode_json
        from msg_adapters.errors import MessageError

        try:
            return decode_json(msg, schema, topic)
        except MessageError as exc:
            self.get_logger().error(f"dropped a bad message: {exc}")
            return None

    def decode_tick(self, msg, topic: str, required: tuple = ()) -> dict | None:
        """Decode a lockstep tick with :func:`msg_adapters.ticks.decode_tick` (``required`` keys typed,
        ``excitation_u`` null or m finite numbers); None (logged) when it is invalid."""
        from msg_adapters import decode_tick
        from msg_adapters.errors import MessageError

        try:
            return decode_tick(msg, topic, required, self.m)
        except MessageError as exc:
            self.get_logger().error(f"dropped a bad tick: {exc}")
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
            self.get_logger().error(f"dropped a bad pose: {exc}")
            return
        if self.joiner.add_pose(stamp, x):
            self._advance()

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
            self.get_logger().error(f"dropped a malformed {schema}: {exc}")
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
