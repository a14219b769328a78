"""Theta from identified models (issue 14 items 3 and 6; docs/ARCHITECTURE.md §4.7 "Theta from identified
models", §7.8).

Soundness is checked with the models the closed loop actually identified, never with true
linearisations: for every blind tile of the abstractions a run built, the true velocity (the
simulator's f and g, used here as a referee only) at the tile's vertices and at random points, under
the input box's vertices and random inputs, must lie in the velocity ball Theta predicts there. With
the paper's radii alone it does not (``risk.theta_inflation: none``); with the inflation it does on
uphill and does far more often on the case study. Then the lambda trade-off that remains: on the
case study lambda = 300 spends less time blind than lambda = 1 and is slower.
"""

from __future__ import annotations

import numpy as np
import pytest

from blind_planner.abstraction.builder import AbstractionBuilder
from blind_planner.models.affine import predicted_model_set
from blind_planner.models.prediction_error import (
    PredictionError,
    cross_tile_prediction_error,
    inflated_model_set,
    pair_excess,
)
from blind_planner.run.in_process import run_closed_loop
from blind_planner.scenario.config import Scenario
from blind_planner.tools.oracle import identify_with_true_models

CASE_STUDY, UPHILL = "config/case_study.yaml", "config/uphill.yaml"


def _run(path: str, overrides: list[str]):
    s = Scenario.load(path, overrides)
    seen = {}

    def observer(t_ns, x, observed, abstraction, policy):
        if abstraction is not None:
            seen[abstraction.version] = abstraction

    result = run_closed_loop(s, observer=observer)
    return s, result, [seen[v] for v in sorted(seen)]


@pytest.fixture(scope="module")
def case_study():
    return {lam: _run(CASE_STUDY, [f"risk.lambda={lam}"]) for lam in (1, 300)}


@pytest.fixture(scope="module")
def uphill():
    return _run(UPHILL, ["risk.lambda=300"])


def violations(scenario: Scenario, abstractions, inflate: bool, seed: int = 0) -> tuple[int, int]:
    """``(violations, checks)``: (point, input) pairs of blind tiles where the true velocity leaves the
    ball ``||v - (A* w + B* u + c*)|| <= eps_A ||w|| + eps_B ||u|| + eps_c`` of the tile's Theta."""
    dyn, ib = scenario.dynamics(), scenario.input_box
    L_df, L_g = float(scenario["lipschitz.L_df"]), float(scenario["lipschitz.L_g"])
    rng = np.random.default_rng(seed)
    bad = total = 0
    for a in abstractions:
        ident = {t.tile_id: t.model for t in a.tiles.values() if t.model is not None}
        if not ident:
            continue
        error = cross_tile_prediction_error(ident, L_df, L_g, ib)
        for tile in (t for t in a.tiles.values() if t.blind):
            centre = tile.box.center
            ref = min(ident, key=lambda t: (float(np.linalg.norm(ident[t].x_ref - centre)), t))
            theta = predicted_model_set(ident[ref], centre, L_df, L_g)
            if inflate:
                theta = inflated_model_set(theta, tile.box, float(np.linalg.norm(ident[ref].x_ref - centre)),
                                           error, L_df, L_g)
            c = theta.center
            points = np.vstack([tile.box.vertices, tile.box.lo + rng.random((8, 2)) * (tile.box.hi - tile.box.lo)])
            inputs = np.vstack([np.zeros(2), ib.vertices, ib.lo + rng.random((4, 2)) * (ib.hi - ib.lo)])
            for x in points:
                w = x - centre
                for u in inputs:
                    gap = np.linalg.norm(dyn.velocity(x, u) - (c.A @ w + c.B @ u + c.c))
                    bad += gap > theta.eps_A * np.linalg.norm(w) + theta.eps_B * np.linalg.norm(u) + theta.eps_c
                    total += 1
    return int(bad), total


