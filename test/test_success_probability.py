"""The policy's success probability, where its failure comes from, its expected time, and the refusal of a
policy below ``risk.min_success_probability`` (issue "Honest risk", item 8; docs/ARCHITECTURE.md §4.8)."""

import dataclasses

import numpy as np
import pytest

from blind_planner.abstraction.document import FAILURE, Abstraction, Policy
from blind_planner.cores.planner import PlannerCore
from blind_planner.planning.transition_system import (
    FAILURE as TS_FAILURE,
)
from blind_planner.planning.transition_system import (
    BlindAction,
    DeterministicAction,
    TileNode,
    build_transition_system,
)
from blind_planner.run.results import RunResult
from blind_planner.run.tracker import RunTracker
from blind_planner.scenario.config import Scenario, ScenarioError

# A chain S -> B -> {G, C, FAILURE}, C -> {G, B, FAILURE}: B and C blind, one action each, so the policy is
# forced and the numbers can be worked out by hand.
P_BG, P_BC, P_BF = 0.7, 0.2, 0.1
P_CG, P_CB, P_CF = 0.5, 0.3, 0.2
C_SB, T_B, T_C = 1.0, 2.0, 3.0
TILES = [TileNode("S", np.array([0.0, 0.0]), False), TileNode("B", np.array([1.0, 0.0]), True),
         TileNode("C", np.array([2.0, 0.0]), True), TileNode("G", np.array([3.0, 0.0]), False)]
DET = [DeterministicAction("S", 1, "B", C_SB)]
BLIND = [BlindAction("B", 1, "G", T_B, {"G": P_BG, "C": P_BC, TS_FAILURE: P_BF}),
         BlindAction("C", 1, "G", T_C, {"G": P_CG, "B": P_CB, TS_FAILURE: P_CF})]


@pytest.fixture(scope="module")
def chain():
    ts = build_transition_system(TILES, DET, BLIND, "G", lam=5.0, failure_cost=100.0)
    return ts, ts.solve()


def test_success_probability_and_failure_shares_by_hand(chain):
    ts, sol = chain
    # p_B = P_BG + P_BC p_C, p_C = P_CG + P_CB p_B
    p_b = (P_BG + P_BC * P_CG) / (1 - P_BC * P_CB)
    p = ts.success_probability(sol)
    assert p[ts.state_of["B"]] == pytest.approx(p_b, abs=1e-12)
    assert p[ts.state_of["S"]] == pytest.approx(p_b, abs=1e-12)
    assert p[ts.state_of["C"]] == pytest.approx(P_CG + P_CB * p_b, abs=1e-12)
    # expected visits from S: N_B = 1 + P_CB N_C, N_C = P_BC N_B
    n_b = 1 / (1 - P_BC * P_CB)
    n_c = P_BC * n_b
    shares = {ts.choice_tile[c]: (pf, share) for c, pf, share in ts.failure_shares(sol, "S")}
    assert shares["B"] == pytest.approx((P_BF, n_b * P_BF), abs=1e-12)
    assert shares["C"] == pytest.approx((P_CF, n_c * P_CF), abs=1e-12)
    assert sum(s for _, s in shares.values()) == pytest.approx(1 - p_b, abs=1e-12)
    assert [ts.choice_tile[c] for c, _, _ in ts.failure_shares(sol, "S")] == ["B", "C"]   # largest share first
    assert ts.failure_shares(sol, "G") == []


