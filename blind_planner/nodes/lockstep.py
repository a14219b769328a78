"""Per-stamp buffering for the lockstep protocol (see docs/ARCHITECTURE.md, "Time protocol").

Each downstream node processes step k once every input it needs for stamp t_k has arrived, in
stamp order, whatever order DDS delivered them in. :class:`StampBuffer` keeps one value per stamp
and forgets stamps older than the last processed one; :class:`RepeatCache` remembers the outputs
of recent steps so a resent step is answered with exactly the same messages.
"""

from __future__ import annotations

from collections import OrderedDict


class StampBuffer:
    """Values keyed by integer-nanosecond stamp; the first value for a stamp wins."""

    def __init__(self) -> None:
        self._data: dict[int, object] = {}

    def put(self, stamp_ns: int, value) -> bool:
        if stamp_ns in self._data:
            return False
        self._data[stamp_ns] = value
        return True

    def get(self, stamp_ns: int, default=None):
        return self._data.get(stamp_ns, default)

    def __contains__(self, stamp_ns: int) -> bool:
        return stamp_ns in self._data

    def latest_at_or_before(self, stamp_ns: int):
        keys = [k for k in self._data if k <= stamp_ns]
        return self._data[max(keys)] if keys else None

    def prune_before(self, stamp_ns: int) -> None:
        for k in [k for k in self._data if k < stamp_ns]:
            del self._data[k]

    def stamps(self) -> list[int]:
        return sorted(self._data)


class RepeatCache:
    """The messages published for the last ``size`` steps, to re-send on a repeat."""

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self._data: OrderedDict[int, list] = OrderedDict()

    def put(self, stamp_ns: int, messages: list) -> None:
        self._data[stamp_ns] = messages
        while len(self._data) > self.size:
            self._data.popitem(last=False)

    def get(self, stamp_ns: int) -> list | None:
        return self._data.get(stamp_ns)
