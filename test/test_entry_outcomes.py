"""Entry-conditioned blind outcomes (issue 14 item 1; docs/ARCHITECTURE.md §4.7, §4.8).

A blind action's exit probabilities and time per entry facet, the SSP over entry states ``(b, j)``,
the Policy's ``entry_actions``, and the blind route that plays the action of the facet it entered by.
``risk.entry_outcomes: pooled`` keeps the one-state-per-tile model of the paper.
"""

import itertools
import json

import numpy as np
import pytest

from blind_planner.abstraction.builder import AbstractionBuilder, blind_entry_seed
from blind_planner.abstraction.document import Abstraction, BlindAction, Policy, decode_document
from blind_planner.blind import exit_probability as ep
from blind_planner.blind.nominal_model import select_nominal_model
from blind_planner.blind.schedule import MAX_SCHEDULE_TIME_S, Leg, build_schedule, robust_legs
from blind_planner.cores.blind_route import build_blind_schedule, nominal_blind_legs
from blind_planner.cores.planner import PlannerCore, to_transition_inputs
from blind_planner.errors import InvalidModelError, MessageError
from blind_planner.planning import transition_system as ts
from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario, ScenarioError
from blind_planner.tools.oracle import identify_with_true_models

# A 4 x 3 grid of 1 m tiles, case-study dynamics, the two middle tiles of the middle row blind:
#
#     8   9  10  11
#     4  [5] [6]  7      start in 4, target in 7; only tile 4 is identified (true linearisation),
#     0   1   2   3      so Theta of 5 and 6 is wide (L_df 0.3) and side entries leak.
#
# Facets: 0 = -x1, 1 = +x1, 2 = -x2, 3 = +x2. Tile 5 entered from 4 comes in through its facet 0.
TINY = {"name": "tiny", "workspace": [[0, 4], [0, 3]], "input_bounds": [[-5, 5], [-5, 5]], "dynamics": "case_study",
        "lipschitz": {"L_df": 0.3, "L_g": 0.1}, "blind_regions": [[[1, 3], [1, 2]]], "start": [0.5, 1.5],
        "target": [3.5, 1.5], "partition": {"coarse_size": 1.0, "h_min": 1.0}, "risk": {"n_samples": 3000}}
WEST, B1, B2, EAST = 4, 5, 6, 7


def _built(mode: str):
    s = Scenario.from_dict(TINY, [f"risk.entry_outcomes={mode}"])
    b = AbstractionBuilder(s)
    identify_with_true_models(b, s.dynamics(), [b.partition.locate(s.start)])
    return s, b, b.build(0)


@pytest.fixture(scope="module")
def conditioned():
    return _built("conditioned")


@pytest.fixture(scope="module")
def pooled():
    return _built("pooled")


def _action(a: Abstraction, tile: int, facet: int) -> BlindAction:
    (act,) = [x for x in a.tiles[tile].blind_actions if x.facet == facet]
    return act


# ---------------------------------------------------------------------------------------------- config
def test_the_key_defaults_to_conditioned_and_to_pooled_in_paper_mode():
    assert Scenario.from_dict(TINY)["risk.entry_outcomes"] == "conditioned"
    assert Scenario.from_dict(TINY, ["risk.estimator=paper"])["risk.entry_outcomes"] == "pooled"
    assert Scenario.from_dict(TINY, ["risk.estimator=paper", "risk.entry_outcomes=conditioned"])[
        "risk.entry_outcomes"] == "conditioned"
    with pytest.raises(ScenarioError, match="entry_outcomes"):
        Scenario.from_dict(TINY, ["risk.entry_outcomes=sometimes"])


