"""Goals at run time: which goals are valid, and at which control step a goal takes effect.

A goal arrives on ``goal_pose`` (geometry_msgs/PoseStamped). Its header stamp says when it takes
effect, so that a lockstep run with goal changes is a function of its scenario, not of when the
message happened to arrive:

* stamp 0 (unset): at the next step the node processes (wall-clock dependent mid-run);
* stamp t > 0 (sim time): at the first step with stamp >= t. A goal arriving after such a step
  was already processed takes effect at the next step and is reported as late;
* a stamp beyond ``sim.max_sim_time`` cannot be sim time (RViz stamps its goals with wall-clock
  time): treated as unset and reported.

The planner (goal tile of the SSP, paper §IV-C) switches at that step; the identification node
(partition refined toward the goal, paper §III-B) at that step or, while it has no pose, at the
next step with one.

The scenario's own ``goal_changes`` are queued from the scenario when a node starts
(:meth:`GoalSchedule.for_scenario`), not from their messages: a node whose ``goal_pose``
subscription matches the orchestrator's publisher late (discovery under CPU load) still switches
at the scheduled step, so a lockstep run with goal changes is a function of its scenario. The
orchestrator still publishes them on ``goal_pose`` (for viewers and the bag); a message that repeats
a scheduled change is recognised and ignored (``ScheduledGoal.duplicate``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from blind_planner.geometry.boxes import Box


def goal_problem(goal, workspace: Box, blind_regions: Sequence[Box]) -> str | None:
    """Why ``goal`` (shape ``(n,)``) cannot be planned for, or None when it can.

    Rejected: a wrong dimension, non-finite, outside the workspace, or inside a blind region (no
    pose there to confirm arrival, the paper's Assumption 3).
    """
    goal = np.asarray(goal, dtype=float)
    n = workspace.lo.shape[0]
    if goal.shape != (n,):
        return f"goal has shape {goal.shape}, the workspace dimension is {n}"
    if not np.all(np.isfinite(goal)):
        return f"goal {goal.tolist()} is not finite"
    if not workspace.contains(goal):
        return f"goal {goal.tolist()} is outside the workspace {workspace.bounds()}"
    for i, b in enumerate(blind_regions):
        if b.contains(goal):
            return f"goal {goal.tolist()} lies in blind region {i} {b.bounds()} (no pose there to confirm arrival)"
    return None


@dataclass(frozen=True)
class ScheduledGoal:
    """A valid goal and the stamp (ns) from which it holds: the first step at or after ``effective_ns``."""

    goal: np.ndarray
    effective_ns: int
    requested_ns: int
    late: bool            # a step at or after the requested stamp had already been processed
    wall_clock: bool      # the stamp was beyond the run's horizon (read as unset)
    duplicate: bool = False  # repeats a goal change the scenario already scheduled (nothing queued)


class GoalSchedule:
    """Pending goals of one node, released at their step (see the module docstring).

    The node calls :meth:`due` once per step it processes (that is how the schedule knows which
    steps are done) and :meth:`request` for every goal that arrives. ``horizon_ns``: stamps beyond
    it are not sim time (the last step's stamp, ``Scenario.max_stamp_ns``).
    """

    def __init__(self, period_ns: int, workspace: Box, blind_regions: Sequence[Box] = (),
                 horizon_ns: int | None = None) -> None:
        self.period_ns = int(period_ns)
        self.workspace = workspace
        self.blind_regions = list(blind_regions)
        self.horizon_ns = horizon_ns
        self.processed_ns: int | None = None     # the last step processed (None: none yet)
        self._pending: list[tuple[int, int, ScheduledGoal]] = []
        self._arrivals = 0
        #: The scenario's goal changes, queued at start (see the module docstring).
        self.scheduled: list[ScheduledGoal] = []
        self._scheduled_keys: dict[tuple, ScheduledGoal] = {}

    @classmethod
    def for_scenario(cls, scenario) -> GoalSchedule:
        """The schedule of a node running ``scenario`` (a :class:`~blind_planner.scenario.config.Scenario`)."""
        schedule = cls(scenario.period_ns, scenario.workspace, scenario.blind_regions,
                       horizon_ns=scenario.max_stamp_ns)
        for stamp_ns, goal in scenario.goal_changes:
            schedule.schedule(goal, stamp_ns)
        # The orchestrator latches the scenario's target stamped 0 on goal_pose: a node that hears it
        # late (after a scheduled change took effect) must not switch back. To return to the target
        # during a run, send it stamped with the sim time it should hold from.
        schedule._remember(ScheduledGoal(np.asarray(scenario.target, dtype=float).copy(), 0, 0, False, False))
        return schedule

    def schedule(self, goal, stamp_ns: int) -> ScheduledGoal:
        """Queue a goal change known before the run (a scenario's ``goal_changes``), once."""
        item = self.offer(goal, stamp_ns)
        self.scheduled.append(item)
        self._remember(item)
        return item

    def _remember(self, item: ScheduledGoal) -> None:
        """A goal_pose message repeating ``item`` (same goal, same requested stamp) is a duplicate."""
        self._scheduled_keys[self._key(item.goal, item.requested_ns)] = item

    @staticmethod
    def _key(goal, stamp_ns: int) -> tuple:
        return int(stamp_ns), tuple(float(v) for v in np.asarray(goal, dtype=float).ravel())

    @property
    def next_step_ns(self) -> int:
        return 0 if self.processed_ns is None else self.processed_ns + self.period_ns

    def request(self, goal, stamp_ns: int = 0) -> tuple[str | None, ScheduledGoal | None]:
        """Check and queue a goal from ``goal_pose``: (why it is rejected, None) or (None, when it holds)."""
        reason = goal_problem(goal, self.workspace, self.blind_regions)
        if reason is not None:
            return reason, None
        known = self._scheduled_keys.get(self._key(goal, stamp_ns))
        if known is not None:
            return None, dataclasses.replace(known, duplicate=True)
        return None, self.offer(goal, stamp_ns)

    def offer(self, goal, stamp_ns: int) -> ScheduledGoal:
        """Queue a (validated) goal stamped ``stamp_ns``."""
        stamp_ns, next_step_ns, processed_ns = int(stamp_ns), self.next_step_ns, self.processed_ns
        if stamp_ns < 0:
            raise ValueError(f"goal stamp must be >= 0 ns, got {stamp_ns}")
        wall_clock = self.horizon_ns is not None and stamp_ns > self.horizon_ns
        late = not wall_clock and stamp_ns > 0 and processed_ns is not None and stamp_ns <= processed_ns
        if stamp_ns == 0 or wall_clock or late:
            effective = next_step_ns
        else:
            effective = stamp_ns
        item = ScheduledGoal(np.asarray(goal, dtype=float).copy(), effective, stamp_ns, late, wall_clock)
        self._pending.append((effective, self._arrivals, item))
        self._arrivals += 1
        self._pending.sort(key=lambda e: (e[0], e[1]))
        return item

    def due(self, step_ns: int) -> ScheduledGoal | None:
        """Step ``step_ns`` is being processed: the goal that holds from it on, if one became due."""
        self.processed_ns = int(step_ns)
        due = [e for e in self._pending if e[0] <= step_ns]
        if not due:
            return None
        self._pending = [e for e in self._pending if e[0] > step_ns]
        return due[-1][2]

    def __len__(self) -> int:
        return len(self._pending)
