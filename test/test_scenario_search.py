"""The scenario-search screen on a tiny case (one blind tile, few samples): a few seconds."""

import numpy as np

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.tools.scenario_search import Candidate, _identify, screen


def tiny():
    return Candidate("tiny", [3.5, 1.5], [-0.5, 1.5], [[[1, 2], [1, 2]]], [2.5, 1.5])


def test_identify_marks_only_observed_tiles_near_the_approach():
    cand = tiny()
    scenario = cand.scenario(1.0, 200)
    builder = AbstractionBuilder(scenario)
    ids = _identify(builder, scenario, cand, "approach", 0.6)
    assert ids and set(ids) == set(builder.models)
    p = builder.partition
    for t in ids:
        assert not p.is_blind(t)
        c = p.box(t).center
        assert abs(c[1] - 1.5) <= 0.6 and 2.0 <= c[0] <= 4.1


def test_screen_reports_both_lambdas_and_the_avoiding_value():
    r = screen(tiny(), "approach", 0.6, n_samples=200)
    assert set(r["lambda"]) == {1.0, 300.0}
    for v in r["lambda"].values():
        assert v["value"] is not None and np.isfinite(v["value"])
        assert v["blind_on_route"] == len(v["blind_steps"])
    assert r["avoid_value"] is not None
    # Avoiding the blind tile can only cost more than the best plan with lambda = 1.
    assert r["avoid_value"] >= r["lambda"][1.0]["value"] - 1e-9
    assert isinstance(r["flip"], bool)