# ---------------------------------------------------------------------------------------------- estimator
def test_straight_through_entry_differs_from_pooled_and_matches_an_independent_monte_carlo(conditioned):
    """Tile 5, exit +x1 (toward 6), entered straight through from 4 (facet 0): the conditioned p of the
    intended exit is not the pooled one, and an independent rollout of the schedules built from the
    same entry points (rollout_exit_probabilities, another seed) agrees within the Wilson bounds."""
    s, b, a = conditioned
    act = _action(a, B1, 1)
    assert act.successor == B2 and set(act.entry_outcomes) == {0, 2, 3} == set(act.entry_time_bounds)
    p_cond, p_pool = act.entry_outcomes[0][B2], act.outcomes[B2]
    n = int(s["risk.n_samples"])
    hw_pool = float(ep.wilson_halfwidth(round(p_pool * n), n))
    assert abs(p_cond - p_pool) > 4 * hw_pool

    box = b.partition.box(B1)
    theta = b.blind_model_set(B1)   # the Theta the builder used (inflated, §4.7)
    sol = select_nominal_model(box, 1, theta, b.input_box, side_margin=b.side_margin, exit_margin=b.blind_exit_margin)
    # the builder's own numbers, recomputed from its inputs (the seed of entry 0)
    mine = ep.tile_entry_rollout_probabilities(box, 1, 0, sol, theta, s.dt, n_samples=n,
                                               seed=blind_entry_seed(int(s["risk.seed"]), B1, 1, 0), robust=True,
                                               input_box=b.input_box)
    assert mine.p[1] == pytest.approx(p_cond, abs=1e-12)
    # independent: one rollout per entry point, its own schedule, a different seed and sample count
    legs = robust_legs([Leg(box, 1, sol.model, sol.vertex_inputs, input_box=b.input_box)], b.input_box)
    counts, total = 0, 0
    for i, x0 in enumerate(ep.facet_entry_states(box, 0)):
        r = ep.rollout_exit_probabilities(box, build_schedule(x0, legs, s.dt, MAX_SCHEDULE_TIME_S), theta, x0,
                                          n_samples=2500, seed=12345 + i)
        counts += round(r.raw[1] * 2500)
        total += 2500
    p_mc = counts / total
    bound = float(ep.wilson_halfwidth(round(p_cond * mine.n_samples), mine.n_samples)) + \
        float(ep.wilson_halfwidth(counts, total))
    assert abs(p_mc - p_cond) <= bound, (p_mc, p_cond, bound)
    assert abs(p_mc - p_pool) > bound   # the pooled estimate is not what this entry sees


def test_entry_times_come_from_the_same_rollouts(conditioned):
    s, b, a = conditioned
    act = _action(a, B1, 1)
    box = b.partition.box(B1)
    theta = b.blind_model_set(B1)   # the Theta the builder used (inflated, §4.7)
    sol = select_nominal_model(box, 1, theta, b.input_box, side_margin=b.side_margin, exit_margin=b.blind_exit_margin)
    for j in (0, 2, 3):
        r = ep.tile_entry_rollout_probabilities(box, 1, j, sol, theta, s.dt, n_samples=int(s["risk.n_samples"]),
                                                seed=blind_entry_seed(int(s["risk.seed"]), B1, 1, j), robust=True,
                                                input_box=b.input_box)
        assert act.entry_time_bounds[j] == pytest.approx(r.mean_exit_time, abs=1e-12)
        assert sum(act.entry_outcomes[j].values()) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="exit facet"):
        ep.tile_entry_rollout_probabilities(box, 1, 1, sol, theta, s.dt)


def test_facet_entry_states_lie_on_the_facet_inside_the_tile(conditioned):
    _, b, _ = conditioned
    box = b.partition.box(B1)
    pts = ep.facet_entry_states(box, 0)
    assert pts.shape == (3, 2) and all(box.contains(p) for p in pts)
    assert np.allclose(pts[:, 0], box.lo[0]) and np.allclose(sorted(pts[:, 1]), [1.25, 1.5, 1.75])
    assert np.allclose(ep.facet_entry_states(box, 3, spread=0.0), [box.facet_center(3)], atol=1e-8)


