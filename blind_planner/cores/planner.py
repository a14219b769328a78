"""The planner's per-step logic, free of ROS (paper §IV-B stochastic transition system, §IV-C SSP).

On each new abstraction, tile entry with a pose, or new goal it builds the transition system over
the tiles (:mod:`blind_planner.planning.transition_system`), solves the SSP (:mod:`blind_planner.planning.ssp`) and
returns a new :class:`~blind_planner.abstraction.document.Policy`; otherwise it returns None (policy
unchanged). The policy carries its probability of reaching the goal tile rather than FAILURE, the
blind actions whose boundary exits carry the rest, and its expected time under the time cost; a
policy below ``risk.min_success_probability`` is refused as ``no_policy`` naming those actions
(docs/ARCHITECTURE.md §4.8). When the abstraction's blind actions carry entry-conditioned outcomes
(``risk.entry_outcomes: conditioned``), the SSP runs over the entry states of the blind tiles and the
policy carries their actions (``Policy.entry_actions``); route, success probability and expected time
are those of the augmented MDP.

An EXPLORABLE action (docs/ARCHITECTURE.md §4.11) that the robot cannot take is no longer planned: after
:data:`EXPLORATION_ATTEMPTS` exits into another tile than the intended one, or at once when its reach law
stalls short of the facet (:data:`EXPLORATION_STALL_S`; event ``exploration_stalled``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from blind_planner.abstraction.document import EXCLUDED, EXPLORABLE, FAILURE, UNCERTAIN, Abstraction, Policy
from blind_planner.planning import transition_system as ts
from blind_planner.scenario.config import Scenario
from blind_planner.scenario.goals import GoalSchedule, ScheduledGoal, goal_problem

#: Longest nominal route followed when publishing the plan (guards against policy cycles).
MAX_ROUTE = 512
#: Failed attempts after which an EXPLORABLE facet is not planned again (docs/ARCHITECTURE.md §4.11):
#: more than one, since a pose noise near a facet can locate the robot in a neighbour for a step.
EXPLORATION_ATTEMPTS = 2
#: An EXPLORABLE action stalls (docs/ARCHITECTURE.md §4.11) when over the last EXPLORATION_STALL_S seconds in
#: its tile the robot approached the action's exit facet (least-squares slope of its distance to it, so pose
#: noise averages out) slower than EXPLORATION_STALL_FRACTION of ``reachability.exit_margin`` (the exit speed a
#: certificate guarantees; 5 mm/s by default, 200 s for a 1 m tile): the fit's reach law holds it at a rest
#: point short of the facet. A stall is a failed attempt that is not repeated (the
#: facet is no longer planned at once): unlike a step located in a neighbour, it is no pose-noise accident.
EXPLORATION_STALL_S = 5.0
EXPLORATION_STALL_FRACTION = 0.1


def status_level(event: dict) -> str:
    """Level of the status a planner event is published with (the node and the in-process loop)."""
    return "error" if event.get("event") == "no_policy" else "ok"


@dataclass
class PlanOutput:
    policy: Policy | None
    events: list[dict] = field(default_factory=list)
    no_policy: bool = False
    reason: str | None = None


def to_transition_inputs(abstraction: Abstraction, failed_explorations=frozenset()):
    """Abstraction -> the planner-neutral inputs of :mod:`transition_system` (excluded facets,
    which carry no finite cost, are left out; EXPLORABLE ones are uncertain transitions, except the
    ``(tile, facet)`` pairs in ``failed_explorations``: docs/ARCHITECTURE.md §4.11). A blind action with
    entry-conditioned outcomes gives one :class:`ts.BlindAction` per entry facet besides the unknown-entry
    one, each naming the facet through which every outcome tile is reached (``outcome_facets``, for the
    successor's entry state)."""
    nodes = [ts.TileNode(tid, info.box.center, info.blind) for tid, info in sorted(abstraction.tiles.items())]
    det, blind = [], []

    def outcomes_of(o: dict) -> dict:
        return {(ts.FAILURE if k == FAILURE else k): v for k, v in o.items()}

    for tid, info in sorted(abstraction.tiles.items()):
        for a in info.observed_actions:
            if a.label == EXPLORABLE and (tid, a.facet) in failed_explorations:
                continue
            if np.isfinite(a.cost):
                label = UNCERTAIN if a.label == EXPLORABLE else a.label
                det.append(ts.DeterministicAction(tid, a.facet, a.successor, float(a.cost), label))
        for b in info.blind_actions:
            if not np.isfinite(b.time_bound):
                continue
            if b.entry_outcomes is None:
                blind.append(ts.BlindAction(tid, b.facet, b.successor, float(b.time_bound), outcomes_of(b.outcomes)))
                continue
            tiles = {k for o in (b.outcomes, *b.entry_outcomes.values()) for k in o
                     if k != FAILURE and k != tid and k in abstraction.tiles}
            facing = {k: f for k in sorted(tiles) if (f := abstraction.facing_facet(tid, k)) is not None}
            blind.append(ts.BlindAction(tid, b.facet, b.successor, float(b.time_bound), outcomes_of(b.outcomes),
                                        None, facing))
            for j, o in sorted(b.entry_outcomes.items()):
                T = float((b.entry_time_bounds or {}).get(j, np.nan))
                if np.isfinite(T):
                    blind.append(ts.BlindAction(tid, b.facet, b.successor, T, outcomes_of(o), int(j), facing))
    return nodes, det, blind


def blocking_facets(abstraction: Abstraction, start_tile: int, failed_explorations=frozenset(),
                    limit: int = 10) -> list[dict]:
    """The facets that separate what ``start_tile`` can reach from the rest (docs/ARCHITECTURE.md §4.11).

    Reach is over every planned action (observed facets, EXPLORABLE ones but those in
    ``failed_explorations``, and every outcome of the blind actions). A facet of a reachable tile that is
    EXCLUDED, or EXPLORABLE and given up (``failed_explorations``), and faces a tile not reachable is one of
    the facets that block the goal; at most ``limit``, in tile order, each with its ``label``.
    """
    succ: dict[int, set] = {}
    for tid, info in abstraction.tiles.items():
        nxt = succ.setdefault(tid, set())
        nxt.update(a.successor for a in info.observed_actions
                   if np.isfinite(a.cost) and not (a.label == EXPLORABLE and (tid, a.facet) in failed_explorations))
        for b in info.blind_actions:
            if np.isfinite(b.time_bound):
                for o in (b.outcomes, *(b.entry_outcomes or {}).values()):
                    nxt.update(k for k, v in o.items() if k != FAILURE and v > 0)
    seen, todo = {start_tile}, [start_tile]
    while todo:
        for nb in succ.get(todo.pop(), ()):
            if nb not in seen and nb in abstraction.tiles:
                seen.add(nb)
                todo.append(nb)
    out = []
    for tid in sorted(seen):
        for k, label in enumerate(abstraction.tiles[tid].facet_labels):
            if not (label == EXCLUDED or (label == EXPLORABLE and (tid, k) in failed_explorations)):
                continue
            beyond = [int(nb) for nb in sorted(abstraction.tiles)
                      if nb not in seen and abstraction.facing_facet(tid, nb) == k]
            if beyond:
                out.append({"tile": int(tid), "facet": int(k), "label": label, "neighbours": beyond})
                if len(out) >= limit:
                    return out
    return out


def _entered(entry: int | None) -> str:
    """`` (entered through facet j)`` for an entry state's row of ``risky_actions``, else ``""``."""
    return "" if entry is None else f" (entered through facet {int(entry)})"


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
        #: (tile, facet) -> attempts of an EXPLORABLE action that led elsewhere (§4.11)
        self.exploration_attempts: dict[tuple[int, int], int] = {}
        #: stall watch of the EXPLORABLE action being flown: ((tile, facet), [(t s, distance to its facet m)])
        self._explore_track: tuple[tuple[int, int], list[tuple[float, float]]] | None = None
        self.stall_speed = EXPLORATION_STALL_FRACTION * float(scenario["reachability.exit_margin"])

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
                self._note_exploration(abstraction, tile, events)
                replan = True
                self.tile = tile
            if self._exploration_stalled(t_ns, x, abstraction, events):
                replan = True
        if not replan or self.tile is None:
            return PlanOutput(None)
        self._goal_changed = False
        goal_tile = abstraction.locate(self.goal)
        system, sol = self._solve(abstraction, goal_tile)
        start_state = system.state_of[self.tile]
        self.last_solution = sol
        if not np.isfinite(sol.values[start_state]):
            blocking = blocking_facets(abstraction, self.tile, self.failed_explorations)
            named = "; ".join(f"tile {b['tile']} facet {b['facet']} -> {b['neighbours']}" for b in blocking)
            reason = (f"no proper policy from tile {self.tile} to the goal tile {goal_tile}"
                      + (f"; blocked by the excluded facets {named}" if named else ""))
            events.append({"event": "no_policy", "tile": self.tile, "reason": reason, "blocking_facets": blocking})
            return PlanOutput(None, events, True, reason)
        success = float(system.success_probability(sol)[start_state])
        risky = [{"tile": int(system.choice_tile[c]), "facet": int(system.choice_facet[c]),
                  "successor": int(system.mdp.actions[c][2]),
                  "entry": system.state_entry[int(system.mdp.choice_state[c])], "p_failure": p_fail, "share": share}
                 for c, p_fail, share in system.failure_shares(sol, self.tile)]
        if success < self.min_success:
            worst = "; ".join(f"tile {r['tile']}{_entered(r['entry'])} facet {r['facet']} -> {r['successor']}: "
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
        entry_actions: dict[tuple[int, int], tuple[int, int]] = {}
        for (tid, j), s in sorted(system.entry_state_of.items()):
            c = int(sol.policy[s])
            if c >= 0:
                _, facet, successor = system.mdp.actions[c]
                entry_actions[(int(tid), int(j))] = (int(facet), int(successor))
        # the nominal route through the (entry) states of the policy's intended successors
        route, s = [self.tile], start_state
        while route[-1] != goal_tile and int(sol.policy[s]) >= 0 and len(route) < MAX_ROUTE:
            s = int(system.intended_state[int(sol.policy[s])])
            if system.tile_ids[s] in route:
                break
            route.append(system.tile_ids[s])
        self.version += 1
        expected_time = float(system.expected_time(sol)[start_state])
        self.policy = Policy(self.version, abstraction.version, t_ns, self.tile, actions, values, route, self.lam,
                             [float(v) for v in self.goal], success, expected_time, risky, entry_actions)
        events.append({"event": "replanned", "version": self.version, "tile": self.tile,
                       "value": values[self.tile], "route": route, "iterations": int(sol.iterations),
                       "solve_time_s": float(sol.solve_time_s), "success_probability": success,
                       "expected_time_s": expected_time})
        return PlanOutput(self.policy, events)

    def _note_exploration(self, abstraction: Abstraction, entered, events: list[dict]) -> None:
        """Leaving ``self.tile`` for ``entered``: count a failed attempt when the policy's action there was
        EXPLORABLE and led elsewhere; after :data:`EXPLORATION_ATTEMPTS` of them it is not planned again
        (an uncertified facet the robot cannot take must not hold it in a cycle, §4.11)."""
        if self.policy is None or self.tile not in self.policy.actions or self.tile not in abstraction.tiles:
            return
        facet, successor = self.policy.actions[self.tile]
        if entered is None or entered not in abstraction.tiles:
            return   # no pose in a tile (e.g. noise beyond the wall): nothing was tried
        explorable = any(a.label == EXPLORABLE and (a.facet, a.successor) == (facet, successor)
                         for a in abstraction.tiles[self.tile].observed_actions)
        if not explorable or abstraction.facing_facet(self.tile, entered) == facet:
            return   # not an exploration, or it crossed the intended facet (into any tile it faces)
        key = (self.tile, int(facet))
        self.exploration_attempts[key] = self.exploration_attempts.get(key, 0) + 1
        events.append({"event": "exploration_failed", "tile": self.tile, "facet": int(facet),
                       "intended": int(successor), "entered": entered, "attempts": self.exploration_attempts[key]})

    def _exploration_stalled(self, t_ns: int, x, abstraction: Abstraction, events: list[dict]) -> bool:
        """True (once) when the policy's EXPLORABLE action in the robot's tile has stalled (see
        :data:`EXPLORATION_STALL_S`): it counts as :data:`EXPLORATION_ATTEMPTS` failed attempts, event
        ``exploration_stalled``, and the caller replans without it."""
        action = None if self.policy is None else self.policy.actions.get(self.tile)
        info = abstraction.tiles.get(self.tile) if self.tile is not None else None
        if action is None or info is None or not any(
                a.label == EXPLORABLE and (a.facet, a.successor) == action for a in info.observed_actions):
            self._explore_track = None
            return False
        key = (int(self.tile), int(action[0]))
        if self.exploration_attempts.get(key, 0) >= EXPLORATION_ATTEMPTS:
            return False
        axis, upper = divmod(key[1], 2)
        x = np.asarray(x, dtype=float)
        dist = float(info.box.hi[axis] - x[axis]) if upper else float(x[axis] - info.box.lo[axis])
        t = t_ns * 1e-9
        if self._explore_track is None or self._explore_track[0] != key:
            self._explore_track = (key, [])
        track = self._explore_track[1]
        track.append((t, dist))
        while len(track) > 1 and t - track[1][0] >= EXPLORATION_STALL_S - 1e-9:
            track.pop(0)          # keep the oldest sample at least a window back
        t0 = track[0][0]
        if t - t0 < EXPLORATION_STALL_S - 1e-9:
            return False
        # approach speed: least-squares slope of the distance over the window (robust to pose noise)
        ts, ds = np.array(track).T
        speed = -float(np.polyfit(ts - t0, ds, 1)[0])
        if speed >= self.stall_speed:
            return False
        self.exploration_attempts[key] = EXPLORATION_ATTEMPTS
        self._explore_track = None
        events.append({"event": "exploration_stalled", "tile": key[0], "facet": key[1], "intended": int(action[1]),
                       "window_s": round(t - t0, 9), "approach_speed": speed, "distance_m": dist})
        return True

    @property
    def failed_explorations(self) -> frozenset:
        """``(tile, facet)`` EXPLORABLE actions no longer planned (docs/ARCHITECTURE.md §4.11)."""
        return frozenset(k for k, n in self.exploration_attempts.items() if n >= EXPLORATION_ATTEMPTS)

    def _solve(self, abstraction: Abstraction, goal_tile):
        """The transition system of ``abstraction`` and its SSP solution."""
        nodes, det, blind = to_transition_inputs(abstraction, self.failed_explorations)
        system = ts.build_transition_system(nodes, det, blind, goal_tile, lam=self.lam, cost_model=self.cost_model,
                                            failure_cost=self.failure_cost,
                                            entry_states=any(b.entry_facet is not None for b in blind))
        return system, system.solve()

    @staticmethod
    def route_points(abstraction: Abstraction, policy: Policy) -> np.ndarray:
        """Tile centres and facet midpoints along the nominal route, ``(k, n)``."""
        pts = []
        facets = policy.route_facets()
        for i, tid in enumerate(policy.route):
            info = abstraction.tiles.get(tid)
            if info is None:
                break
            pts.append(info.box.center)
            if i < len(facets) and facets[i] is not None:
                pts.append(info.box.facet_center(facets[i]))
        return np.array(pts) if pts else np.zeros((0, abstraction.tiles[policy.start_tile].box.n))
