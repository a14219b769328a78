"""Messaging floor: a bare lockstep ring of five rclpy processes, the same hops and message types as a step.

One lockstep step (docs/ARCHITECTURE.md §3) is a chain through the five node processes:
``ground_truth/pose`` (PoseStamped, sim -> gate), ``gate_tick``, ``identification_tick``, ``planner_tick``
(String, JSON, gate -> identification -> planner -> controller) and ``cmd_vel`` (TwistStamped,
controller -> sim). Here five processes do only that: relay ``i`` takes hop ``i - 1``'s message of step
``k`` and publishes hop ``i``'s, stamped ``k`` (the String hops carry a tick-sized JSON document that
each relay parses for the stamp); relay 0 starts step ``k + 1`` when ``cmd_vel`` ``k`` comes back and
times each round trip. QoS as the step topics (reliable, volatile, depth 200), in a fresh ROS domain on
localhost UDP (:func:`blind_planner.run.ros_env.isolated_env`). The round trip is the least a lockstep
step can cost on this machine; the step-latency benchmark compares a run's wall time per step with it.

Usage: ``python -m blind_planner.tools.messaging_floor [--steps 500] [--warmup 20] [--json PATH]``.
This launcher imports no rclpy (docs/ARCHITECTURE.md §0); the relays are
:mod:`blind_planner.run.floor_relay`, started as ``python -m blind_planner.run.floor_relay --index I ...`` in
their own process groups with a parent-death signal (:class:`blind_planner.run.processes.NodeProcess`) and are always
stopped (SIGINT, SIGTERM, SIGKILL) before :func:`measure_floor` returns, also on a failure or timeout.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from blind_planner.errors import OrchestratorError
from blind_planner.run.floor_relay import N_RELAYS


def measure_floor(steps: int = 500, warmup: int = 20, timeout_s: float = 120.0,
                  log_dir: str | Path | None = None) -> dict:
    """Start the five relays, time ``steps`` round trips after ``warmup``, stop every relay; returns
    ``{round_trip_s: [...], pids: {relay: pid}, exit_codes, domain_id, wall_s}``. Raises OrchestratorError
    when the ring does not complete within ``timeout_s`` or a relay dies (the relays are stopped first)."""
    import blind_planner
    from blind_planner.run.processes import NodeProcess, ProcessGroup
    from blind_planner.run.ros_env import domain_id_lease, isolated_env

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="messaging_floor_") as tmp:
        base = Path(log_dir) if log_dir is not None else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        result = base / "floor_result.json"
        result.unlink(missing_ok=True)
        with domain_id_lease() as did:
            env = isolated_env(did, base / "ros_log")
            root = str(Path(blind_planner.__file__).resolve().parents[1])
            env["PYTHONPATH"] = root + (":" + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            group = ProcessGroup(
                NodeProcess(f"relay{i}", [sys.executable, "-m", "blind_planner.run.floor_relay", "--index",
                                          str(i), "--steps", str(steps), "--warmup", str(warmup), "--result",
                                          str(result)], base / f"relay{i}.log", env=env)
                for i in range(N_RELAYS))
            try:
                group.start_all()
                pids = group.pids()
                deadline = time.monotonic() + timeout_s
                first = group["relay0"]
                while first.running:
                    dead = [p for p in group.dead() if p.name != "relay0"]
                    if dead:
                        raise OrchestratorError(dead[0].death_report())
                    if time.monotonic() > deadline:
                        raise OrchestratorError(f"messaging floor: no {steps + warmup} round trips within "
                                                f"{timeout_s:g} s (logs in {base})")
                    time.sleep(0.05)
                if first.returncode != 0 or not result.exists():
                    raise OrchestratorError(first.death_report())
            finally:
                codes = group.stop()
        data = json.loads(result.read_text())
    data.update(pids=pids, exit_codes=codes, domain_id=did, wall_s=time.perf_counter() - t0)
    return data


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500, help="timed round trips (default 500)")
    ap.add_argument("--warmup", type=int, default=20, help="untimed round trips first (default 20)")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds before giving up (default 120)")
    ap.add_argument("--json", type=Path, default=None, help="write the result here")
    a = ap.parse_args(argv)
    data = measure_floor(a.steps, a.warmup, a.timeout)
    rt = sorted(data["round_trip_s"])
    print(f"messaging floor: {len(rt)} round trips through {N_RELAYS} processes, median "
          f"{rt[len(rt) // 2] * 1e3:.2f} ms (p10 {rt[len(rt) // 10] * 1e3:.2f}, p90 {rt[9 * len(rt) // 10] * 1e3:.2f})")
    if a.json is not None:
        a.json.write_text(json.dumps(data, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