# ---------------------------------------------------------------------------------------------- pooled
def test_pooled_is_the_abstraction_and_policy_before_issue_14(conditioned, pooled):
    """Pooled: no entry fields in the documents, one state per tile; the conditioned build's pooled
    (unknown-entry) outcomes and times are the pooled build's, bit for bit."""
    _, _, ac = conditioned
    s, _, ap = pooled
    keys = {"facet", "successor", "time_bound", "nominal", "vertex_inputs", "outcomes", "paper_outcomes",
            "log_volume_ratio", "worst_case_time", "expected_time", "quantile_time",
            "played", "certified", "volume_inputs"}   # the played inputs' certificate (§4.7), both modes
    for tid in (B1, B2):
        for x, y in zip(ap.tiles[tid].blind_actions, ac.tiles[tid].blind_actions):
            assert x.entry_outcomes is None and set(x.to_dict()) == keys
            dy = y.to_dict()
            assert dy.pop("entry_outcomes") and dy.pop("entry_time_bounds")
            assert dy == x.to_dict()
    planner = PlannerCore(s)
    pol = planner.step(0, s.start, ap, True).policy
    assert pol.entry_actions == {} and "entry_actions" not in pol.to_dict()
    nodes, det, blind = to_transition_inputs(ap)
    assert all(bl.entry_facet is None for bl in blind)
    goal = ap.locate(s.target)
    plain = ts.build_transition_system(nodes, det, blind, goal, lam=planner.lam, failure_cost=planner.failure_cost)
    assert plain.mdp.n_states == len(ap.tiles) + 1
    sol = plain.solve()
    assert pol.values == {t: float(sol.values[i]) for t, i in plain.state_of.items() if t is not ts.FAILURE}
    # entry states that only copy the pooled actions change no value of the tiles' own states
    aug = ts.build_transition_system(nodes, det, blind, goal, lam=planner.lam, failure_cost=planner.failure_cost,
                                     entry_states=True)
    assert aug.mdp.n_states > plain.mdp.n_states
    va = aug.solve().values
    for t, i in plain.state_of.items():
        assert va[aug.state_of[t]] == pytest.approx(sol.values[i], abs=1e-8)


def test_pooled_closed_loop_keeps_the_figures_before_issue_14():
    """ci_small with pooled outcomes: the run measured before this change (2.60 s, 2 blind tiles; with the
    identification defaults of then, 6 samples per fit and every visited tile identified)."""
    then = ["identification.min_samples=6", "control.unidentified_tiles=identify"]
    r = run_closed_loop(Scenario.load("config/ci_small.yaml", ["risk.entry_outcomes=pooled", *then]))
    assert r.result.value == "succeeded"
    assert r.metrics["traversal_time_s"] == pytest.approx(2.60, abs=1e-9) and r.metrics["blind_tiles_entered"] == 2


# ---------------------------------------------------------------------------------------------- SSP
def _toy(entry: bool):
    """W -> B (B's facet 0), S -> B (B's facet 2), B blind: a1 east to G, a2 north to N, N -> G."""
    nodes = [ts.TileNode("W", np.array([0.0, 1.0]), False), ts.TileNode("S", np.array([1.0, 0.0]), False),
             ts.TileNode("B", np.array([1.0, 1.0]), True), ts.TileNode("G", np.array([2.0, 1.0]), False),
             ts.TileNode("N", np.array([1.0, 2.0]), False)]
    det = [ts.DeterministicAction("W", 1, "B", 1.0), ts.DeterministicAction("S", 3, "B", 1.0),
           ts.DeterministicAction("N", 1, "G", 1.5)]
    blind = [ts.BlindAction("B", 1, "G", 1.0, {"G": 0.8, ts.FAILURE: 0.2}),
             ts.BlindAction("B", 3, "N", 1.0, {"N": 0.9, ts.FAILURE: 0.1})]
    if entry:
        blind += [ts.BlindAction("B", 1, "G", 1.0, {"G": 0.99, ts.FAILURE: 0.01}, 0),
                  ts.BlindAction("B", 3, "N", 1.0, {"N": 0.7, ts.FAILURE: 0.3}, 0),
                  ts.BlindAction("B", 1, "G", 1.0, {"G": 0.5, ts.FAILURE: 0.5}, 2),
                  ts.BlindAction("B", 3, "N", 1.0, {"N": 0.99, ts.FAILURE: 0.01}, 2)]
    return ts.build_transition_system(nodes, det, blind, "G", lam=1.0, failure_cost=100.0, entry_states=entry)


