"""geometry_msgs/TwistStamped <-> input vector u (m <= 3: linear.x, linear.y, linear.z), m/s."""

import numpy as np
from geometry_msgs.msg import TwistStamped

from ._checks import require_finite, require_frame
from .errors import MessageError
from .stamps import ns_to_stamp, stamp_to_ns

DEFAULT_FRAME = "map"


def input_to_twist(u, stamp_ns: int, frame_id: str = DEFAULT_FRAME) -> TwistStamped:
    u = np.asarray(u, dtype=float).reshape(-1)
    if not 1 <= u.shape[0] <= 3:
        raise ValueError(f"input_to_twist: input dimension must be 1..3, got {u.shape[0]}")
    msg = TwistStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    coords = list(u) + [0.0] * (3 - u.shape[0])
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = (float(c) for c in coords)
    return msg


def twist_to_input(msg: TwistStamped, m: int, frame_id: str | None = DEFAULT_FRAME, topic: str = "cmd_vel"):
    """TwistStamped -> ``(u (m,), stamp_ns)``; raises MessageError on NaN/inf, a wrong frame, or
    non-zero components beyond the input dimension (a command the vehicle cannot take)."""
    lin, ang = msg.twist.linear, msg.twist.angular
    values = (lin.x, lin.y, lin.z)
    require_finite(values + (ang.x, ang.y, ang.z), "twist", topic)
    require_frame(msg.header.frame_id, frame_id, topic)
    if any(v != 0.0 for v in values[m:]):
        raise MessageError(f"twist has non-zero linear components beyond input dimension {m}: {values}", topic)
    return np.array(values[:m], dtype=float), stamp_to_ns(msg.header.stamp)
