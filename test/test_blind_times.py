"""Blind-tile times from the rollouts of the schedule that is played (issue "Honest risk", item 4;
docs/ARCHITECTURE.md §4.7), checked against independent integrations."""

import json

import numpy as np
import pytest
from reference_rollouts import case_study_plus_x1_case, first_exit_by_solve_ivp

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.abstraction.document import Abstraction, decode_document
from blind_planner.blind.exit_probability import (
    ExitProbabilities,
    default_entry_states,
    rollout_exit_probabilities,
    sample_model_set,
)
from blind_planner.blind.schedule import MAX_SCHEDULE_TIME_S, Leg, build_schedule
from blind_planner.geometry.boxes import Box
from blind_planner.models.affine import AffineModel
from blind_planner.models.true_dynamics import true_affine_linearisation
from blind_planner.scenario.config import Scenario, ScenarioError


def _first_exit(box: Box, schedule, velocity, entry, time_cap: float) -> tuple[int, float]:
    """``(facet, time from the schedule's t0)`` of the solve_ivp reference, or ``(-1, nan)``."""
    f, te = first_exit_by_solve_ivp(box, schedule, velocity, entry, time_cap)
    return f, te - schedule.t0


def test_rollout_exit_times_match_brute_force():
    """Each sampled model's first-exit time, integrated by solve_ivp, gives the same sorted times, mean and
    upper quantile as the rollout (case-study Theta of a +x1 exit against the drift)."""
    box, theta, sol, entry, schedule = case_study_plus_x1_case()
    cap = 3 * (schedule.end_time - schedule.t0)
    r = rollout_exit_probabilities(box, schedule, theta, entry, n_samples=16, seed=4, time_cap=cap)
    A, B, c = sample_model_set(theta, 16, np.random.default_rng(4))   # the rollout's own draws
    ref = []
    for s in range(16):
        model = AffineModel(A[s], B[s], c[s], theta.center.x_ref)
        f, te = _first_exit(box, schedule, model.velocity, entry, cap)
        if f >= 0:
            ref.append(te)
    ref = np.sort(ref)
    assert len(ref) == len(r.exit_times) >= 8
    np.testing.assert_allclose(r.exit_times, ref, atol=1e-3)
    assert r.mean_exit_time == pytest.approx(float(np.mean(ref)), abs=1e-3)
    k = int(np.ceil(0.9 * len(ref))) - 1   # the smallest time with at least 90 % of the exits at or below it
    assert r.exit_time_quantile(0.9) == pytest.approx(float(ref[k]), abs=1e-3)
    assert r.exit_time_quantile(1.0) == pytest.approx(float(ref[-1]), abs=1e-3)


#: An affine scenario: its linearisation is exact and L_df = L_g = 0, so Theta is the true model alone and
#: every rollout sample is the truth; the blind action's times must then be the true exit times.
AFFINE = {"name": "affine", "workspace": [[-4, 4], [-4, 4]], "input_bounds": [[-2, 2], [-2, 2]],
          "dynamics": {"f": ["-0.6 + 0.1*x2", "-0.3 - 0.05*x1"], "g": [["1", "0.1"], ["0", "1"]]},
          "lipschitz": {"L_df": 0.0, "L_g": 0.0}, "blind_regions": [[[0, 1], [0, 1]]],
          "start": [-2.5, 3.0], "target": [-2.5, -3.0], "risk": {"n_samples": 300}}


def _blind_actions(overrides: list[str]):
    s = Scenario.from_dict(AFFINE, overrides)
    b = AbstractionBuilder(s)
    west = b.partition.locate([-0.5, 0.5])
    b.add_identified(west, true_affine_linearisation(s.dynamics(), b.partition.box(west).center))
    (tile,) = [t for t in b.partition.tile_ids() if b.partition.is_blind(t)]
    a = b.build(0)
    return s, a, a.tiles[tile]


