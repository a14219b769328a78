"""One closed-loop run's bookkeeping, free of ROS: how it ended, its trajectory, events and metrics.

:class:`RunTracker` is fed decoded per-step data (true pose, applied command, gate tick,
controller state), the nodes' status payloads and the abstraction and policy documents; it decides
the outcome (success, a failure event, the sim-time limit), writes trajectory.csv, events.jsonl and
views.jsonl as it goes, and assembles metrics.json. The ROS run's monitor
(:mod:`blind_planner.run.monitor`) and the in-process loop (:mod:`blind_planner.run.in_process`)
both feed one, so both kinds of run report the same metrics and write the same files.

Determinism: per-step data is keyed by its stamp and taken in stamp order per stream (repeats of
a stamp, from the simulator's resend, are ignored), also when a stream arrives out of order
(:class:`StampOrder`: the monitor's two subscriptions of a record stream can start at different
steps, docs/ARCHITECTURE.md §6 "Record streams out of order"); once the outcome is decided at stamp
``t_end`` nothing later than ``t_end`` enters the trajectory or the metrics, so a lockstep run's
trajectory.csv and its step-derived metrics are a function of its scenario (wall-clock fields,
message counts and the nodes' last status payloads are not).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from blind_planner.run.recording import EventLog, TrajectoryWriter, dedupe_consecutive
from blind_planner.run.results import RunResult
from blind_planner.scenario.config import Scenario
from blind_planner.scenario.goals import GoalSchedule
from blind_planner.views.history import VIEWS_FILE, ViewsLog, abstraction_view, policy_view

METRICS_SCHEMA_VERSION = 1
#: Status ``event`` values that end a run, and how.
FAILURE_EVENTS = {
    "left_workspace": RunResult.FAILED_LEFT_WORKSPACE,
    "no_policy": RunResult.FAILED_NO_POLICY,
    "blind_too_long": RunResult.FAILED_BLIND_TOO_LONG,
    "max_sim_time": RunResult.TIMEOUT,
}


#: The fields of the controller's ``event: latency`` status kept in metrics.json (controller_latency).
LATENCY_FIELDS = ("periods", "p50_ms", "p99_ms", "max_ms", "skipped", "forced", "real_time")
#: ... and of every step node's (step_latency): identification and the planner add the steps they gave
#: up as lost in real time (their inputs never came, docs/ARCHITECTURE.md §3 "Real time").
STEP_LATENCY_FIELDS = LATENCY_FIELDS + ("lost_steps",)

#: The input topic whose rejections the gate's and simulator's status ``rejected`` counts.
_INPUT_TOPIC = {"observation_gate": "ground_truth/pose", "quadrotor_sim": "cmd_vel"}


class StampOrder:
    """A per-step stream (gate ticks, controller states) handed on in stamp order, whatever its arrival order.

    A sample waits until it is the stream's next step (the one after the last handed on; step 0
    first) or its trajectory row has been written (``sealed``: an earlier sample can no longer
    count); a stamp handed on or waiting already is a repeat and is refused.
    """

    def __init__(self, period_ns: int):
        self.period_ns = int(period_ns)
        self.last: int | None = None      #: the newest stamp handed on
        self._waiting: dict[int, tuple] = {}

    def add(self, stamp: int, item: tuple) -> bool:
        """Queue ``item`` for ``stamp``; False (ignored) for a repeat or a stamp already passed."""
        if (self.last is not None and stamp <= self.last) or stamp in self._waiting:
            return False
        self._waiting[stamp] = item
        return True

    def take(self, sealed: int | None = None, every: bool = False) -> list[tuple[int, tuple]]:
        """The samples that may go on now (``every``: all that wait), in stamp order."""
        out = []
        while self._waiting:
            stamp = min(self._waiting)
            following = 0 if self.last is None else self.last + self.period_ns
            if not (every or stamp <= following or (sealed is not None and stamp <= sealed)):
                break
            out.append((stamp, self._waiting.pop(stamp)))
            self.last = stamp
        return out


class RunTracker:
    """ROS-free bookkeeping of one run: outcome, trajectory rows, events and metrics."""

    def __init__(self, scenario: Scenario, out_dir: str | Path | None, lag_steps: int | None = None):
        """``out_dir`` None: nothing is written (the in-process loop's metrics without a run folder)."""
        self.scenario = scenario
        self.out_dir = None if out_dir is None else Path(out_dir)
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        self.n, self.m = scenario.n, scenario.m
        #: (first step stamp, goal) in stamp order: success and final error follow the planner's goals
        self._goals: list[tuple[int, np.ndarray]] = [(0, scenario.target)]
        self.tolerance = float(scenario["target_tolerance"])
        self.blind_boxes = scenario.blind_regions
        self.dt_ns = scenario.period_ns
        #: stamp of the last step (Scenario.max_steps): a pose stamped there or later ends the run
        self.max_ns = scenario.max_stamp_ns
        self.events = EventLog(None if out_dir is None else self.out_dir / "events.jsonl")
        kw = {} if lag_steps is None else {"lag_steps": lag_steps}
        self.trajectory = TrajectoryWriter(None if out_dir is None else self.out_dir / "trajectory.csv",
                                           self.n, self.m, **kw)
        #: views.jsonl: every abstraction and policy version (what the figure shows as known at a time)
        self.views = ViewsLog(None if out_dir is None else self.out_dir / VIEWS_FILE)
        self.result: RunResult | None = None
        self.failure_reason: str | None = None
        self.end_stamp: int | None = None
        self.first_stamp: int | None = None
        self.last_pose: tuple[int, np.ndarray] | None = None
        self.success_stamp: int | None = None
        self.sim_now: int | None = None
        self._ticks: dict[int, bool] = {}
        #: gate ticks and controller states, each taken in stamp order (repeats ignored)
        self._tick_order = StampOrder(self.dt_ns)
        self._ctrl_order = StampOrder(self.dt_ns)
        self._newest_ctrl: tuple[int, Any, Any] | None = None   # (stamp, tile, mode) for the progress line
        self._last_observed: bool | None = None
        self._sight_lost_at: int | None = None
        self._tile: Any = None
        self._mode: Any = None
        self._tile_blind: bool | None = None
        self._have_ctrl = False
        self.tiles_visited: list[Any] = []
        self.blind_tiles_entered = 0
        self._in_blind_box = False
        self.blind_box_entries = 0
        self.replans = 0
        self.identified_tiles = 0
        self.dropouts = 0
        self.unintended_transitions = 0
        #: unidentified tiles crossed on their predicted certificate (control.unidentified_tiles: cross_certified)
        self.tiles_crossed_on_prediction = 0
        self.status_errors = 0
        self.rejected_messages = 0            # rejected by the run monitor itself
        #: Messages each node dropped as invalid, per topic (from the nodes' status), and pose conflicts.
        self.rejections: dict[str, dict[str, int]] = {}
        self.pose_conflicts: dict[str, int] = {}
        self.node_status: dict[str, dict] = {}
        #: the first policy's {stamp_ns, version, expected_time_s, success_probability}: metrics predicted_*
        self.first_policy: dict | None = None
        #: real time: steps whose applied command was not stamped for them (None: lockstep, not counted)
        self.real_time = float(scenario["sim.real_time_factor"]) > 0
        self.deadline_misses: int | None = None if self.real_time else 0
        #: the controller's per-period latency summary (its newest ``event: latency`` status)
        self.controller_latency: dict | None = None
        #: every step node's per-step latency summary (identification, ssp_planner, controller)
        self.step_latency: dict[str, dict] = {}
        self._last_status_payload: dict[str, dict] = {}
        self._pose_stamps = 0
        # The scenario's goal changes are known before the run, to the cores and to the record alike
        # (scenario.goals): taking them from the planner's status would make the record depend on when
        # a late-matching subscription delivers it.
        for scheduled in GoalSchedule.for_scenario(scenario).scheduled:
            self.on_status({"node": "ssp_planner", "level": "ok", "event": "goal_accepted",
                            "stamp_ns": scheduled.effective_ns, "goal": scheduled.goal.tolist(),
                            "requested_ns": scheduled.requested_ns, "late": False, "wall_clock": False})

    # -- outcome ----------------------------------------------------------------------------

    @property
    def ended(self) -> bool:
        return self.result is not None

    def _beyond_end(self, stamp: int) -> bool:
        return self.end_stamp is not None and stamp > self.end_stamp

    def end(self, result: RunResult, reason: str | None = None, stamp: int | None = None) -> bool:
        """Decide the outcome (first call wins); ``stamp`` defaults to the latest true pose's stamp."""
        if self.result is not None:
            return False
        self.result = result
        self.failure_reason = None if result.success else (reason or result.value)
        if stamp is None and self.last_pose is not None:
            stamp = self.last_pose[0]
        self.end_stamp = stamp
        self.trajectory.set_end(stamp)
        self.events.emit("run_end_decided", stamp, result=result.value, reason=self.failure_reason)
        return True

    # -- per-step streams -------------------------------------------------------------------

    def target_at(self, stamp: int) -> np.ndarray:
        """The goal in effect at step ``stamp`` (the scenario's target until an accepted goal holds)."""
        goal = self._goals[0][1]
        for first, g in self._goals:
            if first <= stamp:
                goal = g
        return goal

    def on_clock(self, stamp: int) -> None:
        """Latest sim time seen (/clock or a pose): the time of events that carry no stamp."""
        if self.sim_now is None or stamp > self.sim_now:
            self.sim_now = stamp

    def on_pose(self, stamp: int, x: np.ndarray) -> None:
        """True state at ``stamp`` (ground_truth/pose): success and sim-time limit are decided here."""
        if (self.last_pose is not None and stamp <= self.last_pose[0]) or self._beyond_end(stamp):
            return
        x = np.asarray(x, dtype=float)
        self.on_clock(stamp)
        if self.first_stamp is None:
            self.first_stamp = stamp
        self.last_pose = (stamp, x)
        self._pose_stamps += 1
        self.trajectory.add(stamp, "x", x)
        inside = any(b.contains(x) for b in self.blind_boxes)
        if inside and not self._in_blind_box:
            self.blind_box_entries += 1
        self._in_blind_box = inside
        if not self.ended:
            if float(np.linalg.norm(x - self.target_at(stamp))) <= self.tolerance:
                self.success_stamp = stamp
                self.events.emit("target_reached", stamp, position=x.tolist())
                self.end(RunResult.SUCCEEDED, stamp=stamp)
            elif stamp >= self.max_ns:
                limit = float(self.scenario["sim.max_sim_time"])
                self.end(RunResult.TIMEOUT, f"sim time reached sim.max_sim_time = {limit:g} s", stamp)
        self._take_in_order()   # a row written after the lag lets what waited for it go on

    def on_cmd(self, stamp: int, u: np.ndarray) -> None:
        """Command the simulator applied over [stamp, stamp + dt)."""
        if not self._beyond_end(stamp):
            self.trajectory.add(stamp, "u", np.asarray(u, dtype=float))
            self._take_in_order()

    def _take_in_order(self, every: bool = False) -> None:
        """Hand on the gate ticks and controller states that may go on (:class:`StampOrder`)."""
        sealed = self.trajectory.last_written
        for stamp, item in self._tick_order.take(sealed, every):
            if not self._beyond_end(stamp):
                self._tick_in_order(stamp, *item)
        for stamp, item in self._ctrl_order.take(sealed, every):
            if not self._beyond_end(stamp):
                self._controller_state_in_order(stamp, *item)

    def on_tick(self, stamp: int, observed: bool, dropped: bool = False) -> None:
        """Gate tick: whether the pose of step ``stamp`` was measured (events in stamp order)."""
        if self._beyond_end(stamp) or not self._tick_order.add(stamp, (bool(observed), bool(dropped))):
            return
        self._ticks[stamp] = bool(observed)
        self.trajectory.add(stamp, "observed", bool(observed))
        self._take_in_order()

    def _tick_in_order(self, stamp: int, observed: bool, dropped: bool) -> None:
        if not observed and self._last_observed is not False:
            self._sight_lost_at = stamp
            self.events.emit("sight_lost", stamp, dropped=bool(dropped))
        elif observed and self._last_observed is False:
            lost = self._sight_lost_at
            self.events.emit("sight_regained", stamp, blind_for_s=None if lost is None else (stamp - lost) / 1e9)
        self._last_observed = bool(observed)

    def on_controller_state(self, stamp: int, tile: Any, mode: Any, tile_blind: bool | None) -> None:
        """Controller's per-step state: tile entries (blind ones counted) and mode changes, in stamp order."""
        if self._beyond_end(stamp) or not self._ctrl_order.add(stamp, (tile, mode, tile_blind)):
            return
        if self._newest_ctrl is None or stamp > self._newest_ctrl[0]:
            self._newest_ctrl = (stamp, tile, mode)
        self.trajectory.add(stamp, "ctrl", (tile, mode))
        self._take_in_order()

    def _controller_state_in_order(self, stamp: int, tile: Any, mode: Any, tile_blind: bool | None) -> None:
        first = not self._have_ctrl
        self._have_ctrl = True
        if tile is not None and (first or tile != self._tile):
            self.tiles_visited.append(tile)
            if tile_blind:
                self.blind_tiles_entered += 1
            self.events.emit("tile_entered", stamp, tile=tile, blind=bool(tile_blind),
                             previous=None if first else self._tile)
        if mode is not None and (first or mode != self._mode):
            self.events.emit("mode_changed", stamp, mode=mode, previous=None if first else self._mode)
        self._tile, self._mode, self._tile_blind = tile, mode, tile_blind

    def on_abstraction(self, doc: dict) -> None:
        """An abstraction document (``Abstraction.to_dict()``, as published): one views.jsonl line."""
        record = abstraction_view(doc)
        if not self._beyond_end(record["stamp_ns"]):
            self.views.add(record)

    def on_policy(self, doc: dict) -> None:
        """A policy document (``Policy.to_dict()``, as published): one views.jsonl line."""
        record = policy_view(doc)
        if not self._beyond_end(record["stamp_ns"]):
            self.views.add(record)
            first = self.first_policy
            if first is None or (record["stamp_ns"], record["version"]) < (first["stamp_ns"], first["version"]):
                # the planner's prediction at the start: the first policy's expected time under the time cost
                self.first_policy = {"stamp_ns": record["stamp_ns"], "version": record["version"],
                                     "expected_time_s": doc.get("expected_time_s"),
                                     "success_probability": doc.get("success_probability")}

    # -- status -----------------------------------------------------------------------------

    def on_status(self, data: dict) -> None:
        """A node's status payload: counted events, error lines, and run-ending failure events.

        A payload identical to the node's previous one is a re-send and counts once.
        """
        node = str(data.get("node", "?"))
        self.node_status[node] = data
        if self._last_status_payload.get(node) == data:
            return
        self._last_status_payload[node] = data
        stamp = data.get("stamp_ns")
        stamp = stamp if isinstance(stamp, int) and not isinstance(stamp, bool) else self.sim_now
        event = data.get("event")
        self._count_rejections(node, event, data, stamp)   # counts are cumulative: also after the end
        self._note_timing(node, event, data)
        if stamp is not None and self._beyond_end(stamp):
            return
        message = str(data.get("message", ""))
        extra = {k: v for k, v in data.items() if k not in ("node", "event", "message", "level", "stamp_ns")}
        if event == "goal_rejected":
            self.events.emit("goal_rejected", stamp, node=node, reason=data.get("reason"), goal=data.get("goal"))
        if event == "goal_accepted":
            try:
                goal = np.asarray(data.get("goal", []), dtype=float)
            except (TypeError, ValueError):
                goal = np.zeros(0)
            if goal.shape == self.scenario.target.shape and np.all(np.isfinite(goal)):
                first = stamp or 0
                changes = not np.array_equal(goal, self.target_at(first))
                self._goals.append((first, goal))
                self._goals.sort(key=lambda e: e[0])   # stable: of two goals for one step the later wins
                if changes:   # re-confirming the goal in effect (the target at start-up) is not an event
                    self.events.emit("goal_accepted", stamp, node=node, goal=goal.tolist())
        elif event == "goal_applied":
            self.events.emit("goal_applied", stamp, node=node, goal=data.get("goal"), refined=data.get("refined"))
        if event == "replanned":
            self.replans += 1
            self.events.emit("replanned", stamp, node=node, message=message, **extra)
        elif event == "tile_identified":
            self.identified_tiles += 1
        elif event in ("dropout", "dropout_recovered"):   # short pose gaps bridged by dead reckoning
            self.dropouts += event == "dropout"
            self.events.emit(event, stamp, node=node, **extra)
        elif event == "predicted_reach":
            self.tiles_crossed_on_prediction += 1
            self.events.emit("predicted_reach", stamp, node=node, **extra)
        elif event == "unintended_transition":
            self.unintended_transitions += 1
            self.events.emit("unintended_transition", stamp, node=node, message=message, **extra)
        if data.get("level") == "error":
            self.status_errors += 1
            self.events.emit("status_error", stamp, node=node, message=message, status_event=event)
        if event in FAILURE_EVENTS and not self.ended:
            self.end(FAILURE_EVENTS[event], f"{node}: {message or data.get('reason') or event}", stamp)

    def _count_rejections(self, node: str, event: Any, data: dict, stamp: int | None) -> None:
        """Keep each node's cumulative rejection counts (step nodes: ``event: counters`` with
        ``rejected: {topic: n}``; gate and simulator: ``rejected: n`` on their inputs) and emit an
        event the first time a (node, topic) rejects something."""
        rejected = data.get("rejected")
        if event == "counters" and isinstance(rejected, dict):
            counts = {str(t): int(n) for t, n in rejected.items() if isinstance(n, int) and not isinstance(n, bool)}
        elif isinstance(rejected, int) and not isinstance(rejected, bool) and node in _INPUT_TOPIC:
            counts = {_INPUT_TOPIC[node]: rejected}
        else:
            counts = {}
        counts = {t: n for t, n in counts.items() if n > 0}
        known = self.rejections.setdefault(node, {}) if counts else self.rejections.get(node, {})
        for topic, n in counts.items():
            if n > 0 and known.get(topic, 0) == 0:
                self.events.emit("message_rejected", stamp, node=node, topic=topic, count=n)
            known[topic] = max(known.get(topic, 0), n)
        conflicts = data.get("pose_conflicts")
        if event == "counters" and isinstance(conflicts, int) and not isinstance(conflicts, bool):
            if conflicts > 0 and self.pose_conflicts.get(node, 0) == 0:
                self.events.emit("pose_conflict", stamp, node=node, count=conflicts)
            self.pose_conflicts[node] = max(self.pose_conflicts.get(node, 0), conflicts)

    def _note_timing(self, node: str, event: Any, data: dict) -> None:
        """Deadline misses (the simulator's cumulative count, real time) and the controller's latency."""
        misses = data.get("deadline_misses")
        if node == "quadrotor_sim" and isinstance(misses, int) and not isinstance(misses, bool):
            self.deadline_misses = max(self.deadline_misses or 0, misses)
        if event == "latency":
            self.step_latency[node] = {k: data.get(k) for k in STEP_LATENCY_FIELDS if k in data}
            if node == "controller":
                self.controller_latency = {k: data.get(k) for k in LATENCY_FIELDS}

    def note_rejected(self, topic: str, reason: str) -> None:
        """Count a message the run monitor failed to decode; the first 20 are logged as events."""
        self.rejected_messages += 1
        self.rejections.setdefault("run_monitor", {})
        self.rejections["run_monitor"][topic] = self.rejections["run_monitor"].get(topic, 0) + 1
        if self.rejected_messages <= 20:
            self.events.emit("message_rejected", self.sim_now, node="run_monitor", topic=topic, reason=reason)

    # -- results ----------------------------------------------------------------------------

    def first_step_seen(self, need_tick: bool) -> bool:
        """True once the first true pose (and, with ``need_tick``, its gate tick) has arrived."""
        return self.first_stamp is not None and (not need_tick or self.first_stamp in self._ticks)

    def rows_ready(self) -> bool:
        """True when every trajectory row up to the end stamp has all its inputs."""
        return self.trajectory.pending_complete()

    def progress(self) -> dict:
        """Snapshot for the progress line."""
        _, tile, mode = self._newest_ctrl or (None, self._tile, self._mode)
        return {"sim_time_s": None if self.sim_now is None else self.sim_now / 1e9, "tile": tile,
                "mode": mode, "blind": self._last_observed is False,
                "deadline_misses": self.deadline_misses if self.real_time else None}

    def metrics(self, **extra: Any) -> dict:
        """metrics.json content (``extra`` adds orchestrator facts: wall time, exit codes...)."""
        end = self.end_stamp
        blind_steps = sum(1 for s, obs in self._ticks.items() if not obs and (end is None or s <= end))
        last = self.last_pose
        traversal = None
        if self.success_stamp is not None and self.first_stamp is not None:
            traversal = (self.success_stamp - self.first_stamp) / 1e9
        sim_elapsed = None
        if last is not None and self.first_stamp is not None:
            sim_elapsed = (last[0] - self.first_stamp) / 1e9
        result = self.result or RunResult.INTERRUPTED
        out = {
            "schema_version": METRICS_SCHEMA_VERSION,
            "success": result.success,
            "result": result.value,
            "failure_reason": None if result.success else (self.failure_reason or result.value),
            "traversal_time_s": traversal,
            # the first policy's expected time (s) from its start tile to a terminal under the time cost
            # (docs/ARCHITECTURE.md §4.8) and its success probability: the planner's prediction at the start
            "predicted_time_s": None if self.first_policy is None else self.first_policy["expected_time_s"],
            "predicted_success_probability": None if self.first_policy is None
            else self.first_policy["success_probability"],
            "blind_time_s": blind_steps * self.dt_ns / 1e9,
            "blind_steps": blind_steps,
            "blind_tiles_entered": self.blind_tiles_entered if self._have_ctrl else self.blind_box_entries,
            "blind_tiles_entered_source": "controller_state" if self._have_ctrl else "ground_truth",
            "blind_region_entries": self.blind_box_entries,
            "tiles_visited": dedupe_consecutive(self.tiles_visited),
            "replans": self.replans,
            "identified_tiles": self.identified_tiles,
            "tiles_crossed_on_prediction": self.tiles_crossed_on_prediction,
            "dropouts": self.dropouts,
            "unintended_transitions": self.unintended_transitions,
            "status_errors": self.status_errors,
            "rejected_messages": sum(n for counts in self.rejections.values() for n in counts.values()),
            "rejections": self.rejections,
            "pose_conflicts": sum(self.pose_conflicts.values()),
            "real_time": self.real_time,
            "deadline_misses": self.deadline_misses,
            "controller_latency": self.controller_latency,
            "step_latency": self.step_latency,
            "final_error_m": None if last is None else float(np.linalg.norm(last[1] - self.target_at(last[0]))),
            "final_position": None if last is None else last[1].tolist(),
            "sim_time_s": None if last is None else last[0] / 1e9,
            "sim_elapsed_s": sim_elapsed,
            "steps": self._pose_stamps,
            "trajectory_rows": self.trajectory.rows_written,
            "node_status": self.node_status,
            "scenario": self.scenario.data,
        }
        out.update(extra)
        wall = out.get("wall_time_s")
        if "real_time_factor" not in out:
            out["real_time_factor"] = (sim_elapsed / wall) if (sim_elapsed is not None and wall) else None
        return out

    def close(self, **extra: Any) -> dict:
        """Flush trajectory rows, log the run end, and return the metrics (the caller writes them)."""
        if self.result is None:
            self.end(RunResult.INTERRUPTED, "the run was stopped before it ended")
        self.trajectory.close()
        self._take_in_order(every=True)   # what still waited for an earlier step that never came
        metrics = self.metrics(**extra)
        self.events.emit("run_end", self.end_stamp, result=metrics["result"], reason=metrics["failure_reason"])
        self.events.close()
        self.views.close(self.end_stamp)   # versions stamped before the end step, in stamp order
        return metrics