def test_expected_time_by_hand(chain):
    """Time cost: every outcome of a blind action takes its T; lambda and failure_cost are left out."""
    ts, sol = chain
    # E_B = T_B + P_BC E_C, E_C = T_C + P_CB E_B
    e_b = (T_B + P_BC * T_C) / (1 - P_BC * P_CB)
    e = ts.expected_time(sol)
    assert e[ts.state_of["S"]] == pytest.approx(C_SB + e_b, abs=1e-12)
    assert e[ts.state_of["G"]] == 0.0 and e[ts.failure_state] == 0.0
    # it is the SSP value with lambda = 0 and failure_cost = 0 (recovery model): a second, independent route
    zero = build_transition_system(TILES, DET, BLIND, "G", lam=0.0, failure_cost=0.0).solve()
    assert e[ts.state_of["S"]] == pytest.approx(zero.values[ts.state_of["S"]], abs=1e-9)
    # ... and below the risk-priced SSP value
    assert sol.values[ts.state_of["S"]] > e[ts.state_of["S"]]


def test_success_probability_against_monte_carlo(chain):
    """Monte Carlo over the chain (seeded): simulated episodes from S agree with the exact value."""
    ts, sol = chain
    rng = np.random.default_rng(7)
    pol = np.asarray(sol.policy)
    n, hits = 20_000, 0
    for _ in range(n):
        s = ts.state_of["S"]
        while s not in ts.terminal_states:
            succ, prob, _ = ts.mdp.successors(int(pol[s]))
            s = int(rng.choice(succ, p=prob))
        hits += s == ts.goal_state
    exact = ts.success_probability(sol)[ts.state_of["S"]]
    sd = np.sqrt(exact * (1 - exact) / n)
    assert abs(hits / n - exact) < 4 * sd


# ---------------------------------------------------------------------------------------------- planner


def _risky_world(oracle_world, p_fail: float):
    """The oracle ci_small world with a boundary exit of probability ``p_fail`` on every blind action."""
    s, a, _ = oracle_world
    doc = Abstraction.from_dict(a.to_dict())
    for info in doc.tiles.values():
        for b in info.blind_actions:
            b.outcomes = {b.successor: 1.0 - p_fail, FAILURE: p_fail}
            b.entry_outcomes = b.entry_time_bounds = None   # every entry sees the outcomes set here
    return s, doc


def _route_blind_success(doc: Abstraction, policy: Policy) -> float:
    """Product of the intended-exit probabilities of the blind actions along the nominal route: with every
    other outcome FAILURE this is the probability of reaching the goal (an independent reference)."""
    p = 1.0
    for t in policy.route:
        info = doc.tiles[t]
        if info.blind:
            facet, succ = policy.actions[t]
            p *= next(b.outcomes[b.successor] for b in info.blind_actions if (b.facet, b.successor) == (facet, succ))
    return p


def test_planner_publishes_success_probability_and_the_risky_actions(oracle_world):
    s, doc = _risky_world(oracle_world, 0.05)
    # failure_cost ~0: the planner does not avoid the risk, so the policy crosses the blind region
    sc = Scenario.from_dict(s.data, ["risk.failure_cost=0.001", "risk.min_success_probability=0"])
    out = PlannerCore(sc).step(0, sc.start, doc, True)
    p = out.policy
    blind_on_route = [t for t in p.route if doc.tiles[t].blind]
    assert len(blind_on_route) >= 2
    assert p.success_probability == pytest.approx(_route_blind_success(doc, p), abs=1e-12)
    assert p.success_probability == pytest.approx(0.95 ** len(blind_on_route), abs=1e-12)
    assert sorted(r["tile"] for r in p.risky_actions) == sorted(blind_on_route)
    assert all(r["p_failure"] == pytest.approx(0.05) for r in p.risky_actions)
    assert sum(r["share"] for r in p.risky_actions) == pytest.approx(1 - p.success_probability, abs=1e-12)
    assert p.expected_time_s is not None and 0 < p.expected_time_s <= p.values[p.start_tile] + 1e-9
    assert Policy.from_dict(p.to_dict()).to_dict() == p.to_dict()
    replanned = next(e for e in out.events if e["event"] == "replanned")
    assert replanned["success_probability"] == p.success_probability


