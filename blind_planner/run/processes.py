"""Node processes of one run: start, watch, wait for the ROS graph, and stop them all.

Each node runs as its own OS process in its own process group, so a Ctrl-C at the terminal reaches
only the orchestrator, which then stops the nodes in order: SIGINT (rclpy's clean shutdown), then
SIGTERM, then SIGKILL, each after a grace period. stdout and stderr of a node go to
``<run>/logs/<node>.log``. On Linux every child also gets ``PR_SET_PDEATHSIG`` so that it is sent
SIGKILL if the orchestrator dies without cleaning up (even by SIGKILL): SIGKILL because a node busy
in a long computation may not act on SIGTERM for a while, and nothing may outlive the run. The
kernel ties that signal to the *thread* that forked the child: start the processes from a thread
that lives as long as the run (the orchestrator uses its main thread).
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from blind_planner.errors import OrchestratorError

#: Signal a child gets when the orchestrator dies (SIGKILL: immediate even for a busy node).
PDEATHSIG = signal.SIGKILL
_PR_SET_PDEATHSIG = 1
#: Launcher choices: installed executables (ros2-run layout) when present, else ``python -m``.
LAUNCHERS = ("auto", "installed", "module")
LOG_TAIL_LINES = 20


class NodeDiedError(OrchestratorError):
    """A node process exited while the orchestrator waited for it; ``process`` is the NodeProcess."""

    def __init__(self, process: NodeProcess, when: str):
        self.process = process
        super().__init__(f"node {process.name!r} died {when} ({describe_exit(process.returncode)})")


def _resolve_prctl() -> Callable | None:
    """Resolve libc's prctl once, in the parent, so the child only calls an already-bound function."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.prctl
    except (OSError, AttributeError):  # pragma: no cover - every glibc/musl has prctl
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    fn.restype = ctypes.c_int
    return fn


_PRCTL = _resolve_prctl()


def _death_signal_preexec(parent_pid: int) -> Callable[[], None] | None:
    """preexec_fn that asks the kernel to signal the child when its parent dies (Linux only)."""
    if _PRCTL is None:
        return None
    prctl = _PRCTL

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(PDEATHSIG), 0, 0, 0)
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os._exit(1)

    return preexec


def installed_executable(node: str, prefix: str | Path | None = None) -> Path | None:
    """``<prefix>/lib/blind_planner/<node>`` (where ``ros2 run`` looks) if it exists and is executable."""
    path = Path(sys.prefix if prefix is None else prefix) / "lib" / "blind_planner" / node
    return path if path.is_file() and os.access(path, os.X_OK) else None


def node_command(node: str, params_file: str | Path | None = None, launcher: str = "auto",
                 prefix: str | Path | None = None, python: str = sys.executable) -> list[str]:
    """argv that starts ``node``: the installed executable or ``python -m blind_planner.nodes.<node>``.

    ``launcher`` is ``auto`` (installed when present, else module), ``installed`` (error when
    missing) or ``module`` (always the source of the package this process imported).
    """
    if launcher not in LAUNCHERS:
        raise OrchestratorError(f"unknown launcher {launcher!r}; expected one of {list(LAUNCHERS)}")
    exe = installed_executable(node, prefix) if launcher in ("auto", "installed") else None
    if launcher == "installed" and exe is None:
        where = Path(sys.prefix if prefix is None else prefix) / "lib" / "blind_planner" / node
        raise OrchestratorError(f"node executable {where} not found (install the package, or use launcher "
                                "'module')")
    argv = [str(exe)] if exe is not None else [python, "-m", f"blind_planner.nodes.{node}"]
    if params_file is not None:
        argv += ["--ros-args", "--params-file", str(params_file)]
    return argv


def module_env(env: dict[str, str]) -> dict[str, str]:
    """``env`` with this process's copy of blind_planner first on PYTHONPATH (for ``python -m`` nodes)."""
    root = str(Path(__file__).resolve().parents[1])
    parts = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p and p != root]
    out = dict(env)
    out["PYTHONPATH"] = os.pathsep.join([root] + parts)
    return out


