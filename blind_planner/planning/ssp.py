"""Undiscounted stochastic shortest path solver (paper §II-B and §IV-C, Bellman equation).

``J*(s) = min_a sum_s' P(s'|s,a) [c(s,a,s') + J*(s')]`` for ``s`` not a goal, ``J*(goal) = 0``.

Pipeline of :func:`solve_ssp`:

1. Graph analysis (no numerics): the set ``U`` of states that have a *proper* policy (one that
   reaches a goal almost surely) is the greatest fixed point of "drop every choice with a
   successor outside ``U``; keep the states that can still reach a goal" (almost-sure
   reachability, Prob1E). States outside ``U`` get value ``+inf`` and policy ``-1``; choices that
   may leave ``U`` are removed, so the iteration below never touches them.
2. Start point: if the restricted model has no cycle made only of zero-cost choices, every
   improper policy has infinite cost (paper §II-B assumption (ii)) and value iteration converges
   from any start: 0 (Jacobi) or the Dijkstra lower bound (Gauss-Seidel). Otherwise (assumption
   (ii) fails) it starts from the exact value of a proper policy, an upper bound, from which value
   iteration decreases to the optimum over proper policies (from below it would stop at the
   zero-cost loops' value).
3. Iteration until the sup-norm of the Bellman update ``|T J - J|`` is below ``tol``:
   ``"jacobi"`` plain synchronous value iteration (the paper's update); ``"gauss_seidel"``
   (default) in-place block sweeps on the self-loop-eliminated model, in the order of a Dijkstra
   pass from the goal, skipping blocks whose inputs have not moved; ``"policy_iteration"``
   Howard's policy iteration with sparse-LU evaluation, finished with sweeps to ``tol``.
   Note ``tol`` bounds the update, not the error: the error is up to ``tol`` times the expected
   number of steps of the slowest-mixing part of the model.
4. Greedy, deterministic policy extraction: the lowest choice index whose Q-value is within
   ``1e-12 * max(1, |min Q|)`` of the minimum; then a properness check, and a repair with
   near-optimal choices if ties let the greedy policy close a zero-cost cycle.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla

from blind_planner.errors import InvalidModelError, NoProperPolicyError, ShapeError
from blind_planner.planning.mdp import MDP

METHODS = ("gauss_seidel", "jacobi", "policy_iteration")
TIE_TOL = 1e-12
"""Relative tie tolerance of the greedy policy (lowest choice index wins among near-minimisers)."""


@dataclass(frozen=True)
class SSPSolution:
    """Result of :func:`solve_ssp`.

    ``values`` (S,) expected cost-to-go (``0`` at goals, ``+inf`` where no proper policy exists);
    ``policy`` (S,) chosen choice index (``-1`` at goals and at improper states); ``iterations``
    sweeps (Jacobi / Gauss-Seidel) or improvement steps plus final sweeps (policy iteration);
    ``residual`` sup-norm Bellman residual ``|T J - J|`` of the returned values over the proper
    non-goal states; ``improper_states`` sorted indices with no proper policy; ``solve_time_s``
    wall-clock time of the whole call (seconds).
    """

    values: np.ndarray
    policy: np.ndarray
    iterations: int
    residual: float
    improper_states: np.ndarray
    solve_time_s: float
    method: str = "gauss_seidel"
    converged: bool = True

    def require_proper(self, state: int) -> None:
        """Raise :class:`NoProperPolicyError` if ``state`` has no proper policy."""
        if not np.isfinite(self.values[state]):
            raise NoProperPolicyError(f"state {state} cannot reach the goal almost surely under any policy")


# ---------------------------------------------------------------------------------------------- graph helpers
def _reach(n: int, src: np.ndarray, dst: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States that can reach ``targets`` along edges ``src -> dst`` (positive probability).

    Returns (mask (n,), nxt (n,)) where ``nxt[s]`` is a neighbour of ``s`` one BFS layer closer to
    the targets (``-1`` for targets and unreached states).
    """
    tgt = np.flatnonzero(targets)
    rows = np.concatenate((dst, np.full(tgt.size, n, dtype=np.int64)))
    cols = np.concatenate((src, tgt))
    G = sp.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n + 1, n + 1))
    order, pred = csgraph.breadth_first_order(G, n, directed=True, return_predecessors=True)
    mask = np.zeros(n + 1, dtype=bool)
    mask[order] = True
    nxt = pred[:n].astype(np.int64)
    nxt[(nxt == n) | (nxt < 0)] = -1
    return mask[:n], nxt


