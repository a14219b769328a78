"""Every conversion between ROS messages and numpy / domain objects lives here.

Decoders validate what they decode: NaN/inf, a wrong dimension, a wrong frame_id or an unknown
schema version raise :class:`blind_planner.errors.MessageError` (naming the topic when given),
which nodes log and drop: a bad message is never a crash and never a silently wrong value.
"""

from .json_msgs import decode_json, encode_json
from .path import path_to_route, route_to_path
from .pose import pose_to_state, state_to_pose
from .stamps import ns_to_stamp, stamp_to_ns
from .twist import input_to_twist, twist_to_input

__all__ = [
    "decode_json", "encode_json", "path_to_route", "route_to_path", "pose_to_state", "state_to_pose",
    "ns_to_stamp", "stamp_to_ns", "input_to_twist", "twist_to_input",
]
