"""SSP solver against stormpy 2.0 (independent reference): Rmin=? [F "goal"].

stormpy's default environment stops at a *relative* precision of 1e-6; the bridge in
blind_planner.tools.ssp_benchmark sets an absolute precision of 1e-10 (sound value iteration), so
values can be compared to 1e-6. Run with ``-s`` to see the solve times (ours vs stormpy).
"""


import numpy as np
import pytest

from blind_planner.planning.mdp import MDP, Choice
from blind_planner.planning.ssp import METHODS, policy_evaluation, solve_ssp
from blind_planner.tools.ssp_benchmark import grid_mdp, random_mdp, stormpy_solve

pytest.importorskip("stormpy")

ATOL = 1e-6


def restricted_to_policy(mdp: MDP, policy: np.ndarray) -> MDP:
    """The MDP keeping only the policy's choice in each state: stormpy then evaluates the policy."""
    keep = np.sort(policy[policy >= 0])
    P, Cm = mdp.transition_matrix[keep], mdp.cost_matrix[keep]
    return MDP.from_arrays(mdp.n_states, mdp.choice_state[keep], P.indptr, P.indices, P.data, Cm.data)


def check_against_stormpy(mdp, goal, *, method="gauss_seidel", exact_eval=True, transition_rewards=False):
    ours = solve_ssp(mdp, goal, method=method)
    ref, ref_policy, t_build, t_check = stormpy_solve(mdp, goal, transition_rewards=transition_rewards)
    assert np.array_equal(np.isinf(ours.values), np.isinf(ref)), "different sets of states without a proper policy"
    fin = np.isfinite(ref)
    np.testing.assert_allclose(ours.values[fin], ref[fin], atol=ATOL, rtol=0)
    if exact_eval:  # our exact evaluation of our policy equals the optimum
        np.testing.assert_allclose(policy_evaluation(mdp, ours.policy, goal)[fin], ref[fin], atol=ATOL, rtol=0)
    else:  # stormpy evaluates our policy (the MDP restricted to our choices)
        val, *_ = stormpy_solve(restricted_to_policy(mdp, np.asarray(ours.policy)), goal)
        np.testing.assert_allclose(val[fin], ref[fin], atol=ATOL, rtol=0)
    if exact_eval and mdp.n_states <= 1000:
        # sanity of the bridge: where stormpy's scheduler is proper it is optimal under our evaluation.
        # (With zero-cost cycles stormpy's Rmin scheduler may sit in a zero-cost loop: values right,
        # scheduler improper. Ours is proper everywhere, checked above.)
        storm_eval = policy_evaluation(mdp, ref_policy, goal)
        ok = np.isfinite(storm_eval) & fin
        np.testing.assert_allclose(storm_eval[ok], ref[ok], atol=ATOL, rtol=0)
        if np.all(mdp.expected_cost > 0):
            assert ok.sum() == fin.sum()
    print(
        f"\n  S={mdp.n_states:>6} C={mdp.n_choices:>6} {method:>16}: ours {ours.solve_time_s:.3f} s, "
        f"stormpy check {t_check:.3f} s (+build {t_build:.3f} s), ratio ours/stormpy {ours.solve_time_s / t_check:.2f}"
    )
    return ours


def test_transition_rewards_and_zero_cost_cycles():
    # per-successor costs differ, so transition rewards matter; plus a zero-cost 2-cycle and a trap
    choices = [
        Choice(1, "a", [0, 2], [0.3, 0.7], [5.0, 1.0]),
        Choice(1, "b", [3], [1.0], 0.0),
        Choice(2, "a", [0, 1], [0.6, 0.4], [2.0, 0.5]),
        Choice(3, "a", [1], [1.0], 0.0),
        Choice(3, "b", [0], [1.0], 4.0),
        Choice(4, "a", [0, 5], [0.5, 0.5], 1.0),
    ]
    mdp = MDP.from_choices(6, choices)
    for method in METHODS:
        ours = check_against_stormpy(mdp, [0], method=method, transition_rewards=True)
    assert ours.improper_states.tolist() == [4, 5]


@pytest.mark.parametrize("n", [100, 1000, 10000])
@pytest.mark.parametrize("zero_cost_fraction", [0.0, 0.2])
def test_random_mdps(n, zero_cost_fraction):
    mdp, goal = random_mdp(n, seed=n + 1, zero_cost_fraction=zero_cost_fraction)
    # policy iteration's sparse LU fills in badly on these expander-like graphs: keep it to small n
    for method in METHODS if n <= 1000 else ("gauss_seidel", "jacobi"):
        check_against_stormpy(mdp, goal, method=method)


def test_random_mdp_100k():
    mdp, goal = random_mdp(100_000, seed=11)
    ours = check_against_stormpy(mdp, goal, exact_eval=False)   # speed: tools.ssp_benchmark, not a test
    assert ours.improper_states.size > 0


@pytest.mark.parametrize("side", [10, 30, 100])
def test_grid_mdps(side):
    mdp, goal = grid_mdp(side, seed=side)
    for method in METHODS:
        check_against_stormpy(mdp, goal, method=method)


@pytest.mark.slow
def test_grid_mdp_100k():
    mdp, goal = grid_mdp(316, seed=5)
    for method in METHODS:  # sparse LU is cheap on planar graphs: exact evaluation of our policy
        check_against_stormpy(mdp, goal, method=method)


@pytest.mark.parametrize("family", ["random", "grid"])
def test_benchmark_instances(family):
    # the seed-0 instances of the ssp_stormpy benchmark (tools/bench.py) at its smallest size, 10^3 states
    mdp, goal = random_mdp(1000, 0) if family == "random" else grid_mdp(32, 0)
    check_against_stormpy(mdp, goal)
