"""The lambda flip on config/uphill.yaml (docs/ARCHITECTURE.md §7.6, issue 14 item 6): lambda = 1 crosses
the blind box, lambda = 300 goes around it and is slower; at the step where the two runs part, the
decision each makes wins by more than 5 Monte-Carlo standard deviations over risk seeds 0-9."""

from __future__ import annotations

import numpy as np
import pytest

from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario
from blind_planner.tools.scenario_search import decision_values

UPHILL = "config/uphill.yaml"
#: Sim time (s) of the last step on which the lambda = 1 and lambda = 300 runs are still identical.
DECISION_T = 6.8


@pytest.fixture(scope="module")
def runs():
    return {lam: run_closed_loop(Scenario.load(UPHILL, [f"risk.lambda={lam}"])) for lam in (1, 300)}


def test_lambda_1_crosses_and_lambda_300_goes_around_slower(runs):
    low, high = runs[1].metrics, runs[300].metrics
    assert low["result"] == high["result"] == "succeeded"
    assert low["blind_tiles_entered"] >= 1 and high["blind_tiles_entered"] == 0
    assert high["traversal_time_s"] > low["traversal_time_s"]


def test_the_runs_part_at_the_decision_step(runs):
    a, b = runs[1].rows, runs[300].rows
    k = int(round(DECISION_T / Scenario.load(UPHILL).dt))
    assert all(np.array_equal(r.x, q.x) for r, q in zip(a[:k + 1], b[:k + 1]))
    assert any(not np.array_equal(r.x, q.x) for r, q in zip(a[k + 1:k + 40], b[k + 1:k + 40]))


def _decision_costs(seed: int, n_samples: int) -> dict[float, tuple[float, float]]:
    """(cross, around) per lambda at the decision step, on the abstraction the run has then."""
    s = Scenario.load(UPHILL, ["risk.lambda=300", f"risk.seed={seed}", f"risk.n_samples={n_samples}"])
    seen = {}

    def observer(t_ns, x, observed, abstraction, policy):
        if abstraction is not None and x is not None:
            seen["abstraction"], seen["x"] = abstraction, np.array(x)

    run_closed_loop(s, max_steps=int(round(DECISION_T / s.dt)) + 1, observer=observer)
    out = {}
    for lam in (1.0, 300.0):
        d = decision_values(s, seen["abstraction"], seen["x"], lam)
        out[lam] = (float(d["cross"]), float(d["around"]))
    return out


def test_each_decision_wins_by_more_than_5_sigma_over_risk_seeds():
    costs = [_decision_costs(seed, 2000) for seed in range(10)]
    for lam, sign in ((1.0, 1.0), (300.0, -1.0)):
        cross = np.array([c[lam][0] for c in costs])
        around = np.array([c[lam][1] for c in costs])
        assert np.ptp(around) == 0.0                      # observed routes: no Monte Carlo in them
        margin = sign * (around - cross)                  # lambda 1: crossing cheaper; 300: around cheaper
        assert np.all(margin > 0), (lam, margin)
        assert margin.mean() > 5.0 * cross.std(ddof=1), (lam, margin.mean(), cross.std(ddof=1))
