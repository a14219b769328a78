"""Stochastic transition system over tiles (paper §IV-B, eq. costUnobserved; docs/ARCHITECTURE.md §9.7)."""

import numpy as np
import pytest

from blind_planner.errors import InvalidModelError, ShapeError
from blind_planner.planning.ssp import policy_evaluation
from blind_planner.planning.transition_system import (
    FAILURE,
    BlindAction,
    DeterministicAction,
    TileNode,
    build_transition_system,
)

# Layout (centres in metres): start S, blind B, target G, safe detour O, blind D far from sight.
#   S (0,0) obs   B (1,0) blind   G (2,0) obs   O (1,-1) obs   D (0,3) blind
# d_obs(D) = 3 (nearest observed centre is S; G is sqrt(13), O is sqrt(17) away), d_obs(B) = 1.
TILES = [
    TileNode("S", np.array([0.0, 0.0]), False),
    TileNode("B", np.array([1.0, 0.0]), True),
    TileNode("G", np.array([2.0, 0.0]), False),
    TileNode("O", np.array([1.0, -1.0]), False),
    TileNode("D", np.array([0.0, 3.0]), True),
]
C1, T, P_UNINTENDED, T2, SAFE = 1.0, 1.0, 0.2, 2.0, 5.0  # S->B, B's time bound, p, D's bound, S->O->G
DET = [
    DeterministicAction("S", 1, "B", C1, "certified"),  # risky: into the blind tile
    DeterministicAction("S", 3, "O", SAFE / 2, "uncertain"),  # safe detour
    DeterministicAction("O", 1, "G", SAFE / 2),
]


def blind_actions(p=P_UNINTENDED, failure=0.0):
    return [
        BlindAction("B", 1, "G", T, {"G": 1.0 - p - failure, "D": p, **({FAILURE: failure} if failure else {})}),
        BlindAction("D", 1, "G", T2, {"G": 1.0}),
    ]


def first_action(lam, cost_model, **kw):
    ts = build_transition_system(
        TILES,
        DET,
        blind_actions(**{k: kw.pop(k) for k in ("failure",) if k in kw}),
        "G",
        lam=lam,
        cost_model=cost_model,
        **kw,
    )
    sol = ts.solve()
    return ts.action_of(sol, "S"), sol.values[ts.state_of["S"]], ts


def test_d_obs():
    ts = build_transition_system(TILES, DET, blind_actions(), "G", lam=1.0)
    assert ts.d_obs[ts.state_of["D"]] == pytest.approx(3.0)
    assert ts.d_obs[ts.state_of["B"]] == pytest.approx(1.0)
    assert ts.d_obs[ts.state_of["S"]] == 0.0 and ts.d_obs[ts.state_of["G"]] == 0.0


def test_d_obs_three_dimensions_brute_force():
    rng = np.random.default_rng(4)
    centers = rng.uniform(-5, 5, size=(40, 3))
    blind = rng.random(40) < 0.5
    tiles = [TileNode(i, centers[i], bool(blind[i])) for i in range(40)]
    ts = build_transition_system(tiles, [], [], 0, lam=1.0)
    obs = centers[~blind]
    for i in range(40):
        expect = 0.0 if not blind[i] else np.min(np.linalg.norm(obs - centers[i], axis=1))
        assert ts.d_obs[i] == pytest.approx(expect)


@pytest.mark.parametrize(
    "cost_model,lam_star",
    [
        # paper: risky = C1 + (1-p) T + p (lam d + T2) = 2.2 + 0.6 lam; safe = 5 -> lam* = 2.8 / 0.6
        ("paper", (SAFE - C1 - (1 - P_UNINTENDED) * T - P_UNINTENDED * T2) / (P_UNINTENDED * 3.0)),
        # recovery (recovery_time 0.5): risky = C1 + (1-p) T + p (T + 0.5 + 3 lam + T2) = 2.5 + 0.6 lam -> 2.5 / 0.6
        ("recovery", (SAFE - C1 - T - P_UNINTENDED * (0.5 + T2)) / (P_UNINTENDED * 3.0)),
    ],
)
def test_lambda_switches_route_at_hand_computed_value(cost_model, lam_star):
    assert lam_star == pytest.approx(14 / 3 if cost_model == "paper" else 25 / 6)
    below, v_below, _ = first_action(lam_star * (1 - 1e-6), cost_model, recovery_time=0.5)
    above, v_above, _ = first_action(lam_star * (1 + 1e-6), cost_model, recovery_time=0.5)
    assert below == ("S", 1, "B")  # risky route through the blind tile
    assert above == ("S", 3, "O")  # safe detour
    assert v_below < SAFE and v_above == pytest.approx(SAFE)
    # small and large lambda, as in the case study (lambda 1 vs 300)
    assert first_action(1.0, cost_model, recovery_time=0.5)[0] == ("S", 1, "B")
    assert first_action(300.0, cost_model, recovery_time=0.5)[0] == ("S", 3, "O")
    # the value of the risky route is linear in lambda with slope p * d_obs(D) = 0.6
    lam = 0.5 * lam_star
    _, v, _ = first_action(lam, cost_model, recovery_time=0.5)
    assert v == pytest.approx(SAFE - 0.6 * (lam_star - lam))


