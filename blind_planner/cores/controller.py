"""The controller's decision logic, free of ROS (paper §II-C reach control, §IV-C open loop).

Per control step it takes the measured state (or ``None`` when the gate withheld it), the latest
abstraction and policy, and the identification's excitation request, and returns the command and
the mode. Modes:

* ``IDENTIFY`` — unidentified observed tile: play the identification node's excitation input.
  With ``control.unidentified_tiles: cross_certified``, an unidentified tile whose policy action is
  certified by the Lipschitz prediction (paper eq. reachableCondition: one set of vertex controls for
  every model of Theta) and leads to an observed tile is crossed in ``REACH`` with those controls
  instead (event ``predicted_reach``; docs/ARCHITECTURE.md §4.9 "Crossing on a prediction"); the
  identification keeps its samples.
* ``REACH`` — identified observed tile (or one crossed on its prediction, below): the piecewise-affine
  reach controller toward the policy's facet (paper eqs. controller/controllerParameter, Kuhn
  triangulation).
* ``BLIND_OPEN_LOOP`` — sight lost: play the time-indexed schedule computed, at the first blind
  step, from the last observed state over the policy's nominal blind sequence (paper §IV-C).
* ``RECOVER`` — schedule over, still blind: dead-reckon with the nominal models and keep following
  the policy from the tile the nominal state is in (a fresh schedule from the old schedule's end
  state); the watchdog ``control.blind_watchdog_s`` ends the run if sight never returns.
* ``FINAL_APPROACH`` — in the target tile: drive into the tolerance ball with the identified model.
* ``DONE`` — inside the tolerance ball: hold position (drift-cancelling input).
* ``HOLD`` — no usable policy action yet: hold position.

Short dropouts (``control.max_dropout_steps``, :mod:`blind_planner.cores.dead_reckoning`): a missing pose in an
observed tile that the tracker classes as a dropout is not sight loss. The mode and tile are kept
and the mode's law is applied to the dead-reckoned state (``IDENTIFY`` repeats the last command, or
plays the excitation input if one is supplied); events ``dropout`` (first missing step of a gap)
and ``dropout_recovered`` (pose back, with the gap length). A gap that stops being a dropout
becomes sight loss from that step on, with the blind schedule predicted from the dead-reckoned
state.
"""

from __future__ import annotations

import enum
import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linprog, lsq_linear

from blind_planner.abstraction.document import CERTIFIED, Abstraction, Policy
from blind_planner.cores.dead_reckoning import DropoutTracker
from blind_planner.geometry.boxes import Box, interpolate_vertex_values
from blind_planner.models.affine import AffineModel
from blind_planner.reach.facet import tile_remainder
from blind_planner.scenario.config import Scenario

#: Gain (1/s) of the final approach: the input makes the identified model's ``xdot`` closest to
#: ``gain (goal - x)`` (bounded least squares, so the input box still holds). A 0.5 s time constant
#: brings the robot from across a 1 m target tile into the tolerance ball in about a second.
FINAL_APPROACH_GAIN = 2.0


class Mode(enum.Enum):
    IDENTIFY = "IDENTIFY"
    REACH = "REACH"
    BLIND_OPEN_LOOP = "BLIND_OPEN_LOOP"
    RECOVER = "RECOVER"
    FINAL_APPROACH = "FINAL_APPROACH"
    DONE = "DONE"
    HOLD = "HOLD"



def status_level(event: dict) -> str:
    """Level of the status a controller event is published with (the node and the in-process loop)."""
    return "error" if event.get("event") == "blind_too_long" else "ok"


@dataclass
class ControlOutput:
    u: np.ndarray
    mode: Mode
    tile: int | None
    tile_blind: bool
    events: list[dict] = field(default_factory=list)


