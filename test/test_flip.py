"""Issue 14 item 6: the decision values behind the lambda-flip search (docs/ARCHITECTURE.md §7.8).

No scenario on the case-study dynamics passed the flip's closed-loop checks with entry-conditioned
outcomes (§7.8 gives the candidates and numbers), so no flip scenario is shipped and this file checks
the screen that measured it, on a tiny case (one blind tile, few samples; a few seconds): the crossing
and around values are the SSP's, the around value does not depend on the risk seed, and the screen
follows the scenario's ``risk.entry_outcomes``."""

from dataclasses import replace

import numpy as np

from blind_planner.cores.planner import PlannerCore
from blind_planner.tools.scenario_search import (
    Candidate,
    _build,
    _without_blind,
    decision_values,
    screen,
    seed_spread,
)


def tiny():
    return Candidate("tiny", [3.5, 1.5], [-0.5, 1.5], [[[1, 2], [1, 2]]], [2.5, 1.5])


def test_decision_values_are_the_ssp_values():
    cand = tiny()
    scenario, abstraction, _, _ = _build(cand, "approach", 0.6, 200, 1.0)
    avoid = PlannerCore(scenario, 1.0).step(0, cand.decision, _without_blind(abstraction), True).policy
    for lam in (1.0, 300.0):
        dv = decision_values(scenario, abstraction, cand.decision, lam)
        assert np.isfinite(dv["cross"]) and np.isfinite(dv["around"])
        # the SSP's optimum is the better of the two; "around" is the SSP without blind actions
        assert np.isclose(dv["value"], min(dv["cross"], dv["around"]), rtol=0, atol=1e-6)
        assert np.isclose(dv["around"], avoid.values[avoid.start_tile], rtol=0, atol=1e-6)
        assert dv["blind_steps"] and all(0.0 <= s["p_intended"] <= 1.0 for s in dv["blind_steps"])
        # the crossing enters its first blind tile through the facet facing the observed tile it came from
        assert dv["blind_steps"][0]["entry"] is not None


def test_seed_spread_reports_margins_in_sigmas():
    sp = seed_spread(tiny(), [0, 1], "approach", 0.6, n_samples=200)
    for lam, v in sp["lambda"].items():
        assert len(v["cross"]) == 2 and v["around_spread"] == 0.0 and v["cross_sd"] >= 0.0
        sign = 1.0 if lam == 1.0 else -1.0
        assert np.isclose(v["margin_mean"], sign * (v["around"] - np.mean(v["cross"])))


def test_screen_uses_the_scenarios_entry_outcomes():
    assert screen(tiny(), "approach", 0.6, n_samples=200)["entry_outcomes"] == "conditioned"
    pooled = replace(tiny(), extra=["risk.entry_outcomes=pooled"])
    assert screen(pooled, "approach", 0.6, n_samples=200)["entry_outcomes"] == "pooled"
