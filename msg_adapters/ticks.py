"""Lockstep ticks on std_msgs/String (schema ``blind_planner/tick``; docs/ARCHITECTURE.md, "Time protocol").

Each node that takes part in a step publishes one tick per step, naming itself and the step's
``stamp_ns``: the observation gate ``{observed, dropped, pose}``, identification ``{observed,
abstraction_version, excitation_u, tile, pose}``, the planner ``{policy_version}``.

``pose`` is the measured position the gate published on ``pose`` for that step (null when it
published none): the step nodes take pose k from the gate's tick k (forwarded by identification),
so a second publisher on ``pose`` cannot replace the gate's poses; a pose on the topic that differs
from the tick's is a counted, logged conflict (docs/ARCHITECTURE.md §3).
"""

from __future__ import annotations

from typing import NamedTuple

from std_msgs.msg import String

from ._checks import is_int, is_number, short_repr
from .errors import MessageError
from .json_msgs import decode_json, encode_json

TICK_SCHEMA = "blind_planner/tick"


class GateTick(NamedTuple):
    stamp_ns: int
    observed: bool
    dropped: bool


def _pose_field(pose) -> list[float] | None:
    return None if pose is None else [float(v) for v in pose]


def encode_gate_tick(node: str, stamp_ns: int, observed: bool, dropped: bool, pose=None) -> String:
    """``pose``: the position ``(n,)`` published on ``pose`` for this step, or None."""
    return encode_json(TICK_SCHEMA, {"node": node, "stamp_ns": int(stamp_ns), "observed": bool(observed),
                                     "dropped": bool(dropped), "pose": _pose_field(pose)})


def encode_identification_tick(node: str, stamp_ns: int, observed: bool, abstraction_version: int,
                               excitation_u, tile: int | None, pose=None, tile_model: dict | None = None) -> String:
    """``excitation_u``: the input ``(m,)`` the controller must play to identify the tile, or None;
    ``pose``: the gate's pose of this step (forwarded from its tick), or None; ``tile_model`` (real
    time): the identified model of ``tile`` as a JSON dict (``A``, ``B``, ``c``, ``x_ref``), added
    only when given."""
    payload = {"node": node, "stamp_ns": int(stamp_ns), "observed": bool(observed),
               "abstraction_version": int(abstraction_version),
               "excitation_u": None if excitation_u is None else [float(v) for v in excitation_u],
               "tile": None if tile is None else int(tile), "pose": _pose_field(pose)}
    if tile_model is not None:
        payload["tile_model"] = tile_model
    return encode_json(TICK_SCHEMA, payload)


def encode_planner_tick(node: str, stamp_ns: int, policy_version: int) -> String:
    return encode_json(TICK_SCHEMA, {"node": node, "stamp_ns": int(stamp_ns), "policy_version": int(policy_version)})


def _field_ok(key: str, value, m: int | None, n: int | None = None) -> bool:
    if key in ("observed", "dropped"):
        return isinstance(value, bool)
    if key.endswith("_version"):
        return is_int(value) and value >= 0
    if key == "tile":
        return value is None or (is_int(value) and value >= 0)
    if key == "excitation_u":
        return value is None or (isinstance(value, list) and (m is None or len(value) == m)
                                 and all(is_number(v) for v in value))
    if key == "pose":
        return value is None or (isinstance(value, list) and (len(value) == n if n else 0 < len(value) <= 3)
                                 and all(is_number(v) for v in value))
    return True


def decode_tick(msg: String, topic: str, required: tuple[str, ...] = (), m: int | None = None,
                n: int | None = None) -> dict:
    """Tick -> its payload dict; MessageError unless ``stamp_ns`` is an integer >= 0 and every
    ``required`` key is present with the right type (``observed``/``dropped`` a bool, ``*_version``
    an integer >= 0, ``tile`` null or an integer >= 0, ``excitation_u`` null or ``m`` numbers, and
    ``pose``, when present, null or ``n`` finite numbers)."""
    d = decode_json(msg, TICK_SCHEMA, topic)
    stamp = d.get("stamp_ns")
    bad = [k for k in required if k not in d or not _field_ok(k, d[k], m)]
    if "pose" in d and not _field_ok("pose", d["pose"], m, n):   # optional, but typed (n numbers) when present
        bad.append("pose")
    if not is_int(stamp) or stamp < 0 or bad:
        raise MessageError(f"tick with an invalid stamp_ns or fields {bad}: {short_repr(d)}", topic)
    return d


def decode_gate_tick(msg: String, topic: str) -> GateTick:
    """Gate tick -> :class:`GateTick` (``dropped`` defaults to False); MessageError when malformed."""
    d = decode_tick(msg, topic, ("observed",))
    dropped = d.get("dropped", False)
    if not isinstance(dropped, bool):
        raise MessageError(f"dropped must be true or false, got {short_repr(dropped)}", topic)
    return GateTick(d["stamp_ns"], d["observed"], dropped)
