"""geometry_msgs/PoseStamped <-> state vector x (n = 2 or 3: planar position, optional third axis).

The state is the position in the ``map`` frame; for a planar (n = 2) state the message's z carries
the flight altitude, which is not part of the state.
"""

import copy

import numpy as np
from geometry_msgs.msg import PoseStamped

from ._checks import require_finite, require_frame
from .stamps import ns_to_stamp, stamp_to_ns

DEFAULT_FRAME = "map"


def state_to_pose(x, stamp_ns: int, frame_id: str = DEFAULT_FRAME, altitude: float = 0.0) -> PoseStamped:
    """State ``x`` ``(n,)`` with n in {1, 2, 3} -> PoseStamped (identity orientation)."""
    x = np.asarray(x, dtype=float).reshape(-1)
    if not 1 <= x.shape[0] <= 3:
        raise ValueError(f"state_to_pose: state dimension must be 1..3, got {x.shape[0]}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"state_to_pose: non-finite state {x}")
    msg = PoseStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    coords = list(x) + [0.0] * (3 - x.shape[0])
    if x.shape[0] < 3:
        coords[2] = float(altitude)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(c) for c in coords)
    msg.pose.orientation.w = 1.0
    return msg


def pose_to_state(msg: PoseStamped, n: int, frame_id: str | None = DEFAULT_FRAME, topic: str = "pose"):
    """PoseStamped -> ``(x (n,), stamp_ns)``; raises MessageError on NaN/inf or a wrong frame."""
    p = msg.pose.position
    values = (p.x, p.y, p.z)
    require_finite(values, "position", topic)
    require_frame(msg.header.frame_id, frame_id, topic)
    if not 1 <= n <= 3:
        raise ValueError(f"pose_to_state: state dimension must be 1..3, got {n}")
    return np.array(values[:n], dtype=float), stamp_to_ns(msg.header.stamp)


def with_position(msg: PoseStamped, x) -> PoseStamped:
    """A copy of ``msg`` whose first ``len(x)`` position coordinates are ``x`` (all else kept)."""
    x = np.asarray(x, dtype=float).reshape(-1)
    if x.shape[0] > 3:
        raise ValueError(f"with_position: at most 3 coordinates, got {x.shape[0]}")
    out = copy.deepcopy(msg)
    for axis, value in zip(("x", "y", "z"), x):
        setattr(out.pose.position, axis, float(value))
    return out