def _brute_force(system) -> np.ndarray:
    """The optimal values by evaluating every deterministic policy (numpy linear solves)."""
    mdp = system.mdp
    S = mdp.n_states
    terminal = set(system.terminal_states)
    options = [[c for c in range(mdp.n_choices) if int(mdp.choice_state[c]) == s] for s in range(S)]
    free = [s for s in range(S) if s not in terminal]
    best = np.full(S, np.inf)
    for pick in itertools.product(*(options[s] for s in free)):
        P, c = np.zeros((S, S)), np.zeros(S)
        for s, ch in zip(free, pick):
            succ, prob, cost = mdp.successors(ch)
            P[s, succ] += prob
            c[s] = float(np.dot(prob, cost))
        idx = np.array(free)
        v = np.zeros(S)
        v[idx] = np.linalg.solve(np.eye(len(idx)) - P[np.ix_(idx, idx)], c[idx])
        best = np.minimum(best, v)
    best[list(terminal)] = 0.0
    return best


def test_augmented_ssp_chooses_per_entry_and_matches_brute_force():
    system = _toy(entry=True)
    b0, b2 = system.entry_state_of[("B", 0)], system.entry_state_of[("B", 2)]
    assert system.tile_ids[b0] == "B" and system.state_entry[b0] == 0 and system.blind[b0]
    sol = system.solve()
    assert system.action_of(sol, "B", 0) == ("B", 1, "G")      # straight through from the west
    assert system.action_of(sol, "B", 2) == ("B", 3, "N")      # straight through from the south
    assert system.action_of(sol, "B") == ("B", 3, "N")         # unknown entry: the pooled outcomes
    # hand values: (B,0) 1 + 0.01 * 100; (B,2) 1 + 0.01 * 100 + 0.99 * 1.5; (B) 1 + 10 + 0.9 * 1.5
    assert sol.values[b0] == pytest.approx(2.0, abs=1e-9)
    assert sol.values[b2] == pytest.approx(3.485, abs=1e-9)
    assert sol.values[system.state_of["B"]] == pytest.approx(12.35, abs=1e-9)
    assert sol.values[system.state_of["W"]] == pytest.approx(3.0, abs=1e-9)
    assert sol.values[system.state_of["S"]] == pytest.approx(4.485, abs=1e-9)
    assert np.allclose(sol.values, _brute_force(system), atol=1e-8)
    # success probability and expected time over the augmented chain
    p = system.success_probability(sol)
    assert p[system.state_of["W"]] == pytest.approx(0.99) and p[system.state_of["S"]] == pytest.approx(0.99)
    assert system.expected_time(sol)[system.state_of["S"]] == pytest.approx(1 + 1 + 0.99 * 1.5)
    seq = system.nominal_blind_sequence(sol, "S")
    assert seq.tiles == ("S", "B", "N") and seq.facets == (3, 3) and seq.entries == (None, 2, None)
    # the pooled system (one state per tile) sends both entries north
    plain = _toy(entry=False)
    assert plain.mdp.n_states == 6 and plain.action_of(plain.solve(), "B") == ("B", 3, "N")


