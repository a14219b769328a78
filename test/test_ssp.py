"""SSP solver (paper §II-B, §IV-C): hand-computed cases, brute force over policies, validation."""

import itertools

import numpy as np
import pytest

from blind_planner.errors import InvalidModelError, NoProperPolicyError, ShapeError
from blind_planner.planning.mdp import MDP, Choice
from blind_planner.planning.ssp import METHODS, policy_evaluation, solve_ssp
from blind_planner.tools.ssp_benchmark import grid_mdp, random_mdp


def ch(state, action, succ, prob, cost):
    return Choice(state, action, succ, prob, cost)


@pytest.mark.parametrize("method", METHODS)
def test_chain(method):
    # 3 -> 2 -> 1 -> 0 (goal), unit cost; each state also has an expensive jump straight to the goal
    choices = []
    for s in range(1, 4):
        choices.append(ch(s, "jump", [0], [1.0], 10.0))
        choices.append(ch(s, "step", [s - 1], [1.0], 1.0))
    mdp = MDP.from_choices(4, choices)
    sol = solve_ssp(mdp, [0], method=method)
    np.testing.assert_allclose(sol.values, [0, 1, 2, 3], atol=1e-9)
    assert sol.policy[0] == -1
    assert [mdp.actions[sol.policy[s]] for s in (1, 2, 3)] == ["step"] * 3
    assert sol.converged and sol.residual < 1e-9 and sol.improper_states.size == 0


