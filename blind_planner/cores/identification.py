"""The identification node's per-step logic, free of ROS (paper §III-A, §III-B).

Per control step ``k`` it receives the measured pose (or ``None`` when blind) and the command
applied over the previous step, and

* on each tile entry with a pose, refines the partition along the segment to the target
  (paper §III-B) and starts an :class:`~blind_planner.models.identification.OnlineIdentifier` if the tile
  is observed and not yet identified (prior: the nearest identified tile's model, re-centred);
* while identifying, feeds the identifier and proposes the next excitation input (the controller
  plays it in ``IDENTIFY`` mode);
* when an identification is ready, stores the model and rebuilds the abstraction.

After a tile is identified the identifier keeps collecting the samples of the driving phase; when
the robot leaves the tile the model is refit on all of them (least squares over every sample
gathered in the tile, paper §III-A) and the abstraction rebuilt — when
``identification.refit_while_driving`` is true (off by default: the case study's lambda flip was
established without it and does not survive it, see docs/ARCHITECTURE.md §7).

The very first identification has no prior: its probes cannot cancel the drift, so the robot may
leave the start tile before the fit is ready. That identifier then keeps going across the tile
boundary until it is ready and its model is assigned to the tile where it started. Later ones have
a prior (drift cancelled from the first step); if the robot still leaves the tile, the identifier
is paused (its samples kept) and resumed when the robot re-enters the tile, and the new tile gets
its own.

Holding the robot in the tile (``identification.hold_in_tile``, issue 11): at the edge of the control
authority the robot enters a tile at a corner and the first probe carried it back out, at every visit;
each one-step visit adds one record and no sample (a sample needs two poses one period apart), so the
identification never became ready and the run cycled to its time limit. An identifier with a prior now
postpones an excitation offset that its control model predicts would leave the tile while the centring
input gains ground (:class:`~blind_planner.models.identification.OnlineIdentifier`, ``hold_margin``), and a
tile left :data:`UNHELD_PASSES` times without its identifier gaining a sample is identified from its prior:
the nearest identified model, re-centred, with the Lipschitz radii as its error bound, so the certificates
hold for every model the prior can stand for and the controller has a reach law there.

Noisy poses (``identification.noise_model: auto``, docs/ARCHITECTURE.md §4.3): once an identifier
finds the poses noisy (event ``noise_detected``) every later one starts with the noise-aware position
fit, with the previous fit's noise estimate to weigh its prior; a fit is accepted when its confidence
bound allows it and, while the identifier has steps left, not before the bound lets the tile certify
some exit that its model alone would certify (more samples shrink the bound). The identified tile's
bound goes to the abstraction builder with the model: the certificates of its facets include it
(§4.4), and so does the prior of the next identification.

Short dropouts (``control.max_dropout_steps``, :mod:`blind_planner.cores.dead_reckoning`): a missing pose that
the tracker classes as a dropout is not sight loss. The identifier (and the driving-phase one) is
kept and the tile unchanged; no refinement, tile change or refit happens on a missing pose; the
sample pairs spanning the gap are skipped (a sample needs both measured poses one period apart,
:func:`~blind_planner.models.identification.finite_difference_samples`); no excitation is proposed, so
the controller repeats its last command.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import Abstraction
from blind_planner.cores.dead_reckoning import DropoutTracker
from blind_planner.models.affine import AffineModel, lipschitz_radii
from blind_planner.models.identification import IdentificationError, OnlineIdentifier
from blind_planner.reach.facet import tile_remainder
from blind_planner.scenario.config import Scenario
from blind_planner.scenario.goals import GoalSchedule, ScheduledGoal

#: Core events the identification node publishes as status (the rest stay in the in-process record).
STATUS_EVENTS = ("tile_identified", "abstraction", "goal_applied")
#: The cyclic excitation after the probes is this fraction of ``identification.excitation_amplitude``
#: (docs/ARCHITECTURE.md §4.3: 1 m/s probes, then a +-0.5 m/s cycle): the probes make (B, c) identifiable;
#: the cycle only adds spread for the condition number, and a smaller one keeps the robot nearer the
#: tile centre against the drift.
CYCLIC_EXCITATION_FRACTION = 0.5
#: ``identification.bootstrap`` values that hand the first (prior-less) fit on as a prior instead of
#: giving it to the start tile (docs/ARCHITECTURE.md §4.3).
BOOTSTRAP_HANDING_OVER = ("handover", "return")
#: ``return``: the way back to the start tile counts as stalled when, over a half-second window, the robot
#: gets closer to the tile at less than a quarter of the centring law's 1 m/s
#: (``models.identification.DEFAULT_MAX_CENTERING_SPEED``): the authority toward it is thin and going back
#: would cost seconds per metre; the bootstrap then hands over where the robot is.
RETURN_WINDOW_S = 0.5
RETURN_MIN_SPEED = 0.25
#: ``identification.hold_in_tile``: after this many passes through a tile that each left it before its
#: identifier gained a sample (the robot was in the tile for one step: entered and carried out within a
#: period, over and over), the tile cannot be held for identification and is identified from its prior
#: instead (the nearest identified model, re-centred, with the Lipschitz radii as its error bound;
#: :meth:`IdentificationCore._identify_from_prior`). More than one, as
#: ``cores.planner.EXPLORATION_ATTEMPTS``: one pass can be a corner clipped on the way elsewhere.
UNHELD_PASSES = 2


@dataclass
class IdentificationOutput:
    abstraction: Abstraction | None          # a new abstraction when it changed, else None
    excitation_u: np.ndarray | None          # proposed input while identifying, else None
    tile: int | None
    events: list[dict] = field(default_factory=list)


def abstraction_event(abstraction: Abstraction, stats) -> dict:
    """The ``abstraction`` event of a finished build (version, wall time, blind facets solved)."""
    return {"event": "abstraction", "version": abstraction.version, "build_s": stats.wall_time_s,
            "blind_solved": stats.blind_solved}


class IdentificationCore:
    """Per-step identification (see the module docstring).

    ``deferred_build`` (real time, docs/ARCHITECTURE.md §3 "Real time"): :meth:`step` never builds;
    when the abstraction must be rebuilt it sets :attr:`build_requested`; the node takes the request
    with :meth:`take_build_request`, builds snapshots of :attr:`builder` on worker threads and hands
    the results back with :meth:`install`. Without it (lockstep, in-process) the build happens inside :meth:`step`.
    """

    def __init__(self, scenario: Scenario, deferred_build: bool = False):
        self.s = scenario
        self.deferred_build = deferred_build
        #: deferred: a rebuild is due and not yet taken by take_build_request
        self.build_requested = False
        self._first_build_requested = False
        self.builder = AbstractionBuilder(scenario)
        self.dt = scenario.dt
        self.tile: int | None = None
        self.identifier: OnlineIdentifier | None = None
        self.identifier_tile: int | None = None
        self.last: tuple[float, np.ndarray | None] | None = None   # (t, x) of the previous step
        self.abstraction: Abstraction | None = None
        ip = scenario["identification"]
        self.max_condition = float(ip["max_condition"])
        self.min_samples = int(ip["min_samples"])
        self.excitation_amplitude = float(ip["excitation_amplitude"])
        self.refit_while_driving = bool(ip["refit_while_driving"])
        self.noise_model = str(ip["noise_model"])
        self.max_velocity_error = float(ip["max_velocity_error"])
        self.max_noisy_steps = int(ip["max_noisy_steps"])
        #: identification.bootstrap: "handover" (the first, prior-less fit, once ready, becomes the prior of the
        #: tile the robot is in), "return" (the same after driving back where the drift cost ground toward the
        #: goal) or "start_tile" (it runs on across tiles and its model goes to the start tile); §4.3
        self.bootstrap = str(ip["bootstrap"])
        #: the handed-over control model: the prior of every identification until a tile is identified,
        #: and its error bound (noisy poses only)
        self.bootstrap_model: AffineModel | None = None
        self.bootstrap_error: IdentificationError | None = None
        #: ``return``: (closest distance to the start tile so far, m; sim time it was reached, s)
        self._return_best: tuple[float, float] | None = None
        #: ``return``: the bootstrap identifier whose fit is ready while the robot is on its way back (no
        #: excitation then: the fit needs none, and excitation mirrored off saturated inputs slows the way)
        self._returning: OnlineIdentifier | None = None
        #: (tile, records) the bootstrap hands to the next identifier of that tile (its samples there)
        self._handover_records: tuple[int, list] | None = None
        #: noisy poses seen by an earlier identifier: later ones start with the position fit (§4.3)
        self.noise_detected = False
        self.noise_std: float | None = None     # the last position fit's noise estimate (m)
        self.driving: OnlineIdentifier | None = None      # keeps gathering samples after identification
        self.driving_tile: int | None = None
        self.driving_samples_at_fit = 0
        self.dropouts = DropoutTracker(int(scenario["control.max_dropout_steps"]), self.dt)
        self.goals = GoalSchedule.for_scenario(scenario)
        self.pending_goal: np.ndarray | None = None   # due while there was no pose: applied at the next one
        #: identifiers (with a prior) of tiles left before their fit was ready, resumed on re-entry
        self.paused: dict[int, OnlineIdentifier] = {}
        #: identification.hold_in_tile: excitation that would carry the robot out of its tile waits
        #: (models.identification.DEFAULT_MAX_HOLD_S), and a tile left UNHELD_PASSES times without a new
        #: sample is identified from its prior (docs/ARCHITECTURE.md §4.3)
        self.hold_in_tile = bool(ip["hold_in_tile"])
        #: tile -> samples of its identifier when the robot last entered it (the current pass)
        self._pass_samples: dict[int, int] = {}
        #: tile -> passes that left it without a new sample
        self.unheld_passes: dict[int, int] = {}

    def take_build_request(self) -> bool:
        """Deferred build: True (once) when a rebuild was requested since the last call."""
        requested, self.build_requested = self.build_requested, False
        return requested

    def install(self, abstraction: Abstraction) -> None:
        """Deferred build: a finished build becomes the current abstraction (if it is newer)."""
        if self.abstraction is None or abstraction.version > self.abstraction.version:
            self.abstraction = abstraction

    def request_goal(self, goal, stamp_ns: int = 0) -> tuple[str | None, ScheduledGoal | None]:
        """Queue a goal from ``goal_pose`` (same rule as the planner, :mod:`blind_planner.scenario.goals`)."""
        return self.goals.request(goal, stamp_ns)

    def _apply_goal(self, goal: np.ndarray, x: np.ndarray, events: list) -> None:
        """Refine toward a new goal from the pose ``x`` (paper §III-B) and re-target the abstraction."""
        refined = self.builder.set_target(goal, x)
        events.append({"event": "goal_applied", "goal": goal.tolist(), "refined": bool(refined)})
        if not refined:
            return
        if self.identifier is not None and self.identifier_tile not in self.builder.partition:
            events.append({"event": "identification_abandoned", "tile": self.identifier_tile})
            self.identifier = None
        if self.tile is not None and self.tile not in self.builder.partition:
            self.tile = None   # split: the tile containing x is entered anew below

    def _start_identifier(self, tile: int) -> None:
        """A new identifier for ``tile``; prior: the nearest identified tile's model, else the handed-over
        bootstrap model (both re-centred), else none (the bootstrap itself)."""
        box = self.builder.partition.box(tile)
        prior = self.builder.prior_for(tile)
        radii = self.builder.prior_radii_for(tile)
        if prior is None and self.bootstrap_model is not None:
            prior = self.bootstrap_model.recentered(box.center)
            radii = self._bootstrap_radii(box.center)
        self.identifier = OnlineIdentifier(box, self.s.input_box, self.dt, prior=prior,
                                           excitation_amplitude=CYCLIC_EXCITATION_FRACTION * self.excitation_amplitude,
                                           min_samples=self.min_samples, max_condition=self.max_condition,
                                           noise_model=self.noise_model, noisy=self.noise_detected,
                                           noise_std_hint=self.noise_std,
                                           prior_radii=radii,
                                           max_velocity_error=self.max_velocity_error,
                                           max_noisy_steps=self.max_noisy_steps,
                                           hold_margin=self._hold_margin(box) if self.hold_in_tile else None)
        self.identifier_tile = tile
        self._return_best, self._returning = None, None
        handed, self._handover_records = self._handover_records, None
        if handed is not None and handed[0] == tile:
            for t, x, u in handed[1]:     # the bootstrap's last samples, all in this tile
                self.identifier.add(t, x, u)

    def _hold_margin(self, box) -> float:
        """How far inside its tile an excitation must keep the predicted next state (m): one period of the
        within-tile remainder (the model's worst error there, docs/ARCHITECTURE.md §9.3), at most a quarter of
        the tile's shortest side (the controller's invariance margin, ``cores.controller``)."""
        rem = float(tile_remainder(box.lo[None], box.hi[None], box.center[None], self.s.input_box,
                                   self.builder.L_df, self.builder.L_g)[0])
        return min(self.dt * rem, 0.25 * float(np.min(box.size)))

    def _samples_of(self, ident: OnlineIdentifier) -> int:
        """Usable samples (pose pairs one period apart) the identifier holds."""
        return int(ident.samples()[0].shape[0])

    def _note_pass(self, tile: int, ident: OnlineIdentifier, events: list) -> bool:
        """The robot left ``tile`` with its identifier unfinished: count the pass when it gained no sample;
        True when the tile is now identified from its prior (after :data:`UNHELD_PASSES` such passes)."""
        if not self.hold_in_tile or ident.prior is None or tile not in self.builder.partition:
            return False
        if self._samples_of(ident) > self._pass_samples.get(tile, 0):
            return False
        self.unheld_passes[tile] = self.unheld_passes.get(tile, 0) + 1
        if self.unheld_passes[tile] < UNHELD_PASSES:
            return False
        return self._identify_from_prior(tile, ident, events)

    def _identify_from_prior(self, tile: int, ident: OnlineIdentifier, events: list) -> bool:
        """Give ``tile`` its prior as its model: the nearest identified tile's model re-centred (else the
        bootstrap's), with the error bound the prior is known to within (``AbstractionBuilder.prior_radii_for``:
        the Lipschitz radii ``L_g d``, ``1/2 L_df d^2`` plus the reference's own bound), so its facets are
        certified for every model within it and the controller has a reach law there (event
        ``tile_identified`` with ``method: prior``). False without a prior."""
        box = self.builder.partition.box(tile)
        prior, radii = self.builder.prior_for(tile), self.builder.prior_radii_for(tile)
        if prior is None and self.bootstrap_model is not None:
            prior = self.bootstrap_model.recentered(box.center)
            _, eps_B, eps_c = lipschitz_radii(self.builder.L_df, self.builder.L_g, self.bootstrap_model.x_ref,
                                              box.center)
            e_B, e_c = self.bootstrap_error.radii() if self.bootstrap_error is not None else (0.0, 0.0)
            radii = (float(eps_B + e_B), float(eps_c + e_c))
        if prior is None or radii is None:
            return False
        error = IdentificationError(float(radii[0]), float(radii[1]), np.zeros(self.s.m), float("nan"))
        self.builder.add_identified(tile, prior, error, self.builder.operating_input_near(box.center))
        self.paused.pop(tile, None)
        events.append({"event": "tile_identified", "tile": tile, "method": "prior", "samples": self._samples_of(ident),
                       "steps": ident.n_steps, "passes": self.unheld_passes.get(tile, 0), "eps_B": error.eps_B,
                       "eps_c": error.eps_c, "moved_m": ident.moved_m(), "stayed_in_tile": ident.stayed_in_tile()})
        return True

    def _bootstrap_radii(self, center: np.ndarray) -> tuple[float, float] | None:
        """``(eps_B, eps_c)`` of the bootstrap prior at a tile centred at ``center``, as
        :meth:`AbstractionBuilder.prior_radii_for` for an identified tile: the Lipschitz radii from the
        bootstrap's centre plus its own error bound; None for a noise-free bootstrap (no bound)."""
        if self.bootstrap_error is None:
            return None
        _, eps_B, eps_c = lipschitz_radii(self.builder.L_df, self.builder.L_g, self.bootstrap_model.x_ref, center)
        e_B, e_c = self.bootstrap_error.radii()
        return float(eps_B + e_B), float(eps_c + e_c)

    def _bootstrap_left_tile(self) -> bool:
        """``handover``/``return``: the prior-less identifier has poses outside its tile, so its fit is not
        the tile's."""
        ident = self.identifier
        return (self.bootstrap in BOOTSTRAP_HANDING_OVER and ident is not None and ident.prior is None
                and not ident.stayed_in_tile())

    def _bootstrap_done(self, tile: int, x: np.ndarray, t: float) -> bool:
        """The prior-less identifier's fit passes the readiness rules while the robot is, or was, outside
        its tile: the fit goes on as the prior of the tile the robot is in (``handover``), or, with
        ``return``, once no ground is lost (:meth:`_ground_lost`: back in the start tile or no farther
        from the goal than at the start) or the way back stalls (:meth:`_return_stalled`); until then the
        bootstrap identifier keeps driving to its tile's centre and refitting on every sample
        (docs/ARCHITECTURE.md §4.3)."""
        ident = self.identifier
        if self.bootstrap not in BOOTSTRAP_HANDING_OVER or ident is None or ident.prior is not None:
            return False
        if self.identifier_tile == tile and ident.stayed_in_tile():
            return False          # still a sample set of its own tile: identify that tile as usual
        if not ident.ready():
            return False
        if self.bootstrap == "handover" or tile == self.identifier_tile or not self._ground_lost(x):
            return True
        stalled = self._return_stalled(x, t)
        self._returning = None if stalled else ident
        return stalled

    def _ground_lost(self, x: np.ndarray) -> bool:
        """The robot is farther from the goal than the bootstrap's first pose: the drift carried it away from
        where the route goes (``return`` drives back only then; a drift toward the goal is ground gained)."""
        poses = self.identifier.poses()
        start = poses[0] if poses.shape[0] else x
        goal = np.asarray(self.builder.target, dtype=float)
        return float(np.linalg.norm(x - goal)) > float(np.linalg.norm(start - goal))

    def _return_stalled(self, x: np.ndarray, t: float) -> bool:
        """``return``: over the last :data:`RETURN_WINDOW_S` the robot got closer to the start tile by less
        than :data:`RETURN_MIN_SPEED` times that (the authority toward it is too thin to be worth the wait)."""
        box = self.identifier.tile
        d = float(np.linalg.norm(x - np.clip(x, box.lo, box.hi)))
        if self._return_best is None:
            self._return_best = (d, t)
            return False
        d0, t0 = self._return_best
        if t - t0 < RETURN_WINDOW_S - 1e-9:
            return False
        if d0 - d < RETURN_MIN_SPEED * (t - t0):
            return True
        self._return_best = (d, t)
        return False

    def _hand_over(self, tile: int, x: np.ndarray, events: list) -> None:
        """End the bootstrap: its fit becomes :attr:`bootstrap_model` (the prior the new tile's identifier
        starts with below) and its trailing records inside ``tile`` that identifier's first samples;
        event ``identification_bootstrap`` with how far the robot moved and whether it returned to the
        start tile."""
        ident = self.identifier
        res = ident.result()
        self.bootstrap_model, self.bootstrap_error = res.model, res.error
        if res.error is not None:
            self.noise_std = res.error.noise_std    # weighs the next (noisy) fit's prior, as after a tile
        self._handover_records = (tile, ident.records_inside(self.builder.partition.box(tile)))
        first = ident.poses()[0] if ident.poses().shape[0] else np.asarray(x, dtype=float)
        moved = max(ident.moved_m(), float(np.linalg.norm(np.asarray(x, dtype=float) - first)))
        events.append({"event": "identification_bootstrap", "from_tile": self.identifier_tile, "tile": tile,
                       "steps": ident.n_steps, "moved_m": moved, "stayed_in_tile": False,
                       "returned": tile == self.identifier_tile})
        self.identifier = None
        self._return_best = None
        self._returning = None

    def _bound_allows_an_exit(self) -> bool:
        """False while a noisy fit's bound excludes every exit its model alone would certify and the
        identifier still has steps left: more samples shrink the bound (docs/ARCHITECTURE.md §4.3)."""
        res = self.identifier.result()
        if res.error is None or self.identifier.n_steps >= self.max_noisy_steps:
            return True
        tile = self.identifier_tile
        if tile not in self.builder.partition:
            return True
        if np.any(self.builder.certified_exits(tile, res.model, res.error)):
            return True
        return not np.any(self.builder.certified_exits(tile, res.model))

    def _finish_refit(self, events: list) -> bool:
        """Refit the tile just left with all its samples; True if its model changed."""
        ident, tile = self.driving, self.driving_tile
        self.driving = self.driving_tile = None
        if tile not in self.builder.partition:
            return False   # refined away meanwhile; its children inherited the model
        res = ident.result()
        if not res.ok or res.n_samples <= self.driving_samples_at_fit:
            return False
        self.builder.add_identified(tile, res.model, res.error, res.operating_input)
        events.append({"event": "tile_refit", "tile": tile, "samples": res.n_samples,
                       "residual_rms": res.residual_rms, "condition": res.condition_number})
        return True

    def note_lost_steps(self, steps: int) -> None:
        """``steps`` steps before the next :meth:`step` were given up as lost (real time: their ticks
        never arrived, docs/ARCHITECTURE.md §3 "Real time"): no dead reckoning across them
        (:meth:`DropoutTracker.skipped`); the samples pair only poses one period apart anyway."""
        self.dropouts.skipped(steps)

    def step(self, t_ns: int, x: np.ndarray | None, u_prev: np.ndarray | None) -> IdentificationOutput:
        t = t_ns * 1e-9
        events: list[dict] = []
        rebuild = self.abstraction is None and not self._first_build_requested
        due = self.goals.due(t_ns)
        if due is not None:
            self.pending_goal = due.goal
        ws = self.builder.partition.workspace
        measured = x   # the samples keep the measurement as it is
        if x is not None and not ws.contains(x):
            # A noisy pose of a robot at the wall: located in the wall's tile. (A robot that really left
            # the workspace ends the run at this step: the simulator says so.)
            x = np.clip(np.asarray(x, dtype=float), ws.lo, ws.hi)
        # A missing pose is either a short dropout (identifier and tile kept) or sight loss.
        dropout = x is None and self.dropouts.missing(u_prev)
        # 1. The previous step's sample is complete now that u_prev is known.
        if self.driving is not None and self.last is not None and u_prev is not None:
            self.driving.add(self.last[0], self.last[1], u_prev)
        if self.identifier is not None and self.last is not None and u_prev is not None:
            self.identifier.add(self.last[0], self.last[1], u_prev)
            ready = self.identifier.ready() and self._bound_allows_an_exit() and not self._bootstrap_left_tile()
            if self.identifier.noisy and not self.noise_detected:
                self.noise_detected = True
                events.append({"event": "noise_detected", "tile": self.identifier_tile,
                               "steps": self.identifier.n_steps})
            if ready:
                res = self.identifier.result()
                self.builder.add_identified(self.identifier_tile, res.model, res.error, res.operating_input)
                event = {"event": "tile_identified", "tile": self.identifier_tile,
                         "samples": res.n_samples, "residual_rms": res.residual_rms,
                         "condition": res.condition_number, "moved_m": self.identifier.moved_m(),
                         "stayed_in_tile": self.identifier.stayed_in_tile()}
                if res.error is not None:
                    self.noise_std = res.error.noise_std
                    event.update(method=res.method, noise_std=res.error.noise_std, eps_B=res.error.eps_B,
                                 eps_c=res.error.eps_c)
                events.append(event)
                if self.refit_while_driving and self.identifier.prior is not None:
                    self.driving, self.driving_tile = self.identifier, self.identifier_tile
                    self.driving_samples_at_fit = res.n_samples
                self.identifier = None
                rebuild = True
        # 1b. Leaving the tile (or sight): refit it on every sample gathered there (paper §III-A).
        if self.driving is not None and not dropout and (
                x is None or self.builder.partition.locate(x) != self.driving_tile):
            rebuild = self._finish_refit(events) or rebuild
        # 1c. A goal that is due: refine toward it from this pose (paper §III-B). Without a pose it
        # waits for the next one, so that no tile is split under a blind or dead-reckoned stretch.
        if self.pending_goal is not None and x is not None:
            goal, self.pending_goal = self.pending_goal, None
            if not np.array_equal(goal, self.builder.target):
                self._apply_goal(goal, x, events)
                rebuild = True      # the abstraction's target tile changes even when no tile does
        # 2. Tile entry with a pose: refine and maybe start identifying.
        if x is not None:
            tile = self.builder.partition.locate(x)
            if tile != self.tile:
                if self.builder.refine_toward_target(x):
                    rebuild = True
                    tile = self.builder.partition.locate(x)
                events.append({"event": "tile_entry", "tile": tile})
                self.tile = tile
            if self._bootstrap_done(tile, x, t):
                self._hand_over(tile, x, events)
            if (self.identifier is not None and self.identifier_tile != tile
                    and self.identifier.prior is not None):
                # With a prior the drift is cancelled from the first step, so a new tile gets its own
                # identifier; only the very first (prior-less) identification runs across tiles. The
                # samples gathered so far are kept: a re-entry resumes them (a tile at the edge of the
                # control authority may be left several times before its fit is ready).
                events.append({"event": "identification_paused", "tile": self.identifier_tile,
                               "steps": self.identifier.n_steps})
                left, ident = self.identifier_tile, self.identifier
                self.paused[left] = ident
                self.identifier = None
                if self._note_pass(left, ident, events):
                    rebuild = True
            if (self.identifier is None and tile in self.paused and tile not in self.builder.models
                    and tile in self.builder.partition):
                self.identifier, self.identifier_tile = self.paused.pop(tile), tile
                self._pass_samples[tile] = self._samples_of(self.identifier)
                events.append({"event": "identification_resumed", "tile": tile, "steps": self.identifier.n_steps})
            if (self.identifier is None and tile not in self.builder.models
                    and not self.builder.partition.is_blind(tile)):
                self._start_identifier(tile)
                self._pass_samples[tile] = self._samples_of(self.identifier)
        elif not dropout:
            self.tile = None
        abstraction = None
        if rebuild and self.deferred_build:
            self.build_requested = True   # the node builds snapshots on its workers (take_build_request)
            self._first_build_requested = True
        elif rebuild:
            self.abstraction = self.builder.build(t_ns)
            abstraction = self.abstraction
            events.append(abstraction_event(abstraction, self.builder.stats))
        excitation = None
        if self.identifier is not None and x is not None:
            excitation = (self.identifier.base_input(x, t) if self.identifier is self._returning
                          else self.identifier.next_input(x, t))
        self.last = (t, None if measured is None else np.asarray(measured, dtype=float))
        if self.identifier is not None and x is None and not dropout:
            # Sight lost while identifying: drop this identifier (its samples stop here), keeping a
            # bootstrap's fit (or at least its determined control model) as the next identification's prior.
            ident = self.identifier
            if self.bootstrap in BOOTSTRAP_HANDING_OVER and ident.prior is None and ident.control_ready():
                self.bootstrap_model = ident.result().model if ident.ready() else ident.control_model()
            self.identifier = None
        if x is not None:
            self.dropouts.observed(x, self.abstraction)
        return IdentificationOutput(abstraction, excitation, self.tile, events)