def test_blind_outcome_into_a_blind_neighbour_enters_its_entry_state():
    nodes = [ts.TileNode("W", np.array([0.0, 0.0]), False), ts.TileNode("B1", np.array([1.0, 0.0]), True),
             ts.TileNode("B2", np.array([2.0, 0.0]), True), ts.TileNode("G", np.array([3.0, 0.0]), False)]
    det = [ts.DeterministicAction("W", 1, "B1", 1.0)]
    blind = [ts.BlindAction("B1", 1, "B2", 1.0, {"B2": 0.9, "W": 0.05, "B1": 0.05}, None, {"B2": 1, "W": 0}),
             ts.BlindAction("B2", 1, "G", 1.0, {"G": 0.6, ts.FAILURE: 0.4}),
             ts.BlindAction("B2", 1, "G", 2.0, {"G": 1.0}, 0)]
    system = ts.build_transition_system(nodes, det, blind, "G", lam=1.0, failure_cost=100.0, entry_states=True)
    b1_0, b2_0 = system.entry_state_of[("B1", 0)], system.entry_state_of[("B2", 0)]
    c = system.mdp.choice_index(b1_0, ("B1", 1, "B2"))
    succ, prob, _ = system.mdp.successors(c)
    got = dict(zip(succ.tolist(), prob.tolist()))
    # intended into (B2, facet 0); back to W; stuck: B1's unknown-entry state (RECOVER)
    assert got == {b2_0: 0.9, system.state_of["W"]: 0.05, system.state_of["B1"]: 0.05}
    sol = system.solve()
    assert sol.values[b2_0] == pytest.approx(2.0) and sol.values[system.state_of["B2"]] == pytest.approx(41.0)
    assert np.allclose(sol.values, _brute_force(system), atol=1e-8)
    with pytest.raises(InvalidModelError, match="entry_states=True"):
        ts.build_transition_system(nodes, det, blind, "G", lam=1.0)
    # (an entry-conditioned action of the target is left out: test_a_blind_target_tile_...)
    for bad in (ts.BlindAction("W", 1, "B1", 1.0, {"B1": 1.0}, 0),):
        with pytest.raises(InvalidModelError, match="not the target|observed"):
            ts.build_transition_system(nodes, det, blind + [bad], "G", lam=1.0, entry_states=True)


# ---------------------------------------------------------------------------------------------- documents
def _policy(entry_actions):
    return Policy(3, 2, 5, WEST, {WEST: (1, B1), B1: (3, 9)}, {WEST: 4.0, B1: 3.0}, [WEST, B1, B2, EAST], 1.0,
                  [3.5, 1.5], 0.99, 4.0, [], entry_actions)


def test_policy_round_trip_with_entry_actions():
    pol = _policy({(B1, 0): (1, B2), (B2, 0): (1, EAST)})
    d = json.loads(json.dumps(pol.to_dict(), allow_nan=False))
    assert d["entry_actions"] == {"5:0": [1, 6], "6:0": [1, 7]}
    back = decode_document(Policy, d)
    assert back == pol
    # an old document (no entry_actions) still decodes, with none
    d.pop("entry_actions")
    assert decode_document(Policy, d).entry_actions == {}


@pytest.mark.parametrize("key", ["5", "5:x", "x:0", "5:0:1", "-5:0", "5:-1", " 5:0", "5 :0", "", "5:"])
def test_malformed_entry_keys_are_rejected(key):
    d = _policy({(B1, 0): (1, B2)}).to_dict()
    d["entry_actions"] = {key: [1, 6]}
    with pytest.raises(MessageError, match="entry_actions"):
        decode_document(Policy, d, "policy")


@pytest.mark.parametrize("value", [[1], [1, 6, 7], ["1", 6], [1.5, 6], None, {"facet": 1}, [True, 6]])
def test_malformed_entry_values_are_rejected(value):
    d = _policy({(B1, 0): (1, B2)}).to_dict()
    d["entry_actions"] = {"5:0": value}
    with pytest.raises(MessageError, match="entry_actions"):
        decode_document(Policy, d, "policy")


