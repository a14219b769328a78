"""nav_msgs/Odometry <-> (state x, velocity v): the simulator's ``ground_truth/odom``.

The pose part is exactly :func:`msg_adapters.pose.state_to_pose`'s (header, position with the
altitude as z for a planar state, identity orientation); the twist's linear part carries the
velocity (m/s, map frame, missing axes zero).
"""

import numpy as np
from nav_msgs.msg import Odometry

from ._checks import require_finite, require_frame
from .pose import DEFAULT_FRAME, state_to_pose
from .stamps import stamp_to_ns

DEFAULT_CHILD_FRAME = "base_link"


def state_to_odometry(x, velocity, stamp_ns: int, frame_id: str = DEFAULT_FRAME, altitude: float = 0.0,
                      child_frame_id: str = DEFAULT_CHILD_FRAME) -> Odometry:
    """State ``x`` and velocity ``v`` (each 1..3 components) -> Odometry."""
    v = np.asarray(velocity, dtype=float).reshape(-1)
    if not 1 <= v.shape[0] <= 3:
        raise ValueError(f"state_to_odometry: velocity dimension must be 1..3, got {v.shape[0]}")
    pose = state_to_pose(x, stamp_ns, frame_id, altitude)
    msg = Odometry()
    msg.header = pose.header
    msg.child_frame_id = child_frame_id
    msg.pose.pose = pose.pose
    coords = list(v) + [0.0] * (3 - v.shape[0])
    msg.twist.twist.linear.x, msg.twist.twist.linear.y, msg.twist.twist.linear.z = (float(c) for c in coords)
    return msg


def odometry_to_state(msg: Odometry, n: int, frame_id: str | None = DEFAULT_FRAME, topic: str = "odom"):
    """Odometry -> ``(x (n,), v (n,), stamp_ns)``; MessageError on NaN/inf or a wrong frame."""
    p, lin = msg.pose.pose.position, msg.twist.twist.linear
    position, velocity = (p.x, p.y, p.z), (lin.x, lin.y, lin.z)
    require_finite(position, "position", topic)
    require_finite(velocity, "velocity", topic)
    require_frame(msg.header.frame_id, frame_id, topic)
    if not 1 <= n <= 3:
        raise ValueError(f"odometry_to_state: state dimension must be 1..3, got {n}")
    return (np.array(position[:n], dtype=float), np.array(velocity[:n], dtype=float),
            stamp_to_ns(msg.header.stamp))
