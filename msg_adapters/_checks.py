"""Shared validation for decoders."""

import math
import reprlib

from .errors import MessageError

_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 80
_REPR.maxlist = _REPR.maxdict = 8
_REPR.maxlevel = 3


def short_repr(value) -> str:
    """A bounded repr for error messages (a bad message may be megabytes long)."""
    return _REPR.repr(value)


def require_finite(values, what: str, topic: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise MessageError(f"{what} contains a non-finite value ({v})", topic)


def require_frame(frame_id: str, expected: str | None, topic: str) -> None:
    if expected is not None and frame_id != expected:
        raise MessageError(f"frame_id is {short_repr(frame_id)}, expected {expected!r}", topic)


def is_int(value) -> bool:
    """A JSON integer (``bool`` is not one)."""
    return isinstance(value, int) and not isinstance(value, bool)


def is_number(value) -> bool:
    """A finite JSON number (``bool`` is not one)."""
    if isinstance(value, bool):
        return False
    return isinstance(value, int) or (isinstance(value, float) and math.isfinite(value))
