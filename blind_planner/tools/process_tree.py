"""Run a command and sample the resident memory of its whole process tree (Linux ``/proc``).

Used by the memory and step-latency benchmarks (``python -m blind_planner.tools.bench``): a run of
``blind-planner run`` is the orchestrator plus the five node processes it starts, so its memory is
that of the tree. Every ``interval_s`` the tree below the command's process is walked (``/proc/*/stat``
parent ids) and each process's ``VmRSS`` and ``VmHWM`` (its own peak) read from ``/proc/<pid>/status``.
Two totals come out: the largest sampled sum of ``VmRSS`` (a lower bound on the tree's simultaneous
peak, within a sample interval) and the sum of every process's last ``VmHWM`` (an upper bound: each
process's own peak, whenever it happened).

The command runs in its own process group; on a timeout or an exception it gets SIGINT, then SIGTERM,
then SIGKILL, and any process of its tree still alive afterwards SIGTERM, then SIGKILL, by its pid.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

KIB = 1024


@dataclass
class ProcessMemory:
    """Last reading of one process of the tree: ``name`` (comm), ``argv``, ``rss_kib``, ``hwm_kib``."""

    pid: int
    name: str
    argv: list[str]
    start_ticks: int | None = None
    rss_kib: int = 0
    hwm_kib: int = 0


@dataclass
class SampledRun:
    """Outcome of :func:`run_sampled`: exit code, wall time, per-process peaks and the two totals (KiB)."""

    returncode: int | None
    wall_s: float
    processes: dict[int, ProcessMemory] = field(default_factory=dict)
    peak_rss_sum_kib: int = 0
    samples: int = 0
    timed_out: bool = False

    @property
    def hwm_sum_kib(self) -> int:
        """Sum over every process seen of its own peak resident size (KiB)."""
        return sum(p.hwm_kib for p in self.processes.values())


def _children_map() -> dict[int, list[int]]:
    """``{ppid: [pid, ...]}`` of every process visible in /proc."""
    out: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text()
        except OSError:
            continue
        # "pid (comm) state ppid ...": comm may hold spaces and parentheses; split after the last ')'
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        out.setdefault(ppid, []).append(int(entry.name))
    return out


def process_tree(root: int) -> list[int]:
    """``root`` and all its descendants alive now."""
    children = _children_map()
    tree, todo = [], [root]
    while todo:
        pid = todo.pop()
        tree.append(pid)
        todo.extend(children.get(pid, ()))
    return tree


def read_memory(pid: int) -> tuple[str, int, int] | None:
    """``(name, VmRSS KiB, VmHWM KiB)`` of a live process, None if it is gone (or a zombie)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    fields = dict(line.split(":", 1) for line in text.splitlines() if ":" in line)
    if "VmRSS" not in fields:   # zombie or kernel thread
        return None
    return (fields["Name"].strip(), int(fields["VmRSS"].split()[0]), int(fields.get("VmHWM", "0 kB").split()[0]))


def _argv(pid: int) -> list[str]:
    try:
        return [a for a in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0") if a]
    except OSError:
        return []


def start_ticks(pid: int) -> int | None:
    """Start time of ``pid`` (clock ticks since boot, /proc/<pid>/stat field 22): with the pid it names one
    process, so a pid reused by another process is never mistaken for it."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


def _alive(rec: ProcessMemory) -> bool:
    return read_memory(rec.pid) is not None and start_ticks(rec.pid) == rec.start_ticks


def _stop(popen: subprocess.Popen, seen: dict[int, ProcessMemory], grace_s: float = 5.0) -> None:
    """Stop the command (its group: SIGINT, SIGTERM, SIGKILL), then any process of its tree left after a
    second (a node's parent-death signal takes a moment): SIGTERM, then SIGKILL, by pid checked against
    its start time."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        if popen.poll() is not None:
            break
        try:
            os.killpg(popen.pid, sig)
        except ProcessLookupError:
            break
        try:
            popen.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            pass
    left = [rec for pid, rec in sorted(seen.items()) if pid != popen.pid]
    for sig, wait_s in ((None, 1.0), (signal.SIGTERM, grace_s), (signal.SIGKILL, grace_s)):
        left = [rec for rec in left if _alive(rec)]
        for rec in left if sig is not None else ():
            try:
                os.kill(rec.pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + wait_s
        while left and time.monotonic() < deadline and any(_alive(rec) for rec in left):
            time.sleep(0.05)


def run_sampled(argv: list[str], *, env: dict[str, str] | None = None, cwd: str | Path | None = None,
                timeout_s: float = 600.0, interval_s: float = 0.05, log_path: str | Path | None = None) -> SampledRun:
    """Run ``argv`` to completion (or ``timeout_s``), sampling its process tree's memory; stop everything it
    started on the way out. stdout and stderr go to ``log_path`` (default: discarded)."""
    out = SampledRun(None, 0.0)
    log = open(log_path, "wb") if log_path is not None else subprocess.DEVNULL
    t0 = time.perf_counter()
    popen = subprocess.Popen(argv, env=env, cwd=cwd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                             process_group=0, close_fds=True)
    try:
        while True:
            total = 0
            for pid in process_tree(popen.pid):
                got = read_memory(pid)
                if got is None:
                    continue
                name, rss, hwm = got
                if pid not in out.processes:
                    out.processes[pid] = ProcessMemory(pid, name, _argv(pid), start_ticks(pid))
                rec = out.processes[pid]
                rec.rss_kib, rec.hwm_kib = rss, max(rec.hwm_kib, hwm)
                total += rss
            out.samples += 1
            out.peak_rss_sum_kib = max(out.peak_rss_sum_kib, total)
            if popen.poll() is not None:
                break
            if time.perf_counter() - t0 > timeout_s:
                out.timed_out = True
                break
            time.sleep(interval_s)
    finally:
        _stop(popen, out.processes)
        out.returncode = popen.returncode
        out.wall_s = time.perf_counter() - t0
        if log is not subprocess.DEVNULL:
            log.close()
    return out