def test_abstraction_round_trip_with_entry_outcomes(conditioned):
    _, _, a = conditioned
    d = json.loads(json.dumps(a.to_dict(), allow_nan=False))
    back = decode_document(Abstraction, d)
    act, again = _action(a, B1, 1), _action(back, B1, 1)
    assert again.entry_outcomes == act.entry_outcomes and again.entry_time_bounds == act.entry_time_bounds
    raw = act.to_dict()
    for bad in ({"1": raw["entry_outcomes"]["0"]}, {"9": raw["entry_outcomes"]["0"]}, {"x": {}}):
        broken = dict(raw, entry_outcomes=bad, entry_time_bounds={k: 1.0 for k in bad})
        with pytest.raises((ValueError, KeyError)):
            BlindAction.from_dict(broken)
    with pytest.raises(ValueError, match="same entry facets"):
        BlindAction.from_dict(dict(raw, entry_time_bounds={"0": 1.0}))


# ---------------------------------------------------------------------------------------------- route
def test_blind_route_plays_the_entry_action(conditioned):
    """Entered from 4 (tile 5's facet 0): the entry action (east), and tile 6 entered through its facet
    0 plays its own; with an unknown entry (RECOVER) the tiles' unknown-entry actions (north)."""
    s, _, a = conditioned
    pol = Policy(1, a.version, 0, WEST, {WEST: (1, B1), B1: (3, 9), B2: (3, 10)}, {}, [WEST, B1], 1.0, None, None,
                 None, [], {(B1, 0): (1, B2), (B2, 0): (1, EAST), (B2, 2): (3, 10)})
    x = np.array([1.0 + 1e-6, 1.5])
    legs, final = nominal_blind_legs(x, a, pol, last_observed_tile=WEST)
    assert [(leg.tile_id, leg.exit_facet) for leg in legs] == [(B1, 1), (B2, 1)] and final == EAST
    legs, final = nominal_blind_legs(x, a, pol, last_observed_tile=None)
    assert [(leg.tile_id, leg.exit_facet) for leg in legs] == [(B1, 3)] and final == 9
    plan = build_blind_schedule(x, a, pol, s.dt, input_box=s.input_box, last_observed_tile=WEST)
    assert plan is not None and plan[1] == EAST
    plan = build_blind_schedule(x, a, pol, s.dt, input_box=s.input_box, last_observed_tile=WEST, recover=True)
    assert plan is not None and plan[1] == 9
    # a pooled policy (no entry actions) plays the tile actions, as before
    legs, final = nominal_blind_legs(x, a, _policy({}), last_observed_tile=WEST)
    assert [(leg.tile_id, leg.exit_facet) for leg in legs] == [(B1, 3)] and final == 9


def test_blind_route_crosses_a_tile_again_through_another_facet(conditioned):
    """An entry-conditioned policy may leave B1 east, come back from B2 and leave B1 north: (B1, entry 0)
    and (B1, entry 1) are two SSP states, so the schedule plays three legs (it was refused as a cycle and
    the robot held still, blind, until sight came back: family scenario 002 sat 20 s in RECOVER)."""
    s, _, a = conditioned
    assert any((b.facet, b.successor) == (0, B1) for b in a.tiles[B2].blind_actions)
    pol = Policy(1, a.version, 0, WEST, {WEST: (1, B1), B1: (3, 9), B2: (3, 10)}, {}, [WEST, B1], 1.0, None, None,
                 None, [], {(B1, 0): (1, B2), (B2, 0): (0, B1), (B1, 1): (3, 9)})
    x = np.array([1.0 + 1e-6, 1.5])
    legs, final = nominal_blind_legs(x, a, pol, last_observed_tile=WEST)
    assert [(leg.tile_id, leg.exit_facet) for leg in legs] == [(B1, 1), (B2, 0), (B1, 3)] and final == 9
    plan = build_blind_schedule(x, a, pol, s.dt, input_box=s.input_box, last_observed_tile=WEST)
    assert plan is not None and plan[1] == 9
    # a true cycle (the same tile through the same facet again) is still refused
    cyc = Policy(1, a.version, 0, WEST, {WEST: (1, B1)}, {}, [WEST, B1], 1.0, None, None, None, [],
                 {(B1, 0): (1, B2), (B2, 0): (0, B1), (B1, 1): (1, B2)})
    assert nominal_blind_legs(x, a, cyc, last_observed_tile=WEST) == ([], None)


