"""Run one closed loop: start the five nodes, publish the goal, record until the run ends, stop all.

``run()`` is what ``blind-planner run`` calls. Sequence:

1. write ``scenario.resolved.yaml`` and ``<node>.params.yaml`` into the run folder;
2. lease a fresh ROS domain id and build the isolated environment (localhost discovery,
   ``ROS_LOG_DIR`` = ``<run>/ros_log``);
3. start every node as its own process (:mod:`blind_planner.run.processes`), then an rclpy context of
   its own in this process with the :class:`~blind_planner.run.monitor.RunMonitor` node;
4. wait until every node is in the ROS graph (timeout names the missing ones) and the monitor's
   subscriptions are matched, then latch the goal on ``goal_pose``;
5. spin the monitor until the tracker decides the outcome, a node dies, SIGINT/SIGTERM arrives,
   or the wall-clock limit passes; then drain briefly so the last rows are complete;
6. stop the nodes (SIGINT, SIGTERM, SIGKILL) and write metrics.json and report.md - in every case, also after
   a failure or an interruption (a ``finally``).

``<run>/run.json`` tells tools which domain the run uses (``blind-planner topics --run DIR``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from blind_planner.errors import ConfigError, OrchestratorError
from blind_planner.run import ros_env
from blind_planner.run.processes import (
    NodeDiedError,
    NodeProcess,
    ProcessGroup,
    module_env,
    node_command,
    wait_for_graph,
)
from blind_planner.run.progress import ProgressLine, format_progress
from blind_planner.run.recording import write_json_atomic
from blind_planner.run.results import RunResult
from blind_planner.run.ros_env import domain_id_lease, isolated_env
from blind_planner.run.run_state import mark_stale, process_start_ticks, run_in_progress
from blind_planner.scenario.config import NODE_NAMES, Scenario, node_parameter_files
from blind_planner.topics import APPLIED_CMD, CLOCK, CMD_VEL, GATE_TICK, GROUND_TRUTH_POSE
from blind_planner.views.report import try_run_report

DEFAULT_WALL_LIMIT_S = 3600.0
DEFAULT_STARTUP_TIMEOUT_S = 60.0
#: Per-step topics the recorder must be connected to before the goal goes out (by publishing node).
REQUIRED_PUBLISHERS = {
    "quadrotor_sim": (CLOCK, GROUND_TRUTH_POSE, APPLIED_CMD),
    "observation_gate": (GATE_TICK,),
}


@dataclass
class RunOutcome:
    """What ``run()`` returns: the result, the metrics written to metrics.json, the run folder."""

    result: RunResult
    metrics: dict
    out_dir: Path

    @property
    def success(self) -> bool:
        return self.result.success


class StopRequest:
    """Turns SIGINT / SIGTERM / SIGHUP into a flag the run loop polls (handlers restored on exit).

    Handlers are only installed from the main thread and when ``enabled``.
    """

    def __init__(self, enabled: bool = True):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def _handler(self, signum: int, frame) -> None:
        if self.signum is None:
            self.signum = signum

    def __enter__(self) -> StopRequest:
        if self.enabled:
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                self._previous[sig] = signal.getsignal(sig)
                signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, prev in self._previous.items():
            signal.signal(sig, prev if prev is not None else signal.SIG_DFL)
        self._previous.clear()

    def reason(self) -> str | None:
        if self.signum is None:
            return None
        return f"interrupted by {signal.Signals(self.signum).name}"


@contextlib.contextmanager
def _process_environment(env: dict[str, str]) -> Iterator[None]:
    """Apply the run's discovery range, transport profile and log dir to this process while the run's
    context lives."""
    with ros_env.environment_applied({k: env.get(k) for k in ros_env.PROCESS_KEYS}):
        yield


def node_processes(out_dir: Path, params: dict[str, Path], env: dict[str, str], launcher: str = "auto",
                   nodes: Sequence[str] = NODE_NAMES,
                   command_overrides: dict[str, list[str]] | None = None) -> list[NodeProcess]:
    """One NodeProcess per node: its command (override, installed executable or module), log, env.

    Every node gets this process's copy of blind_planner first on PYTHONPATH, so the nodes run the
    same code as the orchestrator whichever launcher started them.
    """
    node_env = module_env(env)
    procs = []
    for name in nodes:
        if command_overrides and name in command_overrides:
            argv = list(command_overrides[name])
        else:
            argv = node_command(name, params.get(name), launcher=launcher)
        procs.append(NodeProcess(name, argv, out_dir / "logs" / f"{name}.log", env=node_env))
    return procs


def _died(p: NodeProcess) -> dict:
    return {"node": p.name, "exit_code": p.returncode, "log_tail": p.log_tail()}


def _write_run_info(out: Path, domain_id: int, group: ProcessGroup | None, state: str, **extra) -> None:
    info = {"pid": os.getpid(), "pid_start": process_start_ticks(os.getpid()), "domain_id": domain_id,
            "state": state,
            "nodes": {} if group is None else {p.name: {"pid": p.pid, "log": str(p.log_path), "argv": p.argv}
                                               for p in group}}
    info.update(extra)
    write_json_atomic(out / "run.json", info)


class _Run:
    """One run's state across its phases (start, wait until ready, record, shut down)."""

    def __init__(self, scenario: Scenario, out: Path, *, record: bool, nodes: Sequence[str], err: TextIO,
                 line: ProgressLine, stop: StopRequest, domain_id: int):
        from blind_planner.run.tracker import RunTracker

        self.scenario, self.out, self.record, self.nodes = scenario, out, record, tuple(nodes)
        self.err, self.line, self.stop, self.domain_id = err, line, stop, domain_id
        self.tracker = RunTracker(scenario, out)
        self.group: ProcessGroup | None = None
        self.monitor = self.ctx = self.executor = None
        self.started = False
        self.died: dict | None = None
        self.t0 = time.monotonic()
        self.t_goal: float | None = None
        self.t_end: float | None = None

    def report(self, text: str) -> None:
        self.line.close()
        print(f"blind-planner: {text}", file=self.err, flush=True)

    def idle(self, seconds: float) -> None:
        self.executor.spin_once(timeout_sec=seconds)

    def _wait(self, cond, timeout_s: float) -> None:
        """Spin until ``cond()`` holds, the timeout passes, or a stop signal arrives."""
        deadline = time.monotonic() + timeout_s
        while not cond() and time.monotonic() < deadline and not self.stop.reason():
            self.idle(0.05)

    def start(self, procs: list[NodeProcess]) -> None:
        """Start the node processes, then this process's own rclpy context and the monitor."""
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        from blind_planner.run.monitor import RunMonitor

        self.group = ProcessGroup(procs)
        # Fork before this process has DDS threads (preexec_fn after fork is then safest).
        self.group.start_all()
        self.started = True
        _write_run_info(self.out, self.domain_id, self.group, "starting")
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.monitor = RunMonitor(self.scenario, self.tracker, self.out / "bag" if self.record else None,
                                  context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.monitor)

    def wait_ready(self, startup_timeout_s: float, match_timeout_s: float) -> None:
        """Every node in the graph; the recorder matched; the first step seen when something commands."""
        wait_for_graph(self.monitor, self.group, startup_timeout_s, idle=self.idle, should_abort=self.stop.reason)
        required = tuple(t for node, topics in REQUIRED_PUBLISHERS.items() if node in self.nodes for t in topics)
        self._wait(lambda: not self.monitor.unmatched_topics(required), match_timeout_s)
        unmatched = self.monitor.unmatched_topics(required)
        if unmatched:
            self.tracker.events.emit("recorder_unmatched", None, topics=unmatched)
        # With a commander the simulator starts stepping; see its first step (it is resent every
        # resend_period_s) before the goal lets anything move, so that row 0 is never lost.
        if "quadrotor_sim" in self.nodes and self.monitor.count_publishers(
                self.monitor.resolve_topic_name(CMD_VEL)) > 0:
            need_tick = "observation_gate" in self.nodes
            self._wait(lambda: self.tracker.first_step_seen(need_tick), match_timeout_s)

    def record_until_end(self, wall_limit_s: float | None, drain_s: float) -> None:
        """Publish the goal and spin until the outcome; then let the last rows complete."""
        tracker = self.tracker
        self.monitor.publish_goal()
        self.t_goal = time.monotonic()
        _write_run_info(self.out, self.domain_id, self.group, "running")
        while not tracker.ended:
            self.idle(0.05)
            if tracker.ended:
                break
            dead = self.group.dead()
            if dead:
                self.node_died(NodeDiedError(dead[0], "during the run"))
            elif self.stop.reason():
                tracker.end(RunResult.INTERRUPTED, self.stop.reason())
            elif wall_limit_s and time.monotonic() - self.t_goal >= wall_limit_s:
                tracker.end(RunResult.TIMEOUT, f"wall-clock limit of {wall_limit_s:g} s reached")
            else:
                snap = tracker.progress()
                misses = snap.get("deadline_misses")
                self.line.update(format_progress(snap["sim_time_s"], snap["tile"], snap["mode"], snap["blind"],
                                                 "" if misses is None else f"deadline misses {misses}"))
                continue
            self.t_end = time.monotonic()
            return  # ended here: nothing more will come
        self.t_end = time.monotonic()
        self._wait(tracker.rows_ready, drain_s)  # ended by the tracker: the step's last inputs are in flight

    def node_died(self, exc: NodeDiedError) -> None:
        self.died = {"node": exc.process.name, "exit_code": exc.process.returncode,
                     "log_tail": exc.process.log_tail()}
        self.report(f"{exc.process.death_report()}\nstopping the other nodes")
        self.tracker.events.emit("node_died", self.tracker.sim_now, node=self.died["node"],
                                 exit_code=self.died["exit_code"])
        self.tracker.end(RunResult.FAILED_NODE_DIED, str(exc))

    def failed(self, exc: OrchestratorError) -> None:
        if not self.started:  # a node could not be started at all
            self.tracker.end(RunResult.FAILED_NODE_DIED, str(exc))
        elif self.stop.reason():
            self.tracker.end(RunResult.INTERRUPTED, self.stop.reason())
        else:
            self.tracker.end(RunResult.TIMEOUT, str(exc))
        self.report(str(exc))

    def shut_down(self) -> dict:
        """Stop the nodes, close the bag and the context, write metrics.json and report.md; return the metrics."""
        self.line.close()
        self.t_end = self.t_end or time.monotonic()
        exit_codes: dict[str, int | None] = {}
        received: dict[str, int] = {}
        if self.group is not None:
            if self.group.alive():
                _write_run_info(self.out, self.domain_id, self.group, "stopping")
            exit_codes = self.group.stop()
        if self.monitor is not None:
            received = self.monitor.close()
        if self.executor is not None:
            self.executor.shutdown(timeout_sec=1.0)
        if self.monitor is not None:
            self.monitor.destroy_node()
        if self.ctx is not None:
            self.ctx.try_shutdown()
        metrics = self.tracker.close(
            wall_time_s=(self.t_end - self.t_goal) if self.t_goal is not None else 0.0,
            startup_wall_s=(self.t_goal or self.t_end) - self.t0, total_wall_s=time.monotonic() - self.t0,
            node_exit_codes=exit_codes, died_node=self.died, domain_id=self.domain_id, messages_received=received,
            bag="bag" if self.record and self.monitor is not None else None)
        write_json_atomic(self.out / "metrics.json", metrics)
        _write_run_info(self.out, self.domain_id, self.group, "finished", result=metrics["result"])
        try_run_report(self.out)
        return metrics