@pytest.mark.parametrize("method", METHODS)
def test_two_routes(method):
    # state 1: "safe" deterministic cost 3 to the goal; "risky": goal w.p. 0.5 (cost 1) or state 2
    # w.p. 0.5 (cost 1), and state 2 reaches the goal at cost 2 -> risky = 1 + 0.5 * 2 = 2 < 3.
    choices = [
        ch(1, "safe", [0], [1.0], 3.0),
        ch(1, "risky", [0, 2], [0.5, 0.5], [1.0, 1.0]),
        ch(2, "go", [0], [1.0], 2.0),
    ]
    mdp = MDP.from_choices(3, choices)
    sol = solve_ssp(mdp, [0], method=method)
    np.testing.assert_allclose(sol.values, [0.0, 2.0, 2.0], atol=1e-9)
    assert mdp.actions[sol.policy[1]] == "risky"
    # raise the cost of the unlucky branch: risky = 0.5*1 + 0.5*(c + 2); c = 2.5 gives 2.75, c = 3.5 gives 3.25
    for c, expect in ((2.5, "risky"), (3.5, "safe")):
        choices[1] = ch(1, "risky", [0, 2], [0.5, 0.5], [1.0, c])
        sol = solve_ssp(MDP.from_choices(3, choices), [0], method=method)
        assert mdp.actions[sol.policy[1]] == expect
        assert sol.values[1] == pytest.approx(min(3.0, 0.5 + 0.5 * (c + 2)), abs=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_no_proper_policy(method):
    # 1: only a costly self-loop -> improper.  2: goal w.p. 0.9, trap 5 w.p. 0.1 -> improper.
    # 3: either via 2 (cost 1) or straight to the goal (cost 100) -> proper, value 100, must not use 2.
    # 4: into the improper state 1 or to 3 -> proper via 3.  5: no choice at all (trap).
    choices = [
        ch(1, "loop", [1], [1.0], 1.0),
        ch(2, "gamble", [0, 5], [0.9, 0.1], 1.0),
        ch(3, "via2", [2], [1.0], 1.0),
        ch(3, "direct", [0], [1.0], 100.0),
        ch(4, "to1", [1], [1.0], 0.5),
        ch(4, "to3", [3], [1.0], 1.0),
    ]
    mdp = MDP.from_choices(6, choices)
    sol = solve_ssp(mdp, [0], method=method)
    assert sol.improper_states.tolist() == [1, 2, 5]
    assert np.all(np.isinf(sol.values[[1, 2, 5]]))
    assert np.all(sol.policy[[0, 1, 2, 5]] == -1)
    assert sol.values[3] == pytest.approx(100.0) and mdp.actions[sol.policy[3]] == "direct"
    assert sol.values[4] == pytest.approx(101.0) and mdp.actions[sol.policy[4]] == "to3"
    with pytest.raises(NoProperPolicyError, match="state 2"):
        sol.require_proper(2)
    sol.require_proper(4)


@pytest.mark.parametrize("method", METHODS)
def test_self_loop_positive_cost(method):
    # "retry": goal w.p. 0.25 (cost 2), stay w.p. 0.75 (cost 1): J = (0.25*2 + 0.75*1) / 0.25 = 5.
    # "pay": goal at cost 6.  J = 5 with "retry"; with the pay cost 4.5, "pay" wins.
    for pay, value, action in ((6.0, 5.0, "retry"), (4.5, 4.5, "pay")):
        mdp = MDP.from_choices(2, [ch(1, "pay", [0], [1.0], pay), ch(1, "retry", [0, 1], [0.25, 0.75], [2.0, 1.0])])
        sol = solve_ssp(mdp, [0], method=method)
        assert sol.values[1] == pytest.approx(value, abs=1e-8)
        assert mdp.actions[sol.policy[1]] == action


@pytest.mark.parametrize("method", METHODS)
def test_zero_cost_cycles_are_not_taken(method):
    # 1: zero-cost self-loop or goal at cost 1. 2 <-> 3 zero-cost 2-cycle, 2 exits at 1, 3 exits at 2.
    # From 0, VI would keep the loops at value 0; the optimum over proper policies is 1 everywhere.
    choices = [
        ch(1, "loop", [1], [1.0], 0.0),
        ch(1, "exit", [0], [1.0], 1.0),
        ch(2, "to3", [3], [1.0], 0.0),
        ch(2, "exit", [0], [1.0], 1.0),
        ch(3, "to2", [2], [1.0], 0.0),
        ch(3, "exit", [0], [1.0], 2.0),
    ]
    mdp = MDP.from_choices(4, choices)
    sol = solve_ssp(mdp, [0], method=method)
    np.testing.assert_allclose(sol.values, [0, 1, 1, 1], atol=1e-9)
    pi = [mdp.actions[sol.policy[s]] for s in (1, 2, 3)]
    assert pi == ["exit", "exit", "to2"]
    np.testing.assert_allclose(policy_evaluation(mdp, sol.policy, [0]), sol.values, atol=1e-9)


def test_exact_ties_take_lowest_choice_index():
    # two identical routes and a duplicate action of equal cost: the lowest index must win
    choices = [ch(1, "b", [2], [1.0], 1.0), ch(1, "a", [3], [1.0], 1.0), ch(2, "x", [0], [1.0], 1.0)]
    choices += [ch(3, "y", [0], [1.0], 1.0)]
    mdp = MDP.from_choices(4, choices)
    for method in METHODS:
        sol = solve_ssp(mdp, [0], method=method)
        assert sol.policy[1] == mdp.choice_index(1, "b")
        assert sol.values[1] == 2.0


def test_goal_choices_are_ignored_and_multiple_goals():
    # a goal state with an expensive outgoing choice stays absorbing at value 0
    choices = [ch(0, "leave", [1], [1.0], 50.0), ch(1, "to0", [0], [1.0], 3.0), ch(1, "to2", [2], [1.0], 4.0)]
    sol = solve_ssp(MDP.from_choices(3, choices), [0, 2])
    np.testing.assert_allclose(sol.values, [0.0, 3.0, 0.0])
    assert sol.policy[0] == -1 and sol.policy[2] == -1


def brute_force(mdp, goal):
    """Minimum over all deterministic stationary policies of the exact policy cost (per state)."""
    S = mdp.n_states
    options = [list(mdp.choices_of(s)) or [-1] for s in range(S)]
    best = np.full(S, np.inf)
    for combo in itertools.product(*options):
        best = np.minimum(best, policy_evaluation(mdp, np.array(combo), goal))
    return best


@pytest.mark.parametrize("seed", range(25))
def test_random_small_vs_brute_force(seed):
    rng = np.random.default_rng(seed)
    S = 6
    choices = []
    for s in range(1, S):
        for a in range(rng.integers(0, 3)):
            k = rng.integers(1, 4)
            succ = rng.choice(S, size=k, replace=False)
            p = rng.random(k) + 0.1
            cost = rng.choice([0.0, 0.5, 1.0, 2.0], size=k)  # zero costs on purpose
            choices.append(ch(s, a, succ, p / p.sum(), cost))
    mdp = MDP.from_choices(S, choices)
    ref = brute_force(mdp, [0])
    for method in METHODS:
        sol = solve_ssp(mdp, [0], method=method)
        assert np.array_equal(np.isinf(sol.values), np.isinf(ref)), method
        fin = np.isfinite(ref)
        np.testing.assert_allclose(sol.values[fin], ref[fin], atol=1e-7)
        np.testing.assert_allclose(policy_evaluation(mdp, sol.policy, [0])[fin], ref[fin], atol=1e-7)


@pytest.mark.parametrize("gen,arg", [(random_mdp, 3000), (grid_mdp, 40)])
def test_methods_agree_and_are_reproducible(gen, arg):
    mdp, goal = gen(arg, 7)
    sols = {m: solve_ssp(mdp, goal, method=m) for m in METHODS}
    ref = sols["jacobi"]
    fin = np.isfinite(ref.values)
    assert ref.improper_states.size > 0  # the generators plant traps
    for m, s in sols.items():
        assert s.converged, m
        assert np.array_equal(s.improper_states, ref.improper_states)
        np.testing.assert_allclose(s.values[fin], ref.values[fin], atol=1e-6)
        np.testing.assert_allclose(policy_evaluation(mdp, s.policy, goal)[fin], ref.values[fin], atol=1e-6)
    again = solve_ssp(mdp, goal)
    assert np.array_equal(again.policy, sols["gauss_seidel"].policy)
    assert np.array_equal(again.values, sols["gauss_seidel"].values)


def test_gauss_seidel_needs_fewer_sweeps_on_a_grid():
    mdp, goal = grid_mdp(40, 3, hole_fraction=0.0)
    gs = solve_ssp(mdp, goal, method="gauss_seidel")
    vi = solve_ssp(mdp, goal, method="jacobi")
    assert gs.iterations * 2 < vi.iterations


def test_max_iter_reports_non_convergence():
    mdp, goal = grid_mdp(20, 0)
    sol = solve_ssp(mdp, goal, method="jacobi", max_iter=3)
    assert not sol.converged and sol.iterations == 3 and sol.residual > 1e-9


def test_policy_evaluation_hand_values_and_improper():
    choices = [ch(1, "retry", [0, 1], [0.5, 0.5], 1.0), ch(1, "stay", [1], [1.0], 0.0), ch(2, "to1", [1], [1.0], 3.0)]
    mdp = MDP.from_choices(3, choices)
    r, s, t = (mdp.choice_index(1, "retry"), mdp.choice_index(1, "stay"), mdp.choice_index(2, "to1"))
    np.testing.assert_allclose(policy_evaluation(mdp, [-1, r, t], [0]), [0.0, 2.0, 5.0])
    assert np.all(np.isinf(policy_evaluation(mdp, [-1, s, t], [0])[1:]))
    with pytest.raises(InvalidModelError, match=r"policy\[2\]"):
        policy_evaluation(mdp, [-1, r, r], [0])
    with pytest.raises(ShapeError):
        policy_evaluation(mdp, [-1, r], [0])


@pytest.mark.parametrize(
    "bad,match",
    [
        (ch(2, ("tile7", 3), [0, 1], [0.5, 0.6], 1.0), r"state 2, action \('tile7', 3\): probabilities sum"),
        (ch(2, "neg", [0], [1.0], -1.0), "state 2, action 'neg': cost negative"),
        (ch(2, "nan", [0], [1.0], float("nan")), "state 2, action 'nan': cost negative or not finite"),
        (ch(2, "inf", [0], [1.0], float("inf")), "cost negative or not finite"),
        (ch(2, "p", [0, 1], [1.5, -0.5], 1.0), "state 2, action 'p': probability negative"),
        (ch(2, "out", [9], [1.0], 1.0), "state 2, action 'out': successor outside"),
        (ch(7, "s", [0], [1.0], 1.0), "state 7 is outside"),
        (ch(1, "a", [0], [1.0], 1.0), "state 1, action 'a': duplicate action"),
    ],
)
def test_validation_names_state_and_action(bad, match):
    good = [ch(1, "a", [0], [1.0], 1.0), ch(2, "a", [1], [1.0], 1.0)]
    with pytest.raises(InvalidModelError, match=match):
        MDP.from_choices(3, good + [bad])


def test_mdp_layout_merges_duplicates_and_drops_zero_probabilities():
    mdp = MDP.from_choices(
        3,
        [
            ch(2, "late", [0], [1.0], 1.0),
            ch(1, "dup", [0, 2, 0, 1], [0.25, 0.5, 0.25, 0.0], [1.0, 2.0, 3.0, 5.0]),
        ],
    )
    # choices grouped by state: state 1's choice comes first
    assert mdp.actions == ("dup", "late") and mdp.choice_state.tolist() == [1, 2]
    assert mdp.state_ptr.tolist() == [0, 0, 1, 2]
    succ, prob, cost = mdp.successors(0)
    assert succ.tolist() == [0, 2] and prob.tolist() == [0.5, 0.5]
    assert cost.tolist() == [2.0, 2.0]  # (0.25*1 + 0.25*3) / 0.5
    assert mdp.expected_cost[0] == pytest.approx(0.5 * 2 + 0.5 * 2)
    assert mdp.transition_matrix.shape == (2, 3)
    assert mdp.choice_index(2, "late") == 1
    with pytest.raises(KeyError):
        mdp.choice_index(1, "late")
