"""The controller's control periods in real time, without ROS (docs/ARCHITECTURE.md §3 "Real time").

In real time the simulator steps on its own wall clock and applies, at each step, the newest command
it has. The controller must therefore command every period from what it has, and never wait for
the identification → planner chain:

* period k begins when the controller learns that step k exists (``/clock`` = t_k, or the gate's
  tick k if that comes first);
* it is commanded as soon as the gate's tick k (observed flag and pose k) and the identification's
  tick k (the excitation request for step k) are both in, or, at the latest, ``wait_s`` wall seconds
  after it began, with whatever is there (no pose: the step is treated as a missing pose; no
  identification tick: the newest excitation request stands);
* the abstraction and the policy are the newest ones received (a policy for an older abstraction
  names tiles that may be gone: the controller then holds, i.e. keeps station, until the replan
  arrives);
* a period that has not been commanded when a newer one begins is skipped (counted), never queued;
* period 0 has no deadline: the simulator waits for its command (it arms the flight, resending
  step 0 until then), so it is commanded only with both ticks in, once the whole chain is up.

:class:`PeriodAssembler` holds these rules; :class:`LatencyStats` the per-period latencies that go to
metrics.json. The wall clock is injected, so all of it is tested without sleeping.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Period:
    """What the controller has for period k when it commands it."""

    stamp: int                        #: t_k, integer nanoseconds
    observed: bool                    #: the gate's tick k said observed (False also when it did not come)
    pose: np.ndarray | None           #: pose k (from the gate's tick), or None
    excitation_u: np.ndarray | None   #: the newest excitation request (identification tick k when in)
    tile_model: Any                   #: the identification's model of the current tile (newest tick), or None
    gate_tick: bool                   #: the gate's tick k was in
    identification_tick: bool         #: the identification's tick k was in
    began_s: float                    #: wall time (s) the period began

    @property
    def complete(self) -> bool:
        """Not commanded at the deadline for want of a tick (the gate's, or an identification tick it
        waited for)."""
        return self.gate_tick and (self.identification_tick or not self.waited_for_identification)

    waited_for_identification: bool = True   #: False: the gate's tick was enough (not identifying)


class LatencyStats:
    """Per-period controller latency (wall seconds from the period's start to its command)."""

    def __init__(self, keep: int = 100_000) -> None:
        self.keep = keep
        self._values: list[float] = []
        self.count = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        self.count += 1
        self.max_s = max(self.max_s, float(seconds))
        if len(self._values) < self.keep:
            self._values.append(float(seconds))

    def summary(self) -> dict[str, float | int | None]:
        """``{periods, p50_ms, p99_ms, max_ms}`` (None without periods)."""
        if not self._values:
            return {"periods": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
        v = np.asarray(self._values)
        return {"periods": self.count, "p50_ms": float(np.percentile(v, 50) * 1e3),
                "p99_ms": float(np.percentile(v, 99) * 1e3), "max_ms": self.max_s * 1e3}


class PeriodAssembler:
    """Collects the inputs of the current control period and says when to command it (see module doc).

    ``period_ns`` the step period; ``wait_s`` the longest wall time a period waits for its ticks.
    """

    def __init__(self, period_ns: int, wait_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if period_ns <= 0:
            raise ValueError(f"PeriodAssembler: period_ns must be positive, got {period_ns}")
        if not wait_s >= 0:
            raise ValueError(f"PeriodAssembler: wait_s must be >= 0, got {wait_s}")
        self.period_ns = int(period_ns)
        self.wait_s = float(wait_s)
        self.clock = clock
        self.current: int | None = None          #: stamp of the period being assembled
        self.began_s = 0.0
        self.commanded: int = -1                  #: stamp of the newest commanded period
        self._gate: dict[int, tuple[bool, Any]] = {}
        self._ident: dict[int, Any] = {}
        self._excitation: tuple[int, Any] = (-1, None)   # newest identification tick's request
        self._tile_model: Any = None                      # and its tile model
        self.skipped = 0      #: periods that began but were never commanded (a newer one began first)
        self.forced = 0       #: periods commanded at the deadline with a tick missing
        self.latency = LatencyStats()

    # -- inputs ---------------------------------------------------------------------------------
    def begin(self, stamp_ns: int) -> bool:
        """Step ``stamp_ns`` exists (``/clock`` or a tick): start its period; True if it is new."""
        stamp_ns = int(stamp_ns)
        if stamp_ns <= self.commanded or (self.current is not None and stamp_ns <= self.current):
            return False
        if self.current is not None:
            self.skipped += 1
        self.current, self.began_s = stamp_ns, self.clock()
        for buf in (self._gate, self._ident):
            for k in [k for k in buf if k < stamp_ns]:
                del buf[k]
        return True

    def add_gate_tick(self, stamp_ns: int, observed: bool, pose: Any) -> None:
        """The gate's tick: ``observed`` and pose k (``(n,)`` or None)."""
        stamp_ns = int(stamp_ns)
        if stamp_ns <= self.commanded:
            return
        self.begin(stamp_ns)
        self._gate.setdefault(stamp_ns, (bool(observed), None if pose is None else np.asarray(pose, dtype=float)))

    def add_identification_tick(self, stamp_ns: int, excitation_u: Any, tile_model: Any = None) -> None:
        """The identification's tick: the excitation request for step ``stamp_ns`` (or None) and the
        model of the tile it is in (or None)."""
        stamp_ns = int(stamp_ns)
        u = None if excitation_u is None else np.asarray(excitation_u, dtype=float)
        if stamp_ns > self._excitation[0]:
            self._excitation = (stamp_ns, u)
            self._tile_model = tile_model
        if stamp_ns > self.commanded:
            self._ident.setdefault(stamp_ns, u)

    @property
    def identifying(self) -> bool:
        """The newest identification tick requested an excitation input."""
        return self._excitation[1] is not None

    # -- the period -----------------------------------------------------------------------------
    def deadline_s(self) -> float | None:
        """Wall time at which the current period is commanded at the latest (None: none pending)."""
        return None if self.current is None else self.began_s + self.wait_s

    def due(self, needs_identification: Callable[[Any], bool] | None = None) -> Period | None:
        """The current period when it is complete or its deadline has passed, else None.

        ``needs_identification(pose)`` (pose k, or None) says whether this period must wait for the
        identification's tick (an excitation request may come); when it says False the gate's tick is
        enough. The caller commands the period and then calls :meth:`done`.
        """
        k = self.current
        if k is None:
            return None
        have_gate, have_ident = k in self._gate, k in self._ident
        if k == 0 and not (have_gate and have_ident):
            return None   # step 0 arms the simulator: only a command made with both ticks starts the flight
        enough = have_gate and (have_ident or (needs_identification is not None
                                                and not needs_identification(self._gate[k][1])))
        if not enough and self.clock() < self.began_s + self.wait_s:
            return None
        observed, pose = self._gate.get(k, (False, None))
        excitation = self._ident[k] if have_ident else self._excitation[1]
        return Period(k, observed, pose if observed else None, excitation, self._tile_model, have_gate, have_ident,
                      self.began_s, waited_for_identification=not (enough and not have_ident))

    def done(self, period: Period) -> None:
        """``period`` was commanded now: record its latency and close it."""
        if period.stamp != self.current:
            raise RuntimeError(f"PeriodAssembler: done({period.stamp}) but the current period is {self.current}")
        if period.stamp > 0:   # period 0 waits for the chain to start (arming): not a control latency
            self.latency.add(self.clock() - period.began_s)
        if not period.complete:
            self.forced += 1
        self.commanded, self.current = period.stamp, None
        self._gate.pop(period.stamp, None)
        self._ident.pop(period.stamp, None)

    def counters(self) -> dict[str, Any]:
        """Latency summary and period counters (the controller's ``event: latency`` status)."""
        return {**self.latency.summary(), "skipped": self.skipped, "forced": self.forced}