def _edges(P: sp.csr_matrix, choices: np.ndarray, choice_state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(source state, successor) pairs of the given choices."""
    sub = P[choices]
    src = np.repeat(choice_state[choices], np.diff(sub.indptr))
    return src.astype(np.int64), sub.indices.astype(np.int64)


def proper_states(mdp: MDP, goal_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Almost-sure reachability fixed point (Prob1E).

    Returns (in_U (S,) bool: states with a proper policy, goals included; allowed (C,) bool:
    non-goal choices whose successors all lie in ``U``). Every non-goal state of ``U`` keeps at
    least one allowed choice.
    """
    S, P, cs = mdp.n_states, mdp.transition_matrix, mdp.choice_state
    pattern = sp.csr_matrix((np.ones(P.nnz), P.indices, P.indptr), shape=P.shape)
    in_u = np.ones(S, dtype=bool)
    while True:
        leaves = (pattern @ (~in_u).astype(float)) > 0
        allowed = in_u[cs] & ~goal_mask[cs] & ~leaves
        src, dst = _edges(P, np.flatnonzero(allowed), cs)
        reach, _ = _reach(S, src, dst, goal_mask)
        if np.array_equal(reach, in_u):
            return in_u, allowed
        in_u = reach


def _almost_sure(mdp: MDP, policy: np.ndarray, goal_mask: np.ndarray) -> np.ndarray:
    """States from which the stationary ``policy`` (choice per state, -1 none) reaches a goal a.s."""
    S = mdp.n_states
    has = (policy >= 0) & ~goal_mask
    states = np.flatnonzero(has)
    sub = mdp.transition_matrix[policy[states]]
    src = np.repeat(states, np.diff(sub.indptr)).astype(np.int64)
    dst = sub.indices.astype(np.int64)
    can, _ = _reach(S, src, dst, goal_mask)
    doomed, _ = _reach(S, src, dst, ~can)
    return ~doomed


# ---------------------------------------------------------------------------------------------- restricted model
class _Restricted:
    """The SSP restricted to proper non-goal states ("active") and their allowed choices."""

    def __init__(self, mdp: MDP, allowed: np.ndarray, active: np.ndarray):
        self.mdp = mdp
        self.choices = np.flatnonzero(allowed)  # grouped by state, ascending
        self.P = mdp.transition_matrix[self.choices]
        self.c = mdp.expected_cost[self.choices]
        cstate = mdp.choice_state[self.choices]
        self.active = active
        # every active state owns >= 1 allowed choice, so segment starts are strictly increasing
        self.seg = np.searchsorted(cstate, active).astype(np.int64)
        self.seg_of_choice = np.repeat(np.arange(active.size), np.diff(np.append(self.seg, self.choices.size)))

    def q(self, J: np.ndarray) -> np.ndarray:
        return self.c + self.P @ J

    def backup(self, J: np.ndarray) -> np.ndarray:
        """Bellman operator on the active states (paper §IV-C value iteration update)."""
        return np.minimum.reduceat(self.q(J), self.seg)

    def greedy(self, J: np.ndarray, tie_tol: float = TIE_TOL) -> tuple[np.ndarray, np.ndarray]:
        """(min Q per active state, lowest global choice index within tie tolerance)."""
        Q = self.q(J)
        qmin = np.minimum.reduceat(Q, self.seg)
        thr = qmin + tie_tol * np.maximum(1.0, np.abs(qmin))
        cand = np.where(Q <= thr[self.seg_of_choice], np.arange(Q.size), Q.size)
        first = np.minimum.reduceat(cand, self.seg)
        return qmin, self.choices[first]


def _repair(
    R: _Restricted, policy: np.ndarray, goal_mask: np.ndarray, near: np.ndarray | None
) -> tuple[np.ndarray, int]:
    """Make ``policy`` proper on the active states, changing only states where it is not.

    States that reach a goal a.s. keep their choice; every other active state takes the lowest
    candidate choice (``near``: mask over R's choices, None = all allowed) with a successor one BFS
    layer closer to that set. Falls back to all allowed choices if the candidates do not cover.
    Returns (new policy, number of states changed).
    """
    mdp = R.mdp
    S, cs = mdp.n_states, mdp.choice_state
    ok = _almost_sure(mdp, policy, goal_mask)
    fix = np.zeros(S, dtype=bool)
    fix[R.active] = ~ok[R.active]
    if not fix.any():
        return policy, 0
    policy = policy.copy()
    for cand_mask in (near, None):
        local = np.arange(R.choices.size) if cand_mask is None else np.flatnonzero(cand_mask)
        local = local[fix[cs[R.choices[local]]]]
        glob = R.choices[local]
        src, dst = _edges(mdp.transition_matrix, glob, cs)
        reach, nxt = _reach(S, src, dst, ok)
        if cand_mask is not None and not reach[fix].all():
            continue
        owner = np.repeat(glob, np.diff(mdp.transition_matrix[glob].indptr))
        hit = dst == nxt[src]
        best = np.full(S, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(best, src[hit], owner[hit])
        policy[fix] = best[fix]
        break
    n_changed = int(fix.sum())
    if not _almost_sure(mdp, policy, goal_mask)[R.active].all():  # pragma: no cover - defensive
        raise NoProperPolicyError("internal error: policy repair did not produce a proper policy")
    return policy, n_changed


def _evaluate(mdp: MDP, act: np.ndarray, policy: np.ndarray, J: np.ndarray) -> np.ndarray:
    """Exact cost of ``policy`` on the states ``act``: solve (I - P_pi) J = c_pi by sparse LU.

    ``act`` must be closed under the policy up to goals (the policy reaches a goal a.s. from it).
    LU is cheap on planar (grid-like) graphs and fills in badly on expander-like ones.
    """
    S = mdp.n_states
    pos = np.full(S, -1, dtype=np.int64)
    pos[act] = np.arange(act.size)
    Ppi = mdp.transition_matrix[policy[act]].tocoo()
    keep = pos[Ppi.col] >= 0  # goal successors contribute J = 0
    A = sp.identity(act.size, format="csr") - sp.csr_matrix(
        (Ppi.data[keep], (Ppi.row[keep], pos[Ppi.col[keep]])), shape=(act.size, act.size)
    )
    b = mdp.expected_cost[policy[act]]
    J = J.copy()
    J[act] = spla.spsolve(A.tocsc(), b)
    return J


def _zero_cost_cycle(R: _Restricted, goal_mask: np.ndarray) -> bool:
    """True if zero-cost allowed choices close a cycle among active states (improper policy of finite cost)."""
    zero = np.flatnonzero(R.c <= 0.0)
    if zero.size == 0:
        return False
    mdp = R.mdp
    src, dst = _edges(mdp.transition_matrix, R.choices[zero], mdp.choice_state)
    keep = ~goal_mask[dst]
    src, dst = src[keep], dst[keep]
    if np.any(src == dst):
        return True
    S = mdp.n_states
    G = sp.csr_matrix((np.ones(src.size), (src, dst)), shape=(S, S))
    _, labels = csgraph.connected_components(G, directed=True, connection="strong")
    return np.bincount(labels).max() > 1


def _eliminate_self_loops(R: _Restricted) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
    """Self-loop-free equivalent of the restricted model: (P (C' x S), cost (C',), owner state (C',)).

    A choice with self-loop probability ``q < 1`` is replaced by its distribution conditioned on
    leaving, with cost ``c / (1 - q)``; pure self-loops (``q = 1``) are dropped (never part of a
    proper policy). Same fixed point J*: for the minimising choice ``J = c + q J + r`` iff
    ``J = (c + r) / (1 - q)``, and for the others the inequality is preserved. This removes the
    slowest mode of value iteration (a cell that keeps bouncing off a wall).
    """
    mdp = R.mdp
    P = R.P.tocoo()
    owner = mdp.choice_state[R.choices]
    is_self = P.col == owner[P.row]
    q = np.bincount(P.row[is_self], weights=P.data[is_self], minlength=R.choices.size)
    keep_choice = q < 1.0 - 1e-12
    keep = ~is_self & keep_choice[P.row]
    new_row = np.cumsum(keep_choice) - 1
    Pe = sp.csr_matrix(
        (P.data[keep] / (1.0 - q[P.row[keep]]), (new_row[P.row[keep]], P.col[keep])),
        shape=(int(keep_choice.sum()), mdp.n_states),
    )
    return Pe, R.c[keep_choice] / (1.0 - q[keep_choice]), owner[keep_choice]


def _dijkstra_lower_bound(Pe: sp.csr_matrix, ce: np.ndarray, owner: np.ndarray, goal_mask: np.ndarray) -> np.ndarray:
    """d (S,): optimistic deterministic relaxation, d(s) = min over choices, successors of [c + d(s')].

    d = 0 at goals and d <= J* (J* >= T_opt J* >= ... >= d); one Dijkstra pass on the reversed
    graph successor -> state, parallel edges keeping their minimum weight.
    """
    S = Pe.shape[1]
    counts = np.diff(Pe.indptr)
    src = np.repeat(owner, counts)
    w = np.repeat(ce, counts)
    w = np.maximum(w, 1e-12 * max(float(ce.max(initial=0.0)), 1.0))  # zero-cost edges stay (tiny) edges
    key = Pe.indices.astype(np.int64) * S + src
    order = np.lexsort((w, key))
    key, w = key[order], w[order]
    first = np.ones(key.size, dtype=bool)
    first[1:] = key[1:] != key[:-1]
    G = sp.csr_matrix((w[first], (key[first] // S, key[first] % S)), shape=(S, S))
    return csgraph.dijkstra(G, directed=True, indices=np.flatnonzero(goal_mask), min_only=True)


def _sweep_blocks(
    Pe: sp.csr_matrix, ce: np.ndarray, owner: np.ndarray, active: np.ndarray, d: np.ndarray, min_block: int
) -> list:
    """Block Gauss-Seidel plan: active states by increasing d, in blocks of (nearly) equal d.

    A block is one vectorised Jacobi step that already sees the fresh values of earlier blocks;
    states whose d differ by less than the smallest choice cost cannot depend on each other in
    the deterministic relaxation, so they share a block (at least ``min_block`` states per block).
    Returns [(P rows, costs, segment starts, states)] per block.
    """
    perm = np.argsort(d[active], kind="stable")
    pos_c = ce[ce > 0]
    cmin = float(pos_c.min()) if pos_c.size else 1.0
    level = np.floor(d[active][perm] / cmin)
    bounds = [0]
    start_level = level[0] if level.size else 0.0
    for k in range(1, perm.size):
        if level[k] != start_level and k - bounds[-1] >= min_block:
            bounds.append(k)
            start_level = level[k]
    bounds.append(perm.size)
    # choices re-laid out in sweep order; block k owns the contiguous rows row_ptr[a]:row_ptr[b]
    seg_end = np.append(np.searchsorted(owner, active), owner.size)
    lens = seg_end[perm + 1] - seg_end[perm]
    row_ptr = np.concatenate(([0], np.cumsum(lens))).astype(np.int64)
    rows = np.repeat(seg_end[perm] - row_ptr[:-1], lens) + np.arange(row_ptr[-1])
    P_perm, c_perm = Pe[rows], ce[rows]
    blocks = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        r0, r1 = row_ptr[a], row_ptr[b]
        blocks.append((P_perm[r0:r1], c_perm[r0:r1], row_ptr[a:b] - r0, active[perm[a:b]]))
    return blocks


def _block_downstream(blocks: list, n_states: int) -> list[list[int]]:
    """For each block, the blocks that read its states (possibly itself)."""
    owner = np.full(n_states, -1, dtype=np.int64)
    for b, blk in enumerate(blocks):
        owner[blk[-1]] = b
    down: list[list[int]] = [[] for _ in blocks]
    for b, blk in enumerate(blocks):
        for up in np.unique(owner[blk[0].indices]):
            if up >= 0:
                down[int(up)].append(b)
    return down


# ---------------------------------------------------------------------------------------------- public API
def _goal_mask(mdp: MDP, goal_states: Sequence[int] | np.ndarray) -> np.ndarray:
    g = np.atleast_1d(np.asarray(goal_states))
    if g.ndim != 1 or g.size == 0:
        raise ShapeError(f"goal_states must be a non-empty 1-D list of state indices, got shape {g.shape}")
    if not np.issubdtype(g.dtype, np.integer) or np.any((g < 0) | (g >= mdp.n_states)):
        raise InvalidModelError(f"goal_states {g.tolist()} must be integers in 0..{mdp.n_states - 1}")
    mask = np.zeros(mdp.n_states, dtype=bool)
    mask[g] = True
    return mask


def solve_ssp(
    mdp: MDP,
    goal_states: Sequence[int] | np.ndarray,
    tol: float = 1e-9,
    max_iter: int = 200_000,
    method: str = "gauss_seidel",
    *,
    min_block: int = 32,
) -> SSPSolution:
    """Solve the undiscounted SSP (paper §IV-C) with the goal states absorbing at zero cost.

    ``tol``: stop when the sup-norm of a sweep's update is below it (same units as the costs).
    ``max_iter``: cap on sweeps (or policy-improvement steps); ``converged`` is False if hit.
    ``method``: ``"gauss_seidel"`` (default), ``"jacobi"`` (plain value iteration) or
    ``"policy_iteration"``. ``min_block``: smallest Gauss-Seidel block (trades Python overhead
    against sweep count). States with no proper policy are reported, never iterated on.
    """
    t0 = time.perf_counter()
    if method not in METHODS:
        raise InvalidModelError(f"method {method!r} is not one of {METHODS}")
    if not (tol > 0 and np.isfinite(tol)):
        raise InvalidModelError(f"tol must be positive and finite, got {tol!r}")
    goal = _goal_mask(mdp, goal_states)
    S = mdp.n_states
    in_u, allowed = proper_states(mdp, goal)
    active = np.flatnonzero(in_u & ~goal)
    improper = np.flatnonzero(~in_u)
    J = np.zeros(S)
    policy = np.full(S, -1, dtype=np.int64)
    iterations, converged = 0, True
    if active.size:
        R = _Restricted(mdp, allowed, active)
        if _zero_cost_cycle(R, goal):
            # assumption (ii) fails: start above J* (exact cost of a proper policy), iterate down
            J = _evaluate(mdp, active, _repair(R, policy, goal, None)[0], J)
            from_above = True
        else:
            from_above = False
        if method == "jacobi":

            def sweep() -> float:
                new = R.backup(J)
                delta = float(np.max(np.abs(new - J[active])))
                J[active] = new
                return delta

        else:
            Pe, ce, owner = _eliminate_self_loops(R)
            d = _dijkstra_lower_bound(Pe, ce, owner, goal)
            blocks = _sweep_blocks(Pe, ce, owner, active, d, min_block)
            if not from_above:
                J[active] = d[active]  # optimistic lower bound of J*: a far better start than 0

            down = _block_downstream(blocks, S)
            # acc[b] bounds |T J - J| on block b: 0 right after its update, then it grows by the
            # sup-norm change of every block it reads (T is non-expansive in the sup norm). A block
            # is recomputed only when acc[b] > tol / 2; the sweep's result is max(acc) <= tol.
            acc = [np.inf] * len(blocks)
            skip = 0.5 * tol

            def sweep() -> float:
                for b, (Pb, cb, seg, idx) in enumerate(blocks):
                    if acc[b] <= skip:
                        continue
                    new = np.minimum.reduceat(cb + Pb @ J, seg)
                    change = float(np.abs(new - J[idx]).max())
                    J[idx] = new
                    acc[b] = 0.0
                    if change > 0.0:
                        for b2 in down[b]:
                            acc[b2] += change
                return max(acc)

        if method == "policy_iteration":
            # Howard's policy iteration from the greedy policy of the Dijkstra bound, made proper.
            # A strict improvement of a proper policy stays proper (a closed class of the new
            # policy without strictly improved states would be closed under the old policy).
            start = policy.copy()
            start[active] = R.greedy(d)[1]
            pol = _repair(R, start, goal, None)[0]
            J[:] = _evaluate(mdp, active, pol, J)
            converged = False
            while iterations < max_iter:
                iterations += 1
                qmin, greedy = R.greedy(J)
                cur = mdp.expected_cost[pol[active]] + mdp.transition_matrix[pol[active]] @ J
                better = cur - qmin > 1e-10 * np.maximum(1.0, np.abs(J[active]))
                if not better.any():
                    converged = True
                    break
                pol = pol.copy()
                pol[active[better]] = greedy[better]
                J[:] = _evaluate(mdp, active, pol, J)
        # value-iteration sweeps to tol (for policy iteration: a polish, usually one or two sweeps)
        for _ in range(max_iter):
            iterations += 1
            if sweep() < tol:
                break
        else:
            converged = False
        qmin, greedy = R.greedy(J)
        residual = float(np.max(np.abs(qmin - J[active])))
        policy[active] = greedy
        near = R.q(J) <= (qmin + max(10 * tol, 1e-9) * np.maximum(1.0, np.abs(qmin)))[R.seg_of_choice]
        policy, _ = _repair(R, policy, goal, near)
    else:
        residual = 0.0
    J[improper] = np.inf
    J[goal] = 0.0
    for arr in (J, policy, improper):
        arr.setflags(write=False)
    return SSPSolution(
        values=J,
        policy=policy,
        iterations=iterations,
        residual=residual,
        improper_states=improper,
        solve_time_s=time.perf_counter() - t0,
        method=method,
        converged=converged,
    )


def policy_evaluation(
    mdp: MDP, policy: Sequence[int] | np.ndarray, goal_states: Sequence[int] | np.ndarray
) -> np.ndarray:
    """Exact expected cost-to-go (S,) of a stationary deterministic policy (sparse linear solve).

    ``policy[s]`` is a choice index owned by ``s`` or ``-1``. Goals cost 0; states from which the
    policy does not reach a goal almost surely get ``+inf``.
    """
    goal = _goal_mask(mdp, goal_states)
    S = mdp.n_states
    pol = np.asarray(policy)
    if pol.shape != (S,):
        raise ShapeError(f"policy must have shape ({S},), got {pol.shape}")
    pol = pol.astype(np.int64)
    use = (pol >= 0) & ~goal
    states = np.flatnonzero(use)
    owner = mdp.choice_state[np.minimum(pol[states], max(mdp.n_choices - 1, 0))] if mdp.n_choices else states - 1
    bad = states[(pol[states] >= mdp.n_choices) | (owner != states)]
    if bad.size:
        s = int(bad[0])
        raise InvalidModelError(f"policy[{s}] = {int(pol[s])} is not a choice of state {s}")
    pol = np.where(use, pol, -1)
    ok = _almost_sure(mdp, pol, goal)
    act = np.flatnonzero(ok & ~goal)
    J = np.zeros(S)
    if act.size:
        J = _evaluate(mdp, act, pol, J)
    J[~ok] = np.inf
    J[goal] = 0.0
    return J
