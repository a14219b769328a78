"""Bags in sim time, readable after any ending, replayable; no shared memory (issue 12 item 3, issue 13 item 9).

Unit level (no node processes): the sim-time rules of the log times, the bag's custom data, a writer
killed mid-recording and repaired, stale run.json detection, the UDP-only transport environment.
ROS level (the CI scenario through the CLI): a normal run's bag is complete, logged at the messages'
sim stamps, carries the resolved scenario and seeds, records the markers; no process of the run maps
a Fast-DDS shared-memory segment; ``blind-planner replay`` re-publishes every message of it; a
SIGINT mid-run leaves a complete bag; a SIGKILLed orchestrator's bag is rebuilt by ``blind-planner
repair`` and its run.json marked stale.
"""

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import yaml
from test_orchestrator import cleanup, pid_gone, run_info, wait_for  # noqa: F401 - cleanup is a fixture

from blind_planner.run import ros_env
from blind_planner.run.bag_repair import bag_problem, repair_bag, repair_run
from blind_planner.run.recording import (
    BAG_KEY_RECORDING,
    BAG_KEY_SCENARIO,
    BAG_KEY_SEEDS,
    BAG_KEY_TIME,
    SimTimeline,
    read_bag_counts,
    read_bag_custom_data,
)
from blind_planner.run.run_state import mark_stale, process_start_ticks, read_run_info, run_in_progress

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "config/ci_small.yaml"
DT = 50_000_000
SHM_MARKS = ("/dev/shm/fastrtps", "/dev/shm/fast_datasharing", "/dev/shm/fastdds")


# -- unit level ---------------------------------------------------------------------------------

def _cdr(msg) -> bytes:
    from rclpy.serialization import serialize_message
    return serialize_message(msg)


def test_log_times_follow_the_sim_time_rules():
    from geometry_msgs.msg import PoseStamped
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    from msg_adapters import encode_json, state_to_pose
    from msg_adapters.stamps import ns_to_stamp

    tl = SimTimeline(limit_ns=100 * DT)
    assert tl.log_time("clock", _cdr(Clock(clock=ns_to_stamp(3 * DT)))) == 3 * DT
    assert tl.log_time("header", _cdr(state_to_pose([1.0, 2.0], 4 * DT))) == 4 * DT
    tick = encode_json("blind_planner/tick", {"node": "g", "stamp_ns": 2 * DT, "observed": True})
    assert tl.log_time("json", _cdr(tick)) == 2 * DT            # a late tick keeps its own stamp
    assert tl.latest_ns == 3 * DT                               # only /clock moves the latest step
    status = encode_json("blind_planner/status", {"node": "g", "level": "ok"})   # no stamp: the latest step
    assert tl.log_time("json", _cdr(status)) == 3 * DT
    assert tl.log_time("json", _cdr(String(data="not json"))) == 3 * DT
    ahead = encode_json("blind_planner/status", {"node": "p", "level": "ok", "event": "goal_accepted",
                                                 "stamp_ns": 40 * DT})     # a scheduled goal change's step
    assert tl.log_time("json", _cdr(ahead)) == 40 * DT and tl.latest_ns == 3 * DT
    assert tl.log_time("goal", _cdr(PoseStamped())) == 3 * DT   # stamp 0 = "the next step"
    assert tl.log_time("goal", _cdr(state_to_pose([0.0, 0.0], 50 * DT))) == 50 * DT   # when it holds
    assert tl.latest_ns == 3 * DT                               # a goal's future stamp is no step
    wall = PoseStamped()
    wall.header.stamp.sec = 1_700_000_000                       # RViz: wall clock, beyond the limit
    assert tl.log_time("goal", _cdr(wall)) == 3 * DT
    assert tl.log_time("header", _cdr(wall)) == 3 * DT
    assert tl.log_time("clock", _cdr(Clock(clock=ns_to_stamp(5 * DT)))) == 5 * DT
    assert tl.log_time("given", b"", 5 * DT) == 5 * DT and tl.log_time("given", b"", None) == 5 * DT


_KILLED_WRITER = textwrap.dedent("""
    import os, sys
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String
    from blind_planner.run.recording import BagWriter
    from msg_adapters.stamps import ns_to_stamp
    bag = BagWriter(sys.argv[1], {"/clock": ("rosgraph_msgs/msg/Clock", False),
                                  "/doc": ("std_msgs/msg/String", True),
                                  "/never": ("std_msgs/msg/String", False)},
                    custom_data={"blind_planner.time": "sim"}, flush_period_s=None)
    for k in range(40):
        bag.write("/clock", serialize_message(Clock(clock=ns_to_stamp(k * 50_000_000))), k * 50_000_000)
        if k == 5:
            bag.write("/doc", serialize_message(String(data="v1")), k * 50_000_000)
        if k % 10 == 9:
            bag.flush()      # as the monitor's timer does
    bag.write("/clock", serialize_message(Clock(clock=ns_to_stamp(2_000_000_000))), 2_000_000_000)
    os._exit(9)              # SIGKILL-like: no close, no summary, no metadata.yaml
""")


