"""What a run leaves in its folder: trajectory.csv, events.jsonl, metrics.json and a rosbag2 (MCAP).

All writers here are ROS-free (the bag takes CDR bytes as received from rclpy's raw
subscriptions), write as they go so that an interrupted run keeps what it saw, and format
deterministically so that two lockstep runs of one scenario can be compared byte for byte.
"""

from __future__ import annotations

import bisect
import csv
import json
import math
import struct
import time
from collections.abc import Iterable
from io import BytesIO
from pathlib import Path
from typing import Any

from blind_planner.files import write_text_atomic

#: Rows wait for their inputs until the true pose this many steps later has arrived, then go out
#: with empty fields (in lockstep an input that late never comes).
ROW_LAG_STEPS = 100
#: rosbag2 metadata version written (9 is what Jazzy's rosbag2 writes).
BAG_VERSION = 9
#: Wall seconds between two closed MCAP chunks: the most a SIGKILLed recorder loses (docs/ARCHITECTURE.md §6).
BAG_FLUSH_PERIOD_S = 0.5
#: Keys of the bag's ``custom_data`` (metadata.yaml and the MCAP's rosbag2 metadata record).
BAG_KEY_SCENARIO = "blind_planner.scenario"          # the resolved scenario, YAML text
BAG_KEY_SEEDS = "blind_planner.seeds"                # JSON {"gate": .., "risk": .., "sim": ..}
BAG_KEY_TIME = "blind_planner.time"                  # "sim": log times are sim time in ns (t_k = k * period)
BAG_KEY_RECORDING = "blind_planner.recording"        # "complete" or "repaired" (see run.bag_repair)


def fmt_float(v: float) -> str:
    """Shortest round-trip text of a float (``repr``), the CSV's one float format."""
    return repr(float(v))


def write_json_atomic(path: str | Path, data: Any) -> Path:
    """Write ``data`` as indented JSON via a temporary file and a rename (never a half file)."""
    return write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True, allow_nan=False) + "\n")


def _json_safe(value: Any) -> Any:
    """Replace non-finite floats by None so a record never fails to serialise."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


#: Order of events that share a stamp in the closed events.jsonl: gate, controller state, node
#: status, the pose-derived ones, then a node death (stamped with the latest sim time seen, it is the
#: last thing that happened); the run's end always comes last (see :class:`EventLog`).
EVENT_ORDER = {
    "sight_lost": 0, "sight_regained": 0,
    "tile_entered": 1, "mode_changed": 1, "dropout": 1, "dropout_recovered": 1,
    "target_reached": 3,
    "node_died": 4,
}
DEFAULT_EVENT_RANK = 2
#: The run's start (the orchestrator's, no sim time: how many steps ran before it depends on the
#: wall clock) always comes first, its end always last.
TERMINAL_EVENTS = {"recorder_unmatched": -2, "goal_published": -1, "run_end_decided": 1, "run_end": 2}
#: Events stamped with a future step (when they take effect): an unstamped event never inherits it.
SCHEDULED_EVENTS = {"goal_accepted"}


def event_sort_key(record: dict, stamp: int, seq: int) -> tuple:
    """Key of a closed events.jsonl line: start events first and end events last, then stamp, stream
    rank, node, arrival."""
    name = record.get("event")
    return (TERMINAL_EVENTS.get(name, 0), stamp, EVENT_ORDER.get(name, DEFAULT_EVENT_RANK),
            str(record.get("node", "")), seq)


class EventLog:
    """events.jsonl: one JSON object per line with the sim time of the event.

    Line keys: ``event`` (name), ``t`` (sim seconds or null), ``stamp_ns`` (int or null) and the
    event's own fields. While the run goes, lines are appended and flushed in arrival order, so a
    run that dies keeps what it saw. :meth:`close` rewrites the file (temporary file and rename) in
    stamp order: the streams of a ROS run arrive interleaved in a wall-clock-dependent way, and
    the closed file of a lockstep run must not depend on it. Ties on one stamp go by
    :data:`EVENT_ORDER`, then node name, then arrival; an event without a stamp sorts as if it had
    the stamp of the event before it (not of a :data:`SCHEDULED_EVENTS` one); the run's start
    (``recorder_unmatched``, ``goal_published``) is always first, its end (``run_end_decided``,
    ``run_end``) last (:data:`TERMINAL_EVENTS`).
    """

    def __init__(self, path: str | Path | None, sort_on_close: bool = True):
        self.path = None if path is None else Path(path)   # None: keep the events in memory only
        self.sort_on_close = sort_on_close
        self._fh = None if self.path is None else open(self.path, "w", encoding="utf-8")
        self._lines: list[tuple[tuple, str]] = []
        self._last_stamp = -1
        self._open = True
        self.count = 0

    def emit(self, event: str, stamp_ns: int | None, **fields: Any) -> dict:
        record = {"event": event, "stamp_ns": stamp_ns, "t": None if stamp_ns is None else stamp_ns / 1e9}
        record.update(_json_safe(fields))
        if self._open:
            line = json.dumps(record, sort_keys=True, separators=(",", ":")) + "\n"
            if self._fh is not None:
                self._fh.write(line)
                self._fh.flush()
            if stamp_ns is not None and event not in SCHEDULED_EVENTS:
                self._last_stamp = stamp_ns
            self._lines.append((event_sort_key(record, self._last_stamp, self.count), line))
            self.count += 1
        return record

    def _closed_order(self) -> list[str]:
        return [line for _, line in sorted(self._lines)]

    def records(self) -> list[dict]:
        """The events so far, in the closed file's order."""
        return [json.loads(line) for line in self._closed_order()]

    def close(self) -> None:
        if not self._open:
            return
        self._open = False
        if self._fh is None:
            return
        self._fh.close()
        self._fh = None
        if self.sort_on_close:
            write_text_atomic(self.path, "".join(self._closed_order()))


