"""The lambda flip on config/lambda_flip.yaml (issue 14 item 6, docs/ARCHITECTURE.md §7.8).

lambda = 1 crosses the blind box, lambda = 300 goes around it and is slower; at the step where the two
runs part, each decision wins by more than 5 Monte-Carlo standard deviations over risk seeds 0-9; and
the flip holds with ``risk.n_samples`` 2000 and 10000 and ``identification.refit_while_driving`` false
and true. ``make test`` flies seeds 0 and 1 of that grid; ``make test-long`` (``BLIND_PLANNER_LONG=1``)
flies seeds 0-9 (80 closed loops).
"""

from __future__ import annotations

import itertools
import json
import os

import numpy as np
import pytest

from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario
from blind_planner.tools.scenario_search import decision_values

FLIP = "config/lambda_flip.yaml"
#: Sim time (s) of the last step on which the lambda = 1 and lambda = 300 runs are identical.
DECISION_T = 2.85
SEEDS = range(10) if os.environ.get("BLIND_PLANNER_LONG") == "1" else range(2)


#: Closed loops flown in this module, by resolved scenario: the grid's seed-0 cell with 2000 samples and
#: no refits is the scenario's own setting, which the ``runs`` fixture flies already.
_FLOWN: dict[str, object] = {}


def _flown(overrides: list[str]):
    scenario = Scenario.load(FLIP, overrides)
    key = json.dumps(scenario.data, sort_keys=True)
    if key not in _FLOWN:
        _FLOWN[key] = run_closed_loop(scenario)
    return _FLOWN[key]


def _metrics(overrides: list[str]) -> dict:
    return _flown(overrides).metrics


@pytest.fixture(scope="module")
def runs():
    return {lam: _flown([f"risk.lambda={lam}"]) for lam in (1, 300)}


def _assert_flip(low: dict, high: dict) -> None:
    assert low["result"] == high["result"] == "succeeded"
    assert low["blind_tiles_entered"] >= 1 and low["blind_time_s"] > 0
    assert high["blind_tiles_entered"] == 0 and high["blind_time_s"] == 0
    assert high["traversal_time_s"] > low["traversal_time_s"]


def test_lambda_1_crosses_and_lambda_300_goes_around_slower(runs):
    _assert_flip(runs[1].metrics, runs[300].metrics)


def test_the_runs_part_at_the_decision_step(runs):
    a, b = runs[1].rows, runs[300].rows
    k = int(round(DECISION_T / Scenario.load(FLIP).dt))
    assert all(np.array_equal(r.x, q.x) for r, q in zip(a[:k + 1], b[:k + 1]))
    assert not np.array_equal(a[k + 1].x, b[k + 1].x)


def _decision_costs(seed: int, n_samples: int) -> dict[float, tuple[float, float]]:
    """(cross, around) per lambda at the decision step, on the abstraction the run has then."""
    s = Scenario.load(FLIP, ["risk.lambda=300", f"risk.seed={seed}", f"risk.n_samples={n_samples}"])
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
        assert margin.mean() > 5.0 * max(cross.std(ddof=1), 1e-12), (lam, margin.mean(), cross.std(ddof=1))


@pytest.mark.parametrize("n_samples,refit", list(itertools.product((2000, 10000), ("false", "true"))))
def test_the_flip_holds_over_seeds_sample_sizes_and_refits(n_samples, refit):
    for seed in SEEDS:
        common = [f"risk.seed={seed}", f"sim.seed={seed}", f"gate.seed={seed}", f"risk.n_samples={n_samples}",
                  f"identification.refit_while_driving={refit}"]
        _assert_flip(_metrics(["risk.lambda=1", *common]), _metrics(["risk.lambda=300", *common]))