def test_a_killed_writer_leaves_complete_chunks_that_repair_rebuilds(tmp_path):
    from rosbags.rosbag2 import Reader

    bag = tmp_path / "bag"
    rc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(bag)], cwd=ROOT).returncode
    assert rc == 9
    assert not (bag / "metadata.yaml").exists() and (bag / "bag.mcap").stat().st_size > 0
    assert "metadata.yaml" in bag_problem(bag)
    with open(bag / "bag.mcap", "ab") as fh:   # a torn last record (killed mid-write)
        fh.write(b"\x06\xff\xff\x00\x00\x00\x00\x00\x00partial")
    report = repair_bag(bag, {"blind_planner.recording": "repaired"})
    assert report.repaired and report.chunks == 4 and report.lost_bytes > 0
    assert bag_problem(bag) is None and (tmp_path / "bag.unrepaired" / "bag.mcap").exists()
    assert read_bag_counts(bag) == {"/clock": 40, "/doc": 1}    # the unflushed last message is lost
    with Reader(bag) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert set(conns) == {"/clock", "/doc", "/never"}       # topics declared before any chunk survive
        assert conns["/doc"].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        times = [t for c, t, _ in reader.messages() if c.topic == "/clock"]
    assert times == [k * DT for k in range(40)]
    assert read_bag_custom_data(bag) == {"blind_planner.recording": "repaired"}
    assert not repair_bag(bag).repaired                         # a readable bag is left alone


def test_the_bag_carries_the_resolved_scenario_and_its_seeds(tmp_path):
    from blind_planner.run.recording import BagWriter, scenario_custom_data
    from blind_planner.scenario.config import Scenario

    s = Scenario.load(SCENARIO, ["gate.seed=7", "risk.seed=3"])
    w = BagWriter(tmp_path / "bag", {"/clock": ("rosgraph_msgs/msg/Clock", False)}, custom_data=scenario_custom_data(s))
    w.close()
    custom = read_bag_custom_data(tmp_path / "bag")
    assert yaml.safe_load(custom[BAG_KEY_SCENARIO]) == s.data
    assert json.loads(custom[BAG_KEY_SEEDS]) == {"gate": 7, "risk": 3, "sim": 0}
    assert custom[BAG_KEY_TIME] == "sim" and custom[BAG_KEY_RECORDING] == "complete"


def test_a_dead_orchestrator_s_run_json_is_marked_stale(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / "run.json").write_text(json.dumps({"pid": dead.pid, "state": "running", "domain_id": 5}))
    assert run_in_progress(tmp_path) is None
    info = mark_stale(tmp_path)
    assert info["state"] == "stale" and info["previous_state"] == "running"
    assert read_run_info(tmp_path)["state"] == "stale" and mark_stale(tmp_path) is None   # once

    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        record = {"pid": alive.pid, "pid_start": process_start_ticks(alive.pid), "state": "running"}
        (tmp_path / "run.json").write_text(json.dumps(record))
        assert run_in_progress(tmp_path)["pid"] == alive.pid and mark_stale(tmp_path) is None
        with pytest.raises(Exception, match="in use by a running orchestrator"):
            repair_run(tmp_path)
        record["pid_start"] += 1          # the pid now belongs to another process: the run is dead
        (tmp_path / "run.json").write_text(json.dumps(record))
        assert run_in_progress(tmp_path) is None and mark_stale(tmp_path)["state"] == "stale"
    finally:
        alive.kill()
        alive.wait()


def test_localhost_runs_get_the_udp_only_fastdds_profile(tmp_path):
    env = ros_env.isolated_env(7, tmp_path / "log", base={"ROS_STATIC_PEERS": "10.0.0.1", "PATH": "/bin"})
    profile = Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"])
    assert profile.read_text() == ros_env.UDP_LOCALHOST_PROFILE
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in ros_env.UDP_LOCALHOST_PROFILE
    assert "SHM" not in ros_env.UDP_LOCALHOST_PROFILE
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET" and "ROS_STATIC_PEERS" not in env
    plain = ros_env.isolated_env(7, tmp_path / "log2", base={"PATH": "/bin"}, transport="default")
    assert plain["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and "FASTRTPS_DEFAULT_PROFILES_FILE" not in plain
    cyclone = ros_env.isolated_env(7, tmp_path / "log3", base={"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"})
    assert cyclone["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"


# -- through the CLI ----------------------------------------------------------------------------

def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "blind_planner.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, **kw)


def _start_run(out: Path, registry) -> subprocess.Popen:
    popens, outs = registry
    outs.append(out)
    out.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-m", "blind_planner.cli", "run", "--scenario", SCENARIO, "--out",
                             str(out), "--no-progress", "--launcher", "module", "--wall-limit", "600"],
                            cwd=ROOT, stdout=open(out.parent / f"{out.name}.stdout", "w"), stderr=subprocess.STDOUT)
    popens.append(proc)
    return proc


