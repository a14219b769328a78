"""Full abstraction builds in a child process at lower CPU priority (docs/ARCHITECTURE.md §3 "Real time").

In real time a full build (every blind facet solved) takes seconds of CPU. On a worker *thread* it
would share the identification node's interpreter lock with the callbacks and compete at equal
priority with the processes of the control loop. :class:`BuildProcess` runs it in a spawned child
instead, ``nice``-d by :data:`BUILD_NICE`, so the kernel gives the control loop the CPU first and the
build what is left. The child keeps its own builder (and so its blind-facet caches) across builds;
each job sends the builder's state (partition, models, identification errors, operating inputs, target,
version).

The child ignores SIGINT (the node stops it on shutdown; a Ctrl-C reaches the whole process group),
and on Linux dies with its parent (``PR_SET_PDEATHSIG``), so it never outlives the node.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import traceback
from typing import Any

#: Niceness added to the build process (0 = same priority as the node).
BUILD_NICE = 10
_PR_SET_PDEATHSIG = 1


class BuildProcessError(RuntimeError):
    """The build process failed (its traceback) or is gone."""


def _serve(conn, scenario_data: dict, nice: int) -> None:  # pragma: no cover - runs in the child
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
    if nice:
        os.nice(nice)
    from blind_planner.abstraction.builder import AbstractionBuilder
    from blind_planner.scenario.config import Scenario

    builder = AbstractionBuilder(Scenario.from_dict(scenario_data))
    conn.send((True, "ready"))
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        try:
            partition, models, errors, operating_inputs, target, version, stamp = job
            builder.partition, builder.models, builder.errors = partition, models, errors
            builder.operating_inputs = operating_inputs
            builder.target, builder.version = target, version
            abstraction = builder.build(stamp)
            conn.send((True, (abstraction, builder.stats)))
        except Exception:
            conn.send((False, traceback.format_exc()))


class BuildProcess:
    """A spawned, niced child that builds full abstractions; :meth:`build` blocks until it is done."""

    def __init__(self, scenario_data: dict, nice: int = BUILD_NICE, start_timeout_s: float = 120.0) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, scenario_data, nice), name="abstraction-build",
                                 daemon=True)
        self._proc.start()
        child.close()
        self._ready = False
        self._start_timeout_s = start_timeout_s

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def _wait_ready(self) -> None:
        if self._ready:
            return
        if not self._conn.poll(self._start_timeout_s):
            raise BuildProcessError(f"the build process did not start within {self._start_timeout_s:g} s")
        self._recv()
        self._ready = True

    def _recv(self) -> Any:
        try:
            ok, payload = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise BuildProcessError(f"the build process is gone (exit code {self._proc.exitcode})") from exc
        if not ok:
            raise BuildProcessError(f"the build process failed:\n{payload}")
        return payload

    def build(self, builder, stamp_ns: int):
        """``(abstraction, stats)`` of a full build of ``builder``'s state (a snapshot: it takes the
        snapshot's reserved version)."""
        self._wait_ready()
        self._conn.send((builder.partition, builder.models, builder.errors, builder.operating_inputs, builder.target,
                         builder.version, int(stamp_ns)))
        return self._recv()

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the child (a build in progress is abandoned)."""
        try:
            self._conn.close()
        except OSError:
            pass
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout_s)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(timeout_s)