class TrajectoryWriter:
    """trajectory.csv: ``t,x1..xn,u1..um,observed,tile,mode``, one row per control step, stamp order.

    A row is keyed by the step stamp (integer ns) and filled from four streams: the true state,
    the applied command over [t, next t), the gate's observed flag and the controller's tile and
    mode. It is written once all four are in, or once the true pose ``lag_steps`` steps later has
    arrived, or at :meth:`close`; missing inputs are empty fields. Data for a stamp already
    written, or later than :meth:`set_end`'s stamp, is ignored (and counted in ``late``).
    """

    def __init__(self, path: str | Path | None, n: int, m: int, lag_steps: int = ROW_LAG_STEPS):
        self.path = None if path is None else Path(path)   # None: count rows, write no file
        self.n, self.m, self.lag_steps = n, m, lag_steps
        self._open = True
        self._fh = None if self.path is None else open(self.path, "w", encoding="utf-8", newline="")
        if self._fh is not None:
            self._fh.write(",".join(columns(n, m)) + "\n")
            self._fh.flush()
        self._rows: dict[int, dict[str, Any]] = {}
        self._pose_stamps: list[int] = []  # pending rows' pose stamps, ascending
        self._last_written: int | None = None
        self._end: int | None = None
        self.rows_written = 0
        self.late = 0

    @property
    def last_written(self) -> int | None:
        """Stamp of the last row written (None before the first): no input at or before it counts."""
        return self._last_written

    def _accept(self, stamp: int) -> dict | None:
        if (self._last_written is not None and stamp <= self._last_written) or (
                self._end is not None and stamp > self._end):
            self.late += 1
            return None
        return self._rows.setdefault(stamp, {})

    def add(self, stamp: int, key: str, value: Any) -> None:
        """Set one input of the row at ``stamp`` (key: x, u, observed, ctrl) unless already set."""
        row = self._accept(stamp)
        if row is None or key in row:
            return
        row[key] = value
        if key == "x":
            self._insert_pose_stamp(stamp)
        self.flush()

    def _insert_pose_stamp(self, stamp: int) -> None:
        stamps = self._pose_stamps
        if not stamps or stamp > stamps[-1]:
            stamps.append(stamp)
        else:
            bisect.insort(stamps, stamp)

    def set_end(self, stamp: int | None) -> None:
        """Freeze the table at ``stamp``: later rows are dropped, later data ignored."""
        self._end = stamp
        if stamp is not None:
            for s in [s for s in self._rows if s > stamp]:
                del self._rows[s]
            self._pose_stamps = [s for s in self._pose_stamps if s <= stamp]

    @staticmethod
    def _complete(row: dict) -> bool:
        return all(k in row for k in ("x", "u", "observed", "ctrl"))

    def pending_complete(self) -> bool:
        """True when every row not yet written has all four inputs."""
        return all(self._complete(r) for r in self._rows.values())

    def flush(self, force: bool = False) -> int:
        """Write the rows that are ready (all of them with ``force``); return how many."""
        written = 0
        while self._rows:
            head = min(self._rows)
            row = self._rows[head]
            later_poses = len(self._pose_stamps) - self._bisect_right(head)
            if not (force or self._complete(row) or later_poses >= self.lag_steps):
                break
            self._write_row(head, row)
            del self._rows[head]
            if self._pose_stamps and self._pose_stamps[0] <= head:
                self._pose_stamps = self._pose_stamps[self._bisect_right(head):]
            self._last_written = head
            written += 1
        if written and self._fh is not None:
            self._fh.flush()
        return written

    def _bisect_right(self, stamp: int) -> int:
        return bisect.bisect_right(self._pose_stamps, stamp)

    def _write_row(self, stamp: int, row: dict) -> None:
        x = row.get("x")
        u = row.get("u")
        fields = [fmt_float(stamp / 1e9)]
        fields += [fmt_float(v) for v in x] if x is not None else [""] * self.n
        fields += [fmt_float(v) for v in u] if u is not None else [""] * self.m
        obs = row.get("observed")
        fields.append("" if obs is None else ("1" if obs else "0"))
        tile, mode = row.get("ctrl", (None, None))
        fields += [_cell(tile), _cell(mode)]
        if self._fh is not None:
            self._fh.write(",".join(fields) + "\n")
        self.rows_written += 1

    def close(self) -> None:
        """Write every remaining row and close the file."""
        if not self._open:
            return
        self.flush(force=True)
        self._open = False
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _cell(value: Any) -> str:
    """A CSV cell for a tile id or mode: plain text, JSON for lists, quoted when it needs it."""
    if value is None:
        return ""
    text = value if isinstance(value, str) else json.dumps(value, separators=(",", ":"))
    if any(c in text for c in ',"\n\r'):
        text = '"' + text.replace('"', '""') + '"'
    return text


