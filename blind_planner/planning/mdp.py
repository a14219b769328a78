"""Compact sparse Markov decision process (paper §II-A, stochastic transition system).

States are ``0 .. S-1``. Every state owns a contiguous run of *choices* (state-action pairs); a
choice has an action label (any hashable, e.g. ``(tile_id, facet)``), successor states, transition
probabilities ``P(s'|s, a)`` and per-successor costs ``c(s, a, s')`` (paper §II-A). Everything is
stored as scipy.sparse CSR so that a Bellman backup is one mat-vec ``c + P @ J`` over all choices
followed by a segmented minimum (``np.minimum.reduceat``) over each state's run of choices.

Goal (terminal) states are not part of the model: the solver (:mod:`blind_planner.planning.ssp`) is told
which states are goals and treats them as absorbing with zero cost, ignoring any choices they have.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from blind_planner.errors import InvalidModelError, ShapeError

PROBABILITY_SUM_TOL = 1e-9
"""Allowed deviation of a choice's probability sum from one."""


@dataclass(frozen=True)
class Choice:
    """One state-action pair of an MDP, as given by the caller.

    ``costs`` is ``c(s, a, s')`` per successor (same length as ``successors``) or a scalar applied
    to every successor. Repeated successors are merged: probabilities add, and the merged cost is
    the probability-weighted mean (this keeps the expected immediate cost unchanged).
    """

    state: int
    action: Hashable
    successors: Sequence[int]
    probabilities: Sequence[float]
    costs: Sequence[float] | float


