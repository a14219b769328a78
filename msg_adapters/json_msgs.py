"""Versioned JSON documents on std_msgs/String (abstraction, policy, status, lockstep ticks).

Envelope: ``{"schema": NAME, "version": INT, "data": {...}}``. Decoding bounds the text's size
(:data:`MAX_CHARS`) and bracket nesting (:data:`MAX_DEPTH`) before parsing, so no document can
exhaust the stack or memory, and rejects non-finite numbers (``NaN``, ``Infinity`` and overflowing
literals such as ``1e999``, all of which Python's json would accept) and integers outside the
64-bit range ROS fields hold.
"""

import json
import math
import re

import numpy as np
from std_msgs.msg import String

from ._checks import is_int, short_repr
from .errors import MessageError

#: schema name -> version this build reads and writes.
SCHEMAS = {
    "blind_planner/abstraction": 1,
    "blind_planner/policy": 1,
    "blind_planner/status": 1,
    "blind_planner/tick": 1,
}
#: Longest document accepted (characters); a large abstraction is a few MB.
MAX_CHARS = 16 * 1024 * 1024
#: Deepest array/object nesting accepted (the envelope counts; an abstraction needs about 8).
MAX_DEPTH = 64
#: Integers must lie in [-INT_LIMIT, INT_LIMIT).
INT_LIMIT = 2**63
#: Everything json.loads (or the checks around it) can raise on a hostile text.
_DECODE_ERRORS = (ValueError, TypeError, RecursionError, MemoryError, OverflowError)

#: A JSON string literal (escape-aware; unrolled so that matching is linear).
_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")


def _reject_constant(name: str):
    raise ValueError(f"non-finite number {name}")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"number {short_repr(text)} is out of the float range")
    return value


def nesting_depth(text: str) -> int:
    """Deepest bracket nesting of a JSON text without parsing it (string literals skipped).

    Any prefix a parser accepts has balanced-so-far brackets, so this bounds how deep it recurses.
    """
    brackets = _NOT_BRACKET.sub("", _STRING.sub("", text))
    if not brackets:
        return 0
    codes = np.frombuffer(brackets.encode("ascii"), dtype=np.uint8)
    steps = np.where((codes == ord("[")) | (codes == ord("{")), 1, -1)
    return int(np.cumsum(steps).max())


def _check_numbers(doc) -> None:
    """ValueError on a non-finite float or an integer beyond 64 bits anywhere in ``doc``."""
    stack = [doc]
    while stack:
        v = stack.pop()
        if isinstance(v, dict):
            stack.extend(v.values())
        elif isinstance(v, list):
            stack.extend(v)
        elif isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"non-finite number {v}")
        elif isinstance(v, int) and not isinstance(v, bool) and not -INT_LIMIT <= v < INT_LIMIT:
            raise ValueError(f"integer {short_repr(v)} does not fit in 64 bits")


def encode_json(schema: str, data: dict) -> String:
    if schema not in SCHEMAS:
        raise ValueError(f"encode_json: unknown schema {schema!r}; known: {sorted(SCHEMAS)}")
    text = json.dumps({"schema": schema, "version": SCHEMAS[schema], "data": data},
                      allow_nan=False, separators=(",", ":"), sort_keys=True)
    return String(data=text)


def decode_json(msg: String, schema: str, topic: str = "", max_chars: int = MAX_CHARS) -> dict:
    """String -> payload dict; MessageError (naming ``topic``) on an oversized, too deeply nested
    or invalid JSON text, non-finite numbers, or a wrong envelope, schema or version."""
    if schema not in SCHEMAS:
        raise ValueError(f"decode_json: unknown schema {schema!r}; known: {sorted(SCHEMAS)}")
    text = getattr(msg, "data", None)
    if not isinstance(text, str):
        raise MessageError(f"expected a std_msgs/String with text, got {type(msg).__name__}", topic)
    if len(text) > max_chars:
        raise MessageError(f"{schema} document is {len(text)} characters long, the limit is {max_chars}", topic)
    try:
        depth = nesting_depth(text)
        if depth > MAX_DEPTH:
            raise MessageError(f"{schema} document nests {depth} levels deep, the limit is {MAX_DEPTH}", topic)
        doc = json.loads(text, parse_constant=_reject_constant, parse_float=_finite_float)
        _check_numbers(doc)
    except MessageError:
        raise
    except _DECODE_ERRORS as exc:
        raise MessageError(f"not valid JSON for {schema}: {str(exc)[:200] or type(exc).__name__}", topic) from None
    if not isinstance(doc, dict) or "schema" not in doc or "version" not in doc or "data" not in doc:
        raise MessageError("missing envelope keys schema/version/data", topic)
    if doc["schema"] != schema:
        raise MessageError(f"schema is {short_repr(doc['schema'])}, expected {schema!r}", topic)
    version = doc["version"]
    if not is_int(version) or version != SCHEMAS[schema]:
        raise MessageError(f"unknown {schema} version {short_repr(version)} (this build reads {SCHEMAS[schema]})",
                           topic)
    if not isinstance(doc["data"], dict):
        raise MessageError("payload 'data' must be a JSON object", topic)
    return doc["data"]


def is_finite_tree(value) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(is_finite_tree(v) for v in value.values())
    if isinstance(value, list):
        return all(is_finite_tree(v) for v in value)
    return True