class BagWriter:
    """rosbag2 folder in MCAP storage, from serialized (CDR) messages as rclpy delivers them.

    ``topics`` maps the resolved topic name to ``(msgtype, latched)``, msgtype like
    ``geometry_msgs/msg/PoseStamped``; message definitions come from rosbags' Jazzy type store.
    Latched topics are declared with transient-local offered QoS so a player republishes them so.
    ``custom_data`` (str -> str) goes into metadata.yaml's ``custom_data`` (see :func:`bag_custom_data`).

    Crash safety: the schema and channel records go to the file first, outside any chunk, and
    :meth:`flush` (called on every write once ``flush_period_s`` wall seconds have passed, and by the
    run monitor's timer) closes the pending chunk and hands it to the OS. A recorder that is
    SIGKILLed leaves an MCAP without summary and footer whose complete chunks
    :func:`blind_planner.run.bag_repair.repair_bag` turns back into a readable bag.
    """

    def __init__(self, path: str | Path, topics: dict[str, tuple[str, bool]], version: int = BAG_VERSION,
                 custom_data: dict[str, str] | None = None, flush_period_s: float | None = BAG_FLUSH_PERIOD_S):
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.typestore = get_typestore(Stores.ROS2_JAZZY)
        self.flush_period_s = flush_period_s
        self._writer = Writer(self.path, version=version, storage_plugin=StoragePlugin.MCAP)
        for key, value in (custom_data or {}).items():
            self._writer.set_custom_data(key, value)
        self._writer.open()
        self._connections = {}
        self.counts: dict[str, int] = {}
        for topic, (msgtype, latched) in topics.items():
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=self.typestore, offered_qos_profiles=[_bag_qos(latched)])
            self.counts[topic] = 0
        self.chunks_flushed = 0
        self._last_flush = time.monotonic()
        self._write_definitions()

    def _mcap(self):
        """rosbags' MCAP storage writer when it has the internals :meth:`flush` relies on, else None."""
        storage = getattr(self._writer, "storage", None) if self._writer is not None else None
        chunk = getattr(storage, "chunk", None)
        if storage is None or not hasattr(storage, "close_chunk") or not hasattr(chunk, "bio") \
                or not hasattr(chunk, "msgs") or not hasattr(storage, "bio"):
            return None
        return storage

    def _write_definitions(self) -> None:
        """Move the schema and channel records out of the pending chunk to the file's start (MCAP
        allows them outside chunks), so that even a bag killed before its first chunk names its topics."""
        storage = self._mcap()
        if storage is None or storage.chunk.msgs:
            return
        storage.bio.write(storage.chunk.bio.getvalue())
        storage.chunk.bio = BytesIO()
        storage.bio.flush()

    def write(self, topic: str, data: bytes | memoryview, stamp_ns: int) -> None:
        """Append one CDR message with log time ``stamp_ns`` (ignored once closed)."""
        if self._writer is None:
            return
        self._writer.write(self._connections[topic], int(stamp_ns), bytes(data))
        self.counts[topic] += 1
        if self.flush_period_s is not None and time.monotonic() - self._last_flush >= self.flush_period_s:
            self.flush()

    def flush(self) -> bool:
        """Close the pending chunk (if it holds messages) and flush the file; True when a chunk went out."""
        self._last_flush = time.monotonic()
        storage = self._mcap()
        if storage is None or not storage.chunk.msgs:
            return False
        storage.close_chunk()
        storage.bio.flush()
        self.chunks_flushed += 1
        return True

    def close(self) -> None:
        """Write the summary, footer and metadata.yaml (a complete, indexed bag)."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def bag_custom_data(scenario_yaml: str, seeds: dict[str, int], recording: str = "complete") -> dict[str, str]:
    """The bag's ``custom_data``: resolved scenario (YAML text), seeds (JSON), time base, how it was written."""
    return {BAG_KEY_SCENARIO: scenario_yaml, BAG_KEY_SEEDS: json.dumps(seeds, sort_keys=True),
            BAG_KEY_TIME: "sim", BAG_KEY_RECORDING: recording}


