"""nav_msgs/Path <-> route: a list of waypoints (k, n) through tile centres and facet midpoints."""

import numpy as np
from nav_msgs.msg import Path

from ._checks import require_frame
from .pose import pose_to_state, state_to_pose
from .stamps import ns_to_stamp, stamp_to_ns


def route_to_path(points, stamp_ns: int, frame_id: str = "map", altitude: float = 0.0) -> Path:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2:
        raise ValueError(f"route_to_path: points must have shape (k, n), got {pts.shape}")
    msg = Path()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.poses = [state_to_pose(p, stamp_ns, frame_id, altitude) for p in pts]
    return msg


def path_to_route(msg: Path, n: int, frame_id: str | None = "map", topic: str = "plan"):
    """Path -> ``(points (k, n), stamp_ns)``; every pose is validated like a pose message."""
    require_frame(msg.header.frame_id, frame_id, topic)
    pts = [pose_to_state(p, n, frame_id, topic)[0] for p in msg.poses]
    arr = np.array(pts, dtype=float).reshape(len(pts), n)
    return arr, stamp_to_ns(msg.header.stamp)
