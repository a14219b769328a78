"""The paper's method end to end (issue: honest risk, item 9): the closed loop with the paper's
exit-probability estimator, cost model and open-loop schedule succeeds on the shipped scenarios, and
the blind actions it plans with really are the paper's (volume-ratio outcomes)."""

import pytest

from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario

PAPER = ["risk.estimator=paper", "risk.cost_model=paper", "risk.schedule=paper", "risk.theta_inflation=none",
         "risk.theta_sampling=uniform", "exploration.uncertified_facets=exclude",
         "control.unidentified_tiles=identify"]


@pytest.mark.parametrize("path", ["config/ci_small.yaml", "config/case_study.yaml"])
@pytest.mark.parametrize("lam", [1.0, 300.0])
def test_the_closed_loop_succeeds_with_the_papers_method(path, lam):
    scenario = Scenario.load(path, PAPER + [f"risk.lambda={lam}"])
    seen = []

    def observer(t_ns, x, observed, abstraction, policy):
        if abstraction is not None and not seen:
            for info in abstraction.tiles.values():
                for b in info.blind_actions:
                    seen.append((b.outcomes, b.paper_outcomes))

    res = run_closed_loop(scenario, observer=observer)
    assert res.metrics["result"] == "succeeded", res.metrics["failure_reason"]
    assert res.metrics["blind_tiles_entered"] >= 1 or lam == 300.0
    # with risk.estimator=paper the planner's outcomes are the paper's volume-ratio estimate
    assert seen and all(p is not None and o == p for o, p in seen)
