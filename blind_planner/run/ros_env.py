"""Isolated ROS 2 environments for runs and tests: own domain id, localhost discovery, own log dir.

Every orchestrated run and every integration test gets a fresh ``ROS_DOMAIN_ID`` (leased from
``ros-domain-coordinator`` when it is installed, so concurrent processes never share one),
discovery on this host only and ``ROS_LOG_DIR`` inside a folder of its own. The venv is put on
``AMENT_PREFIX_PATH`` so ament_index (and ``ros2 run``-style lookups) find this package's share and
lib folders.

Transport (docs/ARCHITECTURE.md §6): with Fast-DDS, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
makes rmw_fastrtps add Fast-DDS's shared-memory transport, which leaves its segments in /dev/shm
when a process is SIGKILLed. So localhost runs use a Fast-DDS XML profile instead
(:data:`UDP_LOCALHOST_PROFILE`, ``FASTRTPS_DEFAULT_PROFILES_FILE``): UDPv4 only, on the loopback
interface, unicast discovery with 127.0.0.1 as initial peer, and the discovery range left to that
profile (``SUBNET``, under which rmw_fastrtps does not touch the transports). Nothing leaves the
host, nothing is written to /dev/shm, and nodes under the plain LOCALHOST setting (a user's tools)
still talk to the run over UDP.
"""

from __future__ import annotations

import contextlib
import os
import random
import sys
from collections.abc import Iterator
from pathlib import Path

from blind_planner.files import write_text_atomic

#: Domain ids usable with the default port mapping on Linux (0..101 minus a few reserved).
_DOMAIN_RANGE = range(1, 100)
#: Transports of :func:`isolated_env`: ``udp_localhost`` (the profile below; Fast-DDS only) or
#: ``default`` (whatever the RMW does for the discovery range).
TRANSPORTS = ("udp_localhost", "default")
PROFILE_FILE_NAME = "fastdds_udp_localhost.xml"
#: Participants per domain on this host that find each other under the profile: unicast discovery
#: announces to the first this-many participant ports of 127.0.0.1 (Fast-DDS's default, 4, is too
#: few for a run's six; without multicast or shared memory nothing else introduces them).
MAX_PARTICIPANTS = 32
#: Fast-DDS (2.x, Jazzy) participant profile: UDPv4 on 127.0.0.1 only, no shared memory, unicast
#: discovery with localhost as initial peer (ports left 0: the RTPS port rules fill them in).
UDP_LOCALHOST_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<!-- Written by blind_planner (run/ros_env.py): UDPv4 on the loopback interface only, no shared memory. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>blind_planner_udp_localhost</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
        <maxInitialPeersRange>{max_participants}</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="blind_planner_udp_localhost" is_default_profile="true">
      <rtps>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
        <defaultUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </defaultUnicastLocatorList>
        <userTransports><transport_id>blind_planner_udp_localhost</transport_id></userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
""".replace("{max_participants}", str(MAX_PARTICIPANTS))
#: Environment variables :func:`isolated_env` sets or clears that concern this process's own rclpy
#: context too (the orchestrator applies them while its context lives).
PROCESS_KEYS = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR", "ROS_LOCALHOST_ONLY",
                "ROS_STATIC_PEERS", "FASTRTPS_DEFAULT_PROFILES_FILE")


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


def write_udp_profile(directory: str | Path) -> Path:
    """Write :data:`UDP_LOCALHOST_PROFILE` into ``directory`` (unchanged files are left alone)."""
    path = Path(directory) / PROFILE_FILE_NAME
    if not path.exists() or path.read_text() != UDP_LOCALHOST_PROFILE:
        write_text_atomic(path, UDP_LOCALHOST_PROFILE)
    return path


def isolated_env(domain_id: int, log_dir: str | Path, base: dict | None = None,
                 discovery: str = "LOCALHOST", transport: str = "udp_localhost") -> dict[str, str]:
    """Environment for child processes (and this one): isolated domain, discovery range, log dir.

    With ``discovery="LOCALHOST"``, ``transport="udp_localhost"`` and Fast-DDS, the discovery stays
    on this host through the UDP-only profile (written into ``log_dir``; see the module docstring).
    """
    if transport not in TRANSPORTS:
        raise ValueError(f"transport must be one of {TRANSPORTS}, got {transport!r}")
    env = dict(os.environ if base is None else base)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery
    env.pop("ROS_LOCALHOST_ONLY", None)
    env["ROS_LOG_DIR"] = str(log_dir)
    env["AMENT_PREFIX_PATH"] = ament_prefix_path(env.get("AMENT_PREFIX_PATH"))
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    if discovery == "LOCALHOST":
        env.pop("ROS_STATIC_PEERS", None)
        if transport == "udp_localhost" and env["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp":
            env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(write_udp_profile(log_dir).resolve())
            env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"   # the profile keeps it on 127.0.0.1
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
def isolated_ros_environment(log_dir: str | Path, discovery: str = "LOCALHOST",
                             transport: str = "udp_localhost") -> Iterator[dict[str, str]]:
    """Set an isolated environment on this process for the duration (restored afterwards)."""
    with domain_id_lease() as did:
        env = isolated_env(did, log_dir, discovery=discovery, transport=transport)
        with environment_applied(env):
            yield env