def _shm_mappings(pids) -> set[str]:
    """Fast-DDS shared-memory files mapped or open in the given processes."""
    found = set()
    for pid in pids:
        try:
            found |= {line.split()[-1] for line in Path(f"/proc/{pid}/maps").read_text().splitlines()
                      if any(m in line for m in SHM_MARKS)}
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if any(target.startswith(m) for m in SHM_MARKS):
                    found.add(target)
        except OSError:
            continue
    return found


def _watch_shm(out: Path, proc: subprocess.Popen, seen: set, stop: threading.Event) -> None:
    while not stop.is_set() and proc.poll() is None:
        info = run_info(out)
        pids = [info["pid"]] + [n["pid"] for n in info.get("nodes", {}).values()] if info.get("pid") else []
        seen.update(_shm_mappings(pids))
        stop.wait(0.5)


def _rows(out: Path) -> int:
    try:
        return max(0, len((out / "trajectory.csv").read_text().splitlines()) - 1)
    except OSError:
        return 0


@pytest.fixture(scope="module")
def normal_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bag_run") / "run"
    popens, outs = [], []
    proc = _start_run(out, (popens, outs))
    seen: set[str] = set()
    stop = threading.Event()
    watcher = threading.Thread(target=_watch_shm, args=(out, proc, seen, stop), daemon=True)
    watcher.start()
    try:
        proc.wait(timeout=700)
    finally:
        stop.set()
        watcher.join(timeout=5)
        if proc.poll() is None:
            proc.kill()
    return out, proc.returncode, seen


def _stamp_ns(t) -> int:
    return t.sec * 1_000_000_000 + t.nanosec


@pytest.mark.ros
def test_a_run_s_bag_is_complete_in_sim_time_with_scenario_and_markers(normal_run):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    out, rc, _ = normal_run
    assert rc == 0, (out.parent / "run.stdout").read_text()[-3000:]
    bag = out / "bag"
    assert bag_problem(bag) is None
    metrics = json.loads((out / "metrics.json").read_text())
    assert read_bag_counts(bag) == {t: n for t, n in metrics["messages_received"].items() if n}
    custom = read_bag_custom_data(bag)
    assert custom[BAG_KEY_SCENARIO] == (out / "scenario.resolved.yaml").read_text()
    assert json.loads(custom[BAG_KEY_SEEDS]) == {"gate": 0, "risk": 0, "sim": 0}
    store = get_typestore(Stores.ROS2_JAZZY)
    checked: dict[str, int] = {}
    last_clock = 0
    with Reader(bag) as reader:
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in reader.connections}
        for conn, t, raw in reader.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if conn.topic == "/clock":
                assert t == _stamp_ns(msg.clock)
                last_clock = max(last_clock, t)
            elif conn.topic == "/goal_pose":
                assert 0 <= t <= last_clock + DT      # stamp 0: logged at the step it was received in
            elif hasattr(msg, "header"):
                assert t == _stamp_ns(msg.header.stamp), conn.topic
            elif conn.msgtype == "std_msgs/msg/String":
                stamp = json.loads(msg.data)["data"].get("stamp_ns")
                assert t == stamp if stamp is not None else 0 <= t <= last_clock, (conn.topic, msg.data[:200])
            elif conn.topic == "/blind_planner/markers":
                assert msg.markers[0].action == 3            # DELETEALL, then every tile and arrow anew
                drawn = msg.markers[1:]
                assert drawn and all(m.header.frame_id == "map" for m in drawn)
                assert t == _stamp_ns(drawn[0].header.stamp)
                keys = [(m.ns, m.id) for m in drawn]
                assert len(keys) == len(set(keys))           # one id per tile and namespace: updates in place
            checked[conn.topic] = checked.get(conn.topic, 0) + 1
    assert checked.get("/blind_planner/markers", 0) >= 1
    steps = checked["/ground_truth/pose"] - _resends(out)   # one vehicle marker per step (the last may be in flight)
    assert steps - 2 <= checked["/blind_planner/vehicle_marker"] <= steps
    for topic in ("/blind_planner/markers", "/blind_planner/vehicle_marker", "/blind_planner/abstraction"):
        assert qos[topic].durability.name == "TRANSIENT_LOCAL", topic


