"""The planner's per-step logic, free of ROS (paper §IV-B stochastic transition system, §IV-C SSP).

On each new abstraction, tile entry with a pose, or new goal it builds the transition system over
the tiles (:mod:`blind_planner.planning.transition_system`), solves the SSP (:mod:`blind_planner.planning.ssp`) and
returns a new :class:`~blind_planner.abstraction.document.Policy`; otherwise it returns None (policy
unchanged). The policy carries its probability of reaching the goal tile rather than FAILURE, the
blind actions whose boundary exits carry the rest, and its expected time under the time cost; a
policy below ``risk.min_success_probability`` is refused as ``no_policy`` naming those actions
(docs/ARCHITECTURE.md §4.8).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from blind_planner.abstraction.document import FAILURE, Abstraction, Policy
from blind_planner.planning import transition_system as ts
from blind_planner.scenario.config import Scenario
from blind_planner.scenario.goals import GoalSchedule, ScheduledGoal, goal_problem

#: Longest nominal route followed when publishing the plan (guards against policy cycles).
MAX_ROUTE = 512



def status_level(event: dict) -> str:
    """Level of the status a planner event is published with (the node and the in-process loop)."""
    return "error" if event.get("event") == "no_policy" else "ok"


@dataclass
class PlanOutput:
    policy: Policy | None
    events: list[dict] = field(default_factory=list)
    no_policy: bool = False
    reason: str | None = None


def to_transition_inputs(abstraction: Abstraction):
    """Abstraction -> the planner-neutral inputs of :mod:`transition_system` (excluded facets,
    which carry no finite cost, are left out)."""
    nodes = [ts.TileNode(tid, info.box.center, info.blind) for tid, info in sorted(abstraction.tiles.items())]
    det, blind = [], []
    for tid, info in sorted(abstraction.tiles.items()):
        for a in info.observed_actions:
            if np.isfinite(a.cost):
                det.append(ts.DeterministicAction(tid, a.facet, a.successor, float(a.cost), a.label))
        for b in info.blind_actions:
            if np.isfinite(b.time_bound):
                outcomes = {(ts.FAILURE if k == FAILURE else k): v for k, v in b.outcomes.items()}
                blind.append(ts.BlindAction(tid, b.facet, b.successor, float(b.time_bound), outcomes))
    return nodes, det, blind


class PlannerCore:
    def __init__(self, scenario: Scenario, lam: float | None = None):
        self.s = scenario
        self.lam = float(scenario["risk.lambda"]) if lam is None else float(lam)
        self.cost_model = scenario["risk.cost_model"]
        self.failure_cost = float(scenario["risk.failure_cost"])
        #: a policy less likely than this to reach the goal (not FAILURE) is refused (docs/ARCHITECTURE.md §4.8)
        self.min_success = float(scenario["risk.min_success_probability"])
        self.goal = scenario.target
        self._goal_changed = False
        self.goals = GoalSchedule.for_scenario(scenario)
        self.workspace = scenario.workspace
        self.blind_regions = scenario.blind_regions
        self.policy: Policy | None = None
        self.version = 0
        self.tile: int | None = None
        self.last_solution = None

    def set_goal(self, goal) -> str | None:
        """Accept a new goal now (replanned at the next step), or return why it is rejected.

        Rejected: see :func:`blind_planner.scenario.goals.goal_problem`. The policy carries the goal, so the
        controller's final approach follows it.
        """
        reason = goal_problem(goal, self.workspace, self.blind_regions)
        if reason is not None:
            return reason
        goal = np.asarray(goal, dtype=float)
        if not np.array_equal(goal, self.goal):
            self.goal = goal
            self._goal_changed = True
        return None

    def request_goal(self, goal, stamp_ns: int = 0) -> tuple[str | None, ScheduledGoal | None]:
        """Queue a goal from ``goal_pose`` stamped ``stamp_ns`` (rules in :mod:`blind_planner.scenario.goals`).

        Returns (why it is rejected, None) or (None, when it takes effect).
        """
        return self.goals.request(goal, stamp_ns)

    def step(self, t_ns: int, x, abstraction: Abstraction | None, new_abstraction: bool) -> PlanOutput:
        due = self.goals.due(t_ns)
        if due is not None:
            self.set_goal(due.goal)
        if abstraction is None:
            return PlanOutput(None)
        events: list[dict] = []
        replan = new_abstraction or self._goal_changed
        if x is not None:
            tile = abstraction.locate(x)
            if tile != self.tile:
                replan = True
                self.tile = tile
        if not replan or self.tile is None:
            return PlanOutput(None)
        self._goal_changed = False
        goal_tile = abstraction.locate(self.goal)
        nodes, det, blind = to_transition_inputs(abstraction)
        system = ts.build_transition_system(nodes, det, blind, goal_tile, lam=self.lam, cost_model=self.cost_model,
                                            failure_cost=self.failure_cost)
        sol = system.solve()
        self.last_solution = sol
        start_state = system.state_of[self.tile]
        if not np.isfinite(sol.values[start_state]):
            reason = f"no proper policy from tile {self.tile} to the goal tile {goal_tile}"
            events.append({"event": "no_policy", "tile": self.tile, "reason": reason})
            return PlanOutput(None, events, True, reason)
        success = float(system.success_probability(sol)[start_state])
        risky = [{"tile": int(system.choice_tile[c]), "facet": int(system.choice_facet[c]),
                  "successor": int(system.mdp.actions[c][2]), "p_failure": p_fail, "share": share}
                 for c, p_fail, share in system.failure_shares(sol, self.tile)]
        if success < self.min_success:
            worst = "; ".join(f"tile {r['tile']} facet {r['facet']} -> {r['successor']}: "
                              f"p_failure {r['p_failure']:.3f}, share {r['share']:.3f}" for r in risky[:5])
            reason = (f"the SSP policy from tile {self.tile} reaches the goal tile {goal_tile} with probability "
                      f"{success:.4f} < risk.min_success_probability = {self.min_success:g}; "
                      f"the risk is carried by the blind actions {worst or '(none)'}")
            events.append({"event": "no_policy", "tile": self.tile, "reason": reason,
                           "success_probability": success, "risky_actions": risky})
            return PlanOutput(None, events, True, reason)
        actions: dict[int, tuple[int, int]] = {}
        values: dict[int, float] = {}
        for tid, s in system.state_of.items():
            if tid is ts.FAILURE:
                continue
            values[tid] = float(sol.values[s])
            c = int(sol.policy[s])
            if c >= 0:
                _, facet, successor = system.mdp.actions[c]
                actions[tid] = (int(facet), int(successor))
        route = [self.tile]
        while route[-1] != goal_tile and route[-1] in actions and len(route) < MAX_ROUTE:
            nxt = actions[route[-1]][1]
            if nxt in route:
                break
            route.append(nxt)
        self.version += 1
        expected_time = float(system.expected_time(sol)[start_state])
        self.policy = Policy(self.version, abstraction.version, t_ns, self.tile, actions, values, route, self.lam,
                             [float(v) for v in self.goal], success, expected_time, risky)
        events.append({"event": "replanned", "version": self.version, "tile": self.tile,
                       "value": values[self.tile], "route": route, "iterations": int(sol.iterations),
                       "solve_time_s": float(sol.solve_time_s), "success_probability": success,
                       "expected_time_s": expected_time})
        return PlanOutput(self.policy, events)

    @staticmethod
    def route_points(abstraction: Abstraction, policy: Policy) -> np.ndarray:
        """Tile centres and facet midpoints along the nominal route, ``(k, n)``."""
        pts = []
        for tid in policy.route:
            info = abstraction.tiles.get(tid)
            if info is None:
                break
            pts.append(info.box.center)
            if tid in policy.actions:
                pts.append(info.box.facet_center(policy.actions[tid][0]))
        return np.array(pts) if pts else np.zeros((0, abstraction.tiles[policy.start_tile].box.n))