def bounded_least_squares_input(model: AffineModel, x, desired_xdot, input_box: Box) -> np.ndarray:
    """Input in the box whose model velocity at ``x`` is closest to ``desired_xdot`` (least squares)."""
    rhs = np.asarray(desired_xdot, dtype=float) - model.drift(x)
    res = lsq_linear(model.B, rhs, bounds=(input_box.lo, input_box.hi), method="bvls")
    return np.clip(res.x, input_box.lo, input_box.hi)


def _least_squares_with_inequalities(M: np.ndarray, r: np.ndarray, C: np.ndarray, e: np.ndarray,
                                     tol: float = 1e-9) -> np.ndarray | None:
    """``argmin ||M u - r||^2`` subject to ``C u <= e`` (tiny convex QP), or None if infeasible.

    Exact by active-set enumeration: the optimum solves the equality-constrained problem on some set of
    at most ``m`` linearly independent active rows, so the best feasible solution over every such set is
    it (``m + 2n`` rows: 37 sets for m = n = 2). A ridge of 1e-12 of ``M^T M``'s trace keeps it strictly
    convex when ``M`` is rank deficient. Deterministic (first best in enumeration order).
    """
    m = M.shape[1]
    P = M.T @ M
    P = P + (1e-12 * max(float(np.trace(P)), 1.0)) * np.eye(m)
    q = M.T @ r
    best, best_val = None, np.inf
    for k in range(m + 1):
        for rows in itertools.combinations(range(C.shape[0]), k):
            Cs = C[list(rows)]
            K = np.block([[P, Cs.T], [Cs, np.zeros((k, k))]])
            try:
                sol = np.linalg.solve(K, np.concatenate([q, e[list(rows)]]))
            except np.linalg.LinAlgError:
                continue
            u = sol[:m]
            if not np.all(np.isfinite(u)) or np.any(C @ u > e + tol * (1.0 + np.abs(e))):
                continue
            val = float(u @ P @ u - 2.0 * q @ u)
            if best is None or val < best_val - 1e-12 * (1.0 + abs(best_val)):
                best, best_val = u, val
    return best


def tile_invariant_input(model: AffineModel, x, desired_xdot, input_box: Box, tile: Box, dt: float,
                         margin: float = 0.0) -> tuple[np.ndarray, float]:
    """Input closest (least squares, as :func:`bounded_least_squares_input`) to ``desired_xdot`` under
    ``model`` that keeps the next state in ``tile`` shrunk by ``margin`` (docs/ARCHITECTURE.md §4.9).

    The next state is the model's one-period prediction ``x + dt (A (x - x_ref) + B u + c)``, affine in
    ``u``, so the invariance is ``2n`` linear rows next to the input box. Saturation: where no input
    keeps the shrunk tile (the drift beyond the authority, or the state already in the margin band), a
    linear program first finds the smallest violation ``t*`` of those rows over the input box, and the
    least squares then holds them relaxed by ``t*``: the input that leaves the tile least, then the one
    closest to the desired velocity. Returns ``(u, t*)`` (``t*`` in m, 0 when the tile is kept).
    """
    x = np.asarray(x, dtype=float)
    drift = model.drift(x)
    lo, hi = tile.lo + margin, tile.hi - margin
    n, m = model.n, model.m
    DB = dt * model.B
    base = x + dt * drift                      # next state at u = 0
    # Invariance rows: DB u <= hi - base, -DB u <= base - lo (each relaxed by t below).
    G = np.vstack([DB, -DB])
    g = np.concatenate([hi - base, base - lo])
    lp = linprog(np.r_[np.zeros(m), 1.0], A_ub=np.hstack([G, -np.ones((2 * n, 1))]), b_ub=g,
                 bounds=[(lo_j, hi_j) for lo_j, hi_j in zip(input_box.lo, input_box.hi)] + [(0.0, None)],
                 method="highs")
    if lp.status != 0:
        return bounded_least_squares_input(model, x, desired_xdot, input_box), float("inf")
    t_star = float(lp.x[-1])
    C = np.vstack([G, np.eye(m), -np.eye(m)])
    e = np.concatenate([g + t_star + 1e-9, input_box.hi, -input_box.lo])
    u = _least_squares_with_inequalities(model.B, np.asarray(desired_xdot, dtype=float) - drift, C, e)
    if u is None:   # numerically on the edge: the LP's own input satisfies every row
        u = lp.x[:m]
    return np.clip(u, input_box.lo, input_box.hi), t_star