def _resends(out: Path) -> int:
    """Ground-truth poses the simulator sent twice (its resends): the vehicle marker skips them."""
    from rosbags.rosbag2 import Reader

    with Reader(out / "bag") as reader:
        times = [t for c, t, _ in reader.messages() if c.topic == "/ground_truth/pose"]
    return len(times) - len(set(times))


@pytest.mark.ros
def test_no_process_of_a_run_uses_fastdds_shared_memory(normal_run):
    out, rc, seen = normal_run
    assert rc == 0
    assert not seen, sorted(seen)
    profile = out / "ros_log" / ros_env.PROFILE_FILE_NAME
    assert profile.exists()


@pytest.mark.ros
def test_replay_publishes_every_recorded_message(normal_run, ros_domain_id):
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosbags.rosbag2 import Reader

    from blind_planner.run.topics_cli import import_message

    out, rc, _ = normal_run
    assert rc == 0
    expected = read_bag_counts(out / "bag")
    with Reader(out / "bag") as reader:
        types = {c.topic: c.msgtype for c in reader.connections if c.topic in expected}
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    node = Node("replay_counter", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    got = {t: 0 for t in types}
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)

    def counter(topic):
        def cb(_raw):
            got[topic] += 1
        return cb

    for topic, msgtype in types.items():
        node.create_subscription(import_message(msgtype), topic, counter(topic), qos, raw=True)
    try:
        proc = subprocess.Popen([sys.executable, "-m", "blind_planner.cli", "replay", str(out), "--rate", "2",
                                 "--domain-id", str(ros_domain_id), "--wait", "20"],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        end = time.monotonic() + 5
        while got != expected and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        text = proc.communicate(timeout=30)[0]
        assert proc.returncode == 0, text
        assert got == expected, (text, {t: (got[t], expected[t]) for t in got if got[t] != expected[t]})
        span, wall = (float(v) for v in re.search(r"([\d.]+) sim s in ([\d.]+) wall s", text).groups())
        assert span > 1.0 and wall >= 0.9 * span / 2, text     # paced by sim time at --rate 2
    finally:
        if proc.poll() is None:
            proc.kill()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        ctx.try_shutdown()


@pytest.mark.ros
def test_sigint_mid_run_leaves_a_complete_bag(tmp_path, cleanup):  # noqa: F811 - the fixture
    out = tmp_path / "run"
    proc = _start_run(out, cleanup)
    assert wait_for(lambda: _rows(out) >= 10 or proc.poll() is not None, 120), (out.parent / "run.stdout").read_text()
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=30) == 1
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["result"] == "interrupted"
    assert bag_problem(out / "bag") is None
    counts = read_bag_counts(out / "bag")
    assert counts == {t: n for t, n in metrics["messages_received"].items() if n}
    assert counts["/clock"] >= 10 and read_bag_custom_data(out / "bag")[BAG_KEY_RECORDING] == "complete"
    assert run_info(out)["state"] == "finished"


@pytest.mark.ros
def test_a_sigkilled_run_is_repaired_and_marked_stale(tmp_path, cleanup):  # noqa: F811 - the fixture
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    out = tmp_path / "run"
    proc = _start_run(out, cleanup)
    assert wait_for(lambda: _rows(out) >= 10 or proc.poll() is not None, 120), (out.parent / "run.stdout").read_text()
    info = run_info(out)
    pids = [n["pid"] for n in info["nodes"].values()]
    time.sleep(1.0)    # at least one more chunk goes out (BAG_FLUSH_PERIOD_S)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert wait_for(lambda: all(pid_gone(p) for p in pids), 10.0)
    assert not (out / "bag" / "metadata.yaml").exists() and run_info(out)["state"] == "running"
    r = _cli("topics", "list", "--run", str(out), "--wait", "0.2", timeout=60)   # notices the dead run first
    assert "marked stale" in r.stderr and run_info(out)["state"] == "stale"
    r = _cli("repair", str(out), timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "rebuilt from" in r.stdout
    assert bag_problem(out / "bag") is None
    counts = read_bag_counts(out / "bag")
    assert counts["/clock"] >= 5 and counts["/ground_truth/pose"] >= 5
    custom = read_bag_custom_data(out / "bag")
    assert custom[BAG_KEY_RECORDING] == "repaired" and custom[BAG_KEY_SCENARIO] == \
        (out / "scenario.resolved.yaml").read_text()
    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(out / "bag") as reader:
        clocks = [(t, store.deserialize_cdr(raw, c.msgtype)) for c, t, raw in reader.messages()
                  if c.topic == "/clock"]
    assert all(t == _stamp_ns(m.clock) for t, m in clocks)
    r = _cli("repair", str(out), timeout=60)
    assert r.returncode == 0 and "nothing to repair" in r.stdout