def test_blind_action_times_are_the_true_exit_times_of_the_played_schedule():
    """Independent reference: the true dynamics integrated with solve_ivp under the schedule the controller
    plays (robust inputs, one leg) from each entry the rollouts use; the published expected time is their
    mean, the 0.9 quantile the largest (three equally weighted entries), and T the expected time."""
    s, _, info = _blind_actions([])
    dyn = s.dynamics()
    assert len(info.blind_actions) == 4
    for act in info.blind_actions:
        times = []
        for entry in default_entry_states(info.box, act.facet):
            leg = Leg(info.box, act.facet, act.nominal, act.vertex_inputs)
            played = build_schedule(entry, [leg], s.dt, MAX_SCHEDULE_TIME_S, robust=True, input_box=s.input_box)
            f, te = _first_exit(info.box, played, lambda x, u: dyn.f(x) + dyn.g(x) @ u, entry, 10.0)
            assert f == act.facet
            times.append(te)
        assert act.expected_time == pytest.approx(float(np.mean(times)), abs=2e-3), (act.facet, times)
        assert act.quantile_time == pytest.approx(max(times), abs=2e-3)
        assert act.time_bound == act.expected_time                  # risk.blind_time: mean (the default)
        assert act.time_bound < act.worst_case_time < 1.0           # far below the old 10 s artefact


def test_blind_time_rules_share_the_rollouts():
    """``quantile`` and ``margin`` change T only: the outcomes come from the same rollouts, and ``margin`` is
    the paper-like bound width / worst-case exit speed (docs/ARCHITECTURE.md §9.8)."""
    runs = {rule: _blind_actions([f"risk.blind_time={rule}"])[2] for rule in ("mean", "quantile", "margin")}
    for acts in zip(*(runs[r].blind_actions for r in ("mean", "quantile", "margin"))):
        mean, quant, margin = acts
        assert mean.outcomes == quant.outcomes == margin.outcomes
        assert mean.expected_time == quant.expected_time == margin.expected_time
        assert quant.time_bound == quant.quantile_time >= mean.time_bound
        assert margin.time_bound == margin.worst_case_time
    other_q = _blind_actions(["risk.blind_time=quantile", "risk.time_quantile=0.5"])[2]
    assert all(a.time_bound <= b.time_bound for a, b in zip(other_q.blind_actions, runs["quantile"].blind_actions))


def test_paper_estimator_with_the_margin_rule_runs_no_rollout_and_publishes_no_time():
    _, a, info = _blind_actions(["risk.estimator=paper", "risk.blind_time=margin"])
    assert info.blind_actions
    for act in info.blind_actions:
        assert np.isnan(act.expected_time) and np.isnan(act.quantile_time)
        assert act.time_bound == act.worst_case_time
        assert act.to_dict()["expected_time"] is None
    # the document stays finite JSON and decodes back
    doc = json.loads(json.dumps(a.to_dict(), allow_nan=False))
    back = decode_document(Abstraction, doc)
    assert np.isnan(back.tiles[info.tile_id].blind_actions[0].expected_time)


def test_exit_time_statistics_and_round_trip():
    r = ExitProbabilities(np.array([0.5, 0.5]), np.zeros(2), np.array([0.5, 0.5]), 4, 0.0, "rollout", False,
                          np.array([0.1, 0.2, 0.3, 0.4]))
    assert r.mean_exit_time == pytest.approx(0.25)
    assert r.exit_time_quantile(0.5) == 0.2 and r.exit_time_quantile(0.51) == 0.3 and r.exit_time_quantile(1) == 0.4
    with pytest.raises(ValueError, match="q must be"):
        r.exit_time_quantile(0.0)
    back = ExitProbabilities.from_dict(json.loads(json.dumps(r.to_dict())))
    np.testing.assert_array_equal(back.exit_times, r.exit_times)
    none = ExitProbabilities(np.zeros(2), np.zeros(2), np.zeros(2), 4, 1.0, "rollout")
    assert np.isnan(none.mean_exit_time) and np.isnan(none.exit_time_quantile(0.9))


@pytest.mark.parametrize("key, value, words", [("risk.blind_time", "worst", "one of"),
                                               ("risk.time_quantile", 0, "(0, 1]"),
                                               ("risk.time_quantile", 1.5, "(0, 1]")])
def test_time_keys_are_validated(key, value, words):
    with pytest.raises(ScenarioError) as err:
        Scenario.load("config/ci_small.yaml", [f"{key}={value}"])
    assert key in str(err.value) and words in str(err.value)
