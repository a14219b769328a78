"""Isolated ROS 2 environments for runs and tests: own domain id, localhost discovery, own log dir.

Every orchestrated run and every integration test gets a fresh ``ROS_DOMAIN_ID`` (leased from
``ros-domain-coordinator`` when it is installed, so concurrent processes never share one),
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and ``ROS_LOG_DIR`` inside a folder of its own. The
venv is put on ``AMENT_PREFIX_PATH`` so ament_index (and ``ros2 run``-style lookups) find this
package's share and lib folders.
"""

from __future__ import annotations

import contextlib
import os
import random
import sys
from collections.abc import Iterator
from pathlib import Path

#: Domain ids usable with the default port mapping on Linux (0..101 minus a few reserved).
_DOMAIN_RANGE = range(1, 100)


def ament_prefix_path(existing: str | None = None) -> str:
    parts = [sys.prefix] + [p for p in (existing or "").split(os.pathsep) if p and p != sys.prefix]
    return os.pathsep.join(parts)


@contextlib.contextmanager
def domain_id_lease() -> Iterator[int]:
    """Yield a ROS domain id no other cooperating process on this machine holds."""
    try:
        from domain_coordinator import domain_id as coordinated
    except ImportError:  # pragma: no cover - the package is a pinned dependency
        coordinated = None
    if coordinated is not None:
        with coordinated() as did:
            yield int(did)
    else:  # pragma: no cover
        yield random.Random(os.getpid()).choice(list(_DOMAIN_RANGE))


def isolated_env(domain_id: int, log_dir: str | Path, base: dict | None = None,
                 discovery: str = "LOCALHOST") -> dict[str, str]:
    """Environment for child processes (and this one): isolated domain, discovery range, log dir."""
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery
    env.pop("ROS_LOCALHOST_ONLY", None)
    env["ROS_LOG_DIR"] = str(log_dir)
    env["AMENT_PREFIX_PATH"] = ament_prefix_path(env.get("AMENT_PREFIX_PATH"))
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    return env


@contextlib.contextmanager
def environment_applied(values: dict[str, str | None]) -> Iterator[None]:
    """Set (or, for None, unset) environment variables of this process; restore them afterwards."""
    saved = {k: os.environ.get(k) for k in values}
    try:
        for k, v in values.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextlib.contextmanager
def isolated_ros_environment(log_dir: str | Path, discovery: str = "LOCALHOST") -> Iterator[dict[str, str]]:
    """Set an isolated environment on this process for the duration (restored afterwards)."""
    with domain_id_lease() as did:
        env = isolated_env(did, log_dir, discovery=discovery)
        with environment_applied(env):
            yield env
