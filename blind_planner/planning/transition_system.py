"""Stochastic transition system over tiles (paper §IV-B) and its MDP for the SSP (paper §IV-C).

Planner-neutral: the input is plain dataclasses (tiles, deterministic actions of observed tiles,
stochastic actions of blind tiles); no ROS, no JSON.

* Observed tile ``v_i``: an action (facet) is deterministic, ``P(tau(v_i, a) | v_i, a) = 1``, with
  the edge weight as cost (paper §IV-B; Remark 1: uncertain transitions are treated as
  deterministic too).
* Blind tile ``v_i``: an action has an intended successor ``tau(v_i, a)`` with time bound ``T`` and
  a distribution over successors (neighbour tiles or :data:`FAILURE`, an exit through the
  workspace boundary).

Costs of a blind action (paper eq. costUnobserved and docs/ARCHITECTURE.md §9.7):

* ``cost_model="paper"``: intended successor ``T``; unintended ``v_j``: ``lambda * d_obs(v_j)``,
  with ``d_obs`` the Euclidean distance between tile centres to the nearest observed tile (0 for
  an observed ``v_j``). Flaws kept on purpose for comparison: an unintended exit into an observed
  tile costs 0, less than the intended ``T``, and ``lambda * d_obs`` (metres) is added to seconds.
* ``cost_model="recovery"`` (default): unintended ``v_j`` costs
  ``T + recovery_time + lambda * d_obs(v_j)``. The exit still takes about ``T`` seconds; the agent
  then flies the wrong open-loop schedule and must get back into sight, so ``lambda`` reads as
  seconds of penalty per metre of distance from sight (an inverse recovery speed, s/m) and
  ``recovery_time`` (s) is a fixed re-localisation / replanning overhead. Every term is seconds
  and an unintended exit never costs less than the intended one.

Boundary exits: :data:`FAILURE` outcomes go to one absorbing terminal state ``failure_state``,
which is, with the target tile, a terminal of the SSP (zero cost after entry). Entering it costs
``failure_cost`` (paper model) or ``T + failure_cost`` (recovery model). Keeping FAILURE terminal
(instead of a trap with no proper policy) keeps every policy with a small boundary risk proper,
so the risk is priced, never silently dropped nor turned into "no policy". ``failure_cost``
(default 1e4 s) should dominate any route time; a state whose value approaches it is one from
which the planner expects to fail.

Entry states (``entry_states=True``; beyond the paper, docs/ARCHITECTURE.md §4.8): a blind tile ``b``
gets a state ``(b, j)`` per facet ``j`` it is entered through (by any action, or named by an
entry-conditioned action of ``b``) besides its unknown-entry state ``(b, None)`` (a start or RECOVER
inside the tile). An action into ``b`` through its facet ``j`` (the facet ``entry_facet_index(k)`` facing
back across the mover's facet ``k``) leads to ``(b, j)``; a blind action's ``stuck`` outcome (its own
tile) to ``(b, None)``. ``(b, j)`` takes the actions of ``b`` entered through ``j`` where given, else
the unknown-entry ones. Observed tiles and the target keep one state.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from blind_planner.errors import InvalidModelError, ShapeError
from blind_planner.geometry.partition import entry_facet_index
from blind_planner.planning.mdp import MDP, PROBABILITY_SUM_TOL, Choice
from blind_planner.planning.ssp import SSPSolution, policy_evaluation, solve_ssp


class _Failure(enum.Enum):
    FAILURE = "FAILURE"

    def __repr__(self) -> str:
        return "FAILURE"


FAILURE = _Failure.FAILURE
"""Sentinel successor: an exit through the workspace boundary."""

COST_MODELS = ("recovery", "paper")
DETERMINISTIC_LABELS = ("certified", "uncertain")


@dataclass(frozen=True)
class TileNode:
    """A tile: ``center`` (n,) in metres; ``blind`` if it intersects the blind region S_b."""

    tile_id: Hashable
    center: np.ndarray
    blind: bool


@dataclass(frozen=True)
class DeterministicAction:
    """Facet transition of an observed tile: cost = edge weight (s), label certified / uncertain."""

    tile_id: Hashable
    facet: int
    successor_tile_id: Hashable
    cost: float
    label: str = "certified"


@dataclass(frozen=True)
class BlindAction:
    """Facet transition of a blind tile.

    ``time_cost`` T (s) bounds the intended transition; ``outcomes`` maps successor tile ids (or
    :data:`FAILURE`) to probabilities summing to one, the intended tile included. ``entry_facet``: the
    facet of the tile this action's outcomes are conditioned on entering through (None: unknown entry,
    the pooled outcomes); ``outcome_facets``: the facet of the tile through which each outcome tile is
    reached (its entry state, with ``entry_states``; an outcome not listed enters unknown).
    """

    tile_id: Hashable
    facet: int
    intended_tile_id: Hashable
    time_cost: float
    outcomes: Mapping[Hashable, float] = field(default_factory=dict)
    entry_facet: int | None = None
    outcome_facets: Mapping[Hashable, int] = field(default_factory=dict)


@dataclass(frozen=True)
class NominalSequence:
    """Nominal route from an observed tile through blind tiles (paper §IV-C).

    ``tiles`` = (v_0, ..., v_K), ``facets`` = (a_0, ..., a_{K-1}) and ``choices`` (MDP choice
    indices) of the steps. ``stop_reason``: ``"observed"`` (v_K is the first observed tile),
    ``"goal"`` (v_K is the target tile), ``"cycle"`` (the next intended tile was already visited;
    not appended), ``"max_length"`` or ``"no_action"`` (the policy has no action at the last tile).
    """

    tiles: tuple
    facets: tuple
    choices: tuple
    stop_reason: str
    blind_tiles: tuple = ()
    """The blind tiles among v_1 .. v_K, in order."""
    entries: tuple = ()
    """The entry facet of the state of each of v_0 .. v_K (None: observed, or entry unknown)."""

    @property
    def ok(self) -> bool:
        """True if the sequence ends in sight or at the target, so it can be scheduled."""
        return self.stop_reason in ("observed", "goal")


class TransitionSystem:
    """The MDP over tiles plus the maps between tiles, states and choices.

    States: one per tile in input order, then the entry states ``(b, j)`` of the blind tiles (with
    ``entry_states``), then ``failure_state`` (tile id :data:`FAILURE`). ``tile_ids`` (S,) is the tile
    of each state, ``state_entry`` (S,) its entry facet (None: observed or unknown entry);
    ``state_of[tile]`` is the tile's own (unknown-entry) state and ``entry_state_of[(tile, j)]`` its
    entry states. MDP action labels are ``(tile_id, facet, intended successor tile id)``, unique per
    state: a facet facing several smaller neighbours may carry one action per neighbour, so (tile,
    facet) alone is not unique.
    Per choice: ``choice_tile``, ``choice_facet``, ``choice_label`` ("certified", "uncertain" or
    "blind"), ``intended_state`` (state index of tau(v_i, a)) and ``choice_time`` (s). ``d_obs`` (S,)
    in metres.
    """

    def __init__(
        self,
        mdp: MDP,
        goal_state: int,
        failure_state: int,
        tile_ids: tuple,
        blind: np.ndarray,
        d_obs: np.ndarray,
        choice_meta: Mapping[tuple, tuple[str, int, float]],
        params: dict,
        state_entry: tuple | None = None,
    ):
        self.mdp: MDP = mdp
        self.goal_state: int = goal_state
        self.failure_state: int = failure_state
        self.tile_ids: tuple = tile_ids
        self.state_entry: tuple = tuple(state_entry) if state_entry is not None else (None,) * len(tile_ids)
        self.state_of: dict = {}
        self.entry_state_of: dict = {}
        for i, (t, j) in enumerate(zip(tile_ids, self.state_entry)):
            if j is None:
                self.state_of.setdefault(t, i)
            else:
                self.entry_state_of[(t, j)] = i
        self.blind: np.ndarray = blind
        self.d_obs: np.ndarray = d_obs
        self.choice_tile: tuple = tuple(mdp.actions[k][0] for k in range(mdp.n_choices))
        self.choice_facet: tuple = tuple(mdp.actions[k][1] for k in range(mdp.n_choices))
        # choice_meta is keyed by (state, label): an action of a blind tile recurs in its entry states
        meta = [choice_meta[(int(s), a)] for s, a in zip(mdp.choice_state, mdp.actions)]
        self.choice_label: tuple = tuple(m[0] for m in meta)
        self.intended_state: np.ndarray = np.array([m[1] for m in meta], dtype=np.int64)
        #: (C,) s, the time a choice takes whatever its outcome: an observed action's edge weight, a blind
        #: action's T (the time cost: lambda, recovery_time and failure_cost are penalties, not time)
        self.choice_time: np.ndarray = np.array([m[2] for m in meta], dtype=float)
        self.params: dict = params

    @property
    def terminal_states(self) -> tuple[int, int]:
        """SSP terminals: (target tile, failure state)."""
        return (self.goal_state, self.failure_state)

    def solve(self, **kwargs) -> SSPSolution:
        """:func:`blind_planner.planning.ssp.solve_ssp` with the terminals of this system."""
        return solve_ssp(self.mdp, self.terminal_states, **kwargs)

    def state_index(self, tile_id: Hashable, entry: int | None = None) -> int:
        """MDP state of ``tile_id`` (entered through facet ``entry``; None: its own state).
        :class:`InvalidModelError` naming the tile and facet when there is no such state."""
        if entry is None:
            if tile_id not in self.state_of:
                raise InvalidModelError(f"tile {tile_id!r} is not a tile of this transition system")
            return self.state_of[tile_id]
        if (tile_id, entry) not in self.entry_state_of:
            raise InvalidModelError(f"tile {tile_id!r} has no entry state for facet {entry!r} (only blind tiles "
                                    "entered through a facet some action crosses have one)")
        return self.entry_state_of[(tile_id, entry)]

    def action_of(self, policy: SSPSolution | np.ndarray, tile_id: Hashable, entry: int | None = None) -> tuple | None:
        """Action label (tile_id, facet, intended successor tile id) chosen at ``tile_id`` (entered
        through facet ``entry``: its entry state; None: the tile's own state), or None."""
        s = self.state_index(tile_id, entry)
        c = int(_policy_array(policy)[s])
        return None if c < 0 else self.mdp.actions[c]

    def success_probability(self, policy: SSPSolution | np.ndarray) -> np.ndarray:
        """(S,) probability of reaching the target tile (not FAILURE) under ``policy``.

        NaN where the policy does not reach a terminal (target or FAILURE) almost surely.
        """
        pol = _policy_array(policy)
        S = self.mdp.n_states
        # P(reach goal) = expected cost of the same chain with cost 1 on entering the goal, 0 elsewhere
        P = self.mdp.transition_matrix
        unit = MDP.from_arrays(
            S,
            self.mdp.choice_state,
            P.indptr,
            P.indices,
            P.data,
            (P.indices == self.goal_state).astype(float),
        )
        p = policy_evaluation(unit, pol, self.terminal_states)
        p[self.goal_state] = 1.0
        return np.where(np.isfinite(p), p, np.nan)

    def expected_time(self, policy: SSPSolution | np.ndarray) -> np.ndarray:
        """(S,) expected time (s) to a terminal (target or FAILURE) under ``policy`` with the time cost.

        The same chain with every choice costing :attr:`choice_time` whatever its outcome: the edge
        weight of an observed action, T of a blind action, also for an unintended or a boundary exit
        (the exit takes about T, as in the recovery cost model); ``lambda d_obs``, ``recovery_time`` and
        ``failure_cost`` are left out. So it is the SSP value with ``lambda = 0``, ``recovery_time = 0``
        and ``failure_cost = 0`` in the recovery model. ``inf`` where the policy does not reach a terminal
        almost surely; 0 at the terminals.
        """
        P = self.mdp.transition_matrix
        timed = MDP.from_arrays(self.mdp.n_states, self.mdp.choice_state, P.indptr, P.indices, P.data,
                                np.repeat(self.choice_time, np.diff(P.indptr)))
        return policy_evaluation(timed, _policy_array(policy), self.terminal_states)

    def failure_shares(self, policy: SSPSolution | np.ndarray, start_tile: Hashable) -> list[tuple[int, float, float]]:
        """Where the failure probability of ``policy`` from ``start_tile`` comes from.

        FAILURE is entered only through the boundary outcomes of blind actions, so
        ``P(FAILURE | start) = sum_s N(start, s) P(FAILURE | s, pi(s))`` with ``N`` the expected numbers
        of visits of the absorbing chain (its fundamental matrix row, ``N = (I - Q)^-1``, over the states
        the policy can reach from the start). Returns ``[(choice, p_failure, share)]`` for every choice
        with a positive share, largest share first (ties: lower choice index): ``p_failure`` is the
        FAILURE probability of the choice when taken, ``share = N(start, s) p_failure``; the shares sum
        to ``1 - success_probability[start]``. Empty when the start is a terminal or the policy does not
        reach a terminal almost surely from it.
        """
        pol = _policy_array(policy)
        if start_tile not in self.state_of or start_tile is FAILURE:
            raise InvalidModelError(f"start tile {start_tile!r} is not a tile of this transition system")
        s0 = self.state_of[start_tile]
        terminal = set(self.terminal_states)
        if s0 in terminal or not np.isfinite(self.success_probability(pol)[s0]):
            return []
        P = self.mdp.transition_matrix
        reach, stack = {s0}, [s0]
        while stack:
            s = stack.pop()
            row = P[int(pol[s])]
            for j in row.indices[row.data > 0].tolist():
                if j not in reach and j not in terminal:
                    reach.add(j)
                    stack.append(j)
        states = np.array(sorted(reach), dtype=np.int64)
        rows = P[pol[states]]                                  # (R, S): the chosen choices' distributions
        Q = rows[:, states]
        e = (states == s0).astype(float)
        # N(start, .) over the reachable states: (I - Q)^T N = e_start (sparse: a route is a few tiles of many)
        visits = np.atleast_1d(spla.spsolve(sp.csc_matrix((sp.identity(states.size) - Q).T), e))
        p_fail = rows[:, [self.failure_state]].toarray().ravel()
        out = [(int(pol[s]), float(p_fail[i]), float(visits[i] * p_fail[i]))
               for i, s in enumerate(states.tolist()) if p_fail[i] > 0]
        return sorted(out, key=lambda r: (-r[2], r[0]))

    def nominal_blind_sequence(
        self, policy: SSPSolution | np.ndarray, start_tile: Hashable, *, max_length: int | None = None,
        entry: int | None = None,
    ) -> NominalSequence:
        """Follow the policy's intended successors from ``start_tile`` (paper §IV-C).

        ``a_k = pi(v_k)``, ``v_{k+1} = tau(v_k, a_k)``, until the first observed tile (or the
        target), through the entry states (a blind tile entered through facet ``j`` is in ``(b, j)``).
        ``start_tile`` is normally the last observed tile; a blind start (entered through ``entry``, or
        unknown) is followed the same way. ``max_length`` caps the number of steps (default: number of
        blind tiles + 1, the longest cycle-free route); a revisited tile stops with ``"cycle"``.
        """
        pol = _policy_array(policy)
        if start_tile not in self.state_of or start_tile is FAILURE:
            raise InvalidModelError(f"start tile {start_tile!r} is not a tile of this transition system")
        limit = len({t for t, b in zip(self.tile_ids, self.blind) if b}) + 1 if max_length is None else int(max_length)
        s = self.state_index(start_tile, entry)
        tiles, facets, choices, visited = [start_tile], [], [], {start_tile}
        entries = [self.state_entry[s]]
        reason = "goal" if s == self.goal_state else ""
        while not reason:
            c = int(pol[s])
            if c < 0:
                reason = "no_action"
                break
            if len(facets) >= limit:
                reason = "max_length"
                break
            nxt = int(self.intended_state[c])
            if self.tile_ids[nxt] in visited:
                reason = "cycle"
                break
            facets.append(self.choice_facet[c])
            choices.append(c)
            tiles.append(self.tile_ids[nxt])
            entries.append(self.state_entry[nxt])
            if nxt == self.goal_state:
                reason = "goal"
            elif not self.blind[nxt]:
                reason = "observed"
            visited.add(self.tile_ids[nxt])
            s = nxt
        crossed = tuple(t for t in tiles[1:] if self.blind[self.state_of[t]])
        return NominalSequence(tuple(tiles), tuple(facets), tuple(choices), reason, crossed, tuple(entries))


def _policy_array(policy: SSPSolution | np.ndarray) -> np.ndarray:
    return np.asarray(policy.policy if isinstance(policy, SSPSolution) else policy, dtype=np.int64)


def _nonneg(value: float, what: str) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0:
        raise InvalidModelError(f"{what} must be finite and >= 0, got {value!r}")
    return v


def build_transition_system(
    tiles: Iterable[TileNode],
    deterministic_actions: Iterable[DeterministicAction],
    blind_actions: Iterable[BlindAction],
    target_tile_id: Hashable,
    *,
    lam: float,
    cost_model: str = "recovery",
    failure_cost: float = 1.0e4,
    recovery_time: float = 0.0,
    entry_states: bool = False,
) -> TransitionSystem:
    """Build the stochastic transition system T = (V, A, P, c, v_0) as an MDP (paper §IV-B).

    ``lam`` is the paper's lambda (>= 0; s/m in the recovery model). ``cost_model`` "recovery"
    (default) or "paper" (see the module docstring); ``failure_cost`` (s) prices a boundary exit;
    ``recovery_time`` (s) is the fixed overhead of an unintended exit (recovery model only).
    ``entry_states``: augment blind tiles by their entry facet (module docstring, docs/ARCHITECTURE.md §4.8);
    False (the paper's one state per tile) rejects entry-conditioned actions.
    Raises :class:`InvalidModelError` / :class:`ShapeError` naming the tile and facet at fault.
    """
    if cost_model not in COST_MODELS:
        raise InvalidModelError(f"cost_model {cost_model!r} is not one of {COST_MODELS}")
    lam = _nonneg(lam, "lam (lambda)")
    failure_cost = _nonneg(failure_cost, "failure_cost")
    recovery_time = _nonneg(recovery_time, "recovery_time")
    tiles = list(tiles)
    if not tiles:
        raise InvalidModelError("no tiles given")
    tile_ids = [t.tile_id for t in tiles]
    state_of: dict = {}
    for i, t in enumerate(tiles):
        if t.tile_id is FAILURE:
            raise InvalidModelError("FAILURE is reserved and cannot be a tile id")
        if t.tile_id in state_of:
            raise InvalidModelError(f"tile {t.tile_id!r} is given twice")
        state_of[t.tile_id] = i
    centers = [np.asarray(t.center, dtype=float) for t in tiles]
    n = centers[0].shape
    for t, c in zip(tiles, centers):
        if c.ndim != 1 or c.shape != n:
            raise ShapeError(f"tile {t.tile_id!r}: center has shape {c.shape}, expected {n} like the first tile")
        if not np.all(np.isfinite(c)):
            raise InvalidModelError(f"tile {t.tile_id!r}: center {c.tolist()} is not finite")
    centers = np.stack(centers)
    blind = np.array([bool(t.blind) for t in tiles] + [False])
    if target_tile_id not in state_of:
        raise InvalidModelError(f"target tile {target_tile_id!r} is not among the tiles")
    N = len(tiles)
    deterministic_actions = list(deterministic_actions)
    blind_actions = list(blind_actions)
    entry_keys = _entry_keys(state_of, blind, target_tile_id, deterministic_actions, blind_actions) \
        if entry_states else []
    if not entry_states and any(a.entry_facet is not None for a in blind_actions):
        raise InvalidModelError("entry-conditioned blind actions need entry_states=True")
    E = len(entry_keys)
    S = N + E + 1
    fail_state = S - 1
    entry_state = {key: N + i for i, key in enumerate(entry_keys)}

    # d_obs: distance between tile centres to the nearest observed tile (0 for observed tiles)
    d_obs = np.zeros(N + 1)
    observed = ~blind[:-1]
    if observed.any():
        d_obs[:-1][~observed] = cKDTree(centers[observed]).query(centers[~observed])[0]
    else:
        d_obs[:-1] = np.inf
    if E:   # entry states: their tile's distance and blind flag
        rows = np.array([state_of[t] for t, _ in entry_keys] + [N])
        d_obs, blind = d_obs[np.r_[np.arange(N), rows]], blind[np.r_[np.arange(N), rows]]

    choices: list[Choice] = []
    meta: dict = {}

    def key_of(state, tile_id, facet, successor):
        k = (tile_id, facet, successor)
        if (state, k) in meta:
            raise InvalidModelError(f"tile {tile_id!r}, facet {facet!r}: more than one action to tile {successor!r}")
        return k

    def tile_state(tile_id, what):
        if tile_id not in state_of:
            raise InvalidModelError(f"{what}: unknown tile {tile_id!r}")
        return state_of[tile_id]

    def enter(tile_id, facet, what):
        """State of ``tile_id`` entered across the mover's ``facet`` (None: unknown entry)."""
        st = tile_state(tile_id, what)
        if not E or facet is None:
            return st
        return entry_state.get((tile_id, entry_facet_index(int(facet))), st)

    for a in deterministic_actions:
        where = f"tile {a.tile_id!r}, facet {a.facet!r}"
        s = tile_state(a.tile_id, where)
        if blind[s]:
            raise InvalidModelError(f"{where}: the tile is blind, its actions must be BlindAction")
        if a.label not in DETERMINISTIC_LABELS:
            raise InvalidModelError(f"{where}: label {a.label!r} is not one of {DETERMINISTIC_LABELS}")
        if a.successor_tile_id is FAILURE:
            raise InvalidModelError(f"{where}: a deterministic action cannot lead to FAILURE")
        j = enter(a.successor_tile_id, a.facet, f"{where} successor")
        cost = _nonneg(a.cost, f"{where}: cost")
        k = key_of(s, a.tile_id, a.facet, a.successor_tile_id)
        meta[(s, k)] = (a.label, j, cost)
        choices.append(Choice(s, k, [j], [1.0], cost))

    def add_blind(s, a):
        where = f"tile {a.tile_id!r}, facet {a.facet!r}" + ("" if a.entry_facet is None else
                                                             f", entered through facet {a.entry_facet!r}")
        if not blind[s]:
            raise InvalidModelError(f"{where}: the tile is observed, its actions must be DeterministicAction")
        if a.intended_tile_id is FAILURE:
            raise InvalidModelError(f"{where}: the intended successor cannot be FAILURE")
        intended = enter(a.intended_tile_id, a.facet, f"{where} intended successor")
        if a.intended_tile_id not in a.outcomes:
            raise InvalidModelError(f"{where}: outcomes do not contain the intended tile {a.intended_tile_id!r}")
        T = _nonneg(a.time_cost, f"{where}: time_cost")
        succ, prob, cost = [], [], []
        for tid, p in a.outcomes.items():
            if tid is FAILURE:
                j = fail_state
            elif tid == a.intended_tile_id:
                j = intended
            elif tid == a.tile_id:   # stuck: RECOVER inside the tile, entry unknown
                j = tile_state(tid, f"{where} outcome")
            else:
                j = enter(tid, a.outcome_facets.get(tid), f"{where} outcome")
            p = float(p)
            if not math.isfinite(p) or p < 0:
                raise InvalidModelError(f"{where}: probability of outcome {tid!r} is {p!r}")
            if tid is FAILURE:
                c = failure_cost if cost_model == "paper" else T + failure_cost
            elif j == intended:
                c = T  # paper eq. costUnobserved, first case
            elif p == 0.0:
                c = 0.0  # dropped by the MDP; no d_obs needed
            else:
                if not math.isfinite(d_obs[j]):
                    raise InvalidModelError(f"{where}: no observed tile exists, d_obs({tid!r}) is undefined")
                extra = lam * d_obs[j]  # paper eq. costUnobserved, second case
                c = extra if cost_model == "paper" else T + recovery_time + extra
            succ.append(j)
            prob.append(p)
            cost.append(c)
        total = sum(prob)
        if abs(total - 1.0) > PROBABILITY_SUM_TOL:
            raise InvalidModelError(f"{where}: outcome probabilities sum to {total!r}, must be 1")
        k = key_of(s, a.tile_id, a.facet, a.intended_tile_id)
        meta[(s, k)] = ("blind", intended, T)
        choices.append(Choice(s, k, succ, prob, cost))

    # entry-conditioned versions replace the unknown-entry action in their entry state
    conditioned = {(a.tile_id, a.entry_facet, a.facet, a.intended_tile_id) for a in blind_actions
                   if a.entry_facet is not None}
    entries_of: dict = {}
    for t, j in entry_keys:
        entries_of.setdefault(t, []).append(j)
    for a in blind_actions:
        if a.entry_facet is not None:
            if a.tile_id == target_tile_id:
                continue   # the target is terminal: its actions are never taken (its pooled ones neither)
            if (a.tile_id, a.entry_facet) not in entry_state:
                raise InvalidModelError(f"tile {a.tile_id!r}, facet {a.facet!r}: an action entered through facet "
                                        f"{a.entry_facet!r} needs a blind tile that is not the target")
            add_blind(entry_state[(a.tile_id, a.entry_facet)], a)
            continue
        add_blind(tile_state(a.tile_id, f"tile {a.tile_id!r}, facet {a.facet!r}"), a)
        for j in entries_of.get(a.tile_id, ()):
            if (a.tile_id, j, a.facet, a.intended_tile_id) not in conditioned:
                add_blind(entry_state[(a.tile_id, j)], a)

    mdp = MDP.from_choices(S, choices)
    blind.setflags(write=False)
    d_obs.setflags(write=False)
    params = {
        "lam": lam,
        "cost_model": cost_model,
        "failure_cost": failure_cost,
        "recovery_time": recovery_time,
    }
    state_tiles = tuple(tile_ids) + tuple(t for t, _ in entry_keys) + (FAILURE,)
    state_entry = (None,) * N + tuple(j for _, j in entry_keys) + (None,)
    return TransitionSystem(
        mdp, state_of[target_tile_id], fail_state, state_tiles, blind, d_obs, meta, params, state_entry
    )


def _entry_keys(state_of: dict, blind: np.ndarray, target, deterministic_actions, blind_actions) -> list[tuple]:
    """The entry states ``(b, j)`` to create: every blind tile ``b`` (not the target) and facet ``j`` it is
    entered through by some action, or that an entry-conditioned action of ``b`` names; in tile order."""
    want = set()

    def note(tile_id, facet):   # a mover crosses its ``facet`` into ``tile_id``
        if tile_id is not FAILURE and tile_id in state_of and blind[state_of[tile_id]] and tile_id != target:
            want.add((tile_id, entry_facet_index(int(facet))))

    for a in deterministic_actions:
        note(a.successor_tile_id, a.facet)
    for a in blind_actions:
        if a.entry_facet is not None:
            j = a.entry_facet
            if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or j < 0:
                raise InvalidModelError(f"tile {a.tile_id!r}, facet {a.facet!r}: entry_facet {j!r} "
                                        "is not a facet index")
            if a.tile_id in state_of and a.tile_id != target:
                want.add((a.tile_id, int(j)))
        note(a.intended_tile_id, a.facet)
        for tid, k in a.outcome_facets.items():
            if tid in a.outcomes and tid != a.tile_id:
                note(tid, k)
    return sorted(want, key=lambda tj: (state_of[tj[0]], tj[1]))
