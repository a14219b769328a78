"""Every conversion between ROS messages and numpy / domain objects lives here.

Depends on ROS message packages, numpy and its own :mod:`msg_adapters.errors` only, never on
blind_planner. Decoders validate what they decode: NaN/inf, a wrong dimension, a wrong frame_id,
malformed or oversized JSON, a wrong-typed field or an unknown schema version raise
:class:`msg_adapters.errors.MessageError` (naming the topic when given), which nodes log and drop:
a bad message is never a crash and never a silently wrong value.

Names are imported on first use, so ``msg_adapters.errors`` (which blind_planner's ROS-free code
imports) loads no message package.
"""

from __future__ import annotations

import importlib

_MODULES = {
    "errors": ["MessageError"],
    "json_msgs": ["decode_json", "encode_json"],
    "path": ["path_to_route", "route_to_path"],
    "pose": ["pose_to_state", "state_to_pose", "with_position"],
    "odometry": ["odometry_to_state", "state_to_odometry"],
    "stamps": ["clock_to_ns", "ns_to_clock", "ns_to_stamp", "stamp_to_ns"],
    "twist": ["input_to_twist", "twist_to_input"],
    "ticks": ["GateTick", "decode_gate_tick", "decode_tick", "encode_gate_tick", "encode_identification_tick",
              "encode_planner_tick"],
    "controller_state": ["ControllerState", "controller_state_from_payload", "decode_controller_state",
                         "encode_controller_state", "is_controller_state"],
}
_EXPORTS = {name: module for module, names in _MODULES.items() for name in names}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