class MDP:
    """Immutable sparse MDP; build it with :meth:`from_choices` or :meth:`from_arrays`.

    Attributes (all read-only):
      * ``transition_matrix`` — CSR (C x S), row = choice, ``P[c, s'] = P(s'|s, a)``; only
        positive probabilities are stored (zero-probability successors are dropped).
      * ``cost_matrix`` — CSR (C x S) with the same sparsity pattern, ``c(s, a, s')``.
      * ``expected_cost`` — (C,) expected immediate cost ``sum_s' P c``.
      * ``choice_state`` — (C,) owning state of each choice, non-decreasing.
      * ``state_ptr`` — (S+1,) choices of state ``s`` are ``state_ptr[s]:state_ptr[s+1]``.
      * ``actions`` — tuple (C,) of action labels.
    """

    def __init__(
        self,
        n_states: int,
        transition_matrix: sp.csr_matrix,
        cost_matrix: sp.csr_matrix,
        choice_state: np.ndarray,
        actions: tuple,
    ):
        # Internal: use the classmethods, which validate. Arrays are made read-only here.
        self._n_states = int(n_states)
        self._P = transition_matrix
        self._Cm = cost_matrix
        self._choice_state = np.asarray(choice_state, dtype=np.int64)
        self._actions = actions
        self._state_ptr = np.concatenate(
            ([0], np.cumsum(np.bincount(self._choice_state, minlength=self._n_states)))
        ).astype(np.int64)
        self._expected = np.asarray(
            sp.csr_matrix((self._P.data * self._Cm.data, self._P.indices, self._P.indptr), shape=self._P.shape).sum(
                axis=1
            )
        ).ravel()
        for arr in (self._choice_state, self._state_ptr, self._expected):
            arr.setflags(write=False)
        self._index: dict | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_choices(cls, n_states: int, choices: Iterable[Choice]) -> MDP:
        """Build from a list of :class:`Choice`; choices are stably grouped by state."""
        choices = list(choices)
        states, actions, counts, succ, prob, cost = [], [], [], [], [], []
        for k, ch in enumerate(choices):
            s = np.atleast_1d(np.asarray(ch.successors))
            p = np.atleast_1d(np.asarray(ch.probabilities, dtype=float))
            c = np.asarray(ch.costs, dtype=float)
            c = np.full(s.shape, float(c)) if c.ndim == 0 else c
            if s.ndim != 1 or p.shape != s.shape or c.shape != s.shape:
                raise ShapeError(
                    f"choice {k} (state {ch.state}, action {ch.action!r}): successors {s.shape}, "
                    f"probabilities {p.shape} and costs {c.shape} must be equal 1-D shapes"
                )
            states.append(ch.state)
            actions.append(ch.action)
            counts.append(s.size)
            succ.append(s)
            prob.append(p)
            cost.append(c)
        ptr = np.concatenate(([0], np.cumsum(counts, dtype=np.int64))) if counts else np.zeros(1, np.int64)

        def cat(parts, dtype):
            return np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)

        return cls.from_arrays(
            n_states,
            np.asarray(states, dtype=np.int64),
            ptr,
            cat(succ, np.int64),
            cat(prob, float),
            cat(cost, float),
            actions=actions,
        )

    @classmethod
    def from_arrays(
        cls,
        n_states: int,
        choice_state: np.ndarray,
        succ_ptr: np.ndarray,
        successors: np.ndarray,
        probabilities: np.ndarray,
        costs: np.ndarray,
        actions: Sequence[Hashable] | None = None,
    ) -> MDP:
        """Vectorised constructor (use it for large models).

        ``choice_state`` (C,); successor entries of choice ``k`` are ``succ_ptr[k]:succ_ptr[k+1]``
        of ``successors``, ``probabilities`` and ``costs`` (E,). ``actions`` defaults to the index of
        the choice within its state (0, 1, ...). Choices are stably sorted by state.
        Raises :class:`InvalidModelError` naming the state and action at fault.
        """
        if isinstance(n_states, bool) or not isinstance(n_states, int | np.integer) or n_states < 1:
            raise InvalidModelError(f"n_states must be a positive integer, got {n_states!r}")
        S = int(n_states)
        cs = np.asarray(choice_state)
        ptr = np.asarray(succ_ptr)
        succ = np.asarray(successors)
        prob = np.asarray(probabilities, dtype=float)
        cost = np.asarray(costs, dtype=float)
        if cs.ndim != 1:
            raise ShapeError(f"choice_state must be 1-D, got shape {cs.shape}")
        C = cs.size
        if ptr.shape != (C + 1,):
            raise ShapeError(f"succ_ptr must have shape ({C + 1},), got {ptr.shape}")
        E = succ.size
        if succ.shape != (E,) or prob.shape != (E,) or cost.shape != (E,):
            raise ShapeError(
                f"successors {succ.shape}, probabilities {prob.shape}, costs {cost.shape} must all be ({E},)"
            )
        if C and (ptr[0] != 0 or ptr[-1] != E or np.any(np.diff(ptr) < 0)):
            raise ShapeError(f"succ_ptr must rise from 0 to {E} (number of successor entries)")
        if actions is not None and len(actions) != C:
            raise ShapeError(f"actions has length {len(actions)}, expected {C} (one per choice)")
        if (C and not np.issubdtype(cs.dtype, np.integer)) or (E and not np.issubdtype(succ.dtype, np.integer)):
            raise InvalidModelError(f"choice_state ({cs.dtype}) and successors ({succ.dtype}) must be integer arrays")
        cs = cs.astype(np.int64)
        succ = succ.astype(np.int64)

        def label(k: int) -> str:
            a = actions[k] if actions is not None else int(np.count_nonzero(cs[:k] == cs[k]))
            return f"state {int(cs[k])}, action {a!r}"

        bad = np.flatnonzero((cs < 0) | (cs >= S))
        if bad.size:
            k = int(bad[0])
            raise InvalidModelError(f"choice {k}: state {int(cs[k])} is outside 0..{S - 1}")
        counts = np.diff(ptr)
        entry_choice = np.repeat(np.arange(C, dtype=np.int64), counts)
        for mask, what in (
            ((succ < 0) | (succ >= S), f"successor outside 0..{S - 1}"),
            (~np.isfinite(prob) | (prob < 0), "probability negative or not finite"),
            (~np.isfinite(cost) | (cost < 0), "cost negative or not finite"),
        ):
            bad = np.flatnonzero(mask)
            if bad.size:
                e = int(bad[0])
                k = int(entry_choice[e])
                raise InvalidModelError(
                    f"{label(k)}: {what} (successor {int(succ[e])}, "
                    f"probability {float(prob[e])!r}, cost {float(cost[e])!r})"
                )
        sums = np.bincount(entry_choice, weights=prob, minlength=C)
        bad = np.flatnonzero(np.abs(sums - 1.0) > PROBABILITY_SUM_TOL)
        if bad.size:
            k = int(bad[0])
            raise InvalidModelError(
                f"{label(k)}: probabilities sum to {float(sums[k])!r}, must be 1 within {PROBABILITY_SUM_TOL}"
            )
        if actions is not None:
            seen: dict = {}
            for k in range(C):
                key = (int(cs[k]), actions[k])
                if key in seen:
                    raise InvalidModelError(f"{label(k)}: duplicate action (also choice {seen[key]})")
                seen[key] = k

        # Stable grouping by state, drop zero-probability entries, merge repeated successors.
        order = np.argsort(cs, kind="stable")
        new_pos = np.empty(C, dtype=np.int64)
        new_pos[order] = np.arange(C, dtype=np.int64)
        keep = prob > 0
        rows = new_pos[entry_choice[keep]]
        keys = rows * S + succ[keep]
        uk, inv = np.unique(keys, return_inverse=True)
        p = np.bincount(inv, weights=prob[keep], minlength=uk.size)
        pc = np.bincount(inv, weights=prob[keep] * cost[keep], minlength=uk.size)
        r = uk // S
        cols = (uk % S).astype(np.int64)
        indptr = np.concatenate(([0], np.cumsum(np.bincount(r, minlength=C)))).astype(np.int64)
        P = sp.csr_matrix((p, cols, indptr), shape=(C, S))
        Cm = sp.csr_matrix((pc / p, cols.copy(), indptr.copy()), shape=(C, S))
        if actions is None:
            sorted_cs = cs[order]
            starts = np.searchsorted(sorted_cs, sorted_cs)
            acts = tuple(int(i) for i in np.arange(C) - starts)
        else:
            acts = tuple(actions[int(k)] for k in order)
        return cls(S, P, Cm, cs[order], acts)

    # ------------------------------------------------------------------ accessors
    @property
    def n_states(self) -> int:
        return self._n_states

    @property
    def n_choices(self) -> int:
        return self._choice_state.size

    @property
    def transition_matrix(self) -> sp.csr_matrix:
        return self._P

    @property
    def cost_matrix(self) -> sp.csr_matrix:
        return self._Cm

    @property
    def expected_cost(self) -> np.ndarray:
        return self._expected

    @property
    def choice_state(self) -> np.ndarray:
        return self._choice_state

    @property
    def state_ptr(self) -> np.ndarray:
        return self._state_ptr

    @property
    def actions(self) -> tuple:
        return self._actions

    def choices_of(self, state: int) -> range:
        """Choice indices owned by ``state``."""
        return range(int(self._state_ptr[state]), int(self._state_ptr[state + 1]))

    def choice_index(self, state: int, action: Hashable) -> int:
        """Index of the choice of ``state`` labelled ``action``; KeyError if there is none."""
        if self._index is None:
            self._index = {(int(s), a): k for k, (s, a) in enumerate(zip(self._choice_state, self._actions))}
        return self._index[(int(state), action)]

    def successors(self, choice: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(successor states, probabilities, costs) of one choice, successors ascending."""
        a, b = self._P.indptr[choice], self._P.indptr[choice + 1]
        return self._P.indices[a:b].copy(), self._P.data[a:b].copy(), self._Cm.data[a:b].copy()

    def __repr__(self) -> str:
        return f"MDP(n_states={self.n_states}, n_choices={self.n_choices}, n_transitions={self._P.nnz})"