def run(scenario: Scenario, out_dir: str | Path, *, record: bool = True, progress: bool = False,
        stream: TextIO | None = None, wall_limit_s: float | None = DEFAULT_WALL_LIMIT_S,
        startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S, launcher: str = "auto",
        handle_signals: bool = True, nodes: Sequence[str] = NODE_NAMES,
        command_overrides: dict[str, list[str]] | None = None, drain_s: float = 2.0,
        match_timeout_s: float = 10.0, err: TextIO | None = None) -> RunOutcome:
    """Run the scenario's closed loop into ``out_dir`` and return how it ended.

    ``wall_limit_s`` (None or 0: no limit) ends the run as TIMEOUT; ``launcher`` picks installed
    executables or ``python -m`` (see :func:`blind_planner.run.processes.node_command`); ``nodes``
    and ``command_overrides`` (argv per node) exist for tests. Errors and a node's death are
    reported on ``err`` (stderr); metrics.json is written in every case.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    live = run_in_progress(out)
    if live is not None:
        raise ConfigError("--out", f"{out} is in use by a running orchestrator (pid {live.get('pid')})")
    previous = mark_stale(out)
    if previous is not None:
        print(f"blind-planner: the previous run in {out} never finished (orchestrator pid {previous.get('pid')} "
              f"is gone; run.json marked stale); its files are replaced", file=err if err is not None else sys.stderr)
    # a reused folder must not show an old outcome
    for stale in ("metrics.json", "run.json", "report.md", "figure.png", "views.jsonl"):
        (out / stale).unlink(missing_ok=True)
    if (out / "bag").exists():
        shutil.rmtree(out / "bag")
    params = node_parameter_files(scenario, out, monitored=True)
    line = ProgressLine(stream if stream is not None else sys.stdout, enabled=progress)
    with StopRequest(handle_signals) as stop, domain_id_lease() as domain_id:
        env = isolated_env(domain_id, out / "ros_log")
        r = _Run(scenario, out, record=record, nodes=nodes, err=err if err is not None else sys.stderr,
                 line=line, stop=stop, domain_id=domain_id)
        with _process_environment(env):
            try:
                r.start(node_processes(out, params, env, launcher, nodes, command_overrides))
                r.wait_ready(startup_timeout_s, match_timeout_s)
                r.record_until_end(wall_limit_s, drain_s)
            except NodeDiedError as exc:
                r.node_died(exc)
            except OrchestratorError as exc:
                r.failed(exc)
            except BaseException as exc:  # KeyboardInterrupt (no handlers installed) or a bug: record, re-raise
                r.tracker.end(RunResult.INTERRUPTED, f"orchestrator stopped by {type(exc).__name__}: {exc}")
                raise
            finally:
                metrics = r.shut_down()
    return RunOutcome(RunResult(metrics["result"]), metrics, out)


def summary_line(metrics: dict) -> str:
    """One line describing a finished run (for the CLI)."""
    def s(v, unit=" s"):
        return "-" if v is None else f"{v:.2f}{unit}"

    parts = [f"result: {metrics['result']}"]
    if metrics.get("failure_reason"):
        parts.append(f"reason: {metrics['failure_reason']}")
    parts += [f"traversal {s(metrics.get('traversal_time_s'))}", f"blind {s(metrics.get('blind_time_s'))}",
              f"blind tiles entered {metrics.get('blind_tiles_entered')}",
              f"final error {s(metrics.get('final_error_m'), ' m')}", f"wall {s(metrics.get('wall_time_s'))}"]
    if metrics.get("real_time"):
        misses = metrics.get("deadline_misses")
        parts.append("deadline misses: not reported" if misses is None else
                     f"deadline misses {misses}" + (" (commands late: NOT real-time clean)" if misses else ""))
    return "; ".join(parts)
