"""No dead ends (docs/ARCHITECTURE.md §4.11): facets the fit reaches but cannot certify are EXPLORABLE,
planned as uncertain transitions; a goal that stays unreachable is reported with the excluded facets
that block it; a noisy pose just outside the workspace is no crash."""

import numpy as np
import pytest

from blind_planner.abstraction.builder import EXPLORE_EXIT_MARGIN, AbstractionBuilder
from blind_planner.abstraction.document import BOUNDARY, CERTIFIED, EXCLUDED, EXPLORABLE, UNCERTAIN, Abstraction
from blind_planner.cores.identification import IdentificationCore
from blind_planner.cores.planner import PlannerCore
from blind_planner.geometry.boxes import vertex_bits
from blind_planner.scenario.config import Scenario
from blind_planner.tools.oracle import identify_with_true_models
from blind_planner.tools.reach_highs import identified_labels

#: A within-tile remainder large enough that certification fails where the fit alone still reaches.
LARGE_LIPSCHITZ = ["lipschitz.L_df=0.6", "lipschitz.L_g=0.2"]


def _abstraction(overrides, path="config/ci_small.yaml"):
    s = Scenario.load(path, ["blind_regions=[]", *overrides])
    b = AbstractionBuilder(s)
    identify_with_true_models(b, s.dynamics(), b.partition.tile_ids())   # every tile (test only)
    return s, b, b.build(0)


def _at_wall(builder, box) -> bool:
    ws = builder.partition.workspace
    return bool(np.any(np.isclose(box.lo, ws.lo) | np.isclose(box.hi, ws.hi)))


#: An exit margin that no facet of ci_small can certify (its speeds are below 15 m/s).
LARGE_EXIT_MARGIN = ["reachability.exit_margin=50.0"]


@pytest.fixture(scope="module")
def uncertifiable():
    return _abstraction(LARGE_EXIT_MARGIN)


@pytest.fixture(scope="module")
def shipped():
    return _abstraction([])


def test_labels_match_a_highs_lp_per_facet():
    """Certified: the certificate holds (margins, remainder); explorable: only the fit's own test does.
    On the case-study dynamics, where the drift also beats the input on some facets (excluded)."""
    s, b, a = _abstraction(LARGE_LIPSCHITZ, "config/case_study.yaml")
    rp = s["reachability"]
    counts = {CERTIFIED: 0, EXPLORABLE: 0, EXCLUDED: 0}
    for tid, info in a.tiles.items():
        model = b.models[tid].recentered(info.box.center)
        cert, _ = identified_labels(info.box, model, s.input_box, exit_margin=rp["exit_margin"],
                                    side_margin=rp["side_margin"], L_df=s["lipschitz.L_df"], L_g=s["lipschitz.L_g"])
        wall = _at_wall(b, info.box)   # the remainder is kept there: a side exit ends the run
        nominal, _ = identified_labels(info.box, model, s.input_box, exit_margin=EXPLORE_EXIT_MARGIN,
                                       side_margin=rp["side_margin"] if wall else 0.0,
                                       L_df=s["lipschitz.L_df"] if wall else 0.0,
                                       L_g=s["lipschitz.L_g"] if wall else 0.0)
        for k, label in enumerate(info.facet_labels):
            if label == BOUNDARY:
                continue
            want = CERTIFIED if cert[k] == CERTIFIED else EXPLORABLE if nominal[k] == CERTIFIED else EXCLUDED
            assert label == want, (tid, k)
            counts[label] += 1
    assert counts[EXPLORABLE] > 0 and counts[EXCLUDED] > 0   # the case is not vacuous


def test_explorable_actions_carry_the_fits_vertex_controls(uncertifiable):
    """At every vertex of the tile the fit's velocity under the action's control leaves through the facet."""
    s, b, a = uncertifiable
    checked = 0
    for tid, info in a.tiles.items():
        model = b.models[tid]
        for act in info.observed_actions:
            if act.label != EXPLORABLE:
                continue
            assert np.isfinite(act.cost) and act.vertex_controls is not None
            axis, sign = act.facet // 2, (1.0 if act.facet % 2 else -1.0)
            for j, bits in enumerate(vertex_bits(info.box.n)):
                v = np.where(bits, info.box.hi, info.box.lo)
                u = act.vertex_controls[j]
                assert np.all(u >= s.input_box.lo - 1e-9) and np.all(u <= s.input_box.hi + 1e-9)
                assert sign * model.velocity(v, u)[axis] >= EXPLORE_EXIT_MARGIN - 1e-7
            checked += 1
    assert checked > 0


def _without_explorable(a: Abstraction) -> Abstraction:
    out = Abstraction.from_dict(a.to_dict())
    for info in out.tiles.values():
        info.observed_actions = [act for act in info.observed_actions if act.label != EXPLORABLE]
    return out