class ControllerCore:
    """Stateful per-step controller; deterministic given the same inputs."""

    def __init__(self, scenario: Scenario, final_gain: float = FINAL_APPROACH_GAIN):
        self.scenario = scenario
        self.input_box = scenario.input_box
        self.target = scenario.target
        self.tolerance = float(scenario["target_tolerance"])
        self.dt = scenario.dt
        self.watchdog_s = float(scenario["control.blind_watchdog_s"])
        self.schedule_kind = scenario["risk.schedule"]
        self.final_gain = final_gain
        self.final_approach = scenario["control.final_approach"]
        self.cross_certified = scenario["control.unidentified_tiles"] == "cross_certified"
        #: the unidentified tile last crossed on its predicted certificate (one event per entry)
        self._crossing: int | None = None
        self.lipschitz = (float(scenario["lipschitz.L_df"]), float(scenario["lipschitz.L_g"]))
        self.mode = Mode.HOLD
        self.last_x: np.ndarray | None = None
        self.last_u = np.zeros(scenario.m)
        self.last_tile: int | None = None
        #: the tile located before ``last_tile`` was entered (which facet a blind tile was entered through)
        self.entered_from: int | None = None
        self.last_model: AffineModel | None = None
        self.schedule = None
        self.schedule_t0_ns = 0
        self.expected_exit_tile: int | None = None
        self.expected_exit_box: Box | None = None
        self.blind_since_ns: int | None = None
        self.nominal_state: np.ndarray | None = None
        self.dropouts = DropoutTracker(int(scenario["control.max_dropout_steps"]), self.dt)

    # -- helpers -------------------------------------------------------------------------------
    def _hold(self, model: AffineModel | None, x, goal=None, box: Box | None = None) -> np.ndarray:
        """Hold position: zero velocity under ``model``; with the goal and its tile's ``box`` (DONE) the
        final-approach law, which keeps pulling to the goal inside the tile rather than letting the
        model's error drift the robot off."""
        if model is None or x is None:
            return np.zeros(self.scenario.m)
        if goal is not None and box is not None and self.final_approach == "tile_invariant":
            return self._final_approach(model, x, goal, box)
        return bounded_least_squares_input(model, x, np.zeros(self.scenario.n), self.input_box)

    def _final_approach(self, model: AffineModel, x, goal, box: Box | None = None) -> np.ndarray:
        """Input toward ``xdot = gain (goal - x)`` under the target tile's model (paper §II-C has no final
        approach; docs/ARCHITECTURE.md §4.9). ``control.final_approach: tile_invariant`` with the tile's
        ``box``: the next state stays in the tile (:func:`tile_invariant_input`), by a margin of one period
        of the within-tile remainder (the model's worst error there, docs/ARCHITECTURE.md §9.3), so a goal
        at the edge of the control authority is approached with the input saturated along the slow axis
        instead of sliding out along the other; ``least_squares`` (or no box): the input box only."""
        desired = self.final_gain * (goal - x)
        if self.final_approach != "tile_invariant" or box is None:
            return bounded_least_squares_input(model, x, desired, self.input_box)
        return tile_invariant_input(model, x, desired, self.input_box, box, self.dt, self._invariance_margin(box))[0]

    def _invariance_margin(self, box: Box) -> float:
        """One period of the within-tile remainder (m), at most a quarter of the tile's shortest side."""
        rem = float(tile_remainder(box.lo[None], box.hi[None], box.center[None], self.input_box, *self.lipschitz)[0])
        return min(self.dt * rem, 0.25 * float(np.min(box.size)))

    def _start_schedule(self, t_ns: int, entry_state: np.ndarray, abstraction: Abstraction, policy: Policy,
                        recover: bool = False) -> bool:
        """Build and arm the open-loop schedule from ``entry_state``; ``recover``: start in the blind tile
        holding the dead-reckoned state (``cores.blind_route.recovery_blind_tile``), not the route's first."""
        from blind_planner.cores.blind_route import build_blind_schedule
        plan = build_blind_schedule(entry_state, abstraction, policy, self.dt, robust=self.schedule_kind == "robust",
                                    input_box=self.input_box, last_observed_tile=self.last_tile, recover=recover)
        if plan is None:
            self.schedule = None
            return False
        self.schedule, self.expected_exit_tile = plan
        info = abstraction.tiles.get(self.expected_exit_tile) if self.expected_exit_tile is not None else None
        self.expected_exit_box = info.box if info is not None else None
        self.schedule_t0_ns = t_ns
        return True

    # -- the step ------------------------------------------------------------------------------
    def step(self, t_ns: int, x: np.ndarray | None, abstraction: Abstraction | None, policy: Policy | None,
             excitation_u: np.ndarray | None, tile_model: AffineModel | None = None) -> ControlOutput:
        """One control step. ``tile_model`` (real time only): the identification's model of the tile the
        robot is in, when the abstraction does not have it yet; the controller keeps station with it
        (``HOLD``) until the abstraction and the policy that use it arrive (docs/ARCHITECTURE.md §3)."""
        events: list[dict] = []
        prev_mode = self.mode
        if x is not None:
            x = np.asarray(x, dtype=float)
            gap = self.dropouts.observed(x, abstraction)
            if gap:
                events.append({"event": "dropout_recovered", "steps": gap})
            out = self._observed_step(t_ns, x, abstraction, policy, excitation_u, events, tile_model)
        elif self.dropouts.missing(self.last_u):
            out = self._dropout_step(abstraction, policy, excitation_u, events)
        else:
            # Sight loss; after a dropout, the blind logic predicts from the dead-reckoned state.
            base = self.dropouts.state if self.dropouts.gap > 1 else None
            out = self._blind_step(t_ns, abstraction, policy, events, base)
        out.u = np.clip(out.u, self.input_box.lo, self.input_box.hi)
        self.last_u = out.u
        self.mode = out.mode
        if out.mode != prev_mode:
            events.append({"event": "mode_change", "from": prev_mode.value, "to": out.mode.value})
        out.events = events
        return out

    def _observed_step(self, t_ns, x, abstraction, policy, excitation_u, events, tile_model=None) -> ControlOutput:
        if self.blind_since_ns is not None:
            events.append({"event": "sight_regained", "blind_for_s": (t_ns - self.blind_since_ns) * 1e-9})
            self.blind_since_ns = None
            self.nominal_state = None
        tile = abstraction.locate(x) if abstraction is not None else None
        if self.schedule is not None or self.expected_exit_tile is not None:
            # Intended: seen again inside the expected exit tile's box (the tile may have been split by a
            # refinement on this very step, so its id alone would not do).
            box = self.expected_exit_box
            intended = tile == self.expected_exit_tile or (box is not None and box.contains(x))
            if self.expected_exit_tile is not None and tile is not None and not intended:
                events.append({"event": "unintended_transition", "expected_tile": self.expected_exit_tile,
                               "tile": tile})
            self.schedule = None
            self.expected_exit_tile = self.expected_exit_box = None
        if tile != self.last_tile:
            self.entered_from = self.last_tile
            self._crossing = None     # a new entry (a re-entry too) is a new crossing
        self.last_x, self.last_tile = x, tile
        info = abstraction.tiles.get(tile) if (abstraction is not None and tile is not None) else None
        model = info.model if info is not None else None
        if model is None and tile_model is not None and excitation_u is None and info is not None and not info.blind:
            model = tile_model   # real time: identified, not yet in this abstraction (step's docstring)
        if model is not None:
            self.last_model = model
        blind = bool(info.blind) if info is not None else False
        goal = self._goal(policy)
        goal_tile = abstraction.locate(goal) if abstraction is not None else None
        if float(np.linalg.norm(x - goal)) <= self.tolerance:
            own = model is not None and info is not None and not info.blind and tile == goal_tile
            return ControlOutput(self._hold(model or self.last_model, x, *((goal, info.box) if own else ())),
                                 Mode.DONE, tile, blind)
        if info is not None and info.blind:
            # Seen inside a blind tile (its box reaches beyond the blind region): feedback with the
            # nominal model's reach law for the policy's blind action, the one of the facet it was
            # entered through (docs/ARCHITECTURE.md §4.7 "Entry-conditioned outcomes").
            from blind_planner.cores.blind_route import blind_action_of, entry_facet_of
            action = None if policy is None else \
                blind_action_of(policy, tile, entry_facet_of(abstraction, tile, self.entered_from))
            for b in (info.blind_actions if action is not None else []):
                if (b.facet, b.successor) == action:
                    return ControlOutput(interpolate_vertex_values(info.box, b.vertex_inputs, x), Mode.REACH,
                                         tile, True)
            return ControlOutput(self._hold(self.last_model, x), Mode.HOLD, tile, True)
        if info is not None and model is None and self.cross_certified and tile != goal_tile \
                and self._crosses_into_sight(abstraction, info, policy):
            u = self._reach_input(info, policy, x, certified_only=True)
            if u is not None:
                if self._crossing != tile:
                    action = [int(v) for v in policy.actions[tile]]
                    events.append({"event": "predicted_reach", "tile": tile, "action": action})
                self._crossing = tile
                return ControlOutput(u, Mode.REACH, tile, blind)
        self._crossing = None
        if excitation_u is not None or (info is not None and model is None):
            u = np.zeros(self.scenario.m) if excitation_u is None else np.asarray(excitation_u, dtype=float)
            return ControlOutput(u, Mode.IDENTIFY, tile, blind)
        if info is None:
            return ControlOutput(self._hold(self.last_model, x), Mode.HOLD, tile, blind)
        if tile == goal_tile:
            return ControlOutput(self._final_approach(model, x, goal, info.box), Mode.FINAL_APPROACH, tile, blind)
        u = self._reach_input(info, policy, x)
        if u is not None:
            return ControlOutput(u, Mode.REACH, tile, blind)
        return ControlOutput(self._hold(model, x), Mode.HOLD, tile, blind)

    @staticmethod
    def _crosses_into_sight(abstraction: Abstraction, info, policy: Policy | None) -> bool:
        """The policy's action from unidentified ``info`` leads to an observed tile. Toward a blind tile the
        tile is identified first: the blind schedule starts from a one-step prediction with the last tile's
        model, and dead reckoning needs a model to tell sight loss from a dropout (docs/ARCHITECTURE.md §4.9)."""
        action = policy.actions.get(info.tile_id) if policy is not None else None
        successor = abstraction.tiles.get(action[1]) if action is not None else None
        return successor is not None and not successor.blind

    def _goal(self, policy: Policy | None) -> np.ndarray:
        """The goal in effect: the policy's (it carries run-time goals), else the scenario's target."""
        return self.target if policy is None or policy.goal is None else np.asarray(policy.goal, dtype=float)

    @staticmethod
    def _reach_input(info, policy: Policy | None, x: np.ndarray, certified_only: bool = False) -> np.ndarray | None:
        """The reach law of the policy's action in an observed tile at ``x``, if it has vertex controls
        (``certified_only``: and is CERTIFIED, the only label a tile is crossed on before identification)."""
        action = policy.actions.get(info.tile_id) if policy is not None else None
        for a in (info.observed_actions if action is not None else []):
            if (a.facet, a.successor) == action and a.vertex_controls is not None and (
                    not certified_only or a.label == CERTIFIED):
                return interpolate_vertex_values(info.box, a.vertex_controls, x)
        return None

    def _dropout_step(self, abstraction, policy, excitation_u, events) -> ControlOutput:
        """A dropout step: keep the mode and tile, apply the mode's law to the dead-reckoned state."""
        if self.dropouts.gap == 1:
            events.append({"event": "dropout", "steps": 1})
        x, tile, model = self.dropouts.state, self.last_tile, self.dropouts.model
        mode = self.mode
        u = self.last_u
        if mode is Mode.IDENTIFY:
            if excitation_u is not None:
                u = np.asarray(excitation_u, dtype=float)
        elif mode is Mode.REACH:
            info = abstraction.tiles.get(tile) if abstraction is not None else None
            reach = self._reach_input(info, policy, x) if info is not None else None
            if reach is not None:
                u = reach
        elif mode is Mode.FINAL_APPROACH and model is not None:
            info = abstraction.tiles.get(tile) if abstraction is not None else None
            u = self._final_approach(model, x, self._goal(policy), info.box if info is not None else None)
        elif mode in (Mode.DONE, Mode.HOLD):
            u = self._hold(model or self.last_model, x)
        return ControlOutput(np.asarray(u, dtype=float), mode, tile, False)

    def _blind_step(self, t_ns, abstraction, policy, events, base: np.ndarray | None = None) -> ControlOutput:
        """Sight loss; ``base``: the state at the previous step (default the last measured pose)."""
        self._crossing = None
        if self.blind_since_ns is None:
            self.blind_since_ns = t_ns
            events.append({"event": "sight_lost"})
            entry = self.last_x if base is None else base
            if entry is not None and self.last_model is not None:
                # One step of the last identified model: the state at the first blind sample.
                entry = entry + self.dt * self.last_model.velocity(entry, self.last_u)
            if entry is not None and abstraction is not None and policy is not None:
                self._start_schedule(t_ns, entry, abstraction, policy)
        if (t_ns - self.blind_since_ns) * 1e-9 > self.watchdog_s:
            events.append({"event": "blind_too_long", "blind_for_s": (t_ns - self.blind_since_ns) * 1e-9})
        if self.schedule is not None:
            k = int(round((t_ns - self.schedule_t0_ns) * 1e-9 / self.dt))
            if k < len(self.schedule.inputs):
                tile = self._nominal_tile(abstraction, k)
                return ControlOutput(np.asarray(self.schedule.inputs[k]), Mode.BLIND_OPEN_LOOP, tile, True)
            # Schedule over and still blind: restart from its end state (dead reckoning, RECOVER), in the
            # blind tile that holds it (or the nearest blind tile when it is predicted in sight).
            end_state = np.asarray(self.schedule.nominal_states[-1])
            if abstraction is not None and policy is not None and self._start_schedule(
                    t_ns, end_state, abstraction, policy, recover=True) and len(self.schedule.inputs) > 0:
                return ControlOutput(np.asarray(self.schedule.inputs[0]), Mode.RECOVER,
                                     self._nominal_tile(abstraction, 0), True)
            self.schedule = None
        return ControlOutput(self._hold(self.last_model, self.nominal_state if self.nominal_state is not None
                                        else self.last_x), Mode.RECOVER, None, True)

    def _nominal_tile(self, abstraction: Abstraction | None, k: int) -> int | None:
        if abstraction is None or self.schedule is None:
            return None
        states = self.schedule.nominal_states
        self.nominal_state = np.asarray(states[min(k, len(states) - 1)])
        return abstraction.locate(self.nominal_state)