def scenario_custom_data(scenario, recording: str = "complete") -> dict[str, str]:
    """:func:`bag_custom_data` of a :class:`~blind_planner.scenario.config.Scenario`."""
    import yaml

    seeds = {k: int(scenario[f"{k}.seed"]) for k in ("gate", "risk", "sim")}
    return bag_custom_data(yaml.safe_dump(scenario.data, sort_keys=False), seeds, recording)


# -- the bag's time line: sim time ----------------------------------------------------------------

def _cdr_little_endian(data: bytes | memoryview) -> bool:
    """Byte order of a CDR buffer from its encapsulation header (0x0001 CDR_LE, 0x0000 CDR_BE)."""
    return len(data) >= 2 and (data[1] & 1) == 1


def cdr_leading_time_ns(data: bytes | memoryview) -> int | None:
    """The ``builtin_interfaces/Time`` a CDR message starts with (``header.stamp`` of every stamped
    message, the time of a ``rosgraph_msgs/Clock``), in ns; None if too short or negative."""
    if len(data) < 12:
        return None
    sec, nsec = struct.unpack_from("<iI" if _cdr_little_endian(data) else ">iI", data, 4)
    if sec < 0 or nsec >= 1_000_000_000:
        return None
    return sec * 1_000_000_000 + nsec


def cdr_string(data: bytes | memoryview) -> str | None:
    """The text of a CDR ``std_msgs/String`` (None when malformed)."""
    if len(data) < 8:
        return None
    (size,) = struct.unpack_from("<I" if _cdr_little_endian(data) else ">I", data, 4)
    raw = bytes(data[8:8 + size])
    if len(raw) != size:
        return None
    return raw.rstrip(b"\0").decode("utf-8", errors="replace")