def test_exclude_keeps_the_papers_certified_facets_only():
    """``exploration.uncertified_facets: exclude``: no EXPLORABLE facet, the abstraction is the one
    with every EXPLORABLE action removed and those facets EXCLUDED (the shipped case study: mixed labels)."""
    _, _, explored = _abstraction([], "config/case_study.yaml")
    _, _, a = _abstraction(["exploration.uncertified_facets=exclude"], "config/case_study.yaml")
    stripped = _without_explorable(explored)
    kept = 0
    for tid, info in a.tiles.items():
        assert EXPLORABLE not in info.facet_labels
        assert info.facet_labels == [EXCLUDED if x == EXPLORABLE else x for x in explored.tiles[tid].facet_labels]
        want = [x.to_dict() for x in stripped.tiles[tid].observed_actions]
        assert [x.to_dict() for x in info.observed_actions] == want
        kept += len(want)
    assert kept > 0 and sum(x.label == EXPLORABLE for i in explored.tiles.values() for x in i.observed_actions) > 0


def test_an_explorable_facet_that_twice_leads_elsewhere_is_given_up(uncertifiable):
    s, _, a = uncertifiable
    core = PlannerCore(s)
    start = a.locate(s.start)
    first = core.step(0, s.start, a, True).policy
    facet, successor = first.actions[start]
    assert any(x.label == EXPLORABLE and (x.facet, x.successor) == (facet, successor)
               for x in a.tiles[start].observed_actions)
    # a neighbour across another facet: leaving for it is a failed attempt; no pose is none
    other = next(nb for nb in a.tiles if a.facing_facet(start, nb) not in (None, facet))
    centre = a.tiles[start].box.center
    assert not [e for e in core.step(1, None, a, False).events if e["event"] == "exploration_failed"]
    for k in range(2):
        out = core.step(2 + 2 * k, a.tiles[other].box.center, a, False)
        (failed,) = [e for e in out.events if e["event"] == "exploration_failed"]
        assert failed == {"event": "exploration_failed", "tile": start, "facet": facet, "intended": successor,
                          "entered": other, "attempts": k + 1}
        back = core.step(3 + 2 * k, centre, a, False)
    assert core.failed_explorations == {(start, facet)}
    # given up: not planned any more; here nothing else leads on, and the report names the facet
    assert back.no_policy
    (event,) = [e for e in back.events if e["event"] == "no_policy"]
    assert {"tile": start, "facet": facet, "label": EXPLORABLE} in [
        {k: b[k] for k in ("tile", "facet", "label")} for b in event["blocking_facets"]]
    assert f"tile {start} facet {facet}" in back.reason
    # leaving through the intended facet is no failure
    fresh = PlannerCore(s)
    fresh.step(0, s.start, a, True)
    out = fresh.step(1, a.tiles[successor].box.center, a, False)
    assert not [e for e in out.events if e["event"] == "exploration_failed"]


def test_without_a_certified_route_the_planner_explores(uncertifiable):
    s, _, a = uncertifiable
    assert PlannerCore(s).step(0, s.start, _without_explorable(a), True).no_policy   # a dead end before
    out = PlannerCore(s).step(0, s.start, a, True)
    assert out.policy is not None and not out.no_policy
    route = out.policy.route
    assert route[-1] == a.locate(s.target)
    labels = set()
    for t, nxt in zip(route, route[1:]):
        facet = out.policy.actions[t][0]
        (act,) = [x for x in a.tiles[t].observed_actions if (x.facet, x.successor) == (facet, nxt)]
        labels.add(act.label)
    assert EXPLORABLE in labels and labels <= {CERTIFIED, UNCERTAIN, EXPLORABLE}


def test_no_route_names_the_excluded_facets_that_block_it(shipped):
    s, _, a = shipped
    cut = Abstraction.from_dict(a.to_dict())
    start = cut.locate(s.start)
    info = cut.tiles[start]
    info.observed_actions = []
    info.facet_labels = [label if label == BOUNDARY else EXCLUDED for label in info.facet_labels]
    out = PlannerCore(s).step(0, s.start, cut, True)
    assert out.no_policy and "blocked by the excluded facets" in out.reason
    (event,) = [e for e in out.events if e["event"] == "no_policy"]
    facets = sorted(bf["facet"] for bf in event["blocking_facets"])
    assert {bf["tile"] for bf in event["blocking_facets"]} == {start}
    assert facets == [k for k, label in enumerate(info.facet_labels) if label == EXCLUDED]
    for bf in event["blocking_facets"]:
        assert bf["neighbours"] and f"tile {start} facet {bf['facet']}" in out.reason


def test_a_noisy_pose_outside_the_workspace_is_located_at_the_wall():
    s = Scenario.load("config/ci_small.yaml")
    core = IdentificationCore(s)
    ws = core.builder.partition.workspace
    inside = np.array([ws.lo[0] + 0.05, s.start[1]])
    outside = np.array([ws.lo[0] - 0.02, s.start[1]])       # 2 cm beyond the wall: measurement noise
    core.step(0, inside, None)
    core.step(50_000_000, outside, np.zeros(2))
    assert core.tile == core.builder.partition.locate(inside)