def test_blind_route_enters_through_the_facet_of_the_tile_that_leads_in(conditioned):
    """The one-step prediction still lies in observed tile 1 (below B1) whose policy action leads up
    into B1, while the last observed tile on record is WEST: B1 is entered through its -x2 facet (2),
    facing tile 1, and plays that entry's action, not the one for an entry from WEST (facet 0)."""
    s, _, a = conditioned
    below = a.locate(np.array([1.5, 0.5]))
    assert below == 1 and a.facing_facet(B1, below) == 2
    pol = Policy(1, a.version, 0, WEST, {WEST: (1, B1), below: (3, B1), B1: (1, B2), B2: (1, EAST)}, {},
                 [below, B1], 1.0, None, None, None, [], {(B1, 0): (1, B2), (B1, 2): (3, 9), (B2, 0): (1, EAST)})
    x = np.array([1.5, 0.9])                     # in tile 1, about to cross into B1
    legs, final = nominal_blind_legs(x, a, pol, last_observed_tile=WEST)
    assert [(leg.tile_id, leg.exit_facet) for leg in legs] == [(B1, 3)] and final == 9


def test_planner_publishes_entry_actions_and_the_augmented_route(conditioned):
    s, _, a = conditioned
    pol = PlannerCore(s).step(0, s.start, a, True).policy
    assert pol is not None and {t for t, _ in pol.entry_actions} == {B1, B2}
    assert (B1, 0) in pol.entry_actions and (B2, 0) in pol.entry_actions
    assert pol.route[0] == WEST and pol.route[-1] == a.locate(s.target)
    back = decode_document(Policy, json.loads(json.dumps(pol.to_dict())))
    assert back.entry_actions == pol.entry_actions
    nodes, det, blind = to_transition_inputs(a)
    assert any(b.entry_facet == 0 and b.tile_id == B1 for b in blind)
    system = ts.build_transition_system(nodes, det, blind, a.locate(s.target), lam=1.0, failure_cost=1000.0,
                                        entry_states=True)
    assert (B1, 0) in system.entry_state_of and (B2, 0) in system.entry_state_of


def test_a_blind_target_tile_with_entry_outcomes_builds_and_plans():
    """The target is terminal: its entry-conditioned actions are left out, not an error."""
    nodes = [ts.TileNode("W", np.array([0.0, 1.0]), False), ts.TileNode("B", np.array([1.0, 1.0]), True),
             ts.TileNode("G", np.array([2.0, 1.0]), True)]
    det = [ts.DeterministicAction("W", 1, "B", 1.0)]
    blind = [ts.BlindAction("B", 1, "G", 1.0, {"G": 0.9, ts.FAILURE: 0.1}),
             ts.BlindAction("B", 1, "G", 1.0, {"G": 0.99, ts.FAILURE: 0.01}, 0),
             ts.BlindAction("G", 0, "B", 1.0, {"B": 1.0}),
             ts.BlindAction("G", 0, "B", 1.0, {"B": 1.0}, 0)]
    system = ts.build_transition_system(nodes, det, blind, "G", lam=1.0, failure_cost=100.0, entry_states=True)
    sol = system.solve()
    assert sol.values[system.state_of["W"]] == pytest.approx(1.0 + 1.0 + 0.01 * 100.0)


def test_the_route_facets_follow_the_entry_actions():
    """Policy.route_facets: a blind tile of the route is left by its entry action, not its unknown-entry one."""
    pol = Policy(1, 1, 0, 0, {0: (1, 1), 1: (3, 9), 2: (1, 3)}, {0: 2.0, 1: 1.0, 2: 0.5, 3: 0.0}, [0, 1, 2, 3],
                 entry_actions={(1, 0): (1, 2), (1, 2): (3, 9)})
    assert pol.route_facets() == [1, 1, 1]
    from blind_planner.views.history import policy_view
    assert policy_view(pol.to_dict())["route_facets"] == [1, 1, 1]
