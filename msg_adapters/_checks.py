"""Shared validation for decoders."""

import math

from blind_planner.errors import MessageError


def require_finite(values, what: str, topic: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise MessageError(f"{what} contains a non-finite value ({v})", topic)


def require_frame(frame_id: str, expected: str | None, topic: str) -> None:
    if expected is not None and frame_id != expected:
        raise MessageError(f"frame_id is {frame_id!r}, expected {expected!r}", topic)