def json_stamp_ns(data: bytes | memoryview) -> int | None:
    """``data.stamp_ns`` of a CDR String holding a JSON envelope ``{"schema", "version", "data"}``."""
    text = cdr_string(data)
    if not text or len(text) > 16 * 2**20:
        return None
    try:
        doc = json.loads(text)
    except ValueError:
        return None
    stamp = doc.get("data", {}).get("stamp_ns") if isinstance(doc, dict) and isinstance(doc.get("data"), dict) \
        else None
    return stamp if isinstance(stamp, int) and not isinstance(stamp, bool) else None


class SimTimeline:
    """Log times of a sim-time bag (docs/ARCHITECTURE.md §6, "Bag").

    Every message is logged at its sim time: ``kind`` ``"clock"`` the clock value, ``"header"`` the
    header stamp, ``"json"`` the JSON document's ``data.stamp_ns`` (ticks, controller state, abstraction,
    policy, stamped status events), ``"goal"`` the header stamp unless 0 (0 = "the next step"),
    ``"given"`` the ``stamp_ns`` passed in (the markers' step). A message without a usable stamp (none,
    negative, or beyond ``limit_ns``, such as a wall-clock stamp) gets the latest step's sim time seen
    so far. Only ``/clock`` moves the latest step: other stamps may name a future step (a goal's, a
    ``goal_accepted`` status stamped with the step a scheduled goal change holds from).
    """

    def __init__(self, limit_ns: int | None = None):
        self.limit_ns = limit_ns
        self.latest_ns = 0

    def _usable(self, stamp: int | None) -> bool:
        return stamp is not None and stamp >= 0 and (self.limit_ns is None or stamp <= self.limit_ns)

    def stamp_of(self, kind: str, data: bytes | memoryview, stamp_ns: int | None = None) -> int | None:
        """The message's own sim stamp (None: it has none)."""
        if kind in ("clock", "header"):
            return cdr_leading_time_ns(data)
        if kind == "goal":
            stamp = cdr_leading_time_ns(data)
            return None if stamp == 0 else stamp
        if kind == "json":
            return json_stamp_ns(data)
        if kind == "given":
            return stamp_ns
        return None

    def log_time(self, kind: str, data: bytes | memoryview, stamp_ns: int | None = None) -> int:
        stamp = self.stamp_of(kind, data, stamp_ns)
        if not self._usable(stamp):
            return self.latest_ns
        if kind == "clock":
            self.latest_ns = max(self.latest_ns, stamp)
        return stamp


def _bag_qos(latched: bool):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1 if latched else 200, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=zero, avoid_ros_namespace_conventions=False)


def read_bag_counts(path: str | Path) -> dict[str, int]:
    """Messages per topic in a rosbag2 folder (read back with rosbags' Reader)."""
    from rosbags.rosbag2 import Reader

    counts: dict[str, int] = {}
    with Reader(Path(path)) as reader:
        for conn, _t, _raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    return counts


def read_bag_custom_data(path: str | Path) -> dict[str, str]:
    """The ``custom_data`` of a rosbag2 folder's metadata.yaml ({} when there is none)."""
    import yaml

    info = yaml.safe_load((Path(path) / "metadata.yaml").read_text()) or {}
    return dict((info.get("rosbag2_bagfile_information") or {}).get("custom_data") or {})


def read_trajectory(path: str | Path) -> tuple[list[str], list[list[str]]]:
    """Header and rows of a trajectory.csv as text cells (for tests and tools)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def read_events(path: str | Path) -> list[dict]:
    with open(path, encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]


def dedupe_consecutive(items: Iterable[Any]) -> list[Any]:
    """``[a, a, b, a]`` -> ``[a, b, a]``."""
    out: list[Any] = []
    for it in items:
        if not out or out[-1] != it:
            out.append(it)
    return out


def columns(n: int, m: int) -> list[str]:
    """CSV header for state dimension n and input dimension m."""
    return ["t"] + [f"x{i + 1}" for i in range(n)] + [f"u{i + 1}" for i in range(m)] + ["observed", "tile", "mode"]