def test_risky_actions_name_the_entry_state_they_are_taken_in(oracle_world):
    """With entry-conditioned outcomes a blind action recurs in its tile's entry states: each row of
    ``risky_actions`` names its entry facet, so no two rows are the same (tile, facet, successor, entry)."""
    s, a, _ = oracle_world
    doc = Abstraction.from_dict(a.to_dict())
    for info in doc.tiles.values():
        for b in info.blind_actions:
            b.outcomes = {b.successor: 0.95, FAILURE: 0.05}
            if b.entry_outcomes:
                b.entry_outcomes = {j: dict(b.outcomes) for j in b.entry_outcomes}
    assert any(b.entry_outcomes for info in doc.tiles.values() for b in info.blind_actions)
    sc = Scenario.from_dict(s.data, ["risk.failure_cost=0.001", "risk.min_success_probability=0"])
    p = PlannerCore(sc).step(0, sc.start, doc, True).policy
    keys = [(r["tile"], r["facet"], r["successor"], r["entry"]) for r in p.risky_actions]
    assert keys and len(keys) == len(set(keys))
    first_blind = next(t for t in p.route if doc.tiles[t].blind)
    entered = [r for r in p.risky_actions if r["tile"] == first_blind]
    facing = doc.facing_facet(first_blind, p.route[p.route.index(first_blind) - 1])
    assert [r["entry"] for r in entered] == [facing]          # entered from the observed tile before it
    assert sum(r["share"] for r in p.risky_actions) == pytest.approx(1 - p.success_probability, abs=1e-12)
    assert Policy.from_dict(p.to_dict()).risky_actions == p.risky_actions


def test_a_policy_below_the_minimum_is_refused_and_the_run_ends_with_the_reason(oracle_world):
    s, doc = _risky_world(oracle_world, 0.2)
    sc = Scenario.from_dict(s.data, ["risk.failure_cost=0.001"])   # default risk.min_success_probability
    out = PlannerCore(sc).step(0, sc.start, doc, True)
    assert out.policy is None and out.no_policy
    assert "risk.min_success_probability" in out.reason and "p_failure 0.200" in out.reason
    event = next(e for e in out.events if e["event"] == "no_policy")
    assert event["success_probability"] < sc["risk.min_success_probability"]
    assert event["risky_actions"] and all(f"tile {r['tile']} facet {r['facet']}" in out.reason
                                          for r in event["risky_actions"][:5])
    # the run tracker ends the run as failed_no_policy with that reason (as the in-process loop feeds it)
    tracker = RunTracker(sc, None)
    tracker.on_pose(0, sc.start)
    tracker.on_status({"node": "ssp_planner", "level": "error", "stamp_ns": 0, **event})
    metrics = tracker.close()
    assert metrics["result"] == RunResult.FAILED_NO_POLICY.value
    assert "risk.min_success_probability" in metrics["failure_reason"]
    # the same world with a minimum of 0 is flown
    accepted = PlannerCore(Scenario.from_dict(sc.data, ["risk.min_success_probability=0"])).step(0, sc.start, doc,
                                                                                                  True)
    assert accepted.policy is not None and accepted.policy.success_probability < 0.9


def test_a_safe_policy_has_success_one_and_no_risky_actions(oracle_world):
    s, a, p = oracle_world
    assert p.success_probability == pytest.approx(1.0, abs=1e-12) and p.risky_actions == []
    # an older document without the fields still decodes
    old = {k: v for k, v in p.to_dict().items() if k not in ("success_probability", "expected_time_s",
                                                             "risky_actions")}
    back = Policy.from_dict(old)
    assert back.success_probability is None and back.risky_actions == []
    assert dataclasses.replace(back, success_probability=1.0).to_dict()["success_probability"] == 1.0


@pytest.mark.parametrize("value", [-0.1, 1.5, "high"])
def test_min_success_probability_is_validated(value):
    with pytest.raises(ScenarioError) as err:
        Scenario.load("config/ci_small.yaml", [f"risk.min_success_probability={value}"])
    assert "risk.min_success_probability" in str(err.value)