def test_the_paper_radii_miss_the_truth_and_the_inflated_theta_holds_it_on_uphill(uphill):
    s, result, abstractions = uphill
    assert result.metrics["result"] == "succeeded"
    plain, total = violations(s, abstractions, inflate=False)
    inflated, _ = violations(s, abstractions, inflate=True)
    assert plain > 0.05 * total     # identified drifts differ from the truth by more than eps_c
    assert inflated == 0


def test_the_inflation_cuts_the_violations_on_the_case_study(case_study):
    s, _, abstractions = case_study[1]
    plain, total = violations(s, abstractions, inflate=False)
    inflated, _ = violations(s, abstractions, inflate=True)
    assert inflated < 0.5 * plain    # narrowed, not closed: docs/ARCHITECTURE.md §4.7 gives the figures


def test_the_prediction_error_envelope_holds_every_pair():
    """Hand case: two tiles 1 m apart whose drifts differ by 0.3 m/s with A = 0: the excess over
    1/2 L_df d^2 = 0.05 is 0.25 m/s, so e_A = 0.25 1/s; one tile alone measures nothing."""
    from blind_planner.geometry.boxes import Box
    from blind_planner.models.affine import AffineModel

    ib = Box(np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    m0 = AffineModel(np.zeros((2, 2)), np.eye(2), np.array([0.0, 0.0]), np.array([0.0, 0.0]))
    m1 = AffineModel(np.zeros((2, 2)), np.eye(2), np.array([0.3, 0.0]), np.array([1.0, 0.0]))
    assert pair_excess(m0, m1, 0.1, 0.0, ib) == pytest.approx(0.25)
    err = cross_tile_prediction_error({0: m0, 1: m1}, 0.1, 0.0, ib)
    assert err == PredictionError(0.0, pytest.approx(0.25), 2)
    assert cross_tile_prediction_error({0: m0}, 0.1, 0.0, ib) == PredictionError(0.0, 0.0, 0)


def test_the_builder_uses_the_inflated_theta_and_none_keeps_the_paper_radii():
    tiny = {"name": "tiny", "workspace": [[0, 4], [0, 3]], "input_bounds": [[-5, 5], [-5, 5]],
            "dynamics": "case_study", "lipschitz": {"L_df": 0.3, "L_g": 0.1}, "blind_regions": [[[1, 3], [1, 2]]],
            "start": [0.5, 1.5], "target": [3.5, 1.5], "partition": {"coarse_size": 1.0, "h_min": 1.0}}
    for mode in ("identified", "none"):
        s = Scenario.from_dict(tiny, [f"risk.theta_inflation={mode}"])
        b = AbstractionBuilder(s)
        identify_with_true_models(b, s.dynamics(), [4, 0])
        b._prediction_error = cross_tile_prediction_error(b.models, b.L_df, b.L_g, b.input_box)
        box = b.partition.box(5)
        ref = b.nearest_identified(box.center)[1]
        plain = predicted_model_set(ref, box.center, b.L_df, b.L_g)
        theta = b.blind_model_set(5)
        if mode == "none":
            assert theta.to_dict() == plain.to_dict()
        else:
            r = 0.5 * np.linalg.norm(box.hi - box.lo)
            d = float(np.linalg.norm(ref.x_ref - box.center))
            assert theta.to_dict() == inflated_model_set(plain, box, d, b._prediction_error, b.L_df, b.L_g).to_dict()
            assert theta.eps_B == pytest.approx(plain.eps_B + b.L_g * r)
            assert theta.eps_c >= plain.eps_c + 0.5 * b.L_df * r * r


def test_lambda_300_spends_less_time_blind_and_leaks_no_more_on_the_case_study(case_study):
    """Whether the cautious run is also the slower one depends on whether lambda 1's leak happens (with
    today's defaults it does, and lambda 300 arrives first; docs/ARCHITECTURE.md §7.3)."""
    low, high = case_study[1][1].metrics, case_study[300][1].metrics
    assert low["result"] == high["result"] == "succeeded"
    assert low["blind_tiles_entered"] >= 1
    assert high["blind_time_s"] < low["blind_time_s"]
    assert high["unintended_transitions"] <= low["unintended_transitions"]
