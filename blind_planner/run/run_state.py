"""run.json of a run folder: which orchestrator runs it, and whether that process is still alive.

run.json holds the orchestrator's ``pid`` and ``pid_start`` (field 22 of ``/proc/<pid>/stat``: its
start time in clock ticks since boot), so a pid that the kernel later gives to another process is not
taken for the run. A run whose state is not final (``starting``, ``running``, ``stopping``) while its
orchestrator is gone was killed (SIGKILL, OOM, power loss): :func:`mark_stale` rewrites its state to
``stale`` (the old one kept as ``previous_state``). ``blind-planner repair`` and ``topics --run`` do
that, and a new run in the folder reports it before replacing the files; a folder whose orchestrator
is alive is refused by both. ROS-free.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from blind_planner.run.recording import write_json_atomic

#: run.json states of a run whose orchestrator has not finished.
ACTIVE_STATES = ("starting", "running", "stopping")


def process_start_ticks(pid: int) -> int | None:
    """Start time of process ``pid`` (clock ticks since boot), None when there is no such live process."""
    try:
        stat = Path(f"/proc/{int(pid)}/stat").read_text()
    except (OSError, ValueError):
        return None
    fields = stat.rsplit(")", 1)[1].split()
    if fields[0] in ("Z", "X"):   # exited, not yet reaped
        return None
    return int(fields[19])


def read_run_info(run_dir: str | Path) -> dict:
    """run.json of ``run_dir`` ({} when missing or unreadable)."""
    try:
        info = json.loads((Path(run_dir) / "run.json").read_text())
    except (OSError, ValueError):
        return {}
    return info if isinstance(info, dict) else {}


def orchestrator_alive(info: dict) -> bool:
    """True when the process run.json names is alive and is the one that wrote it."""
    pid = info.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return False
    start = process_start_ticks(pid)
    if start is None:
        return False
    recorded = info.get("pid_start")
    return recorded is None or recorded == start


def run_in_progress(run_dir: str | Path) -> dict | None:
    """run.json of a run another live orchestrator is running in ``run_dir`` (None otherwise).

    This process's own earlier runs do not count (they are over when it asks).
    """
    info = read_run_info(run_dir)
    if info.get("state") in ACTIVE_STATES and info.get("pid") != os.getpid() and orchestrator_alive(info):
        return info
    return None


def mark_stale(run_dir: str | Path) -> dict | None:
    """Mark run.json ``state: stale`` when its run never finished and its orchestrator is gone.

    Returns the rewritten run.json, or None when there was nothing to mark.
    """
    info = read_run_info(run_dir)
    if info.get("state") not in ACTIVE_STATES:
        return None
    if info.get("pid") != os.getpid() and orchestrator_alive(info):
        return None
    info["previous_state"] = info["state"]
    info["state"] = "stale"
    info["stale_detected_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    write_json_atomic(Path(run_dir) / "run.json", info)
    return info
