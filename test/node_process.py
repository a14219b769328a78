"""Test helpers: run nodes as subprocesses that are always stopped, load the CPU, spin until a condition.

``NodeProcess`` starts ``python -m <module> --ros-args --params-file F`` from the source tree (cwd is
the repository root, so the checkout is imported, not the installed copy) in its own process group,
with the inherited (isolated, see conftest.py) environment, and writes its stdout and stderr to a
log file. ``stop()`` sends SIGINT to the group, then SIGTERM, then SIGKILL, each after a timeout.
Use it as a context manager or through the ``node_processes`` fixture (a factory whose processes
are all stopped at teardown, even when the test fails)::

    from node_process import node_processes  # noqa: F401  (pytest fixture)

    def test_x(node_processes, tmp_path):
        sim = node_processes("blind_planner.nodes.quadrotor_sim", params_file)

Also here: ``cpu_hogs`` (busy subprocesses, always killed), ``RosHarness`` / the ``ros_harness``
fixture (a private rclpy context + node + SingleThreadedExecutor in the test process, with topic
recorders), ``ScriptedController`` (answers each pose with ``cmd_vel`` stamped like it, from a pure
policy) and ``write_node_params`` (scenario dict -> per-node params files, with extra parameters).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


class NodeProcess:
    """One node subprocess in its own process group; output goes to ``log_path``."""

    def __init__(self, module: str, params_file: str | Path | None = None, log_path: str | Path | None = None,
                 ros_args: Sequence[str] = (), env: dict | None = None, cwd: str | Path = ROOT):
        self.module = module
        self.params_file = Path(params_file) if params_file is not None else None
        name = module.rsplit(".", 1)[-1]
        self.log_path = Path(log_path) if log_path is not None else Path(os.environ.get("ROS_LOG_DIR", "/tmp")) / (
            f"{name}-{os.getpid()}-{time.monotonic_ns()}.log")
        self.ros_args = list(ros_args)
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        self.cwd = Path(cwd)
        self.proc: subprocess.Popen | None = None
        self._log = None

    @property
    def command(self) -> list[str]:
        cmd = [sys.executable, "-m", self.module]
        extra = (["--params-file", str(self.params_file)] if self.params_file is not None else []) + self.ros_args
        if extra:
            cmd += ["--ros-args", *extra]
        return cmd

    def start(self) -> NodeProcess:
        if self.proc is not None:
            raise RuntimeError(f"{self.module} already started")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")  # closed in stop()
        self.proc = subprocess.Popen(self.command, cwd=self.cwd, env=self.env, stdout=self._log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
        return self

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def output(self) -> str:
        """Everything the process has written so far (stdout and stderr interleaved)."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def wait_for_output(self, text: str, timeout: float) -> bool:
        """Wait until ``text`` appears in the output (False on timeout or if the process exits first)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if not self.alive():
                return text in self.output()
            time.sleep(0.05)
        return False

    def _signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self, sigint_timeout: float = 5.0, sigterm_timeout: float = 3.0) -> int | None:
        """Stop the whole process group: SIGINT, then SIGTERM, then SIGKILL; return the exit code."""
        if self.proc is None:
            return None
        try:
            for sig, timeout in ((signal.SIGINT, sigint_timeout), (signal.SIGTERM, sigterm_timeout),
                                 (signal.SIGKILL, 5.0)):
                if self.proc.poll() is not None:
                    break
                self._signal_group(sig)
                try:
                    self.proc.wait(timeout=timeout)
                except subprocess.TimeoutExpired:
                    continue
            # Children left in the group (none expected) are killed too.
            self._signal_group(signal.SIGKILL)
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None
        return self.proc.poll()

    def __enter__(self) -> NodeProcess:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()


@pytest.fixture
def node_processes(tmp_path) -> Iterator[Callable[..., NodeProcess]]:
    """Factory fixture: ``start(module, params_file, **kwargs)`` -> started NodeProcess; all stopped at teardown.

    Logs default to ``tmp_path/<module>.log``; on a failing test the tail of each log is printed.
    """
    started: list[NodeProcess] = []

    def start(module: str, params_file: str | Path | None = None, **kwargs) -> NodeProcess:
        name = module.rsplit(".", 1)[-1]
        kwargs.setdefault("log_path", tmp_path / f"{name}-{len(started)}.log")
        proc = NodeProcess(module, params_file, **kwargs)
        started.append(proc)
        return proc.start()

    try:
        yield start
    finally:
        for proc in reversed(started):
            proc.stop()
        for proc in started:
            tail = proc.output()[-3000:]
            print(f"----- {proc.module} (exit {proc.returncode}) log tail -----\n{tail}")


@contextlib.contextmanager
def cpu_hogs(count: int | None = None) -> Iterator[list[subprocess.Popen]]:
    """Busy-loop subprocesses (one per core by default), each in its own group, always killed on exit."""
    if count is None:
        count = os.cpu_count() or 2
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(count):
            procs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True,
                                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL))
        yield procs
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
        for p in procs:
            p.wait(timeout=10)


def spin_until(executor, predicate: Callable[[], bool], timeout: float, step: float = 0.02) -> bool:
    """Spin ``executor`` until ``predicate()`` is true; False on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step)
    return predicate()


