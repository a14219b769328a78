"""The step nodes' side of the lockstep protocol, without ROS (docs/ARCHITECTURE.md §3).

DDS delivers the inputs of step k (ticks, pose k, latched documents) in any order, across topics.
Each step node (identification, ssp_planner, controller) must still process every step once, in
stamp order, with inputs fixed by the protocol, so a run is a pure function of scenario and seed.
:class:`StepJoiner` is that rule, shared by the three nodes: it buffers the inputs by stamp and
hands out step k only once it is complete, prunes what is no longer needed, and keeps the outputs
of processed steps to answer the simulator's resend of a step with the same messages.

No rclpy and no ROS message types here: the node shells decode messages, feed the joiner, call
their core and publish.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


class StampBuffer:
    """Values keyed by integer-nanosecond stamp; the first value for a stamp wins."""

    def __init__(self) -> None:
        self._data: dict[int, Any] = {}

    def put(self, stamp_ns: int, value: Any) -> bool:
        """Keep ``value`` for ``stamp_ns`` unless the stamp already has one; True if it was kept."""
        if stamp_ns in self._data:
            return False
        self._data[stamp_ns] = value
        return True

    def get(self, stamp_ns: int, default: Any = None) -> Any:
        return self._data.get(stamp_ns, default)

    def __contains__(self, stamp_ns: int) -> bool:
        return stamp_ns in self._data

    def latest_at_or_before(self, stamp_ns: int) -> Any:
        """The value of the newest stamp ``<= stamp_ns``, or None."""
        keys = [k for k in self._data if k <= stamp_ns]
        return self._data[max(keys)] if keys else None

    def prune_before(self, stamp_ns: int) -> None:
        """Forget every stamp older than ``stamp_ns``."""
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


@dataclass(frozen=True)
class ReadyStep:
    """The inputs of one step whose inputs are all in (what the node passes to its core)."""

    stamp: int                          #: t_k, integer nanoseconds
    ticks: Mapping[str, Mapping]        #: tick k of each required stream, by stream name
    observed: bool                      #: the tick says pose k was published
    pose: Any                           #: pose k when observed, else None
    versions: Mapping[str, int]         #: document kind -> version the ticks name (0: none yet)
    documents: Mapping[str, Any]        #: document kind -> that version's document (None for version 0)
    previous: Any = None                #: the previous-step input (identification: cmd_vel k-1), or None


class StepJoiner:
    """Joins the inputs of each lockstep step and hands out complete steps in stamp order.

    Step k (stamp ``next_stamp``) is ready when (docs/ARCHITECTURE.md §3):

    * tick k of every stream in ``ticks`` is in;
    * pose k is in, if tick k of ``observed_from`` says ``observed`` (``observed = false``: pose k
      will never come, so the step goes on without it);
      With ``pose_in_tick``, pose k is the ``pose`` field of that tick when it has one (the gate's
      measured pose, forwarded by identification): only the gate decides pose k, and a pose on
      the topic that differs from it is a *conflict* (counted in :attr:`pose_conflicts`, listed by
      :meth:`take_conflicts` for the node to log), never used;
    * for each document kind in ``documents`` (``kind -> (tick stream, version field)``) the
      version that tick names is known (version 0 means "none yet" and needs nothing);
    * with ``previous_input``, the input stamped t_{k-1} is in, when ``wait_for_previous``
      (identification in lockstep: ``cmd_vel`` k-1); otherwise the newest one at or before
      t_{k-1} is used, whatever has arrived (real-time mode).

    With ``wait_for_documents`` False (real time) a step does not wait for the document versions its
    ticks name: it gets the named version when it is in, else the newest one held (or None).

    With ``skip_lost`` (real time; one tick stream) a step whose inputs will never come is given up:
    step k is *lost* (counted in :attr:`lost_steps`, listed by :meth:`take_lost` for the node to log)
    when its tick is missing and a later tick is in, or, without ``pose_in_tick``, when its pose is
    missing and a later pose is in. The tick stream (and the pose topic) is one reliable writer, which
    delivers in order, so the missing input was dropped (a subscription that matched after it was sent,
    a history overflow); stamps off the step grid or beyond the run must be rejected before they get
    here (:func:`tick_stamp_problem`). With ``pose_in_tick`` a tick without its pose waits for the topic
    (a second publisher may be on it: no order to rely on). The steps of a gap are never processed (an
    input for them is ignored like a repeat's) and have no outputs to repeat. Lockstep never skips:
    the simulator re-sends a step until it is answered, so every input comes in the end (§3).

    Usage::

        for step in joiner.ready():
            outputs = ...              # call the core, publish
            joiner.finish(step, outputs)

    :meth:`finish` moves on to k+1, prunes what step k+1 no longer needs, and keeps ``outputs``
    (the messages to re-send) for :meth:`repeated`. Inputs stamped before ``next_stamp`` belong to
    steps already processed: :meth:`add_tick` and :meth:`add_pose` do not keep them.
    """

    #: How many versions of a document older than the newest one are kept (lockstep needs one).
    KEEP_VERSIONS = 2
    #: Topic poses kept per unprocessed stamp, and processed steps' poses remembered, for conflicts.
    MAX_TOPIC_POSES = 8
    RECENT_POSES = 256
    #: Gaps kept for :meth:`take_lost` between two calls (the count goes on).
    MAX_GAPS = 64

    def __init__(self, period_ns: int, ticks: Sequence[str], *, observed_from: str | None = None,
                 documents: Mapping[str, tuple[str, str]] | None = None, previous_input: bool = False,
                 wait_for_previous: bool = True, repeat_size: int = 256, pose_in_tick: bool = False,
                 wait_for_documents: bool = True, skip_lost: bool = False) -> None:
        if period_ns <= 0:
            raise ValueError(f"StepJoiner: period_ns must be positive, got {period_ns}")
        if not ticks:
            raise ValueError("StepJoiner: at least one tick stream is required")
        if skip_lost and len(ticks) != 1:
            raise ValueError(f"StepJoiner: skip_lost needs exactly one tick stream, got {list(ticks)}")
        self.period_ns = int(period_ns)
        self.observed_from = ticks[0] if observed_from is None else observed_from
        self.doc_refs = dict(documents or {})
        for stream in [self.observed_from] + [s for s, _ in self.doc_refs.values()]:
            if stream not in ticks:
                raise ValueError(f"StepJoiner: {stream!r} is not one of the tick streams {list(ticks)}")
        self.next_stamp = 0
        self._ticks = {name: StampBuffer() for name in ticks}
        self._poses = StampBuffer()
        self._docs: dict[str, dict[int, Any]] = {kind: {} for kind in self.doc_refs}
        self.previous_input = previous_input
        self.wait_for_previous = wait_for_previous
        self.wait_for_documents = wait_for_documents
        self.skip_lost = skip_lost
        #: Steps given up as lost (``skip_lost``).
        self.lost_steps = 0
        self._lost: list[tuple[int, int]] = []   # (first lost stamp, stamp resumed at), up to MAX_GAPS
        self._previous = StampBuffer()
        self._repeats = RepeatCache(repeat_size)
        self.pose_in_tick = pose_in_tick
        self._topic_poses: dict[int, list] = {}
        self._recent_poses: OrderedDict[int, Any] = OrderedDict()
        #: Poses on the topic that differed from the gate's pose of their step (with pose_in_tick).
        self.pose_conflicts = 0
        self._conflicts: list[tuple[int, Any, Any]] = []

    # -- inputs ---------------------------------------------------------------------------------
    def is_processed(self, stamp_ns: int) -> bool:
        """True if step ``stamp_ns`` was already processed or given up as lost (an input for it is a
        repeat, or too late)."""
        return stamp_ns < self.next_stamp

    def add_tick(self, stream: str, stamp_ns: int, tick: Mapping) -> bool:
        """Buffer tick ``stamp_ns`` of ``stream`` (the first one for a stamp wins).

        False when the step is already processed (or lost): nothing is kept, and the node answers the
        repeat with :meth:`repeated` (nothing for a lost step) or ignores it.
        """
        if self.is_processed(stamp_ns):
            return False
        self._ticks[stream].put(stamp_ns, tick)
        return True

    def add_pose(self, stamp_ns: int, x: Any) -> bool:
        """Buffer pose ``stamp_ns``; False (not kept) when the step is already processed.

        With ``pose_in_tick`` a pose for a processed step is checked against the pose that step used.
        """
        if self.is_processed(stamp_ns):
            if self.pose_in_tick and stamp_ns in self._recent_poses:
                self._check_pose(stamp_ns, self._recent_poses[stamp_ns], x)
            return False
        if self.pose_in_tick:
            kept = self._topic_poses.setdefault(stamp_ns, [])
            if any(_same_pose(k, x) for k in kept):
                pass   # the same pose again: the gate forwarding a step the simulator re-sent (§3)
            elif len(kept) < self.MAX_TOPIC_POSES:
                kept.append(x)
            else:   # a flood of different poses for one stamp: more than the gate ever sends
                self._note_conflict(stamp_ns, None, x)
        self._poses.put(stamp_ns, x)
        return True

    def _note_conflict(self, stamp_ns: int, used: Any, other: Any) -> None:
        self.pose_conflicts += 1
        if len(self._conflicts) < 64:
            self._conflicts.append((stamp_ns, used, other))

    def _check_pose(self, stamp_ns: int, used: Any, other: Any) -> None:
        if used is None or not _same_pose(used, other):
            self._note_conflict(stamp_ns, used, other)

    def take_conflicts(self) -> list[tuple[int, Any, Any]]:
        """Conflicts noted since the last call: ``(stamp, pose used, other pose)``."""
        out, self._conflicts = self._conflicts, []
        return out

    def add_input(self, stamp_ns: int, u: Any) -> None:
        """Buffer the per-step input read one step later (``cmd_vel``); the first one for a stamp wins."""
        self._previous.put(stamp_ns, u)

    def add_document(self, kind: str, version: int, doc: Any) -> None:
        """Keep version ``version`` of a latched document, forgetting those more than
        :data:`KEEP_VERSIONS` behind it (a step never names an older one: §3 "Determinism")."""
        store = self._docs[kind]
        for v in [v for v in store if v < version - self.KEEP_VERSIONS]:
            del store[v]
        store[version] = doc

    def document(self, kind: str, version: int) -> Any:
        """The kept document ``kind`` of ``version``, or None."""
        return self._docs[kind].get(version)

    def latest_document(self, kind: str) -> tuple[int, Any]:
        """``(version, document)`` of the newest kept document ``kind``; ``(0, None)`` when none."""
        store = self._docs[kind]
        if not store:
            return 0, None
        version = max(store)
        return version, store[version]

    # -- steps ----------------------------------------------------------------------------------
    def pending(self) -> ReadyStep | None:
        """Step ``next_stamp`` if all its inputs are in, else None (does not move on)."""
        return self._step_at(self.next_stamp)

    def _skip_lost(self) -> None:
        """``skip_lost``: give up step ``next_stamp`` and the following ones while they are incomplete
        and :meth:`_lost_for_good`. A missing tick jumps straight to the first buffered later tick's step
        (every step in between lacks its tick too), so a gap costs one pass whatever its length."""
        first = self.next_stamp
        while self._step_at(self.next_stamp) is None and self._lost_for_good(self.next_stamp):
            (ticks,) = self._ticks.values()
            later = [k for k in ticks.stamps() if k > self.next_stamp]
            if self.next_stamp not in ticks and later:
                steps = -(-(later[0] - self.next_stamp) // self.period_ns)   # ceil: stay on the grid
            else:
                steps = 1
            self.next_stamp += steps * self.period_ns
            self.lost_steps += steps
            for buf in (*self._ticks.values(), self._poses):
                buf.prune_before(self.next_stamp)
        if self.next_stamp != first and len(self._lost) < self.MAX_GAPS:
            self._lost.append((first, self.next_stamp))

    def _lost_for_good(self, stamp: int) -> bool:
        """True when incomplete step ``stamp`` lacks its tick and a later tick is in, or (without
        ``pose_in_tick``) lacks its pose and a later pose is in. Missing documents or previous inputs
        never make a step lost (real time does not wait for them)."""
        (ticks,) = self._ticks.values()
        if stamp not in ticks:
            return any(k > stamp for k in ticks.stamps())
        tick = ticks.get(stamp)
        if tick["observed"] and not self.pose_in_tick and stamp not in self._poses:
            return any(k > stamp for k in self._poses.stamps())
        return False

    def take_lost(self) -> list[tuple[int, int]]:
        """Gaps given up since the last call: ``(first lost stamp, stamp resumed at)``."""
        out, self._lost = self._lost, []
        return out

    def _step_at(self, stamp: int) -> ReadyStep | None:
        """Step ``stamp`` if all its inputs are in, else None."""
        if any(stamp not in buf for buf in self._ticks.values()):
            return None
        ticks = {name: buf.get(stamp) for name, buf in self._ticks.items()}
        observed = bool(ticks[self.observed_from]["observed"])
        tick_pose = ticks[self.observed_from].get("pose") if self.pose_in_tick else None
        if observed and tick_pose is None and stamp not in self._poses:
            return None
        previous = None
        if self.previous_input:
            prev = stamp - self.period_ns
            if prev >= 0 and prev not in self._previous and self.wait_for_previous:
                return None
            if prev >= 0:
                previous = self._previous.get(prev)
                if previous is None:
                    previous = self._previous.latest_at_or_before(prev)
        versions = {kind: int(ticks[stream][field]) for kind, (stream, field) in self.doc_refs.items()}
        if not self.wait_for_documents:   # real time: the named version if it is in, else the newest
            versions = {kind: v if v in self._docs[kind] else self.latest_document(kind)[0]
                        for kind, v in versions.items()}
        if any(v and v not in self._docs[kind] for kind, v in versions.items()):
            return None
        documents = {kind: self._docs[kind].get(v) for kind, v in versions.items()}
        pose = None
        if observed:
            pose = _as_pose(tick_pose) if tick_pose is not None else self._poses.get(stamp)
        return ReadyStep(stamp, ticks, observed, pose, versions, documents, previous)

    def ready(self) -> Iterator[ReadyStep]:
        """Yield every step whose inputs are complete, in stamp order.

        Call :meth:`finish` on each before taking the next (a RuntimeError otherwise). With
        ``skip_lost`` the steps whose inputs can no longer come are given up first.
        """
        while True:
            step = self.pending()
            if step is None and self.skip_lost:
                self._skip_lost()
                step = self.pending()
            if step is None:
                return
            yield step
            if not self.is_processed(step.stamp):
                raise RuntimeError(f"StepJoiner: step {step.stamp} was not finished")

    def finish(self, step: ReadyStep, outputs: list) -> None:
        """Mark ``step`` processed: cache ``outputs`` for repeats, move on to the next stamp, prune."""
        if step.stamp != self.next_stamp:
            raise RuntimeError(f"StepJoiner: finishing step {step.stamp}, expected {self.next_stamp}")
        self._repeats.put(step.stamp, outputs)
        if self.pose_in_tick:
            for other in self._topic_poses.pop(step.stamp, []):
                self._check_pose(step.stamp, step.pose, other)
            self._recent_poses[step.stamp] = step.pose
            while len(self._recent_poses) > self.RECENT_POSES:
                self._recent_poses.popitem(last=False)
            for k in [k for k in self._topic_poses if k < step.stamp]:
                del self._topic_poses[k]
        self.next_stamp = step.stamp + self.period_ns
        for buf in (*self._ticks.values(), self._poses):
            buf.prune_before(self.next_stamp)
        # step k+1 reads the input stamped t_k; the one of t_{k-1} stays as its fallback
        self._previous.prune_before(step.stamp - self.period_ns)

    def repeated(self, stamp_ns: int) -> list:
        """The outputs cached for an already processed step (empty when too old or not processed)."""
        return list(self._repeats.get(stamp_ns) or [])

    def buffered(self) -> dict[str, list[int]]:
        """Stamps currently buffered per input (tick streams, ``pose``, ``previous``): for tests and logs."""
        out = {name: buf.stamps() for name, buf in self._ticks.items()}
        out["pose"] = self._poses.stamps()
        out["previous"] = self._previous.stamps()
        return out


def tick_stamp_problem(stamp_ns: int, period_ns: int, last_ns: int) -> str | None:
    """Why a tick's ``stamp_ns`` cannot be a step's (off the grid ``k * period_ns``, or after
    ``last_ns``, the run's last step, ``Scenario.max_stamp_ns``), or None. A real-time joiner gives up
    every step before a tick it keeps, so such a stamp must be rejected before it reaches one."""
    if stamp_ns % period_ns:
        return f"stamp_ns {stamp_ns} is not a multiple of the step period {period_ns} ns"
    if stamp_ns > last_ns:
        return f"stamp_ns {stamp_ns} is after the run's last step ({last_ns} ns, sim.max_sim_time)"
    return None


def _as_pose(values: Sequence[float]) -> np.ndarray:
    return np.asarray(values, dtype=float)


def _same_pose(a: Any, b: Any) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.array_equal(a, b))
