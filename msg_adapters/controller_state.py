"""The controller's per-step state (mode, tile) as a ``blind_planner/status`` document.

Published on ``blind_planner/controller_state`` with ``kind: controller_state``; the run monitor
also accepts it on ``blind_planner/status``.
"""

from __future__ import annotations

from typing import NamedTuple

from std_msgs.msg import String

from ._checks import is_int, short_repr
from .errors import MessageError
from .json_msgs import decode_json, encode_json

STATUS_SCHEMA = "blind_planner/status"
KIND = "controller_state"


class ControllerState(NamedTuple):
    stamp_ns: int
    mode: str | None
    tile: int | None
    tile_blind: bool | None


def encode_controller_state(node: str, stamp_ns: int, mode: str, tile: int | None, tile_blind: bool) -> String:
    return encode_json(STATUS_SCHEMA, {"kind": KIND, "node": node, "stamp_ns": int(stamp_ns), "mode": str(mode),
                                       "tile": None if tile is None else int(tile), "tile_blind": bool(tile_blind)})


def is_controller_state(data: dict) -> bool:
    """True for a status payload that is a controller state."""
    return data.get("kind") == KIND


def controller_state_from_payload(data: dict, topic: str = "") -> ControllerState:
    """Decoded payload -> :class:`ControllerState`; MessageError on a missing or wrong-typed field
    (``stamp_ns`` an integer >= 0; ``mode`` a string, ``tile`` an integer >= 0, ``tile_blind`` a
    bool, each possibly null)."""
    stamp, mode, tile, blind = (data.get(k) for k in ("stamp_ns", "mode", "tile", "tile_blind"))
    if not is_int(stamp) or stamp < 0:
        raise MessageError(f"stamp_ns must be a non-negative integer, got {short_repr(stamp)}", topic)
    if mode is not None and not isinstance(mode, str):
        raise MessageError(f"mode must be a string, got {short_repr(mode)}", topic)
    if tile is not None and not (is_int(tile) and tile >= 0):
        raise MessageError(f"tile must be a non-negative integer, got {short_repr(tile)}", topic)
    if blind is not None and not isinstance(blind, bool):
        raise MessageError(f"tile_blind must be true or false, got {short_repr(blind)}", topic)
    return ControllerState(stamp, mode, tile, blind)


def decode_controller_state(msg: String, topic: str = "") -> ControllerState:
    return controller_state_from_payload(decode_json(msg, STATUS_SCHEMA, topic), topic)