def describe_exit(code: int | None) -> str:
    """Human text for a Popen return code (negative = killed by that signal)."""
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def read_tail(path: str | Path, lines: int = LOG_TAIL_LINES, max_bytes: int = 65536) -> list[str]:
    """Last ``lines`` lines of a text file (empty when it does not exist)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - max_bytes))
            data = fh.read()
    except OSError:
        return []
    text = data.decode("utf-8", errors="replace").splitlines()
    return text[-lines:] if lines > 0 else []


@dataclass
class NodeProcess:
    """One node executable run as its own process group, output to ``log_path``.

    ``ros_name`` is the node name it takes in the ROS graph (defaults to ``name``).
    """

    name: str
    argv: list[str]
    log_path: Path
    env: dict[str, str] | None = None
    cwd: str | Path | None = None
    ros_name: str = ""
    popen: subprocess.Popen | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.log_path = Path(self.log_path)
        self.ros_name = self.ros_name or self.name

    def start(self) -> None:
        """Start the process (own process group, parent-death signal, log file)."""
        if self.popen is not None:
            raise OrchestratorError(f"node {self.name!r} was already started")
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "wb", buffering=0) as log:
            log.write(f"# {' '.join(self.argv)}\n".encode())
            try:
                self.popen = subprocess.Popen(
                    self.argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                    env=self.env, cwd=self.cwd, process_group=0, close_fds=True,
                    preexec_fn=_death_signal_preexec(os.getpid()))
            except OSError as exc:
                raise OrchestratorError(f"cannot start node {self.name!r} ({self.argv[0]}): {exc.strerror}") from None

    @property
    def pid(self) -> int | None:
        return None if self.popen is None else self.popen.pid

    def poll(self) -> int | None:
        """Exit code, or None while it runs (or was never started)."""
        return None if self.popen is None else self.popen.poll()

    @property
    def running(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    @property
    def returncode(self) -> int | None:
        return None if self.popen is None else self.popen.returncode

    def signal(self, sig: int) -> None:
        """Send ``sig`` to the node's process group (it and anything it started)."""
        if not self.running:
            return
        try:
            os.killpg(self.popen.pid, sig)
        except ProcessLookupError:
            pass
        except PermissionError:  # pragma: no cover - group leader gone, pgid reused elsewhere
            self.popen.send_signal(sig)

    def log_tail(self, lines: int = LOG_TAIL_LINES) -> list[str]:
        return read_tail(self.log_path, lines)

    def death_report(self, lines: int = LOG_TAIL_LINES) -> str:
        """'node X exited (...)' plus the tail of its log, for error messages."""
        tail = self.log_tail(lines)
        text = f"node {self.name!r} died ({describe_exit(self.returncode)})"
        if tail:
            text += f"; last {len(tail)} lines of {self.log_path}:\n" + "\n".join(f"    {t}" for t in tail)
        else:
            text += f"; its log {self.log_path} is empty"
        return text


class ProcessGroup:
    """The node processes of one run: start all, find the dead, stop all in order."""

    def __init__(self, processes: Iterable[NodeProcess]):
        self.processes = list(processes)
        names = [p.name for p in self.processes]
        if len(set(names)) != len(names):
            raise OrchestratorError(f"duplicate node names in {names}")

    def __iter__(self):
        return iter(self.processes)

    def __getitem__(self, name: str) -> NodeProcess:
        for p in self.processes:
            if p.name == name:
                return p
        raise KeyError(name)

    def start_all(self) -> None:
        """Start every process; on a failure stop the ones already started and re-raise."""
        try:
            for p in self.processes:
                p.start()
        except BaseException:
            self.stop()
            raise

    def dead(self) -> list[NodeProcess]:
        """Processes that were started and have exited."""
        return [p for p in self.processes if p.popen is not None and p.poll() is not None]

    def alive(self) -> list[NodeProcess]:
        return [p for p in self.processes if p.running]

    def exit_codes(self) -> dict[str, int | None]:
        return {p.name: p.poll() for p in self.processes}

    def pids(self) -> dict[str, int | None]:
        return {p.name: p.pid for p in self.processes}

    def _wait(self, deadline: float) -> bool:
        while time.monotonic() < deadline:
            if not self.alive():
                return True
            time.sleep(0.02)
        return not self.alive()

    def stop(self, int_grace_s: float = 10.0, term_grace_s: float = 2.0, kill_grace_s: float = 2.0
             ) -> dict[str, int | None]:
        """SIGINT every live process, then SIGTERM, then SIGKILL the stragglers; return the exit codes.

        The SIGINT grace is long because a clean stop on a loaded machine can take seconds (DDS teardown,
        a callback finishing): 3 s SIGKILLed a planner of a successful run once under `make reliability`'s
        load. A process that exits sooner ends the wait sooner."""
        for sig, grace in ((signal.SIGINT, int_grace_s), (signal.SIGTERM, term_grace_s),
                           (signal.SIGKILL, kill_grace_s)):
            live = self.alive()
            if not live:
                break
            for p in live:
                p.signal(sig)
            self._wait(time.monotonic() + grace)
        return self.exit_codes()


def missing_nodes(present: Iterable[tuple[str, str]], expected: Sequence[str]) -> list[str]:
    """Names in ``expected`` not among the ``(name, namespace)`` pairs of the graph."""
    names = {n for n, _ in present}
    return [e for e in expected if e not in names]


def wait_for_graph(graph_node, group: ProcessGroup, timeout_s: float,
                   idle: Callable[[float], None] | None = None,
                   should_abort: Callable[[], str | None] | None = None) -> float:
    """Block until every process's ``ros_name`` shows in ``graph_node``'s view of the ROS graph.

    ``idle(seconds)`` is called between polls (the orchestrator spins its executor there; default:
    sleep). Raises OrchestratorError naming a node that died meanwhile (with exit code and log
    tail), the nodes still missing at the timeout, or the reason ``should_abort()`` returns.
    Returns the seconds it took.
    """
    idle = idle or time.sleep
    start = time.monotonic()
    expected = [p.ros_name for p in group]
    while True:
        dead = group.dead()
        if dead:
            raise NodeDiedError(dead[0], "before joining the ROS graph")
        if should_abort is not None:
            reason = should_abort()
            if reason:
                raise OrchestratorError(reason)
        missing = missing_nodes(graph_node.get_node_names_and_namespaces(), expected)
        if not missing:
            return time.monotonic() - start
        if time.monotonic() - start >= timeout_s:
            logs = ", ".join(str(group[p.name].log_path) for p in group if p.ros_name in missing)
            raise OrchestratorError(
                f"node(s) did not join the ROS graph within {timeout_s:g} s: {', '.join(missing)} "
                f"(the process(es) are still running; see {logs})")
        idle(0.05)
