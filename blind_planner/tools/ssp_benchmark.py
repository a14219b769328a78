"""SSP solver benchmark: our solver (each method) against stormpy on random and grid MDPs.

Also provides the seeded MDP generators and the stormpy bridge used by ``test/test_ssp_stormpy.py``.
stormpy is imported lazily, so the generators work without it.

Usage: ``python -m blind_planner.tools.ssp_benchmark [--sizes 1000 10000 100000] [--seed 0]``
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

from blind_planner.planning.mdp import MDP
from blind_planner.planning.ssp import METHODS, solve_ssp


# ---------------------------------------------------------------------------------------------- generators
def random_mdp(
    n_states: int,
    seed: int,
    *,
    max_choices: int = 4,
    max_successors: int = 3,
    span: int = 50,
    jump_probability: float = 0.1,
    trap_fraction: float = 0.01,
    zero_cost_fraction: float = 0.0,
) -> tuple[MDP, np.ndarray]:
    """Random sparse MDP with goal state 0; returns (mdp, goal_states).

    Successors are local (index within ``span``) so that the graph has long chains, except that
    each successor entry is a uniformly random state with probability ``jump_probability``
    (long jumps make the graph expander-like: hard for sparse LU, easy for value iteration).
    ``trap_fraction`` of the states have no choice (so some states have no proper policy);
    ``zero_cost_fraction`` of the choices cost 0 (zero-cost cycles). Costs are uniform in
    [0.1, 2) per successor.
    """
    rng = np.random.default_rng(seed)
    S = int(n_states)
    n_ch = rng.integers(1, max_choices + 1, size=S)
    trap = rng.random(S) < trap_fraction
    trap[0] = True  # the goal's choices are irrelevant; give it none
    n_ch[trap] = 0
    cs = np.repeat(np.arange(S), n_ch)
    C = cs.size
    n_succ = rng.integers(1, max_successors + 1, size=C)
    ptr = np.concatenate(([0], np.cumsum(n_succ)))
    E = int(ptr[-1])
    owner = np.repeat(cs, n_succ)
    succ = owner + rng.integers(-span, span + 1, size=E)
    jump = rng.random(E) < jump_probability
    succ[jump] = rng.integers(0, S, size=int(jump.sum()))
    succ = np.clip(succ, 0, S - 1)
    w = rng.random(E) + 0.05
    sums = np.add.reduceat(w, ptr[:-1])
    prob = w / np.repeat(sums, n_succ)
    cost = rng.uniform(0.1, 2.0, size=E)
    zero = np.repeat(rng.random(C) < zero_cost_fraction, n_succ)
    cost[zero] = 0.0
    return MDP.from_arrays(S, cs, ptr, succ, prob, cost), np.array([0])


def grid_mdp(
    side: int,
    seed: int,
    *,
    slip: float = 0.1,
    obstacle_fraction: float = 0.1,
    hole_fraction: float = 0.01,
) -> tuple[MDP, np.ndarray]:
    """Grid world ``side x side`` with the goal in the corner (0, 0); returns (mdp, goal_states).

    Each free cell has four moves (+-x, +-y): the intended neighbour with probability ``1 - slip``,
    each lateral neighbour with ``slip / 2``; a move into the border or an obstacle stays in place.
    Holes are absorbing cells with no choice (improper traps). Cost per move: a per-cell time in
    [1, 3) paid on every outcome. State index = row * side + col.
    """
    rng = np.random.default_rng(seed)
    S = side * side
    r, c = np.divmod(np.arange(S), side)
    obstacle = rng.random(S) < obstacle_fraction
    hole = (rng.random(S) < hole_fraction) & ~obstacle
    obstacle[0] = hole[0] = False
    free = ~obstacle & ~hole
    free[0] = False  # goal: no choices
    cell_cost = rng.uniform(1.0, 3.0, size=S)
    dirs = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])
    states = np.flatnonzero(free)

    def target(rr, cc, d):
        nr, nc = rr + dirs[d, 0], cc + dirs[d, 1]
        inside = (nr >= 0) & (nr < side) & (nc >= 0) & (nc < side)
        idx = np.where(inside, nr * side + nc, 0)
        blocked = ~inside | obstacle[idx]
        return np.where(blocked, rr * side + cc, idx)

    rs, cs_ = r[states], c[states]
    succ_cols, prob_cols = [], []
    for d in range(4):
        lat = (2, 3) if d < 2 else (0, 1)
        succ_cols.append(np.stack([target(rs, cs_, d), target(rs, cs_, lat[0]), target(rs, cs_, lat[1])], axis=1))
        prob_cols.append(np.tile([1.0 - slip, slip / 2, slip / 2], (states.size, 1)))
    succ = np.stack(succ_cols, axis=1).reshape(-1)  # state-major, then direction, then outcome
    prob = np.stack(prob_cols, axis=1).reshape(-1)
    choice_state = np.repeat(states, 4)
    ptr = np.arange(0, 3 * choice_state.size + 1, 3)
    cost = np.repeat(cell_cost[choice_state], 3)
    return MDP.from_arrays(S, choice_state, ptr, succ, prob, cost), np.array([0])


# ---------------------------------------------------------------------------------------------- stormpy bridge
def to_stormpy(mdp: MDP, goal_states: Sequence[int], *, transition_rewards: bool = False):
    """Same MDP as a stormpy SparseMdp with label "goal" and reward model "cost".

    Goal states and states without a choice get one zero-cost self-loop (stormpy needs a choice in
    every state). Rewards are state-action (expected cost) or, with ``transition_rewards``, the
    per-successor matrix c(s, a, s'). Returns (model, row_choice, group_start): ``row_choice[row]``
    is our choice index of each stormpy row (-1 for the added self-loops), ``group_start[s]`` the
    first row of state ``s``.
    """
    from stormpy import datastructures as ds
    from stormpy import models

    S = mdp.n_states
    goal = np.zeros(S, dtype=bool)
    goal[np.asarray(goal_states)] = True
    n_own = np.diff(mdp.state_ptr)
    n_own[goal] = 0
    n_rows = np.where(n_own > 0, n_own, 1)
    group_start = np.concatenate(([0], np.cumsum(n_rows)[:-1]))
    row_choice = np.full(int(n_rows.sum()), -1, dtype=np.int64)
    keep_choice = ~goal[mdp.choice_state]
    ch = np.flatnonzero(keep_choice)
    local = ch - mdp.state_ptr[mdp.choice_state[ch]]
    row_of = group_start[mdp.choice_state[ch]] + local
    row_choice[row_of] = ch
    P, Cm = mdp.transition_matrix, mdp.cost_matrix
    rows, cols, vals, rew = [], [], [], []
    sub = P[ch]
    cnt = np.diff(sub.indptr)
    rows.append(np.repeat(row_of, cnt))
    cols.append(sub.indices)
    vals.append(sub.data)
    rew.append(Cm[ch].data)
    loops = np.flatnonzero(n_own == 0)
    rows.append(group_start[loops])
    cols.append(loops)
    vals.append(np.ones(loops.size))
    rew.append(np.zeros(loops.size))
    rows, cols, vals, rew = (np.concatenate(x) for x in (rows, cols, vals, rew))
    order = np.lexsort((cols, rows))
    rows, cols, vals, rew = rows[order], cols[order], vals[order], rew[order]
    n_r = row_choice.size

    def build(values):
        b = ds.SparseMatrixBuilder[float](
            rows=n_r,
            columns=S,
            entries=rows.size,
            force_dimensions=True,
            has_custom_row_grouping=True,
            row_groups=S,
        )
        b.add_next_values(rows.tolist(), cols.tolist(), values.tolist(), group_start.tolist())
        return b.build()

    matrix = build(vals)
    labeling = models.StateLabeling(S)
    labeling.add_label("goal")
    for g in np.flatnonzero(goal):
        labeling.add_label_to_state("goal", int(g))
    if transition_rewards:
        reward = models.SparseRewardModel[float](optional_transition_reward_matrix=build(rew))
    else:
        sa = np.zeros(n_r)
        sa[row_of] = mdp.expected_cost[ch]
        reward = models.SparseRewardModel[float](optional_state_action_reward_vector=sa.tolist())
    components = models.SparseModelComponents[float](
        transition_matrix=matrix, state_labeling=labeling, reward_models={"cost": reward}
    )
    return models.SparseMdp[float](components), row_choice, group_start


def stormpy_environment(precision: float = 1e-10, method: str = "sound"):
    """Storm environment tight enough for 1e-6 agreement.

    Storm's default (sound) environment stops at a *relative* precision of 1e-6, too loose for an
    absolute 1e-6 comparison on values of order 10^2..10^3; we set an absolute precision.
    ``method``: "sound" (sound value iteration via the default topological solver), or one of
    "policy_iteration", "value_iteration", "interval_iteration".
    """
    import stormpy
    from stormpy import environments as envs

    env = envs.sound() if method == "sound" else envs.Environment()
    mm = env.solver().min_max()
    if method != "sound":
        mm.method = getattr(envs.MinMaxMethod, method.upper())
    num, den = float(precision).as_integer_ratio()
    mm.precision = stormpy.Rational(f"{num}/{den}")
    mm.relative_termination_criterion = False
    return env


def stormpy_solve(
    mdp: MDP,
    goal_states: Sequence[int],
    *,
    precision: float = 1e-10,
    method: str = "sound",
    transition_rewards: bool = False,
):
    """Rmin=? [F "goal"] in stormpy; returns (values (S,), policy (S,) our choice index, build_s, check_s)."""
    import stormpy

    t0 = time.perf_counter()
    model, row_choice, group_start = to_stormpy(mdp, goal_states, transition_rewards=transition_rewards)
    t1 = time.perf_counter()
    prop = stormpy.parse_properties('Rmin=? [F "goal"]')[0]
    result = stormpy.model_checking(
        model, prop, extract_scheduler=True, environment=stormpy_environment(precision, method)
    )
    t2 = time.perf_counter()
    values = np.asarray(result.get_value_vector(), dtype=float)
    sched = result.get_scheduler()
    S = mdp.n_states
    policy = np.full(S, -1, dtype=np.int64)
    for s in range(S):
        if np.isfinite(values[s]):
            policy[s] = row_choice[group_start[s] + sched.get_choice(s).get_deterministic_choice()]
    return values, policy, t1 - t0, t2 - t1


# ---------------------------------------------------------------------------------------------- CLI
def _bench(name: str, mdp: MDP, goals: np.ndarray, methods: Sequence[str], with_storm: bool) -> None:
    res = {}
    for m in methods:
        sol = solve_ssp(mdp, goals, method=m)
        res[m] = sol
        print(
            f"{name:>22} S={mdp.n_states:>7} C={mdp.n_choices:>7} {m:>16}: {sol.solve_time_s:8.3f} s "
            f"{sol.iterations:>6} it  residual {sol.residual:.1e}  improper {sol.improper_states.size}"
        )
    if with_storm:
        vals, _, tb, tc = stormpy_solve(mdp, goals)
        ref = next(iter(res.values())).values
        fin = np.isfinite(vals)
        err = float(np.max(np.abs(vals[fin] - ref[fin]))) if fin.any() else 0.0
        best = min(r.solve_time_s for r in res.values())
        print(
            f"{name:>22} S={mdp.n_states:>7} {'stormpy (sound)':>16}: {tc:8.3f} s check (+{tb:.3f} s build)  "
            f"max |diff| {err:.1e}  ours/storm {best / tc:.2f}"
        )


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--no-stormpy", action="store_true")
    a = ap.parse_args(argv)
    for n in a.sizes:
        mdp, goals = random_mdp(n, a.seed)
        # sparse LU (policy iteration) fills in badly on the expander-like random graphs: small n only
        methods = [m for m in a.methods if m != "policy_iteration" or n <= 5000]
        _bench("random", mdp, goals, methods, not a.no_stormpy)
        side = int(round(np.sqrt(n)))
        mdp, goals = grid_mdp(side, a.seed)
        _bench(f"grid {side}x{side}", mdp, goals, a.methods, not a.no_stormpy)


if __name__ == "__main__":
    main()