def test_failure_outcome_is_priced_and_probabilities_sum_to_one():
    # B: G 0.75, D 0.2, FAILURE 0.05. paper: risky = 1 + 0.75 + 0.2 (3 lam + 2) + 0.05 F; F = 10 -> 2.65 + 0.6 lam
    ts = build_transition_system(
        TILES, DET, blind_actions(failure=0.05), "G", lam=1.0, cost_model="paper", failure_cost=10.0
    )
    P = ts.mdp.transition_matrix
    np.testing.assert_allclose(np.asarray(P.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    c = ts.mdp.choice_index(ts.state_of["B"], ("B", 1, "G"))
    succ, prob, cost = ts.mdp.successors(c)
    out = dict(zip(succ.tolist(), zip(prob.tolist(), cost.tolist())))
    assert out[ts.failure_state] == pytest.approx((0.05, 10.0))
    assert out[ts.state_of["G"]] == pytest.approx((0.75, T))
    assert out[ts.state_of["D"]] == pytest.approx((0.2, 3.0))
    assert ts.tile_ids[ts.failure_state] is FAILURE
    sol = ts.solve()
    assert ts.failure_state not in sol.improper_states and sol.values[ts.failure_state] == 0.0
    assert sol.values[ts.state_of["B"]] == pytest.approx(0.75 * 1 + 0.2 * (3 + 2) + 0.05 * 10)
    for lam, expect in ((2.35 / 0.6 * (1 - 1e-6), ("S", 1, "B")), (2.35 / 0.6 * (1 + 1e-6), ("S", 3, "O"))):
        ts = build_transition_system(
            TILES, DET, blind_actions(failure=0.05), "G", lam=lam, cost_model="paper", failure_cost=10.0
        )
        assert ts.action_of(ts.solve(), "S") == expect
    # recovery model: FAILURE costs T + failure_cost
    ts = build_transition_system(TILES, DET, blind_actions(failure=0.05), "G", lam=1.0, failure_cost=10.0)
    _, prob, cost = ts.mdp.successors(ts.mdp.choice_index(ts.state_of["B"], ("B", 1, "G")))
    assert cost[-1] == pytest.approx(T + 10.0)
    # the probability of reaching the target (not FAILURE) from B is 1 - 0.05
    p_goal = ts.success_probability(ts.solve())
    assert p_goal[ts.state_of["B"]] == pytest.approx(0.95)
    assert p_goal[ts.state_of["O"]] == pytest.approx(1.0)


def test_paper_cost_flaw_and_recovery_fix():
    # an unintended exit of B into the observed tile O: paper cost 0 < T; recovery cost >= T
    acts = [BlindAction("B", 1, "G", 4.0, {"G": 0.6, "O": 0.4})]
    for model, expect in (("paper", 0.0), ("recovery", 4.0 + 0.25 + 0.0)):
        ts = build_transition_system(TILES, DET, acts, "G", lam=7.0, cost_model=model, recovery_time=0.25)
        succ, _, cost = ts.mdp.successors(ts.mdp.choice_index(ts.state_of["B"], ("B", 1, "G")))
        assert dict(zip(succ.tolist(), cost.tolist()))[ts.state_of["O"]] == pytest.approx(expect)
        assert dict(zip(succ.tolist(), cost.tolist()))[ts.state_of["G"]] == pytest.approx(4.0)


def chain_system():
    # observed A -> blind B1 -> blind B2 -> observed C -> target G; B1 also may slip to B3 (blind)
    layout = {"A": (0, 0, False), "B1": (1, 0, True), "B2": (2, 0, True), "B3": (1, 1, True), "C": (3, 0, False)}
    layout["G"] = (4, 0, False)
    tiles = [TileNode(t, np.array([x, y], dtype=float), b) for t, (x, y, b) in layout.items()]
    det = [DeterministicAction("A", 1, "B1", 1.0), DeterministicAction("C", 1, "G", 1.0)]
    blind = [
        BlindAction("B1", 1, "B2", 1.0, {"B2": 0.9, "B3": 0.1}),
        BlindAction("B2", 1, "C", 1.0, {"C": 1.0}),
        BlindAction("B3", 2, "B2", 1.0, {"B2": 1.0}),
        BlindAction("B2", 0, "B1", 1.0, {"B1": 1.0}),  # backwards, used to build a cycle
    ]
    return build_transition_system(tiles, det, blind, "G", lam=1.0)


def test_nominal_blind_sequence():
    ts = chain_system()
    sol = ts.solve()
    seq = ts.nominal_blind_sequence(sol, "A")
    assert seq.stop_reason == "observed" and seq.ok
    assert seq.tiles == ("A", "B1", "B2", "C") and seq.facets == (1, 1, 1)
    assert seq.blind_tiles == ("B1", "B2")
    assert [ts.mdp.actions[c] for c in seq.choices] == [("A", 1, "B1"), ("B1", 1, "B2"), ("B2", 1, "C")]
    # from C the first successor is the target
    seq = ts.nominal_blind_sequence(sol, "C")
    assert seq.tiles == ("C", "G") and seq.stop_reason == "goal" and seq.blind_tiles == ()
    assert ts.nominal_blind_sequence(sol, "G").tiles == ("G",)
    # length cap
    capped = ts.nominal_blind_sequence(sol, "A", max_length=2)
    assert capped.stop_reason == "max_length" and capped.tiles == ("A", "B1", "B2") and not capped.ok


def test_nominal_blind_sequence_detects_cycles_and_missing_actions():
    ts = chain_system()
    pol = np.array(ts.solve().policy)
    pol[ts.state_of["B2"]] = ts.mdp.choice_index(ts.state_of["B2"], ("B2", 0, "B1"))  # B2 -> B1 -> B2 ...
    seq = ts.nominal_blind_sequence(pol, "A")
    assert seq.stop_reason == "cycle" and seq.tiles == ("A", "B1", "B2") and not seq.ok
    pol[ts.state_of["B2"]] = -1
    assert ts.nominal_blind_sequence(pol, "A").stop_reason == "no_action"
    with pytest.raises(InvalidModelError, match="start tile"):
        ts.nominal_blind_sequence(pol, "nowhere")
    # an entry state that does not exist is a validation error naming tile and facet, not a KeyError
    with pytest.raises(InvalidModelError, match="'B1' has no entry state for facet 3"):
        ts.nominal_blind_sequence(pol, "B1", entry=3)
    with pytest.raises(InvalidModelError, match="'nowhere' is not a tile"):
        ts.action_of(pol, "nowhere")
    with pytest.raises(InvalidModelError, match="no entry state for facet 0"):
        ts.action_of(pol, "A", entry=0)


def test_policy_is_optimal_against_exhaustive_evaluation():
    ts = chain_system()
    sol = ts.solve()
    v = policy_evaluation(ts.mdp, sol.policy, ts.terminal_states)
    np.testing.assert_allclose(v, sol.values, atol=1e-9)
    # recovery model, lam 1, recovery_time 0: J(B2) = 1 + J(C) = 2, J(B3) = 1 + J(B2) = 3,
    # J(B1) = 0.9 (T + J(B2)) + 0.1 (T + lam d_obs(B3) + J(B3)), J(A) = 1 + J(B1)
    d3 = ts.d_obs[ts.state_of["B3"]]
    assert d3 == pytest.approx(np.sqrt(2.0))  # B3 (1, 1) is nearest to A (0, 0)
    assert sol.values[ts.state_of["B1"]] == pytest.approx(0.9 * (1 + 2) + 0.1 * (1 + d3 + 3))
    assert sol.values[ts.state_of["A"]] == pytest.approx(1 + sol.values[ts.state_of["B1"]])


@pytest.mark.parametrize(
    "det,blind,match",
    [
        ([DeterministicAction("B", 0, "G", 1.0)], [], "tile 'B', facet 0: the tile is blind"),
        ([], [BlindAction("S", 0, "B", 1.0, {"B": 1.0})], "tile 'S', facet 0: the tile is observed"),
        ([DeterministicAction("S", 0, "X", 1.0)], [], "unknown tile 'X'"),
        ([DeterministicAction("S", 0, FAILURE, 1.0)], [], "cannot lead to FAILURE"),
        ([DeterministicAction("S", 0, "B", -1.0)], [], "cost must be finite"),
        ([DeterministicAction("S", 0, "B", 1.0, "maybe")], [], "label 'maybe'"),
        ([DeterministicAction("S", 0, "B", 1.0)] * 2, [], "facet 0: more than one action to tile 'B'"),
        ([], [BlindAction("B", 1, "G", 1.0, {"G": 0.5, "D": 0.4})], "facet 1: outcome probabilities sum to"),
        ([], [BlindAction("B", 1, "G", 1.0, {"D": 1.0})], "do not contain the intended tile"),
        ([], [BlindAction("B", 1, "G", 1.0, {"G": 1.2, "D": -0.2})], "probability of outcome 'D'"),
        ([], [BlindAction("B", 1, FAILURE, 1.0, {FAILURE: 1.0})], "intended successor cannot be FAILURE"),
        ([], [BlindAction("B", 1, "G", float("nan"), {"G": 1.0})], "time_cost"),
    ],
)
def test_validation(det, blind, match):
    with pytest.raises(InvalidModelError, match=match):
        build_transition_system(TILES, det, blind, "G", lam=1.0)


def test_validation_of_parameters_and_tiles():
    with pytest.raises(InvalidModelError, match="cost_model"):
        build_transition_system(TILES, DET, [], "G", lam=1.0, cost_model="other")
    with pytest.raises(InvalidModelError, match="lam"):
        build_transition_system(TILES, DET, [], "G", lam=-1.0)
    with pytest.raises(InvalidModelError, match="target tile 'Z'"):
        build_transition_system(TILES, DET, [], "Z", lam=1.0)
    with pytest.raises(InvalidModelError, match="given twice"):
        build_transition_system(TILES + [TILES[0]], [], [], "G", lam=1.0)
    with pytest.raises(ShapeError, match="tile 'Q'"):
        build_transition_system(TILES + [TileNode("Q", np.zeros(3), False)], [], [], "G", lam=1.0)
    all_blind = [TileNode(t.tile_id, t.center, True) for t in TILES]
    with pytest.raises(InvalidModelError, match="no observed tile"):
        build_transition_system(all_blind, [], [BlindAction("B", 1, "G", 1.0, {"G": 0.5, "D": 0.5})], "G", lam=1.0)


def test_unreachable_tiles_are_reported_not_dropped():
    # D has no action at all here: no proper policy from D, which the solution reports
    ts = build_transition_system(TILES, DET, blind_actions()[:1], "G", lam=1.0)
    sol = ts.solve()
    assert ts.state_of["D"] in sol.improper_states.tolist()
    # B's only action may slip into D, so B is improper too; S must take the detour
    assert ts.state_of["B"] in sol.improper_states.tolist()
    assert ts.action_of(sol, "S") == ("S", 3, "O")
    assert ts.action_of(sol, "D") is None


def test_one_facet_may_face_several_neighbours():
    # a facet facing two smaller neighbours carries one action per neighbour (distinct labels)
    det = [DeterministicAction("S", 1, "B", 1.0), DeterministicAction("S", 1, "O", 0.4), DET[2]]
    ts = build_transition_system(TILES, det, blind_actions(), "G", lam=1.0)
    labels = [ts.mdp.actions[c] for c in ts.mdp.choices_of(ts.state_of["S"])]
    assert labels == [("S", 1, "B"), ("S", 1, "O")]
    assert [ts.choice_facet[c] for c in ts.mdp.choices_of(ts.state_of["S"])] == [1, 1]
    assert ts.action_of(ts.solve(), "S") == ("S", 1, "O")  # 0.4 + 2.5 < 1 + J(B) = 1 + 0.8 + 0.2 * 6
