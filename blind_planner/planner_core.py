"""The planner's per-step logic, free of ROS (paper §IV-B stochastic transition system, §IV-C SSP).

On each new abstraction, tile entry with a pose, or new goal it builds the transition system over
the tiles (:mod:`blind_planner.transition_system`), solves the SSP (:mod:`blind_planner.ssp`) and
returns a new :class:`~blind_planner.abstraction.Policy`; otherwise it returns None (policy
unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .abstraction import FAILURE, Abstraction, Policy
from .config import Scenario
from .ssp import solve_ssp

#: Longest nominal route followed when publishing the plan (guards against policy cycles).
MAX_ROUTE = 512


@dataclass
class PlanOutput:
    policy: Policy | None
    events: list[dict] = field(default_factory=list)
    no_policy: bool = False
    reason: str | None = None


@dataclass
class _System:
    mdp: object
    goal_states: list
    state_of: dict
    choice_action: list


def _build_system(abstraction: Abstraction, goal_tile: int, lam: float, cost_model: str, failure_cost: float):
    """Temporary builder (replaced by transition_system): tiles + a FAILURE state, goal absorbing."""
    from .mdp import MDP, Choice

    tids = sorted(abstraction.tiles)
    state_of = {t: i for i, t in enumerate(tids)}
    fail = len(tids)
    observed = [abstraction.tiles[t].box.center for t in tids if not abstraction.tiles[t].blind]

    def d_obs(t):
        info = abstraction.tiles[t]
        if not info.blind or not observed:
            return 0.0
        return float(min(np.linalg.norm(info.box.center - c) for c in observed))

    choices = []
    for t in tids:
        if t == goal_tile:
            continue
        info = abstraction.tiles[t]
        for a in info.observed_actions:
            if a.successor in state_of and np.isfinite(a.cost):
                choices.append(Choice(state_of[t], (t, a.facet, a.successor), [state_of[a.successor]], [1.0],
                                      [float(a.cost)]))
        for b in info.blind_actions:
            succ, prob, cost = [], [], []
            for dest, p in sorted(b.outcomes.items(), key=lambda kv: str(kv[0])):
                if dest == FAILURE:
                    succ.append(fail)
                    cost.append(failure_cost)
                elif dest == b.successor:
                    succ.append(state_of[dest])
                    cost.append(b.time_bound)
                else:
                    succ.append(state_of[dest])
                    extra = lam * d_obs(dest)
                    cost.append(extra if cost_model == "paper" else b.time_bound + extra)
                prob.append(p)
            choices.append(Choice(state_of[t], (t, b.facet, b.successor), succ, prob, cost))
    choices.sort(key=lambda c: c.state)
    mdp = MDP.from_choices(len(tids) + 1, choices)
    return _System(mdp, [state_of[goal_tile], fail], state_of, list(mdp.actions))


class PlannerCore:
    def __init__(self, scenario: Scenario, lam: float | None = None):
        self.s = scenario
        self.lam = float(scenario["risk.lambda"]) if lam is None else float(lam)
        self.cost_model = scenario["risk.cost_model"]
        self.failure_cost = float(scenario["risk.failure_cost"])
        self.goal = scenario.target
        self.workspace = scenario.workspace
        self.blind_regions = scenario.blind_regions
        self.policy: Policy | None = None
        self.version = 0
        self.tile: int | None = None
        self._goal_changed = False
        self.last_solution = None

    def set_goal(self, goal) -> str | None:
        """Accept a new goal, or return why it is rejected (outside the workspace / blind)."""
        goal = np.asarray(goal, dtype=float)
        if goal.shape != self.s.target.shape:
            return f"goal has dimension {goal.shape[0]}, the workspace {self.s.target.shape[0]}"
        if not self.workspace.contains(goal):
            return f"goal {goal.tolist()} is outside the workspace {self.workspace.bounds()}"
        for i, b in enumerate(self.blind_regions):
            if b.contains(goal):
                return f"goal {goal.tolist()} lies in blind region {i} {b.bounds()} (no pose there to confirm arrival)"
        if not np.array_equal(goal, self.goal):
            self.goal = goal
            self._goal_changed = True
        return None

    def step(self, t_ns: int, x, abstraction: Abstraction | None, new_abstraction: bool) -> PlanOutput:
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
        system = _build_system(abstraction, goal_tile, self.lam, self.cost_model, self.failure_cost)
        sol = solve_ssp(system.mdp, system.goal_states)
        self.last_solution = sol
        start_state = system.state_of[self.tile]
        if not np.isfinite(sol.values[start_state]):
            reason = f"no proper policy from tile {self.tile} to the goal tile {goal_tile}"
            events.append({"event": "no_policy", "tile": self.tile, "reason": reason})
            return PlanOutput(None, events, True, reason)
        actions: dict[int, tuple[int, int]] = {}
        values: dict[int, float] = {}
        for tid, s in system.state_of.items():
            values[tid] = float(sol.values[s])
            c = int(sol.policy[s])
            if c >= 0:
                tile_id, facet, successor = system.choice_action[c]
                actions[tid] = (int(facet), int(successor))
        route = [self.tile]
        while route[-1] != goal_tile and route[-1] in actions and len(route) < MAX_ROUTE:
            nxt = actions[route[-1]][1]
            if nxt in route:
                break
            route.append(nxt)
        self.version += 1
        self.policy = Policy(self.version, abstraction.version, t_ns, self.tile, actions, values, route, self.lam)
        events.append({"event": "replanned", "version": self.version, "tile": self.tile,
                       "value": values[self.tile], "route": route, "iterations": int(sol.iterations),
                       "solve_time_s": float(sol.solve_time_s)})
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
