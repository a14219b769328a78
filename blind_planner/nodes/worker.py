"""A background worker that runs the newest job (docs/ARCHITECTURE.md §3 "Real time").

In real time the identification node's abstraction builds and the planner's replans must not hold
up the node's callbacks (which keep publishing ticks every period). Each runs on one
:class:`LatestJobWorker`: a daemon thread that runs submitted jobs one at a time. A job submitted
while another one is still waiting replaces it (``merge`` may carry over what the new one must not
lose), so the worker never falls behind by more than one job: it always works on the newest
information. No rclpy here, so it is tested alone.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any


class LatestJobWorker:
    """Runs ``run(job)`` on a background thread for the newest submitted job.

    ``merge(waiting, new)`` (default: ``new``) combines a job that is replaced before it started
    with the one replacing it. An exception raised by ``run`` is kept in :attr:`failure` (and passed
    to ``on_error``); the worker stops taking jobs then, and the node re-raises it on its own thread
    (:meth:`raise_failure`) so that a crash in the worker ends the node like a crash in a callback.
    """

    def __init__(self, name: str, run: Callable[[Any], None], *,
                 merge: Callable[[Any, Any], Any] | None = None,
                 on_error: Callable[[BaseException], None] | None = None) -> None:
        self.name = name
        self._run = run
        self._merge = merge or (lambda _waiting, new: new)
        self._on_error = on_error
        self._cond = threading.Condition()
        self._job: Any = None
        self._has_job = False
        self._busy = False
        self._closed = False
        self.failure: BaseException | None = None
        self.submitted = 0        #: jobs submitted
        self.completed = 0        #: jobs run to the end
        self.superseded = 0       #: jobs replaced before they started
        self.busy_s = 0.0         #: wall seconds spent running jobs
        self._thread = threading.Thread(target=self._loop, name=f"{name}-worker", daemon=True)
        self._thread.start()

    def submit(self, job: Any) -> bool:
        """Queue ``job`` (replacing, merged, a job still waiting); False once closed or failed."""
        with self._cond:
            if self._closed or self.failure is not None:
                return False
            self.submitted += 1
            if self._has_job:
                self.superseded += 1
                job = self._merge(self._job, job)
            self._job, self._has_job = job, True
            self._cond.notify()
            return True

    def idle(self) -> bool:
        """True when no job is running or waiting."""
        with self._cond:
            return not self._busy and not self._has_job

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until :meth:`idle` (tests and shutdown); False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._busy or self._has_job:
                left = deadline - time.monotonic()
                if left <= 0 or self.failure is not None:
                    return False
                self._cond.wait(left)
            return True

    def raise_failure(self) -> None:
        """Re-raise, on the caller's thread, the exception a job raised (if any)."""
        if self.failure is not None:
            raise RuntimeError(f"{self.name} worker failed: {self.failure!r}") from self.failure

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop taking jobs, drop a waiting one, and wait up to ``timeout_s`` for the running one."""
        with self._cond:
            self._closed = True
            self._has_job, self._job = False, None
            self._cond.notify_all()
        self._thread.join(timeout_s)

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._has_job and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                job, self._job, self._has_job = self._job, None, False
                self._busy = True
            t0 = time.perf_counter()
            try:
                self._run(job)
            except BaseException as exc:   # kept and re-raised on the node's thread
                with self._cond:
                    self.failure = exc
                    self._busy = False
                    self._cond.notify_all()
                if self._on_error is not None:
                    self._on_error(exc)
                return
            with self._cond:
                self.busy_s += time.perf_counter() - t0
                self.completed += 1
                self._busy = False
                self._cond.notify_all()
