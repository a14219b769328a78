"""Versioned JSON documents on std_msgs/String (abstraction, policy, status, lockstep ticks).

Envelope: ``{"schema": NAME, "version": INT, "data": {...}}``. Decoding checks the schema name and
version and that the payload is finite JSON (no NaN/Infinity, which Python's json would accept).
"""

import json
import math

from std_msgs.msg import String

from blind_planner.errors import MessageError

#: schema name -> version this build reads and writes.
SCHEMAS = {
    "blind_planner/abstraction": 1,
    "blind_planner/policy": 1,
    "blind_planner/status": 1,
    "blind_planner/tick": 1,
}


def _reject_constant(name: str):
    raise ValueError(f"non-finite number {name}")


def encode_json(schema: str, data: dict) -> String:
    if schema not in SCHEMAS:
        raise ValueError(f"encode_json: unknown schema {schema!r}; known: {sorted(SCHEMAS)}")
    text = json.dumps({"schema": schema, "version": SCHEMAS[schema], "data": data},
                      allow_nan=False, separators=(",", ":"), sort_keys=True)
    return String(data=text)


def decode_json(msg: String, schema: str, topic: str = "") -> dict:
    """String -> payload dict; MessageError on bad JSON, wrong schema/version or non-finite numbers."""
    try:
        doc = json.loads(msg.data, parse_constant=_reject_constant)
    except (ValueError, TypeError) as exc:
        raise MessageError(f"not valid JSON for {schema}: {exc}", topic) from None
    if not isinstance(doc, dict) or "schema" not in doc or "version" not in doc or "data" not in doc:
        raise MessageError("missing envelope keys schema/version/data", topic)
    if doc["schema"] != schema:
        raise MessageError(f"schema is {doc['schema']!r}, expected {schema!r}", topic)
    if doc["version"] != SCHEMAS[schema]:
        raise MessageError(f"unknown {schema} version {doc['version']!r} (this build reads {SCHEMAS[schema]})",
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