# ------------------------------------------------------------------------------------------------
# In-process rclpy harness: a private context, one node, a SingleThreadedExecutor, recorders and a
# scripted lockstep controller. Importing rclpy lazily keeps this module usable without a ROS setup.
# ------------------------------------------------------------------------------------------------

class RosHarness:
    """A private rclpy context with one node and a SingleThreadedExecutor; ``close()`` shuts it down."""

    def __init__(self, name: str = "test_harness"):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.subscriptions: dict = {}

    def spin_until(self, predicate: Callable[[], bool], timeout: float) -> bool:
        return spin_until(self.executor, predicate, timeout)

    def spin_for(self, seconds: float) -> None:
        spin_until(self.executor, lambda: False, seconds)

    def record(self, topic: str, msg_type, qos=None) -> list:
        """Subscribe ``topic`` and return the list its messages are appended to (arrival order)."""
        from blind_planner.nodes.common import STEP_QOS

        out: list = []
        self.subscriptions[topic] = self.node.create_subscription(msg_type, topic, out.append,
                                                                  qos if qos is not None else STEP_QOS)
        return out

    def wait_matched(self, topics: Sequence[str], timeout: float, settle: float = 0.3) -> bool:
        """Spin until every recorded subscription in ``topics`` has matched a publisher, then ``settle`` s
        more (the writers' side of the match follows shortly; volatile samples sent before it are lost)."""
        ok = self.spin_until(lambda: all(self.subscriptions[t].get_publisher_count() >= 1 for t in topics), timeout)
        if ok:
            self.spin_for(settle)
        return ok

    def close(self) -> None:
        import rclpy

        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> RosHarness:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@pytest.fixture
def ros_harness() -> Iterator[RosHarness]:
    """A RosHarness that is always shut down."""
    harness = RosHarness()
    try:
        yield harness
    finally:
        harness.close()


class ScriptedController:
    """Answers every ``ground_truth/pose`` (or ``pose_topic``) with ``cmd_vel`` stamped like the pose.

    ``policy(stamp_ns, x) -> u`` must depend only on its arguments, so the closed loop is a pure
    function of the scenario. A repeated stamp (a resend) gets the same command again. ``poses`` maps
    stamp -> state ``(n,)`` in arrival order (first copy of each stamp).
    """

    def __init__(self, harness: RosHarness, policy: Callable, n: int = 2, pose_topic: str = "ground_truth/pose",
                 answer: bool = True):
        from geometry_msgs.msg import PoseStamped, TwistStamped

        from blind_planner.nodes.common import STEP_QOS
        from blind_planner.topics import CMD_VEL

        self.policy = policy
        self.n = n
        self.answer = answer
        self.poses: dict[int, tuple] = {}
        self.commands: dict[int, tuple] = {}
        self.pub = harness.node.create_publisher(TwistStamped, CMD_VEL, STEP_QOS)
        harness.node.create_subscription(PoseStamped, pose_topic, self._on_pose, STEP_QOS)

    def _on_pose(self, msg) -> None:
        from msg_adapters import input_to_twist, pose_to_state

        x, stamp = pose_to_state(msg, self.n)
        if stamp not in self.poses:
            self.poses[stamp] = tuple(float(v) for v in x)
            self.commands[stamp] = tuple(float(v) for v in self.policy(stamp, x))
        if self.answer:
            self.pub.publish(input_to_twist(self.commands[stamp], stamp))

    @property
    def last_stamp(self) -> int:
        return max(self.poses) if self.poses else -1


def write_node_params(raw_scenario: dict, out_dir: str | Path, extra: dict | None = None) -> dict[str, Path]:
    """Validate ``raw_scenario``, write its per-node params files into ``out_dir`` (see
    ``config.node_parameter_files``) and merge ``extra`` = ``{node: {param: value}}`` into them."""
    import yaml

    from blind_planner.scenario.config import Scenario, node_parameter_files

    paths = node_parameter_files(Scenario.from_dict(raw_scenario), out_dir)
    for node, params in (extra or {}).items():
        doc = yaml.safe_load(paths[node].read_text())
        doc["/**"]["ros__parameters"].update(params)
        paths[node].write_text(yaml.safe_dump(doc, sort_keys=True))
    return paths
