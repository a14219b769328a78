"""`observation_gate` node: turns ``ground_truth/pose`` into the measured ``pose`` and a per-step tick.

For every ground-truth pose (step k, stamp t_k): outside every blind box the pose is republished on
``pose`` (unchanged, or with the optional seeded noise / drops of :mod:`blind_planner.cores.gate`);
inside any blind box (closed boxes: the boundary is blind) nothing goes to ``pose``. Then, in every
case, a tick goes to ``blind_planner/gate_tick``::

    encode_json("blind_planner/tick", {"node": "observation_gate", "stamp_ns": t_k,
                                       "observed": bool, "dropped": bool})

``observed`` is True exactly when pose k was published on ``pose`` (before the tick, on a reliable
topic), so a node that has tick k with observed=False knows pose k will never come: that is how
"blind" is told from "in flight". ``dropped`` marks a random drop in an observed region. A repeated
ground-truth stamp (the simulator's resend) re-sends the same outputs without drawing new noise.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict

from geometry_msgs.msg import PoseStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from std_msgs.msg import String

from blind_planner.cores.gate import GateCore
from blind_planner.errors import ConfigError
from blind_planner.nodes.common import RECORD_QOS, STEP_QOS, load_scenario_parameter, run_node
from blind_planner.topics import GATE_TICK, GROUND_TRUTH_POSE, POSE, STATUS
from msg_adapters import encode_gate_tick, encode_json, pose_to_state, with_position
from msg_adapters.errors import MessageError

NODE_NAME = "observation_gate"
#: How many recent steps' outputs are kept to answer repeats.
REPEAT_CACHE = 256
STATUS_PERIOD_S = 1.0


class ObservationGate(Node):
    """Drops poses in blind boxes and ticks every step; see the module docstring."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.scenario = load_scenario_parameter(self)
        s = self.scenario
        params = {"noise_std": float(s["gate.noise_std"]), "drop_probability": float(s["gate.drop_probability"]),
                  "seed": int(s["gate.seed"])}
        for name, default in params.items():
            self.declare_parameter(name, default)
            params[name] = self.get_parameter(name).value
        if not isinstance(params["noise_std"], (int, float)) or not math.isfinite(params["noise_std"]) \
                or params["noise_std"] < 0:
            raise ConfigError("noise_std", f"must be a non-negative number, got {params['noise_std']!r}")
        if not isinstance(params["drop_probability"], (int, float)) or not 0 <= params["drop_probability"] < 1:
            raise ConfigError("drop_probability", f"must be in [0, 1), got {params['drop_probability']!r}")
        self.core = GateCore(s.blind_regions, float(params["noise_std"]), float(params["drop_probability"]),
                             int(params["seed"]))
        self.n = s.n
        self.repeats = 0
        self.rejected = 0
        self._cache: OrderedDict[int, tuple[PoseStamped | None, String]] = OrderedDict()
        self._last_stamp: int | None = None
        self._dirty = True
        self._last_status = -math.inf

        self.pose_pub = self.create_publisher(PoseStamped, POSE, STEP_QOS)
        self.tick_pub = self.create_publisher(String, GATE_TICK, RECORD_QOS)   # kept for a late-matching monitor
        self.status_pub = self.create_publisher(String, STATUS, RECORD_QOS)
        self.sub = self.create_subscription(PoseStamped, GROUND_TRUTH_POSE, self._on_pose, STEP_QOS)
        self.status_timer = self.create_timer(STATUS_PERIOD_S / 2.0, self._status_tick,
                                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f"{len(self.core.blind_boxes)} blind box(es) (closed); noise_std = "
                               f"{self.core.noise_std:g} m, drop_probability = {self.core.drop_probability:g}, "
                               f"seed = {params['seed']}")

    def _on_pose(self, msg: PoseStamped) -> None:
        try:
            x, stamp = pose_to_state(msg, self.n, topic=GROUND_TRUTH_POSE)
        except MessageError as exc:
            self.rejected += 1
            self._dirty = True
            self.get_logger().error(f"dropped an undecodable ground-truth pose: {exc}")
            return
        cached = self._cache.get(stamp)
        if cached is None:
            if self._last_stamp is not None and stamp < self._last_stamp:
                self.get_logger().warning(f"ground-truth stamp {stamp} ns is older than the last one "
                                          f"({self._last_stamp} ns) and not cached: processing it anyway")
            decision = self.core.filter(x)
            out, published = None, None
            if decision.observed:
                out, published = msg, x
                if self.core.noise_std > 0:
                    published = decision.x_out[: self.n]
                    out = with_position(msg, published)
            tick = encode_gate_tick(NODE_NAME, stamp, decision.observed, decision.dropped, published)
            cached = (out, tick)
            self._cache[stamp] = cached
            while len(self._cache) > REPEAT_CACHE:
                self._cache.popitem(last=False)
            self._last_stamp = stamp if self._last_stamp is None else max(stamp, self._last_stamp)
        else:
            self.repeats += 1
        self._dirty = True
        out, tick = cached
        if out is not None:
            self.pose_pub.publish(out)
        self.tick_pub.publish(tick)

    def status_payload(self) -> dict:
        level = "warn" if self.rejected else "ok"
        return {"node": NODE_NAME, "level": level, "message": "gating poses", **self.core.counters(),
                "repeats": self.repeats, "rejected": self.rejected,
                "last_stamp_ns": -1 if self._last_stamp is None else int(self._last_stamp)}

    def _status_tick(self) -> None:
        now = time.monotonic()
        if self._dirty and now - self._last_status >= STATUS_PERIOD_S:
            self.status_pub.publish(encode_json("blind_planner/status", self.status_payload()))
            self._dirty = False
            self._last_status = now


def main(args=None) -> int:
    return run_node(ObservationGate, args)


if __name__ == "__main__":
    raise SystemExit(main())
